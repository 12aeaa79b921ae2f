"""A lost vehicle's link back: the vehicles held by their autopilots taken back, and the payload flown home.

With every vehicle a PX4 and one lost, all three are in PX4's Hold (:mod:`.lost_vehicles`): the lost
one by its offboard failsafe, the others by command. When the lost vehicle's telemetry has been back
for ``REJOIN_AFTER_S`` without a break, the ground controller takes them back, each step confirmed by
the vehicles before the next:

1. **Hold commanded to the vehicle that came back** (an ACCEPTED that stands for ``ACK_SETTLE_S``). Its
   Hold is the failsafe's: the mode fallback's action (``Failsafe::checkModeFallback``, PX4-Autopilot
   ``src/modules/commander/failsafe/failsafe.cpp``) keeps ``ActionOptions``' default clear condition,
   WhenConditionClears (``framework.h``), so ``FailsafeBase::removeAction`` (``framework.cpp``) drops it
   as soon as the offboard signal is back, and the first setpoint it got would take it alone to
   OFFBOARD while the others still hold their positions (seen on the emulated profile without this
   step: tests/test_faults.py). A commanded Hold is the user's intention
   (``UserModeIntention::change``) and stays.
2. **The full law streamed to all**, for the payload held where it is (its measured position and
   heading), with the internal forces that make its desired link directions the measured ones
   (:mod:`gcs.internal_forces`; faded out over ``INTERNAL_FADE_S`` from step 3 on), for ``PRESTREAM_S``:
   PX4 takes OFFBOARD only with the offboard signal (``OffboardChecks::checkAndReport``), as at the
   set-up (:mod:`gcs.autopilots.px4`). A HEARTBEAT is asked of the vehicle back: should it show
   OFFBOARD (its Hold did not take), step 3 comes at once.
3. **OFFBOARD commanded to all at once**, resent every ``REJOIN_RESEND_S`` to any whose HEARTBEAT
   since the command does not show it yet (one asked for out of turn after each send; the last one
   from before the loss showed OFFBOARD too).

It begins only once the others' Holds are confirmed by their HEARTBEATs, and it begins and goes on
through step 2 only with every vehicle armed and the others still in Hold. A mode the pilot or the
autopilot chose meanwhile (Land, Position, a battery failsafe) is theirs and is never overridden, not
even by the Hold of a rejoin given up; a vehicle that rebooted is not armed.

Then the flight ends as any does: the payload flown back to its stand (no faster than
``RETURN_PEAK_SPEED_M_S`` at the move's peak), held over it, set down and the vehicles disarmed. A step
not confirmed within ``REJOIN_GIVE_UP_S`` (a refusal), the vehicle back silent again for ``lost_after_s``,
or one of the others out of Hold gives the rejoin up, once and for the flight: the vehicles are
commanded Hold again and the flight ends "held", as without the link back. So does Ctrl-C during a
rejoin. A vehicle silent again is lost again, as the first time, and that too is the flight's one try.

A mixin of :class:`gcs.loop.FlightLoop`: it uses the loop's ``config``, ``ids``, ``autopilots``, ``links``,
``system``, ``ctrl``, ``full_ctrl``, ``lost``, ``lost_force``, ``ahead``, ``internal``, ``autopilot_hold``, ``estimate``, ``trajectory``,
``stand``, ``lost_events``, ``counts``, ``back_since``, ``rejoin``, ``rejoins_given_up``, ``return_requested``,
``end_held_requested``, ``_begin_handover``, ``_degrade``, ``_command_hold``, ``_return_to_stand`` and ``_say``.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from protocol.mavlink_link import mavlink

from .internal_forces import InternalForceFade, matching_internal_forces
from .trajectory import Hover, ReturnToRest, yaw_of

# The lost vehicle's telemetry back this long, without a gap of stale_after_s, before it is taken back.
REJOIN_AFTER_S = 1.0
# The full law's setpoints streamed to every vehicle this long before OFFBOARD is commanded: PX4 asks
# for a stream before the switch (docs/en/flight_modes/offboard.md), and it must be flowing to the one
# that came back, which got none while it was lost.
PRESTREAM_S = 0.5
# A mode command not confirmed yet is sent again this often (flight time): a HEARTBEAT, asked for out
# of turn after each send, takes a round trip to show it.
REJOIN_RESEND_S = 0.5
# PX4 acknowledges a mode command twice: its MAVLink receiver ACCEPTED at once, then the commander its
# own result (gcs.autopilots.base.confirm_modes); an ACCEPTED that has stood this long (flight time)
# has had the second one's time.
ACK_SETTLE_S = 0.2
# The law takes the links over where they hang (their directions 20-45 degrees from its own after a
# PX4 Hold) and turns them to its own directions over this long (flight time) from the OFFBOARD command.
INTERNAL_FADE_S = 6.0
# A step not confirmed in this long gives the rejoin up (flight time).
REJOIN_GIVE_UP_S = 5.0
# The return from where the payload was held: the degree-9 rest-to-rest move peaks at 2.46 times its
# mean speed; this is the paper's figure-eight's own top speed, about.
RETURN_PEAK_SPEED_M_S = 1.5
SMOOTH_STEP_PEAK_RATIO = 2.4609375  # max of d/dtau (126 tau^5 - 420 tau^6 + 540 tau^7 - 315 tau^8 + 70 tau^9)

HOLD_STEP, PRESTREAM_STEP, OFFBOARD_STEP = "hold", "prestream", "offboard"


@dataclass
class Rejoin:
    """A rejoin under way: its step, since when, and the mode commands sent in it."""

    vehicles: list[int]  # the lost ones that came back
    step: str
    since_s: float
    sent_at_s: dict = field(default_factory=dict)  # vehicle id -> flight time of its last mode command
    sent_ns: dict = field(default_factory=dict)  # vehicle id -> monotonic ns of its first one in this step
    accepted_at_s: dict = field(default_factory=dict)  # vehicle id -> flight time its ACCEPTED was first seen
    refusals: set = field(default_factory=set)  # vehicles whose refusal was reported in this step


class LostVehicleRejoin:
    """FlightLoop's taking back of vehicles held by their autopilots (see the module docstring)."""

    def _may_rejoin(self) -> bool:
        """Vehicles are in their autopilots' hold and could still be taken back: rejoins are on, none was
        given up (one try a flight), no Ctrl-C asked for the end, and every autopilot has a flying mode."""
        return (self.config.rejoin and bool(self.autopilot_hold) and not self.end_held_requested
                and not self.rejoins_given_up
                and all(getattr(self.autopilots.get(v), "flying_mode", None) is not None for v in self.ids))

    def _check_rejoin(self, t: float, ages: dict) -> None:
        """Watch the lost vehicles' telemetry and move the rejoin on by a step when its condition is met."""
        if not self._may_rejoin():
            return  # one try a flight: given up, the vehicles stay in their hold
        for vid in self.lost:
            if ages[f"vehicle {vid}"] <= self.config.stale_after_s:
                self.back_since.setdefault(vid, t)
            else:
                self.back_since.pop(vid, None)
        r = self.rejoin
        if r is None:
            # Each of the others' Hold confirmed by its HEARTBEAT first (a HEARTBEAT lost, or a Hold refused
            # once, only makes it wait).
            held = [v for v in self.autopilot_hold if v not in self.lost]
            if (self.lost and all(v in self.back_since and t - self.back_since[v] >= REJOIN_AFTER_S for v in self.lost)
                    and set(held) <= self.hold_confirmed and self._still_held(t, "not begun") is None):
                self._start_rejoin(t)
            return
        if r.step != OFFBOARD_STEP:
            # Silent again for lost_after_s: lost again (in the OFFBOARD step _check_lost says so, the
            # vehicle being no longer lost); a shorter gap in a radio link is ridden through.
            if any(ages[f"vehicle {v}"] > self.config.lost_after_s for v in r.vehicles):
                return self._give_up_rejoin(t, f"vehicle(s) {r.vehicles} silent again")
            why = self._still_held(t, "given up")
            if why is not None:
                return self._give_up_rejoin(t, why)
        if t - r.since_s >= REJOIN_GIVE_UP_S:
            return self._give_up_rejoin(t, f"step '{r.step}' not confirmed in {REJOIN_GIVE_UP_S:g} s")
        if r.step == HOLD_STEP:
            waiting = [v for v in r.vehicles if not self._mode_accepted(t, r, v)]
            self._resend(t, r, waiting, self.autopilots[r.vehicles[0]].hold_mode)
            if not waiting:
                self._stream_full_law(t)
        elif r.step == PRESTREAM_STEP:
            early = [v for v in r.vehicles if self._shows(r, v, self.autopilots[v].in_flying_mode)]
            if early:  # the commanded Hold did not take: it flies the law alone, so the others at once
                self._say(t, f"vehicle(s) {early} in OFFBOARD before the command: OFFBOARD for all now", error=True)
            if early or t - r.since_s >= PRESTREAM_S:
                self._command_flying_mode(t)
        else:
            waiting = [v for v in self.ids if not self._shows(r, v, self.autopilots[v].in_flying_mode)]
            self._resend(t, r, waiting, self.autopilots[self.ids[0]].flying_mode)
            if not waiting:
                self._rejoined(t)

    def _left_alone(self) -> list[int]:
        """The vehicles the rejoin must not touch: not armed (one that rebooted), or out of the Hold their
        HEARTBEAT had confirmed (a mode the pilot or the autopilot chose meanwhile: Land, Position, a
        battery failsafe, is theirs). Before OFFBOARD every other vehicle must be neither."""
        back = self.rejoin.vehicles if self.rejoin is not None else sorted(self.lost)
        return [v for v in self.ids if not self.links.vehicles[v].armed
                or (v not in back and v in self.hold_confirmed and not self.autopilots[v].in_hold(self.links.vehicles[v]))]

    def _still_held(self, t: float, what: str) -> str | None:
        """Why the rejoin cannot go on (:meth:`_left_alone`), or None. Not begun for that reason, it is not
        tried again this flight (said once)."""
        left = self._left_alone()
        if not left:
            return None
        why = f"vehicle(s) {left} not armed or out of Hold (the pilot's or the autopilot's choice)"
        if what == "not begun":
            self.rejoins_given_up += 1
            self.lost_events[-1].update(rejoin_given_up=why)
            self._say(t, f"rejoin not begun: {why}", error=True)
        return why

    def _start_rejoin(self, t: float) -> None:
        back = sorted(self.lost)
        self.rejoin = Rejoin(vehicles=back, step=HOLD_STEP, since_s=t)
        self._say(t, f"vehicle(s) {back} back for {REJOIN_AFTER_S:g} s: rejoining (Hold commanded to them, then "
                     "the full law streamed, then OFFBOARD for all)")
        for vid in back:
            self._send_mode(t, self.rejoin, vid, self.autopilots[vid].hold_mode)

    def _stream_full_law(self, t: float) -> None:
        """Step 2: every vehicle flies the full law again, as far as the ground controller is concerned:
        held where the payload is, streamed to all (PX4 flies it only once in OFFBOARD)."""
        r = self.rejoin
        self.lost.clear()
        self.ctrl = self.full_ctrl
        self.lost_force = None
        self.ahead = None  # prepared with the degraded allocation
        state = self.estimate[1]
        self.trajectory = Hover(position=tuple(float(x) for x in state.x0), yaw_rad=yaw_of(state.R0))
        forces = matching_internal_forces(self.system, state.R0, state.q)
        self.internal = InternalForceFade(forces, INTERNAL_FADE_S) if forces is not None else None
        if forces is None:
            self._say(t, "the links do not hang as a payload at rest would (a tension near zero): the law takes "
                         "them over with its own directions", error=True)
        self.rejoin = Rejoin(vehicles=r.vehicles, step=PRESTREAM_STEP, since_s=t)
        for vid in r.vehicles:  # a HEARTBEAT now: if the commanded Hold did not take, it shows OFFBOARD
            self.rejoin.sent_ns[vid] = time.monotonic_ns()
            self.links.request_message(vid, mavlink.MAVLINK_MSG_ID_HEARTBEAT)
        self._say(t, f"vehicles {r.vehicles} in commanded Hold: the full law streamed to all, the payload held at "
                     f"({state.x0[0]:.2f}, {state.x0[1]:.2f}, {state.x0[2]:.2f}) m NED")

    def _command_flying_mode(self, t: float) -> None:
        r = self.rejoin
        self.rejoin = Rejoin(vehicles=r.vehicles, step=OFFBOARD_STEP, since_s=t)
        if self.internal is not None:
            self.internal.start_s = t  # the vehicles fly the law from about now: its own directions in INTERNAL_FADE_S
        self.hold_confirmed.clear()
        for vid in self.ids:
            self._send_mode(t, self.rejoin, vid, self.autopilots[vid].flying_mode)

    def _rejoined(self, t: float) -> None:
        """All in OFFBOARD: the flight's end, from where the payload was held."""
        r = self.rejoin
        self.rejoin = None
        self.autopilot_hold = []
        self.back_since.clear()
        self.return_requested = False  # an earlier Ctrl-C's: the next one goes on with this return
        held_at = self.trajectory.at(t)
        distance = float(np.linalg.norm(held_at.position - self.stand))
        duration = max(self.config.return_s, SMOOTH_STEP_PEAK_RATIO * distance / RETURN_PEAK_SPEED_M_S)
        self._return_to_stand(t, ReturnToRest(held_at, tuple(self.stand), duration))
        self.lost_events[-1].update(rejoined_at_s=round(t, 3), rejoin_commands=self.counts["rejoin_commands"])
        self._say(t, f"vehicle(s) {r.vehicles} rejoined: all in OFFBOARD; the payload flown {distance:.2f} m back to "
                     f"its stand in {duration:.1f} s, to be landed there")

    def _give_up_rejoin(self, t: float, why: str) -> None:
        """Back to the autopilots' hold, for every vehicle: the flight then ends "held"."""
        r = self.rejoin
        self.rejoin = None
        self.rejoins_given_up += 1
        self.lost_events[-1].update(rejoin_given_up=why)
        if r.step == HOLD_STEP:  # nothing changed yet but the Hold commanded to the ones that came back
            self._say(t, f"rejoin given up ({why}): vehicles stay in their autopilots' hold", error=True)
            return
        self.lost.update(r.vehicles)
        self._degrade(r.vehicles)  # self.ctrl is the full law since step 2
        left = self._left_alone()  # a pilot's Land or a vehicle not armed is not overridden here either
        self._begin_handover(t, [v for v in self.ids if v not in self.lost])
        self.hold_confirmed.update(left)  # nothing resent to them
        for vid in self.ids:
            if vid not in left:
                self._command_hold(t, vid)
        self._say(t, f"rejoin given up ({why}): Hold commanded to every vehicle again"
                     + (f" but {left}, left as they are" if left else ""), error=True)

    def _send_mode(self, t: float, r: Rejoin, vid: int, mode: tuple) -> None:
        r.sent_at_s[vid] = t
        r.sent_ns.setdefault(vid, time.monotonic_ns())  # before the send: an ACK may be in before it returns
        self.links.send_mode(vid, mode)
        self.counts["rejoin_commands"] += 1

    def _resend(self, t: float, r: Rejoin, waiting: list[int], mode: tuple) -> None:
        """The mode command again to each vehicle in ``waiting`` whose last one is REJOIN_RESEND_S old;
        a refusal (an ACK other than ACCEPTED) reported once per vehicle and step."""
        for vid in waiting:
            result = self.links.mode_answer_since(vid, r.sent_ns.get(vid, 0))
            if result not in (None, mavlink.MAV_RESULT_ACCEPTED) and vid not in r.refusals:
                r.refusals.add(vid)
                self._say(t, f"vehicle {vid}: mode command refused in rejoin step '{r.step}': "
                             f"{self.links.refusal(vid, result)}", error=True)
            if t - r.sent_at_s.get(vid, -np.inf) >= REJOIN_RESEND_S:
                self._send_mode(t, r, vid, mode)

    def _mode_accepted(self, t: float, r: Rejoin, vid: int) -> bool:
        """The mode command answered ACCEPTED since this step's first one, and still so ``ACK_SETTLE_S``
        after that answer came (PX4's commander may follow its MAVLink receiver's ACCEPTED with a refusal)."""
        if vid not in r.sent_ns or self.links.mode_answer_since(vid, r.sent_ns[vid]) != mavlink.MAV_RESULT_ACCEPTED:
            r.accepted_at_s.pop(vid, None)
            return False
        return t - r.accepted_at_s.setdefault(vid, t) >= ACK_SETTLE_S

    def _shows(self, r: Rejoin, vid: int, in_mode) -> bool:
        """A HEARTBEAT received since this step's first command to ``vid`` (or its request) shows the mode:
        the last one before the command (vehicle 2's from before its loss showed OFFBOARD) does not count."""
        v = self.links.vehicles[vid]
        return vid in r.sent_ns and v.last_heartbeat_ns > r.sent_ns[vid] and in_mode(v)
