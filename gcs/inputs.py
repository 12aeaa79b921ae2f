"""Freshness of the ground controller's inputs: every vehicle's telemetry, the payload and link samples.

Ages are measured on the reference clock (the payload samples'; each vehicle's
clock is mapped onto it, see :mod:`.clocks`): the newest time any input carries
is "now", and each input's age is how far behind that it is. An input older than
``stale_after_s`` is flagged (and unflagged when it is fresh again), with an
event that says so.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field

import numpy as np

from protocol.state import link_rates_from_vehicles

log = logging.getLogger("gcs")


@dataclass
class InputHealth:
    stale_after_s: float
    names: list
    stale: dict = field(default_factory=dict)
    events: list = field(default_factory=list)  # (flight time s, text)

    def __post_init__(self):
        self.stale = {name: False for name in self.names}

    def update(self, times: dict, flight_time: float, now: float | None = None) -> dict:
        """``times`` maps input name -> newest sample time (s, reference clock); returns name -> age (s),
        measured from ``now`` (default the newest time given)."""
        now = max(times.values()) if now is None else now
        # To the microsecond: the times are whole ms of a clock that may be seconds from zero, and their
        # differences as floats lie a few 1e-16 s either side of the ms, as far from zero as it happens
        # to be; an age of exactly stale_after_s was then stale in one lockstep run and not in the next.
        ages = {name: round(now - t, 6) for name, t in times.items()}
        for name, age in ages.items():
            stale = age > self.stale_after_s
            if stale != self.stale[name]:
                self.stale[name] = stale
                text = f"{name} stale (no fresh data for {age * 1e3:.0f} ms)" if stale else f"{name} fresh again"
                self.events.append((round(flight_time, 3), text))
                log.warning("t=%.2f s: %s", flight_time, text)
        return ages


def reference_now(times: dict, vehicles: list, tolerance_s: float, held: bool) -> float:
    """"Now" on the reference clock, for the ages of one control cycle: the newest input's time.

    ``times`` maps input name -> newest sample time (s), as :meth:`InputHealth.update` takes it;
    ``vehicles`` names the vehicles' entries. A vehicle's time counts only beyond the clock
    mapping's ``tolerance_s``, so that a mapping a millisecond off cannot make this tick's payload
    sample look old. With ``held`` (a lockstep plant holding its clock at this cycle's payload
    sample until it is answered) no vehicle's counts at all: nothing can be newer than that tick,
    and a vehicle that maps later has a mapping that runs ahead (real ArduCopter's, by 1-6 ms in
    flight over UDP: :meth:`gcs.clocks.VehicleClock.observe_held_tick` says why and corrects it).
    Taken for newer, it made every payload sample look 3 ms old, each cycle a gap flown on dead
    reckoning, whenever the mapping fell a millisecond later.
    """
    if held:
        return max(t for name, t in times.items() if name not in vehicles)
    return max(max(t for name, t in times.items() if name not in vehicles),
               max(times[name] for name in vehicles) - tolerance_s)


def links_from_vehicles(system, payload, positions: np.ndarray, velocities: np.ndarray):
    """Link directions and rates reconstructed from the vehicles' own positions and velocities (NED)."""
    return link_rates_from_vehicles(system.attach, system.link_length, payload.x0, payload.v0, payload.R0,
                                    payload.Omega0, positions, velocities)
