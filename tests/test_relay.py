"""impair-relay: the wall-clock UDP relay that impairs MAVLink links in front of SITL or real vehicles."""

from __future__ import annotations

import json
import socket
import signal
import subprocess
import sys
import threading
import time

import pytest

from gcs.flight import FlyConfig
from protocol.mavlink_link import mavlink
from protocol.relay import Relay, RelayConfig, main, mavlink_system_id

from .sitl_helpers import free_udp_port, real_time_priority, running_plant


def _heartbeat(system_id: int) -> bytes:
    mav = mavlink.MAVLink(None, srcSystem=system_id, srcComponent=1)
    return mavlink.MAVLink_heartbeat_message(mavlink.MAV_TYPE_QUADROTOR, 3, 0, 0, 0, 3).pack(mav)


def _udp():
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    s.settimeout(2.0)
    return s


@pytest.fixture
def relay_between():
    """A relay in a thread between two fake vehicles and a fake ground station; yields a starter."""
    started = []

    def start(spec: str):
        gcs = _udp()
        relay = Relay(RelayConfig(listen=("127.0.0.1", 0), to=gcs.getsockname(), impair=spec, duration_s=10.0))
        thread = threading.Thread(target=relay.run, daemon=True)
        thread.start()
        started.append((relay, thread, gcs))
        return relay, gcs

    yield start
    for relay, thread, gcs in started:
        relay.stopping = True
        thread.join(timeout=5)
        relay.close()
        gcs.close()


def test_system_id_is_read_from_mavlink_v1_and_v2_headers():
    assert mavlink_system_id(_heartbeat(7)) == 7
    v1 = bytes([0xFE, 9, 0, 42, 1, 0]) + bytes(11)
    assert mavlink_system_id(v1) == 42
    assert mavlink_system_id(b"hello world") is None and mavlink_system_id(b"") is None


def test_relay_delays_both_ways_and_gives_each_vehicle_its_own_address(relay_between):
    relay, gcs = relay_between("delay=40ms,v2.down.loss=100%")
    v1, v2 = _udp(), _udp()
    sent = time.monotonic()
    v1.sendto(_heartbeat(1), relay.address)
    data, via = gcs.recvfrom(4096)
    down = time.monotonic() - sent
    assert mavlink_system_id(data) == 1 and 0.039 <= down < 0.2, down
    # The reply goes to the relay's socket for vehicle 1 and comes back delayed to vehicle 1.
    sent = time.monotonic()
    gcs.sendto(b"command for vehicle 1", via)
    reply, source = v1.recvfrom(4096)
    up = time.monotonic() - sent
    assert reply == b"command for vehicle 1" and source == relay.address and 0.039 <= up < 0.2, up
    for _ in range(5):  # vehicle 2's downlink loses everything; vehicle 1's still passes
        v2.sendto(_heartbeat(2), relay.address)
        v1.sendto(_heartbeat(1), relay.address)
    time.sleep(0.2)
    gcs.settimeout(0.3)
    heard = set()
    try:
        while True:
            data, source = gcs.recvfrom(4096)
            heard.add((mavlink_system_id(data), source))
    except socket.timeout:
        pass
    assert heard == {(1, via)}, heard
    stats = relay.stats()["counters"]
    assert stats["vehicle 2 down"]["dropped_loss"] == 5 and stats["vehicle 1 down"]["passed"] == 6, stats
    v1.close()
    v2.close()


def test_relay_rejects_zenoh_keys_and_bad_specs(capsys):
    assert main(["--impair", "zenoh.loss=10%", "--listen", f"127.0.0.1:{free_udp_port()}"]) == 2
    assert "zenoh" in capsys.readouterr().err
    assert main(["--impair", "wobble=3", "--listen", f"127.0.0.1:{free_udp_port()}"]) == 2
    assert "unknown key" in capsys.readouterr().err


def test_gcs_flies_the_plant_through_the_relay_in_real_time(tmp_path):
    """sitl-plant -> impair-relay (10 ms each way) -> gcs fly: the loop latency the plant measures
    holds the uplink delay, the flight ends on the stand, and the relay counted every vehicle."""
    with running_plant(tmp_path, bind_ground_station=False) as plant:  # the relay binds it
        fly_port = free_udp_port()
        stats_file = tmp_path / "relay.json"
        relay = subprocess.Popen(real_time_priority([sys.executable, "-m", "protocol.relay", "--listen",
                                                     f"127.0.0.1:{plant.gcs_port}", "--to", f"127.0.0.1:{fly_port}",
                                                     "--impair", "delay=10ms", "--stats", str(stats_file)]),
                                 # with SIGINT ignored, as a background job: it stops on it all the same
                                 preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_IGN))
        try:
            fly = subprocess.run(real_time_priority([sys.executable, "-m", "gcs.cli", "fly", "--bind",
                                                     f"127.0.0.1:{fly_port}", "--zenoh-connect", plant.zenoh_endpoint,
                                                     "--trajectory", "hover", "--duration", "3", "--compensate", "20"]),
                                 capture_output=True, text=True, timeout=120)
        finally:
            relay.send_signal(2)
            relay.wait(timeout=10)
        assert fly.returncode == 0, fly.stderr[-3000:]
        stats = plant.stop()
    assert stats["outcome"] == "landed", stats["outcome"]
    latency = stats["latency_ms"]
    # State time to setpoint arrival: the payload state comes over Zenoh (not relayed), so this is
    # the 10 ms uplink delay plus the loop itself; the vehicles' telemetry is 10 ms older on arrival.
    # The fastest tick shows the delay applied once, not twice (20 ms) and not skipped (the loop
    # alone, about 1 ms): 11.5 ms alone. A setpoint is credited to the tick its stamp maps to on the
    # vehicle's clock, and that mapping (TIMESYNC through the relay's delay both ways) can be a control
    # period off when the load makes the two legs unequal: beside two busy loops the fastest tick
    # was 7.7 ms (2026-12-23). So the bounds are the delay less a period, and twice it less a period.
    # The median holds the loop's scheduling too (13.2 ms alone; 20.3 ms beside two busy loops, 23.9 ms
    # beside another flight), so it is only bounded below.
    period_ms = 1000.0 / FlyConfig.control_rate_hz
    assert 10.0 - period_ms <= latency["min"] < 20.0 - period_ms and latency["p50"] >= 10.0, latency
    counters = json.loads(stats_file.read_text())["counters"]
    assert {f"vehicle {v} {d}" for v in (1, 2, 3) for d in ("up", "down")} <= set(counters), counters
    # every packet accounted for (passed or dropped), and all of them relayed late (10 ms is never 0)
    assert all(c["passed"] > 100 and c["offered"] == c["passed"] + c["dropped_loss"] + c["dropped_blackout"]
               and c["delayed"] == c["passed"] for c in counters.values()), counters
