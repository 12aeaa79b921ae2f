"""The ground station's MAVLink side: one UDP socket for all vehicles, told apart by system id.

Works the same against the simulated plant, ArduPilot SITL or real autopilots:
vehicles are found by their HEARTBEATs (any address), every command is a
COMMAND_LONG with ``target_system`` set, retried until its COMMAND_ACK. Each
vehicle's telemetry times are its own clock's; :mod:`.clocks` maps them onto the
reference clock (TIMESYNC), and ``attitude_time_ms``/``position_time_ms`` are on
that clock.
"""

from __future__ import annotations

import logging
import math
import struct
import time
from dataclasses import dataclass, field

import numpy as np

from protocol.geometry import rotation_to_quaternion

from .clocks import ReferenceClock, VehicleClock
from protocol.mavlink_link import (
    AUTOPILOT_COMPONENT_ID, GCS_COMPONENT_ID, GCS_SYSTEM_ID, TlogWriter, UdpEndpoint, attitude_from_message,
    attitude_target, command_long, gcs_heartbeat, mavlink,
)

log = logging.getLogger("gcs")

RESULT_NAMES = {0: "accepted", 1: "temporarily rejected", 2: "denied", 3: "unsupported", 4: "failed", 5: "in progress"}


# Commands and parameter sets are resent until acknowledged: every 0.5 s (well above a radio's
# round trip), up to 20 times. Over a link that loses half the packets each way a try succeeds one
# time in four, and 20 tries fail 0.3 % of the time where 4 failed 32 %.
COMMAND_TIMEOUT_S = 0.5
COMMAND_RETRIES = 19


class VehicleError(RuntimeError):
    """A vehicle did not do what it was asked (no answer, or a refusal); says which and what."""


def _param_name(param_id) -> str:
    return param_id.rstrip("\x00") if isinstance(param_id, str) else param_id.decode(errors="replace").rstrip("\x00")


@dataclass
class VehicleTelemetry:
    """What the ground station knows of one vehicle, newest first."""

    system_id: int
    address: tuple | None = None
    last_heartbeat_ns: int = 0
    armed: bool = False
    custom_mode: int = -1
    autopilot: int = -1  # HEARTBEAT.autopilot (MAV_AUTOPILOT): who we are talking to
    attitude: np.ndarray | None = None  # (3, 3) body FRD to NED
    body_rate: np.ndarray | None = None  # (3,) rad/s
    attitude_boot_ms: int = -1  # the vehicle's own stamp (its boot clock): orders its samples
    attitude_arrival_ms: int = -1  # reference time of its arrival, for a vehicle whose clock is not mapped
    attitude_arrival_ns: int = 0
    position: np.ndarray | None = None  # (3,) m NED
    velocity: np.ndarray | None = None
    position_boot_ms: int = -1
    position_arrival_ms: int = -1
    clock: VehicleClock = field(default_factory=VehicleClock)
    acks: dict = field(default_factory=dict)  # command id -> (result, arrival ns)
    params: dict = field(default_factory=dict)
    param_errors: dict = field(default_factory=dict)  # name -> MAV_PARAM_ERROR (PX4's PARAM_ERROR)
    statustext: list = field(default_factory=list)
    statustext_id: int = 0  # id of the last STATUSTEXT, whose chunks are joined
    stale_samples: int = 0  # telemetry older than what we had, dropped

    # Sample times on the reference clock, mapped when asked (the mapping improves as exchanges come).
    @property
    def attitude_time_ms(self) -> int:
        if self.attitude_boot_ms < 0:
            return -1
        return self.clock.reference_ms(self.attitude_boot_ms) if self.clock.synced else self.attitude_arrival_ms

    @property
    def position_time_ms(self) -> int:
        if self.position_boot_ms < 0:
            return -1
        return self.clock.reference_ms(self.position_boot_ms) if self.clock.synced else self.position_arrival_ms


class VehicleLinks:
    """All vehicles of a system behind one local UDP socket (the GCS port, 14550 by default)."""

    def __init__(self, vehicle_ids, bind=("127.0.0.1", 14550), tlog: TlogWriter | None = None,
                 reference: ReferenceClock | None = None):
        self.endpoint = UdpEndpoint(bind, GCS_SYSTEM_ID, GCS_COMPONENT_ID, tlog)
        self.vehicles = {int(v): VehicleTelemetry(int(v)) for v in vehicle_ids}
        self.reference = reference  # None: no reference clock (tests that only talk MAVLink)
        self.unknown_sources = 0
        self.unknown_systems: set[int] = set()  # vehicles heard whose system id is not in the description
        self.setpoints_sent = 0
        self._next_heartbeat = 0.0
        # Called on every service() while set-up waits (PX4's pre-arm setpoint stream): see .setup.
        self.keepalive = None

    def fileno(self) -> int:
        return self.endpoint.fileno()

    # -- receiving -------------------------------------------------------------------

    def service(self) -> int:
        """Read everything waiting, send our heartbeat when due; returns the number of messages."""
        now = time.monotonic()
        if now >= self._next_heartbeat:
            self._next_heartbeat = now + 1.0
            for v in self.vehicles.values():
                if v.address is not None:
                    self.endpoint.send(gcs_heartbeat(), v.address)
        received = self.endpoint.receive()
        for rx in received:
            self._handle(rx)
        if self.keepalive is not None:
            self.keepalive()
        return len(received)

    def _handle(self, rx):
        msg = rx.message
        v = self.vehicles.get(msg.get_srcSystem())
        if v is None:
            self.unknown_sources += 1
            if msg.get_type() == "HEARTBEAT" and msg.type != mavlink.MAV_TYPE_GCS:
                self.unknown_systems.add(msg.get_srcSystem())
            return
        v.address = rx.address
        kind = msg.get_type()
        if kind == "HEARTBEAT":
            if msg.type == mavlink.MAV_TYPE_GCS:
                return
            if msg.get_srcComponent() != AUTOPILOT_COMPONENT_ID:
                return  # a camera or companion of the same system: its mode and arming are not the vehicle's
            v.last_heartbeat_ns = rx.arrival_ns
            v.armed = bool(msg.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED)
            v.custom_mode = int(msg.custom_mode)
            v.autopilot = int(msg.autopilot)
        elif kind == "ATTITUDE_QUATERNION":
            if msg.time_boot_ms <= v.attitude_boot_ms:
                v.stale_samples += 1
                return
            attitude, rate = attitude_from_message(msg)
            if not all(math.isfinite(x) for x in (*attitude.flat, *rate)):
                v.stale_samples += 1
                return
            v.attitude, v.body_rate = attitude, rate
            v.attitude_boot_ms, v.attitude_arrival_ns = int(msg.time_boot_ms), rx.arrival_ns
            v.attitude_arrival_ms = self._arrival_ms(rx.arrival_ns)
        elif kind == "LOCAL_POSITION_NED":
            if msg.time_boot_ms <= v.position_boot_ms:
                v.stale_samples += 1
                return
            v.position = np.array([msg.x, msg.y, msg.z])
            v.velocity = np.array([msg.vx, msg.vy, msg.vz])
            v.position_boot_ms = int(msg.time_boot_ms)
            v.position_arrival_ms = self._arrival_ms(rx.arrival_ns)
        elif kind == "TIMESYNC":
            self._timesync(v, msg, rx)
        elif kind == "COMMAND_ACK":
            v.acks[int(msg.command)] = (int(msg.result), rx.arrival_ns)
        elif kind == "PARAM_VALUE":
            value = msg.param_value
            if v.autopilot == mavlink.MAV_AUTOPILOT_PX4 and msg.param_type == mavlink.MAV_PARAM_TYPE_INT32:
                # PX4 copies an integer's bytes into the float field (MavlinkParametersManager::send_param);
                # ArduPilot casts every type to float.
                value = struct.unpack("<i", struct.pack("<f", value))[0]
            v.params[_param_name(msg.param_id)] = value
        elif kind == "PARAM_ERROR":
            v.param_errors[_param_name(msg.param_id)] = int(msg.error)
        elif kind == "STATUSTEXT":
            text = msg.text.rstrip("\x00") if isinstance(msg.text, str) else msg.text.decode(errors="replace")
            if getattr(msg, "id", 0) and msg.chunk_seq > 0 and v.statustext and v.statustext_id == msg.id:
                v.statustext[-1] += text  # the next chunk of a long text (MAVLink 2 STATUSTEXT id / chunk_seq)
            else:
                v.statustext.append(text)
            v.statustext_id = getattr(msg, "id", 0)
            log.info("vehicle %d: %s", v.system_id, text)

    def _arrival_ms(self, arrival_ns: int) -> int:
        """The reference time of an arrival: a sample's time for a vehicle whose clock is not mapped
        (the best there is for one that does not answer TIMESYNC)."""
        now = self.reference.now_s(arrival_ns) if self.reference is not None else None
        return int(round(now * 1e3)) if now is not None else -1

    def _timesync(self, v: VehicleTelemetry, msg, rx) -> None:
        if msg.tc1 != 0:  # the answer to one of our requests
            if self.reference is not None and (now := self.reference.now_s(rx.arrival_ns)) is not None:
                v.clock.on_reply(int(msg.tc1), int(msg.ts1), now)
        else:  # the vehicle asks for our time (ArduPilot does, to measure its link): answer in ns
            self.endpoint.send(mavlink.MAVLink_timesync_message(time.monotonic_ns(), msg.ts1), rx.address)

    def request_timesync(self, system_ids) -> None:
        """One TIMESYNC request to each vehicle, stamped with the reference time now (see .clocks)."""
        now = self.reference.now_s() if self.reference is not None else None
        if now is None:
            return
        request = mavlink.MAVLink_timesync_message(0, int(round(now * 1e9)))
        for vid in system_ids:
            if self.vehicles[vid].address is not None:
                self.endpoint.send(request, self.vehicles[vid].address)

    def unsynced(self) -> list[int]:
        """Vehicles whose clock has not been mapped yet (no TIMESYNC answer)."""
        return [vid for vid, v in self.vehicles.items() if not v.clock.synced]

    # -- commands --------------------------------------------------------------------

    def missing_heartbeats(self, max_age_s: float = 3.0) -> list[int]:
        now = time.monotonic_ns()
        return [vid for vid, v in self.vehicles.items() if v.address is None or now - v.last_heartbeat_ns > max_age_s * 1e9]

    def command(self, system_id: int, command: int, *params: float, timeout_s: float = COMMAND_TIMEOUT_S,
                retries: int = COMMAND_RETRIES) -> int:
        """Send COMMAND_LONG until acknowledged; returns the MAV_RESULT. Raises VehicleError without an answer."""
        v = self.vehicles[system_id]
        if v.address is None:
            raise VehicleError(f"vehicle {system_id}: no heartbeat yet, cannot send command {command}")
        for attempt in range(retries + 1):
            sent = time.monotonic_ns()
            self.endpoint.send(command_long(system_id, command, *params, confirmation=attempt), v.address)
            deadline = time.monotonic() + timeout_s
            while time.monotonic() < deadline:
                self.service()
                ack = v.acks.get(command)
                if ack is not None and ack[1] >= sent:
                    return ack[0]
                time.sleep(0.002)
        raise VehicleError(f"vehicle {system_id}: no COMMAND_ACK for command {command} after {retries + 1} tries")

    def command_all(self, system_ids, command: int, *params: float, what: str, timeout_s: float = COMMAND_TIMEOUT_S,
                    retries: int = COMMAND_RETRIES) -> None:
        """:meth:`command_each`, and VehicleError naming the first vehicle that refused."""
        for vid, result in self.command_each(system_ids, command, *params, what=what, timeout_s=timeout_s,
                                             retries=retries).items():
            if result != mavlink.MAV_RESULT_ACCEPTED:
                raise VehicleError(f"vehicle {vid} refused to {what}: {self.refusal(vid, result)}")

    def command_each(self, system_ids, command: int, *params: float, what: str, timeout_s: float = COMMAND_TIMEOUT_S,
                     retries: int = COMMAND_RETRIES) -> dict[int, int]:
        """Send one COMMAND_LONG to every vehicle at once, then collect the acks, resending to the silent
        ones; returns each vehicle's MAV_RESULT. VehicleError if some never answer.

        For arming and disarming a team together: one at a time, a delayed link would leave the
        first vehicles disarmed while the last still carry the payload.
        """
        pending, results = set(system_ids), {}
        for attempt in range(retries + 1):
            sent = time.monotonic_ns()
            for vid in pending:
                self.endpoint.send(command_long(vid, command, *params, confirmation=attempt), self.vehicles[vid].address)
            deadline = time.monotonic() + timeout_s
            while pending and time.monotonic() < deadline:
                self.service()
                for vid in list(pending):
                    ack = self.vehicles[vid].acks.get(command)
                    if ack is not None and ack[1] >= sent:
                        results[vid] = ack[0]
                        pending.discard(vid)
                time.sleep(0.001)
            if not pending:
                return results
        raise VehicleError(f"vehicle(s) {sorted(pending)}: no COMMAND_ACK to {what} after {retries + 1} tries")

    def refusal(self, system_id: int, result: int) -> str:
        """A refusal's result name and the vehicle's last STATUSTEXT (where it says why)."""
        said = self.vehicles[system_id].statustext
        return f"{RESULT_NAMES.get(result, result)}" + (f" ({said[-1]})" if said else "")

    def ask_streams(self, system_id: int, rates_hz: dict[int, float]) -> None:
        """SET_MESSAGE_INTERVAL for each message, sent once and not waited for: ArduPilot sends no
        ATTITUDE_QUATERNION until asked (its SRn_ rates are 0 on a new link), so the wait for the
        first attitude asks while it waits; :meth:`set_message_interval` then confirms."""
        v = self.vehicles[system_id]
        if v.address is None:
            return
        for message_id, rate_hz in rates_hz.items():
            self.endpoint.send(command_long(system_id, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, message_id, 1e6 / rate_hz),
                               v.address)

    def require(self, system_id: int, command: int, *params: float, what: str) -> None:
        result = self.command(system_id, command, *params)
        if result != mavlink.MAV_RESULT_ACCEPTED:
            raise VehicleError(f"vehicle {system_id} refused to {what}: {RESULT_NAMES.get(result, result)}")

    def set_message_interval(self, system_id: int, message_id: int, rate_hz: float) -> None:
        self.require(system_id, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, message_id, 1e6 / rate_hz,
                     what=f"stream message {message_id} at {rate_hz} Hz")

    def arm(self, system_id: int, arm: bool = True) -> None:
        self.require(system_id, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1.0 if arm else 0.0,
                     what="arm" if arm else "disarm")

    def set_param(self, system_id: int, name: str, value: float, timeout_s: float = COMMAND_TIMEOUT_S,
                  retries: int = COMMAND_RETRIES) -> bool:
        """PARAM_SET (retried) and wait for the PARAM_VALUE echo; False if the vehicle did not confirm
        (no echo, a PARAM_ERROR, or an echo of another value)."""
        msg = mavlink.MAVLink_param_set_message(system_id, AUTOPILOT_COMPONENT_ID, name.encode(), float(value),
                                                mavlink.MAV_PARAM_TYPE_REAL32)
        echoed = self._param_exchange(system_id, name, msg, timeout_s, retries)
        return echoed is not None and math.isclose(echoed, value, rel_tol=1e-6, abs_tol=1e-6)

    def read_param(self, system_id: int, name: str, timeout_s: float = COMMAND_TIMEOUT_S,
                   retries: int = COMMAND_RETRIES) -> float | None:
        """PARAM_REQUEST_READ (retried); the value, or None if the vehicle has no such parameter
        (PARAM_ERROR, PX4) or never answers (ArduPilot's answer to an unknown name)."""
        msg = mavlink.MAVLink_param_request_read_message(system_id, AUTOPILOT_COMPONENT_ID, name.encode(), -1)
        return self._param_exchange(system_id, name, msg, timeout_s, retries)

    def _param_exchange(self, system_id: int, name: str, msg, timeout_s: float, retries: int) -> float | None:
        v = self.vehicles[system_id]
        if v.address is None:
            raise VehicleError(f"vehicle {system_id}: no heartbeat yet, cannot ask for parameter {name}")
        v.params.pop(name, None)
        v.param_errors.pop(name, None)
        for _ in range(retries + 1):
            self.endpoint.send(msg, v.address)
            deadline = time.monotonic() + timeout_s
            while time.monotonic() < deadline:
                self.service()
                if name in v.params:
                    return float(v.params[name])
                if name in v.param_errors:
                    return None
                time.sleep(0.002)
        return None

    # -- setpoints -------------------------------------------------------------------

    def send_attitude_targets(self, system_ids, state_time_ms: int, attitude, body_rate, throttle,
                              type_masks=None) -> None:
        """One SET_ATTITUDE_TARGET per vehicle: attitude (n, 3, 3), body_rate (n, 3) rad/s, throttle (n,) 0..1,
        ``type_masks`` (n,) per vehicle's autopilot (None: 0, every field used).

        Each is stamped with the time of the state it was computed from (``state_time_ms``, reference
        clock) on that vehicle's own clock: a plant in lockstep tells by it which state was answered.
        """
        quaternions = rotation_to_quaternion(attitude)
        # All packed first, then sent back to back: the last vehicle's setpoint is not held up by
        # the packing of the others' (each send also wakes the receiver, which takes a while here).
        packets = [attitude_target(self._boot_ms(vid, state_time_ms), vid, quaternions[i], body_rate[i],
                                   throttle[i], 0 if type_masks is None else type_masks[i]).pack(self.endpoint.encoder)
                   for i, vid in enumerate(system_ids)]
        for vid, data in zip(system_ids, packets):
            self.endpoint.send_raw(data, self.vehicles[vid].address)
        self.setpoints_sent += len(system_ids)

    def _boot_ms(self, system_id: int, reference_ms: int) -> int:
        clock = self.vehicles[system_id].clock
        return clock.boot_ms(reference_ms) if clock.synced else reference_ms

    def close(self):
        self.endpoint.close()
