"""What the plant asks of every emulated autopilot, and the MAVLink plumbing they share.

An autopilot here is two halves:

* a per-vehicle object (this class and its profiles) that handles the MAVLink a ground
  station sends, keeps modes, arming and timers, answers as the real firmware does,
  and writes what its inner loop should fly into its row of the fleet's arrays;
* a :class:`Fleet` per profile, whose compiled kernel runs every vehicle's inner loop of
  that profile once per physics step and returns each vehicle's thrust (N) and moment
  (N m, body), which the plant's model integrates.

The plant (:mod:`sitl_plant.server`) only schedules and routes: it calls
:meth:`Autopilot.handle` for each message addressed to the vehicle, :meth:`Autopilot.update`
once per telemetry tick, and each fleet's :meth:`Fleet.forces` every physics step.
"""

from __future__ import annotations

import math
from collections import Counter
from dataclasses import dataclass

import numpy as np

from protocol.mavlink_link import mavlink

from ..clock import BootClock

HEARTBEAT_ID = mavlink.MAVLINK_MSG_ID_HEARTBEAT
SYS_STATUS_ID = mavlink.MAVLINK_MSG_ID_SYS_STATUS
ATTITUDE_QUATERNION_ID = mavlink.MAVLINK_MSG_ID_ATTITUDE_QUATERNION
LOCAL_POSITION_NED_ID = mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED
ATTITUDE_TARGET_ID = mavlink.MAVLINK_MSG_ID_ATTITUDE_TARGET
SYSTEM_TIME_ID = mavlink.MAVLINK_MSG_ID_SYSTEM_TIME
EKF_STATUS_REPORT_ID = mavlink.MAVLINK_MSG_ID_EKF_STATUS_REPORT
STREAMED = (HEARTBEAT_ID, SYS_STATUS_ID, ATTITUDE_QUATERNION_ID, LOCAL_POSITION_NED_ID, ATTITUDE_TARGET_ID,
            SYSTEM_TIME_ID, EKF_STATUS_REPORT_ID)
# An estimator that has everything: an emulated autopilot's estimate is the plant's truth
# (ArduPilot's NavEKF3_core::send_status_report with GPS fused: attitude, velocities, relative and
# absolute position, predicted positions; not constant-position mode).
EKF_ALL_GOOD = (mavlink.EKF_ATTITUDE | mavlink.EKF_VELOCITY_HORIZ | mavlink.EKF_VELOCITY_VERT | mavlink.EKF_POS_HORIZ_REL
                | mavlink.EKF_POS_HORIZ_ABS | mavlink.EKF_POS_VERT_ABS | mavlink.EKF_PRED_POS_HORIZ_REL
                | mavlink.EKF_PRED_POS_HORIZ_ABS)


@dataclass
class Setpoint:
    """The last SET_ATTITUDE_TARGET a vehicle accepted (echoed as ATTITUDE_TARGET; timed for latency)."""

    attitude: np.ndarray  # (3, 3) body FRD to NED
    body_rate: np.ndarray  # (3,) rad/s
    throttle: float  # the thrust field as sent
    time_boot_ms: int  # its stamp: the state time it answers, on this vehicle's clock
    type_mask: int = 0


class Autopilot:
    """One vehicle's autopilot, as the plant sees it (the profiles fill in the rules)."""

    profile = "base"

    def __init__(self, index: int, system_id: int, clock: BootClock, telemetry_rate_hz: float):
        self.index = index  # 0-based, in the system description's order
        self.system_id = system_id
        self.clock = clock
        self.gcs_address: tuple | None = None  # who talks to us; telemetry goes there
        self.accepted = 0  # setpoints taken
        self.rejected: Counter = Counter()  # setpoints refused, by reason
        self.timeouts = 0  # setpoint failsafes entered
        self.setpoint: Setpoint | None = None
        self.default_intervals_us = self.default_intervals(telemetry_rate_hz)
        self.intervals_us = dict(self.default_intervals_us)
        self.requested: set[int] = set()  # message ids asked for once (MAV_CMD_REQUEST_MESSAGE), sent at the next tick

    # -- what the plant reads ----------------------------------------------------------

    @property
    def armed(self) -> bool:
        raise NotImplementedError

    @property
    def ready_to_fly(self) -> bool:
        """The stand lets go of the system once every vehicle is ready: armed, in a mode that flies
        the ground station's setpoints, receiving them, motors spooled up."""
        raise NotImplementedError

    @property
    def custom_mode(self) -> int:
        raise NotImplementedError

    def default_intervals(self, telemetry_rate_hz: float) -> dict[int, int]:
        """Streams sent unasked, message id -> interval in us (SET_MESSAGE_INTERVAL changes them)."""
        raise NotImplementedError

    def heartbeat(self):
        raise NotImplementedError

    def attitude_target(self, boot_ms: int):
        """The ATTITUDE_TARGET echo of the setpoint in force, or None."""
        return None

    def ekf_status_report(self):
        """EKF_STATUS_REPORT, when asked for (SET_MESSAGE_INTERVAL): every estimate good, variances 0."""
        return mavlink.MAVLink_ekf_status_report_message(EKF_ALL_GOOD, 0.0, 0.0, 0.0, 0.0, 0.0)

    def report(self) -> dict:
        """Counters for the plant's stats file."""
        return {"id": self.system_id, "profile": self.profile, "clock_offset_s": self.clock.offset_s,
                "clock_drift": self.clock.drift, "armed": self.armed, "mode": self.custom_mode,
                "setpoints_accepted": self.accepted, "setpoints_rejected": dict(self.rejected),
                "setpoint_timeouts": self.timeouts}

    # -- what the plant calls ----------------------------------------------------------

    def addressed_to_us(self, msg) -> bool:
        """Messages with a target system are for us if it is ours or broadcast (0)."""
        target = getattr(msg, "target_system", None)
        return target is None or target in (0, self.system_id)

    def handle(self, msg, now_s: float, reply) -> None:
        """React to one message addressed to us; ``reply(message)`` answers its sender."""
        raise NotImplementedError

    def update(self, now_s: float, send) -> None:
        """Timers, once per telemetry tick: setpoint timeouts, failsafes, auto-disarm."""

    # -- shared handlers ---------------------------------------------------------------

    def answer_timesync(self, msg, now_s: float, reply) -> None:
        """A TIMESYNC request (``tc1 == 0``) is answered at once with our clock in ns and its ``ts1``
        (ArduPilot ``GCS_MAVLINK::handle_timesync``, PX4 ``MavlinkTimesync::handle_message``)."""
        if msg.tc1 == 0:
            reply(mavlink.MAVLink_timesync_message(self.clock.boot_us(now_s) * 1000, msg.ts1))

    def request_message(self, message_id: int | None) -> bool:
        """MAV_CMD_REQUEST_MESSAGE, its ``param1`` read as the profile's firmware reads it (None: not a
        number it can read): one of the plant's messages (``STREAMED``) goes out once at the next
        telemetry tick, whatever its stream's interval, and the stream keeps its schedule; False for an
        id this emulator has no message for. ArduPilot queues it for its next send
        (``GCS_MAVLINK::handle_command_request_message``, GCS_Common.cpp: ``send_message(id)``, FAILED for
        an id with no ``ap_message``); PX4 has the message's stream send it
        (``MavlinkReceiver::handle_request_message_command``, mavlink_receiver.cpp: DENIED with no stream).
        The real firmwares know many more messages than these seven."""
        if message_id is None or message_id not in STREAMED:
            return False
        self.requested.add(message_id)
        return True

    def request_message_as_ardupilot(self, param1: float) -> int:
        """MAV_CMD_REQUEST_MESSAGE's result as ArduPilot gives it (``GCS_MAVLINK::handle_command_request_message``):
        ``param1`` cast as ``(uint32_t)packet.param1``, ACCEPTED, or FAILED for an id with no message."""
        return mavlink.MAV_RESULT_ACCEPTED if self.request_message(truncated_id(param1)) else mavlink.MAV_RESULT_FAILED

    def _reject(self, reason: str) -> None:
        self.rejected[reason] += 1


def truncated_id(value: float) -> int | None:
    """A float parameter as ArduPilot casts it to an id, ``(uint32_t)packet.param1``: toward zero; None
    where C leaves the cast undefined (NaN, infinite, negative, too large)."""
    return int(value) if math.isfinite(value) and 0 <= value < 2**32 else None


def rounded_id(value: float) -> int | None:
    """A float parameter as PX4 reads a message id, ``(uint16_t)roundf(param1)``: to the nearest, halves
    away from zero; None where the cast is undefined."""
    if not math.isfinite(value):
        return None
    nearest = math.floor(abs(value) + 0.5) * (1 if value >= 0 else -1)
    return nearest if 0 <= nearest < 2**16 else None


def finite(*values) -> bool:
    return all(math.isfinite(v) for v in values)


def param_name(raw) -> str:
    if isinstance(raw, bytes):
        raw = raw.decode(errors="replace")
    return raw.rstrip("\x00")


def param_value(name: str, value: float, index: int, count: int, param_type=mavlink.MAV_PARAM_TYPE_REAL32):
    return mavlink.MAVLink_param_value_message(name.encode()[:16], float(value), param_type, count, index)


class Fleet:
    """The vehicles of one profile, their inner loops run together by a compiled kernel."""

    def __init__(self, autopilots: list[Autopilot]):
        self.autopilots = autopilots
        self.indices = np.array([a.index for a in autopilots], dtype=np.int64)
        # Vehicles of one profile usually sit side by side: then their rows are views, not copies.
        consecutive = np.array_equal(self.indices, np.arange(self.indices[0], self.indices[0] + len(self.indices)))
        self.rows = slice(int(self.indices[0]), int(self.indices[-1]) + 1) if consecutive else self.indices

    def forces(self, state_arrays, vehicle_position, vehicle_velocity, dt: float, thrust, moment) -> None:
        """One physics step of ``dt`` s of every vehicle's inner loop: write its thrust (N) and moment
        (N m, body) into ``thrust[indices]``, ``moment[indices]``."""
        raise NotImplementedError

    def warm_up(self, state_arrays, vehicle_position, vehicle_velocity, dt: float) -> None:
        """Compile (or load from numba's cache) the kernels now, on copies: nothing of ours changes."""
        saved = {name: value.copy() for name, value in vars(self).items() if isinstance(value, np.ndarray)}
        n = state_arrays[7].shape[0]
        self.forces(state_arrays, vehicle_position, vehicle_velocity, dt, np.zeros(n), np.zeros((n, 3)))
        for name, value in saved.items():
            getattr(self, name)[...] = value
