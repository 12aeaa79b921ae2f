"""One emulated autopilot: an ArduPilot copter in GUIDED_NOGPS with "thrust as thrust".

It handles the MAVLink a ground station sends (arming, modes, stream rates,
parameters, attitude targets), decides which attitude setpoint is in force, and
says what happened by COMMAND_ACK and STATUSTEXT. The physics (:mod:`.server`)
reads the setpoint in force from here for every vehicle at once.

Rules, as ArduPilot Copter applies them to SET_ATTITUDE_TARGET: accepted only when
armed and in GUIDED_NOGPS (custom mode 20); dropped when the throttle-ignore bit
is set, when only some of the three rate-ignore bits are set, when the quaternion
is not unit length within 1e-3, or when any value is not finite. When no valid
setpoint arrives for ``setpoint_timeout_s`` the vehicle levels, holds its yaw and
a hover thrust, and says so; it recovers when setpoints resume.
"""

from __future__ import annotations

import math
from collections import Counter
from dataclasses import dataclass, field

import numpy as np

from protocol.geometry import E3, quaternion_to_rotation

from .clock import BootClock
from protocol.mavlink_link import (
    ALL_RATES, GUIDED_NOGPS, IGNORE_ATTITUDE, IGNORE_THROTTLE, QUATERNION_UNIT_TOLERANCE, mavlink, statustext,
)

# Streams a vehicle emits unasked, with their default intervals (µs); SET_MESSAGE_INTERVAL changes them.
HEARTBEAT_ID = mavlink.MAVLINK_MSG_ID_HEARTBEAT
SYS_STATUS_ID = mavlink.MAVLINK_MSG_ID_SYS_STATUS
ATTITUDE_QUATERNION_ID = mavlink.MAVLINK_MSG_ID_ATTITUDE_QUATERNION
LOCAL_POSITION_NED_ID = mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED
ATTITUDE_TARGET_ID = mavlink.MAVLINK_MSG_ID_ATTITUDE_TARGET
SYSTEM_TIME_ID = mavlink.MAVLINK_MSG_ID_SYSTEM_TIME


def default_intervals_us(telemetry_rate_hz: float) -> dict[int, int]:
    telemetry = int(round(1e6 / telemetry_rate_hz))
    return {
        HEARTBEAT_ID: 1_000_000,
        SYS_STATUS_ID: 1_000_000,
        ATTITUDE_QUATERNION_ID: telemetry,
        LOCAL_POSITION_NED_ID: telemetry,
        ATTITUDE_TARGET_ID: 100_000,  # the echo of the setpoint in use, 10 Hz
        SYSTEM_TIME_ID: 1_000_000,
    }


@dataclass
class Setpoint:
    attitude: np.ndarray  # (3, 3) body FRD to NED
    body_rate: np.ndarray  # (3,) rad/s
    throttle: float  # 0..1
    time_boot_ms: int  # the state time the ground controller computed it from
    type_mask: int = 0


@dataclass
class VehicleAutopilot:
    """Mode, arming and setpoint logic of vehicle ``index`` (0-based) with MAVLink id ``system_id``."""

    index: int
    system_id: int
    hover_throttle: float
    setpoint_timeout_s: float
    intervals_us: dict
    clock: BootClock
    armed: bool = False
    custom_mode: int = 0
    setpoint: Setpoint | None = None
    last_valid_setpoint_s: float = -math.inf
    armed_at_s: float = math.inf
    failsafe: bool = False
    gcs_address: tuple | None = None
    accepted: int = 0
    rejected: Counter = field(default_factory=Counter)
    timeouts: int = 0
    params: dict = field(default_factory=dict)

    def __post_init__(self):
        self.default_intervals_us = dict(self.intervals_us)
        self.params = {"GUID_OPTIONS": 8.0, "GUID_TIMEOUT": float(self.setpoint_timeout_s), "SYSID_THISMAV": float(self.system_id)}

    # -- what is in force ------------------------------------------------------------

    @property
    def in_guided(self) -> bool:
        return self.custom_mode == GUIDED_NOGPS

    @property
    def receiving_setpoints(self) -> bool:
        """Armed, in mode, and holding a setpoint that arrived since arming and has not timed out."""
        return (
            self.armed and self.in_guided and not self.failsafe and self.setpoint is not None
            and self.last_valid_setpoint_s >= self.armed_at_s
        )

    def setpoint_in_force(self, current_attitude: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
        """(attitude, body rate, throttle) the inner loop tracks now."""
        if not self.armed:
            return current_attitude, np.zeros(3), 0.0
        if self.failsafe or self.setpoint is None or not self.in_guided:
            return level_attitude(current_attitude), np.zeros(3), self.hover_throttle
        sp = self.setpoint
        rate = np.zeros(3) if sp.type_mask & ALL_RATES == ALL_RATES else sp.body_rate
        attitude = current_attitude if sp.type_mask & IGNORE_ATTITUDE else sp.attitude
        return attitude, rate, sp.throttle

    # -- timeouts --------------------------------------------------------------------

    def check_timeout(self, now_s: float, send) -> None:
        """Enter the setpoint failsafe after ``setpoint_timeout_s`` without a valid setpoint."""
        if self.armed and self.in_guided and not self.failsafe and self.setpoint is not None:
            if now_s - self.last_valid_setpoint_s > self.setpoint_timeout_s:
                self.failsafe = True
                self.timeouts += 1
                send(statustext(mavlink.MAV_SEVERITY_WARNING, "setpoint timeout: levelling, hover thrust"))

    # -- incoming messages -----------------------------------------------------------

    def handle(self, msg, now_s: float, send) -> None:
        """React to one message addressed to this vehicle. ``send(message)`` replies to the sender."""
        kind = msg.get_type()
        if kind == "SET_ATTITUDE_TARGET":
            self._attitude_target(msg, now_s, send)
        elif kind == "COMMAND_LONG":
            send(mavlink.MAVLink_command_ack_message(msg.command, self._command(msg, now_s, send), 0, 0,
                                                     msg.get_srcSystem(), msg.get_srcComponent()))
        elif kind == "TIMESYNC":
            # A request (tc1 == 0) is answered at once with our clock in ns and the request's ts1,
            # as ArduPilot's GCS_MAVLINK::handle_timesync and PX4's Timesync::handle_message do.
            if msg.tc1 == 0:
                send(mavlink.MAVLink_timesync_message(self.clock.boot_us(now_s) * 1000, msg.ts1))
        elif kind == "SET_MODE":
            self._set_mode(int(msg.custom_mode), send)
        elif kind == "PARAM_REQUEST_LIST":
            for i, (name, value) in enumerate(self.params.items()):
                send(_param_value(name, value, i, len(self.params)))
        elif kind == "PARAM_REQUEST_READ":
            name = _param_name(msg.param_id)
            if name in self.params:
                send(_param_value(name, self.params[name], list(self.params).index(name), len(self.params)))
        elif kind == "PARAM_SET":
            name = _param_name(msg.param_id)
            if math.isfinite(msg.param_value):
                self.params[name] = float(msg.param_value)
                if name == "GUID_TIMEOUT" and msg.param_value > 0:
                    self.setpoint_timeout_s = float(msg.param_value)
            send(_param_value(name, self.params.get(name, 0.0), list(self.params).index(name) if name in self.params else 0,
                              len(self.params)))

    def _reject(self, reason: str) -> None:
        self.rejected[reason] += 1

    def _attitude_target(self, msg, now_s: float, send) -> None:
        if not self.armed:
            return self._reject("not_armed")
        if not self.in_guided:
            return self._reject("not_in_guided_nogps")
        values = list(msg.q) + [msg.body_roll_rate, msg.body_pitch_rate, msg.body_yaw_rate, msg.thrust]
        if not all(math.isfinite(v) for v in values):
            return self._reject("not_finite")
        if msg.type_mask & IGNORE_THROTTLE:
            return self._reject("throttle_ignored")
        rate_bits = msg.type_mask & ALL_RATES
        if rate_bits not in (0, ALL_RATES):
            return self._reject("partial_rate_mask")
        q = np.array(msg.q, dtype=float)
        if abs(np.linalg.norm(q) - 1.0) > QUATERNION_UNIT_TOLERANCE:
            return self._reject("quaternion_not_unit")
        if not 0.0 <= msg.thrust <= 1.0:
            return self._reject("thrust_out_of_range")
        self.setpoint = Setpoint(quaternion_to_rotation(q), np.array(values[4:7]), float(msg.thrust),
                                 int(msg.time_boot_ms), int(msg.type_mask))
        self.accepted += 1
        self.last_valid_setpoint_s = now_s
        if self.failsafe:
            self.failsafe = False
            send(statustext(mavlink.MAV_SEVERITY_NOTICE, "setpoints resumed"))

    def _command(self, msg, now_s: float, send) -> int:
        cmd = msg.command
        values = [msg.param1, msg.param2, msg.param3, msg.param4, msg.param5, msg.param6, msg.param7]
        if cmd == mavlink.MAV_CMD_COMPONENT_ARM_DISARM:
            if not math.isfinite(msg.param1):
                return mavlink.MAV_RESULT_DENIED
            arm = msg.param1 > 0.5
            if arm != self.armed:
                self.armed = arm
                self.armed_at_s = now_s if arm else math.inf
                self.failsafe = False
                send(statustext(mavlink.MAV_SEVERITY_INFO, "Arming motors" if arm else "Disarming motors"))
            return mavlink.MAV_RESULT_ACCEPTED
        if cmd == mavlink.MAV_CMD_DO_SET_MODE:
            if not (math.isfinite(msg.param1) and math.isfinite(msg.param2)) or not int(msg.param1) & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
                return mavlink.MAV_RESULT_DENIED
            return self._set_mode(int(msg.param2), send)
        if cmd == mavlink.MAV_CMD_SET_MESSAGE_INTERVAL:
            if not all(math.isfinite(v) for v in values[:2]):
                return mavlink.MAV_RESULT_DENIED
            message_id, interval = int(msg.param1), msg.param2
            if message_id not in self.intervals_us:
                return mavlink.MAV_RESULT_UNSUPPORTED
            # -1 disables, 0 restores the default, > 0 sets the interval in µs.
            self.intervals_us[message_id] = (-1 if interval < 0 else int(interval) if interval > 0
                                             else self.default_intervals_us[message_id])
            return mavlink.MAV_RESULT_ACCEPTED
        if cmd == mavlink.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES:
            return mavlink.MAV_RESULT_ACCEPTED
        return mavlink.MAV_RESULT_UNSUPPORTED

    def _set_mode(self, custom_mode: int, send) -> int:
        if custom_mode not in (0, 4, 5, 6, 9, GUIDED_NOGPS):
            return mavlink.MAV_RESULT_DENIED
        if custom_mode != self.custom_mode:
            self.custom_mode = custom_mode
            self.failsafe = False
            send(statustext(mavlink.MAV_SEVERITY_INFO, f"mode {custom_mode}{' GUIDED_NOGPS' if custom_mode == GUIDED_NOGPS else ''}"))
        return mavlink.MAV_RESULT_ACCEPTED

    # -- outgoing --------------------------------------------------------------------

    def heartbeat(self):
        base = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (mavlink.MAV_MODE_FLAG_SAFETY_ARMED if self.armed else 0)
        status = mavlink.MAV_STATE_ACTIVE if self.armed else mavlink.MAV_STATE_STANDBY
        return mavlink.MAVLink_heartbeat_message(mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA,
                                                 base, self.custom_mode, status, 3)


def level_attitude(current: np.ndarray) -> np.ndarray:
    """Level attitude with the heading of ``current`` (what the failsafe holds)."""
    nose = current[:, 0] - current[2, 0] * E3
    norm = np.linalg.norm(nose)
    nose = np.array([1.0, 0.0, 0.0]) if norm < 1e-6 else nose / norm
    return np.column_stack([nose, np.cross(E3, nose), E3])


def _param_name(raw) -> str:
    if isinstance(raw, bytes):
        raw = raw.decode(errors="replace")
    return raw.rstrip("\x00")


def _param_value(name: str, value: float, index: int, count: int):
    return mavlink.MAVLink_param_value_message(name.encode()[:16], float(value), mavlink.MAV_PARAM_TYPE_REAL32, count, index)
