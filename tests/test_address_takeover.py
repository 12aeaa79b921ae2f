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
    t = AddressTakeover()
    made = [t.challenge_due(("127.0.0.1", port), int(0.1 * S)) for port in range(6000, 6000 + 3 * CHALLENGES_KEPT)]
    # a sender posing from many ports within a second: CHALLENGES_KEPT challenges, no more datagrams
    assert sum(ts1 is not None for ts1 in made) == CHALLENGES_KEPT and len(t.pending) == CHALLENGES_KEPT
    assert t.challenge_due(("127.0.0.1", 7000), int(1.05 * S)) is None
    assert t.challenge_due(("127.0.0.1", 7000), int(1.2 * S)) is not None  # a second later: one more, the oldest out
    assert len(t.pending) == CHALLENGES_KEPT and ("127.0.0.1", 6000) not in t.pending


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
        again = _challenges(impostor)
        assert len(again) == 1 and again != ts1s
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


def test_a_new_path_to_the_same_autopilot_keeps_its_clock_mapping_and_its_samples_order():
    """A companion's mavlink-router restarted: the autopilot did not, and its answer's clock says so."""
    links = VehicleLinks([1, 2], ("127.0.0.1", 0), reference=_MonotonicReference())
    router = UdpEndpoint(("127.0.0.1", 0), 2, 1)
    try:
        receive = _Received(links)
        v = links.vehicles[2]
        v.clock.on_reply(10 * S, 10 * S - 1_000_000, 10.001)  # its boot clock is the reference clock
        receive(_attitude(11_000), 2, ("127.0.0.1", 40002), 11 * S)
        receive(_heartbeat(), 2, router.address, 13 * S)
        [ts1] = _challenges(router)
        receive(mavlink.MAVLink_timesync_message(13 * S + 2_000_000, ts1), 2, router.address, 13 * S + 1_000_000)
        assert v.address == router.address and v.boot_restarts == 0 and v.clock.synced
        receive(_attitude(10_990), 2, router.address, 13 * S + 2_000_000)  # older than the newest: still stale
        assert v.attitude_boot_ms == 11_000 and v.stale_samples == 1
        receive(_attitude(13_002), 2, router.address, 13 * S + 3_000_000)
        assert v.attitude_boot_ms == 13_002
    finally:
        links.close()
        router.close()


def test_a_reboot_on_the_same_connection_is_followed():
    """A serial radio or TCP link, or the same UDP port: its new boot clock's samples are not "stale"."""
    links = VehicleLinks([1], ("127.0.0.1", 0))
    try:
        receive = _Received(links)
        v = links.vehicles[1]
        receive(_attitude(600_000), 1, ("127.0.0.1", 40001), 1 * S)
        v.clock.on_reply(5 * S, int(0.9 * S), 1.0)
        receive(_attitude(599_990), 1, ("127.0.0.1", 40001), 2 * S)  # a late packet: dropped
        assert v.attitude_boot_ms == 600_000 and v.stale_samples == 1 and v.boot_restarts == 0
        receive(_attitude(3_000), 1, ("127.0.0.1", 40001), 40 * S)  # 3 s after its reboot
        assert v.attitude_boot_ms == 3_000 and v.boot_restarts == 1 and not v.clock.synced
    finally:
        links.close()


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
    """A reference clock that is the monotonic clock (real time, one host); ``held`` as a lockstep
    flight's newest tick would be."""

    def __init__(self, held: bool = False):
        self._held = held

    def held(self) -> bool:
        return self._held

    @staticmethod
    def now_s(mono_ns: int | None = None) -> float:
        return (time.monotonic_ns() if mono_ns is None else mono_ns) / 1e9


def test_telemetry_stamped_later_than_it_arrived_is_dropped_counted_and_the_vehicle_asked_its_time():
    links = VehicleLinks([1], ("127.0.0.1", 0), reference=_MonotonicReference())
    vehicle = UdpEndpoint(("127.0.0.1", 0), 1, 1)
    try:
        receive = _Received(links)
        v = links.vehicles[1]
        v.clock.on_reply(10 * S, 10 * S - 1_000_000, 10.001)  # its boot clock is the reference clock
        assert abs(v.clock.offset_s) < 1e-9
        at = 12 * S
        receive(_attitude(12_000), 1, vehicle.address, at)
        assert v.attitude_boot_ms == 12_000 and v.attitude_time_ms in (12_000, 12_001)
        # 50 days ahead (the fuzz run's), and just past the limit: neither taken, nor blocking what follows
        for boot_ms in (4_294_966_000, 12_001 + FUTURE_SAMPLE_LIMIT_MS + 5):
            receive(_attitude(boot_ms, tilted=True), 1, vehicle.address, at + 1_000_000)
            receive(mavlink.MAVLink_local_position_ned_message(boot_ms, 1e3, 0, 0, 0, 0, 0), 1,
                    vehicle.address, at + 1_000_000)
        assert v.future_samples == 4 and v.attitude_boot_ms == 12_000 and v.position is None
        # Forged, or a mapping gone wrong: the vehicle is asked its time again, once for the four.
        assert len(_challenges(vehicle)) == 1
        receive(_attitude(12_010), 1, vehicle.address, at + 10_000_000)  # the vehicle's next: taken
        assert v.attitude_boot_ms == 12_010 and v.attitude[2, 2] == 1.0
    finally:
        links.close()
        vehicle.close()


def test_in_a_lockstep_flight_a_tick_past_the_newest_payload_sample_is_taken():
    """Through a gap in the payload samples the plant steps on with the vehicles (our setpoints, or its
    lockstep timeout) while the newest payload tick, the reference time then, stands still."""
    links = VehicleLinks([1], ("127.0.0.1", 0), reference=_MonotonicReference(held=True))
    try:
        v = links.vehicles[1]
        v.clock.on_reply(10 * S, 10 * S - 1_000_000, 10.001)
        _Received(links)(_attitude(12_000 + 2 * FUTURE_SAMPLE_LIMIT_MS), 1, ("127.0.0.1", 40001), 12 * S)
        assert v.attitude_boot_ms == 12_000 + 2 * FUTURE_SAMPLE_LIMIT_MS and v.future_samples == 0
    finally:
        links.close()
