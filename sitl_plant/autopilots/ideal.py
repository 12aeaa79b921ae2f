"""The ``ideal`` profile: the paper's attitude law (Mi) at 52 rad/s behind an ArduPilot-like MAVLink face.

What every earlier result of this project was measured against, kept as it was: no
real autopilot is this fast or this lenient (see :mod:`.ardupilot` and :mod:`.px4` for
those). Rules: arming is always accepted, in any mode, without checks, and so is a
disarm in flight; custom modes 0, 4, 5, 6, 9 and 20 are accepted (``DO_SET_MODE`` with
the custom-mode flag, or ``SET_MODE``); a SET_ATTITUDE_TARGET is used only when armed
and in GUIDED_NOGPS (20), and dropped (counted by reason) when not finite, with the
throttle-ignore bit, with some but not all rate-ignore bits, a quaternion off unit
length by more than 1e-3, or thrust outside [0, 1]. Without a valid setpoint for
``setpoint_timeout_s`` the vehicle levels, keeps its heading and a hover thrust, and
takes setpoints again when they resume. The thrust is always thrust (through the
vehicle's ``thrust_expo`` curve); any parameter name is accepted.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from protocol.geometry import quaternion_to_rotation, rotation_to_quaternion
from protocol.mavlink_link import (
    ALL_RATES, GUIDED_NOGPS, IGNORE_ATTITUDE, IGNORE_THROTTLE, QUATERNION_UNIT_TOLERANCE, mavlink, statustext,
)
from protocol.system import System, normalized_from_thrust

from .base import (
    ATTITUDE_QUATERNION_ID, ATTITUDE_TARGET_ID, EKF_STATUS_REPORT_ID, HEARTBEAT_ID, LOCAL_POSITION_NED_ID, SYS_STATUS_ID,
    SYSTEM_TIME_ID, Autopilot, Fleet, Setpoint, param_name, param_value,
)
from .ideal_law import compiled_moment
from .rotations import level_attitude
from ..clock import BootClock

MODES = (0, 4, 5, 6, 9, GUIDED_NOGPS)

# What the inner loop flies (IdealFleet.demand["mode"]).
OFF, TRACK, LEVEL = 0, 1, 2


class IdealAutopilot(Autopilot):
    profile = "ideal"

    def __init__(self, index: int, system_id: int, clock: BootClock, telemetry_rate_hz: float,
                 setpoint_timeout_s: float, fleet_row):
        super().__init__(index, system_id, clock, telemetry_rate_hz)
        self.setpoint_timeout_s = setpoint_timeout_s
        self.row = fleet_row  # this vehicle's record in IdealFleet.demand
        self._armed = False
        self._mode = 0
        self.last_valid_setpoint_s = -math.inf
        self.armed_at_s = math.inf
        self.failsafe = False
        self.params = {"GUID_OPTIONS": 8.0, "GUID_TIMEOUT": float(setpoint_timeout_s),
                       "SYSID_THISMAV": float(system_id)}
        self._publish()

    def default_intervals(self, telemetry_rate_hz: float) -> dict[int, int]:
        telemetry = int(round(1e6 / telemetry_rate_hz))
        return {HEARTBEAT_ID: 1_000_000, SYS_STATUS_ID: 1_000_000, ATTITUDE_QUATERNION_ID: telemetry,
                LOCAL_POSITION_NED_ID: telemetry, ATTITUDE_TARGET_ID: 100_000, SYSTEM_TIME_ID: 1_000_000,
                EKF_STATUS_REPORT_ID: -1}  # sent when asked for, as ArduPilot does

    @property
    def armed(self) -> bool:
        return self._armed

    @property
    def custom_mode(self) -> int:
        return self._mode

    @property
    def in_guided(self) -> bool:
        return self._mode == GUIDED_NOGPS

    @property
    def ready_to_fly(self) -> bool:
        """Armed, in mode, and holding a setpoint that arrived since arming and has not timed out."""
        return (self._armed and self.in_guided and not self.failsafe and self.setpoint is not None
                and self.last_valid_setpoint_s >= self.armed_at_s)

    def _publish(self) -> None:
        """What the inner loop flies now."""
        row = self.row
        if not self._armed:
            row["mode"] = OFF
        elif self.failsafe or self.setpoint is None or not self.in_guided:
            row["mode"] = LEVEL
        else:
            sp = self.setpoint
            row["mode"] = TRACK
            row["R_c"] = sp.attitude
            row["Omega_c"] = 0.0 if sp.type_mask & ALL_RATES == ALL_RATES else sp.body_rate
            row["throttle"] = sp.throttle
            row["hold_attitude"] = 1 if sp.type_mask & IGNORE_ATTITUDE else 0

    # -- timers ------------------------------------------------------------------------

    def update(self, now_s: float, send) -> None:
        if self._armed and self.in_guided and not self.failsafe and self.setpoint is not None:
            if now_s - self.last_valid_setpoint_s > self.setpoint_timeout_s:
                self.failsafe = True
                self.timeouts += 1
                self._publish()
                send(statustext(mavlink.MAV_SEVERITY_WARNING, "setpoint timeout: levelling, hover thrust"))

    # -- messages ----------------------------------------------------------------------

    def handle(self, msg, now_s: float, reply) -> None:
        kind = msg.get_type()
        if kind == "SET_ATTITUDE_TARGET":
            self._attitude_target(msg, now_s, reply)
        elif kind == "COMMAND_LONG":
            reply(mavlink.MAVLink_command_ack_message(msg.command, self._command(msg, now_s, reply), 0, 0,
                                                      msg.get_srcSystem(), msg.get_srcComponent()))
        elif kind == "SET_MODE":
            self._set_mode(int(msg.custom_mode), reply)
        elif kind == "TIMESYNC":
            self.answer_timesync(msg, now_s, reply)
        elif kind == "PARAM_REQUEST_LIST":
            for i, (name, value) in enumerate(self.params.items()):
                reply(param_value(name, value, i, len(self.params)))
        elif kind == "PARAM_REQUEST_READ":
            name = param_name(msg.param_id)
            if name in self.params:
                reply(param_value(name, self.params[name], list(self.params).index(name), len(self.params)))
        elif kind == "PARAM_SET":
            name = param_name(msg.param_id)
            if math.isfinite(msg.param_value):
                self.params[name] = float(msg.param_value)
                if name == "GUID_TIMEOUT" and msg.param_value > 0:
                    self.setpoint_timeout_s = float(msg.param_value)
            index = list(self.params).index(name) if name in self.params else 0
            reply(param_value(name, self.params.get(name, 0.0), index, len(self.params)))

    def _attitude_target(self, msg, now_s: float, reply) -> None:
        if not self._armed:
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
            reply(statustext(mavlink.MAV_SEVERITY_NOTICE, "setpoints resumed"))
        self._publish()

    def _command(self, msg, now_s: float, reply) -> int:
        cmd = msg.command
        values = [msg.param1, msg.param2, msg.param3, msg.param4, msg.param5, msg.param6, msg.param7]
        if cmd == mavlink.MAV_CMD_COMPONENT_ARM_DISARM:
            if not math.isfinite(msg.param1):
                return mavlink.MAV_RESULT_DENIED
            arm = msg.param1 > 0.5
            if arm != self._armed:
                self._armed = arm
                self.armed_at_s = now_s if arm else math.inf
                self.failsafe = False
                self._publish()
                reply(statustext(mavlink.MAV_SEVERITY_INFO, "Arming motors" if arm else "Disarming motors"))
            return mavlink.MAV_RESULT_ACCEPTED
        if cmd == mavlink.MAV_CMD_DO_SET_MODE:
            if (not (math.isfinite(msg.param1) and math.isfinite(msg.param2))
                    or not int(msg.param1) & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED):
                return mavlink.MAV_RESULT_DENIED
            return self._set_mode(int(msg.param2), reply)
        if cmd == mavlink.MAV_CMD_SET_MESSAGE_INTERVAL:
            if not all(math.isfinite(v) for v in values[:2]):
                return mavlink.MAV_RESULT_DENIED
            message_id, interval = int(msg.param1), msg.param2
            if message_id not in self.intervals_us:
                return mavlink.MAV_RESULT_UNSUPPORTED
            # -1 disables, 0 restores the default, > 0 sets the interval in us.
            self.intervals_us[message_id] = (-1 if interval < 0 else int(interval) if interval > 0
                                             else self.default_intervals_us[message_id])
            return mavlink.MAV_RESULT_ACCEPTED
        if cmd == mavlink.MAV_CMD_REQUEST_MESSAGE:  # as ArduPilot answers it (its HEARTBEAT is ArduPilot's)
            return self.request_message_as_ardupilot(msg.param1)
        if cmd == mavlink.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES:
            return mavlink.MAV_RESULT_ACCEPTED
        return mavlink.MAV_RESULT_UNSUPPORTED

    def _set_mode(self, custom_mode: int, reply) -> int:
        if custom_mode not in MODES:
            return mavlink.MAV_RESULT_DENIED
        if custom_mode != self._mode:
            self._mode = custom_mode
            self.failsafe = False
            self._publish()
            reply(statustext(mavlink.MAV_SEVERITY_INFO,
                             f"mode {custom_mode}{' GUIDED_NOGPS' if custom_mode == GUIDED_NOGPS else ''}"))
        return mavlink.MAV_RESULT_ACCEPTED

    # -- outgoing ----------------------------------------------------------------------

    def heartbeat(self):
        base = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (mavlink.MAV_MODE_FLAG_SAFETY_ARMED if self._armed else 0)
        status = mavlink.MAV_STATE_ACTIVE if self._armed else mavlink.MAV_STATE_STANDBY
        return mavlink.MAVLink_heartbeat_message(mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA,
                                                 base, self._mode, status, 3)

    def attitude_target(self, boot_ms: int):
        sp = self.setpoint
        if sp is None or not self._armed:
            return None
        return mavlink.MAVLink_attitude_target_message(boot_ms, sp.type_mask, list(rotation_to_quaternion(sp.attitude)),
                                                       *sp.body_rate, sp.throttle)


DEMAND = np.dtype([
    ("mode", np.int64), ("R_c", np.float64, (3, 3)), ("Omega_c", np.float64, 3), ("throttle", np.float64),
    ("hold_attitude", np.int64),
    ("k_R", np.float64), ("k_Omega", np.float64), ("J", np.float64, (3, 3)), ("max_moment", np.float64, 3),
    ("max_thrust", np.float64), ("expo", np.float64), ("hover_throttle", np.float64),
], align=True)


@njit(cache=True)
def _forces(demand, indices, R, Om, thrust, moment):
    """The (Mi) law and thrust curve of every ideal vehicle (see :mod:`.ideal_law`)."""
    out = np.empty(3)
    R_c = np.empty((3, 3))
    rate = np.empty(3)
    for k in range(indices.shape[0]):
        d = demand[k]
        i = indices[k]
        if d.mode == OFF:
            thrust[i] = 0.0
            moment[i, 0] = 0.0
            moment[i, 1] = 0.0
            moment[i, 2] = 0.0
            continue
        if d.mode == LEVEL:
            R_c[:, :] = level_attitude(R[i])
            rate[:] = 0.0
            u = d.hover_throttle
        else:
            if d.hold_attitude:
                R_c[:, :] = R[i]
            else:
                R_c[:, :] = d.R_c
            rate[:] = d.Omega_c
            u = d.throttle
        compiled_moment(R[i], Om[i], R_c, rate, d.J, d.k_R, d.k_Omega, d.max_moment, out)
        moment[i, 0] = out[0]
        moment[i, 1] = out[1]
        moment[i, 2] = out[2]
        u = min(max(u, 0.0), 1.0)
        thrust[i] = d.max_thrust * ((1.0 - d.expo) * u + d.expo * u * u)


class IdealFleet(Fleet):
    def __init__(self, system: System, indices: list[int], clocks, telemetry_rate_hz: float, setpoint_timeout_s: float):
        self.demand = np.zeros(len(indices), DEMAND)
        g = system.attitude_gains
        hover = system.total_mass * system.gravity / system.n
        for k, i in enumerate(indices):
            row = self.demand[k]
            row["k_R"], row["k_Omega"] = g.attitude_gain, g.rate_gain
            row["J"], row["max_moment"] = system.vehicle_inertia[i], system.max_moment[i]
            row["max_thrust"], row["expo"] = system.max_thrust[i], system.thrust_expo[i]
            # the failsafe's open-loop hover thrust: the vehicle's share of the whole system's weight
            row["hover_throttle"] = float(normalized_from_thrust(system, np.full(system.n, hover))[i])
        super().__init__([IdealAutopilot(i, int(system.vehicle_ids[i]), clocks[i], telemetry_rate_hz, setpoint_timeout_s,
                                         self.demand[k]) for k, i in enumerate(indices)])

    def forces(self, state_arrays, vehicle_position, vehicle_velocity, dt, thrust, moment) -> None:
        _forces(self.demand, self.indices, state_arrays[6], state_arrays[7], thrust, moment)
