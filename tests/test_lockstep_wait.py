"""Lockstep's wait for a tick's setpoints, as a unit (no sockets, no plant process).

The flight's first tick. On its stand the plant does not wait for the ground controller, which answers the stand's ticks on
the wall clock, and a loaded one skips some. At the flight's first tick the plant expected only the
vehicles answered at the tick before (the stand's last): beside two busy loops, in 2 of 20 runs of
the loss-only repeat test two vehicles' answers to that tick had not come, the plant stepped on with
the first vehicle's answer alone, the others' acted a tick late, and two runs parted at the second
cycle (logged in the plant, 2026-12-24).

Which tick a setpoint answers, later in the flight: reckoned from the vehicle's last answer, so
that a ground controller whose mapping of the vehicle's clock is a few milliseconds off (over a
delayed link, TIMESYNC's) neither has its answers taken for the next tick's nor waited for at
every tick (``Lockstep._answers``).
"""

from __future__ import annotations

import threading
import time
from types import SimpleNamespace

from protocol import zenoh_link
from sitl_plant.lockstep import LOCKSTEP_STRAGGLER_S, Lockstep

FIRST_TICK_MS = 4525  # the flight's first tick; the stand let go at 4520


class _Plant(Lockstep):
    """What ``Lockstep._wait_for_setpoints`` reads of the plant; ``arrivals`` is the inbox: (due s, vehicle,
    stamp in plant ms), the stamp as the plant maps it (a whole tick where the ground controller's mapping is exact)."""

    def __init__(self, answered_before: list[int], arrivals: list[tuple[float, int, int]]):
        self.phase, self.sim_time = zenoh_link.PHASE_FLYING, FIRST_TICK_MS / 1000
        self.steps_per_tick, self.dt, self.lockstep_timeout_s = 5, 0.001, 0.5
        self.vehicles = [SimpleNamespace(armed=True) for _ in answered_before]
        self._disarm_asked = [False] * len(answered_before)
        self._raw_setpoint_tick = list(answered_before)
        self._newest_setpoint_ms = [float(t) for t in answered_before]
        self._setpoint_arrivals = [0] * len(answered_before)
        self._credited = [None] * len(answered_before)
        self._tick_answered = set()
        self._flying_draws_from_ms = FIRST_TICK_MS
        self._stop = threading.Event()
        self.stats = SimpleNamespace(lockstep_timeouts=0, lockstep_timeout_at_s=[], lockstep_resyncs=0)
        started = time.monotonic()
        self._arrivals = sorted((started + due, i, tick) for due, i, tick in arrivals)

    def _process_inbox(self):
        while self._arrivals and self._arrivals[0][0] <= time.monotonic():
            _, i, stamp_ms = self._arrivals.pop(0)
            self._raw_setpoint_tick[i] = max(self._raw_setpoint_tick[i], int(round(round(stamp_ms / 5) * 5)))
            self._note_setpoint(i, float(stamp_ms))

    def _await_datagrams(self, timeout_s: float) -> None:
        time.sleep(0.0001)

    def arrive(self, arrivals):
        """More of the inbox, due from now."""
        now = time.monotonic()
        self._arrivals = sorted(self._arrivals + [(now + due, i, stamp) for due, i, stamp in arrivals])

    def wait(self, tick: int) -> float:
        """Lockstep's wait at ``tick`` (the plant holding it), and how long it took (s)."""
        self.sim_time = tick / 1000
        started = time.monotonic()
        self._wait_for_setpoints(tick)
        return time.monotonic() - started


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


def _flying(stamps_ms: list[float]) -> _Plant:
    """A plant in flight past its first tick, each vehicle credited at FIRST_TICK_MS with an answer of stamp
    ``stamps_ms[i]`` (its mapping that far off; one rounding to the tick before costs the first tick a
    straggler wait)."""
    plant = _Plant([FIRST_TICK_MS - 5] * len(stamps_ms), [(0.0, i, stamp) for i, stamp in enumerate(stamps_ms)])
    plant._wait_for_setpoints(FIRST_TICK_MS)
    assert [c[:2] for c in plant._credited] == [(FIRST_TICK_MS, stamp) for stamp in stamps_ms]
    return plant


def test_a_vehicle_whose_stamps_map_half_a_period_ahead_is_still_waited_for():
    """Vehicle 3's stamps map 2.6 ms ahead, so its answer to 4525 rounds to 4530. At 4530 the plant
    waits for its answer to 4530 (30 ms later), where taking the rounded stamp it stepped on at once
    with vehicle 3 answered by the setpoint of the tick before, and where that answer fell was the
    processes' race."""
    plant = _flying([4525.0, 4525.0, 4527.6])
    plant.arrive([(0.0, 0, 4530.0), (0.0, 1, 4530.0), (0.03, 2, 4532.6)])
    assert plant.wait(4530) >= 0.03
    assert plant._credited[2][:2] == (4530, 4532.6) and plant.stats.lockstep_resyncs == 0


def test_a_vehicle_whose_stamps_map_behind_is_not_waited_out_at_every_tick():
    """Vehicle 3's stamps map 3 ms behind (its answer to 4530 rounds to 4525). Its answers are taken at
    once, tick after tick, where by the rounded stamp the plant waited out its straggler time (0.3 s)
    at every one."""
    plant = _flying([4525.0, 4525.0, 4522.0])
    for tick in (4530, 4535, 4540):
        plant.arrive([(0.0, i, tick - 3.0 * (i == 2)) for i in range(3)])
        assert plant.wait(tick) < 0.2
    assert plant._credited[2][:2] == (4540, 4537.0) and plant.stats.lockstep_resyncs == 1  # the first tick's


def test_a_late_answer_to_a_tick_stepped_past_is_not_taken_for_the_next_ones():
    """The plant stepped past 4530 without vehicle 3's answer (credited at 4525 last). Its answer to 4530
    comes in during 4535's hold: it is not 4535's, which the plant waits for (20 ms later)."""
    plant = _flying([4525.0, 4525.0, 4525.0])
    plant.arrive([(0.0, 0, 4535.0), (0.0, 1, 4535.0), (0.0, 2, 4530.0), (0.02, 2, 4535.0)])
    assert plant.wait(4535) >= 0.02
    assert plant._credited[2][:2] == (4535, 4535.0)


def test_a_plant_that_stepped_on_early_at_the_first_tick_waits_for_the_next_answer():
    """Vehicle 1's mapping ran 3 ms ahead before the flight: its answer to the release (4520) maps to
    4523, and counts for the first tick, 4525, whose answer it has not sent yet. Once the flight's
    mapping is exact its answer to 4525 comes, in 4530's hold: not taken for 4530's, which the plant
    waits for (20 ms later). Taking any setpoint that came in the hold after one credited at the tick
    before, the plant stayed a tick ahead of the vehicle for the rest of a CI run's flight."""
    plant = _Plant([FIRST_TICK_MS - 5] * 3, [(0.0, 0, 4523.0), (0.01, 1, 4525.0), (0.01, 2, 4525.0)])
    plant._wait_for_setpoints(FIRST_TICK_MS)
    plant.arrive([(0.0, 0, 4525.0), (0.0, 1, 4530.0), (0.0, 2, 4530.0), (0.02, 0, 4530.0)])
    assert plant.wait(4530) >= 0.02
    assert [c[:2] for c in plant._credited] == [(4530, 4530.0)] * 3 and plant.stats.lockstep_resyncs == 0


def test_a_mapping_moved_back_by_more_than_half_a_period_costs_one_straggler_wait():
    """Vehicle 3's mapping moves 4 ms back between two ticks (a new TIMESYNC exchange): its answer to
    4530 looks like a late one to 4525. Once the straggler time is out it is taken as 4530's (it came
    during that hold) and counted; the next tick's answer is then taken at once."""
    plant = _flying([4525.0, 4525.0, 4525.0])
    plant.arrive([(0.0, 0, 4530.0), (0.0, 1, 4530.0), (0.0, 2, 4526.0)])
    assert plant.wait(4530) >= LOCKSTEP_STRAGGLER_S
    assert plant._credited[2][:2] == (4530, 4526.0) and plant.stats.lockstep_resyncs == 1
    plant.arrive([(0.0, 0, 4535.0), (0.0, 1, 4535.0), (0.0, 2, 4531.0)])
    assert plant.wait(4535) < 0.2 and plant.stats.lockstep_resyncs == 1


def test_after_a_gap_a_mapping_moved_back_costs_one_straggler_wait():
    """Vehicle 3 was not answered at 4530 (the plant stepped past it), and its answer to 4535 comes
    stamped 4 ms back: as short as a late answer to 4530. Once the straggler time is out it is taken as
    4535's (it came during that hold) and counted; the next tick's answer is then taken at once."""
    plant = _flying([4525.0, 4525.0, 4525.0])
    plant.arrive([(0.0, 0, 4530.0), (0.0, 1, 4530.0)])
    plant.lockstep_timeout_s = 0.05
    plant.wait(4530)
    plant.lockstep_timeout_s = 0.5
    assert plant._credited[2][0] == 4525
    plant.arrive([(0.0, 0, 4535.0), (0.0, 1, 4535.0), (0.0, 2, 4531.0)])
    assert plant.wait(4535) >= LOCKSTEP_STRAGGLER_S
    assert plant._credited[2][:2] == (4535, 4531.0) and plant.stats.lockstep_resyncs == 1
    plant.arrive([(0.0, 0, 4540.0), (0.0, 1, 4540.0), (0.0, 2, 4536.0)])
    assert plant.wait(4540) < 0.2 and plant.stats.lockstep_resyncs == 1 and plant.stats.lockstep_timeouts == 1  # the gap's


def test_a_wait_for_an_older_tick_is_over_at_once_and_moves_nothing():
    """A vehicle's state delayed on its link is released between two ticks, and the plant waits for its
    answer then (sitl_plant.message_routing: a vehicle's state alone is waited for in a Zenoh gap). An
    answer to a later tick has come: the wait is over at once, and the next tick is still reckoned from
    that later one (first written, the wait credited the old tick, and every tick after it waited out
    the straggler time)."""
    plant = _flying([4525.0, 4525.0, 4525.0])
    plant.arrive([(0.0, i, 4530.0) for i in range(3)])
    plant.wait(4530)
    assert plant.wait(4510) < 0.2 and [c[:2] for c in plant._credited] == [(4530, 4530.0)] * 3
    plant.arrive([(0.0, i, 4535.0) for i in range(3)])
    assert plant.wait(4535) < 0.2 and plant.stats.lockstep_resyncs == 0
