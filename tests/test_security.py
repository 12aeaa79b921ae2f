"""Layer 5: hostile senders during a flight. MAVLink 2 signing, the plant's sender checks (README: Security)."""

from __future__ import annotations

import ast
import json
import re
import shutil
import subprocess
import sys
import time
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

import zenoh

from gcs.demo import DemoConfig, run_demo, stop_plant
from gcs.flight import FlyConfig
from gcs.metrics import FlightLog, tracking_errors
from gcs.setup import disarm_all, give_signing_key, set_up
from gcs.vehicles import VehicleLinks
from protocol.mavlink_link import GUIDED_NOGPS, UdpEndpoint, command_long, mavlink
from protocol.mavlink_signing import UNITS_PER_S, Signing, wall_timestamp, write_key
from protocol import zenoh_link
from protocol.system import load_system
from sitl_plant.server import PlantConfig
from sitl_plant.firmware.processes import ARDUCOPTER, COPTER_PARM, stop as stop_processes

from .hostile import UP, Hostile, commanding_messages, encoder, signed_frames_in_tlog
from .sitl_helpers import free_tcp_port, pump, running_plant

SYSTEM = load_system("lee2014")
START = (0.0, 4.2, -0.5)  # the figure-eight's own start
KEY = bytes(range(40, 72))
WRONG_KEY = bytes(range(41, 73))
KINDS = ("COMMAND_LONG", "SET_MODE", "PARAM_SET", "SET_ATTITUDE_TARGET")
DOCS_ZENOH = Path(__file__).resolve().parent.parent / "docs" / "zenoh"


def _fly(out, duration_s, **kw):
    return run_demo(DemoConfig(system=SYSTEM, duration_s=duration_s, lockstep=True, out=out, plots=False,
                               record_mcap=False,  # run.mcap is tested once, in tests/test_recording.py
                               progress=False, initial_position=START, **kw))


def _tracking_rms(out) -> float:
    """The payload's RMS position error over [6, 12] s, past the take-off from rest. Measured 2026-12-17:
    0.126 mm without any hostile sender, and the attacked lockstep flights identical to it in every
    digit (RMS over [2, 12] s 0.02689016500699277 m in both)."""
    return tracking_errors(FlightLog.load_npz(out / "states.npz"), 6.0, 12.0).payload_position_rms_m


def _rejected(plant: dict, what: str, verdict: str) -> dict:
    """Counts over every vehicle of ``plant_stats.json``: ``what`` is "signing" or "link_guard"."""
    total: dict[str, int] = {}
    for v in plant["vehicles"]:
        for kind, count in v[what]["refused" if what == "link_guard" else "rejected"].get(verdict, {}).items():
            total[kind] = total.get(kind, 0) + count
    return total


def test_with_signing_a_third_sockets_unsigned_forged_and_replayed_packets_are_all_rejected(tmp_path):
    """1,000 unsigned and 1,000 wrongly signed commands and setpoints (spoofing the ground station's
    system id) at the vehicles, 500 + 500 forged attitudes of vehicle 1 at the ground station, and 20
    of the ground station's own signed setpoints replayed: all rejected and counted by kind, and the
    flight is the one it would have been."""
    key_file = tmp_path / "key"
    write_key(key_file, KEY)
    out = tmp_path / "run"
    replayed = []

    def attack(h: Hostile) -> None:
        plain, forged = encoder(), encoder(key=WRONG_KEY, link_id=0)
        for n in range(250):
            for message in commanding_messages(target=1 + (n % 3)):
                h.send(message, plain, h.vehicles[n % 3])
                h.send(message, forged, h.vehicles[n % 3])
            if n % 50 == 0:
                time.sleep(0.05)  # spread over the flight
        fake = mavlink.MAVLink_attitude_quaternion_message(0, 0.9, 0.43, 0.0, 0.0, 3.0, 0.0, 0.0)
        vehicle_1, forged_1 = encoder(1, 1), encoder(1, 1, key=WRONG_KEY)
        for n in range(500):  # paced: a burst would overflow the ground station's socket buffer
            h.send(fake, vehicle_1, h.gcs)
            h.send(fake, forged_1, h.gcs, pace_s=0.002 if n % 10 == 9 else 0.0)
        captured = []
        while len(captured) < 20:  # the ground station's tlog is written in batches
            captured = signed_frames_in_tlog(out / "telemetry.tlog", mavlink.MAVLINK_MSG_ID_SET_ATTITUDE_TARGET)
            time.sleep(0.05)
        for frame in captured[-20:]:
            target = frame[10 + 36]  # SET_ATTITUDE_TARGET's target_system: after time_boot_ms, q, rates, thrust
            h.send_raw(frame, h.vehicles[target - 1])
            replayed.append(target)

    hostile = Hostile(out, attack)
    hostile.start()
    summary = _fly(out, 12.0, signing_key_file=str(key_file))
    hostile.finish()
    plant = json.loads((out / "plant_stats.json").read_text())
    assert summary["outcome"] == "landed", summary
    assert _tracking_rms(out) <= 5e-4
    assert summary["setpoints_accepted"] == summary["setpoints_sent"], summary  # only ours, every one of ours
    assert summary["lockstep_timeouts"] == 0, summary["lockstep_timeout_at_s"]
    assert _rejected(plant, "signing", "unsigned") == {kind: 250 for kind in KINDS}
    assert _rejected(plant, "signing", "bad signature") == {kind: 250 for kind in KINDS}
    assert _rejected(plant, "signing", "replayed") == {"SET_ATTITUDE_TARGET": 20}, plant["vehicles"]
    assert len(replayed) == 20 and all(v["armed"] is False for v in plant["vehicles"])  # disarmed by us, at the end
    gcs = summary["input_counters"]["signing"]
    assert gcs["rejected"] == {"unsigned": {"ATTITUDE_QUATERNION": 500}, "bad signature": {"ATTITUDE_QUATERNION": 500}}
    assert not any(v.get("setpoints_rejected") for v in plant["vehicles"])


def test_without_signing_a_second_ground_station_is_refused_and_the_flight_lands(tmp_path):
    """No key: another system id's commands are dropped (MAV_OPTIONS bit 0, MAV_GCS_SYSID 255), and
    once our ground station has armed the vehicles, a second one spoofing its id from another socket
    is refused too (the plant's one-ground-station rule)."""
    out = tmp_path / "run"

    def attack(h: Hostile) -> None:
        other_gcs, spoofed = encoder(system_id=254), encoder(system_id=255)
        for n in range(100):
            for message in commanding_messages(target=1 + (n % 3)):
                h.send(message, other_gcs, h.vehicles[n % 3])
                h.send(message, spoofed, h.vehicles[n % 3])
            time.sleep(0.005)

    hostile = Hostile(out, attack)
    hostile.start()
    summary = _fly(out, 12.0)
    hostile.finish()
    plant = json.loads((out / "plant_stats.json").read_text())
    assert summary["outcome"] == "landed", summary
    assert _tracking_rms(out) <= 5e-4
    assert summary["setpoints_accepted"] == summary["setpoints_sent"], summary
    assert _rejected(plant, "link_guard", "not the ground station's system id") == {kind: 100 for kind in KINDS}
    assert _rejected(plant, "link_guard", "another ground station is flying it") == {kind: 100 for kind in KINDS}
    senders = {s for v in plant["vehicles"] for s in v["link_guard"]["refused_senders"]}
    assert {s.split(" at ")[0] for s in senders} == {"254/190", "255/190"}
    assert np.all([v["armed"] is False for v in plant["vehicles"]])


# -- against the real ArduCopter ----------------------------------------------------------------

needs_ardupilot = pytest.mark.skipif(not ARDUCOPTER.exists(), reason=f"no ArduCopter SITL build at {ARDUCOPTER}")


def _probes() -> dict[str, bytes]:
    """The same frames for the firmware and the plant: a harmless command (REQUEST_MESSAGE, answered
    by a COMMAND_ACK) to vehicle 1, from the ground station's system id, signed in every way that matters."""
    probe = command_long(1, mavlink.MAV_CMD_REQUEST_MESSAGE, float(mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION))
    good = encoder(key=KEY, link_id=7)
    first = probe.pack(good)
    now = wall_timestamp()
    return {"unsigned": probe.pack(encoder()), "wrong key": probe.pack(encoder(key=WRONG_KEY, link_id=7)),
            "signed": first, "replayed": first,
            "new stream 30 s old": probe.pack(_at(encoder(key=KEY, link_id=8), now - 30 * UNITS_PER_S)),
            "new stream 2 min old": probe.pack(_at(encoder(key=KEY, link_id=9), now - 120 * UNITS_PER_S)),
            "signed, next": probe.pack(good)}


def _at(enc, timestamp: int):
    enc.signing.timestamp = timestamp
    return enc


def _answered(sock: UdpEndpoint, address, frames: dict, service=lambda: None) -> dict[str, bool]:
    """Each frame sent on its own from ``sock``: was it answered (a COMMAND_ACK) within a second?"""
    out = {}
    for name, frame in frames.items():
        sock.send_raw(frame, address)
        deadline, acked = time.monotonic() + 1.0, False
        while time.monotonic() < deadline and not acked:
            acked = any(rx.message.get_type() == "COMMAND_ACK" and rx.message.command == mavlink.MAV_CMD_REQUEST_MESSAGE
                        for rx in sock.receive())
            service()
            time.sleep(0.005)
        out[name] = acked
    return out


def _first_address(sock: UdpEndpoint, service, timeout_s: float = 10.0) -> tuple:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if received := sock.receive():
            return received[-1].address
        service()
        time.sleep(0.01)
    raise TimeoutError("nothing heard on the third socket")


@needs_ardupilot
def test_the_real_arducopter_takes_the_key_flies_signed_and_rejects_what_the_plant_rejects(tmp_path):
    """ArduCopter SITL (its own quad model, so no plant is needed): our ground station on SERIAL1 (a
    telemetry radio's link, channel 1), a third socket on SERIAL2. The ground station gives it the key
    (SETUP_SIGNING), and its set-up (parameters read, set, verified; GUIDED_NOGPS; arming) and setpoints
    go through signed, every telemetry frame verified. Then the same seven frames go from the third
    socket to the firmware and to the plant's emulated ArduPilot: each answers exactly the same ones."""
    signing = Signing(KEY)
    signing.unsigned_until_signed = {1}
    links = VehicleLinks([1], ("127.0.0.1", 0), signing=signing)
    third = UdpEndpoint(("127.0.0.1", 0), 255, 190)
    workdir = tmp_path / "arducopter"
    workdir.mkdir()
    command = [str(ARDUCOPTER), "-I", "7", "--model", "quad", "--speedup", "10", "--defaults", str(COPTER_PARM), "-w",
               "--sysid", "1", "--serial0", "none", "--serial1", f"udpclient:127.0.0.1:{links.endpoint.address[1]}",
               "--serial2", f"udpclient:127.0.0.1:{third.address[1]}"]
    with open(workdir / "log", "w") as log:
        firmware = subprocess.Popen(command, cwd=workdir, stdout=log, stderr=subprocess.STDOUT, start_new_session=True)
    try:
        deadline = time.monotonic() + 30
        while links.missing_heartbeats():
            assert time.monotonic() < deadline, (workdir / "log").read_text()
            links.service()
            time.sleep(0.01)
        give_signing_key(links, [1])
        set_up(links, ["ardupilot"], 50.0, arm_timeout_s=60.0)
        for _ in range(25):
            links.send_attitude_targets([1], 0, np.eye(3)[None], np.zeros((1, 3)), np.array([0.2]))
            pump(links, 0.02)
        assert links.vehicles[1].armed and links.vehicles[1].custom_mode == GUIDED_NOGPS
        disarm_all(links, [1])
        deadline = time.monotonic() + 5
        while links.vehicles[1].armed and time.monotonic() < deadline:  # until its HEARTBEAT says so
            pump(links, 0.05)
        assert not links.vehicles[1].armed
        report = signing.report()
        assert report["rejected_total"] == 0 and report["accepted"] > 100, report
        assert report["accepted_unsigned_before_key"] >= 1  # it was heard before it had the key
        address = _first_address(third, links.service)
        firmware_answers = _answered(third, address, _probes(), links.service)
    finally:
        stop_processes([firmware])
        links.close()
    key_file = tmp_path / "key"
    write_key(key_file, KEY)
    with running_plant(tmp_path, "--signing-key", str(key_file), "--autopilot", "ardupilot", "--lockstep") as plant:
        [vehicle_1, *_] = ast.literal_eval(UP.search(plant.log_file.read_text()).group(1))
        plant_answers = _answered(third, vehicle_1, _probes())
    third.close()
    expected = {"unsigned": False, "wrong key": False, "signed": True, "replayed": False,
                "new stream 30 s old": False, "new stream 2 min old": False, "signed, next": True}
    assert firmware_answers == expected
    assert plant_answers == firmware_answers


# -- Zenoh -----------------------------------------------------------------------------------------


def test_zenoh_samples_malformed_or_from_a_second_publisher_are_counted_and_dropped(tmp_path):
    """The ground station's subscriber with two publishers on the plant's keys: the plant, and another
    session putting garbage, a wrong layout version, and valid samples (stamped with its own session,
    or not stamped) numbered far ahead. Only the plant's are taken; once the plant has been silent
    for a second, a restarted plant's are, numbered from 1 again."""
    endpoint = f"unixsock-stream/{tmp_path / 'zenoh.sock'}"
    keys = zenoh_link.keys()
    with zenoh.open(zenoh_link.session_config(listen=[endpoint])) as hub:
        inputs = zenoh_link.PlantStateSubscriber(hub, zenoh_link.DEFAULT_PREFIX, 3)
        with zenoh.open(zenoh_link.session_config(connect=[endpoint])) as plant, \
                zenoh.open(zenoh_link.session_config(connect=[endpoint])) as other:

            def put(session, seq, stamped=True, layout=None):
                payload, links = layout or _samples(seq)
                stamp = session.new_timestamp() if stamped else None
                for key, data in ((keys.payload, payload), (keys.links, links)):
                    session.put(key, data, timestamp=stamp) if stamp else session.put(key, data)

            _until(lambda: (put(plant, 1), inputs.poll(), inputs.payload is not None)[-1])
            for seq in range(2, 6):
                put(plant, seq)
            payload, links = _samples(10 ** 6)
            wrong_version = (payload[:4] + b"\x02\x00" + payload[6:], links[:4] + b"\x02\x00" + links[6:])
            # One at a time, each until it is counted: the subscriber keeps only its newest RING_DEPTH.
            counted = lambda: inputs.bad_samples + inputs.foreign_samples  # noqa: E731
            for seq in range(50):
                put(plant, 6 + seq)  # the plant goes on publishing meanwhile, as it does at 200 Hz
                for kw in (dict(layout=(b"garbage", b"\x00" * 40)), dict(layout=wrong_version),
                           dict(seq=10 ** 6 + seq), dict(seq=2 * 10 ** 6 + seq, stamped=False)):
                    before = counted()
                    put(other, kw.pop("seq", 0), **kw)
                    _until(lambda: (inputs.poll(), counted() == before + 2)[-1])
            put(plant, 56)
            # Until both of its samples are in: a CI run waited for the payload sample alone and read
            # the links sample of 55, the one of 56 not yet delivered (2026-12-24).
            _until(lambda: (inputs.poll(), inputs.payload.header.seq == 56 and inputs.links.header.seq == 56)[-1])
            assert inputs.bad_samples == 2 * 2 * 50  # garbage and wrong version, on both keys
            assert inputs.foreign_samples == 2 * 2 * 50
            assert set(inputs.foreign_publishers) == {str(other.zid()), "unstamped"}
            assert inputs.publisher == str(plant.zid())
        time.sleep(zenoh_link.PlantStateSubscriber.PUBLISHER_TAKEOVER_S + 0.2)
        with zenoh.open(zenoh_link.session_config(connect=[endpoint])) as restarted:
            _until(lambda: (put(restarted, 1), inputs.poll(), inputs.publisher == str(restarted.zid()))[-1])
            assert inputs.publisher_changes == 1 and inputs.payload.header.seq == 1
        inputs.close()


class _Waiting:
    """A subscriber's ring channel filled by the test, in the order it chooses (Zenoh's own delivery
    order between two sessions is not the test's to choose)."""

    def __init__(self):
        self.samples = []

    def try_recv(self):
        return self.samples.pop(0) if self.samples else None


def test_a_second_publisher_read_first_after_a_stall_is_not_taken_for_a_restarted_plant(tmp_path):
    """The loop's reads stall for longer than PUBLISHER_TAKEOVER_S (the host took the CPU) while the
    plant and a second publisher both go on: a second publisher's sample is read first, the plant's
    behind it. The plant spoke in that read, so it is not silent: the second one's are dropped and
    counted. Only a read with nothing from the plant moves the subscriber to a new one."""
    endpoint = f"unixsock-stream/{tmp_path / 'zenoh.sock'}"
    with zenoh.open(zenoh_link.session_config(listen=[endpoint])) as hub, \
            zenoh.open(zenoh_link.session_config(connect=[endpoint])) as plant, \
            zenoh.open(zenoh_link.session_config(connect=[endpoint])) as other, \
            zenoh.open(zenoh_link.session_config(connect=[endpoint])) as restarted:
        inputs = zenoh_link.PlantStateSubscriber(hub, zenoh_link.DEFAULT_PREFIX, 3)
        waiting = {"payload": _Waiting(), "links": _Waiting()}
        inputs._payload_sub, inputs._links_sub = waiting["payload"], waiting["links"]
        inputs.PUBLISHER_TAKEOVER_S = 0.5  # the stalls below outlast it, as a 1.2 s one outlasts 1 s

        def put(session, seq):
            payload, links = _samples(seq)
            stamp = session.new_timestamp()
            waiting["payload"].samples.append(SimpleNamespace(payload=payload, timestamp=stamp))
            waiting["links"].samples.append(SimpleNamespace(payload=links, timestamp=stamp))

        for seq in (1, 2, 3):
            put(plant, seq)
        inputs.poll()
        assert inputs.publisher == str(plant.zid()) and inputs.payload.header.seq == 3
        time.sleep(0.6)  # the stall: nothing read
        put(other, 10 ** 6)
        put(plant, 4)
        inputs.poll()
        assert inputs.publisher == str(plant.zid()) and inputs.publisher_changes == 0
        assert inputs.payload.header.seq == 4 and inputs.links.header.seq == 4
        assert inputs.foreign_samples == 2 and inputs.foreign_publishers == {str(other.zid()): 2}
        time.sleep(0.6)  # the plant gone: a read with nothing of it
        put(restarted, 1)
        inputs.poll()
        assert inputs.publisher == str(restarted.zid()) and inputs.publisher_changes == 1
        assert inputs.payload.header.seq == 1
        # Silent again; then one read with links from one new session and the payload from another.
        # The links (read first) move the subscriber; the other session is then a second publisher.
        time.sleep(0.6)
        payload, _ = _samples(7)
        _, links = _samples(9)
        waiting["links"].samples.append(SimpleNamespace(payload=links, timestamp=other.new_timestamp()))
        waiting["payload"].samples.append(SimpleNamespace(payload=payload, timestamp=plant.new_timestamp()))
        inputs.poll()
        assert inputs.publisher == str(other.zid()) and inputs.publisher_changes == 2
        assert inputs.links.header.seq == 9 and inputs.payload is None  # the restarted one's payload is not kept
        assert inputs.foreign_publishers[str(plant.zid())] == 1
        inputs.close()


def _samples(seq: int) -> tuple[bytes, bytes]:
    h = zenoh_link.Header(seq, seq * 0.005, 0.0, zenoh_link.PHASE_HELD)
    payload = zenoh_link.encode_payload(h, np.zeros(3), np.zeros(3), np.eye(3), np.zeros(3))
    links = zenoh_link.encode_links(h, np.tile([0.0, 0.0, 1.0], (3, 1)), np.zeros((3, 3)), np.ones(3), np.zeros(3))
    return payload, links


def _until(condition, timeout_s: float = 10.0) -> None:
    deadline = time.monotonic() + timeout_s
    while not condition():
        assert time.monotonic() < deadline, "not within the time"
        time.sleep(0.02)


def test_zenoh_listens_and_connects_on_loopback_only_by_default():
    """Peer mode, no multicast scouting (which would send to 224.0.0.224 on every interface), the
    plant listening and the ground station connecting on 127.0.0.1 only."""
    for config, key in ((zenoh_link.session_config(listen=list(PlantConfig.zenoh_listen)), "listen"),
                        (zenoh_link.session_config(connect=list(FlyConfig.zenoh_connect)), "connect")):
        assert json.loads(config.get_json("mode")) == "peer"
        assert json.loads(config.get_json("scouting/multicast/enabled")) is False
        assert json.loads(config.get_json(f"{key}/endpoints")) == ["tcp/127.0.0.1:7447"]


def _certificates(directory: Path) -> None:
    """A CA, certificates it signs for the plant, the ground station and an intruder, and a rogue
    certificate from another CA (openssl; subjectAltName 127.0.0.1 and localhost)."""
    def run(*args):
        subprocess.run(["openssl", *args], cwd=directory, check=True, capture_output=True)

    (directory / "san.ext").write_text("subjectAltName=IP:127.0.0.1,DNS:localhost\n")
    for ca in ("ca", "other-ca"):
        run("req", "-x509", "-newkey", "rsa:2048", "-nodes", "-keyout", f"{ca}.key", "-out", f"{ca}.pem", "-days", "1",
            "-subj", f"/CN={ca}")
    for name, ca in (("plant", "ca"), ("gcs", "ca"), ("rogue", "other-ca")):
        run("req", "-newkey", "rsa:2048", "-nodes", "-keyout", f"{name}.key", "-out", f"{name}.csr", "-subj", f"/CN={name}")
        run("x509", "-req", "-in", f"{name}.csr", "-CA", f"{ca}.pem", "-CAkey", f"{ca}.key", "-CAcreateserial",
            "-out", f"{name}.pem", "-days", "1", "-extfile", "san.ext")


def _documented_config(name: str, directory: Path, port: int, **replace) -> Path:
    """docs/zenoh/NAME.json5 as README says to adapt it: our paths, and an address on loopback."""
    text = (DOCS_ZENOH / f"{name}.json5").read_text().replace("/etc/payload_sitl/zenoh/", f"{directory}/")
    text = text.replace("tls/0.0.0.0:7448", f"tls/127.0.0.1:{port}").replace("tls/plant.example:7448", f"tls/localhost:{port}")
    for old, new in replace.items():
        assert old in text, old
        text = text.replace(old, new)
    path = directory / f"{name}-{len(replace)}.json5"
    path.write_text(text)
    return path


@pytest.mark.skipif(shutil.which("openssl") is None, reason="openssl is not installed: no certificates to make")
def test_zenoh_with_the_documented_tls_and_password_configuration(tmp_path):
    """The plant with docs/zenoh/plant.json5: a ground station with docs/zenoh/gcs.json5 gets its
    samples and presence; one with the wrong password, one with a certificate of another CA, and one
    with no TLS at all get nothing."""
    _certificates(tmp_path)
    users = tmp_path / "users.txt"
    users.write_text("plant:change-me-plant\ngcs:change-me-gcs\n")
    users.chmod(0o600)
    port = free_tcp_port()
    plant_config = _documented_config("plant", tmp_path, port)
    stats = tmp_path / "plant_stats.json"
    with open(tmp_path / "plant.log", "w") as log:
        process = subprocess.Popen([sys.executable, "-m", "sitl_plant.cli", "--zenoh-config", str(plant_config),
                                    "--vehicle-ports", "0,0,0", "--gcs", "127.0.0.1:9", "--stats-file", str(stats), "-v"],
                                   stdout=log, stderr=subprocess.STDOUT)
    try:
        clients = {"gcs": _documented_config("gcs", tmp_path, port),
                   "wrong password": _documented_config("gcs", tmp_path, port, **{'"change-me-gcs"': '"guess"'}),
                   "rogue certificate": _documented_config("gcs", tmp_path, port, **{"gcs.key": "rogue.key", "gcs.pem": "rogue.pem"}),
                   "no TLS": None}
        heard = {}
        for name, config in clients.items():
            session_config = (zenoh_link.session_config(config_file=config) if config else
                              zenoh_link.session_config(connect=[f"tcp/127.0.0.1:{port}"]))
            with zenoh.open(session_config) as session:
                inputs = zenoh_link.PlantStateSubscriber(session, zenoh_link.DEFAULT_PREFIX, 3)
                deadline = time.monotonic() + (60 if name == "gcs" else 2)  # the plant may still be compiling
                while time.monotonic() < deadline and not (inputs.payload and inputs.presence.ready):
                    assert process.poll() is None, (tmp_path / "plant.log").read_text()
                    inputs.poll()
                    time.sleep(0.02)
                heard[name] = bool(inputs.payload) and inputs.presence.ready
                inputs.close()
    finally:
        stop_plant(process, timeout_s=15)
    assert heard == {"gcs": True, "wrong password": False, "rogue certificate": False, "no TLS": False}


def test_a_flight_with_forged_and_malformed_zenoh_samples_published_at_the_plant_is_unaffected(tmp_path):
    """During a lockstep flight a third Zenoh session connects to the plant's endpoint and publishes,
    on the plant's own keys, garbage, version-2 layouts and valid samples numbered far ahead with the
    payload 3 m off. They reach the ground station (the plant's peer session forwards them to it) and
    each is counted and dropped: malformed ones as bad, the valid ones as another publisher's. The
    flight is the unattacked one."""
    out = tmp_path / "run"
    endpoint_pattern = re.compile(r"zenoh \('([^']+)',\)")
    published = []

    def attack(h: Hostile) -> None:
        endpoint = endpoint_pattern.search(h.log_path.read_text()).group(1)
        keys = zenoh_link.keys()
        with zenoh.open(zenoh_link.session_config(connect=[endpoint])) as session:
            for seq in range(400):
                h_ = zenoh_link.Header(10 ** 7 + seq, 100.0 + seq * 0.005, 50.0, zenoh_link.PHASE_FLYING)
                forged = zenoh_link.encode_payload(h_, np.array([0.0, 4.2, 2.5]), np.zeros(3), np.eye(3), np.zeros(3))
                for data in (b"garbage", forged[:4] + b"\x02\x00" + forged[6:], forged):
                    session.put(keys.payload, data, timestamp=session.new_timestamp())
                    published.append(data)
                time.sleep(0.005)

    hostile = Hostile(out, attack)
    hostile.start()
    summary = _fly(out, 12.0)
    hostile.finish()
    assert len(published) == 1200
    assert summary["outcome"] == "landed", summary
    assert _tracking_rms(out) <= 5e-4
    counters = summary["input_counters"]
    # Measured 2026-12-17: 800 and 400, all of them. A stall of the ground station longer than its
    # ring of 32 samples per key would lose some before they are counted: a tenth is allowed for that.
    assert 720 <= summary["bad_zenoh_samples"] <= 800 and 360 <= counters["foreign_zenoh_samples"] <= 400, counters
    assert len(counters["foreign_zenoh_publishers"]) == 1
