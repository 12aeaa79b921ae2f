"""ArduCopter, as the ground controller sets it up and flies it (ArduPilot master 90700977c5).

* Mode: GUIDED_NOGPS (20), by DO_SET_MODE(custom flag, 20) (``GCS_MAVLINK::handle_command_do_set_mode``);
  SET_ATTITUDE_TARGET is used in any guided mode (``GCS_MAVLINK_Copter::handle_message_set_attitude_target``),
  and GUIDED_NOGPS needs no position estimate (``mode.h``, ``ModeGuidedNoGPS``).
* GUID_OPTIONS bit 3 (``ModeGuided::Option::SetAttitudeTarget_ThrustAsThrust``): without it the
  thrust field is a climb rate (0.5 = hold), and the ground controller's 0.3 would be a descent. Set
  by read-modify-write (the other bits are the user's), and the set-up stops if it cannot be verified.
* ATC_ANGLE_BOOST 0: otherwise ``AC_AttitudeControl_Multi::set_throttle_out`` divides the throttle by
  the cosine of the tilt (``get_throttle_boosted``), on top of the ground controller's own thrust,
  which already is the thrust along the tilted body axis.
* The thrust is normalised thrust: ArduCopter linearises its own motors' MOT_THST_EXPO
  (``AP_Motors_Thrust_Linearization::apply_thrust_curve_and_volt_scaling``), so the ground controller
  sends f / f_max with no curve of its own (the system description's ``thrust_expo`` stays 0).
* GUID_TIMEOUT (default 3 s, ``Parameters.cpp``) is read: after it the vehicle levels and holds
  its altitude on its own (``ModeGuided::angle_control_run``), staying in GUIDED_NOGPS.
* Arming is refused (FAILED) while pre-arm checks fail; SITL's "Gyros inconsistent" lasts about
  20 s after boot (``AP_Arming::ins_gyros_consistent``), so refusals are retried.
* A disarm is refused in the air unless forced (``AP_Arming_Copter::disarm``): see :mod:`gcs.setup`.
* Armed before its EKF has an absolute position, ArduCopter flies on attitude alone: EKF3 in
  ``AID_NONE`` fuses only a constant-position pseudo-measurement, with ``EK3_NOAID_M_NSE`` (10 m,
  ``NavEKF3_core::FuseVelPosNED``), which does not hold the tilt estimate against the gyros' bias or
  against the accelerations of flight. Measured on three SITL ArduCopters: their roll and pitch
  estimates 0.25-0.35 degrees above the truth for as long as they flew so, all leaning the payload
  the same way (a 15 cm offset). So the set-up waits until EKF_STATUS_REPORT says the EKF has an
  absolute horizontal position (``EKF_POS_HORIZ_ABS``) and is out of constant-position mode
  (``EKF_CONST_POS_MODE`` clear, ``NavEKF3_core::send_status_report``): GPS, or motion capture as
  external navigation (``EK3_SRC1_POSXY`` 6), fused.
"""

from __future__ import annotations

import logging

from protocol.mavlink_link import COPTER_MODES, GUIDED_NOGPS, mavlink

from ..vehicles import VehicleError, VehicleLinks, VehicleTelemetry
from .base import Autopilot, ModeChange

log = logging.getLogger("gcs")

THRUST_AS_THRUST = 8  # GUID_OPTIONS bit 3
GUID_TIMEOUT_DEFAULT_S = 3.0
ESTIMATE_STATUS_RATE_HZ = 2.0


class ArduPilot(Autopilot):
    name = "ArduPilot"
    type_mask = 0  # attitude, body rates (input shaping's feed-forward) and thrust all used

    def configure(self, links: VehicleLinks, vid: int) -> None:
        options = links.read_param(vid, "GUID_OPTIONS")
        if options is None:
            raise VehicleError(f"vehicle {vid}: GUID_OPTIONS could not be read (no PARAM_VALUE): without its "
                               "bit 3 ArduCopter reads the thrust as a climb rate")
        wanted = int(options) | THRUST_AS_THRUST
        if wanted != int(options):
            self.require_param(links, vid, "GUID_OPTIONS", wanted,
                               "without bit 3 ArduCopter reads the thrust as a climb rate")
        self.require_param(links, vid, "ATC_ANGLE_BOOST", 0,
                           "ArduCopter would divide the thrust by the cosine of the tilt")
        timeout = links.read_param(vid, "GUID_TIMEOUT")
        if timeout is None:
            log.warning("vehicle %d: GUID_TIMEOUT not read; assuming ArduCopter's default %g s", vid, GUID_TIMEOUT_DEFAULT_S)
            timeout = GUID_TIMEOUT_DEFAULT_S
        self.setpoint_timeout_s = max(float(timeout), 0.1)  # ModeGuided: max(GUID_TIMEOUT, 0.1)
        self.failsafe = f"after {self.setpoint_timeout_s:g} s without setpoints: level, holding its altitude, in GUIDED_NOGPS"
        self.settings = {"GUID_OPTIONS": wanted, "ATC_ANGLE_BOOST": 0, "GUID_TIMEOUT": self.setpoint_timeout_s}

    def request_estimate_status(self, links: VehicleLinks, vid: int) -> None:
        links.set_message_interval(vid, mavlink.MAVLINK_MSG_ID_EKF_STATUS_REPORT, ESTIMATE_STATUS_RATE_HZ)

    def estimate_ready(self, v: VehicleTelemetry) -> str | None:
        flags = v.ekf_flags
        if flags is None:
            return "no EKF_STATUS_REPORT"
        if not flags & mavlink.EKF_POS_HORIZ_ABS or flags & mavlink.EKF_CONST_POS_MODE:
            return f"EKF without an absolute horizontal position (EKF_STATUS_REPORT flags {flags:#x})"
        return None

    def enter_flying_mode(self, links: VehicleLinks, vid: int) -> ModeChange:
        return self.set_mode(links, vid, "GUIDED_NOGPS", GUIDED_NOGPS)

    def in_flying_mode(self, v: VehicleTelemetry) -> bool:
        return v.custom_mode in (COPTER_MODES["GUIDED"], GUIDED_NOGPS)
