"""A run's MCAP recording (``run.mcap``): every MAVLink message both ways and the payload, link and
vehicle states, with JSON schemas, so that Foxglove (or any MCAP reader) opens it and plots any field
without our code. MCAP is the container of ROS 2 bags and Foxglove (https://mcap.dev).

It is written once the flight is over, from the tlog and the flight log, so recording costs the
control loop nothing (the tlog writer already batches its packets in memory, and the flight log is
kept anyway). Channels (JSON messages, ``jsonschema`` schemas):

``/mavlink/from/<sysid>/<MESSAGE>``
    every message a vehicle (or any other sender) sent, decoded by pymavlink; one schema per message
    type, built from pymavlink's field list (names, types, array lengths, units).
``/mavlink/to/<target>/<MESSAGE>``
    every message the ground controller sent (source system ``GCS_SYSTEM_ID``), by its
    ``target_system`` (0 for broadcasts such as its HEARTBEAT).
``/payload``, ``/links``, ``/vehicles``
    the ground controller's view once per control cycle in flight: the payload's position and
    attitude with their references, each link's direction, its desired direction and tension, each
    vehicle's attitude, its commanded attitude and thrust. Matrices are row-major lists of 9; the
    attitudes also as quaternions (``orientation``), which Foxglove's 3D panel reads.

Metadata ``flight`` holds what is not in the messages (the system's name, the trajectory's
duration, the outcome, each vehicle's autopilot as flown); the attachment ``system.toml`` is the
system description by that name (its geometry and gains; autopilot overrides are in ``flight``), so that
``gcs report`` can draw the figures from the recording alone (:mod:`gcs.report`).
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
from pymavlink import mavutil

from protocol.geometry import rotation_to_quaternion
from protocol.mavlink_link import GCS_SYSTEM_ID

from .metrics import FlightLog

RECORDING_NAME = "run.mcap"  # in a run folder
PAYLOAD_TOPIC, LINKS_TOPIC, VEHICLES_TOPIC = "/payload", "/links", "/vehicles"
SYSTEM_ATTACHMENT = "system.toml"
FLIGHT_METADATA = "flight"

_JSON_TYPES = {"float": "number", "double": "number", "char": "string"}  # the rest are integers

_VECTOR3 = {"type": "array", "items": {"type": "number"}, "minItems": 3, "maxItems": 3}
_MATRIX = {"type": "array", "items": {"type": "number"}, "minItems": 9, "maxItems": 9,
           "description": "rotation matrix, row-major"}
_QUATERNION = {"type": "object", "properties": {k: {"type": "number"} for k in "xyzw"},
               "description": "unit quaternion of the rotation (Foxglove's x, y, z, w)"}


def _per_vehicle(item: dict, what: str) -> dict:
    return {"type": "array", "items": item, "description": f"{what}, one per vehicle in the system's order"}


STATE_SCHEMAS = {
    PAYLOAD_TOPIC: {
        "title": "payload_sitl.Payload", "type": "object",
        "description": "the payload as the ground controller saw it, NED, and its reference",
        "properties": {"t": {"type": "number", "description": "flight time, s"},
                       "position": _VECTOR3, "position_des": _VECTOR3,
                       "R0": _MATRIX, "R0_des": _MATRIX, "orientation": _QUATERNION, "orientation_des": _QUATERNION}},
    LINKS_TOPIC: {
        "title": "payload_sitl.Links", "type": "object",
        "description": "each link's unit direction q_i (payload to vehicle is -q_i), the controller's q_id, tension",
        "properties": {"t": {"type": "number"}, "q": _per_vehicle(_VECTOR3, "q_i"),
                       "q_des": _per_vehicle(_VECTOR3, "q_id"),
                       "tension": _per_vehicle({"type": "number"}, "tension, N")}},
    VEHICLES_TOPIC: {
        "title": "payload_sitl.Vehicles", "type": "object",
        "description": "each vehicle's attitude R_i, the commanded R_ic and the thrust commanded, N",
        "properties": {"t": {"type": "number"}, "R": _per_vehicle(_MATRIX, "R_i"),
                       "R_des": _per_vehicle(_MATRIX, "R_ic"), "thrust": _per_vehicle({"type": "number"}, "N"),
                       "orientation": _per_vehicle(_QUATERNION, "R_i")}},
}


def mavlink_schema(message) -> dict:
    """The JSON schema of one pymavlink message type, from its own field list."""
    lengths = dict(zip(message.ordered_fieldnames, message.array_lengths))
    units = getattr(message, "fieldunits_by_name", {})
    properties = {}
    for name, kind in zip(message.fieldnames, message.fieldtypes):
        item = {"type": _JSON_TYPES.get(kind, "integer")}
        if lengths.get(name, 0) and kind != "char":
            item = {"type": "array", "items": item, "maxItems": lengths[name]}
        if name in units:
            item["description"] = units[name]
        properties[name] = item
    return {"title": f"mavlink.{message.msgname}", "type": "object", "properties": properties}


def _finite(value):
    """JSON has no NaN or infinity (MAVLink uses NaN for "not given"): those become null."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, (list, tuple)):
        return [_finite(v) for v in value]
    return value


def _mavlink_record(message) -> dict | None:
    if message.get_type() == "BAD_DATA":
        return None
    out = {}
    for name in message.fieldnames:
        value = getattr(message, name)
        if isinstance(value, bytes):
            value = list(value)
        out[name] = _finite(value)
    return out


def _quaternion(r: np.ndarray) -> dict:
    w, x, y, z = rotation_to_quaternion(r)
    return {"x": float(x), "y": float(y), "z": float(z), "w": float(w)}


def state_records(log: FlightLog):
    """(topic, wall time ns, message) for every row of the flight log, in time order."""
    for k in range(len(log.t)):
        stamp = int(log.wall_time[k] * 1e9)
        t = float(log.t[k])
        yield PAYLOAD_TOPIC, stamp, {
            "t": t, "position": log.x0[k].tolist(), "position_des": log.x0_des[k].tolist(),
            "R0": log.R0[k].ravel().tolist(), "R0_des": log.R0_des[k].ravel().tolist(),
            "orientation": _quaternion(log.R0[k]), "orientation_des": _quaternion(log.R0_des[k])}
        yield LINKS_TOPIC, stamp, {"t": t, "q": log.q[k].tolist(), "q_des": log.q_des[k].tolist(),
                                   "tension": log.tension[k].tolist()}
        yield VEHICLES_TOPIC, stamp, {"t": t, "R": log.R[k].reshape(-1, 9).tolist(),
                                      "R_des": log.R_des[k].reshape(-1, 9).tolist(), "thrust": log.thrust[k].tolist(),
                                      "orientation": [_quaternion(r) for r in log.R[k]]}


def mavlink_topic(message) -> str:
    source = message.get_srcSystem()
    if source == GCS_SYSTEM_ID:
        return f"/mavlink/to/{getattr(message, 'target_system', 0)}/{message.get_type()}"
    return f"/mavlink/from/{source}/{message.get_type()}"


def mavlink_records(tlog_path: str | Path):
    """(topic, wall time ns, message, its class) for every packet of a tlog that pymavlink decodes."""
    log = mavutil.mavlink_connection(str(tlog_path), robust_parsing=True)
    try:
        while (message := log.recv_match()) is not None:
            record = _mavlink_record(message)
            if record is not None:
                yield mavlink_topic(message), int(message._timestamp * 1e9), record, type(message)
    finally:
        log.close()


class _Channels:
    """The writer's schemas and channels, registered on first use."""

    def __init__(self, writer):
        self.writer, self.ids, self.schemas = writer, {}, {}
        self.sequence = 0

    def write(self, topic: str, stamp_ns: int, record: dict, schema) -> None:
        channel = self.ids.get(topic)
        if channel is None:
            schema_doc = schema() if callable(schema) else schema
            schema_id = self.schemas.get(schema_doc["title"])  # one schema per message type, whichever vehicle
            if schema_id is None:
                schema_id = self.schemas[schema_doc["title"]] = self.writer.register_schema(
                    name=schema_doc["title"], encoding="jsonschema", data=json.dumps(schema_doc).encode())
            channel = self.ids[topic] = self.writer.register_channel(topic=topic, message_encoding="json",
                                                                     schema_id=schema_id)
        self.sequence += 1
        self.writer.add_message(channel_id=channel, log_time=stamp_ns, publish_time=stamp_ns,
                                data=json.dumps(record, allow_nan=False).encode(), sequence=self.sequence)


def flight_metadata(system, system_name: str, trajectory: str, duration_s: float, outcome: str) -> dict:
    """The ``flight`` metadata of a recording: what the report needs that no message carries, and each
    vehicle's autopilot as flown (``--autopilot`` and ``--firmware`` override the description's)."""
    return {"system": system_name, "trajectory": trajectory, "duration_s": duration_s, "outcome": outcome,
            "autopilots": list(system.autopilots)}


def write_recording(path: str | Path, tlog_path: str | Path | None, log: FlightLog | None,
                    system_text: str, flight: dict) -> dict:
    """Write ``path`` from the flight's tlog and flight log; returns the message count per topic.

    ``flight`` becomes the ``flight`` metadata (values as strings, MCAP's metadata type);
    ``system_text`` the ``system.toml`` attachment.
    """
    from mcap.writer import Writer

    counts: dict[str, int] = {}
    with open(path, "wb") as stream:
        writer = Writer(stream)
        writer.start(profile="", library="payload-sitl")
        channels = _Channels(writer)
        mavlink = mavlink_records(tlog_path) if tlog_path is not None else iter(())
        states = state_records(log) if log is not None and log.wall_time is not None else iter(())
        # Two time-ordered streams merged, so that the file is in log-time order as readers expect.
        pending_m, pending_s = next(mavlink, None), next(states, None)
        while pending_m is not None or pending_s is not None:
            if pending_s is None or (pending_m is not None and pending_m[1] <= pending_s[1]):
                topic, stamp, record, message = pending_m
                channels.write(topic, stamp, record, lambda m=message: mavlink_schema(m))
                pending_m = next(mavlink, None)
            else:
                topic, stamp, record = pending_s
                channels.write(topic, stamp, record, STATE_SCHEMAS[topic])
                pending_s = next(states, None)
            counts[topic] = counts.get(topic, 0) + 1
        writer.add_attachment(create_time=0, log_time=0, name=SYSTEM_ATTACHMENT, media_type="application/toml",
                              data=system_text.encode())
        writer.add_metadata(FLIGHT_METADATA, {k: json.dumps(v) for k, v in flight.items()})
        writer.finish()
    return counts
