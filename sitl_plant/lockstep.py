"""Which tick each setpoint answers, lockstep's wait for them, and the loop latency measured from them.

In lockstep the plant, once flying, advances one control period only when every armed vehicle's
setpoint for the state just sent has arrived (or after ``lockstep_timeout_s``). A mixin of
:class:`sitl_plant.server.PlantServer`.
"""

from __future__ import annotations

import time

from protocol import zenoh_link

# Lockstep: how long to wait for the rest of a tick's setpoints once the first is in. The ground
# controller sends them back to back, but a loaded machine can deschedule it in between for a
# long while (stalls of 0.1-0.25 s are seen here); a late one would act a step later and the run
# would not repeat. Only vehicles answered the tick before are waited for, so a vehicle the
# ground controller stops answering costs this once, not every tick.
LOCKSTEP_STRAGGLER_S = 0.3
LOCKSTEP_POLL_S = 0.001  # the lockstep wait looks at its deadlines and stop flag at least this often

# How long lockstep holds the clock for a tick no setpoint has answered. Where the links are impaired
# (a tick's state lost or delayed on its way) or a firmware is in the loop (its own timing), some
# ticks go unanswered in normal running (a few per flight, docs/faults.md): the plant steps on after
# LOSSY_TIMEOUT_S (the ground controller's own wait for a late input, gcs LOCKSTEP_INPUT_WAIT_S, is
# as long). Otherwise every state reaches the ground controller, and a tick goes unanswered only
# when it stalls or is gone: CLEAN_TIMEOUT_S, eight times the longest stall of this shared machine
# seen (~0.25 s), keeps a stall from making a lockstep run step without its commands (at 0.5 s one
# CI run in a few counted one). Shorter than the ground controller's 3 s without input before it
# gives up.
LOSSY_TIMEOUT_S = 0.5
CLEAN_TIMEOUT_S = 2.0


def lockstep_timeout_for(configured: float | None, impaired: bool, firmware: bool) -> float:
    """The lockstep timeout: as configured, else by whether ticks go unanswered in normal running."""
    if configured is not None:
        return configured
    return LOSSY_TIMEOUT_S if impaired or firmware else CLEAN_TIMEOUT_S


class Lockstep:
    """PlantServer's setpoint ticks, lockstep wait and latency (see the module docstring)."""

    def _state_tick_ms(self, i: int, stamp_ms: int) -> int:
        """The telemetry tick (plant ms) whose state a setpoint stamped ``stamp_ms`` answers.

        The ground station stamps each setpoint with the time of the state it was computed
        from, on that vehicle's own clock (its mapping of our clock onto the vehicle's).
        """
        period_ms = 1000.0 / self.config.telemetry_rate_hz
        return int(round(round(self._stamp_sim_ms(i, stamp_ms) / period_ms) * period_ms))

    def _stamp_sim_ms(self, i: int, stamp_ms: int) -> float:
        """A setpoint stamped ``stamp_ms`` on vehicle ``i``'s clock, in plant ms (not rounded to a tick)."""
        return self.vehicles[i].clock.sim_time(stamp_ms / 1e3) * 1e3

    def _record_latency(self, vehicle, arrival_ns):
        tick = (self._released_tick if self._is_firmware(vehicle.index)
                else self._state_tick_ms(vehicle.index, vehicle.setpoint.time_boot_ms))
        sent = self._tick_sent_ns.get(tick)
        if sent is not None and self.phase == zenoh_link.PHASE_FLYING:
            self.stats.latency_ms.append((arrival_ns - sent) / 1e6)
            if (tick, vehicle.index) not in self._first_arrival:
                self._first_arrival[(tick, vehicle.index)] = (sent, arrival_ns)

    def _note_setpoint(self, i: int, stamp_ms: float) -> None:
        """A setpoint from vehicle ``i`` reached its socket, stamped ``stamp_ms`` (plant ms, unrounded)."""
        self._newest_setpoint_ms[i] = max(self._newest_setpoint_ms[i], stamp_ms)
        self._setpoint_arrivals[i] += 1

    def _answers(self, i: int, tick: int, period_ms: int, flying: bool) -> bool:
        """Whether vehicle ``i``'s newest setpoint answers the state of ``tick``.

        Before the flight (and at its first tick, or for a vehicle not credited in flight yet): its
        stamp, rounded to a tick, is ``tick`` or later. In flight, reckoned from the last answer
        credited to it: a stamp about one period newer for each tick since. The ground controller's
        mapping of the vehicle's clock onto ours is only as good as TIMESYNC over the link makes it:
        over a delayed link a few milliseconds off, and at 2.5 ms off its stamps fall half way
        between two ticks. By their absolute value such a vehicle's answers were taken for the next
        tick's (the plant then stepped on at that tick without waiting for it, and where its answer
        fell was the processes' race: delayed-link lockstep runs did not repeat) or for the tick
        before (the plant waited out its straggler time, 0.3 s, for an answer that had come: the
        same 15 s flight took 17 s or 35 s of wall time). Reckoned from the last one, only the
        mapping's change since counts, and a late answer to a tick already stepped past (half a
        period or more short) is still told from the answer to this one. (Taking any setpoint that
        came in the hold after one credited at the tick before, whatever its stamp, kept a plant that
        had stepped on early at the flight's first tick, on a release answer whose vehicle's mapping
        ran ahead, a tick ahead of that vehicle for the rest of the flight: a CI run's loss-only
        sweep cell parted so. Its stamps, once the mapping is exact, bring it back.)
        """
        credited = self._credited[i] if flying else None
        if credited is None:
            return self._raw_setpoint_tick[i] >= tick
        last_tick, last_ms, _ = credited
        if tick <= last_tick:
            return True
        return self._newest_setpoint_ms[i] >= last_ms + (tick - last_tick) - period_ms / 2

    def _being_answered(self, i: int, previous_tick: int, flying: bool) -> bool:
        """Whether the ground controller answers vehicle ``i`` now: in flight, it was credited with an answer
        at ``previous_tick`` or a setpoint has come since its last one; before, its stamps reach that tick."""
        credited = self._credited[i] if flying else None
        if credited is None:
            return self._raw_setpoint_tick[i] >= previous_tick
        return credited[0] >= previous_tick or self._setpoint_arrivals[i] > credited[2]

    def _credit(self, vehicles, tick: int, flying: bool) -> None:
        """In flight: ``vehicles`` answered ``tick``; their next answers are reckoned from their newest stamps."""
        if not flying:
            return
        for i in vehicles:
            # A wait for an older tick (a vehicle's delayed state released between two ticks) moves nothing.
            if self._credited[i] is None or tick > self._credited[i][0]:
                self._credited[i] = (tick, self._newest_setpoint_ms[i], self._setpoint_arrivals[i])
            self._tick_answered.add((tick, i))

    def _locked(self) -> bool:
        """Lockstep holds the clock for the ground station in flight; with real firmware, from the start:
        a firmware's state at take-off depends on when in its time each command reached it."""
        return self.config.lockstep and (self.phase == zenoh_link.PHASE_FLYING or bool(self.firmware_fleets))

    def _wait_for_setpoints(self, tick: int):
        """Lockstep: hold simulated time until the ground controller has answered the state of ``tick``.

        Waits up to the lockstep timeout for the first setpoint computed from that
        state, then at most ``LOCKSTEP_STRAGGLER_S`` for the other armed vehicles that it
        answered last tick (the ground controller sends a cycle's setpoints back to back,
        and sends none to a vehicle whose data it holds too old). Counted on arrival at the sockets, before
        any uplink impairment, so lost setpoints do not stall the simulation.
        """
        deadline = time.monotonic() + self.lockstep_timeout_s
        first_seen = None
        period_ms = int(round(self.steps_per_tick * self.dt * 1000))
        previous_tick = tick - period_ms
        flying = self.phase == zenoh_link.PHASE_FLYING
        arrivals_before = list(self._setpoint_arrivals)
        while not self._stop.is_set():
            self._process_inbox()
            # In flight the armed vehicles; before it (real firmware), whichever the ground station answers.
            candidates = ([i for i, v in enumerate(self.vehicles) if v.armed and not self._disarm_asked[i]] if flying
                          else list(range(len(self.vehicles))))
            answered = [i for i in candidates if self._answers(i, tick, period_ms, flying)]
            if flying and tick == self._flying_draws_from_ms:
                # The flight's first tick: every vehicle is expected, as whether its answer to the tick
                # before (the release, answered on the wall clock) is in yet is the processes' race.
                expected = candidates
            else:
                # Vehicles the ground controller answered last tick are expected now; one it has stopped
                # answering (stale or lost) is not waited for, or the straggler wait would pace every tick.
                expected = [i for i in candidates if self._being_answered(i, previous_tick, flying)] or (candidates if flying else [])
            if all(i in answered for i in expected):
                self._credit(answered, tick, flying)
                return
            now = time.monotonic()
            if answered and first_seen is None:
                first_seen = now
            timed_out = now > deadline
            if (first_seen is not None and now - first_seen > LOCKSTEP_STRAGGLER_S) or timed_out:
                # Those still missing whose setpoint did come during this hold: a mapping of their clock
                # that moved back by half a period or more (or one behind at the flight's first tick).
                # That setpoint is this tick's answer (the ground controller answers the tick it holds),
                # and the next ones are reckoned from it.
                moved = [i for i in expected if i not in answered and self._setpoint_arrivals[i] > arrivals_before[i]]
                self.stats.lockstep_resyncs += len(moved) if flying else 0
                self._credit(answered + moved, tick, flying)
                if timed_out and not moved:
                    self.stats.lockstep_timeouts += 1
                    self.stats.lockstep_timeout_at_s.append(
                        [round(self.sim_time, 3), self.phase, sorted(set(expected) - set(answered))])
                return
            self._await_datagrams(LOCKSTEP_POLL_S)
