"""The ``px4`` profile: a PX4 multicopter as it really behaves toward a ground station, OFFBOARD included.

Modelled on PX4-Autopilot main 02e73e3b6f (the source of ``../shared/px4``); the handlers name
the firmware function they follow. The inner loop is :mod:`.px4_kernel`. In short:

* Modes (``Commander::handle_command``, ``px4_custom_mode.h``): ``custom_mode`` is
  ``main << 16 | sub << 24``; DO_SET_MODE takes the custom flag, main mode in param2 and sub mode
  in param3, and is acknowledged twice: ACCEPTED at once by the MAVLink receiver, then by the
  commander with its own result. Any mode is accepted while disarmed; armed, OFFBOARD needs the
  offboard signal (else TEMPORARILY_REJECTED, "Switching to Offboard is currently not
  available"). An unsupported main mode is TEMPORARILY_REJECTED. The vehicle boots in AUTO_LOITER.
* The offboard signal (``offboardCheck.cpp``): any SET_ATTITUDE_TARGET that sets an attitude or
  body rates publishes ``offboard_control_mode``, in any mode and armed or not; the signal is
  lost COM_OF_LOSS_T (1 s) after the last one. Setpoints themselves are used only in OFFBOARD.
* Arming (``Commander::arm``): the preflight checks always run for a MAVLink command, forced or
  not; in OFFBOARD they need the offboard signal, and the manual modes need stick input (there
  is none), so the sequence is: stream setpoints, switch to OFFBOARD, arm. A refusal is
  TEMPORARILY_REJECTED with "Arming denied: Resolve system health failures first". ``param1``
  that does not round to 0 or 1 gets no ACK at all. A disarm is refused ("Disarming denied: not
  landed") unless the land detector says (maybe) landed or ``param2`` is 21196. Armed and never
  taken off for COM_SPOOLUP_TIME + COM_DISARM_PRFLT, or landed for COM_DISARM_LAND, it disarms.
* SET_ATTITUDE_TARGET (``MavlinkReceiver::handle_message_set_attitude_target``): target system
  *and* component must be ours or 0; bit 128 clear publishes the attitude setpoint (the
  quaternion as sent, normalised by the controller; only the yaw rate is used, as a world-z
  feed-forward, unless bit 4); bits 1 and 2 clear publish a rate setpoint as well, which the
  attitude controller replaces on its next cycle (so with ``type_mask`` 0 the commanded roll
  and pitch rates act until then, a few milliseconds at a time); thrust is ``-thrust`` along
  body z, not clamped. With the throttle-ignore bit the attitude setpoint keeps zero thrust.
* Offboard loss (:mod:`.px4_failsafe`, ``Failsafe::checkModeFallback``): COM_OF_LOSS_T after the
  last setpoint, armed in OFFBOARD, the action COM_OBL_RC_ACT selects (0-2 replaced by NAV_RCL_ACT,
  as there is never manual control here): Hold, Return, Land (flown by :mod:`.px4_navigator` and
  :mod:`.px4_position_kernel`, Return approximated as that module says), Disarm ("Disarmed by
  failsafe"), Terminate (motors off, nav_state TERMINATION for good), or none (NAV_RCL_ACT 0:
  OFFBOARD with the last setpoint). "Failsafe activated"; HEARTBEAT reports the nav_state flown.
  Once setpoints come again the vehicle is back in OFFBOARD by itself (the user's intention never
  changed), except after Terminate. The defaults (0, 2) give Return.
* Parameters (``MavlinkParametersManager``): PARAM_SET needs target_system = ours (not 0);
  an unknown name is answered with PARAM_ERROR (does not exist); a type other than INT32/REAL32
  is refused, and so is a type that differs from the parameter's; INT32 values travel
  byte-copied in the float field.
* STATUSTEXT only reaches a link that heard a ground station's HEARTBEAT in the last 2.5 s.
* Streams (the normal-mode GCS link, ``mavlink_main.cpp``): HEARTBEAT and SYS_STATUS 1 Hz,
  ATTITUDE_QUATERNION 10 Hz, LOCAL_POSITION_NED 1 Hz, ATTITUDE_TARGET 2 Hz.
  MAV_CMD_REQUEST_MESSAGE has the message's stream send it once, ACCEPTED; DENIED for an id with
  no stream (``MavlinkReceiver::handle_request_message_command``).

Unlike the real firmware, a non-finite quaternion, rate or thrust is refused here (PX4 does not
check them) so that it cannot reach the simulation's integrator.
"""

from __future__ import annotations

import math
import struct

import numpy as np

from protocol.geometry import quaternion_to_rotation
from protocol.mavlink_link import (
    FORCE_ARM_MAGIC, IGNORE_ATTITUDE, IGNORE_THROTTLE, PX4_MAIN_MODES, mavlink, px4_custom_mode,
    px4_main_mode, statustext_chunks,
)

from . import px4_kernel as k
from .px4_failsafe import TERMINATION, Action, nav_state, offboard_loss_action
from .px4_navigator import DEFAULTS as NAVIGATOR_DEFAULTS, HOLD, LAND, RETURN, Navigator
from .px4_navigator import INTEGER_PARAMS as NAVIGATOR_INTEGER_PARAMS
from .base import (
    ATTITUDE_QUATERNION_ID, ATTITUDE_TARGET_ID, HEARTBEAT_ID, LOCAL_POSITION_NED_ID, STREAMED, SYS_STATUS_ID,
    Autopilot, Fleet, Setpoint, param_name, param_value, rounded_id,
)
from ..clock import BootClock
from ..motors import AIRFRAME, MAX_ROTORS, airframe_record, rotor_forces

# px4_custom_mode.h: the main modes are protocol's (the ground controller uses them too)
MANUAL, ALTCTL, POSCTL, AUTO, ACRO, OFFBOARD, STABILIZED = (
    PX4_MAIN_MODES[m] for m in ("MANUAL", "ALTCTL", "POSCTL", "AUTO", "ACRO", "OFFBOARD", "STABILIZED"))
AUTO_LOITER, AUTO_RTL, AUTO_LAND, AUTO_TAKEOFF, AUTO_MISSION = 3, 5, 6, 2, 4
MAIN_MODES = {MANUAL: "Manual", ALTCTL: "Altitude", POSCTL: "Position", AUTO: "Auto", ACRO: "Acro",
              OFFBOARD: "Offboard", STABILIZED: "Stabilized"}
AUTO_SUBS = (1, 2, 3, 4, 5, 6, 8, 9)
STICK_MODES = (MANUAL, ALTCTL, POSCTL, ACRO, STABILIZED)  # need MANUAL_CONTROL to arm (modeCheck.cpp)
HEALTH_CHECK_PERIOD_S = 0.1  # the commander's 10 Hz checks
STATUSTEXT_NEEDS_GCS_S = 2.5  # STATUSTEXT.hpp: only on a link that heard a GCS heartbeat this recently

DEFAULTS = {
    "IMU_GYRO_RATEMAX": 800, "IMU_INTEG_RATE": 250, "IMU_GYRO_CUTOFF": 40.0, "IMU_DGYRO_CUTOFF": 20.0,
    "MC_ROLL_P": 4.0, "MC_PITCH_P": 4.0, "MC_YAW_P": 2.8, "MC_YAW_WEIGHT": 0.4,
    "MC_ROLLRATE_MAX": 220.0, "MC_PITCHRATE_MAX": 220.0, "MC_YAWRATE_MAX": 200.0,
    "MC_ROLLRATE_P": 0.15, "MC_ROLLRATE_I": 0.2, "MC_ROLLRATE_D": 0.003, "MC_ROLLRATE_FF": 0.0, "MC_ROLLRATE_K": 1.0,
    "MC_PITCHRATE_P": 0.15, "MC_PITCHRATE_I": 0.2, "MC_PITCHRATE_D": 0.003, "MC_PITCHRATE_FF": 0.0,
    "MC_PITCHRATE_K": 1.0,
    "MC_YAWRATE_P": 0.2, "MC_YAWRATE_I": 0.1, "MC_YAWRATE_D": 0.0, "MC_YAWRATE_FF": 0.0, "MC_YAWRATE_K": 1.0,
    "MC_RR_INT_LIM": 0.3, "MC_PR_INT_LIM": 0.3, "MC_YR_INT_LIM": 0.3, "MC_YAW_TQ_CUTOFF": 2.0,
    "THR_MDL_FAC": 0.0, "PWM_MAIN_MIN": 1000.0, "PWM_MAIN_MAX": 2000.0,
    "MPC_THR_HOVER": 0.5, "MPC_Z_VEL_P_ACC": 4.0, "MPC_Z_VEL_I_ACC": 2.0, "MPC_THR_MIN": 0.12, "MPC_THR_MAX": 1.0,
    # mc_pos_control (multicopter_position_control_gain_params.c, ..._limits_params.c, ..._params.c) and
    # mc_hover_thrust_estimator (hover_thrust_estimator_params.c) defaults
    "MPC_XY_P": 0.95, "MPC_Z_P": 1.0, "MPC_XY_VEL_P_ACC": 1.8, "MPC_XY_VEL_I_ACC": 0.4, "MPC_XY_VEL_D_ACC": 0.2,
    "MPC_Z_VEL_D_ACC": 0.0, "MPC_TILTMAX_AIR": 45.0, "MPC_THR_XY_MARG": 0.3, "MPC_VELD_LP": 5.0,
    "HTE_HT_NOISE": 0.0036, "HTE_ACC_GATE": 3.0, "HTE_HT_ERR_INIT": 0.1, "HTE_VXY_THR": 10.0, "HTE_VZ_THR": 2.0,
    "HTE_THR_RANGE": 0.2,
    **NAVIGATOR_DEFAULTS,
    # read by the rules here
    "COM_OF_LOSS_T": 1.0, "COM_OBL_RC_ACT": 0, "NAV_RCL_ACT": 2, "COM_RC_IN_MODE": 1, "COM_DISARM_PRFLT": 10.0,
    "COM_DISARM_LAND": 2.0, "COM_SPOOLUP_TIME": 1.0, "MAV_SYS_ID": 1, "MAV_COMP_ID": 1, "MAV_TYPE": 2,
    "CA_ROTOR_COUNT": 4,
}
INTEGER_PARAMS = {"IMU_GYRO_RATEMAX", "IMU_INTEG_RATE", "COM_OBL_RC_ACT", "NAV_RCL_ACT", "COM_RC_IN_MODE",
                  "MAV_SYS_ID", "MAV_COMP_ID", "MAV_TYPE", "CA_ROTOR_COUNT"} | NAVIGATOR_INTEGER_PARAMS
# MAV_PARAM_ERROR values PX4 sends (common.xml); the pymavlink dialect here stops at READ_ONLY (5).
PARAM_ERROR_TYPE_UNSUPPORTED, PARAM_ERROR_TYPE_MISMATCH = 6, 7
PX4_KM = 0.05  # CA_ROTORi_KM default magnitude: the allocator's yaw per thrust (it normalises it away)


custom_mode = px4_custom_mode


def mix_matrices(positions: np.ndarray, km: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The allocator's normalised mix (rotors, 6) and the matching effectiveness (6, rotors)
    (``ActuatorEffectivenessRotors::computeEffectivenessMatrix``, ``ControlAllocationPseudoInverse``
    with normalize_rpy); controls [roll, pitch, yaw torque, Fx, Fy, Fz]."""
    n = len(km)
    ct = 6.5
    B = np.zeros((6, n))
    for i in range(n):
        px, py = positions[i]
        B[0, i], B[1, i], B[2, i] = -ct * py, ct * px, ct * km[i]
        B[5, i] = -ct
    mix = np.linalg.pinv(B)
    scale = np.ones(6)
    n_roll = max(int(np.sum(np.abs(mix[:, 0]) > 1e-3)), 1)
    n_pitch = max(int(np.sum(np.abs(mix[:, 1]) > 1e-3)), 1)
    s_roll = np.sqrt(np.sum(mix[:, 0] ** 2) / (n_roll / 2))
    s_pitch = np.sqrt(np.sum(mix[:, 1] ** 2) / (n_pitch / 2))
    scale[0] = scale[1] = max(s_roll, s_pitch)
    scale[2] = np.max(mix[:, 2])
    used = np.abs(mix[:, 5]) > 1e-6
    scale[5] = np.sum(np.abs(mix[:, 5])) / max(int(np.sum(used)), 1)
    scale[3] = scale[4] = scale[5]
    mix = mix / scale
    mix[np.abs(mix) < 1e-3] = 0.0
    return mix, np.linalg.pinv(mix)


class PX4Vehicle(Autopilot):
    profile = "px4"

    def __init__(self, index: int, system_id: int, clock: BootClock, telemetry_rate_hz: float, fleet, row: int,
                 overrides: dict):
        super().__init__(index, system_id, clock, telemetry_rate_hz)
        self.fleet, self.row = fleet, row
        self.params = dict(DEFAULTS)
        self.params["MAV_SYS_ID"] = system_id
        for name, value in overrides.items():
            if name not in self.params:
                raise ValueError(f"vehicle {system_id}: PX4 has no parameter {name!r} that this emulation knows")
            self.params[name] = float(value)
        self.main, self.sub = AUTO, AUTO_LOITER  # the user's intention (UserModeIntention)
        self.failsafe_action = Action.NONE  # the offboard-loss mode fallback's action (FailsafeBase::_selected_action)
        self.terminated = False  # flight termination: never clears (FailsafeBase::getSelectedAction)
        self.navigator = Navigator(self.params)
        self.home = np.zeros(3)  # the home position, set at arming (NED, m)
        self.offboard_signal_s = -math.inf  # the last offboard_control_mode
        self.attitude_offboard = False  # the last one asked for attitude (else body rates)
        self.last_gcs_heartbeat_s = -math.inf
        self.texts_sent = 0  # the id of a chunked STATUSTEXT
        self.armed_at_s = None
        self.taken_off = False
        self.landed_for_s = 0.0
        self.next_check_s = 0.0
        self.last_update_s = None
        self._apply_params()
        self._publish_mode()

    @property
    def memory(self):
        return self.fleet.memory[self.row]

    def _apply_params(self) -> None:
        p = self.fleet.params[self.row]
        for name in k.PARAM_NAMES:
            p[name] = self.params[name]

    def default_intervals(self, telemetry_rate_hz: float) -> dict[int, int]:
        return {HEARTBEAT_ID: 1_000_000, SYS_STATUS_ID: 1_000_000, ATTITUDE_QUATERNION_ID: 100_000,
                LOCAL_POSITION_NED_ID: 1_000_000, ATTITUDE_TARGET_ID: 500_000}

    # -- state -------------------------------------------------------------------------

    @property
    def armed(self) -> bool:
        return bool(self.memory["armed"])

    @property
    def failsafe(self) -> bool:
        """In a failsafe (``FailsafeBase::inFailsafe``: an action worse than Warn)."""
        return self.terminated or self.failsafe_action > Action.WARN

    @property
    def nav_state(self) -> tuple[int, int]:
        """(main, sub) of the mode the vehicle flies: the user's, or the failsafe action's."""
        if self.terminated:
            return TERMINATION, 0
        return nav_state(self.failsafe_action, (self.main, self.sub))

    @property
    def custom_mode(self) -> int:
        return custom_mode(*self.nav_state)

    def offboard_signal(self, now_s: float) -> bool:
        return now_s < self.offboard_signal_s + self.params["COM_OF_LOSS_T"]

    @property
    def in_offboard(self) -> bool:
        return self.nav_state == (OFFBOARD, 0)

    @property
    def ready_to_fly(self) -> bool:
        return self.armed and self.in_offboard and self.taken_off

    def _publish_mode(self) -> None:
        """Which controllers run (``vehicle_control_mode``), and what the navigator flies."""
        m = self.memory
        main, sub = self.nav_state
        kind = {AUTO_LOITER: HOLD, AUTO_LAND: LAND, AUTO_RTL: RETURN}.get(sub) if main == AUTO else None
        if kind != self.navigator.kind:
            if kind is None:
                self.navigator.stop()
            else:
                self.navigator.start(kind, m, self.home)
        if main == OFFBOARD:
            m["mode"] = k.MODE_OFFBOARD
            m["attitude_enabled"] = 1 if self.attitude_offboard else 0
        elif main == TERMINATION:
            m["mode"], m["attitude_enabled"] = k.MODE_OFF, 0
        elif kind is not None:
            m["mode"], m["attitude_enabled"] = k.MODE_POSITION, 1
        else:
            m["mode"], m["attitude_enabled"] = k.MODE_ALTITUDE, 1

    # -- timers ------------------------------------------------------------------------

    def update(self, now_s: float, send) -> None:
        dt = 0.0 if self.last_update_s is None else now_s - self.last_update_s
        self.last_update_s = now_s
        m = self.memory
        if m["armed"] and not m["maybe_landed"]:
            self.taken_off = True  # Commander::landDetectorUpdate: "Takeoff detected"
        self.navigator.update(dt, m)
        if now_s < self.next_check_s:
            return
        self.next_check_s = now_s + HEALTH_CHECK_PERIOD_S
        self._check_failsafe(now_s, send)
        # Commander::handleAutoDisarm
        if m["armed"]:
            if not self.taken_off:
                if now_s - self.armed_at_s > self.params["COM_SPOOLUP_TIME"] + self.params["COM_DISARM_PRFLT"]:
                    self._disarm(send, now_s, "Disarmed by auto preflight disarming\t")
            elif m["landed"]:
                self.landed_for_s += HEALTH_CHECK_PERIOD_S
                if self.landed_for_s >= self.params["COM_DISARM_LAND"]:
                    self._disarm(send, now_s, "Disarmed by landing\t")
            else:
                self.landed_for_s = 0.0

    def _check_failsafe(self, now_s: float, send) -> None:
        """``FailsafeBase::update`` for the offboard-loss mode fallback, at the commander's 10 Hz.

        The action is added while the condition holds and removed as soon as it clears
        (WhenConditionClears); the user is told when the action gets worse (``notifyUser``);
        Disarm and Terminate are carried out by ``Commander::updateFailsafe``."""
        m = self.memory
        if self.terminated:
            return
        wanted = Action.NONE
        if self.main == OFFBOARD and m["armed"] and not self.offboard_signal(now_s):
            wanted = offboard_loss_action(self.params["COM_OBL_RC_ACT"], self.params["NAV_RCL_ACT"],
                                          manual_control_lost=self.manual_control_lost)
        if wanted == self.failsafe_action:
            return
        if wanted > self.failsafe_action and wanted > Action.WARN:
            if self.failsafe_action <= Action.WARN:
                self.timeouts += 1
            self._say(send, now_s, mavlink.MAV_SEVERITY_CRITICAL, "Failsafe activated\t")
        self.failsafe_action = wanted
        if wanted == Action.TERMINATE:
            self.terminated = True
        self._publish_mode()
        if wanted == Action.DISARM:
            self._disarm(send, now_s, "Disarmed by failsafe\t")

    @property
    def manual_control_lost(self) -> bool:
        """``failsafe_flags.manual_control_signal_lost``: no RC and no MANUAL_CONTROL reach this emulation,
        so it is lost whatever COM_RC_IN_MODE selects (see :mod:`.px4_failsafe`)."""
        return True

    def _say(self, send, now_s: float, severity: int, text: str) -> None:
        if now_s - self.last_gcs_heartbeat_s <= STATUSTEXT_NEEDS_GCS_S:
            self.texts_sent += 1
            for chunk in statustext_chunks(severity, text, self.texts_sent & 0xFFFF or 1):
                send(chunk)

    # -- messages ----------------------------------------------------------------------

    def addressed_to_us(self, msg) -> bool:
        """System and component must both be ours or 0 (``MavlinkReceiver::evaluate_target_ok``)."""
        if not super().addressed_to_us(msg):
            return False
        component = getattr(msg, "target_component", None)
        if msg.get_type() == "PARAM_SET":
            return msg.target_system == self.system_id and component in (0, self.params["MAV_COMP_ID"])
        return component is None or component in (0, self.params["MAV_COMP_ID"])

    def handle(self, msg, now_s: float, reply) -> None:
        kind = msg.get_type()
        if kind == "HEARTBEAT":
            if msg.type == mavlink.MAV_TYPE_GCS:
                self.last_gcs_heartbeat_s = now_s
        elif kind == "SET_ATTITUDE_TARGET":
            self._attitude_target(msg, now_s)
        elif kind == "COMMAND_LONG":
            self._command(msg, now_s, reply)
        elif kind == "SET_MODE":
            result, text = self._set_mode(int(msg.base_mode), px4_main_mode(msg.custom_mode),
                                          (int(msg.custom_mode) >> 24) & 0xFF, now_s, msg.get_srcComponent())
            if text:
                self._say(reply, now_s, mavlink.MAV_SEVERITY_CRITICAL, text)
            reply(self._ack(mavlink.MAV_CMD_DO_SET_MODE, result, msg))
        elif kind == "TIMESYNC":
            self.answer_timesync(msg, now_s, reply)
        elif kind == "PARAM_REQUEST_LIST":
            for i, name in enumerate(self.params):
                reply(self._param_value(name, i))
        elif kind == "PARAM_REQUEST_READ":
            name = param_name(msg.param_id) if msg.param_index < 0 else (
                list(self.params)[msg.param_index] if msg.param_index < len(self.params) else None)
            if name in self.params:
                reply(self._param_value(name, list(self.params).index(name)))
            else:
                reply(self._param_error(msg, param_name(msg.param_id), mavlink.MAV_PARAM_ERROR_DOES_NOT_EXIST))
        elif kind == "PARAM_SET":
            self._param_set(msg, reply)

    @staticmethod
    def _ack(command: int, result: int, msg):
        return mavlink.MAVLink_command_ack_message(command, result, 0, 0, msg.get_srcSystem(), msg.get_srcComponent())

    def _param_value(self, name: str, index: int):
        value = self.params[name]
        if name in INTEGER_PARAMS:  # MavlinkParametersManager::send_param: int32 bytes in the float field
            as_float = struct.unpack("<f", struct.pack("<i", int(value)))[0]
            return param_value(name, as_float, index, len(self.params), mavlink.MAV_PARAM_TYPE_INT32)
        return param_value(name, value, index, len(self.params), mavlink.MAV_PARAM_TYPE_REAL32)

    def _param_error(self, msg, name: str, error: int):
        return mavlink.MAVLink_param_error_message(msg.get_srcSystem(), msg.get_srcComponent(),
                                                   name.encode()[:16], -1, error)

    def _param_set(self, msg, reply) -> None:
        name = param_name(msg.param_id)
        if name not in self.params:
            return reply(self._param_error(msg, name, mavlink.MAV_PARAM_ERROR_DOES_NOT_EXIST))
        if msg.param_type not in (mavlink.MAV_PARAM_TYPE_INT32, mavlink.MAV_PARAM_TYPE_REAL32):
            return reply(self._param_error(msg, name, PARAM_ERROR_TYPE_UNSUPPORTED))
        integer = name in INTEGER_PARAMS
        if (msg.param_type == mavlink.MAV_PARAM_TYPE_INT32) != integer:
            return reply(self._param_error(msg, name, PARAM_ERROR_TYPE_MISMATCH))
        value = (struct.unpack("<i", struct.pack("<f", msg.param_value))[0] if integer else float(msg.param_value))
        if not math.isfinite(value):
            return
        self.params[name] = value
        if name in k.PARAM_NAMES:
            self._apply_params()
        reply(self._param_value(name, list(self.params).index(name)))

    def _attitude_target(self, msg, now_s: float) -> None:
        mask = msg.type_mask
        attitude = not mask & IGNORE_ATTITUDE
        body_rates = not (mask & 1) and not (mask & 2)
        if not (attitude or body_rates):
            return
        values = list(msg.q) + [msg.body_roll_rate, msg.body_pitch_rate, msg.body_yaw_rate, msg.thrust]
        if not all(math.isfinite(v) for v in values):
            return self._reject("not_finite")  # PX4 would take them: see the module docstring
        q = np.array(msg.q, dtype=float)
        if attitude and not np.linalg.norm(q) > 0:
            return self._reject("zero_quaternion")
        # the offboard signal, whatever the mode
        self.offboard_signal_s = now_s
        if attitude != self.attitude_offboard:
            self.attitude_offboard = attitude
            self._publish_mode()
        if self.nav_state != (OFFBOARD, 0):
            return self._reject("not_in_offboard")  # the signal counts; the setpoint is not used
        m = self.memory
        thrust = 0.0 if mask & IGNORE_THROTTLE else float(msg.thrust)
        if attitude:
            m["q_d"] = q / np.linalg.norm(q)
            m["yaw_sp_move_rate"] = np.nan if mask & 4 else float(msg.body_yaw_rate)
            m["thrust_sp"] = thrust
        if body_rates:
            m["rates_sp"] = (msg.body_roll_rate, msg.body_pitch_rate, np.nan if mask & 4 else msg.body_yaw_rate)
            if not mask & IGNORE_THROTTLE:
                m["rates_thrust"] = thrust
            m["rates_fresh"] = 1
        self.accepted += 1
        self.setpoint = Setpoint(quaternion_to_rotation(q) if attitude else np.eye(3),
                                 np.array(values[4:7]), thrust, int(msg.time_boot_ms), int(mask))

    def _command(self, msg, now_s: float, reply) -> None:
        cmd = msg.command
        if cmd == mavlink.MAV_CMD_COMPONENT_ARM_DISARM:
            self._arm_disarm(msg, now_s, reply)
        elif cmd == mavlink.MAV_CMD_DO_SET_MODE:
            reply(self._ack(cmd, mavlink.MAV_RESULT_ACCEPTED, msg))  # the receiver's own ACK, at once
            if not (math.isfinite(msg.param1) and math.isfinite(msg.param2) and math.isfinite(msg.param3)):
                return reply(self._ack(cmd, mavlink.MAV_RESULT_DENIED, msg))
            result, text = self._set_mode(int(msg.param1), int(msg.param2), int(msg.param3), now_s,
                                          msg.get_srcComponent())
            if text:
                self._say(reply, now_s, mavlink.MAV_SEVERITY_CRITICAL, text)
            reply(self._ack(cmd, result, msg))
        elif cmd == mavlink.MAV_CMD_SET_MESSAGE_INTERVAL:
            reply(self._ack(cmd, self._set_message_interval(msg), msg))
        elif cmd == mavlink.MAV_CMD_REQUEST_MESSAGE:
            reply(self._ack(cmd, mavlink.MAV_RESULT_ACCEPTED if self.request_message(rounded_id(msg.param1))
                            else mavlink.MAV_RESULT_DENIED, msg))
        elif cmd == mavlink.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES:
            reply(self._ack(cmd, mavlink.MAV_RESULT_ACCEPTED, msg))
        else:
            reply(self._ack(cmd, mavlink.MAV_RESULT_UNSUPPORTED, msg))

    def _set_mode(self, base_mode: int, main: int, sub: int, now_s: float, sender_component: int):
        """Commander::handle_command (DO_SET_MODE) and UserModeIntention::change: (MAV_RESULT, text)."""
        if not base_mode & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            return mavlink.MAV_RESULT_TEMPORARILY_REJECTED, None  # "Unsupported base mode" (no base-mode emulation)
        if main not in MAIN_MODES or (main == AUTO and sub not in AUTO_SUBS):
            return mavlink.MAV_RESULT_TEMPORARILY_REJECTED, None
        if main != AUTO:
            sub = 0
        if self.armed and main == OFFBOARD and not self.offboard_signal(now_s):
            text = "Switching to Offboard is currently not available\t" if sender_component == 190 else None
            return mavlink.MAV_RESULT_TEMPORARILY_REJECTED, text
        self.main, self.sub = main, sub
        if not self.terminated:  # a mode switch takes over from the mode fallback (UserTakeoverAllowed::Always)
            self.failsafe_action = Action.NONE
        self._publish_mode()
        return mavlink.MAV_RESULT_ACCEPTED, None

    def _arm_disarm(self, msg, now_s: float, reply) -> None:
        """Commander: arm/disarm from an external command."""
        if not math.isfinite(msg.param1) or round(msg.param1) not in (0, 1):
            self._say(reply, now_s, mavlink.MAV_SEVERITY_CRITICAL, f"Unsupported ARM_DISARM param: {msg.param1:.3f}")
            return  # and no ACK at all
        forced = math.isfinite(msg.param2) and round(msg.param2) == FORCE_ARM_MAGIC
        m = self.memory
        cmd = msg.command
        if round(msg.param1) == 1:
            if m["armed"]:
                return reply(self._ack(cmd, mavlink.MAV_RESULT_ACCEPTED, msg))
            main, _ = self.nav_state
            if (main == OFFBOARD and not self.offboard_signal(now_s)) or main in STICK_MODES or self.terminated:
                self._say(reply, now_s, mavlink.MAV_SEVERITY_CRITICAL, "Arming denied: Resolve system health failures first\t")
                return reply(self._ack(cmd, mavlink.MAV_RESULT_TEMPORARILY_REJECTED, msg))
            m["armed"] = 1
            self.home = np.array(m["position"])  # Commander: home set on arming
            self.armed_at_s = now_s
            self.taken_off = False
            self.landed_for_s = 0.0
            self._say(reply, now_s, mavlink.MAV_SEVERITY_INFO, "Armed by external command\t")
            return reply(self._ack(cmd, mavlink.MAV_RESULT_ACCEPTED, msg))
        if not m["armed"]:
            return reply(self._ack(cmd, mavlink.MAV_RESULT_ACCEPTED, msg))
        if not forced and not (m["landed"] or m["maybe_landed"]):
            self._say(reply, now_s, mavlink.MAV_SEVERITY_CRITICAL, "Disarming denied: not landed\t")
            return reply(self._ack(cmd, mavlink.MAV_RESULT_TEMPORARILY_REJECTED, msg))
        self._disarm(reply, now_s, "Disarmed by external command\t")
        reply(self._ack(cmd, mavlink.MAV_RESULT_ACCEPTED, msg))

    def _disarm(self, send, now_s: float, text: str) -> None:
        self.memory["armed"] = 0
        if not self.terminated:  # getSelectedAction: no action while disarmed
            self.failsafe_action = Action.NONE
        self._publish_mode()
        self._say(send, now_s, mavlink.MAV_SEVERITY_INFO, text)

    def _set_message_interval(self, msg) -> int:
        """MavlinkReceiver::set_message_interval: param3, 4 and 7 must be 0 or NaN; HEARTBEAT cannot change."""
        for extra in (msg.param3, msg.param4, msg.param7):
            if math.isfinite(extra) and extra != 0:
                return mavlink.MAV_RESULT_FAILED
        if not (math.isfinite(msg.param1) and math.isfinite(msg.param2)):
            return mavlink.MAV_RESULT_FAILED
        message_id, interval_us = int(round(msg.param1)), msg.param2
        if message_id == HEARTBEAT_ID or message_id not in STREAMED:
            return mavlink.MAV_RESULT_FAILED
        if interval_us < 0:
            self.intervals_us[message_id] = -1
        elif interval_us == 0:
            self.intervals_us[message_id] = self.default_intervals_us.get(message_id, -1)
        else:
            self.intervals_us[message_id] = int(interval_us)
        return mavlink.MAV_RESULT_ACCEPTED

    # -- outgoing ----------------------------------------------------------------------

    def heartbeat(self):
        """streams/HEARTBEAT.hpp: base_mode from the control flags, custom_mode from the nav state."""
        main, sub = self.nav_state
        base = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        if self.armed:
            base |= mavlink.MAV_MODE_FLAG_SAFETY_ARMED
        if main == OFFBOARD:
            base |= mavlink.MAV_MODE_FLAG_STABILIZE_ENABLED if self.attitude_offboard else 0
        elif main == TERMINATION:
            pass  # vehicle_control_mode: every flag off
        else:
            base |= (mavlink.MAV_MODE_FLAG_AUTO_ENABLED | mavlink.MAV_MODE_FLAG_STABILIZE_ENABLED
                     | mavlink.MAV_MODE_FLAG_GUIDED_ENABLED)
        if main == TERMINATION:
            status = mavlink.MAV_STATE_FLIGHT_TERMINATION
        elif self.failsafe:
            status = mavlink.MAV_STATE_CRITICAL
        elif self.armed:
            status = mavlink.MAV_STATE_ACTIVE
        else:  # STANDBY once the preflight checks of the present mode pass, else UNINIT
            can_arm = not ((main == OFFBOARD and not self.offboard_signal(self.last_update_s or 0.0)) or main in STICK_MODES)
            status = mavlink.MAV_STATE_STANDBY if can_arm else mavlink.MAV_STATE_UNINIT
        return mavlink.MAVLink_heartbeat_message(mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_PX4, base,
                                                 custom_mode(main, sub), status, 3)

    def attitude_target(self, boot_ms: int):
        m = self.memory
        return mavlink.MAVLink_attitude_target_message(boot_ms, 0, [float(x) for x in m["q_d"]],
                                                       *(float(x) for x in m["rate_setpoint"]), float(m["thrust"]))

    def report(self) -> dict:
        return {**super().report(), "nav_state": list(self.nav_state), "failsafe": self.failsafe,
                "landed": bool(self.memory["landed"])}


class PX4Fleet(Fleet):
    """PX4 vehicles: their kernels and rotors (arguments as :class:`.ardupilot.ArduCopterFleet`)."""

    def __init__(self, indices, system_ids, airframes, parameters, clocks, telemetry_rate_hz: float):
        n = len(indices)
        self.params = np.zeros(n, k.PARAMS)
        self.memory = np.zeros(n, k.MEMORY)
        self.frames = np.zeros(n, AIRFRAME)
        self.rotor_command = np.zeros((n, MAX_ROTORS))
        self.actuator = np.zeros((n, MAX_ROTORS))
        self._thrust = np.zeros(n)
        self._moment = np.zeros((n, 3))
        for row in range(n):
            frame = airframes[row]
            self.frames[row] = airframe_record(frame)
            # CA_ROTORi_PX/PY/KM from the airframe, as an integrator sets them for the frame flown
            mix, effectiveness = mix_matrices(frame.rotor_positions(), PX4_KM * frame.rotor_spins())
            p = self.params[row]
            p["motors"] = frame.rotors
            p["mix"][:frame.rotors] = mix
            p["effectiveness"][:, :frame.rotors] = effectiveness
            self.memory[row]["q_d"] = (1.0, 0.0, 0.0, 0.0)
            self.memory[row]["yaw_sp_move_rate"] = np.nan
            self.memory[row]["pos_sp"] = self.memory[row]["vel_sp"] = (np.nan, np.nan, np.nan)
            self.memory[row]["hover_thrust"] = self.memory[row]["hover_in_use"] = DEFAULTS["MPC_THR_HOVER"]
            self.memory[row]["hte_acc_var"] = 5.0
        super().__init__([PX4Vehicle(i, int(system_ids[row]), clocks[row], telemetry_rate_hz, self, row, parameters[row])
                          for row, i in enumerate(indices)])

    def forces(self, state_arrays, vehicle_position, vehicle_velocity, dt, thrust, moment) -> None:
        rows = self.rows
        k.step(self.params, self.memory, state_arrays[6][rows], state_arrays[7][rows], vehicle_position[rows],
               vehicle_velocity[rows], dt, self.actuator)
        rotor_forces(self.frames, self.rotor_command, self.actuator, dt, self._thrust, self._moment)
        thrust[rows] = self._thrust
        moment[rows] = self._moment
