"""The ``ardupilot`` profile: ArduCopter as it really behaves toward a ground station in GUIDED modes.

Modelled on ArduPilot master 90700977c5 (the source of ``../shared/ardupilot/arducopter``);
the handlers name the firmware function they follow. The inner loop is
:mod:`.ardupilot_kernel`. In short:

* SET_ATTITUDE_TARGET (``GCS_MAVLINK_Copter::handle_message_set_attitude_target``) is used
  in GUIDED (4) and GUIDED_NOGPS (20) only, armed or not, and silently ignored in any other
  mode. The throttle-ignore bit, a quaternion with ``|q|^2`` off 1 by 1e-3 or more, or some but
  not all rate-ignore bits make it ``mode_guided.init(true)``: dropped, and the timeout clock
  is not refreshed. ``thrust`` is thrust in [-1, 1] with ``GUID_OPTIONS`` bit 3, a climb rate
  otherwise (0.5 holds; up to WPNAV_SPEED_UP above, WPNAV_SPEED_DN below).
  ``ModeGuided::set_angle`` stores it; ``angle_control_run`` flies it.
* ``GUID_TIMEOUT`` (3 s) without a setpoint (``ModeGuided::angle_control_run``): level at the
  target's heading, no rates, climb rate 0 on the altitude controller (thrust mode dropped);
  the vehicle stays in the mode and takes the next valid setpoint. Nothing is said.
* Arming (``GCS_MAVLINK::handle_command_component_arm_disarm``, ``AP_Arming_Copter``):
  ``param1`` 1 arms, 0 disarms, anything else is UNSUPPORTED; a mode that is not armable
  (AUTO, RTL, LAND, ...) is FAILED with ``Arm: <mode> mode not armable``; the motors stay
  shut down for 2 s after arming (ARMING_DELAY_SEC) and spool up over MOT_SPOOL_TIME once a
  positive thrust or climb rate is asked. A disarm is FAILED, with no text, unless the land
  detector says landed or ``param2`` is 21196. Landed at ground idle for DISARM_DELAY (10 s),
  the vehicle disarms itself.
* Modes (``Copter::set_mode``, ``GCS_MAVLINK::_set_mode_common``): DO_SET_MODE needs the
  custom-mode flag (else DENIED); an unknown number is FAILED (``No such mode N``); SET_MODE
  does the same with no ACK. Modes other than GUIDED/GUIDED_NOGPS are emulated as level
  altitude hold (none of their navigation is).
* Parameters (``GCS_Param.cpp``): names are case-insensitive; an unknown name, NaN or inf
  gets no answer at all; PARAM_SET is echoed with index 65535.
* Streams: only HEARTBEAT (1 Hz) unless asked (Copter's SRn_* rates default to 0,
  ``GCS_MAVLink_Parameters.cpp``); SET_MESSAGE_INTERVAL in whole ms, DENIED faster than
  the loop rate allows (``GCS_MAVLINK::set_message_interval``, ``cap_message_interval``).
  MAV_CMD_REQUEST_MESSAGE sends the message once at the next send, ACCEPTED; FAILED for an id
  with no message (``GCS_MAVLINK::handle_command_request_message``).
* HEARTBEAT (``GCS_MAVLINK_Copter::base_mode``): QUADROTOR, ARDUPILOTMEGA, base_mode
  STABILIZE|MANUAL_INPUT|CUSTOM (|GUIDED on the ground) (|ARMED), system_status STANDBY
  while landed, ACTIVE flying.

Unlike the real firmware, non-finite body rates are refused here (ArduPilot passes them
to its controller unchecked) so that they cannot reach the simulation's integrator.
"""

from __future__ import annotations

import math

import numpy as np

from protocol.airframe import FRAMES
from protocol.geometry import quaternion_to_rotation
from protocol.mavlink_link import (
    ALL_RATES, FORCE_ARM_MAGIC, IGNORE_ATTITUDE, IGNORE_THROTTLE, mavlink, statustext,
)

from . import ardupilot_kernel as k
from .base import HEARTBEAT_ID, STREAMED, Autopilot, Fleet, Setpoint, param_name, param_value
from . import rotations
from ..clock import BootClock
from ..motors import AIRFRAME, MAX_ROTORS, airframe_record, rotor_forces

# ArduCopter's own defaults for what the kernel models (the values a vehicle ships with; SITL's
# Tools/autotest/default_params/copter.parm changes a few: see bench/ardupilot_step.py).
DEFAULTS = {
    "SCHED_LOOP_RATE": 400, "INS_GYRO_FILTER": 20,
    "ATC_INPUT_TC": 0.15, "ATC_RATE_FF_ENAB": 1, "ATC_ACCEL_R_MAX": 110000, "ATC_ACCEL_P_MAX": 110000,
    "ATC_ACCEL_Y_MAX": 27000, "ATC_RATE_R_MAX": 0, "ATC_RATE_P_MAX": 0, "ATC_RATE_Y_MAX": 0,
    "ATC_ANG_RLL_P": 4.5, "ATC_ANG_PIT_P": 4.5, "ATC_ANG_YAW_P": 4.5,
    "ATC_ANGLE_BOOST": 1, "ATC_THR_MIX_MIN": 0.1, "ATC_THR_MIX_MAX": 0.5,
    "ATC_RAT_RLL_P": 0.135, "ATC_RAT_RLL_I": 0.135, "ATC_RAT_RLL_D": 0.0036, "ATC_RAT_RLL_FF": 0.0,
    "ATC_RAT_RLL_IMAX": 0.5, "ATC_RAT_RLL_FLTT": 20, "ATC_RAT_RLL_FLTE": 0, "ATC_RAT_RLL_FLTD": 20,
    "ATC_RAT_PIT_P": 0.135, "ATC_RAT_PIT_I": 0.135, "ATC_RAT_PIT_D": 0.0036, "ATC_RAT_PIT_FF": 0.0,
    "ATC_RAT_PIT_IMAX": 0.5, "ATC_RAT_PIT_FLTT": 20, "ATC_RAT_PIT_FLTE": 0, "ATC_RAT_PIT_FLTD": 20,
    "ATC_RAT_YAW_P": 0.18, "ATC_RAT_YAW_I": 0.018, "ATC_RAT_YAW_D": 0.0, "ATC_RAT_YAW_FF": 0.0,
    "ATC_RAT_YAW_IMAX": 0.5, "ATC_RAT_YAW_FLTT": 20, "ATC_RAT_YAW_FLTE": 2.5, "ATC_RAT_YAW_FLTD": 20,
    "MOT_YAW_HEADROOM": 200, "MOT_THST_EXPO": 0.65, "MOT_SPIN_MIN": 0.15, "MOT_SPIN_MAX": 0.95,
    "MOT_SPIN_ARM": 0.10, "MOT_THST_HOVER": 0.35, "MOT_HOVER_LEARN": 2, "MOT_SPOOL_TIME": 0.5,
    "MOT_BAT_VOLT_MAX": 0.0, "MOT_BAT_VOLT_MIN": 0.0, "PILOT_THR_FILT": 0.0,
    "PSC_POSZ_P": 1.0, "PSC_VELZ_P": 5.0, "PSC_VELZ_FLTE": 5.0, "PSC_ACCZ_P": 0.5, "PSC_ACCZ_I": 1.0,
    "PSC_ACCZ_IMAX": 800.0, "PSC_ACCZ_FLTE": 20.0, "PSC_JERK_Z": 5.0,
    "WPNAV_SPEED_UP": 250.0, "WPNAV_SPEED_DN": 150.0, "WPNAV_ACCEL_Z": 100.0,
    # read by the GCS-facing rules here, not by the kernel
    "GUID_OPTIONS": 0, "GUID_TIMEOUT": 3.0, "DISARM_DELAY": 10, "FRAME_CLASS": 1, "FRAME_TYPE": 1,
    "ARMING_CHECK": 1, "MAV_SYSID": 1, "MAV_GCS_SYSID": 255, "MAV_OPTIONS": 0,
}
# Stored as integers (PARAM_VALUE type), and a set rounds the value (AP_Param casts it).
INTEGER_PARAMS = {
    "SCHED_LOOP_RATE", "ATC_RATE_FF_ENAB", "ATC_ANGLE_BOOST", "MOT_HOVER_LEARN", "GUID_OPTIONS", "DISARM_DELAY",
    "FRAME_CLASS", "FRAME_TYPE", "ARMING_CHECK", "MAV_SYSID", "MAV_GCS_SYSID", "MAV_OPTIONS", "MOT_YAW_HEADROOM",
}
THRUST_AS_THRUST = 8  # GUID_OPTIONS bit 3 (mode.h ModeGuided::Option::SetAttitudeTarget_ThrustAsThrust)

# ArduCopter/mode.h Mode::Number
MODE_NAMES = {0: "STABILIZE", 1: "ACRO", 2: "ALT_HOLD", 3: "AUTO", 4: "GUIDED", 5: "LOITER", 6: "RTL", 7: "CIRCLE",
              9: "LAND", 11: "DRIFT", 13: "SPORT", 14: "FLIP", 15: "AUTOTUNE", 16: "POSHOLD", 17: "BRAKE",
              18: "THROW", 19: "AVOID_ADSB", 20: "GUIDED_NOGPS", 21: "SMART_RTL", 22: "FLOWHOLD", 23: "FOLLOW",
              24: "ZIGZAG", 25: "SYSTEMID", 26: "AUTOROTATE", 27: "AUTO_RTL", 28: "TURTLE"}
GUIDED, GUIDED_NOGPS = 4, 20
NOT_ARMABLE = {3, 6, 9, 17, 21, 27}  # AUTO, RTL, LAND, BRAKE, SMART_RTL, AUTO_RTL: Mode::allows_arming() false
# Frame type -> rotor angles (AP_MotorsMatrix::setup_quad_matrix): FRAME_TYPE 0 plus, 1 X.
FRAME_TYPES = {0: "quad_plus", 1: "quad_x"}
TIMESYNC_REQUEST_S = 10.0  # GCS_MAVLINK::send_timesync: a request of its own every 10 s


def mixer_factors(frame: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Roll, pitch and yaw factors of ``AP_MotorsMatrix::add_motor`` normalised to 0.5 (``normalise_rpy_factors``)."""
    layout = FRAMES[frame]
    angles = np.radians([a for a, _ in layout])
    roll, pitch, yaw = -np.sin(angles), np.cos(angles), np.array([s for _, s in layout])
    return (0.5 * roll / np.abs(roll).max(), 0.5 * pitch / np.abs(pitch).max(), 0.5 * yaw / np.abs(yaw).max())


class ArduCopter(Autopilot):
    profile = "ardupilot"

    def __init__(self, index: int, system_id: int, clock: BootClock, telemetry_rate_hz: float, fleet, row: int,
                 overrides: dict):
        super().__init__(index, system_id, clock, telemetry_rate_hz)
        self.fleet, self.row = fleet, row
        self.params = dict(DEFAULTS)
        self.params["MAV_SYSID"] = system_id
        self._names = {name.upper(): name for name in self.params}
        for name, value in overrides.items():
            if name.upper() not in self._names:
                raise ValueError(f"vehicle {system_id}: ArduCopter has no parameter {name!r} that this emulation knows")
            self.params[self._names[name.upper()]] = float(value)
        self._mode = 0  # STABILIZE at boot
        self.angle_active = False  # ModeGuided's guided_mode == Angle
        self.update_time_s = -math.inf  # last valid setpoint (or the mode's start)
        self.timed_out = False
        self.ground_idle_for_s = 0.0
        self.next_timesync_s = TIMESYNC_REQUEST_S
        self.last_update_s = None
        self._apply_params()
        m = self.memory
        m["hover"] = self.params["MOT_THST_HOVER"]
        m["throttle_rpy_mix"] = self.params["ATC_THR_MIX_MIN"]
        m["land_complete"] = 1
        m["q_target"] = (1.0, 0.0, 0.0, 0.0)
        m["q_desired"] = (1.0, 0.0, 0.0, 0.0)
        m["mode"] = k.MODE_GROUND

    @property
    def memory(self):
        return self.fleet.memory[self.row]

    def _apply_params(self) -> None:
        p = self.fleet.params[self.row]
        for name in k.PARAM_NAMES:
            p[name] = self.params[name]
        roll, pitch, yaw = mixer_factors(FRAME_TYPES.get(int(self.params["FRAME_TYPE"]), "quad_x"))
        p["motors"] = len(roll)
        p["roll_factor"][:len(roll)], p["pitch_factor"][:len(roll)], p["yaw_factor"][:len(roll)] = roll, pitch, yaw

    def default_intervals(self, telemetry_rate_hz: float) -> dict[int, int]:
        return {HEARTBEAT_ID: 1_000_000}

    # -- state -------------------------------------------------------------------------

    @property
    def armed(self) -> bool:
        return bool(self.memory["armed"])

    @property
    def custom_mode(self) -> int:
        return self._mode

    @property
    def in_guided(self) -> bool:
        return self._mode in (GUIDED, GUIDED_NOGPS)

    @property
    def landed(self) -> bool:
        return bool(self.memory["land_complete"])

    @property
    def ready_to_fly(self) -> bool:
        """Flying the ground station's setpoints: in a guided mode's angle control, taken off."""
        return self.armed and self.in_guided and self.angle_active and not self.timed_out and not self.landed

    # -- timers ------------------------------------------------------------------------

    def update(self, now_s: float, send) -> None:
        dt = 0.0 if self.last_update_s is None else now_s - self.last_update_s
        self.last_update_s = now_s
        m = self.memory
        # ModeGuided::angle_control_run: the timeout (strictly longer than max(GUID_TIMEOUT, 0.1) s).
        if self.in_guided and self.angle_active and not self.timed_out:
            if now_s - self.update_time_s > max(self.params["GUID_TIMEOUT"], 0.1):
                self.timed_out = True
                self.timeouts += 1
                self._level_at_target_heading()
                m["climb_rate"] = 0.0
                if m["use_thrust"]:
                    m["use_thrust"] = 0
                    m["reset_u"] = 1
        # Copter::auto_disarm_check: landed at ground idle (no RC: throttle at zero) for DISARM_DELAY.
        if m["armed"] and m["land_complete"] and m["spool"] <= k.GROUND_IDLE and self.params["DISARM_DELAY"] > 0:
            self.ground_idle_for_s += dt
            if self.ground_idle_for_s >= self.params["DISARM_DELAY"]:
                self._disarm(send)
        else:
            self.ground_idle_for_s = 0.0
        if now_s >= self.next_timesync_s:  # GCS_MAVLINK::send_timesync
            self.next_timesync_s = now_s + TIMESYNC_REQUEST_S
            send(mavlink.MAVLink_timesync_message(0, self.clock.boot_us(now_s) * 1000 + self.system_id))

    def _level_at_target_heading(self) -> None:
        m = self.memory
        rotations.from_yaw(rotations.yaw(m["q_target"]), m["q_desired"])
        m["w_desired"] = 0.0

    # -- messages ----------------------------------------------------------------------

    def handle(self, msg, now_s: float, reply) -> None:
        kind = msg.get_type()
        if kind == "SET_ATTITUDE_TARGET":
            self._attitude_target(msg, now_s)
        elif kind == "COMMAND_LONG":
            result, text = self._command(msg, now_s)
            if text:
                reply(statustext(*text))
            reply(mavlink.MAVLink_command_ack_message(msg.command, result, 0, 0, msg.get_srcSystem(),
                                                      msg.get_srcComponent()))
        elif kind == "SET_MODE":
            if int(msg.base_mode) & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
                _, text = self._set_mode(int(msg.custom_mode), now_s)
                if text:
                    reply(statustext(*text))
        elif kind == "TIMESYNC":
            self.answer_timesync(msg, now_s, reply)
        elif kind == "PARAM_REQUEST_LIST":
            for i, name in enumerate(self.params):
                reply(self._param_value(name, i))
        elif kind == "PARAM_REQUEST_READ":
            name = self._names.get(param_name(msg.param_id).upper())
            if msg.param_index >= 0:
                names = list(self.params)
                name = names[msg.param_index] if msg.param_index < len(names) else None
            if name is not None:
                reply(self._param_value(name, msg.param_index))
        elif kind == "PARAM_SET":
            self._param_set(msg, reply)

    def _param_value(self, name: str, index: int):
        kind = mavlink.MAV_PARAM_TYPE_INT32 if name in INTEGER_PARAMS else mavlink.MAV_PARAM_TYPE_REAL32
        return param_value(name, self.params[name], index if index >= 0 else 65535, len(self.params), kind)

    def _param_set(self, msg, reply) -> None:
        """GCS_MAVLINK::handle_param_set: unknown, NaN or inf is ignored without a word."""
        name = self._names.get(param_name(msg.param_id).upper())
        value = float(msg.param_value)
        if name is None or not math.isfinite(value):
            return
        self.params[name] = float(round(value)) if name in INTEGER_PARAMS else value
        if name in k.PARAM_NAMES or name == "FRAME_TYPE":
            self._apply_params()
            if name == "MOT_THST_HOVER":
                self.memory["hover"] = self.params[name]
        reply(self._param_value(name, -1))

    def _attitude_target(self, msg, now_s: float) -> None:
        """GCS_MAVLINK_Copter::handle_message_set_attitude_target and ModeGuided::set_angle."""
        if not self.in_guided:
            return self._reject("not_in_guided_mode")
        mask = msg.type_mask
        values = list(msg.q) + [msg.body_roll_rate, msg.body_pitch_rate, msg.body_yaw_rate]
        if mask & IGNORE_THROTTLE:
            return self._drop("throttle_ignored")
        attitude_ignored = bool(mask & IGNORE_ATTITUDE)
        q = np.array(msg.q, dtype=float)
        if not attitude_ignored and not abs(float(q @ q) - 1.0) < 1e-3:
            return self._drop("quaternion_not_unit")
        rate_bits = mask & ALL_RATES
        if rate_bits not in (0, ALL_RATES):
            return self._drop("partial_rate_mask")
        if not all(math.isfinite(v) for v in values[4:]):
            return self._reject("not_finite")  # the firmware would take them: see the module docstring
        rates = np.array(values[4:7]) if rate_bits == 0 else np.zeros(3)
        use_thrust = bool(int(self.params["GUID_OPTIONS"]) & THRUST_AS_THRUST)
        thrust = msg.thrust
        if use_thrust:
            value = _constrain(thrust, -1.0, 1.0)
        else:
            t = _constrain(thrust, 0.0, 1.0)
            up, down = self.params["WPNAV_SPEED_UP"] * 0.01, self.params["WPNAV_SPEED_DN"] * 0.01
            value = 0.0 if t == 0.5 else (t - 0.5) * 2.0 * up if t > 0.5 else (0.5 - t) * 2.0 * -down
        m = self.memory
        if not self.angle_active:
            self._angle_control_start(now_s)
        elif bool(m["use_thrust"]) and not use_thrust:
            m["reset_u"] = 1
        if attitude_ignored:
            m["attitude_ignored"] = 1
        else:
            m["attitude_ignored"] = 0
            m["q_desired"] = q / np.linalg.norm(q)
        m["w_desired"] = rates
        m["use_thrust"] = int(use_thrust)
        m["thrust"] = value if use_thrust else 0.0
        m["climb_rate"] = 0.0 if use_thrust else value
        self.update_time_s = now_s
        self.timed_out = False
        self.accepted += 1
        attitude = np.eye(3) if attitude_ignored else quaternion_to_rotation(m["q_desired"])
        self.setpoint = Setpoint(attitude, rates, float(thrust), int(msg.time_boot_ms), int(mask))

    def _drop(self, reason: str) -> None:
        """``mode_guided.init(true)``: guided control falls back to its velocity hold; in GUIDED_NOGPS the
        angle controller keeps flying the old setpoint until GUID_TIMEOUT."""
        self._reject(reason)
        self.angle_active = False
        if self._mode == GUIDED:
            self.memory["mode"] = k.MODE_HOLD

    def _angle_control_start(self, now_s: float) -> None:
        """``ModeGuided::angle_control_start``: level at the target's heading, climb rate 0, clock restarted."""
        m = self.memory
        self.angle_active = True
        self._level_at_target_heading()
        m["climb_rate"] = 0.0
        m["mode"] = k.MODE_ANGLE
        self.update_time_s = now_s
        self.timed_out = False

    def _command(self, msg, now_s: float):
        """COMMAND_LONG: (MAV_RESULT, STATUSTEXT (severity, text) or None)."""
        cmd = msg.command
        if cmd == mavlink.MAV_CMD_COMPONENT_ARM_DISARM:
            return self._arm_disarm(msg, now_s)
        if cmd == mavlink.MAV_CMD_DO_SET_MODE:
            if not math.isfinite(msg.param1) or not int(msg.param1) & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
                return mavlink.MAV_RESULT_DENIED, None
            if not math.isfinite(msg.param2):
                return mavlink.MAV_RESULT_FAILED, None
            return self._set_mode(int(msg.param2), now_s)
        if cmd == mavlink.MAV_CMD_SET_MESSAGE_INTERVAL:
            return self._set_message_interval(msg), None
        if cmd == mavlink.MAV_CMD_REQUEST_MESSAGE:
            return self.request_message_as_ardupilot(msg.param1), None
        if cmd == mavlink.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES:
            return mavlink.MAV_RESULT_ACCEPTED, None
        return mavlink.MAV_RESULT_UNSUPPORTED, None

    def _arm_disarm(self, msg, now_s: float):
        """GCS_MAVLINK::handle_command_component_arm_disarm, AP_Arming_Copter::arm/disarm."""
        m = self.memory
        if msg.param1 == 1.0:
            if m["armed"]:
                return mavlink.MAV_RESULT_ACCEPTED, None
            checks = int(round(msg.param2)) not in (2989, FORCE_ARM_MAGIC) if math.isfinite(msg.param2) else True
            if checks and self._mode in NOT_ARMABLE:
                return mavlink.MAV_RESULT_FAILED, (mavlink.MAV_SEVERITY_CRITICAL,
                                                   f"Arm: {MODE_NAMES[self._mode].title()} mode not armable")
            m["armed"], m["armed_for_s"], m["auto_armed"] = 1, 0.0, 0
            return mavlink.MAV_RESULT_ACCEPTED, (mavlink.MAV_SEVERITY_INFO, "Arming motors")
        if msg.param1 == 0.0:
            if not m["armed"]:
                return mavlink.MAV_RESULT_ACCEPTED, None
            forced = math.isfinite(msg.param2) and int(round(msg.param2)) == FORCE_ARM_MAGIC
            if not forced and not m["land_complete"]:
                return mavlink.MAV_RESULT_FAILED, None
            self._disarm(None)
            return mavlink.MAV_RESULT_ACCEPTED, (mavlink.MAV_SEVERITY_INFO, "Disarming motors")
        return mavlink.MAV_RESULT_UNSUPPORTED, None

    def _disarm(self, send) -> None:
        m = self.memory
        m["armed"], m["land_complete"], m["auto_armed"] = 0, 1, 0
        if send is not None:
            send(statustext(mavlink.MAV_SEVERITY_INFO, "Disarming motors"))

    def _set_mode(self, number: int, now_s: float):
        """Copter::set_mode: (MAV_RESULT, STATUSTEXT or None)."""
        if number not in MODE_NAMES:
            return mavlink.MAV_RESULT_FAILED, (mavlink.MAV_SEVERITY_WARNING, f"No such mode {number}")
        if number == self._mode:
            return mavlink.MAV_RESULT_ACCEPTED, None
        self._mode = number
        self.angle_active = False
        if number == GUIDED_NOGPS:
            self._angle_control_start(now_s)  # ModeGuidedNoGPS::init
        else:
            self.memory["mode"] = k.MODE_HOLD
            self._level_at_target_heading()
            self.memory["climb_rate"] = 0.0
            self.memory["use_thrust"] = 0
        return mavlink.MAV_RESULT_ACCEPTED, None

    def _set_message_interval(self, msg) -> int:
        """GCS_MAVLINK::set_message_interval for the streams this emulation sends."""
        if not (math.isfinite(msg.param1) and math.isfinite(msg.param2)) or msg.param3 != 0:
            return mavlink.MAV_RESULT_DENIED
        message_id, interval_us = int(msg.param1), msg.param2
        if message_id not in STREAMED:
            return mavlink.MAV_RESULT_DENIED  # "No ap_message for mavlink id" (none this emulation sends)
        if interval_us == 0:
            self.intervals_us[message_id] = self.default_intervals_us.get(message_id, -1)
            return mavlink.MAV_RESULT_ACCEPTED
        if interval_us == -1:
            self.intervals_us[message_id] = -1
            return mavlink.MAV_RESULT_ACCEPTED
        if interval_us < 0:
            return mavlink.MAV_RESULT_DENIED
        interval_ms = 1 if interval_us < 1000 else min(int(interval_us / 1000), 60000)
        loop_period_us = int(1e6 / self.params["SCHED_LOOP_RATE"])
        if interval_ms * 800 < loop_period_us and loop_period_us // 800 > interval_ms:
            return mavlink.MAV_RESULT_DENIED  # "Requested rate for message ID %u too fast"
        self.intervals_us[message_id] = interval_ms * 1000
        return mavlink.MAV_RESULT_ACCEPTED

    # -- outgoing ----------------------------------------------------------------------

    def heartbeat(self):
        """GCS_MAVLINK_Copter::base_mode, vehicle_system_status."""
        base = (mavlink.MAV_MODE_FLAG_STABILIZE_ENABLED | mavlink.MAV_MODE_FLAG_MANUAL_INPUT_ENABLED
                | mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED)
        if self.landed:
            base |= mavlink.MAV_MODE_FLAG_GUIDED_ENABLED  # the NE position controller runs on the ground
        if self.armed:
            base |= mavlink.MAV_MODE_FLAG_SAFETY_ARMED
        status = mavlink.MAV_STATE_STANDBY if self.landed else mavlink.MAV_STATE_ACTIVE
        return mavlink.MAVLink_heartbeat_message(mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA,
                                                 base, self._mode, status, 3)

    def attitude_target(self, boot_ms: int):
        """The shaped attitude target, body-rate demand and throttle in force (GCS_MAVLINK::send_attitude_target)."""
        m = self.memory
        return mavlink.MAVLink_attitude_target_message(boot_ms, 0, [float(x) for x in m["q_target"]],
                                                       *(float(x) for x in m["ang_vel_body"]), float(m["throttle_in"]))

    def report(self) -> dict:
        return {**super().report(), "landed": self.landed, "spool_state": int(self.memory["spool"]),
                "hover_throttle": float(self.memory["hover"])}


def _constrain(value: float, low: float, high: float) -> float:
    """AP_Math ``constrain_float``: NaN becomes the middle of the range."""
    if math.isnan(value):
        return 0.5 * (low + high)
    return min(max(value, low), high)


class ArduCopterFleet(Fleet):
    """ArduCopter vehicles: their kernels and rotors, one compiled call each per physics step.

    indices : their places in the plant's vehicle order; system_ids, airframes (protocol Airframe),
    parameters (name -> value beyond DEFAULTS), clocks : per vehicle. ``environment`` sets what the
    vehicles measure of their surroundings (battery_voltage V, air_density_ratio).
    """

    def __init__(self, indices, system_ids, airframes, parameters, clocks, telemetry_rate_hz: float,
                 environment: dict | None = None):
        n = len(indices)
        self.params = np.zeros(n, k.PARAMS)
        self.memory = np.zeros(n, k.MEMORY)
        self.frames = np.zeros(n, AIRFRAME)
        self.rotor_command = np.zeros((n, MAX_ROTORS))
        self.actuator = np.zeros((n, MAX_ROTORS))
        self._thrust = np.zeros(n)
        self._moment = np.zeros((n, 3))
        env = {"battery_voltage": 12.6, "air_density_ratio": 1.0, **(environment or {})}
        for row in range(n):
            self.frames[row] = airframe_record(airframes[row])
            for name, value in env.items():
                self.params[row][name] = value
        super().__init__([ArduCopter(i, int(system_ids[row]), clocks[row], telemetry_rate_hz, self, row, parameters[row])
                          for row, i in enumerate(indices)])

    def forces(self, state_arrays, vehicle_position, vehicle_velocity, dt, thrust, moment) -> None:
        rows = self.rows
        k.step(self.params, self.memory, state_arrays[6][rows], state_arrays[7][rows], vehicle_position[rows],
               vehicle_velocity[rows], dt, self.actuator)
        rotor_forces(self.frames, self.rotor_command, self.actuator, dt, self._thrust, self._moment)
        thrust[rows] = self._thrust
        moment[rows] = self._moment
