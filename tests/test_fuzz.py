"""Hostile and malformed MAVLink, seeded and bounded in time: at the autopilots and the ground station
directly, as a flood, and as 100,000 datagrams at both processes during a flight (README: Security)."""

from __future__ import annotations

import json
import random
import socket
import time

import numpy as np

from gcs.demo import DemoConfig, run_demo
from gcs.metrics import FlightLog, tracking_errors
from gcs.vehicles import VehicleLinks
from protocol.mavlink_link import DATAGRAMS_PER_RECEIVE, ReceivedMessage, UdpEndpoint, new_encoder, new_parser
from protocol.system import load_system
from sitl_plant.autopilots import make_fleets
from sitl_plant.clock import vehicle_clocks
from sitl_plant.link_guard import NOT_FLYING_IT
from sitl_plant.message_routing import INBOX_PER_CALL
from sitl_plant.server import PlantConfig, PlantServer

from .fuzz import READ_BY_US, frames, hostile_message
from .hostile import Hostile

START = (0.0, 4.2, -0.5)


def _decoded(msg, system_id: int, component_id: int = 1):
    """``msg`` as a receiver gets it: packed, then parsed (strings trimmed, arrays as lists)."""
    return new_parser().parse_buffer(msg.pack(new_encoder(system_id, component_id)))[0]


def test_every_autopilot_takes_any_message_with_hostile_fields_and_its_setpoint_stays_finite():
    """20,000 messages per profile, those the autopilots read four times in five, every field NaN,
    inf, an extreme or an odd enum at random: nothing raises and no setpoint taken is not finite."""
    for name in ("lee2014", "lee2014_ardupilot", "lee2014_px4"):
        system = load_system(name)
        _, vehicles = make_fleets(system, vehicle_clocks(system.n, 0), 200.0, 1.0)
        rng = random.Random(name)
        replies = []
        for k in range(20000):
            v = vehicles[k % system.n]
            msg = _decoded(hostile_message(rng, rng.choice(READ_BY_US) if rng.random() < 0.8 else None), 255, 190)
            v.handle(msg, k * 1e-3, replies.append)
            if k % 50 == 0:
                v.update(k * 1e-3, replies.append)
            if v.setpoint is not None:
                assert np.all(np.isfinite(v.setpoint.attitude)) and np.isfinite(v.setpoint.throttle), (name, msg)
        assert len(replies) > 1000, name  # the messages reached the handlers, which answered many
        assert sum(sum(v.rejected.values()) for v in vehicles) > 100, name  # and refused setpoints


def test_the_ground_station_takes_any_telemetry_with_hostile_fields_from_its_vehicles():
    """Hostile telemetry from the vehicles' own addresses (it passes every source check): nothing
    raises, and the attitude, rates, position and velocity kept are always finite."""
    links = VehicleLinks([1, 2, 3], ("127.0.0.1", 0))
    try:
        rng = random.Random(7)
        for k in range(20000):
            vid = 1 + k % 3
            msg = _decoded(hostile_message(rng, rng.choice(READ_BY_US) if rng.random() < 0.8 else None), vid)
            links._handle(ReceivedMessage(msg, ("127.0.0.1", 40000 + vid), time.monotonic_ns(), b""))
        assert not links.handler_errors, links.handler_errors
        for v in links.vehicles.values():
            for value in (v.attitude, v.body_rate, v.position, v.velocity):
                assert value is None or np.all(np.isfinite(value)), v
            assert v.stale_samples > 0  # NaN and inf samples were seen and refused
    finally:
        links.close()


def test_a_flood_is_taken_a_bounded_amount_at_a_time():
    sender, receiver = UdpEndpoint(("127.0.0.1", 0), 1, 1), UdpEndpoint(("127.0.0.1", 0), 255, 190)
    receiver.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4 << 20)  # room for all 600
    try:
        for _ in range(600):
            sender.send_raw(b"\xfd\x00junk", receiver.address)
        time.sleep(0.1)
        assert receiver.receive() == [] and receiver.counters.datagrams == DATAGRAMS_PER_RECEIVE
        receiver.receive()
        assert receiver.counters.datagrams == 2 * DATAGRAMS_PER_RECEIVE
    finally:
        sender.close()
        receiver.close()
    plant = PlantServer(PlantConfig(system=load_system("lee2014"), vehicle_ports=(0, 0, 0)))
    try:
        for _ in range(1000):
            plant._inbox.put((0, b"junk", ("127.0.0.1", 9), 0, False))
        plant._process_inbox()
        assert plant._inbox.qsize() == 1000 - INBOX_PER_CALL  # the physics step after it is not held up
    finally:
        for endpoint in plant.endpoints:
            endpoint.close()


def test_100000_fuzzed_datagrams_at_both_processes_during_a_flight(tmp_path):
    """Seeded: hostile well-formed messages (every message we read, and any other), mutated frames and
    random bytes from system ids 255 (ours), 254, the vehicles' and others, at the three vehicles'
    ports and the ground station's, while a lockstep figure-eight flies. Nothing crashes or raises,
    none of it is taken as a setpoint or a command, the flight tracks as the unattacked one does."""
    out = tmp_path / "run"
    datagrams = frames(random.Random(2026), 100_000)

    def attack(h: Hostile) -> None:
        targets = [*h.vehicles, h.gcs]
        for k, data in enumerate(datagrams):
            h.send_raw(data, targets[k % 4])
            if k % 50 == 49:
                time.sleep(0.001)  # about 30,000 a second: the sockets' buffers hold it

    hostile = Hostile(out, attack)
    hostile.start()
    summary = run_demo(DemoConfig(system=load_system("lee2014"), duration_s=12.0, lockstep=True, out=out, plots=False,
                                  record_mcap=False,  # run.mcap is tested once, in tests/test_recording.py
                                  progress=False, initial_position=START))
    hostile.finish()
    plant = json.loads((out / "plant_stats.json").read_text())
    assert hostile.sent == 100_000
    assert summary["outcome"] == "landed", summary
    # Measured 2026-12-17: 0.126 mm over [6, 12] s, as without the fuzz (tests/test_security.py).
    assert tracking_errors(FlightLog.load_npz(out / "states.npz"), 6.0, 12.0).payload_position_rms_m <= 5e-4
    # Every setpoint taken was ours: the others' were refused by the plant's sender checks (it is being
    # flown) or were no setpoint at all. At 30,000 datagrams a second a few of ours are lost in the
    # kernel's socket buffers (measured: 2 of 10,203), as on a jammed radio.
    assert summary["setpoints_sent"] - 10 <= summary["setpoints_accepted"] <= summary["setpoints_sent"], summary
    refused = {kind for v in plant["vehicles"] for kind in v["link_guard"]["refused"].get(NOT_FLYING_IT, {})}
    assert {"SET_ATTITUDE_TARGET", "COMMAND_LONG", "SET_MODE", "PARAM_SET"} <= refused
    assert not plant["handler_errors"], plant["handler_errors"]
    assert not summary["input_counters"]["handler_errors"]
    # No vehicle moved to the fuzzer's socket, whatever pauses the vehicles' telemetry had (it once did,
    # after 1.0 s without their packets: tests/test_address_takeover.py), and no forged stamp was taken.
    assert not any(summary["input_counters"]["address_changes"].values()), summary["input_counters"]
    assert sum(v["bad_datagrams"] for v in plant["vehicles"]) > 10_000
    assert sum(v["link_guard"]["refused_total"] for v in plant["vehicles"]) > 1_000
    assert summary["bad_datagrams"] > 5_000
    assert "Traceback" not in (out / "plant.log").read_text()
