"""Waiting for a tick's inputs: when to poll, when to sleep, how long to wait for the rest of a tick.

The control cycle (:class:`gcs.loop.FlightLoop`) starts when a tick's payload sample is in; these
methods wait for it and for the rest of the tick (links, each vehicle's attitude), spinning around
the time the tick is due and sleeping otherwise. A mixin of FlightLoop: it uses the loop's
``config``, ``links``, ``inputs``, ``vehicles``, ``period``, ``next_tick_ns``, ``last_cycle_ms``,
``last_payload_seq`` and ``in_gap``.
"""

from __future__ import annotations

import os
import select
import time

from protocol import zenoh_link

GAP_INPUT_WAIT_S = 0.002  # the wait for a payload sample once a gap in them has begun
# A vehicle's sample time on the reference clock is good to a millisecond or so (its stamp is in
# whole ms, and the clock mapping is an estimate): it belongs to a tick within this of the tick's
# time (ticks are 5 ms apart), and a lag behind the payload sample this small is not compensated.
CLOCK_TOLERANCE_MS = 2

# Waiting for inputs. A thread woken from sleep on a 2-core virtual machine starts 0.1-0.3 ms late
# (an idle virtual CPU halts, and waking it goes through the host), which is most of a 1 ms latency
# budget. So around the time the next tick is due, and for the first SPIN_LIMIT_S while a tick is
# half in, the loop polls without sleeping (yielding the CPU between polls, which lets Zenoh's own
# threads in); the rest of the time it sleeps on the MAVLink socket in short slices, as it cannot
# be woken by a Zenoh sample.
SPIN_LEAD_S = 0.0005
SPIN_LIMIT_S = 0.002
SLEEP_SLICE_S = 0.001


class InputWaiting:
    """FlightLoop's waits for its inputs (see the module docstring)."""

    def _poll(self) -> bool:
        """Read all MAVLink and Zenoh input waiting; True if any came."""
        received = self.links.service() > 0
        return self.inputs.poll() or received

    def _pause(self, waiting_since_ns: int) -> None:
        """One idle moment of a wait for inputs due now: the CPU is only yielded (to Zenoh's threads,
        say) for the first ``SPIN_LIMIT_S``, then the wait goes on in short sleeps."""
        if time.monotonic_ns() - waiting_since_ns < SPIN_LIMIT_S * 1e9:
            os.sched_yield()
        else:
            select.select([self.links], [], [], SLEEP_SLICE_S / 2)

    def _wait(self) -> None:
        """Until some input arrives, or 50 ms.

        Polls without sleeping from ``SPIN_LEAD_S`` before the next tick is due until
        ``SPIN_LIMIT_S`` after; sleeps in select() on the MAVLink socket otherwise, in slices
        of ``SLEEP_SLICE_S`` (Zenoh samples cannot wake it: see ``PlantStateSubscriber``).
        """
        end = time.monotonic_ns() + 50_000_000
        while not self._poll():
            now = time.monotonic_ns()
            if now >= end:
                return
            spin_from = self.next_tick_ns - int(SPIN_LEAD_S * 1e9)
            if now < spin_from:
                select.select([self.links], [], [], min(SLEEP_SLICE_S, (spin_from - now) / 1e9))
            elif now > self.next_tick_ns + SPIN_LIMIT_S * 1e9:  # the tick is late: stop spinning for it
                select.select([self.links], [], [], SLEEP_SLICE_S)
            else:
                os.sched_yield()

    def _tick_sent(self, wanted: bool) -> int | None:
        """If ``wanted`` (lockstep), the newest tick (ms) the plant has sent all of (its tick-end
        sample), else None. Read before the poll whose inputs it vouches for: they were sent before it."""
        return self.inputs.read_tick_end() if wanted else None

    def _complete_tick(self, payload):
        """Give the rest of this tick (links, attitudes) up to ``input_wait_s`` to arrive.

        Only vehicles whose telemetry kept up with the payload samples last cycle are waited for:
        one that lags (a delayed link) will not catch up within the wait. In a lockstep flight the
        plant says when it has sent all of the tick (protocol.zenoh_link, "tick end"): the wait is
        then over at once, and the same in every run, where a vehicle's attitude is late or lost;
        and unless every vehicle's attitude is in, it waits for that, so that what the cycle reads
        (a lagging vehicle's sample, a position) does not depend on the processes' timing.
        """
        cfg = self.config
        tick_ms = int(round(payload.header.sim_time * 1000))
        start = time.monotonic_ns()
        deadline = start + cfg.input_wait_s * 1e9
        lag_limit_ms = 1000.0 * self.period
        keeping_up = [v for v in self.vehicles if self.last_cycle_ms - v.attitude_time_ms < lag_limit_ms]
        lockstep_flying = cfg.lockstep and payload.header.phase == zenoh_link.PHASE_FLYING
        links_in_ns = None
        while True:
            sent_ms = self._tick_sent(lockstep_flying)
            # Read what is already here before looking at the clock: a stall of this process must not
            # make it miss packets that arrived in time (it would make lockstep runs irreproducible).
            self._poll()
            link_sample = self.inputs.latest()[1]
            links_in = link_sample.header.seq >= payload.header.seq
            marked = sent_ms is not None  # the plant sends tick ends: the wait ends on them, not on a time
            waited_for = self.vehicles if marked else keeping_up
            if links_in and all(v.attitude_time_ms >= tick_ms - CLOCK_TOLERANCE_MS for v in waited_for):
                return
            if marked and sent_ms >= tick_ms:
                return
            now = time.monotonic_ns()
            if links_in and cfg.attitude_wait_s is not None and not marked:
                # The plant sends a tick's attitudes before its Zenoh samples, so once those are in, an
                # attitude still missing was lost or delayed on its link: a long wait only slows lockstep.
                links_in_ns = links_in_ns or now
                if now >= links_in_ns + cfg.attitude_wait_s * 1e9:
                    return
            if now >= deadline:
                return
            self._pause(start)

    def _await_payload(self, tick_ms: int) -> bool:
        """Wait for the payload sample of ``tick_ms``; True if a new one came.

        Up to ``input_wait_s`` while samples have been arriving, but only ``GAP_INPUT_WAIT_S``
        once a gap has begun (the last cycle went without one): nothing is coming then. Not in a
        lockstep flight: there the plant's tick end says at once whether the sample is coming, and a
        wait of 2 ms on the wall clock ended before a sample that a loaded machine delivered later,
        so that two runs parted (docs/faults.md, "Lockstep with impairment").

        A new sample up to a period before ``tick_ms`` counts as that tick's: ``tick_ms`` is a
        vehicle's time as mapped by TIMESYNC, and a firmware can map a few ms ahead of its true
        time. ArduPilot answers with the request's estimated receive time, corrected for serial
        transmission (``GCS_MAVLINK::timesync_receive_timestamp_ns``), but stamps its attitude with
        ``AP_HAL::millis()`` at sending: 4 ms apart on the SITL firmware in lockstep. PX4 answers
        with its lockstep time, up to a 4 ms sensor step behind the plant's tick. Waiting for a
        payload sample that late (in lockstep the plant holds it until we answer) stalled every other
        tick for the whole wait. For the same reason, in lockstep a sample of the newest tick the
        plant has sent all of (its tick end) is taken whatever tick the vehicles name: there is no
        newer state, and a held plant sends none until it is answered (a firmware's mapping ran
        13 ms ahead before a flight: docs/ground_controller_on_autopilots.md, "A chain of lockstep
        timeouts").
        """
        # The last cycle had no payload sample; if that tick's sample came after all (late, not lost:
        # a firmware's attitude goes out while the plant is still stepping to the tick, before the
        # tick's payload sample), it was no gap, and this tick's sample is worth the full wait.
        # (The last cycle's time is a vehicle's, as mapped: a period of slack, as for earliest_ms below.)
        period_ms = int(round(self.period * 1000))
        newest = self.inputs.latest()[0].header
        lockstep = self.config.lockstep
        lockstep_flying = lockstep and newest.phase == zenoh_link.PHASE_FLYING
        in_gap = (self.in_gap and not lockstep_flying
                  and int(round(newest.sim_time * 1000)) < self.last_cycle_ms - CLOCK_TOLERANCE_MS - period_ms)
        limit = min(self.config.input_wait_s, GAP_INPUT_WAIT_S) if in_gap else self.config.input_wait_s
        earliest_ms = tick_ms - CLOCK_TOLERANCE_MS - period_ms
        start = time.monotonic_ns()
        deadline = start + limit * 1e9
        while True:
            sent_ms = self._tick_sent(lockstep)
            self._poll()  # read before the clock, as in _complete_tick
            payload = self.inputs.latest()[0]
            sample_ms = int(round(payload.header.sim_time * 1000))
            if payload.header.seq > self.last_payload_seq and sample_ms > self.last_cycle_ms:
                # not yet commanded, and of the tick the vehicles name or of the plant's newest (docstring)
                if sample_ms >= earliest_ms or sample_ms == sent_ms:
                    return True
            if lockstep_flying and sent_ms is not None and sent_ms >= tick_ms - CLOCK_TOLERANCE_MS:
                return False  # the plant has sent all of that tick, and no payload sample of it came
            if time.monotonic_ns() >= deadline:
                return False
            self._pause(start)

    # -- the loop --------------------------------------------------------------------

    def _expect_next_tick(self, state_ms: int, new_payload: bool, lockstep_flying: bool = False) -> None:
        """The next tick's first input is due a period after this tick's first one arrived; in a lockstep
        flight, as soon as this cycle's setpoints are sent, as the plant steps on when it has them. The
        wait then polls from the start: a thread asleep in select() takes 0.2-0.3 ms to wake on this
        virtual machine, about a quarter of a lockstep tick (docs/performance.md, "Lockstep throughput")."""
        if lockstep_flying:
            self.next_tick_ns = time.monotonic_ns()
            return
        arrivals = [v.attitude_arrival_ns for v in self.vehicles
                    if abs(v.attitude_time_ms - state_ms) <= CLOCK_TOLERANCE_MS]
        if new_payload:
            arrivals += [self.inputs.payload_arrival_ns, self.inputs.links_arrival_ns]
        if arrivals:
            self.next_tick_ns = min(arrivals) + int(self.period * 1e9)
