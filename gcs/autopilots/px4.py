"""PX4, as the ground controller sets it up and flies it (PX4-Autopilot main 02e73e3b6f).

* Mode: OFFBOARD, main mode 6, by DO_SET_MODE(custom flag, 6, 0) (``Commander::handle_command``;
  ``px4_custom_mode.h``); a HEARTBEAT says ``6 << 16``.
* The offboard signal first: OFFBOARD is refused armed, and arming in OFFBOARD is refused ("No
  offboard signal", ``modeCheck.cpp``), unless setpoints came within COM_OF_LOSS_T
  (``offboardCheck.cpp``). PX4's docs ask for a stream of at least 2 Hz for a second before the
  switch (``docs/en/flight_modes/offboard.md``); :mod:`gcs.setup` streams from before the mode
  command to the flight.
* type_mask 7 (body rates ignored): with rates in the message PX4 publishes them as a rate setpoint
  beside its attitude controller's own (``MavlinkReceiver::handle_message_set_attitude_target``), and
  the MAVLink rates then act for a sample at a time; measured on the firmware: a level attitude
  with a 1 rad/s roll rate holds the quad about 3 degrees off level (docs/autopilot_profiles.md).
  Only the yaw rate would be used as feed-forward anyway.
* The rate feed-forward that type_mask 7 drops is put back as a lead: PX4's attitude loop is a
  P law, rate setpoint = MC_*_P times the attitude error (``AttitudeControl::update``; yaw's
  gain is MC_YAW_P over MC_YAW_WEIGHT, and the weight scales yaw's error back down), so a
  target that moves at body rate w is followed 1/P s behind (0.25 s at PX4's default 4). Sent
  rotated ahead by w / P, it makes the error's steady part w / P and the rate setpoint w: the
  feed-forward, through the attitude field alone. The gains are read from the vehicle.
* The thrust is the collective, normalised: ``thrust_body[2] = -thrust``; PX4 applies its own
  THR_MDL_FAC motor curve.
* The offboard-loss action is set to Hold, COM_OBL_RC_ACT 5, and verified. PX4 leaves OFFBOARD
  COM_OF_LOSS_T (read; default 1 s) after the last setpoint (``OffboardChecks::checkAndReport``) for
  that action; its default 0 (Position) becomes NAV_RCL_ACT's when there is no RC
  (``Failsafe::checkModeFallback``), which is Return by default: a climb to RTL_RETURN_ALT and a
  flight home, with the payload's other vehicles still holding it. Hold (``Loiter``) holds the
  vehicle at its stopping point whether or not RC is there. The user's intention stays OFFBOARD,
  so it comes back to OFFBOARD once setpoints resume (measured). NAV_DLL_ACT, the action on a lost
  ground-station heartbeat, is read and reported: anything but 0 (disabled) would take the vehicle
  out of OFFBOARD until a mode command.
* There is no GUID_OPTIONS or angle boost to set: PX4 answers unknown names with PARAM_ERROR.
* Arming refusals are TEMPORARILY_REJECTED; disarm in the air needs the force magic (``Commander::disarm``).
"""

from __future__ import annotations

import logging

from protocol.mavlink_link import ALL_RATES, PX4_AUTO, PX4_AUTO_LOITER, PX4_OFFBOARD, px4_custom_mode, px4_main_mode

from ..vehicles import VehicleLinks, VehicleTelemetry
from .base import Autopilot, ModeChange

log = logging.getLogger("gcs")

OFFBOARD_LOSS_DEFAULT_S = 1.0
OFFBOARD_LOSS_HOLD = 5  # COM_OBL_RC_ACT: 0 Position, 1 Altitude, 2 Stabilized, 3 Return, 4 Land, 5 Hold, 6 Terminate, 7 Disarm


class PX4(Autopilot):
    name = "PX4"
    type_mask = ALL_RATES
    stream_before_arming = True
    # Hold (AUTO.LOITER): what a lost PX4's offboard failsafe flies (COM_OBL_RC_ACT 5, set above), and
    # what the others are handed to when one is lost. Taken by a mode command, it is the user's
    # intention, so setpoints that go on arriving do not bring the vehicle back to OFFBOARD (they are
    # flown only in OFFBOARD: MavlinkReceiver::handle_message_set_attitude_target).
    hold_mode = (PX4_AUTO, PX4_AUTO_LOITER)
    flying_mode = (PX4_OFFBOARD, 0)

    def in_hold(self, v: VehicleTelemetry) -> bool:
        return v.custom_mode == px4_custom_mode(*self.hold_mode)

    def configure(self, links: VehicleLinks, vid: int) -> None:
        loss = links.read_param(vid, "COM_OF_LOSS_T")
        if loss is None:
            log.warning("vehicle %d: COM_OF_LOSS_T not read; assuming PX4's default %g s", vid, OFFBOARD_LOSS_DEFAULT_S)
            loss = OFFBOARD_LOSS_DEFAULT_S
        self.require_param(links, vid, "COM_OBL_RC_ACT", OFFBOARD_LOSS_HOLD, integer=True,
                           why="without it a vehicle that loses its setpoints flies its NAV_RCL_ACT (Return by default) "
                               "with the payload on its link")
        datalink = links.read_param(vid, "NAV_DLL_ACT")
        if datalink:
            log.warning("vehicle %d: NAV_DLL_ACT %d: a lost ground-station heartbeat would end OFFBOARD until a "
                        "mode command", vid, int(datalink))
        self.setpoint_timeout_s = float(loss)
        self.failsafe = (f"after {loss:g} s without setpoints: leaves OFFBOARD for Hold (COM_OBL_RC_ACT 5), holding "
                         f"its position; back to OFFBOARD once they resume")
        gains = [links.read_param(vid, name) for name in ("MC_ROLL_P", "MC_PITCH_P", "MC_YAW_P")]
        if any(g is None or g <= 0.0 for g in gains):
            log.warning("vehicle %d: attitude gains MC_ROLL_P/MC_PITCH_P/MC_YAW_P not read (%s): no lead, its "
                        "attitude will follow 1/P s behind the commands", vid, gains)
        else:
            self.attitude_lead_s = tuple(1.0 / float(g) for g in gains)
        self.settings = {"COM_OF_LOSS_T": float(loss), "COM_OBL_RC_ACT": OFFBOARD_LOSS_HOLD,
                         "NAV_DLL_ACT": None if datalink is None else int(datalink),
                         "attitude_lead_s": [round(x, 4) for x in self.attitude_lead_s]}

    def enter_flying_mode(self, links: VehicleLinks, vid: int) -> ModeChange:
        return self.set_mode(links, vid, "OFFBOARD", *self.flying_mode)

    def in_flying_mode(self, v: VehicleTelemetry) -> bool:
        return px4_main_mode(v.custom_mode) == PX4_OFFBOARD
