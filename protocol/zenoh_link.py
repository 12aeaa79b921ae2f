"""Payload and link states over Eclipse Zenoh: keys, binary codecs, session configuration.

No autopilot measures the payload or the links, so the plant publishes them
(a motion-capture system or onboard link encoders would in a lab). Layout v1,
little-endian, one sample per message::

    header  "<4sHHQddHH"  magic b"PSTL", version 1, kind (1 payload, 2 links, 3 tick end),
                          seq (u64), sim_time_s (f64, since plant start),
                          flight_time_s (f64, since the flight began; 0 while held),
                          phase (u16: 0 held, 1 flying, 2 crashed, 3 landed), count (u16: links)
    payload body  13 x f64: x0 (3, m NED), v0 (3, m/s NED), R0 as quaternion [w,x,y,z]
                  (body to NED), Omega0 (3, rad/s body)
    links body    count records of 3+3+1 f64 and 1 u32: q (unit, NED), omega (rad/s NED),
                  tension (N, > 0 taut), slack_events (u32, times the tension went <= 0)
    tick end      the header alone (count 0), on ``<prefix>/lockstep/tick_end``: a plant in lockstep
                  has sent all of a tick (its MAVLink, its samples, whatever a link delayed to it)

The tick-end sample is lockstep's, not a measurement's: no impairment touches it, and a ground
controller in lockstep waits for it instead of a wall-clock time wherever a tick's input may not
come (a lost or delayed attitude, a lost payload sample). A wait on the wall clock there made
lockstep runs over impaired links depend on the two processes' timing.

A sample with a wrong magic, version, kind, size or a non-finite number raises
:class:`CodecError` when decoded.
"""

from __future__ import annotations

import json
import logging
import struct
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .geometry import quaternion_to_rotation, rotation_to_quaternion

MAGIC = b"PSTL"
VERSION = 1
KIND_PAYLOAD, KIND_LINKS, KIND_TICK_END = 1, 2, 3
PHASE_HELD, PHASE_FLYING, PHASE_CRASHED, PHASE_LANDED = 0, 1, 2, 3
PHASE_NAMES = {PHASE_HELD: "held", PHASE_FLYING: "flying", PHASE_CRASHED: "crashed", PHASE_LANDED: "landed"}

_HEADER = struct.Struct("<4sHHQddHH")
_PAYLOAD = struct.Struct("<13d")
_LINK = np.dtype([("q", "<f8", 3), ("omega", "<f8", 3), ("tension", "<f8"), ("slack_events", "<u4")])

log = logging.getLogger("zenoh")

DEFAULT_PREFIX = "payload_sitl"
DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"


class CodecError(ValueError):
    """A Zenoh sample that is not a valid v1 payload/link sample."""


@dataclass(frozen=True, slots=True)
class Header:
    seq: int
    sim_time: float
    flight_time: float
    phase: int


@dataclass(frozen=True, slots=True)
class PayloadSample:
    header: Header
    x0: np.ndarray
    v0: np.ndarray
    R0: np.ndarray
    Omega0: np.ndarray


@dataclass(frozen=True, slots=True)
class LinkSample:
    header: Header
    q: np.ndarray
    omega: np.ndarray
    tension: np.ndarray
    slack_events: np.ndarray


@dataclass(frozen=True, slots=True)
class Keys:
    payload: str
    links: str
    alive: str      # liveliness: the plant is ready (kernels compiled, sockets bound) and publishing
    starting: str   # liveliness: the plant is up but not ready yet (compiling its kernels on first use)
    gcs_active: str  # liveliness, below it ``<vehicle id>/<Zenoh id>``: a ground controller flies that vehicle
    tick_end: str   # lockstep: the plant has sent all of a tick (module docstring)

    def active(self, vehicle_id: int, zid: str = "*") -> str:
        """The token key of ground controller ``zid`` flying ``vehicle_id`` (``*``: any)."""
        return f"{self.gcs_active}/{vehicle_id}/{zid}"


def keys(prefix: str = DEFAULT_PREFIX) -> Keys:
    """Key expressions of one plant: ``<prefix>/payload``, ``<prefix>/links``, the liveliness
    tokens ``<prefix>/alive`` (ready) and ``<prefix>/starting`` (up, not ready yet), and the ground
    controllers' claims ``<prefix>/gcs/active/<vehicle id>/<Zenoh id>``, and lockstep's
    ``<prefix>/lockstep/tick_end``."""
    return Keys(f"{prefix}/payload", f"{prefix}/links", f"{prefix}/alive", f"{prefix}/starting", f"{prefix}/gcs/active",
                f"{prefix}/lockstep/tick_end")


def encode_payload(h: Header, x0, v0, R0, Omega0) -> bytes:
    quat = rotation_to_quaternion(np.asarray(R0))
    return _HEADER.pack(MAGIC, VERSION, KIND_PAYLOAD, h.seq, h.sim_time, h.flight_time, h.phase, 0) + _PAYLOAD.pack(
        *np.concatenate([x0, v0, quat, Omega0])
    )


def encode_links(h: Header, q, omega, tension, slack_events) -> bytes:
    n = len(tension)
    rec = np.empty(n, dtype=_LINK)
    rec["q"], rec["omega"], rec["tension"], rec["slack_events"] = q, omega, tension, slack_events
    return _HEADER.pack(MAGIC, VERSION, KIND_LINKS, h.seq, h.sim_time, h.flight_time, h.phase, n) + rec.tobytes()


def encode_tick_end(h: Header) -> bytes:
    return _HEADER.pack(MAGIC, VERSION, KIND_TICK_END, h.seq, h.sim_time, h.flight_time, h.phase, 0)


def decode_tick_end(data: bytes) -> Header:
    data = bytes(data)
    h, count = _header(data, KIND_TICK_END)
    if len(data) != _HEADER.size or count != 0:
        raise CodecError(f"tick-end sample of {len(data)} bytes (count {count}): it is the header alone")
    return h


def _header(data: bytes, kind: int) -> tuple[Header, int]:
    if len(data) < _HEADER.size:
        raise CodecError(f"sample of {len(data)} bytes is shorter than the {_HEADER.size}-byte header")
    magic, version, got_kind, seq, sim_time, flight_time, phase, count = _HEADER.unpack_from(data)
    if magic != MAGIC:
        raise CodecError(f"bad magic {magic!r}")
    if version != VERSION:
        raise CodecError(f"layout version {version}, this build reads {VERSION}")
    if got_kind != kind:
        raise CodecError(f"sample kind {got_kind}, expected {kind}")
    if not (np.isfinite(sim_time) and np.isfinite(flight_time)) or phase not in PHASE_NAMES:
        raise CodecError("header times not finite or unknown phase")
    return Header(seq, sim_time, flight_time, phase), count


def decode_payload(data: bytes) -> PayloadSample:
    data = bytes(data)
    h, _ = _header(data, KIND_PAYLOAD)
    if len(data) != _HEADER.size + _PAYLOAD.size:
        raise CodecError(f"payload sample of {len(data)} bytes, expected {_HEADER.size + _PAYLOAD.size}")
    v = np.array(_PAYLOAD.unpack_from(data, _HEADER.size))
    if not np.all(np.isfinite(v)):
        raise CodecError("payload sample contains a non-finite value")
    quat = v[6:10]
    if abs(np.linalg.norm(quat) - 1.0) > 1e-6:
        raise CodecError("payload attitude quaternion is not unit length")
    return PayloadSample(h, v[0:3], v[3:6], quaternion_to_rotation(quat), v[10:13])


def decode_links(data: bytes, expected_links: int | None = None) -> LinkSample:
    data = bytes(data)
    h, n = _header(data, KIND_LINKS)
    if len(data) != _HEADER.size + n * _LINK.itemsize:
        raise CodecError(f"link sample of {len(data)} bytes does not hold {n} links")
    if expected_links is not None and n != expected_links:
        raise CodecError(f"link sample has {n} links, the system has {expected_links}")
    rec = np.frombuffer(data, dtype=_LINK, offset=_HEADER.size)
    q, omega, tension = rec["q"].copy(), rec["omega"].copy(), rec["tension"].copy()
    if not (np.all(np.isfinite(q)) and np.all(np.isfinite(omega)) and np.all(np.isfinite(tension))):
        raise CodecError("link sample contains a non-finite value")
    if np.abs(np.linalg.norm(q, axis=1) - 1.0).max(initial=0.0) > 1e-6:
        raise CodecError("link direction is not a unit vector")
    return LinkSample(h, q, omega, tension, rec["slack_events"].copy())


# Zenoh retries a connect endpoint that is not there yet with a back-off of 1 s doubling to 4 s
# (its defaults, connect/retry). A ground controller started beside a plant that is still starting
# then connected up to 3.5 s after the plant began to listen (measured here), past a fixed connect
# wait: the second failure of `make demo` on a fresh clone. Retrying every 50 ms growing to 0.5 s
# connects within half a second of the peer appearing, and costs nothing (one connect attempt).
CONNECT_RETRY = {"period_init_ms": 50, "period_max_ms": 500, "period_increase_factor": 2}


MODES = ("peer", "client")

# A client whose router is not there yet: zenoh.open() would fail at once (client connect/timeout_ms
# defaults to 0) and a plant started a moment before its router would exit. Waiting this long, with
# the retry above, lets plant, router and ground controller be started in any order.
CLIENT_CONNECT_TIMEOUT_MS = 10_000


class RouterUnreachable(ConnectionError):
    """Client mode and no Zenoh router answered at the endpoints given."""


def session_config(listen: list[str] | None = None, connect: list[str] | None = None, config_file: str | Path | None = None,
                   mode: str = "peer", wait_for_peers: bool = True):
    """A Zenoh config: a JSON5 file if given, else ``mode`` without multicast scouting.

    Peer mode (the default): the plant listens (default ``tcp/127.0.0.1:7447``) and the ground
    controller connects, so no router is needed. Client mode: both connect to a Zenoh router
    (``zenohd`` or ``gcs router``), the only thing that listens; it is what several hosts need
    (README "Deployment"). A connect endpoint not yet there, or lost (a router restarted), is
    retried every 50 ms to 0.5 s (``CONNECT_RETRY``); a client waits up to
    ``CLIENT_CONNECT_TIMEOUT_MS`` for its router when opened.

    ``wait_for_peers=False`` (peer mode): ``zenoh.open`` returns without waiting for its connect
    endpoints. Otherwise it waits until they are connected or ``scouting/delay`` (500 ms) has passed
    (``open/return_conditions/connect_scouted``, true by default: zenoh's ``Runtime::start_peer``,
    ``zenoh/src/net/runtime/orchestrator.rs``), which is the whole 500 ms for a peer not listening
    yet. For a session whose every use waits for the other side's liveliness tokens anyway.
    """
    import zenoh

    if config_file is not None:
        return zenoh.Config.from_file(str(config_file))
    if mode not in MODES:
        raise ValueError(f"Zenoh mode {mode!r}: one of {MODES}")
    if mode == "client" and not connect:
        raise ValueError("Zenoh client mode needs the router's endpoint to connect to (--zenoh-connect)")
    doc: dict = {"mode": mode, "scouting": {"multicast": {"enabled": False}}}
    if listen:
        doc["listen"] = {"endpoints": list(listen)}
    if connect:
        doc["connect"] = {"endpoints": list(connect), "retry": dict(CONNECT_RETRY)}
        if mode == "client":
            doc["connect"]["timeout_ms"] = CLIENT_CONNECT_TIMEOUT_MS
        elif not wait_for_peers:
            doc["open"] = {"return_conditions": {"connect_scouted": False}}
    return zenoh.Config.from_json5(json.dumps(doc))


def open_session(config, where: str = ""):
    """``zenoh.open(config)``, with a client's failure to reach its router said as such."""
    import zenoh

    try:
        return zenoh.open(config)
    except zenoh.ZError as exc:
        if "connect" in str(exc).lower():
            raise RouterUnreachable(f"no Zenoh router answered at {where or 'the configured endpoints'} "
                                    f"within {CLIENT_CONNECT_TIMEOUT_MS / 1e3:g} s ({exc}): is it running "
                                    "(zenohd, or gcs router) and reachable from this host?") from exc
        raise


def router_config(listen: list[str], config_file: str | Path | None = None):
    """A Zenoh router's config: a JSON5 file if given, else router mode listening on ``listen``,
    no multicast scouting, the admin space on (so the ports it got can be read back)."""
    import zenoh

    if config_file is not None:
        config = zenoh.Config.from_file(str(config_file))
        config.insert_json5("mode", '"router"')
    else:
        doc = {"mode": "router", "scouting": {"multicast": {"enabled": False}}, "listen": {"endpoints": list(listen)}}
        config = zenoh.Config.from_json5(json.dumps(doc))
    config.insert_json5("adminspace", json.dumps({"enabled": True, "permissions": {"read": True, "write": False}}))
    return config


def router_locators(session) -> list[str]:
    """The locators a router session listens on (ports chosen by the system filled in), from its admin space."""
    zid = str(session.info.zid())
    for reply in session.get(f"@/{zid}/router", timeout=2.0):
        if reply.ok is not None:
            return list(json.loads(bytes(reply.ok.payload)).get("locators", []))
    return []


class PlantPresence:
    """Whether a plant is there, from its liveliness tokens: ``ready`` once it publishes, ``starting``
    while it is up but still getting ready (both False when no plant is reachable).

    Updated on Zenoh's thread (liveliness is rare and the callback only sets a flag). ``losses``
    counts the ready token's disappearances, so that a reader polling ``ready`` now and then cannot
    miss a loss shorter than its polling (a router restarted in 0.8 s while the reader waited).
    """

    def __init__(self, session, prefix: str):
        k = keys(prefix)
        self.ready = False
        self.starting = False
        self.losses = 0
        self._subs = [session.liveliness().declare_subscriber(k.alive, self._on_ready, history=True),
                      session.liveliness().declare_subscriber(k.starting, self._on_starting, history=True)]

    def _on_ready(self, sample):
        present = _is_put(sample)
        if self.ready and not present:
            self.losses += 1
        self.ready = present

    def _on_starting(self, sample):
        self.starting = _is_put(sample)

    def close(self):
        _undeclare(self._subs)


def _is_put(sample) -> bool:
    return str(sample.kind).endswith("PUT")


def _undeclare(entities) -> None:
    for entity in entities:
        try:
            entity.undeclare()
        except Exception:  # the session may already be closed
            pass


class PlantStateSubscriber:
    """Latest payload and link samples of one plant, read by polling from the control loop.

    Samples wait in Zenoh ring channels until :meth:`poll` decodes them, so no
    Python thread is woken per sample: on a 2-core virtual machine each such
    wake-up (Zenoh's callback thread, then the loop's) adds 0.1-0.3 ms to the
    loop latency. Bad samples are counted and dropped, as are duplicates and
    samples older than the newest held. ``RING_DEPTH`` samples per key are kept;
    a loop that polls less often than that loses the oldest (it flies on the newest).

    One publisher at a time: samples are told apart by the Zenoh session that stamped them
    (``Timestamp.get_id()``; the plant stamps every sample). The first valid sample's publisher is
    followed; valid samples from another are counted in ``foreign_samples`` and dropped (logged
    once per publisher), unless the one followed has been silent for ``PUBLISHER_TAKEOVER_S``: then
    the plant was restarted, and its new session is followed. Silent means silent in what
    :meth:`poll` reads as well: after a stall of the loop's own reads (this machine's host takes
    the CPU for tens of milliseconds, sometimes for over a second) the plant's samples wait behind a
    second publisher's, and the first read must not move the loop to that one (the same race that
    moved vehicles to a fuzzer's socket, gcs/address_takeover.py). Zenoh without authentication
    cannot stop a publisher from forging another session's stamp: README "Security".
    """

    RING_DEPTH = 32
    PUBLISHER_TAKEOVER_S = 1.0

    def __init__(self, session, prefix: str, n_links: int):
        import zenoh

        k = keys(prefix)
        self._n = n_links
        self.payload: PayloadSample | None = None
        self.links: LinkSample | None = None
        self.payload_arrival_ns = 0  # when poll() decoded the newest payload sample (monotonic)
        self.payload_stamp_s: float | None = None  # its Zenoh timestamp (s since 1970), if its publisher gave one
        self.links_arrival_ns = 0
        self.bad_samples = 0
        self.stale_samples = 0
        self.foreign_samples = 0
        self.publisher: str | None = None  # the Zenoh id of the session whose samples are followed
        self.publisher_changes = 0
        self.foreign_publishers: dict[str, int] = {}
        self._publisher_heard_ns = 0
        self.presence = PlantPresence(session, prefix)
        self._payload_sub = session.declare_subscriber(k.payload, zenoh.handlers.RingChannel(self.RING_DEPTH))
        self._links_sub = session.declare_subscriber(k.links, zenoh.handlers.RingChannel(self.RING_DEPTH))
        self._tick_end_sub = session.declare_subscriber(k.tick_end, zenoh.handlers.RingChannel(self.RING_DEPTH))
        self.tick_end_ms: int | None = None  # the newest tick a lockstep plant has sent all of (read_tick_end)
        self._subs = [self._payload_sub, self._links_sub, self._tick_end_sub]

    def poll(self) -> bool:
        """Decode every sample waiting; True if a newer payload or link sample came."""
        links_waiting = self._waiting(self._links_sub, lambda data: decode_links(data, self._n))
        payload_waiting = self._waiting(self._payload_sub, decode_payload)
        if any(source == self.publisher for source, _, _ in links_waiting + payload_waiting):
            self._publisher_heard_ns = time.monotonic_ns()  # it speaks in this read: not silent, however long the stall
        links, _ = self._newest(links_waiting, self.links)
        if links is not None:
            self.links, self.links_arrival_ns = links, time.monotonic_ns()
        payload, stamp = self._newest(payload_waiting, self.payload)
        if payload is not None:
            self.payload, self.payload_arrival_ns = payload, time.monotonic_ns()
            self.payload_stamp_s = stamp.get_time().timestamp() if stamp is not None else None
        return links is not None or payload is not None

    def read_tick_end(self) -> int | None:
        """Read the waiting tick-end samples of a lockstep plant (module docstring); the newest tick it has
        sent all of (plant time, whole ms), None before the first. Read it *before* the tick's other
        inputs: they were all sent before it, so a read of them after this one finds them."""
        for source, header, _ in self._waiting(self._tick_end_sub, decode_tick_end):
            if not self._from_publisher(source):
                continue
            tick_ms = int(round(header.sim_time * 1000))
            if self.tick_end_ms is None or tick_ms > self.tick_end_ms:
                self.tick_end_ms = tick_ms
        return self.tick_end_ms

    def _waiting(self, subscriber, decode) -> list:
        """Every valid sample waiting on ``subscriber``, in arrival order: (its publisher, the decoded
        sample, its Zenoh timestamp). Invalid ones are counted and dropped."""
        waiting = []
        while (sample := subscriber.try_recv()) is not None:
            try:
                decoded = decode(bytes(sample.payload))
            except CodecError:
                self.bad_samples += 1
                continue
            stamp = sample.timestamp
            waiting.append((str(stamp.get_id()) if stamp is not None else "unstamped", decoded, stamp))
        return waiting

    def _newest(self, waiting: list, held):
        """The newest of the ``waiting`` samples (:meth:`_waiting`) from the publisher followed that is
        newer than ``held``, and its Zenoh timestamp, else (None, None)."""
        newest, stamp = None, None
        for source, decoded, sample_stamp in waiting:
            followed = self.publisher
            if not self._from_publisher(source):
                continue
            if self.publisher != followed:
                held = newest = None  # a new publisher (a restarted plant) counts its samples from 1 again
            current = newest or held
            if current is not None and decoded.header.seq <= current.header.seq:
                self.stale_samples += 1
                continue
            newest, stamp = decoded, sample_stamp
        return newest, stamp

    def _from_publisher(self, source: str) -> bool:
        """Whether a valid sample from the Zenoh session ``source`` comes from the publisher followed
        (see the class)."""
        now = time.monotonic_ns()
        if source != self.publisher:
            if self.publisher is not None and now - self._publisher_heard_ns < self.PUBLISHER_TAKEOVER_S * 1e9:
                if source not in self.foreign_publishers:
                    log.warning("Zenoh samples on the plant's keys from a second publisher (%s, following %s) "
                                "are dropped: two plants with one key prefix, or somebody else?", source, self.publisher)
                self.foreign_publishers[source] = self.foreign_publishers.get(source, 0) + 1
                self.foreign_samples += 1
                return False
            if self.publisher is not None:
                log.warning("Zenoh samples now from %s (%s silent %.1f s): a restarted plant", source, self.publisher,
                            (now - self._publisher_heard_ns) / 1e9)
                self.publisher_changes += 1
                self.payload = self.links = None  # the old publisher's: not to be compared with the new one's
                self.tick_end_ms = None
            self.publisher = source
        self._publisher_heard_ns = now
        return True

    def latest(self) -> tuple[PayloadSample | None, LinkSample | None]:
        """The newest samples decoded so far (by :meth:`poll`)."""
        return self.payload, self.links

    def close(self):
        self.presence.close()
        _undeclare(self._subs)
