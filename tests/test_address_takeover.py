"""A vehicle's address on a UDP socket moves only to an address that answers a TIMESYNC challenge
(gcs/address_takeover.py), and telemetry stamped after its own arrival is dropped (gcs/vehicles.py).

The defect these pin down (tests/test_fuzz.py, 2026-12-23, fresh-clone run 4 at 5791b65): while the
fuzzer sent well-formed MAVLink with the vehicles' system ids, the three real vehicles were not read
for 1.0 s; the ground station moved all three to the fuzzer's socket, took a forged time_boot_ms,
and its flight clock jumped to t = 526607 s."""

from __future__ import annotations

import random
import select
import time

from gcs.address_takeover import CHALLENGE_RESEND_S, CHALLENGES_KEPT, SOURCE_TAKEOVER_S, AddressTakeover
from gcs.vehicles import FUTURE_SAMPLE_LIMIT_MS, VehicleLinks
from protocol.mavlink_link import ReceivedMessage, UdpEndpoint, mavlink, new_encoder, new_parser

from .fuzz import frames

S = 1_000_000_000  # ns
AP = mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA


def _decoded(msg, system_id: int):
    """``msg`` as the ground station receives it from ``system_id``'s autopilot."""
    return new_parser().parse_buffer(msg.pack(new_encoder(system_id, 1)))[0]


def _attitude(boot_ms: int, tilted: bool = False):
    return mavlink.MAVLink_attitude_quaternion_message(boot_ms, 0.0 if tilted else 1.0, 1.0 if tilted else 0.0,
                                                      0.0, 0.0, 0, 0, 0)


def _heartbeat():
    return mavlink.MAVLink_heartbeat_message(mavlink.MAV_TYPE_QUADROTOR, AP, 0, 0, 4, 3)


class _Received:
    """Packets handed to a VehicleLinks as its socket would, at arrival times the test chooses."""

    def __init__(self, links: VehicleLinks):
        self.links = links

    def __call__(self, msg, system_id: int, address, arrival_ns: int) -> None:
        self.links._handle(ReceivedMessage(_decoded(msg, system_id), address, arrival_ns, b""))


def _challenges(endpoint: UdpEndpoint, timeout_s: float = 2.0) -> list[int]:
    """The ts1 of every TIMESYNC request waiting at ``endpoint`` (waits for the first; the test's sends
    all happened before, and loopback delivers within sendto)."""
    select.select([endpoint], [], [], timeout_s)
    return [rx.message.ts1 for rx in endpoint.receive() if rx.message.get_type() == "TIMESYNC" and rx.message.tc1 == 0]


# --- the challenges, as a unit ------------------------------------------------------------------


def test_a_challenge_is_answered_only_by_its_own_random_ts1_from_its_own_address():
    t = AddressTakeover()
    ts1 = t.challenge_due(("127.0.0.1", 5001), 0)
    assert ts1 is not None and ts1 > 0
    assert t.challenge_due(("127.0.0.1", 5001), int(0.4 * S)) is None  # too soon to send again
    assert t.challenge_due(("127.0.0.1", 5001), int(CHALLENGE_RESEND_S * S)) == ts1  # the same one, again
    assert t.sent == 2
    other = t.challenge_due(("127.0.0.1", 5002), 0)
    assert other != ts1  # each address its own
    reply = mavlink.MAVLink_timesync_message(123, ts1)
    assert not t.answers(("127.0.0.1", 5002), reply)  # the right number from the wrong address
    assert not t.answers(("127.0.0.1", 5001), mavlink.MAVLink_timesync_message(123, ts1 + 1))
    assert not t.answers(("127.0.0.1", 5001), mavlink.MAVLink_timesync_message(0, ts1))  # a request, not an answer
    assert not t.answers(("127.0.0.1", 5001), _attitude(1))
    assert t.answers(("127.0.0.1", 5001), reply) and t.answered == 1
    assert not t.pending  # answered: no other challenge stands


def test_the_old_address_heard_again_cancels_every_challenge_and_they_are_bounded():
    t = AddressTakeover()
    ts1 = t.challenge_due(("127.0.0.1", 5001), 0)
    t.old_address_heard()
    assert not t.answers(("127.0.0.1", 5001), mavlink.MAVLink_timesync_message(123, ts1))
    for port in range(6000, 6000 + 3 * CHALLENGES_KEPT):  # a sender posing from many ports
        t.challenge_due(("127.0.0.1", port), 0)
    assert len(t.pending) == CHALLENGES_KEPT and ("127.0.0.1", 6000 + 3 * CHALLENGES_KEPT - 1) in t.pending


# --- the ground station ---------------------------------------------------------------------------


def test_after_a_read_stall_the_first_packet_from_another_address_is_challenged_not_taken():
    """The failure's order of events: vehicle 2 heard at A; nothing read for 1.2 s (our stall); then an
    impostor's forged attitude, then A's own packets that were queued behind it."""
    links = VehicleLinks([1, 2], ("127.0.0.1", 0))
    impostor = UdpEndpoint(("127.0.0.1", 0), 2, 1)
    try:
        receive = _Received(links)
        real = ("127.0.0.1", 40002)
        receive(_heartbeat(), 2, real, 1 * S)
        receive(_attitude(5000), 2, real, 1 * S)
        after_stall = int((1 + SOURCE_TAKEOVER_S + 0.2) * S)
        receive(_attitude(4_294_966_000, tilted=True), 2, impostor.address, after_stall)
        v = links.vehicles[2]
        assert v.address == real and v.attitude_boot_ms == 5000 and v.foreign_packets == 1
        ts1s = _challenges(impostor)
        assert len(ts1s) == 1 and v.takeover.sent == 1
        receive(_attitude(5005), 2, real, after_stall)  # the vehicle's own, read after the impostor's
        assert v.attitude_boot_ms == 5005
        # The right answer, but after the vehicle spoke again (and fell silent again): not taken,
        # challenged afresh.
        later = after_stall + int((SOURCE_TAKEOVER_S + 0.1) * S)
        receive(mavlink.MAVLink_timesync_message(1, ts1s[0]), 2, impostor.address, later)
        assert v.address == real and v.address_changes == 0 and v.foreign_packets == 2
        assert _challenges(impostor) != ts1s
    finally:
        links.close()
        impostor.close()


def test_a_restarted_vehicle_that_answers_is_followed_and_its_new_boot_clock_taken():
    links = VehicleLinks([1, 2], ("127.0.0.1", 0))
    restarted = UdpEndpoint(("127.0.0.1", 0), 2, 1)
    try:
        receive = _Received(links)
        old = ("127.0.0.1", 40002)
        receive(_attitude(600_000), 2, old, 1 * S)
        v = links.vehicles[2]
        v.clock.on_reply(5 * S, int(0.9 * S), 1.0)  # mapped: the restart must forget it
        assert v.clock.synced
        back = int(3.5 * S)
        receive(_heartbeat(), 2, restarted.address, back)  # its first heartbeat after the reboot
        [ts1] = _challenges(restarted)
        receive(mavlink.MAVLink_timesync_message(1_000_000, ts1), 2, restarted.address, back + 1000)
        assert v.address == restarted.address and v.address_changes == 1 and v.takeover.answered == 1
        assert not v.clock.synced  # a new boot clock, mapped afresh by the next TIMESYNC exchanges
        receive(_attitude(250), 2, restarted.address, back + 2000)  # 250 ms since its boot: taken
        assert v.attitude_boot_ms == 250 and v.stale_samples == 0
        assert v.foreign_packets == 1  # its heartbeat, before it answered
        receive(_attitude(400), 2, old, back + 3000)  # the old address is now the foreign one
        assert v.attitude_boot_ms == 250 and v.foreign_packets == 2
    finally:
        links.close()
        restarted.close()


def test_a_fuzzer_repeating_the_vehicles_ids_while_they_are_silent_never_becomes_them():
    """Over real sockets: three vehicles heard, then silent for 2.5 s while a fuzzer sends 3,000 of
    tests/fuzz.py's frames with their system ids, and answers every TIMESYNC it gets with a ts1 of its
    own. No vehicle moves, no forged sample is taken; each vehicle challenged the fuzzer."""
    links = VehicleLinks([1, 2, 3], ("127.0.0.1", 0))
    vehicles = [UdpEndpoint(("127.0.0.1", 0), vid, 1) for vid in (1, 2, 3)]
    fuzzer = UdpEndpoint(("127.0.0.1", 0), 1, 1)
    try:
        for k, endpoint in enumerate(vehicles):
            endpoint.send(_heartbeat(), links.endpoint.address)
            endpoint.send(_attitude(1000 + k), links.endpoint.address)
        deadline = time.monotonic() + 2
        while any(v.attitude_boot_ms < 0 for v in links.vehicles.values()) and time.monotonic() < deadline:
            links.service()
            links.wait(0.01)
        heard = {vid: v.address for vid, v in links.vehicles.items()}
        assert all(a is not None for a in heard.values()) and set(heard.values()) == {e.address for e in vehicles}
        datagrams = frames(random.Random(2026), 3000, system_ids=(1, 2, 3))
        end = time.monotonic() + 2.5
        sent = 0
        while time.monotonic() < end or sent < len(datagrams):  # however slowly this machine runs it
            for data in datagrams[sent:sent + 30]:
                fuzzer.send_raw(data, links.endpoint.address)
            sent = min(sent + 30, len(datagrams))
            for rx in fuzzer.receive():
                if rx.message.get_type() == "TIMESYNC" and rx.message.tc1 == 0:
                    fuzzer.send(mavlink.MAVLink_timesync_message(1, rx.message.ts1 ^ 0x5A5A), links.endpoint.address)
            links.service()
            links.wait(0.02)
        for vid, v in links.vehicles.items():
            assert v.address == heard[vid] and v.address_changes == 0, vid
            assert v.attitude_boot_ms == 1000 + vid - 1, (vid, v.attitude_boot_ms)  # nothing forged taken
            assert v.takeover.sent >= 2 and v.takeover.answered == 0, (vid, v.takeover)
            assert v.foreign_packets > 100, (vid, v.foreign_packets)
    finally:
        links.close()
        for endpoint in (*vehicles, fuzzer):
            endpoint.close()


class _MonotonicReference:
    """A reference clock that is the monotonic clock (real time, one host)."""

    @staticmethod
    def now_s(mono_ns: int | None = None) -> float:
        return (time.monotonic_ns() if mono_ns is None else mono_ns) / 1e9


def test_telemetry_stamped_later_than_it_arrived_is_dropped_and_counted():
    links = VehicleLinks([1], ("127.0.0.1", 0), reference=_MonotonicReference())
    try:
        receive = _Received(links)
        v = links.vehicles[1]
        v.clock.on_reply(10 * S, 10 * S - 1_000_000, 10.001)  # its boot clock is the reference clock
        assert abs(v.clock.offset_s) < 1e-9
        at = 12 * S
        receive(_attitude(12_000), 1, ("127.0.0.1", 40001), at)
        assert v.attitude_boot_ms == 12_000 and v.attitude_time_ms in (12_000, 12_001)
        # 50 days ahead (the fuzz run's), and just past the limit: neither taken, nor blocking what follows
        for boot_ms in (4_294_966_000, 12_001 + FUTURE_SAMPLE_LIMIT_MS + 5):
            receive(_attitude(boot_ms, tilted=True), 1, ("127.0.0.1", 40001), at + 1_000_000)
            receive(mavlink.MAVLink_local_position_ned_message(boot_ms, 1e3, 0, 0, 0, 0, 0), 1,
                    ("127.0.0.1", 40001), at + 1_000_000)
        assert v.future_samples == 4 and v.attitude_boot_ms == 12_000 and v.position is None
        receive(_attitude(12_010), 1, ("127.0.0.1", 40001), at + 10_000_000)  # the vehicle's next: taken
        assert v.attitude_boot_ms == 12_010 and v.attitude[2, 2] == 1.0
    finally:
        links.close()
