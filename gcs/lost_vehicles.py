"""Vehicles lost in flight: declared after ``lost_after_s`` of silence, rank(P) over the
vehicles left checked and reported, and the payload held: by the vehicles' own autopilots where
each has a hold mode (PX4's Hold), else brought smoothly to rest by the payload law and held.

A mixin of :class:`gcs.loop.FlightLoop`: it uses the loop's ``config``, ``system``, ``ids``,
``autopilots``, ``links``, ``ctrl`` (replaced by the degraded controller), ``estimate``,
``trajectory`` (replaced by the hold), ``ending``, ``disarm_at``, ``period``, ``lost``, ``lost_events``,
``back_reported``, ``autopilot_hold``, ``hold_confirmed``, ``hold_commanded_at``, ``hold_first_sent_ns``,
``hold_refusals``, ``handed_at``, ``internal``, ``rejoin``, ``rejoins_given_up``, ``end_held_requested``,
``held_wait_said``, ``counts``, ``_may_rejoin`` (gcs.rejoin) and ``_say``. README "Faults" says what it can
and cannot hold.
"""

from __future__ import annotations

import time

import numpy as np

from protocol import zenoh_link
from protocol.mavlink_link import mavlink
from protocol.state import SystemState
from protocol.system import allocation_rank

from .trajectory import ReturnToRest, Then

# Integral gain (1/s², per unit payload mass) that corrects the assumed force of a lost vehicle's
# link from the payload's position error: the closed loop s³ + k_v s² + k_x s + k_i (k_x = k_v = 4)
# is stable below k_i = 16; 1 corrects in a few seconds without exciting the lost link's swing.
LOST_LINK_INTEGRAL_GAIN = 1.0
# A vehicle handed to its autopilot's hold whose HEARTBEAT does not show it yet gets the command again
# this often (flight time): as the set-up resends its commands (gcs.vehicles, every 0.5 s).
HOLD_COMMAND_RESEND_S = 0.5
# A held flight ends (at its time, or on Ctrl-C) once each vehicle's HEARTBEAT has shown the hold, or
# this long (flight time) after the handover: four resends of the command, and HEARTBEATs at 1 Hz.
HELD_END_AFTER_S = 2.0


class LostVehicleHold:
    """FlightLoop's handling of lost vehicles (see the module docstring)."""

    def _check_lost(self, t: float, ages: dict) -> None:
        """Declare vehicles silent for ``lost_after_s`` lost, and hold what is left (for the rest
        of the flight, but for the rejoin of PX4s, gcs.rejoin).

        The lost vehicle's link still hangs on the payload and its autopilot's failsafe
        (level, hover thrust) flies it: near a hover that is close to what the controller
        would command it, so the law keeps its full model and the payload is brought to a
        smooth stop where it is and held there; the trajectory is abandoned. rank(P) over
        the vehicles left says whether they could still control the payload on their own
        (the paper's (A1)); below 6 they cannot, and this hold is the safest thing left.
        """
        cfg = self.config
        for vid in sorted(self.lost - self.back_reported):
            if ages[f"vehicle {vid}"] <= cfg.stale_after_s:
                self.back_reported.add(vid)
                how = ("rejoined if it stays (gcs.rejoin)" if self._may_rejoin()
                       else "not rejoined (lost for the rest of the flight)")
                self._say(t, f"vehicle {vid} telemetry back; {how}")
        newly = [vid for vid in self.ids if vid not in self.lost and ages[f"vehicle {vid}"] > cfg.lost_after_s]
        if not newly:
            return
        self.lost.update(newly)
        if self.rejoin is not None:  # a rejoin under way (gcs.rejoin) ends with a vehicle lost again: one try a flight
            self.lost_events[-1].update(rejoin_given_up=f"vehicle(s) {newly} lost again")
            self._say(t, f"rejoin ended: vehicle(s) {newly} lost again", error=True)
            self.rejoin = None
            self.rejoins_given_up += 1
        self.back_reported -= set(newly)
        remaining = [vid for vid in self.ids if vid not in self.lost]
        self.autopilot_hold = [vid for vid in self.autopilot_hold if vid not in self.lost]
        rank = allocation_rank(self.system.attach[[self.ids.index(v) for v in remaining]])
        verdict = (f"rank(P) = {rank} < 6: they cannot control the payload's attitude on their own"
                   if rank < 6 else "rank(P) = 6: they could still control the payload")
        self._degrade(newly)
        handed = self._hand_to_autopilot_hold(t, remaining)
        # The payload law's hold: flown, or (handed over) what the setpoints still streamed follow and
        # what the flight is logged against.
        action = "none (already returning to the stand)" if self.ending else self._hold(t)
        if handed:
            action = (f"vehicles {remaining} handed to their autopilots' hold ({self.autopilots[remaining[0]].name} "
                      "Hold, AUTO.LOITER), where the lost one's failsafe is: each holds its position and the payload "
                      "hangs between them; no return to the stand and no disarm (land them from the autopilots)")
        self._say(t, f"vehicle(s) {', '.join(map(str, newly))} LOST (no telemetry for {cfg.lost_after_s:g} s); "
                     f"vehicles left {remaining}: {verdict}; action: {action}", error=True)
        self.lost_events.append(dict(vehicles=newly, at_s=round(t, 3), remaining=remaining, rank=rank, action=action))

    def _degrade(self, vehicles: list[int]) -> None:
        """The law for the vehicles left once ``vehicles`` no longer obey (``Controller.degraded``)."""
        self.ctrl = self.ctrl.degraded([self.ids.index(v) for v in vehicles])
        self.internal = None  # a rejoin's entry (gcs.rejoin), for the full law only
        # Lost links' forces, NED, from their assumed hover share; corrected by _estimate_lost_link_forces.
        self.lost_force = self.ctrl.lost_link_forces() @ self.estimate[1].R0.T
        self.ahead = None  # prepared with the old allocation

    def _hand_to_autopilot_hold(self, t: float, remaining: list[int]) -> bool:
        """Where every vehicle left has a hold mode of its own (PX4's Hold), command it and say so.

        With a PX4 lost, its failsafe (Hold, COM_OBL_RC_ACT 5) holds it where it stopped: an anchor on
        the payload. The two-vehicle payload law (rank(P) 5, the lost link's force taken as given)
        went unstable on PX4's attitude loop within 2-6 s in every variant tried (docs/
        ground_controller_on_autopilots.md, G9), and no hold of the ground controller's own could
        bring the payload anywhere but under the anchor. The vehicles' own position controllers,
        all in the same Hold, held it in every trial. The setpoint stream goes on (PX4 flies it only
        in OFFBOARD; in lockstep the plant's clock counts on it); the flight then ends "held"."""
        # Only in flight, before the end sequence's disarm (a return to the stand on the degraded law
        # crashes as any of its holds does: a PX4 cut 1 s into the return, lost at 2 s, crashed 3.8 s
        # after), and only where the lost vehicles are such an anchor too (their failsafe that hold:
        # checked on PX4 only).
        disarm_sent = self.ending and self.disarm_at is None
        if (not remaining or disarm_sent or self.last_phase != zenoh_link.PHASE_FLYING
                or any(getattr(self.autopilots.get(v), "hold_mode", None) is None for v in self.ids)):
            return False
        self._begin_handover(t, remaining)
        for vid in remaining:  # all of them, even one showing Hold now: PX4's failsafe Hold leaves for OFFBOARD
            self._command_hold(t, vid)  # once setpoints resume, a commanded Hold does not
        return True

    def _begin_handover(self, t: float, vehicles: list[int]) -> None:
        """``vehicles`` are handed to their autopilots' hold from now: each to be confirmed by a HEARTBEAT
        and its refusals said afresh (a handover after a rejoin given up is a new one)."""
        self.autopilot_hold = list(vehicles)
        self.handed_at = t
        self.hold_confirmed.clear()
        self.hold_first_sent_ns.clear()
        self.hold_refusals.clear()

    def _command_hold(self, t: float, vid: int) -> None:
        self.hold_first_sent_ns.setdefault(vid, time.monotonic_ns())  # before the send: its ACK may come at once
        self.links.send_mode(vid, self.autopilots[vid].hold_mode)
        self.hold_commanded_at[vid] = t
        self.counts["hold_commands"] += 1

    def _keep_handing_to_hold(self, t: float) -> None:
        """Until each vehicle's HEARTBEAT has shown the hold once, the mode command again every
        HOLD_COMMAND_RESEND_S of flight time: on a lossy link one command may not arrive, and a vehicle
        left in OFFBOARD would fly the degraded law's setpoints. Not after: a mode the pilot or the
        autopilot chooses then (Land, Position) is theirs."""
        for vid in self.autopilot_hold:
            if vid in self.hold_confirmed:
                continue
            v = self.links.vehicles[vid]
            # A HEARTBEAT from after the first command: the one before may show a Hold since left
            if v.last_heartbeat_ns > self.hold_first_sent_ns.get(vid, 0) and self.autopilots[vid].in_hold(v):
                self.hold_confirmed.add(vid)
                continue
            result = self.links.mode_answer_since(vid, self.hold_first_sent_ns.get(vid, 0))
            if result not in (None, mavlink.MAV_RESULT_ACCEPTED) and vid not in self.hold_refusals:
                self.hold_refusals.add(vid)  # said once; the command is resent all the same
                self._say(t, f"vehicle {vid} refused Hold: {self.links.refusal(vid, result)}", error=True)
            if t - self.hold_commanded_at[vid] >= HOLD_COMMAND_RESEND_S:
                self._command_hold(t, vid)

    def _held_flight_over(self, t: float) -> bool:
        """With vehicles in their autopilots' hold: the flight ends when it would have (trajectory, return
        and hold times), or ``held_wait_s`` later while the lost vehicles could still be rejoined
        (gcs.rejoin: their link may yet come back, and then they are landed), or on Ctrl-C; once no
        rejoin is under way and each hold is confirmed by a HEARTBEAT (or HELD_END_AFTER_S after the
        handover, its command resent meanwhile)."""
        cfg = self.config
        confirmed = set(self.autopilot_hold) <= self.hold_confirmed or t >= self.handed_at + HELD_END_AFTER_S
        end = cfg.duration_s + cfg.return_s + cfg.hold_s
        if self._may_rejoin() and t >= end and cfg.held_wait_s > 0:
            if not self.held_wait_said:
                self.held_wait_said = True
                self._say(t, f"flight time over with vehicles {self.autopilot_hold} in their autopilots' hold: waiting "
                             f"up to {cfg.held_wait_s:g} s for vehicle(s) {sorted(self.lost)} to come back, to rejoin and "
                             "land them (--held-wait; Ctrl-C ends the flight held)")
            end += cfg.held_wait_s
        due = self.end_held_requested or t >= end
        return self.rejoin is None and confirmed and due

    def _estimate_lost_link_forces(self, state: SystemState, reference) -> np.ndarray:
        """Integral action on the payload position, spent on the lost links' assumed forces (payload frame).

        Their real force is unknown (their failsafe, not the controller, flies them); a constant
        error in it shows as a steady payload position error, which this removes. (Feeding back
        a measured link tension instead made the hold chatter: a rigid link's tension answers
        the other vehicles' commands at once.)
        """
        error = state.x0 - reference.position
        k = LOST_LINK_INTEGRAL_GAIN * self.system.payload_mass * self.period / len(self.ctrl.lost)
        self.lost_force += k * error
        return self.lost_force @ state.R0  # payload frame, as Controller.update takes them

    def _hold(self, t: float) -> str:
        """Bring the reference smoothly to rest near where it is and hold there; says what it did."""
        now = self.trajectory.at(t)
        # Stop where a constant deceleration from the present velocity would: about v T / 2 ahead.
        stop = now.position + 0.5 * self.config.hold_stop_s * now.velocity
        self.trajectory = Then(self.trajectory, ReturnToRest(now, tuple(stop), self.config.hold_stop_s), t)
        return (f"hold: payload brought to rest in {self.config.hold_stop_s:g} s at "
                f"({stop[0]:.2f}, {stop[1]:.2f}, {stop[2]:.2f}) m NED and held there")
