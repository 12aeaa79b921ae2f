"""Every vehicle's clock mapped onto one reference clock, that of the payload and link samples.

Autopilots stamp their telemetry with their own time since boot (ArduPilot
``AP_HAL::millis()``, PX4 ``hrt_absolute_time()``); the payload and link samples
carry the clock of whatever measures them (the plant, or a motion-capture system).
These clocks are unrelated: no vehicle booted when the plant started, and each runs
at its own rate. So nothing in the ground controller compares a vehicle's
``time_boot_ms`` with a sample's time, or two vehicles' with each other: each
vehicle's clock is mapped onto the reference clock here, and every age and every
tick the ground controller reasons about is on that one clock.

The mapping is MAVLink's TIMESYNC (common.xml; ArduPilot
``GCS_MAVLINK::handle_timesync``, PX4 ``Timesync::handle_message``): the ground
station sends ``tc1 = 0`` and ``ts1`` = the reference time it reckons now (ns); the
vehicle answers at once with its own time in ``tc1`` and the same ``ts1``. With the
reply in at reference time ``r``, the round trip is ``r - ts1`` and, the two legs
taken as equal, the vehicle's clock is ahead of the reference by
``tc1 - (ts1 + r) / 2``. Of the last few exchanges the one with the shortest round
trip is believed (queueing only ever lengthens a leg).
"""

from __future__ import annotations

import math
import time
from collections import deque
from dataclasses import dataclass, field

import numpy as np

from protocol import zenoh_link

# Exchanges remembered per vehicle; of these the one with the shortest round trip is used. At one
# exchange every 0.2 s this is the last second: long enough to ride out a few slow replies,
# short enough that a crystal's drift (100 ppm at worst: 0.1 ms in a second) does not matter.
SYNC_WINDOW = 5
# Lockstep ticks over which a mapping's lead is measured (VehicleClock.observe_held_tick): 80 ms at
# 200 Hz, so a jump of the TIMESYNC mapping is followed within eight ticks.
LEAD_WINDOW = 16
# Largest lead believed (ms): two periods at 200 Hz; ArduCopter's measured 1-6 ms in flight. A larger
# excess is a tick the plant stepped on to without our answer, not a mapping that leads.
LEAD_LIMIT_MS = 10
# A payload sample older than this when the reference time is asked for is looked for anew first. The
# flight loop polls its inputs every period, but nothing else does: through the set-up (parameters,
# arming; about 40 s with three ArduCopters) the clock was extrapolated from the last sample seen
# before it at the wall clock's rate, and a plant stepping firmware in lockstep runs at the firmware's
# pace (1.3x real time, measured), so every vehicle's sample came to map up to 9 s after its arrival.
REFRESH_AFTER_S = 0.05


class ReferenceClock:
    """The reference clock as the ground station reckons it now, from the payload samples.

    The plant (or the motion capture) runs in real time, so now is the newest sample's time plus
    how long ago it was measured. A sample that carries its Zenoh timestamp (the wall clock when it
    was measured; the plant stamps them, as a motion-capture system stamps its frames) says that
    exactly, on one host or on hosts whose clocks NTP keeps together. One without is taken to be
    as old as its time in transit: of the last ``ARRIVAL_WINDOW`` samples the one that arrived
    soonest after its time is believed (the same reason as TIMESYNC's shortest round trip).
    In lockstep the plant holds its clock while it waits for our setpoints, so during a lockstep
    flight the newest sample's time *is* now. Outside one, a newest sample more than
    ``REFRESH_AFTER_S`` old is looked for anew (the inputs polled) before the time is reckoned.
    """

    ARRIVAL_WINDOW = 200  # one second of samples at 200 Hz

    def __init__(self, inputs, lockstep: bool):
        self.inputs = inputs
        self.lockstep = lockstep
        self._behind = deque(maxlen=self.ARRIVAL_WINDOW)  # arrival (monotonic s) minus sample time (s)
        self._seen = (None, -1)  # (phase, seq) of the last sample observed

    def observe(self) -> None:
        """Take note of the newest payload sample's arrival (call once per sample; cheap)."""
        payload = self.inputs.payload
        if payload is None or payload.header.seq == self._seen[1]:
            return
        if payload.header.phase != self._seen[0]:
            self._behind.clear()  # a lockstep plant runs in real time only while held or after the flight
        self._seen = (payload.header.phase, payload.header.seq)
        self._behind.append(self.inputs.payload_arrival_ns / 1e9 - payload.header.sim_time)

    def held(self) -> bool:
        """Whether the reference time is a lockstep plant's held tick (its newest sample's), not a clock
        that runs with the wall clock's."""
        payload = self.inputs.payload
        return self.lockstep and payload is not None and payload.header.phase == zenoh_link.PHASE_FLYING

    def now_s(self, mono_ns: int | None = None) -> float | None:
        """Reference time now (s), or at the monotonic instant ``mono_ns``; None before the first sample."""
        if self.held():
            self.observe()
            return self.inputs.payload.header.sim_time
        now_ns = time.monotonic_ns()
        if now_ns - self.inputs.payload_arrival_ns > REFRESH_AFTER_S * 1e9:
            self.inputs.poll()
        self.observe()
        payload = self.inputs.payload
        if payload is None:
            return None
        if self.held():  # the poll may have brought the flight's first sample
            return payload.header.sim_time
        mono_ns = now_ns if mono_ns is None else mono_ns
        stamp = getattr(self.inputs, "payload_stamp_s", None)
        if stamp is not None:
            return payload.header.sim_time + (time.time() - (now_ns - mono_ns) / 1e9 - stamp)
        return mono_ns / 1e9 - min(self._behind)


@dataclass
class VehicleClock:
    """One vehicle's boot clock against the reference clock, from TIMESYNC exchanges."""

    exchanges: deque = field(default_factory=lambda: deque(maxlen=SYNC_WINDOW))  # (round trip s, offset s)
    replies: int = 0
    # Every round trip of the flight (s), for the link's latency figures: 5 Hz, so 3000 in 10 minutes.
    round_trips: list = field(default_factory=list)
    offset_s: float = 0.0  # how far the vehicle's clock is ahead of the reference clock (s), once synced
    # How far the TIMESYNC mapping runs ahead of a lockstep plant's ticks (whole ms, >= 0), and the
    # excesses it is the median of (observe_held_tick).
    lead_ms: int = 0
    excesses: deque = field(default_factory=lambda: deque(maxlen=LEAD_WINDOW))
    # A lockstep flight's start (reference s; exact_from): answers to requests sent before it are not taken.
    exact_from_s: float | None = None
    exact_replies: int = 0

    def exact_from(self, reference_s: float) -> None:
        """From ``reference_s`` on, the reference time is a lockstep plant's held tick: exact. An
        exchange begun before it and answered after it measured its round trip half on a clock that
        ran with the wall clock and half on one that stood still, so it means nothing: it is
        dropped, and the first exact answer replaces the exchanges made before. (One such answer,
        delayed 40 ms by an impaired link into the flight, put a mapping 2.5 ms off in force in one
        lockstep run and not in the next.)"""
        self.exact_from_s = reference_s

    def on_reply(self, tc1_ns: int, ts1_ns: int, reply_reference_s: float) -> None:
        """A TIMESYNC answer to our request ``ts1_ns`` (reference ns), in at ``reply_reference_s``."""
        sent_s = ts1_ns / 1e9
        round_trip = reply_reference_s - sent_s
        if not (math.isfinite(round_trip) and 0.0 <= round_trip < 5.0):
            return  # not one of ours, or from before a restart of the reference clock
        if self.exact_from_s is not None:
            if sent_s < self.exact_from_s - 1e-9:
                return
            if not self.exact_replies:
                self.exchanges.clear()
            self.exact_replies += 1
        self.exchanges.append((round_trip, tc1_ns / 1e9 - (sent_s + reply_reference_s) / 2.0))
        self.round_trips.append(round_trip)
        self.replies += 1
        best = min(range(len(self.exchanges)), key=lambda k: (self.exchanges[k][0], -k))  # ties: the newest
        self.offset_s = self.exchanges[best][1]

    def restart(self) -> None:
        """The vehicle restarted (a new boot clock): forget the mapping, keep the flight's round trips."""
        self.exchanges.clear()
        self.excesses.clear()
        self.offset_s, self.lead_ms = 0.0, 0

    @property
    def synced(self) -> bool:
        return bool(self.exchanges)

    @property
    def round_trip_s(self) -> float | None:
        """The shortest round trip of the recent exchanges (s), as a link latency figure."""
        return min(rt for rt, _ in self.exchanges) if self.exchanges else None

    def summary(self) -> dict:
        """For the run's report: offset (s), shortest recent round trip (s), the number of answers, and
        the round trips of the whole flight (ms: min, p50, p99, max), the link's latency as measured
        against a real vehicle (half of it one way, on a symmetric link)."""
        spread = None
        if self.round_trips:
            a = np.array(self.round_trips) * 1e3
            spread = {"min": float(a.min()), "p50": float(np.percentile(a, 50)),
                      "p99": float(np.percentile(a, 99)), "max": float(a.max())}
        return {"offset_s": self.offset_s if self.synced else None, "round_trip_s": self.round_trip_s,
                "timesync_replies": self.replies, "round_trip_ms": spread}

    def observe_held_tick(self, excess_ms: int) -> None:
        """A lockstep tick the plant holds: the vehicle's newest sample maps ``excess_ms`` past it.

        The plant holds its clock at that tick until it is answered, so no sample can be newer: a
        positive excess is the mapping running ahead. Real ArduCopter's does, by 1-6 ms in flight over UDP: its
        TIMESYNC answer is the request's receive time less the time the request and the bytes queued
        behind it would take at the port's nominal baud (``GCS_MAVLINK::timesync_receive_timestamp_ns``,
        AP_HAL_SITL ``UARTDriver::receive_time_constraint_us``), a transmission UDP does not take.
        Uncorrected, a cycle flown on the vehicles' telemetry took a tick that far ahead, and every
        payload sample after it looked already commanded. The lead is the median excess of the last
        ``LEAD_WINDOW`` ticks; a negative excess (a sample from an earlier tick: a slow or delayed
        link) counts as none, so a lagging vehicle is never made to look fresh.
        """
        self.excesses.append(min(LEAD_LIMIT_MS, max(0, int(excess_ms) + self.lead_ms)))
        ranked = sorted(self.excesses)  # the median of at most 16 small ints: cheaper than numpy's, per vehicle per tick
        self.lead_ms = ranked[(len(ranked) - 1) // 2]

    def reference_ms(self, boot_ms: int) -> int:
        """The reference time (whole ms) of a sample stamped ``boot_ms`` on the vehicle's clock.

        ``time_boot_ms`` is truncated to the millisecond, so the sample was taken in
        ``[boot_ms, boot_ms + 1)``: its middle is mapped.
        """
        return int(round(boot_ms + 0.5 - 1e3 * self.offset_s)) - self.lead_ms

    def boot_ms(self, reference_ms: float) -> int:
        """The vehicle's clock (whole ms) at reference time ``reference_ms``."""
        return int(round(reference_ms + 1e3 * self.offset_s)) + self.lead_ms
