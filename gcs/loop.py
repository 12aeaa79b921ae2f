"""The ground controller's control loop in flight: from each tick's inputs to its SET_ATTITUDE_TARGETs.

Each control cycle starts when a new payload/link sample arrives over Zenoh; it
fuses that with each vehicle's newest ATTITUDE_QUATERNION, computes the paper's
commands, and sends one SET_ATTITUDE_TARGET per vehicle whose ``time_boot_ms``
is the time of the state it was computed from. The trajectory clock is the
plant's flight time, so a held system (on its stand) is commanded with the
trajectory's start.

At the end of the trajectory (or on Ctrl-C) the payload is flown back to where it
started with a smooth point-to-point move, held there, and the vehicles are
disarmed over the stand.

A vehicle whose telemetry stays away longer than ``lost_after_s`` is lost
(for the rest of the flight, unless it is a PX4 whose link comes back: :mod:`.rejoin`):
it gets no more setpoints (its own failsafe flies it), the rank of P over the
vehicles left is checked and reported, and the payload is brought smoothly to a
stop and held where it is; where every vehicle is a PX4, by their own Hold, and the
flight then ends "held" in the air (see :meth:`FlightLoop._check_lost`), unless the lost
vehicle's link comes back: then all are taken back to OFFBOARD and the payload is flown
home and landed (:mod:`.rejoin`).

Concerns in their own files, as mixins of :class:`FlightLoop`: waiting for inputs
(:mod:`.input_wait`), the end sequence (:mod:`.landing`), lost vehicles (:mod:`.lost_vehicles`) and their
rejoin (:mod:`.rejoin`).
What a flight is given and returns is :mod:`.flight`; connecting, waiting and setting up before the
loop, :mod:`.ground_station`.
"""

from __future__ import annotations

import contextlib
import logging
import select
import signal
import sys
import threading
import time

import numpy as np

from protocol import zenoh_link
from protocol.errors import StateError
from protocol.geometry import so3_exp
from protocol.state import SystemState
from protocol.system import normalized_from_thrust

from .control import ControlError, Controller
from .flight import ConnectionTimeout, FlightResult, FlyConfig
from .input_wait import CLOCK_TOLERANCE_MS, InputWaiting
from .inputs import InputHealth, links_from_vehicles, reference_now
from .landing import EndSequence
from .lost_vehicles import LostVehicleHold
from .metrics import FlightLog
from .position_integral import PositionIntegral
from .predictor import align_vehicles, predict, whole_ticks
from .rejoin import LostVehicleRejoin
from .trajectory import Hover, named
from .vehicles import VehicleLinks

log = logging.getLogger("gcs")

# Clock mapping (see .clocks): TIMESYNC every 40th cycle (5 Hz at 200 Hz) that has its payload
# sample, just before that cycle's setpoints: a plant in lockstep is then holding its clock at the
# state's time, so the exchange is exact.
TIMESYNC_EVERY_CYCLES = 40
CLOCK_SYNC_WAIT_S = 0.05  # see FlightLoop._sync_clocks_exactly


class FlightLoop(InputWaiting, EndSequence, LostVehicleHold, LostVehicleRejoin):
    """One flight's control cycles; see the module docstring for the sequence."""

    def __init__(self, config: FlyConfig, links: VehicleLinks, inputs, ctrl: Controller, autopilots=None):
        self.config, self.links, self.inputs = config, links, inputs
        s = self.system = config.system
        self.ctrl = self.full_ctrl = ctrl  # ctrl is replaced by a degraded one while vehicles are lost
        self.stand = inputs.latest()[0].x0.copy()
        self.trajectory = (Hover(position=tuple(self.stand + np.array([0.0, 0.0, -0.5])))
                           if config.trajectory == "hover" else named(config.trajectory))
        self.ids = [int(v) for v in s.vehicle_ids]
        self.vehicles = [links.vehicles[v] for v in self.ids]
        self.autopilots = autopilots or {}
        self.type_masks = np.array([self.autopilots[v].type_mask if v in self.autopilots else 0 for v in self.ids])
        self.attitude_lead_s = config.system.controller_gains.attitude_lead_scale * np.array(
            [self.autopilots[v].attitude_lead_s if v in self.autopilots else (0.0,) * 3 for v in self.ids])
        self.leading = bool(self.attitude_lead_s.any())
        if self.leading:  # the autopilots' set-up logged 1/P; this is what is sent, the system's scale applied
            log.info("attitude lead (s, roll/pitch/yaw) per vehicle: %s", {v: [round(float(x), 4) for x in lead] for v, lead
                                                                          in zip(self.ids, self.attitude_lead_s)})
        gains = config.system.controller_gains
        self.integral = PositionIntegral(gains.k_x0, gains.k_i0)  # off (k_i0 = 0) unless the system asks
        self.period = 1.0 / config.control_rate_hz
        self.next_tick_ns = 0  # when the first input of the next tick is expected (monotonic)
        self.vehicle_names = [f"vehicle {v}" for v in self.ids]  # their entries in the input times and ages
        self.health = InputHealth(config.stale_after_s, ["payload", "links"] + self.vehicle_names)
        self.ending = False
        self.return_requested = False  # Ctrl-C once: end the trajectory now and land (see run)
        self.ctrl_c_pending = 0  # SIGINTs counted, not yet taken between cycles (_ctrl_c_between_cycles)
        self.end_held_requested = False  # Ctrl-C with vehicles in their autopilots' hold: end the flight "held"
        self.disarm_at = None
        self.rows = []
        self.last_payload_seq = -1
        self.last_cycle_ms = -1
        self.counts = dict(missed=0, saturated=0, slack=0, control_errors=0, cycles=0, fallback_cycles=0,
                           dead_reckoning_cycles=0, withheld_setpoints=0, reconstructed_links=0, forced_disarms=0,
                           zenoh_presence_losses=0, hold_commands=0, rejoin_commands=0)
        self.compute, self.input_wait, self.timeline = [], [], []
        self.ahead = None  # (reference time, reference, feed-forward, trajectory) prepared for the next tick
        self.estimate = None  # (flight time, state) last used, the base of predictions through input gaps
        self.in_gap = False  # the last cycle had no payload sample
        self.next_progress = 0.0
        self.lost: set[int] = set()  # vehicle ids lost (for the rest of the flight, but for a PX4 rejoin: gcs.rejoin)
        self.autopilot_hold: list[int] = []  # vehicles handed to their autopilots' own hold (gcs.lost_vehicles)
        self.hold_commanded_at: dict[int, float] = {}  # flight time of each one's last mode command
        self.hold_confirmed: set[int] = set()  # those whose HEARTBEAT has shown the hold
        self.hold_first_sent_ns: dict[int, int] = {}  # monotonic ns of each one's first mode command (its ACKs after)
        self.hold_refusals: set[int] = set()  # those whose refusal of the hold was reported
        self.handed_at = 0.0  # flight time of the last handover to the autopilots' hold
        self.lost_events: list[dict] = []
        self.back_reported: set[int] = set()
        self.back_since: dict[int, float] = {}  # lost vehicle id -> flight time its telemetry came back (gcs.rejoin)
        self.rejoin = None  # a gcs.rejoin.Rejoin under way
        self.internal = None  # a gcs.internal_forces.InternalForceFade: the law's entry where the links hang (rejoin)
        self.rejoins_given_up = 0
        self.held_wait_said = False  # "waiting past the flight's end for a lost link" said (gcs.lost_vehicles)
        self.waiting_over_stand = False
        self.last_phase = None
        self.plant_present = inputs.presence.ready  # the plant's liveliness token seen (Zenoh reaches it: router, network, plant)
        self.presence_losses_seen = inputs.presence.losses  # its disappearances before the flight are not the flight's

    # -- inputs ----------------------------------------------------------------------

    def _times(self, payload, link_sample) -> dict:
        times = {"payload": payload.header.sim_time, "links": link_sample.header.sim_time}
        for vid, v in zip(self.ids, self.vehicles):
            times[f"vehicle {vid}"] = v.attitude_time_ms / 1000.0
        return times

    def run(self) -> FlightResult:
        """Fly until the plant reports the payload landed or crashed, or (vehicles handed to their
        autopilots' hold) until the flight's end, "held".

        Ctrl-C (SIGINT) once in flight ends the trajectory where it is: the payload is flown back to
        its stand and landed as at the trajectory's end (disarming in the air would drop it). Ctrl-C
        again, or before take-off, disarms at once, where the vehicles are. With the vehicles in their
        autopilots' hold, Ctrl-C ends the flight "held" and disarms nobody.
        """
        outcome = None
        with self._ctrl_c_between_cycles():
            while outcome is None:
                outcome = self._fly_until_interrupted()
        if self.config.progress:
            print(file=sys.stderr)
        return self._result(outcome)

    @contextlib.contextmanager
    def _ctrl_c_between_cycles(self):
        """SIGINT counted by its handler and raised as KeyboardInterrupt by the loop between cycles
        (:meth:`_take_ctrl_c`), not wherever the signal lands: raised inside a compiled kernel (numba's
        ``control_kernel.update``) it came out as a SystemError and ended ``gcs fly`` with a traceback, the
        vehicles left as they were (a CI run's Ctrl-C test). Only where SIGINT would raise KeyboardInterrupt
        anyway (Python's default handler, in the main thread); elsewhere nothing changes."""
        if (threading.current_thread() is not threading.main_thread()
                or signal.getsignal(signal.SIGINT) is not signal.default_int_handler):
            yield
            return
        signal.signal(signal.SIGINT, self._count_ctrl_c)
        try:
            yield
        finally:
            signal.signal(signal.SIGINT, signal.default_int_handler)

    def _count_ctrl_c(self, signum, frame) -> None:
        self.ctrl_c_pending += 1

    def _take_ctrl_c(self) -> None:
        """A Ctrl-C counted since the last cycle, as KeyboardInterrupt (see :meth:`_ctrl_c_between_cycles`)."""
        if self.ctrl_c_pending:
            self.ctrl_c_pending -= 1
            raise KeyboardInterrupt

    def _fly_until_interrupted(self) -> str | None:
        """:meth:`_fly`, and what a Ctrl-C in it does by the flight's state: the outcome, or None to fly on."""
        try:
            return self._fly()
        except KeyboardInterrupt:
            pass
        if self.autopilot_hold:
            self.end_held_requested = True  # _fly ends "held" at its next cycle
            log.warning("interrupted: the vehicles stay in their autopilots' hold, armed, in the air")
        elif self.last_phase != zenoh_link.PHASE_FLYING:
            log.warning("interrupted before take-off: disarming now (the payload is on its stand)")
            self._disarm_all()
            return "interrupted"
        elif self.return_requested:
            log.warning("interrupted again: disarming now, where the vehicles are")
            self._disarm_all()
            return "interrupted"
        elif self.ending:  # the return began at the trajectory's end (or a rejoin's): go on with it
            self.return_requested = True
            log.warning("interrupted: already flying the payload back to its stand and landing "
                        "(Ctrl-C again: disarm now)")
        else:
            self.return_requested = True
            log.warning("interrupted: flying the payload back to its stand and landing "
                        "(Ctrl-C again: disarm now)")
        return None

    def _fly(self) -> str:
        """The control loop; returns the plant's outcome ("landed" or "crashed"), or "held"."""
        last_input_ns = time.monotonic_ns()
        while True:
            self._take_ctrl_c()
            self._wait()
            self._take_ctrl_c()
            payload, link_sample = self.inputs.latest()
            # a tick is commanded once: a payload sample of a tick already commanded is only stored
            new_payload = (payload.header.seq > self.last_payload_seq
                           and int(round(payload.header.sim_time * 1000)) > self.last_cycle_ms)
            if (self.config.lockstep and payload.header.phase == zenoh_link.PHASE_FLYING
                    and self.last_phase != zenoh_link.PHASE_FLYING and payload.header.seq > self.last_payload_seq):
                # The flight's first tick, which the plant holds until it is answered: commanded whatever
                # tick a cycle before it took from the vehicles' telemetry (their clocks' mapping, before
                # the flight, is only as good as real-time exchanges with a held firmware make it).
                new_payload = True
            newest_attitude_ms = max(v.attitude_time_ms for v in self.vehicles)
            new_attitude = (newest_attitude_ms - CLOCK_TOLERANCE_MS
                            > max(self.last_cycle_ms, int(round(payload.header.sim_time * 1000))))
            if not new_payload and new_attitude:
                # Vehicles report a newer tick than the payload: give its payload sample a moment.
                new_payload = self._await_payload(newest_attitude_ms)
                payload, link_sample = self.inputs.latest()
            if not new_payload and not new_attitude:
                if time.monotonic_ns() - last_input_ns > 3e9:
                    raise ConnectionTimeout("no new payload samples or vehicle telemetry from the plant for 3 s")
                continue
            last_input_ns = time.monotonic_ns()
            skipped = False
            if new_payload:
                self._complete_tick(payload)
                payload, link_sample = self.inputs.latest()
                # a sample missed before this one: the plant may have stepped on without us (a lockstep
                # timeout), and this tick's vehicle samples are no measure of the mapping's lead
                skipped = self.last_payload_seq >= 0 and payload.header.seq - self.last_payload_seq > 1
                if self.last_payload_seq >= 0:
                    self.counts["missed"] += max(0, payload.header.seq - self.last_payload_seq - 1)
                self.last_payload_seq = payload.header.seq
                state_ms = int(round(payload.header.sim_time * 1000))
            else:  # no payload sample for this tick: fly on the vehicles' telemetry, payload predicted
                self.counts["fallback_cycles"] += 1
                state_ms = newest_attitude_ms
                if self.config.lockstep and payload.header.phase == zenoh_link.PHASE_FLYING:
                    # onto the plant's ticks, as a lag is below: the mapping's error differs from run to run
                    tick_ms = int(round(payload.header.sim_time * 1000))
                    state_ms = tick_ms + int(whole_ticks(np.array([state_ms - tick_ms]), round(self.period * 1000),
                                                         CLOCK_TOLERANCE_MS)[0])
            phase = payload.header.phase
            self._expect_next_tick(state_ms, new_payload, self.config.lockstep and phase == zenoh_link.PHASE_FLYING)
            self.in_gap = not new_payload
            if self.config.lockstep and phase == zenoh_link.PHASE_FLYING:
                self.links.time_held_replies(state_ms / 1000.0)
            if phase != self.last_phase and phase == zenoh_link.PHASE_FLYING and self.config.lockstep:
                self._sync_clocks_exactly()  # before any of this tick's vehicle times is looked at
            self.last_phase = phase
            if new_payload and not skipped and self.config.lockstep and phase == zenoh_link.PHASE_FLYING:
                self._measure_clock_leads(state_ms)  # after the flight's first exact mapping, above
            if phase in (zenoh_link.PHASE_CRASHED, zenoh_link.PHASE_LANDED):
                return "crashed" if phase == zenoh_link.PHASE_CRASHED else "landed"
            # Flight time of the state used: the payload sample's (exact, from the plant's step count),
            # moved on by how far the vehicles' tick is past it in a cycle without a payload sample.
            t = payload.header.flight_time
            if not new_payload:  # in whole ms: from the plant's times as floats the sum fell on either side of a ms
                t += (state_ms - int(round(payload.header.sim_time * 1000))) / 1000.0
            times = self._times(payload, link_sample)
            held = self.config.lockstep and new_payload and phase == zenoh_link.PHASE_FLYING
            now = reference_now(times, self.vehicle_names, CLOCK_TOLERANCE_MS / 1e3, held)
            ages = self.health.update(times, t, now=now)
            self._watch_presence(t)
            self._check_lost(t, ages)
            self._check_rejoin(t, ages)
            if self.autopilot_hold:
                # Their autopilots hold them; nothing brings the payload back to its stand or lands it
                # unless the lost vehicle's link comes back (gcs.rejoin). The flight ends when it would
                # have (up to --held-wait later while a rejoin is possible; or on Ctrl-C), nobody
                # disarmed; a rejoin under way is finished or given up first, and each vehicle's hold is
                # confirmed by its HEARTBEAT first (or HELD_END_AFTER_S has passed since the handover,
                # its command resent meanwhile).
                if self.end_held_requested and self.rejoin is not None:
                    self._give_up_rejoin(t, "interrupted")
                if self.rejoin is None:
                    self._keep_handing_to_hold(t)
                if self._held_flight_over(t):
                    held = {str(vid): vid in self.hold_confirmed and self.autopilots[vid].in_hold(self.links.vehicles[vid])
                            for vid in self.autopilot_hold}
                    self.lost_events[-1].update(in_hold_at_end=held, hold_commands=self.counts["hold_commands"])
                    self._say(t, f"flight ended with vehicles {self.autopilot_hold} in their autopilots' hold "
                                 f"(HEARTBEAT shows it: {held}); they are still armed and flying", error=True)
                    return "held"
            elif self._end_sequence(t):
                continue
            self._cycle(t, state_ms, payload, link_sample, ages, phase)

    def _watch_presence(self, t: float) -> None:
        """Flag the plant's liveliness token going and coming back: Zenoh lost the path to the plant
        (a router restarted, a network cut, the plant's session closed), which stale samples alone
        cannot tell from a slow plant. The samples' own staleness drives what is flown."""
        presence = self.inputs.presence
        present, losses = presence.ready, presence.losses
        new_losses = losses - self.presence_losses_seen
        if present == self.plant_present and not new_losses:
            return
        for _ in range(new_losses):  # each one, however short: the flag alone can be back before we look
            self.counts["zenoh_presence_losses"] += 1
            self._say(t, "Zenoh: plant's liveliness token gone (router, network or plant down?)")
        self.presence_losses_seen = losses
        if present and (new_losses or not self.plant_present):
            self._say(t, "Zenoh: plant present again (liveliness token back)")
        self.plant_present = present

    def _measure_clock_leads(self, tick_ms: int) -> None:
        """A lockstep tick the plant holds: how far each vehicle's clock mapping runs past it
        (:meth:`gcs.clocks.VehicleClock.observe_held_tick`)."""
        for vid, v in zip(self.ids, self.vehicles):
            if v.clock.synced and v.attitude_boot_ms >= 0:
                v.clock.observe_held_tick(v.attitude_time_ms - tick_ms)

    def _sync_clocks_exactly(self) -> None:
        """At the start of a lockstep flight: map every vehicle's clock before the first setpoint.

        While the plant was held it ran in real time, and a TIMESYNC exchange then is good to a
        few milliseconds at best (the plant's clock and ours do not keep step exactly); the first
        setpoints must say which state they answer to within half a period, or the plant would
        take one for another. From now on the plant holds its clock at this state's time until our
        setpoints arrive, so an exchange now is exact: wait for the answers (a few tenths of a ms
        here), up to ``CLOCK_SYNC_WAIT_S`` for a link that delays them.
        """
        synced = [vid for vid in self.ids if self.links.vehicles[vid].clock.synced]
        before = {vid: self.links.vehicles[vid].clock.replies for vid in synced}
        for vid in self.ids:
            self.links.vehicles[vid].clock.exact_from(self.inputs.latest()[0].header.sim_time)
        self.links.request_timesync(synced)
        deadline = time.monotonic() + CLOCK_SYNC_WAIT_S
        started = time.monotonic()
        while any(self.links.vehicles[vid].clock.replies == before[vid] for vid in synced):
            if time.monotonic() > deadline:
                break
            if not self.links.service():
                select.select([self.links], [], [], 0.0005)
        # In the run's summary: whether the flight started on exact mappings (a firmware, held, cannot answer).
        self.counts["flight_start_sync"] = dict(
            answered=sum(self.links.vehicles[vid].clock.replies != before[vid] for vid in synced), asked=len(synced),
            wait_ms=round((time.monotonic() - started) * 1e3, 2))

    def _say(self, t: float, text: str, error: bool = False) -> None:
        (log.error if error else log.warning)("t=%.3f s: %s", t, text)
        self.health.events.append((round(t, 3), text))

    def _state(self, payload, link_sample, ages) -> SystemState:
        q, omega = link_sample.q, link_sample.omega
        cfg = self.config
        if (ages["links"] > cfg.stale_after_s and ages["payload"] <= cfg.stale_after_s
                and all(v.position is not None for v in self.vehicles)):
            # Link samples are missing but the payload is not: the vehicles' own positions give the links.
            q, omega = links_from_vehicles(self.system, payload, np.array([v.position for v in self.vehicles]),
                                           np.array([v.velocity for v in self.vehicles]))
            self.counts["reconstructed_links"] += 1
        return SystemState(
            x0=payload.x0, v0=payload.v0, R0=payload.R0, Omega0=payload.Omega0, q=q, omega=omega,
            R=np.array([v.attitude for v in self.vehicles]), Omega=np.array([v.body_rate for v in self.vehicles]),
        )

    def _cycle(self, t, state_ms, payload, link_sample, ages, phase):
        cfg = self.config
        started = time.perf_counter_ns()
        self.links.reference.observe()
        self.input_wait.append((time.monotonic_ns() - max(self.inputs.payload_arrival_ns, self.inputs.links_arrival_ns)) / 1e6)
        fresh = [i for i, vid in enumerate(self.ids)
                 if vid not in self.lost and ages[f"vehicle {vid}"] <= cfg.max_input_age_s]
        gap = ages["payload"] > 0.5 * self.period  # this tick's payload sample is missing
        dead_reckoning = gap and self.estimate is not None
        if ages["payload"] > cfg.max_input_age_s or not fresh:
            self.counts["withheld_setpoints"] += len(self.ids)
            return
        try:
            measured = self._state(payload, link_sample, ages)
            if phase == zenoh_link.PHASE_HELD:
                # On the stand nothing moves: the measured state is the state at any time, and a
                # prediction (over input ages that depend on the machine's timing) would only make
                # the commands waiting for the start differ from run to run.
                now = state = measured
            elif dead_reckoning:
                # No payload sample for this tick: carry the last estimate on along the closed-loop
                # model, one control period at a time, with the vehicles' measured attitudes.
                # (The vehicles' positions cannot stand in: with links near vertical they do not
                # determine the payload's horizontal position.)
                base_t, base = self.estimate
                now = predict(self.ctrl, base.replace(R=measured.R, Omega=measured.Omega), self.trajectory, base_t,
                              t - base_t)
                self.counts["dead_reckoning_cycles"] += 1
            else:
                # Vehicles' attitudes brought up to the payload sample's time (their lag is measured),
                # then the whole state over the payload sample's own age.
                resolution = CLOCK_TOLERANCE_MS / 1e3 + 1e-9
                lag = np.array([ages[f"vehicle {vid}"] - ages["payload"] for vid in self.ids])
                if self.config.lockstep and phase == zenoh_link.PHASE_FLYING:
                    lag = whole_ticks(lag, self.period, resolution)
                lag[lag <= resolution] = 0.0
                now = align_vehicles(measured, lag)
                if ages["payload"] > resolution:
                    now = predict(self.ctrl, now, self.trajectory, t - ages["payload"], ages["payload"])
            if phase != zenoh_link.PHASE_HELD:
                # The known delay still to come: the command computed now acts that much later.
                state = predict(self.ctrl, now, self.trajectory, t, cfg.compensate_s) if cfg.compensate_s > 0 else now
            self.estimate = (t, now)
            t_ref = t + cfg.compensate_s
            ahead = self.ahead
            if ahead is not None and abs(ahead[0] - t_ref) < 1e-9 and ahead[3] is self.trajectory:
                reference, feedforward = ahead[1], ahead[2]
            else:
                reference, feedforward = self.trajectory.at(t_ref), None
            lost_forces = self._estimate_lost_link_forces(now, reference) if self.ctrl.lost else None
            tracked = reference  # what the flight is judged against; the law may be given a shifted one
            if self.integral.active:
                if phase == zenoh_link.PHASE_FLYING and not self.ctrl.lost:  # lost vehicles: the hold's own integral
                    self.integral.update(now.x0 - reference.position, self.period)
                reference = self.integral.apply(reference)
            internal = self.internal.at(t) if self.internal is not None else None
            cmd = self.ctrl.update(t_ref, state, reference, feedforward, lost_forces, internal)
        except (StateError, ControlError) as exc:
            self.counts["control_errors"] += 1
            log.error("no setpoint this cycle: %s", exc)
            return
        send = [self.ids[i] for i in fresh]
        self.counts["withheld_setpoints"] += len(self.ids) - len(send)
        self.timeline.append((state_ms, max(self.inputs.payload_arrival_ns, self.inputs.links_arrival_ns), time.monotonic_ns()))
        idx = np.array(fresh)
        if self.counts["cycles"] % TIMESYNC_EVERY_CYCLES == 0 and not gap:
            # Only with this tick's payload sample in: through a gap in them the reference clock as
            # we reckon it stands still in lockstep (its newest sample's time), and the exchange would be wrong.
            self.links.request_timesync(send)
        if self.links.keepalive is not None:
            self.links.keepalive = None  # the set-up's stream (PX4) ends with the flight's first setpoints
        attitude = cmd.attitude[idx]
        if self.leading:  # ahead by each autopilot's lag, for those that read no rate feed-forward
            attitude = attitude @ so3_exp(cmd.body_rate[idx] * self.attitude_lead_s[idx])
        self.links.send_attitude_targets(send, state_ms, attitude, cmd.body_rate[idx],
                                         normalized_from_thrust(self.system, cmd.thrust)[idx], self.type_masks[idx])
        self.compute.append((time.perf_counter_ns() - started) / 1e6)
        self.last_cycle_ms = state_ms
        self.counts["cycles"] += 1
        self.counts["saturated"] += bool(cmd.thrust_saturated.any())
        self.counts["slack"] += bool(cmd.tension_not_positive.any())
        if phase == zenoh_link.PHASE_FLYING:
            # the reference and feed-forward of the next tick depend on time only: prepare them now
            upcoming_t = t_ref + self.period
            upcoming = self.trajectory.at(upcoming_t)
            ff = self.ctrl.link_feedforward(upcoming) if self.ctrl.feedforward != "zero" else None
            self.ahead = (upcoming_t, upcoming, ff, self.trajectory)
            at_t = tracked if t_ref == t else self.trajectory.at(t)  # log against the reference of the state's own time
            self.rows.append(dict(t=t, x0=measured.x0, x0_des=at_t.position, R0=measured.R0, R0_des=at_t.attitude,
                                  q=measured.q, q_des=cmd.q_d, R=measured.R, R_des=cmd.attitude, thrust=cmd.thrust,
                                  moment=None, tension=link_sample.tension, wall_time=time.time()))
        if cfg.progress and t >= self.next_progress:
            self.next_progress = t + 1.0
            err = np.linalg.norm(payload.x0 - self.trajectory.at(t).position)
            print(f"\r  t = {t:6.2f} s  {zenoh_link.PHASE_NAMES[phase]:8s}  payload error {err * 100:7.2f} cm  "
                  f"setpoints {self.links.setpoints_sent}", end="", file=sys.stderr, flush=True)

    def _result(self, outcome) -> FlightResult:
        def pct(values):
            a = np.array(values) if values else np.zeros(1)
            return {"p50": float(np.percentile(a, 50)), "p99": float(np.percentile(a, 99)), "max": float(a.max())}

        c = self.counts
        return FlightResult(
            log=FlightLog.from_rows(self.rows) if self.rows else None,
            outcome=outcome,
            setpoints_sent=self.links.setpoints_sent,
            cycles=c["cycles"],
            missed_samples=c["missed"],
            saturated_cycles=c["saturated"],
            slack_command_cycles=c["slack"],
            control_errors=c["control_errors"],
            bad_zenoh_samples=self.inputs.bad_samples,
            bad_datagrams=self.links.bad_datagrams,
            compute_ms=pct(self.compute),
            input_wait_ms=pct(self.input_wait),
            timeline=self.timeline,
            events=self.health.events,
            lost_vehicles=self.lost_events,
            clocks={vid: v.clock.summary() for vid, v in zip(self.ids, self.vehicles)},
            counters={**{k: v for k, v in c.items() if k not in ("missed", "saturated", "slack", "control_errors", "cycles")},
                      "stale_zenoh_samples": self.inputs.stale_samples,
                      # valid samples on the plant's keys from a second Zenoh publisher, dropped
                      "foreign_zenoh_samples": self.inputs.foreign_samples,
                      "foreign_zenoh_publishers": self.inputs.foreign_publishers,
                      "stale_vehicle_samples": sum(v.stale_samples for v in self.vehicles),
                      # packets with a vehicle's id from a connection or address not its own, dropped
                      "foreign_packets": {vid: v.foreign_packets for vid, v in zip(self.ids, self.vehicles)},
                      "foreign_sources": [[sysid, where, count] for (sysid, where), count
                                          in self.links.foreign_sources.items()],
                      # TIMESYNC challenges sent to addresses claiming a vehicle after its silence, and
                      # answered (the vehicle moved there: address_changes); samples stamped after arrival
                      "takeover_challenges": {vid: [v.takeover.sent, v.takeover.answered]
                                              for vid, v in zip(self.ids, self.vehicles)},
                      "address_changes": {vid: v.address_changes for vid, v in zip(self.ids, self.vehicles)},
                      "future_vehicle_samples": sum(v.future_samples for v in self.vehicles),
                      "vehicle_reboots": {vid: v.boot_restarts for vid, v in zip(self.ids, self.vehicles)},
                      "handler_errors": self.links.handler_errors,
                      # telemetry dropped for its signature (unsigned, wrong key, replayed), by kind
                      "signing": self.links.signing.report() if self.links.signing is not None else None},
        )
