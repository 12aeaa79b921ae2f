"""The ground controller's waits for a lockstep tick's payload sample, as units (no sockets, no plant).

A firmware's telemetry maps ahead of the plant's ticks (ArduPilot stamps its attitude when it sends
it). Where it mapped more than a period ahead, the flight loop waited for a payload sample the held
plant would not send until answered, and answered with a tick the plant had not reached: both sides
then waited out their 0.5 s tick after tick (34 lockstep timeouts in a row at the start of one
three-ArduCopter flight, 2026-12-24). These pin what the loop does instead.
"""

from __future__ import annotations

import os
import time
from types import SimpleNamespace

import pytest

from gcs.input_wait import InputWaiting
from protocol import zenoh_link


class _Inputs:
    """The newest payload sample (tick ``payload_ms``) and tick end (``tick_end_ms``) a loop has read."""

    def __init__(self, payload_ms: int, seq: int, tick_end_ms: int | None, phase: int):
        header = zenoh_link.Header(seq, payload_ms / 1000.0, 0.0, phase)
        self.payload = SimpleNamespace(header=header)
        self.tick_end_ms = tick_end_ms

    def latest(self):
        return self.payload, self.payload

    def read_tick_end(self):
        return self.tick_end_ms

    def poll(self) -> bool:
        return False


class _Links:
    """The MAVLink side: nothing comes (``_pause`` selects on its socket: a pipe nobody writes to)."""

    def __init__(self):
        self._read, self._write = os.pipe()

    def service(self) -> int:
        return 0

    def fileno(self) -> int:
        return self._read

    def close(self) -> None:
        os.close(self._read)
        os.close(self._write)


@pytest.fixture
def waiters():
    """Makes ``_Waiter``s and closes their links afterwards."""
    made = []

    def make(*args, **kwargs):
        made.append(_Waiter(*args, **kwargs))
        return made[-1]
    yield make
    for waiter in made:
        waiter.links.close()


class _Waiter(InputWaiting):
    def __init__(self, inputs, last_cycle_ms: int, last_payload_seq: int, lockstep: bool = True):
        self.inputs, self.links = inputs, _Links()
        self.config = SimpleNamespace(lockstep=lockstep, input_wait_s=0.5)
        self.period, self.in_gap = 0.005, False
        self.last_cycle_ms, self.last_payload_seq = last_cycle_ms, last_payload_seq


def test_a_held_plants_newest_tick_is_taken_however_far_ahead_the_vehicles_clocks_map(waiters):
    """Before the flight: tick 40510's sample in and its tick end, not yet commanded; the vehicles'
    telemetry maps to 40523 (13 ms ahead, as measured on three ArduCopters). The sample is the newest
    there is: taken at once, where the loop waited 0.5 s for one from 40516 on."""
    waiter = waiters(_Inputs(40510, seq=8102, tick_end_ms=40510, phase=zenoh_link.PHASE_HELD), 40505, 8101)
    started = time.monotonic()
    assert waiter._await_payload(40523) is True
    assert time.monotonic() - started < 0.1


def test_a_sample_behind_the_plants_tick_end_is_not_taken_for_a_newer_tick(waiters):
    """A delayed link's sample (tick 40490, the plant's tick end at 40510) stays too old for the
    vehicles' tick 40510, and in flight the tick end says the tick's own sample was lost: no wait."""
    waiter = waiters(_Inputs(40490, seq=8102, tick_end_ms=40510, phase=zenoh_link.PHASE_FLYING), 40485, 8101)
    started = time.monotonic()
    assert waiter._await_payload(40510) is False
    assert time.monotonic() - started < 0.1


def test_without_tick_ends_a_sample_too_old_for_the_vehicles_tick_is_waited_past(waiters):
    """In real time (no tick ends) nothing vouches for the sample: the wait runs its course."""
    waiter = waiters(_Inputs(40510, seq=8102, tick_end_ms=None, phase=zenoh_link.PHASE_FLYING), 40505, 8101,
                     lockstep=False)
    waiter.config.input_wait_s = 0.02
    assert waiter._await_payload(40523) is False


class _LateInputs(_Inputs):
    """As _Inputs; ``arrive_after_s`` after it is made, tick ``late_ms``'s sample and tick end come."""

    def __init__(self, payload_ms, seq, tick_end_ms, phase, late_ms: int, arrive_after_s: float):
        super().__init__(payload_ms, seq, tick_end_ms, phase)
        late_seq = seq + (late_ms - payload_ms) // 5  # a sample a tick
        self.late = _Inputs(late_ms, late_seq, late_ms, phase)
        self.due = time.monotonic() + arrive_after_s

    def poll(self) -> bool:
        if self.late is None or time.monotonic() < self.due:
            return False
        self.payload, self.tick_end_ms, self.late = self.late.payload, self.late.tick_end_ms, None
        return True


def _in_a_gap(waiters, lockstep: bool, arrive_after_s: float):
    """Ticks 5405 and 5410 were flown without a payload sample (lost: the plant's tick end said so);
    the vehicles name 5415, whose sample comes ``arrive_after_s`` into the wait."""
    phase = zenoh_link.PHASE_FLYING
    inputs = _LateInputs(5400, seq=1080, tick_end_ms=5410 if lockstep else None, phase=phase, late_ms=5415,
                         arrive_after_s=arrive_after_s)
    waiter = waiters(inputs, 5410, 1080, lockstep=lockstep)
    waiter.in_gap = True
    return waiter


def test_in_a_lockstep_gap_a_sample_the_loaded_machine_delivers_late_is_still_taken(waiters):
    """After two lost samples the wait for the next gave up after 2 ms of wall clock (GAP_INPUT_WAIT_S);
    beside two busy loops the sample came later in some runs, and two runs of a lossy lockstep flight
    parted at t = 0.885 s (4 of 6 pairs, 2026-12-24). In lockstep the tick end decides, not the clock."""
    waiter = _in_a_gap(waiters, lockstep=True, arrive_after_s=0.02)
    assert waiter._await_payload(5415) is True
    assert waiter.inputs.payload.header.sim_time == pytest.approx(5.415)


def test_in_a_real_time_gap_the_wait_for_a_sample_is_short(waiters):
    """In real time nothing says whether a sample is coming: once a gap has begun, 2 ms only."""
    waiter = _in_a_gap(waiters, lockstep=False, arrive_after_s=0.02)
    started = time.monotonic()
    assert waiter._await_payload(5415) is False
    assert time.monotonic() - started < 0.015
