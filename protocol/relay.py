"""``impair-relay``: a wall-clock UDP relay that impairs MAVLink links, in front of SITL or real radios.

::

    vehicles --> [--listen HOST:PORT]  impair-relay  [one socket per vehicle] --> ground station (--to)

Point the vehicles (their telemetry output, e.g. ArduPilot ``--serial0 udpclient:``,
PX4 ``mavlink start -o``, ``sitl-plant --gcs``, a radio's UDP bridge) at ``--listen``;
the relay forwards to the ground station at ``--to``. Every vehicle address gets a
socket of its own towards the ground station, as a NAT would, so the ground station
sees one address per vehicle and its replies find their way back. A vehicle's
MAVLink system id is read from its first packet's header and selects the ``vN.``
keys of the specification; ``down`` is vehicle to ground station, ``up`` the
reverse. Delays run on the wall clock; blackout times are seconds since the relay
started. It is the same impairment model (:mod:`protocol.impairment`) that
``sitl-plant`` applies in simulated time, without the Zenoh keys (Zenoh does not
pass through here).
"""

from __future__ import annotations

import argparse
import heapq
import itertools
import json
import logging
import select
import signal
import socket
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

from . import impairment

log = logging.getLogger("impair-relay")

MAVLINK_V2_MAGIC = 0xFD
MAVLINK_V1_MAGIC = 0xFE


def mavlink_system_id(datagram: bytes) -> int | None:
    """System id in the header of the first MAVLink frame of ``datagram``, or None if it is not MAVLink."""
    if len(datagram) >= 8 and datagram[0] == MAVLINK_V2_MAGIC:
        return datagram[5]
    if len(datagram) >= 6 and datagram[0] == MAVLINK_V1_MAGIC:
        return datagram[3]
    return None


@dataclass(frozen=True)
class RelayConfig:
    listen: tuple = ("127.0.0.1", 14650)    # where the vehicles send
    to: tuple = ("127.0.0.1", 14550)        # the ground station
    impair: str = ""
    duration_s: float | None = None         # stop after this long (default: until Ctrl-C / SIGTERM)
    stats_path: str | None = None           # write the counters here as JSON at the end


@dataclass
class _Peer:
    """One vehicle address, its socket towards the ground station and its two impaired directions."""

    address: tuple
    upstream: socket.socket
    system_id: int | None
    down: impairment.ImpairedLink
    up: impairment.ImpairedLink
    bad_datagrams: int = 0


@dataclass
class Relay:
    config: RelayConfig
    plan: impairment.ImpairmentPlan = field(init=False)

    def __post_init__(self):
        self.plan = impairment.parse(self.config.impair)
        if not self.plan.zenoh.is_null:
            raise impairment.ImpairmentSpecError("zenoh.* keys do not apply to a UDP relay (Zenoh does not pass through it)")
        self.listen = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.listen.bind(self.config.listen)
        self.listen.setblocking(False)
        self.peers: dict[tuple, _Peer] = {}
        self.by_upstream: dict[socket.socket, _Peer] = {}
        self.queue: list = []  # (release time, order, socket, datagram, destination)
        self.order = itertools.count()
        self.start = time.monotonic()
        self.stopping = False

    @property
    def address(self) -> tuple:
        return self.listen.getsockname()

    def _peer(self, address, datagram: bytes) -> _Peer:
        peer = self.peers.get(address)
        if peer is None:
            system_id = mavlink_system_id(datagram)
            vid = system_id if system_id is not None else 0
            upstream = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            upstream.bind((self.config.listen[0], 0))
            upstream.setblocking(False)
            # Streams by system id, so a run is reproducible whatever order the vehicles first speak in.
            peer = _Peer(address, upstream, system_id,
                         down=impairment.ImpairedLink(self.plan.link(vid, "down"), self.plan.seed, 2 * vid + 1),
                         up=impairment.ImpairedLink(self.plan.link(vid, "up"), self.plan.seed, 2 * vid))
            self.peers[address] = peer
            self.by_upstream[upstream] = peer
            log.info("vehicle %s at %s:%d -> ground station via %s:%d", system_id, *address, *upstream.getsockname())
        return peer

    def _offer(self, link: impairment.ImpairedLink, sock, datagram: bytes, destination) -> None:
        now = time.monotonic()
        for release, packet in link.offer(datagram, now, now - self.start):
            heapq.heappush(self.queue, (release, next(self.order), sock, packet, destination))

    def _release_due(self) -> None:
        now = time.monotonic()
        while self.queue and self.queue[0][0] <= now:
            _, _, sock, packet, destination = heapq.heappop(self.queue)
            try:
                sock.sendto(packet, destination)
            except OSError as exc:  # a vanished destination must not stop the relay
                log.debug("send to %s failed: %s", destination, exc)

    def _receive(self, sock) -> None:
        while True:
            try:
                datagram, address = sock.recvfrom(65535)
            except (BlockingIOError, InterruptedError):
                return
            except OSError:
                return  # e.g. ICMP port unreachable reported on a later recv
            if sock is self.listen:
                peer = self._peer(address, datagram)
                self._offer(peer.down, peer.upstream, datagram, self.config.to)
            else:
                peer = self.by_upstream[sock]
                self._offer(peer.up, self.listen, datagram, peer.address)

    def run(self) -> dict:
        deadline = None if self.config.duration_s is None else self.start + self.config.duration_s
        while not self.stopping:
            now = time.monotonic()
            if deadline is not None and now >= deadline:
                break
            timeout = 0.05
            if self.queue:
                timeout = min(timeout, max(0.0, self.queue[0][0] - now))
            if deadline is not None:
                timeout = min(timeout, max(0.0, deadline - now))
            ready, _, _ = select.select([self.listen, *self.by_upstream], [], [], timeout)
            for sock in ready:
                self._receive(sock)
            self._release_due()
        return self.stats()

    def stats(self) -> dict:
        return {
            "impairment": self.plan.as_dict(sorted(p.system_id or 0 for p in self.peers.values())),
            "counters": {f"vehicle {p.system_id} {d}": getattr(p, d).counters.as_dict()
                         for p in self.peers.values() for d in ("up", "down")},
        }

    def close(self) -> None:
        for sock in [self.listen, *self.by_upstream]:
            sock.close()


def _address(text: str) -> tuple:
    host, _, port = text.rpartition(":")
    if not host or not port.isdigit():
        raise argparse.ArgumentTypeError(f"expected HOST:PORT, got {text!r}")
    return host, int(port)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="impair-relay", description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--listen", type=_address, default=RelayConfig.listen, metavar="HOST:PORT",
                   help="where the vehicles send (default 127.0.0.1:14650)")
    p.add_argument("--to", type=_address, default=RelayConfig.to, metavar="HOST:PORT",
                   help="the ground station (default 127.0.0.1:14550)")
    p.add_argument("--impair", default="", metavar="SPEC",
                   help="e.g. delay=20ms,jitter=5ms,loss=10%%,v2.blackout=5+2 (keys as for gcs --impair)")
    p.add_argument("--duration", type=float, default=None, help="stop after S seconds (default: until Ctrl-C)")
    p.add_argument("--stats", default=None, help="write the counters as JSON to this file at the end")
    p.add_argument("-v", "--verbose", action="store_true")
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO if args.verbose else logging.WARNING, format="%(name)s: %(message)s")
    config = RelayConfig(listen=args.listen, to=args.to, impair=args.impair, duration_s=args.duration,
                         stats_path=args.stats)
    try:
        relay = Relay(config)
    except impairment.ImpairmentSpecError as exc:
        print(f"impair-relay: bad --impair: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:
        print(f"impair-relay: cannot listen on {config.listen[0]}:{config.listen[1]}: {exc}", file=sys.stderr)
        return 2

    def stop(*_):
        relay.stopping = True

    signal.signal(signal.SIGTERM, stop)
    signal.signal(signal.SIGINT, stop)  # also when started with SIGINT ignored (a background job): stop on it
    print(f"impair-relay: vehicles -> {config.listen[0]}:{config.listen[1]} -> {config.to[0]}:{config.to[1]}"
          f"{'  impairment: ' + config.impair if config.impair else ''}", file=sys.stderr)
    try:
        stats = relay.run()
    except KeyboardInterrupt:
        stats = relay.stats()
    finally:
        relay.close()
    if config.stats_path:
        Path(config.stats_path).write_text(json.dumps(stats, indent=2))
    for name, c in stats["counters"].items():
        print(f"  {name}: {c['offered']} offered, {c['passed']} passed, {c['dropped_loss']} lost, "
              f"{c['dropped_blackout']} blacked out, {c['duplicated']} duplicated, {c['reordered']} reordered",
              file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
