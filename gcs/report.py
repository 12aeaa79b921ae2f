"""``gcs report``: a flight's summary and the paper's figures rebuilt from its MCAP recording alone.

The recording (:mod:`gcs.recording`) holds the ground controller's view of every control cycle, the
system description flown and every MAVLink message, so a run folder needs nothing else (no
``states.npz``), and a lab flying real vehicles with ``gcs fly --mcap`` gets the same figures of
its own flight. What the report recomputes from the messages (the tracking errors of the paper's
Fig. 3, the setpoints sent, the messages per vehicle) is what a test compares with the summary
written during the flight.
"""

from __future__ import annotations

import json
import tomllib
from collections import Counter
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from protocol.system import System, system_from_dict

from .metrics import FlightLog, final_window_errors
from .recording import FLIGHT_METADATA, LINKS_TOPIC, PAYLOAD_TOPIC, SYSTEM_ATTACHMENT, VEHICLES_TOPIC


class RecordingError(ValueError):
    """The file is not a recording this version can read, or lacks a part the report needs."""


@dataclass
class Recording:
    system: System
    log: FlightLog | None
    flight: dict
    topic_counts: dict


def read_recording(path: str | Path) -> Recording:
    """The system, flight log, flight metadata and message counts of an MCAP written by ``gcs``."""
    from mcap.exceptions import McapError
    from mcap.reader import make_reader

    path = Path(path)
    rows: dict[str, list] = {PAYLOAD_TOPIC: [], LINKS_TOPIC: [], VEHICLES_TOPIC: []}
    counts: Counter = Counter()
    try:
        with open(path, "rb") as stream:
            reader = make_reader(stream)
            system_text = next((a.data.decode() for a in reader.iter_attachments() if a.name == SYSTEM_ATTACHMENT), None)
            flight = next(({k: json.loads(v) for k, v in m.metadata.items()}
                           for m in reader.iter_metadata() if m.name == FLIGHT_METADATA), None)
            for _, channel, message in reader.iter_messages(log_time_order=False):
                counts[channel.topic] += 1
                if channel.topic in rows:
                    rows[channel.topic].append((message.log_time, json.loads(message.data)))
    except (McapError, OSError, ValueError) as exc:
        raise RecordingError(f"{path}: not a readable MCAP recording ({exc})") from exc
    if system_text is None or flight is None:
        raise RecordingError(f"{path}: no {SYSTEM_ATTACHMENT!r} attachment or {FLIGHT_METADATA!r} metadata "
                             "(not written by gcs demo or gcs fly --mcap)")
    try:
        system = system_from_dict(tomllib.loads(system_text), f"{path}:{SYSTEM_ATTACHMENT}")
    except ValueError as exc:  # not TOML, or not a valid system description
        raise RecordingError(f"{path}: its {SYSTEM_ATTACHMENT} is not a valid system description ({exc})") from exc
    return Recording(system, _flight_log(rows, path), flight, dict(counts))


def _flight_log(rows: dict, path: Path) -> FlightLog | None:
    """The flight log again from the three state channels (each written once per control cycle)."""
    payload, links, vehicles = (sorted(rows[t], key=lambda r: r[0]) for t in (PAYLOAD_TOPIC, LINKS_TOPIC, VEHICLES_TOPIC))
    if not payload:
        return None
    if not len(payload) == len(links) == len(vehicles):
        raise RecordingError(f"{path}: {len(payload)} payload, {len(links)} link and {len(vehicles)} vehicle "
                             "states: a cycle is incomplete")
    k = len(payload)

    def column(records, key, shape):
        return np.array([r[1][key] for r in records], dtype=float).reshape(k, *shape)

    n = len(links[0][1]["tension"])
    return FlightLog(
        t=column(payload, "t", ()), x0=column(payload, "position", (3,)), x0_des=column(payload, "position_des", (3,)),
        R0=column(payload, "R0", (3, 3)), R0_des=column(payload, "R0_des", (3, 3)),
        q=column(links, "q", (n, 3)), q_des=column(links, "q_des", (n, 3)),
        R=column(vehicles, "R", (n, 3, 3)), R_des=column(vehicles, "R_des", (n, 3, 3)),
        thrust=column(vehicles, "thrust", (n,)), moment=None, tension=column(links, "tension", (n,)),
        wall_time=np.array([r[0] for r in payload], dtype=float) / 1e9)


def summarize_recording(recording: Recording) -> dict:
    """The summary's parts that the recording holds: outcome and duration (its metadata), the tracking
    errors of the trajectory's last 10 s (as ``FlightResult.summary``), setpoints sent and the MAVLink
    messages each way per vehicle."""
    flight = recording.flight
    summary = {"outcome": flight.get("outcome"), "duration_s": flight.get("duration_s"), "system": flight.get("system"),
               "autopilots": flight.get("autopilots")}
    if recording.log is not None and flight.get("duration_s") is not None:
        summary.update(final_window_errors(recording.log, float(flight["duration_s"])))
    counts = recording.topic_counts
    summary["setpoints_sent"] = sum(c for topic, c in counts.items()
                                    if topic.startswith("/mavlink/to/") and topic.endswith("/SET_ATTITUDE_TARGET"))
    summary["control_cycles_in_flight"] = 0 if recording.log is None else len(recording.log.t)
    per_vehicle: dict = {"from": Counter(), "to": Counter()}
    for topic, c in counts.items():
        parts = topic.split("/")
        if len(parts) == 5 and parts[1] == "mavlink":
            per_vehicle[parts[2]][parts[3]] += c
    summary["mavlink_messages"] = {way: dict(sorted(c.items(), key=lambda kv: int(kv[0])))
                                   for way, c in per_vehicle.items()}
    return summary


def format_report(summary: dict) -> str:
    """The rebuilt summary as the lines ``gcs report`` prints."""
    def value(key, unit=""):
        v = summary.get(key)
        return "n/a (the flight did not reach its end)" if v is None else f"{v:.3g} {unit}".rstrip()

    rows = [("outcome", summary["outcome"]),
            ("payload position RMS (last 10 s)", value("payload_position_rms_m", "m")),
            ("max payload attitude error Psi_0", value("payload_attitude_error_max")),
            ("max link direction error Psi_q", value("link_direction_error_max")),
            ("max vehicle attitude error Psi_i", value("vehicle_attitude_error_max")),
            ("min tension", value("min_tension_n", "N")),
            ("setpoints sent", summary["setpoints_sent"]),
            ("control cycles in flight", summary["control_cycles_in_flight"]),
            ("MAVLink messages from / to each vehicle",
             ", ".join(f"{vid}: {count} / {summary['mavlink_messages']['to'].get(vid, 0)}"
                       for vid, count in summary["mavlink_messages"]["from"].items()))]
    width = max(len(k) for k, _ in rows)
    return "\n".join(f"  {k:<{width}}  {v}" for k, v in rows)


def write_report(recording_path: str | Path, out: str | Path, plots: bool = True) -> dict:
    """summary.json (and the figures) in ``out`` from the recording alone; returns the summary."""
    recording = read_recording(recording_path)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    summary = summarize_recording(recording)
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    if plots and recording.log is not None:
        from .plots import plot_errors, plot_views

        plot_errors(recording.system, recording.log, out / "fig3_errors.png")
        plot_views(recording.system, recording.log, out / "fig2_views.png")
    return summary
