"""The interface every autopilot's knowledge fills in; :mod:`gcs.setup` runs it."""

from __future__ import annotations

import time
from dataclasses import dataclass, field

from protocol.mavlink_link import FORCE_ARM_MAGIC, mavlink

from ..vehicles import VehicleError, VehicleLinks, VehicleTelemetry

# A HEARTBEAT comes once a second: a mode change shows in the next one. It is given up on after
# MODE_CONFIRM_HEARTBEATS HEARTBEATs that do not show it, counted rather than timed: a loaded machine
# or a lossy link (a CI run beside another flight: 3 s passed with 10 % loss and 20 ms delay) can
# space them out. A vehicle that falls silent is given up on after MODE_CONFIRM_SILENCE_S.
MODE_CONFIRM_HEARTBEATS = 3
MODE_CONFIRM_SILENCE_S = 10.0
# HEARTBEATs asked for out of turn (MAV_CMD_REQUEST_MESSAGE) per mode change, one after the ACK and
# again after each that still showed the old mode: real PX4's commander shows a new mode a moment
# after its ACK (in SITL, 2 of 3 vehicles' HEARTBEATs asked for at their ACKs showed the old one).
MODE_HEARTBEAT_REQUESTS = 3


@dataclass
class Autopilot:
    """One vehicle's autopilot as the ground station deals with it."""

    name = "autopilot"
    # SET_ATTITUDE_TARGET type_mask: which fields the autopilot should read.
    type_mask = 0
    # Needs setpoints streaming before it takes the flying mode or arms (PX4's offboard signal).
    stream_before_arming = False
    # Filled in by configure(): how long the vehicle flies on without setpoints before its failsafe,
    # and what that failsafe does (for the lost-vehicle report).
    setpoint_timeout_s: float = 1.0
    failsafe: str = ""
    settings: dict = field(default_factory=dict)  # parameter -> value read or set, for the run's summary
    # Seconds per body axis by which the attitude sent leads the one commanded, rotated ahead by the
    # commanded body rate (see gcs.autopilots.px4): for an autopilot that reads no rate feed-forward.
    attitude_lead_s: tuple = (0.0, 0.0, 0.0)
    # The DO_SET_MODE parameters of a mode in which the autopilot holds its position on its own, to
    # which the ground controller hands a vehicle when the payload law can no longer fly the rest
    # (gcs.lost_vehicles); None where there is none the ground controller can count on.
    hold_mode = None  # a class attribute, not a field: each autopilot's own
    # The DO_SET_MODE parameters of the mode that flies SET_ATTITUDE_TARGET, for a command in flight
    # (gcs.rejoin); None where the set-up's own sequence is the only way in.
    flying_mode = None

    def in_hold(self, v: VehicleTelemetry) -> bool:
        """The vehicle's HEARTBEAT shows :attr:`hold_mode`."""
        return False

    def configure(self, links: VehicleLinks, vid: int) -> None:
        """Read, set and verify the parameters the flight depends on; VehicleError if one cannot be."""

    def request_estimate_status(self, links: VehicleLinks, vid: int) -> None:
        """Ask for what :meth:`estimate_ready` reads (nothing to ask, for an autopilot it does not wait on)."""

    def estimate_ready(self, v: VehicleTelemetry) -> str | None:
        """None once the vehicle's state estimate is fit to fly on, else what it still lacks."""
        return None

    def enter_flying_mode(self, links: VehicleLinks, vid: int) -> "ModeChange":
        """Ask for the mode that flies SET_ATTITUDE_TARGET (:meth:`set_mode`); :func:`confirm_modes` waits
        for it."""
        raise NotImplementedError

    def in_flying_mode(self, v: VehicleTelemetry) -> bool:
        raise NotImplementedError

    def retry_arming(self, result: int) -> bool:
        """Whether a refused arming is worth trying again (pre-arm checks that pass with time)."""
        return result in (mavlink.MAV_RESULT_TEMPORARILY_REJECTED, mavlink.MAV_RESULT_FAILED)

    # -- shared steps --------------------------------------------------------------------------

    @staticmethod
    def require_param(links: VehicleLinks, vid: int, name: str, value: float, why: str, integer: bool = False) -> None:
        """Set ``name`` (an INT32 parameter with ``integer``) and see it echoed with that value;
        VehicleError (the set-up stops) otherwise."""
        texts_before = len(links.vehicles[vid].statustext)
        if not links.set_param(vid, name, value, integer=integer):
            got = links.vehicles[vid].params.get(name)
            error = links.vehicles[vid].param_errors.get(name)
            # ArduPilot says why in a STATUSTEXT, "Param write denied (NAME)", beside the unchanged value
            # echoed (and, in newer versions, PARAM_ERROR PERMISSION_DENIED): GCS_MAVLINK::handle_param_set
            said = [text for text in links.vehicles[vid].statustext[texts_before:] if f"({name})" in text]
            why_not = f": {said[-1]}" if said else ""
            if error is not None:
                detail = f"PARAM_ERROR {error}{why_not}"
            elif got is not None:
                detail = f"echoed {got:g}{why_not}"
            else:
                detail = "no PARAM_VALUE echo"
            raise VehicleError(f"vehicle {vid}: could not set {name} = {value:g} ({detail}); {why}")

    def set_mode(self, links: VehicleLinks, vid: int, what: str, *params: float) -> "ModeChange":
        """DO_SET_MODE and its first ACK; :func:`confirm_modes` then waits for the HEARTBEAT's word for it."""
        result = links.command(vid, mavlink.MAV_CMD_DO_SET_MODE, mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, *params)
        vehicle = links.vehicles[vid]
        return ModeChange(self, vid, what, result, vehicle.acks[mavlink.MAV_CMD_DO_SET_MODE][1], vehicle.heartbeats)


@dataclass
class ModeChange:
    """A mode command a vehicle has answered, waiting for its HEARTBEAT to show the mode."""

    autopilot: Autopilot
    vid: int
    what: str
    result: int
    ack_ns: int
    heartbeats_at_ack: int  # the vehicle's HEARTBEAT count when its ACK was in
    heartbeat_asked_ns: int = 0  # the ACK after which a HEARTBEAT was last asked for
    heartbeats_asked: int = 0  # out of turn: each may still show the old mode, so each adds one to the count
    heartbeats_when_asked: int = 0  # the vehicle's HEARTBEAT count then


def confirm_modes(links: VehicleLinks, changes: list[ModeChange]) -> None:
    """Until every vehicle's HEARTBEAT shows the mode it accepted; VehicleError if one refused, or its
    next MODE_CONFIRM_HEARTBEATS HEARTBEATs do not show it, or it sends none for MODE_CONFIRM_SILENCE_S.
    PX4 acknowledges a mode command twice (its MAVLink receiver ACCEPTED at once, then the commander's
    own result, ``Commander::handle_command``), so an ACCEPTED alone is not the mode. A HEARTBEAT comes
    once a second, so one is asked for out of turn (MAV_CMD_REQUEST_MESSAGE, which both autopilots
    answer) after each ACCEPTED and after each HEARTBEAT that did not show the mode yet, up to
    MODE_HEARTBEAT_REQUESTS times: that saves up to the second; if a request or its answer is lost,
    the periodic HEARTBEAT still comes. All vehicles wait together: one after another, a 12-vehicle
    set-up would take up to 12 s."""
    waiting = list(changes)
    started_ns = time.monotonic_ns()
    while True:
        for change in waiting:
            later = links.vehicles[change.vid].acks[mavlink.MAV_CMD_DO_SET_MODE]
            if later[1] > change.ack_ns:
                change.result, change.ack_ns = later
            if change.result != mavlink.MAV_RESULT_ACCEPTED:
                raise VehicleError(f"vehicle {change.vid} refused to enter {change.what}: "
                                   f"{links.refusal(change.vid, change.result)}")
        waiting = [c for c in waiting if not c.autopilot.in_flying_mode(links.vehicles[c.vid])]
        if not waiting:
            return
        now_ns = time.monotonic_ns()
        for c in waiting:
            vehicle = links.vehicles[c.vid]
            shown_old_mode = vehicle.heartbeats > c.heartbeats_when_asked
            if c.heartbeats_asked < MODE_HEARTBEAT_REQUESTS and (c.heartbeat_asked_ns != c.ack_ns or shown_old_mode):
                links.request_message(c.vid, mavlink.MAVLINK_MSG_ID_HEARTBEAT)
                c.heartbeat_asked_ns, c.heartbeats_when_asked = c.ack_ns, vehicle.heartbeats
                c.heartbeats_asked += 1
            if vehicle.heartbeats - c.heartbeats_at_ack >= MODE_CONFIRM_HEARTBEATS + c.heartbeats_asked:
                raise VehicleError(f"vehicle {c.vid} accepted {c.what} but its next {vehicle.heartbeats - c.heartbeats_at_ack} "
                                   f"HEARTBEATs did not show it (custom_mode {vehicle.custom_mode:#x})")
            if now_ns - max(vehicle.last_heartbeat_ns, started_ns) > MODE_CONFIRM_SILENCE_S * 1e9:
                raise VehicleError(f"vehicle {c.vid} accepted {c.what} but sent no HEARTBEAT for "
                                   f"{MODE_CONFIRM_SILENCE_S:g} s after")
        links.service()
        time.sleep(0.005)


# A disarm that the autopilot refuses while it thinks it is flying (ArduCopter
# AP_Arming_Copter::disarm, PX4 Commander::disarm: "not landed") is forced with this param2.
FORCE_DISARM = float(FORCE_ARM_MAGIC)
