"""The bare floor under the loop latency: a two-process UDP + Zenoh echo on loopback, nothing else.

The real-time loop latency (``bench.realtime``) is the time from the plant sending a tick's state
(one ATTITUDE_QUATERNION per vehicle over UDP, the payload and link samples over Zenoh) to each
vehicle's SET_ATTITUDE_TARGET arriving back at the plant. This measures the same exchange with all
the work taken out: a "plant" here sends n datagrams of an ATTITUDE_QUATERNION's size and puts two
Zenoh samples of the payload's and links' sizes every 5 ms; a second process, the "ground
controller", polls its socket and subscribers without sleeping (as ``gcs.input_wait`` does when a tick is
due), and once the tick is complete sends n datagrams of a SET_ATTITUDE_TARGET's size back. The
latency of each reply is its arrival (read by a thread blocked in ``recv``, as the plant's receive
thread) less the tick's send time. Same Zenoh set-up as ``gcs demo``: peer mode over a Unix socket.

``python -m bench.echo_baseline [--seconds S]``; :func:`measure` is what ``bench.realtime`` calls.
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import struct
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from protocol import zenoh_link

PERIOD_S = 0.005
N_VEHICLES = 3
# On the wire, as the product's are for n = 3: MAVLink 2 frames of an ATTITUDE_QUATERNION and a
# SET_ATTITUDE_TARGET (pymavlink, non-zero fields), the payload and link samples of protocol.zenoh_link.
ATTITUDE_BYTES, SETPOINT_BYTES = 44, 51
PAYLOAD_BYTES, LINKS_BYTES = 140, 216
KEY_PAYLOAD, KEY_LINKS = "echo/payload", "echo/links"


def _responder(endpoint: str, plant_port: int) -> None:
    """The "ground controller": for every tick, wait for n datagrams and both Zenoh samples, then answer."""
    import zenoh

    session = zenoh_link.open_session(zenoh_link.session_config(connect=[endpoint]))
    subs = [session.declare_subscriber(key, zenoh.handlers.RingChannel(8)) for key in (KEY_PAYLOAD, KEY_LINKS)]
    udp = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    udp.bind(("127.0.0.1", 0))
    udp.setblocking(False)
    udp.sendto(b"hello", ("127.0.0.1", plant_port))  # tells the plant where we are
    reply = bytes(SETPOINT_BYTES)
    got = {}  # tick -> [datagrams, samples]
    while True:
        try:
            data, _ = udp.recvfrom(2048)
            if data == b"stop":
                break
            tick = struct.unpack_from("<I", data)[0]
            got.setdefault(tick, [0, 0])[0] += 1
        except BlockingIOError:
            pass
        for sub in subs:
            while (sample := sub.try_recv()) is not None:
                tick = struct.unpack_from("<I", bytes(sample.payload))[0]
                got.setdefault(tick, [0, 0])[1] += 1
        for tick in [t for t, (d, z) in got.items() if d == N_VEHICLES and z == 2]:
            for _ in range(N_VEHICLES):
                udp.sendto(struct.pack("<I", tick) + reply[4:], ("127.0.0.1", plant_port))
            del got[tick]
    session.close()


def measure(seconds: float = 10.0) -> dict:
    """Run the echo for ``seconds``; latency p50/p99/max (ms) over every reply, and how many came back."""
    with tempfile.TemporaryDirectory(prefix="echo-") as tmp:
        endpoint = f"unixsock-stream/{Path(tmp) / 'zenoh.sock'}"
        session = zenoh_link.open_session(zenoh_link.session_config(listen=[endpoint]))
        pubs = [session.declare_publisher(KEY_PAYLOAD), session.declare_publisher(KEY_LINKS)]
        udp = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        udp.bind(("127.0.0.1", 0))
        env = {**os.environ, "PYTHONPATH": os.pathsep.join(filter(None, [str(Path(__file__).parents[1]),
                                                                         os.environ.get("PYTHONPATH")]))}
        child = subprocess.Popen([sys.executable, "-m", "bench.echo_baseline", "--respond", endpoint,
                                  str(udp.getsockname()[1])], env=env)
        try:
            _, responder = udp.recvfrom(64)
            sent_ns: dict[int, int] = {}
            latencies: list[float] = []
            done = threading.Event()

            def receive():  # as the plant's receive thread: blocked in recv, stamping each arrival
                udp.settimeout(0.2)
                while not done.is_set():
                    try:
                        data, _ = udp.recvfrom(2048)
                    except socket.timeout:
                        continue
                    arrival = time.monotonic_ns()
                    tick = struct.unpack_from("<I", data)[0]
                    if tick in sent_ns:
                        latencies.append((arrival - sent_ns[tick]) / 1e6)

            reader = threading.Thread(target=receive, daemon=True)
            reader.start()
            attitude = bytes(ATTITUDE_BYTES)
            payload, links = bytes(PAYLOAD_BYTES), bytes(LINKS_BYTES)
            time.sleep(1.0)  # Zenoh's peers connect
            ticks = int(seconds / PERIOD_S)
            next_t = time.monotonic()
            for tick in range(ticks):
                next_t += PERIOD_S
                delay = next_t - time.monotonic()
                if delay > 0:
                    time.sleep(delay)
                stamp = struct.pack("<I", tick)
                sent_ns[tick] = time.monotonic_ns()
                for _ in range(N_VEHICLES):
                    udp.sendto(stamp + attitude[4:], responder)
                pubs[1].put(stamp + links[4:])
                pubs[0].put(stamp + payload[4:])
            time.sleep(0.2)
            done.set()
            udp.sendto(b"stop", responder)
            child.wait(timeout=10)
        finally:
            if child.poll() is None:
                child.kill()
            session.close()
    a = np.array(latencies) if latencies else np.full(1, np.nan)
    return {"p50_ms": float(np.percentile(a, 50)), "p99_ms": float(np.percentile(a, 99)), "max_ms": float(a.max()),
            "replies": len(latencies), "expected": ticks * N_VEHICLES}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--seconds", type=float, default=10.0)
    parser.add_argument("--respond", nargs=2, metavar=("ENDPOINT", "PORT"), help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.respond:
        _responder(args.respond[0], int(args.respond[1]))
        return 0
    print(json.dumps(measure(args.seconds), indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
