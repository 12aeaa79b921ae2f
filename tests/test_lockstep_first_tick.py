"""Lockstep's wait at the flight's first tick, as a unit (no sockets, no plant process).

On its stand the plant does not wait for the ground controller, which answers the stand's ticks on
the wall clock, and a loaded one skips some. At the flight's first tick the plant expected only the
vehicles answered at the tick before (the stand's last): beside two busy loops, in 2 of 20 runs of
the loss-only repeat test two vehicles' answers to that tick had not come, the plant stepped on with
the first vehicle's answer alone, the others' acted a tick late, and two runs parted at the second
cycle (logged in the plant, 2026-12-24).
"""

from __future__ import annotations

import threading
import time
from types import SimpleNamespace

from protocol import zenoh_link
from sitl_plant.lockstep import Lockstep

FIRST_TICK_MS = 4525  # the flight's first tick; the stand let go at 4520


class _Plant(Lockstep):
    """What ``Lockstep._wait_for_setpoints`` reads of the plant; ``arrivals`` is the inbox: (due s, vehicle, tick)."""

    def __init__(self, answered_before: list[int], arrivals: list[tuple[float, int, int]]):
        self.phase, self.sim_time = zenoh_link.PHASE_FLYING, FIRST_TICK_MS / 1000
        self.steps_per_tick, self.dt, self.lockstep_timeout_s = 5, 0.001, 0.5
        self.vehicles = [SimpleNamespace(armed=True) for _ in answered_before]
        self._disarm_asked = [False] * len(answered_before)
        self._raw_setpoint_tick = list(answered_before)
        self._flying_draws_from_ms = FIRST_TICK_MS
        self._stop = threading.Event()
        self.stats = SimpleNamespace(lockstep_timeouts=0, lockstep_timeout_at_s=[])
        started = time.monotonic()
        self._arrivals = sorted((started + due, i, tick) for due, i, tick in arrivals)

    def _process_inbox(self):
        while self._arrivals and self._arrivals[0][0] <= time.monotonic():
            _, i, tick = self._arrivals.pop(0)
            self._raw_setpoint_tick[i] = max(self._raw_setpoint_tick[i], tick)


def test_the_flights_first_tick_waits_for_every_vehicle_whatever_came_before_it():
    """Vehicle 3's answer to the stand's last tick (4520) is not in when the flight's first tick goes
    out (it answered 4515 last); the first tick's answers come at once for vehicles 1 and 2 and 30 ms
    later for vehicle 3. The plant waits for all three (it used to expect only those that had
    answered 4520, and stepped on without vehicle 3's)."""
    plant = _Plant([4520, 4520, 4515], [(0.0, 0, 4525), (0.0, 1, 4525), (0.03, 2, 4525)])
    plant._wait_for_setpoints(FIRST_TICK_MS)
    assert plant._raw_setpoint_tick == [4525, 4525, 4525]
    assert plant.stats.lockstep_timeouts == 0


def test_after_the_first_tick_a_vehicle_not_answered_last_tick_is_not_waited_for():
    """The rule it leaves alone: later in the flight a vehicle the ground controller stopped answering
    (stale) is not waited for, or the straggler wait would pace every tick."""
    plant = _Plant([4525, 4525, 4515], [(0.0, 0, 4530), (0.0, 1, 4530), (0.03, 2, 4530)])
    plant._wait_for_setpoints(4530)
    assert plant._raw_setpoint_tick[:2] == [4530, 4530] and plant._raw_setpoint_tick[2] < 4530
