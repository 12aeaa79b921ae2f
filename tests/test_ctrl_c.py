"""What Ctrl-C does, by the flight's state (gcs.loop.FlightLoop.run), without a flight: README "gcs fly"
says once in flight returns to the stand and lands, twice (or once before take-off) disarms at once,
and with the vehicles in their autopilots' hold ends the flight "held". The flights: tests/test_sitl.py."""

from __future__ import annotations

import os
import signal
import time

import pytest

from gcs.loop import FlightLoop
from protocol import zenoh_link


class Interrupted(FlightLoop):
    """FlightLoop.run with its control loop replaced: Ctrl-C ``presses`` times, then the plant's "landed"."""

    def __init__(self, presses: int, phase=zenoh_link.PHASE_FLYING, ending=False, autopilot_hold=()):
        self.config = type("Config", (), {"progress": False})()
        self.last_phase, self.ending, self.autopilot_hold = phase, ending, list(autopilot_hold)
        self.return_requested = self.end_held_requested = False
        self.presses, self.disarms, self.ctrl_c_pending = presses, 0, 0

    def _fly(self):
        if self.presses:
            self.presses -= 1
            raise KeyboardInterrupt
        return "held" if self.end_held_requested else "landed"

    def _disarm_all(self):
        self.disarms += 1

    def _result(self, outcome):
        return outcome


@pytest.mark.parametrize("presses, state, outcome, disarms, return_requested", [
    (1, dict(phase=zenoh_link.PHASE_HELD), "interrupted", 1, False),  # on the stand: disarm
    (1, {}, "landed", 0, True),  # in flight: the return, then the landing
    (2, {}, "interrupted", 1, True),  # twice: disarm where they are
    (1, dict(ending=True), "landed", 0, True),  # in the return already begun: go on with it (it disarmed here before)
    (2, dict(ending=True), "interrupted", 1, True),
    (1, dict(autopilot_hold=[1, 3]), "held", 0, False),  # in the autopilots' hold: end "held", nobody disarmed
])
def test_ctrl_c_by_the_flights_state(presses, state, outcome, disarms, return_requested):
    loop = Interrupted(presses, **state)
    assert loop.run() == outcome
    assert loop.disarms == disarms and loop.return_requested == return_requested


class SignalledInFlight(Interrupted):
    """A real SIGINT to this process in the middle of a cycle (as inside a compiled kernel): counted there,
    raised as KeyboardInterrupt only where the loop takes it between cycles."""

    def __init__(self):
        super().__init__(0)
        self.raised_in_cycle = False

    def _fly(self):
        if self.return_requested:
            return "landed"
        try:
            os.kill(os.getpid(), signal.SIGINT)
            time.sleep(0.05)  # the handler runs here; Python's default one would raise KeyboardInterrupt now
        except KeyboardInterrupt:
            self.raised_in_cycle = True
            raise
        assert self.ctrl_c_pending == 1
        self._take_ctrl_c()  # the loop's next look between cycles
        return "not reached"


def test_a_sigint_in_mid_cycle_is_taken_between_cycles_and_the_default_handler_restored():
    # Python's own handler, as gcs.cli.take_sigint makes it (a CI runner may start the suite with SIGINT ignored)
    before = signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        loop = SignalledInFlight()
        assert loop.run() == "landed" and loop.return_requested and not loop.raised_in_cycle
        assert loop.ctrl_c_pending == 0 and signal.getsignal(signal.SIGINT) is signal.default_int_handler
    finally:
        signal.signal(signal.SIGINT, before)
