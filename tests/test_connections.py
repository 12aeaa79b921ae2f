"""Per-vehicle connections (issue 11): the system description's ``connection`` key and the transports.

Fake vehicles on 127.0.0.1 only, every port chosen by the kernel (port 0) and read back: UDP ones
(tests/test_setup.py's scripted autopilot), a TCP server and a TCP client speaking MAVLink, and a
serial radio on a pty pair (pyserial, which mavutil's ``mavserial`` needs, comes with MAVProxy in
the test extras, not with pymavlink; the test is skipped without it). Every wait polls a condition
with a timeout.
"""

from __future__ import annotations

import logging
import os
import select
import socket
import threading
import time
import tomllib
import tty
from importlib import resources

import numpy as np
import pytest

from gcs.vehicles import VehicleLinks
from protocol import mavlink_connections
from protocol.errors import SystemConfigError
from protocol.mavlink_connections import ConnectionSpec, MavutilConnection, parse_connection
from protocol.mavlink_link import StreamCounters, StreamDecoder, UdpEndpoint, mavlink, new_encoder
from protocol.system import load_system, system_from_dict
from tests.test_setup import FakeVehicle

AP = mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA
LEVEL = np.eye(3)
TIMEOUT_S = 5.0


# --- the system description -----------------------------------------------------------


@pytest.mark.parametrize("text, expected", [
    ("udpin:0.0.0.0:14550", ConnectionSpec("udpin", host="0.0.0.0", port=14550)),
    ("udp:127.0.0.1:14551", ConnectionSpec("udpin", host="127.0.0.1", port=14551)),  # mavutil: udp: is input
    ("udpin:127.0.0.1:0", ConnectionSpec("udpin", host="127.0.0.1", port=0)),        # any free port
    ("udpout:192.168.1.10:14550", ConnectionSpec("udpout", host="192.168.1.10", port=14550)),
    ("tcp:127.0.0.1:5760", ConnectionSpec("tcp", host="127.0.0.1", port=5760)),
    ("TCP:localhost:5760", ConnectionSpec("tcp", host="localhost", port=5760)),
    ("tcpin:0.0.0.0:5760", ConnectionSpec("tcpin", host="0.0.0.0", port=5760)),
    ("serial:/dev/ttyUSB0:57600", ConnectionSpec("serial", device="/dev/ttyUSB0", baud=57600)),
    ("/dev/ttyUSB0,57600", ConnectionSpec("serial", device="/dev/ttyUSB0", baud=57600)),
    ("/dev/ttyACM0", ConnectionSpec("serial", device="/dev/ttyACM0", baud=115200)),  # mavutil's default rate
    ("serial:/dev/serial/by-path/pci-0000:00:14.0-usb-0:2:1.0-port0",
     ConnectionSpec("serial", device="/dev/serial/by-path/pci-0000:00:14.0-usb-0:2:1.0-port0", baud=115200)),
    ("COM4,57600", ConnectionSpec("serial", device="COM4", baud=57600)),
])
def test_connection_strings_in_pymavlink_syntax(text, expected):
    spec = parse_connection(text)
    assert spec == expected
    assert parse_connection(str(spec)) == spec  # the canonical form reads back


@pytest.mark.parametrize("value, problem", [
    ("udpbcast:192.168.1.255:14550", "udpbcast: is not supported"),
    ("ftp:host:21", "unknown scheme 'ftp:'"),
    ("somewhere", "unknown scheme 'somewhere'"),
    ("127.0.0.1:14550", "gives no direction: write 'udpin:127.0.0.1:14550'"),
    ("udpin:0.0.0.0:99999", "port '99999' is not a number in 0..65535"),
    ("tcp:127.0.0.1:http", "port 'http' is not a number"),
    ("tcp:127.0.0.1", "expected tcp:HOST:PORT"),
    ("udpin::14550", "no host"),
    ("udpout:127.0.0.1:0", "port 0 (any free port) only makes sense"),
    ("tcp:0.0.0.0:5760", "0.0.0.0 is a listening address"),
    ("udpin:::1:14550", "IPv6 addresses are not supported"),
    ("udpin:bad_host!:14550", "is not an IPv4 address or host name"),
    ("serial:/dev/ttyUSB0:0", "baud rate 0 is not a positive rate"),
    ("serial:", "no serial device"),
    ("", "empty"),
    (14550, "expected a string"),
])
def test_a_bad_connection_is_refused_at_load_time_naming_the_vehicle_and_the_key(value, problem):
    doc = _lee2014()
    doc["vehicle"][1]["connection"] = value
    with pytest.raises(SystemConfigError) as info:
        system_from_dict(doc, "test.toml")
    assert info.value.field == "vehicle[1] (id 2).connection"
    assert problem in str(info.value), str(info.value)
    assert "test.toml" in str(info.value)


@pytest.mark.parametrize("first, second, problem", [
    ("serial:/dev/ttyUSB0:57600", "/dev/ttyUSB0,115200", "one serial device at two baud rates"),
    ("udpin:0.0.0.0:14551", "udpin:127.0.0.1:14551", "both bind udpin port 14551"),
])
def test_connections_that_cannot_both_be_opened_are_refused(first, second, problem):
    doc = _lee2014()
    doc["vehicle"][0]["connection"] = first
    doc["vehicle"][2]["connection"] = second
    with pytest.raises(SystemConfigError, match=r"vehicle\[2\] \(id 3\)\.connection.*vehicle\[0\] \(id 1\)") as info:
        system_from_dict(doc)
    assert problem in str(info.value)


def test_connections_default_to_the_bind_socket_and_follow_the_vehicles():
    for name in ("lee2014", "lee2014_ardupilot", "lee2014_px4"):
        assert load_system(name).connections == (None, None, None)
    doc = _lee2014()
    doc["vehicle_defaults"]["connection"] = "udpin:0.0.0.0:14560"  # one socket for all
    doc["vehicle"][2]["connection"] = "serial:/dev/ttyUSB0:57600"  # but vehicle 3 on its own radio
    doc["vehicle"].append({"id": 4, "attach_m": [0.0, 0.4, -0.1]})
    system = system_from_dict(doc)
    shared, radio = ConnectionSpec("udpin", host="0.0.0.0", port=14560), ConnectionSpec("serial", device="/dev/ttyUSB0", baud=57600)
    assert system.connections == (shared, shared, radio, shared)
    assert system.with_autopilots("px4").connections == system.connections
    assert system.without_vehicles([1]).connections == (shared, radio, shared)


def _lee2014() -> dict:
    return tomllib.loads((resources.files("protocol.systems") / "lee2014.toml").read_text())


# --- fake vehicles -----------------------------------------------------------------------


def poll(links: VehicleLinks, condition, what: str, timeout_s: float = TIMEOUT_S) -> None:
    """Serve the links until ``condition()`` holds; fail naming ``what`` after ``timeout_s``."""
    deadline = time.monotonic() + timeout_s
    while not condition():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout_s} s waiting for {what}; connections "
                                 f"{links.connection_status()}")
        links.service()
        links.wait(0.005)


class UdpVehicle(FakeVehicle):
    """tests/test_setup.py's scripted autopilot, recording the target of every setpoint it is sent.

    ``gcs_address`` None: it only answers whoever talks to it (an autopilot listening, reached by udpout).
    """

    def __init__(self, system_id, gcs_address=None, bind=("127.0.0.1", 0)):
        super().__init__(system_id, AP, gcs_address)
        if bind != ("127.0.0.1", 0):
            self.endpoint.close()
            self.endpoint = UdpEndpoint(bind, system_id, 1)
        self.targets: list[int] = []
        self.heard_from: set = set()

    def run(self):
        next_hb = 0.0
        while not self.stop_event.is_set():
            if self.gcs is not None and time.monotonic() >= next_hb:
                next_hb = time.monotonic() + 0.05
                self.endpoint.send(mavlink.MAVLink_heartbeat_message(mavlink.MAV_TYPE_QUADROTOR, self.autopilot, 0,
                                                                     self.mode, 4, 3), self.gcs)
            for rx in self.endpoint.receive():
                self.heard_from.add(rx.address)
                if self.gcs is None:
                    self.gcs = rx.address
                self._handle(rx.message)
            select.select([self.endpoint], [], [], 0.002)

    def _handle(self, msg):
        if msg.get_type() == "SET_ATTITUDE_TARGET":
            self.targets.append(msg.target_system)
        super()._handle(msg)


class StreamVehicle(threading.Thread):
    """An autopilot on a byte stream (a TCP socket, a pty): HEARTBEAT at 20 Hz, ATTITUDE_QUATERNION
    with each, COMMAND_ACK to every COMMAND_LONG, and ``garbage`` bytes, if set, before each HEARTBEAT.

    ``peer`` gives ``recv() -> bytes | None`` (None: nothing to talk to), ``send(bytes)`` and ``fileno()``.
    """

    def __init__(self, system_id: int, peer):
        super().__init__(daemon=True)
        self.system_id, self.peer = system_id, peer
        self.encoder = new_encoder(system_id, 1)
        self.parser = mavlink.MAVLink(None)
        self.parser.robust_parsing = True
        self.garbage = b""
        self.targets: list[int] = []
        self.commands: list[int] = []
        self.gcs_heartbeats = 0
        self.heartbeats_sent = 0
        self.stop_event = threading.Event()

    def run(self):
        next_hb = 0.0
        while not self.stop_event.is_set():
            try:
                if time.monotonic() >= next_hb and self.peer.connected():
                    next_hb = time.monotonic() + 0.05
                    hb = mavlink.MAVLink_heartbeat_message(mavlink.MAV_TYPE_QUADROTOR, AP, 0, 0, 4, 3)
                    att = mavlink.MAVLink_attitude_quaternion_message(self.heartbeats_sent + 1, 1, 0, 0, 0, 0, 0, 0)
                    self.peer.send(self.garbage + hb.pack(self.encoder) + att.pack(self.encoder))
                    self.heartbeats_sent += 1
                data = self.peer.recv()
                for msg in (self.parser.parse_buffer(data) or []) if data else []:
                    self._handle(msg)
                fd = self.peer.fileno()
                if fd is None:
                    raise OSError("nothing to talk to")
                select.select([fd], [], [], 0.002)
            except (OSError, ValueError, AttributeError):  # the test hung up under us (closed, reconnecting)
                self.stop_event.wait(0.002)

    def _handle(self, msg):
        kind = msg.get_type()
        if kind == "HEARTBEAT":
            self.gcs_heartbeats += 1
        elif kind == "SET_ATTITUDE_TARGET":
            self.targets.append(msg.target_system)
        elif kind == "COMMAND_LONG":
            self.commands.append(msg.command)
            self.peer.send(mavlink.MAVLink_command_ack_message(msg.command, mavlink.MAV_RESULT_ACCEPTED
                                                               ).pack(self.encoder))

    def stop(self):
        self.stop_event.set()
        self.join(2)
        self.peer.close()


class TcpServerPeer:
    """A vehicle's TCP server (ArduPilot SITL's serial0): one client at a time; ``drop()`` hangs up."""

    def __init__(self, listening: bool = True):
        self.server = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        self.server.bind(("127.0.0.1", 0))
        self.port = self.server.getsockname()[1]
        self.client = None
        self.accepted = 0
        self.lock = threading.Lock()
        if listening:
            self.listen()

    def listen(self):
        self.server.listen(1)
        self.server.setblocking(False)

    def connected(self) -> bool:
        self._accept()
        return self.client is not None

    def _accept(self):
        if self.client is None:
            try:
                self.client, _ = self.server.accept()
            except OSError:
                return
            self.client.setblocking(False)
            self.accepted += 1

    def recv(self):
        with self.lock:
            self._accept()
            if self.client is None:
                return None
            try:
                data = self.client.recv(65536)
            except BlockingIOError:
                return b""
            if not data:
                self.client.close()
                self.client = None
            return data

    def send(self, data: bytes):
        with self.lock:
            if self.client is not None:
                try:
                    self.client.sendall(data)
                except OSError:
                    self.client.close()
                    self.client = None

    def drop(self):
        with self.lock:
            if self.client is not None:
                self.client.close()
                self.client = None

    def fileno(self):
        client = self.client
        return client.fileno() if client is not None else self.server.fileno()

    def close(self):
        self.drop()
        self.server.close()


class TcpClientPeer:
    """A vehicle that connects to the ground station (its tcpin)."""

    def __init__(self, address):
        self.address = address
        self.sock = None
        self.connect()

    def connect(self):
        self.sock = socket.create_connection(self.address, timeout=TIMEOUT_S)
        self.sock.setblocking(False)

    def connected(self) -> bool:
        return self.sock is not None

    def recv(self):
        if self.sock is None:
            return None
        try:
            return self.sock.recv(65536) or None
        except BlockingIOError:
            return b""

    def send(self, data):
        if self.sock is not None:
            self.sock.sendall(data)

    def fileno(self):
        return self.sock.fileno() if self.sock is not None else None

    def close(self):
        if self.sock is not None:
            self.sock.close()
            self.sock = None


class PtyPeer:
    """The radio's end of a pty pair: what the ground station opens as a serial device is the other end."""

    def __init__(self):
        self.master, self.slave = os.openpty()
        tty.setraw(self.slave)  # no echo or line editing before pyserial sets the port up itself
        os.set_blocking(self.master, False)
        self.device = os.ttyname(self.slave)
        self.open = True

    def connected(self) -> bool:
        return self.open

    def recv(self):
        if not self.open:
            return None
        try:
            return os.read(self.master, 65536)
        except BlockingIOError:
            return b""

    def send(self, data):
        if self.open:
            view = memoryview(data)
            while view:
                try:
                    view = view[os.write(self.master, view):]
                except BlockingIOError:
                    select.select([], [self.master], [], 0.1)

    def fileno(self):
        return self.master if self.open else None

    def close(self):
        if self.open:
            self.open = False
            os.close(self.master)
            os.close(self.slave)


@pytest.fixture
def started():
    """Start fake vehicles (and close links) that are stopped at the end: started(thing, ...)."""
    things = []

    def start(*items):
        for item in items:
            if isinstance(item, threading.Thread):
                item.start()
            things.append(item)
        return items if len(items) > 1 else items[0]

    yield start
    for item in reversed(things):
        (item.stop if hasattr(item, "stop") else item.close)()


def ask(links, vid) -> bool:
    """A command the fakes acknowledge (SET_MESSAGE_INTERVAL), through the vehicle's connection."""
    return links.command(vid, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 31, 20000.0, retries=3) == mavlink.MAV_RESULT_ACCEPTED


def heard(links, *ids):
    return lambda: not links.missing_heartbeats() if not ids else all(
        links.vehicles[v].address is not None for v in ids)


def stream_setpoints(links, ids, fakes, count: int = 5):
    """Setpoints for ``ids`` until every fake in ``fakes`` has ``count`` of them."""
    def enough():
        links.send_attitude_targets(ids, 0, np.tile(LEVEL, (len(ids), 1, 1)), np.zeros((len(ids), 3)),
                                    np.full(len(ids), 0.5))
        return all(len(f.targets) >= count for f in fakes)
    poll(links, enough, f"setpoints at {[f.system_id for f in fakes]}")


# --- UDP: one socket for many, one socket each, udpout -------------------------------------


def test_two_vehicles_share_one_udpin_socket_and_one_has_its_own(started):
    links = started(VehicleLinks([1, 2, 3], ("127.0.0.1", 0),
                                 connections={1: "udpin:127.0.0.1:0", 2: "udpin:127.0.0.1:0", 3: "udpin:127.0.0.2:0"}))
    shared, own = links.connection_of(1), links.connection_of(3)
    assert links.connection_of(2) is shared and own is not shared and len(links.connections) == 2  # no --bind socket
    assert shared.vehicle_ids == [1, 2] and own.vehicle_ids == [3]
    v1, v2 = (UdpVehicle(v, shared.transport.address) for v in (1, 2))
    v3 = UdpVehicle(3, own.transport.address, bind=("127.0.0.2", 0))
    started(v1, v2, v3)
    poll(links, heard(links), "three heartbeats")
    assert len({links.vehicles[v].address for v in (1, 2, 3)}) == 3
    for vid in (1, 2, 3):
        assert ask(links, vid)
    stream_setpoints(links, [1, 2, 3], [v1, v2, v3])
    assert set(v1.targets) == {1} and set(v2.targets) == {2} and set(v3.targets) == {3}
    # Our heartbeats and commands came to each from its own socket.
    assert v1.heard_from == v2.heard_from == {shared.transport.address} and v3.heard_from == {own.transport.address}


def test_select_on_the_links_wakes_for_input_on_any_connection(started):
    links = started(VehicleLinks([1, 2], ("127.0.0.1", 0), connections={2: "udpin:127.0.0.1:0"}))
    assert links.fileno() not in (c.transport.fileno() for c in links.connections)  # one descriptor for both
    probe = started(UdpEndpoint(("127.0.0.1", 0), 2, 1))
    probe.send(mavlink.MAVLink_heartbeat_message(2, AP, 0, 0, 4, 3), links.connection_of(2).transport.address)
    assert select.select([links], [], [], TIMEOUT_S)[0] == [links]
    assert links.wait(TIMEOUT_S)
    assert links.service() == 1 and links.vehicles[2].address == probe.address


def test_without_connections_one_bind_socket_serves_all_as_before(started):
    links = started(VehicleLinks([1, 2, 3], ("127.0.0.1", 0)))
    assert len(links.connections) == 1 and isinstance(links.endpoint, UdpEndpoint)
    assert links.fileno() == links.endpoint.fileno() and links.connection_of(3).name.startswith("--bind udpin:")
    fakes = started(*(UdpVehicle(v, links.endpoint.address) for v in (1, 2, 3)))
    poll(links, heard(links), "three heartbeats")
    stream_setpoints(links, [1, 2, 3], fakes)
    assert [set(f.targets) for f in fakes] == [{1}, {2}, {3}]


def test_a_udpin_string_equal_to_bind_is_the_bind_socket(started):
    probe = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    probe.bind(("127.0.0.1", 0))
    port = probe.getsockname()[1]
    probe.close()  # a free port now (only the port number is given to VehicleLinks, as to --bind)
    links = started(VehicleLinks([1, 2], ("127.0.0.1", port), connections={2: f"udpin:127.0.0.1:{port}"}))
    assert len(links.connections) == 1 and links.connection_of(1) is links.connection_of(2)


def test_a_udpout_vehicle_is_sent_to_first_and_answers(started):
    vehicle = started(UdpVehicle(1))  # knows no ground station: answers whoever talks to it
    links = started(VehicleLinks([1], ("127.0.0.1", 0), connections={1: f"udpout:127.0.0.1:{vehicle.endpoint.address[1]}"}))
    transport = links.connection_of(1).transport
    assert isinstance(transport, MavutilConnection) and len(links.connections) == 1
    poll(links, heard(links), "the vehicle's heartbeat, after ours")
    assert links.vehicles[1].address == vehicle.endpoint.address
    assert ask(links, 1)
    stream_setpoints(links, [1], [vehicle])
    assert set(vehicle.targets) == {1}


# --- TCP ---------------------------------------------------------------------------------


def test_a_tcp_vehicle_beside_udp_ones_gets_only_its_own_setpoints(started):
    server = TcpServerPeer()
    tcp_vehicle = started(StreamVehicle(2, server))
    links = started(VehicleLinks([1, 2, 3], ("127.0.0.1", 0), connections={2: f"tcp:127.0.0.1:{server.port}"}))
    udp_vehicles = started(*(UdpVehicle(v, links.endpoint.address) for v in (1, 3)))
    poll(links, heard(links), "three heartbeats")
    assert links.connection_status()[f"tcp:127.0.0.1:{server.port}"].startswith("connected to 127.0.0.1:")
    assert ask(links, 2)
    assert tcp_vehicle.commands == [mavlink.MAV_CMD_SET_MESSAGE_INTERVAL]
    stream_setpoints(links, [2], [tcp_vehicle])  # vehicle 2's only
    poll(links, lambda: tcp_vehicle.gcs_heartbeats > 0, "our heartbeat over TCP")
    assert set(tcp_vehicle.targets) == {2} and all(not u.targets for u in udp_vehicles)
    stream_setpoints(links, [1, 2, 3], [tcp_vehicle, *udp_vehicles])
    assert set(tcp_vehicle.targets) == {2} and [set(u.targets) for u in udp_vehicles] == [{1}, {3}]
    assert links.vehicles[2].attitude is not None  # telemetry over the stream


def test_garbage_on_tcp_is_counted_and_dropped():
    hb = mavlink.MAVLink_heartbeat_message(2, AP, 0, 0, 4, 3)
    att = mavlink.MAVLink_attitude_quaternion_message(7, 1, 0, 0, 0, 0, 0, 0)
    enc = new_encoder(1, 1)
    good1, good2 = hb.pack(enc), att.pack(enc)
    corrupt = bytearray(hb.pack(enc))
    corrupt[-1] ^= 0xFF  # a bad CRC
    header_only = b"\xfd\x40\x00\x00\x07\x01\x01"  # a frame start claiming 64 bytes that never come whole
    stream = b"noise\x00" + good1 + bytes(corrupt) + header_only + b"\xfe" + good2 + b"\xff" * 300
    counters = StreamCounters()
    decoder = StreamDecoder(counters)
    got = []
    for k in range(0, len(stream), 7):  # frames split across reads anywhere
        got += decoder.feed(stream[k:k + 7], ("peer", 1), 0)
    assert [rx.message.get_type() for rx in got] == ["HEARTBEAT", "ATTITUDE_QUATERNION"]
    assert got[1].message.time_boot_ms == 7 and got[0].raw == good1
    assert counters.messages == 2 and counters.bad_datagrams == 3  # the noise; corrupt + header + b"\xfe"; the tail
    assert counters.bad_bytes == len(stream) - len(good1) - len(good2)


def test_garbage_from_a_tcp_vehicle_is_counted_and_its_packets_still_come(started):
    server = TcpServerPeer()
    vehicle = StreamVehicle(1, server)
    vehicle.garbage = b"\x00garbage\xfd\x09\x00\x00\x00junk" + bytes(range(256))
    started(vehicle)
    links = started(VehicleLinks([1], ("127.0.0.1", 0), connections={1: f"tcp:127.0.0.1:{server.port}"}))
    transport = links.connection_of(1).transport
    poll(links, heard(links), "the heartbeat behind the garbage")
    poll(links, lambda: transport.counters.messages >= 20, "20 messages through the garbage")
    assert transport.counters.bad_datagrams >= 5 and transport.counters.bad_bytes > 0
    assert links.bad_datagrams == transport.counters.bad_datagrams
    assert ask(links, 1)
    assert links.vehicles[1].attitude_boot_ms > 0


def test_a_tcp_peer_that_goes_away_is_reported_and_reconnected(started, caplog, monkeypatch):
    monkeypatch.setattr(mavlink_connections, "RECONNECT_PERIOD_S", 0.05)
    server = TcpServerPeer(listening=False)  # bound, not listening: connections are refused
    vehicle = StreamVehicle(1, server)
    name = f"tcp:127.0.0.1:{server.port}"
    links = started(VehicleLinks([1], ("127.0.0.1", 0), connections={1: name}))
    transport = links.connection_of(1).transport
    with caplog.at_level(logging.WARNING, logger="mavlink"):
        poll(links, lambda: links.connection_status()[name].startswith("not connected"), "a refused connection")
        assert "cannot connect" in caplog.text and "refused" in caplog.text.lower()
        server.listen()  # the vehicle is up now
        started(vehicle)
        poll(links, heard(links), "the heartbeat once the vehicle is up")
        server.drop()  # the vehicle hangs up (a restart)
        poll(links, lambda: transport.counters.disconnects >= 1, "the hang-up noticed")
        assert "connection lost (closed by the peer)" in caplog.text
        lost_at = time.monotonic_ns()
        poll(links, lambda: links.vehicles[1].last_heartbeat_ns > lost_at, "a heartbeat after reconnecting")
    assert transport.counters.connects == 2 and server.accepted == 2
    assert ask(links, 1)


def test_a_tcpin_vehicle_connects_to_us_and_again_after_hanging_up(started):
    links = started(VehicleLinks([1], ("127.0.0.1", 0), connections={1: "tcpin:127.0.0.1:0"}))
    transport = links.connection_of(1).transport
    host, port = transport.address
    assert port != 0 and transport.status.startswith("waiting")
    peer = TcpClientPeer((host, port))
    vehicle = started(StreamVehicle(1, peer))
    poll(links, heard(links), "the heartbeat of the vehicle that connected")
    assert ask(links, 1)
    peer.close()
    poll(links, lambda: transport.counters.disconnects == 1, "the hang-up noticed")
    peer.connect()
    reconnected = time.monotonic_ns()
    poll(links, lambda: links.vehicles[1].last_heartbeat_ns > reconnected, "a heartbeat over the new connection")
    stream_setpoints(links, [1], [vehicle])


# --- serial ------------------------------------------------------------------------------


def test_a_serial_vehicle_over_a_pty_and_its_radio_unplugged(started, caplog):
    pytest.importorskip("serial", reason="mavutil's mavserial needs pyserial")
    radio = PtyPeer()
    vehicle = started(StreamVehicle(3, radio))
    name = f"serial:{radio.device}:57600"
    links = started(VehicleLinks([1, 3], ("127.0.0.1", 0), connections={3: name}))
    transport = links.connection_of(3).transport
    poll(links, heard(links, 3), "the heartbeat over the serial link")
    assert links.vehicles[3].address == (radio.device, 57600)
    assert ask(links, 3)
    stream_setpoints(links, [3], [vehicle])
    assert set(vehicle.targets) == {3}
    with caplog.at_level(logging.WARNING, logger="mavlink"):
        vehicle.stop()  # the radio unplugged: its device goes away
        poll(links, lambda: transport.counters.disconnects == 1, "the device gone noticed")
        poll(links, lambda: links.connection_status()[name].startswith("not connected"), "a failed reopen")
    assert f"{name}: connection lost" in caplog.text


# --- who may speak for a vehicle ------------------------------------------------------------


def test_a_second_connection_claiming_a_vehicles_id_is_counted_and_flagged(started, caplog):
    server = TcpServerPeer()
    real = started(StreamVehicle(1, server))
    links = started(VehicleLinks([1, 2], ("127.0.0.1", 0), connections={1: f"tcp:127.0.0.1:{server.port}"}))
    started(UdpVehicle(2, links.endpoint.address))
    poll(links, heard(links), "both heartbeats")
    tcp_peer = links.vehicles[1].address
    impostor = started(UdpEndpoint(("127.0.0.1", 0), 1, 1))  # says it is vehicle 1, on the --bind socket
    tilted = mavlink.MAVLink_attitude_quaternion_message(10**6, 0.0, 1.0, 0.0, 0.0, 0, 0, 0)
    with caplog.at_level(logging.WARNING, logger="gcs"):
        for _ in range(3):
            impostor.send(mavlink.MAVLink_heartbeat_message(2, AP, 0, 0, 4, 3), links.endpoint.address)
            impostor.send(tilted, links.endpoint.address)
        poll(links, lambda: links.vehicles[1].foreign_packets == 6, "the impostor's packets counted")
    assert links.foreign_sources == {(1, f"--bind udpin:127.0.0.1:{links.endpoint.address[1]} from "
                                        f"127.0.0.1:{impostor.address[1]}"): 6}
    assert caplog.text.count("packets with its system id on --bind") == 1  # flagged once, counted always
    assert links.vehicles[1].address == tcp_peer and links.vehicles[1].attitude_boot_ms < 10**6
    assert ask(links, 1)
    assert real.commands == [mavlink.MAV_CMD_SET_MESSAGE_INTERVAL]


def test_a_second_address_claiming_an_id_on_a_shared_socket_is_counted_and_gets_no_replies(started):
    links = started(VehicleLinks([1, 2], ("127.0.0.1", 0)))
    first = started(UdpVehicle(2, links.endpoint.address))
    poll(links, heard(links, 2), "vehicle 2")
    second = started(UdpVehicle(2, links.endpoint.address))  # another vehicle set to id 2, on the same socket
    poll(links, lambda: links.vehicles[2].foreign_packets >= 3, "the second source counted")
    assert links.vehicles[2].address == first.endpoint.address and links.vehicles[2].address_changes == 0
    assert ask(links, 2)
    assert "setpoint" not in second.log
    stream_setpoints(links, [2], [first])
    assert not second.targets
    # The first falls silent (a restart on a new port): after SOURCE_TAKEOVER_S the second is the vehicle.
    first.stop()
    poll(links, lambda: links.vehicles[2].address == second.endpoint.address, "replies moving to the new address")
    assert links.vehicles[2].address_changes == 1 and links.vehicles[2].takeover.answered == 1  # its TIMESYNC answer
    stream_setpoints(links, [2], [second])
