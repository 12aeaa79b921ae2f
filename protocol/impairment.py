"""Link impairment: delay, jitter, loss (Bernoulli or bursty), duplication, reordering, blackouts.

A specification is comma-separated ``key=value`` pairs, e.g.
``delay=20ms,jitter=5ms,loss=10%``. A key applies to every vehicle's MAVLink link
in both directions unless prefixed:

- ``up.KEY`` ground controller to vehicle only, ``down.KEY`` vehicle to ground controller only;
- ``vN.KEY`` vehicle with MAVLink id N only (combinable: ``v2.up.loss=50%``);
- ``zenoh.KEY`` the payload/link samples (plant to ground controller) instead of MAVLink.

Keys (units: ``ms``/``s`` for times, ``%`` or a fraction for probabilities):

| key | meaning |
|---|---|
| ``delay`` | one-way latency |
| ``jitter`` | each packet's delay is uniform in [delay - jitter, delay + jitter] (not below 0); independent per packet, so jitter alone can reorder, as with netem |
| ``loss`` | probability a packet is dropped |
| ``burst`` | mean length (packets) of a loss burst: with it, loss follows a Gilbert-Elliott chain whose long-run loss rate is ``loss`` |
| ``duplicate`` | probability a packet is sent twice (the copy 0-1 ms later) |
| ``reorder`` | probability a packet is held back by ``reorder_gap`` (default 10 ms) so later ones overtake it |
| ``reorder_gap`` | see reorder |
| ``blackout`` | ``START+LENGTH`` in seconds of flight (repeat the key for several): nothing passes |

Randomness comes from one seeded generator per link and direction, so a run is
reproducible (``seed=N``, default 0). Times are those of the caller's clock: the
plant uses simulated time, a relay uses wall-clock time.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field, replace

import numpy as np


class ImpairmentSpecError(ValueError):
    """An impairment specification that cannot be parsed; the message names the offending item."""


@dataclass(frozen=True)
class Impairment:
    """The impairment of one link in one direction (times in s, probabilities in [0, 1])."""

    delay: float = 0.0
    jitter: float = 0.0
    loss: float = 0.0
    burst: float = 0.0
    duplicate: float = 0.0
    reorder: float = 0.0
    reorder_gap: float = 0.010
    blackouts: tuple = ()  # ((start, end), ...)

    @property
    def is_null(self) -> bool:
        return self == Impairment()

    def describe(self) -> str:
        parts = []
        if self.delay or self.jitter:
            parts.append(f"delay {self.delay * 1e3:g}±{self.jitter * 1e3:g} ms")
        if self.loss:
            parts.append(f"loss {self.loss * 100:g}%" + (f" in bursts of {self.burst:g}" if self.burst else ""))
        if self.duplicate:
            parts.append(f"duplicate {self.duplicate * 100:g}%")
        if self.reorder:
            parts.append(f"reorder {self.reorder * 100:g}% by {self.reorder_gap * 1e3:g} ms")
        for start, end in self.blackouts:
            parts.append(f"blackout {start:g}-{end:g} s")
        return ", ".join(parts) or "none"


_TIME_KEYS = {"delay", "jitter", "reorder_gap"}
_PROB_KEYS = {"loss", "duplicate", "reorder"}
_ITEM = re.compile(r"^(?:(v(?P<vehicle>\d+))\.)?(?:(?P<direction>up|down)\.)?(?:(?P<zenoh>zenoh)\.)?(?P<key>[a-z_]+)$")


@dataclass
class ImpairmentPlan:
    """Parsed specification: the impairment of every (vehicle, direction) MAVLink link and of Zenoh."""

    default: dict = field(default_factory=lambda: {"up": Impairment(), "down": Impairment()})
    per_vehicle: dict = field(default_factory=dict)  # id -> {"up": Impairment, "down": Impairment}
    zenoh: Impairment = field(default_factory=Impairment)
    seed: int = 0
    text: str = ""

    def link(self, vehicle_id: int, direction: str) -> Impairment:
        return self.per_vehicle.get(vehicle_id, self.default)[direction]

    @property
    def is_null(self) -> bool:
        return (all(i.is_null for i in self.default.values()) and self.zenoh.is_null
                and all(i.is_null for d in self.per_vehicle.values() for i in d.values()))

    def as_dict(self, vehicle_ids) -> dict:
        return {
            "spec": self.text, "seed": self.seed,
            "mavlink": {f"vehicle {v}": {d: self.link(v, d).describe() for d in ("up", "down")} for v in vehicle_ids},
            "zenoh": self.zenoh.describe(),
        }


def parse_time(text: str, item: str) -> float:
    m = re.fullmatch(r"\s*([0-9]*\.?[0-9]+)\s*(ms|s)?\s*", text)
    if not m:
        raise ImpairmentSpecError(f"{item!r}: expected a time such as 20ms or 1.5s")
    value = float(m.group(1))
    return value / 1000.0 if m.group(2) == "ms" else value if m.group(2) == "s" else value / 1000.0


def parse_probability(text: str, item: str) -> float:
    m = re.fullmatch(r"\s*([0-9]*\.?[0-9]+)\s*(%)?\s*", text)
    if not m:
        raise ImpairmentSpecError(f"{item!r}: expected a probability such as 10% or 0.1")
    value = float(m.group(1)) / (100.0 if m.group(2) else 1.0)
    if not 0.0 <= value <= 1.0:
        raise ImpairmentSpecError(f"{item!r}: probability {value} is outside [0, 1]")
    return value


def parse(spec: str | None, vehicle_ids=()) -> ImpairmentPlan:
    """Parse an impairment specification (see the module docstring). Empty or None: no impairment."""
    plan = ImpairmentPlan(text=spec or "")
    if not spec or not spec.strip():
        return plan
    # Collect per scope: (vehicle or None, direction or None, zenoh) -> {key: value}
    settings: list[tuple] = []
    for raw in spec.split(","):
        item = raw.strip()
        if not item:
            continue
        if "=" not in item:
            raise ImpairmentSpecError(f"{item!r}: expected key=value")
        name, value = (s.strip() for s in item.split("=", 1))
        if name == "seed":
            if not value.isdigit():  # numpy's generators take no negative seed (nor "abc", as int() would say)
                raise ImpairmentSpecError(f"{item!r}: the seed is a whole number >= 0")
            plan.seed = int(value)
            continue
        m = _ITEM.match(name)
        if not m:
            raise ImpairmentSpecError(f"{item!r}: unknown key (keys: delay, jitter, loss, burst, duplicate, reorder, reorder_gap, blackout, seed; prefixes vN., up., down., zenoh.)")
        key = m.group("key")
        vehicle = int(m.group("vehicle")) if m.group("vehicle") else None
        if vehicle is not None and vehicle_ids and vehicle not in vehicle_ids:
            raise ImpairmentSpecError(f"{item!r}: no vehicle with id {vehicle} (have {list(vehicle_ids)})")
        zenoh = bool(m.group("zenoh"))
        if zenoh and (vehicle is not None or m.group("direction") == "up"):
            raise ImpairmentSpecError(f"{item!r}: Zenoh samples flow plant to ground controller only, for all vehicles")
        if key in _TIME_KEYS:
            parsed = parse_time(value, item)
        elif key in _PROB_KEYS:
            parsed = parse_probability(value, item)
        elif key == "burst":
            parsed = float(value)
            if parsed < 1:
                raise ImpairmentSpecError(f"{item!r}: mean burst length is at least 1 packet")
        elif key == "blackout":
            bm = re.fullmatch(r"\s*([0-9]*\.?[0-9]+)\s*s?\s*\+\s*([0-9]*\.?[0-9]+)\s*s?\s*", value)
            if not bm:
                raise ImpairmentSpecError(f"{item!r}: expected START+LENGTH in seconds, e.g. blackout=5+2")
            start, length = float(bm.group(1)), float(bm.group(2))
            parsed = (start, start + length)
        else:
            raise ImpairmentSpecError(f"{item!r}: unknown key {key!r}")
        settings.append((vehicle, m.group("direction"), zenoh, key, parsed))

    def apply(imp: Impairment, key, value) -> Impairment:
        if key == "blackout":
            return replace(imp, blackouts=imp.blackouts + (value,))
        return replace(imp, **{key: value})

    # Broad settings first, then the more specific ones override them.
    for v, d, z, key, value in sorted(settings, key=lambda s: (s[0] is not None, s[1] is not None)):
        if z:
            plan.zenoh = apply(plan.zenoh, key, value)
            continue
        directions = [d] if d else ["up", "down"]
        if v is None:
            for direction in directions:
                plan.default[direction] = apply(plan.default[direction], key, value)
                for per in plan.per_vehicle.values():
                    per[direction] = apply(per[direction], key, value)
        else:
            per = plan.per_vehicle.setdefault(v, dict(plan.default))
            for direction in directions:
                per[direction] = apply(per[direction], key, value)
    return plan


@dataclass
class ImpairmentCounters:
    offered: int = 0
    passed: int = 0
    dropped_loss: int = 0
    dropped_blackout: int = 0
    duplicated: int = 0
    reordered: int = 0
    delayed: int = 0

    def as_dict(self) -> dict:
        return dict(self.__dict__)


# Marks a keyed packet's generator seed apart from every per-kind stream's (whose third entry is a
# restart count, never this large).
KEYED_DRAWS = 2**31


def _kind_seed(kind) -> int:
    """A packet kind's part of its stream's seed: 0 for packets of no kind, the message id + 1 otherwise."""
    return 0 if kind is None else int(kind) + 1


class ImpairedLink:
    """Applies one :class:`Impairment` to a stream of packets on the caller's clock.

    ``offer(packet, now, flight_time, kind)`` returns ``[(release_time, packet), ...]``: zero
    entries when dropped, two when duplicated. ``flight_time`` places blackouts.

    Each ``kind`` of packet (the plant passes the MAVLink message id) has a random stream of its
    own, and its own Gilbert-Elliott state: then a message that is sent on the wall clock's time
    (heartbeats, a stream whose phase was set while the plant was held) cannot shift the draws of
    one sent every tick, and lockstep runs with loss repeat. Loss, jitter and bursts are as
    often on each kind as on one shared stream; what a per-kind stream does not model is a burst
    that takes every kind of message at once.

    A packet offered with a ``key`` (the plant passes the tick a setpoint answers, for setpoints that
    answer the set-up's ticks) takes its draws from a generator of that key alone: its fate is then
    the same whenever it arrives, and it moves no stream. Such a packet is lost with probability
    ``loss`` on its own (no burst state: the set-up's traffic is no sequence worth modelling).
    """

    def __init__(self, impairment: Impairment, seed: int, stream: int):
        self.impairment = impairment
        self._seed = (seed, stream)
        self._restarts = 0
        self._streams: dict = {}  # kind -> [generator, Gilbert-Elliott bad state]
        self.counters = ImpairmentCounters()

    def restart_random_stream(self) -> None:
        """Start the random draws over (counters are kept): the plant does so when the flight
        starts, so that how much traffic the set-up took on the wall clock does not shift them."""
        self._restarts += 1
        self._streams.clear()

    def _stream(self, kind) -> list:
        stream = self._streams.get(kind)
        if stream is None:
            key = [*self._seed, self._restarts, _kind_seed(kind)]
            stream = self._streams[kind] = [np.random.default_rng(key), False]
        return stream

    def _keyed_stream(self, kind, key: int) -> list:
        """A one-packet stream, seeded by the packet's key: no Gilbert-Elliott state carries over."""
        return [np.random.default_rng([*self._seed, KEYED_DRAWS, _kind_seed(kind), int(key) % 2**64]), None]

    def _lost(self, stream: list) -> bool:
        imp = self.impairment
        if imp.loss <= 0:
            return False
        rng = stream[0]
        if imp.burst <= 1.0 or stream[1] is None:
            return bool(rng.random() < imp.loss)
        # Gilbert-Elliott: every packet in the bad state is lost; mean bad run = burst,
        # stationary share of bad = loss.
        leave_bad = 1.0 / imp.burst
        enter_bad = min(1.0, imp.loss * leave_bad / max(1e-12, 1.0 - imp.loss))
        stream[1] = (rng.random() >= leave_bad) if stream[1] else (rng.random() < enter_bad)
        return stream[1]

    def offer(self, packet, now: float, flight_time: float | None = None, kind: int | None = None,
              key: int | None = None) -> list:
        imp = self.impairment
        c = self.counters
        c.offered += 1
        if flight_time is not None and any(start <= flight_time < end for start, end in imp.blackouts):
            c.dropped_blackout += 1
            return []
        stream = self._stream(kind) if key is None else self._keyed_stream(kind, key)
        if self._lost(stream):
            c.dropped_loss += 1
            return []
        rng = stream[0]
        delay = imp.delay
        if imp.jitter > 0:
            delay = max(0.0, delay + rng.uniform(-imp.jitter, imp.jitter))
        if imp.reorder > 0 and rng.random() < imp.reorder:
            delay += imp.reorder_gap
            c.reordered += 1
        if delay > 0:
            c.delayed += 1
        out = [(now + delay, packet)]
        if imp.duplicate > 0 and rng.random() < imp.duplicate:
            out.append((now + delay + rng.uniform(0.0, 0.001), packet))
            c.duplicated += 1
        c.passed += 1
        return out
