"""Clocks: each emulated vehicle has its own, and the ground controller maps each onto the reference clock."""

from __future__ import annotations

import time
from types import SimpleNamespace

import pytest

from gcs.clocks import LEAD_WINDOW, ReferenceClock, VehicleClock
from gcs.inputs import InputHealth, reference_now
from gcs.vehicles import VehicleLinks
from protocol import zenoh_link
from protocol.mavlink_link import ReceivedMessage, mavlink, new_encoder, new_parser
from sitl_plant.clock import BootClock, vehicle_clocks


def test_vehicle_clocks_are_each_their_own():
    clocks = vehicle_clocks(3, seed=0)
    assert len({c.offset_s for c in clocks}) == 3 and len({c.drift for c in clocks}) == 3
    for c in clocks:
        assert 20.0 <= c.offset_s <= 600.0 and abs(c.drift) <= 100e-6
    assert vehicle_clocks(3, seed=0) == clocks  # reproducible
    assert vehicle_clocks(3, seed=1) != clocks


def test_boot_clock_runs_at_its_own_rate_and_maps_back():
    clock = BootClock(offset_s=100.0, drift=50e-6)
    assert clock.boot_s(0.0) == 100.0
    assert clock.boot_s(1000.0) == pytest.approx(1100.05)  # 50 ppm fast: 50 ms in 1000 s
    assert clock.boot_ms(10.0) == 110000  # truncated, as an autopilot's millis() is
    assert clock.sim_time(clock.boot_s(12.345)) == pytest.approx(12.345, abs=1e-12)


def _exchange(clock: VehicleClock, vehicle: BootClock, sent_at: float, up_s: float, down_s: float) -> None:
    """One TIMESYNC round trip: request at reference time ``sent_at``, answered after ``up_s``,
    the answer in ``down_s`` later."""
    tc1_ns = vehicle.boot_us(sent_at + up_s) * 1000
    clock.on_reply(tc1_ns, int(round(sent_at * 1e9)), sent_at + up_s + down_s)


def test_a_symmetric_exchange_gives_the_offset():
    vehicle = BootClock(offset_s=123.456789, drift=0.0)
    clock = VehicleClock()
    assert not clock.synced
    _exchange(clock, vehicle, sent_at=10.0, up_s=0.02, down_s=0.02)
    assert clock.offset_s == pytest.approx(123.456789, abs=2e-6)
    assert clock.round_trip_s == pytest.approx(0.04)
    # A sample taken at reference time 10.5 s is stamped in whole ms on the vehicle's clock.
    assert clock.reference_ms(vehicle.boot_ms(10.5)) == 10500
    assert vehicle.sim_time(clock.boot_ms(10500) / 1e3) == pytest.approx(10.5, abs=1e-3)


def test_the_shortest_round_trip_is_believed():
    vehicle = BootClock(offset_s=50.0, drift=0.0)
    clock = VehicleClock()
    _exchange(clock, vehicle, 1.0, up_s=0.001, down_s=0.001)   # fast, symmetric: right
    _exchange(clock, vehicle, 1.2, up_s=0.001, down_s=0.300)   # reply queued 0.3 s: half of it wrong
    _exchange(clock, vehicle, 1.4, up_s=0.200, down_s=0.001)
    assert clock.offset_s == pytest.approx(50.0, abs=2e-6)
    assert clock.round_trip_s == pytest.approx(0.002)


def test_replies_not_to_our_requests_are_ignored():
    clock = VehicleClock()
    clock.on_reply(10**12, int(20e9), 10.0)  # "sent" after it came back
    clock.on_reply(10**12, int(1e9), 10.0)   # a 9 s round trip: from before a restart
    assert not clock.synced


def _payload(sim_time: float, phase: int, seq: int = 1):
    header = zenoh_link.Header(seq=seq, sim_time=sim_time, flight_time=0.0, phase=phase)
    return SimpleNamespace(header=header)


def test_the_reference_clock_runs_in_real_time_and_holds_in_a_lockstep_flight():
    inputs = SimpleNamespace(poll=lambda: False, payload=None, payload_arrival_ns=0)
    real_time, lockstep = ReferenceClock(inputs, lockstep=False), ReferenceClock(inputs, lockstep=True)
    assert real_time.now_s() is None
    inputs.payload, inputs.payload_arrival_ns = _payload(7.0, zenoh_link.PHASE_FLYING), 1_000_000_000
    assert real_time.now_s(1_250_000_000) == pytest.approx(7.25)
    assert lockstep.now_s(1_250_000_000) == 7.0  # the plant waits for us
    inputs.payload = _payload(7.0, zenoh_link.PHASE_HELD, seq=2)  # on the stand a lockstep plant runs in real time
    assert lockstep.now_s(1_250_000_000) == pytest.approx(7.25)


def test_the_reference_clock_believes_the_sample_that_came_soonest():
    inputs = SimpleNamespace(poll=lambda: False, payload=None, payload_arrival_ns=0)
    clock = ReferenceClock(inputs, lockstep=False)
    # Samples 5 ms apart, each looked at 0.2 ms after it was sent, but one only after 3 ms.
    for seq, late_s in enumerate([0.0002, 0.0002, 0.003, 0.0002]):
        inputs.payload = _payload(10.0 + 0.005 * seq, zenoh_link.PHASE_FLYING, seq=seq)
        inputs.payload_arrival_ns = int((100.0 + 0.005 * seq + late_s) * 1e9)
        clock.observe()
    # The newest sample (time 10.015) was looked at late: now, at its arrival, is 10.0152, not 10.015.
    assert clock.now_s(int((100.015 + 0.003) * 1e9)) == pytest.approx(10.0178, abs=1e-9)


def test_a_stamped_sample_says_how_old_it_is_however_late_it_arrived():
    inputs = SimpleNamespace(poll=lambda: False, payload=None, payload_arrival_ns=0, payload_stamp_s=None)
    clock = ReferenceClock(inputs, lockstep=False)
    inputs.payload = _payload(10.0, zenoh_link.PHASE_FLYING)
    inputs.payload_arrival_ns = time.monotonic_ns()  # decoded just now, but measured 30 ms ago
    inputs.payload_stamp_s = time.time() - 0.030
    assert clock.now_s() == pytest.approx(10.030, abs=2e-3)


class _PlantAhead:
    """Inputs whose plant has moved on since the newest sample decoded: poll() decodes its newest."""

    def __init__(self, phase: int):
        self.payload, self.payload_stamp_s = _payload(1.435, phase, seq=1), time.time() - 40.0
        self.payload_arrival_ns = time.monotonic_ns() - 40_000_000_000  # decoded before a 40 s set-up
        self.polls = 0

    def poll(self) -> bool:
        self.polls += 1
        self.payload, self.payload_stamp_s = _payload(53.0, self.payload.header.phase, seq=2), time.time()
        self.payload_arrival_ns = time.monotonic_ns()
        return True


def test_the_reference_clock_looks_for_a_new_sample_when_its_newest_is_old():
    """Through the set-up nothing polled the inputs, and the time was extrapolated at the wall clock's
    rate from the sample seen before it: a lockstep plant stepping three ArduCopters on the stand ran
    at 1.3x real time, and 40 s later every vehicle's samples mapped up to 9 s after their arrival
    (measured 2026-12-24, tests/test_firmware_in_the_loop.py's gcs fly)."""
    held = _PlantAhead(zenoh_link.PHASE_HELD)
    assert ReferenceClock(held, lockstep=True).now_s() == pytest.approx(53.0, abs=0.01) and held.polls == 1
    # A lockstep flight's time is its newest sample's, which the flight loop keeps polling: no poll here.
    flying = _PlantAhead(zenoh_link.PHASE_FLYING)
    assert ReferenceClock(flying, lockstep=True).now_s() == 1.435 and flying.polls == 0
    fresh = _PlantAhead(zenoh_link.PHASE_FLYING)
    fresh.payload_arrival_ns = time.monotonic_ns() + 10 * 10**9  # decoded "later" than now: young, taken as it is
    assert ReferenceClock(fresh, lockstep=False).now_s() == pytest.approx(41.435, abs=0.5) and fresh.polls == 0


def test_a_vehicle_mapped_ahead_of_a_held_lockstep_tick_does_not_age_the_payload():
    """Real ArduCopter's clock maps about 4 ms ahead over UDP (gcs.inputs.reference_now): in a lockstep
    tick the plant holds, that must not make the tick's own payload sample look old (a gap)."""
    names = ["vehicle 1", "vehicle 2"]
    times = {"payload": 10.0, "links": 10.0, "vehicle 1": 10.005, "vehicle 2": 10.004}
    now = reference_now(times, names, 0.002, held=True)
    ages = InputHealth(0.1, list(times)).update(times, 0.0, now=now)
    assert now == 10.0 and ages["payload"] == 0.0 and ages["links"] == 0.0
    assert ages["vehicle 1"] == pytest.approx(-0.005)  # ahead: no lag to bring it up over
    # Not held (real time, or a cycle without a new payload sample): the same times say the payload
    # sample is 3 ms behind the vehicles, past half a 5 ms period.
    assert reference_now(times, names, 0.002, held=False) == pytest.approx(10.003)
    # Within the mapping's tolerance a vehicle does not count, held or not.
    near = {**times, "vehicle 1": 10.002, "vehicle 2": 10.001}
    assert reference_now(near, names, 0.002, held=False) == 10.0
    # A payload sample newer than every vehicle's is now, held or not.
    late = {**times, "payload": 10.01, "links": 10.01}
    assert reference_now(late, names, 0.002, held=False) == reference_now(late, names, 0.002, held=True) == 10.01


def test_a_mapping_that_runs_ahead_of_held_ticks_is_corrected_and_a_lagging_one_is_not():
    """gcs.clocks.VehicleClock.observe_held_tick: in lockstep no sample can be newer than the tick the
    plant holds, so a vehicle that maps past it (ArduCopter over UDP: 1-9 ms) has a mapping that leads."""
    clock = VehicleClock()
    clock.on_reply(tc1_ns=int(41.094292e9), ts1_ns=int(40.0e9), reply_reference_s=40.0)  # offset 1.094292 s, as measured
    boot = lambda tick_ms, lead: int(tick_ms + 1e3 * clock.offset_s) + lead  # noqa: E731  a sample of that tick
    for k, excess in enumerate([4, 4, 6, 3, 4, -1, 4, 4, 5]):  # the firmware's send phase jitters
        tick = 41_000 + 5 * k
        clock.observe_held_tick(clock.reference_ms(boot(tick, excess)) - tick)
    assert clock.lead_ms == 4
    assert clock.reference_ms(boot(42_000, 4)) == 42_000  # this tick's sample maps onto it again
    assert clock.boot_ms(42_000) == boot(42_000, 4)  # and the setpoints' stamps are the inverse
    # A mapping that jumps a millisecond later is followed within half the window.
    for k in range(LEAD_WINDOW // 2 + 1):
        tick = 43_000 + 5 * k
        clock.observe_held_tick(clock.reference_ms(boot(tick, 5)) - tick)
    assert clock.lead_ms == 5
    # A vehicle whose samples lag (a slow or delayed link: 20 ms behind) is not made to look fresh.
    lagging = VehicleClock()
    lagging.on_reply(tc1_ns=int(41.094292e9), ts1_ns=int(40.0e9), reply_reference_s=40.0)
    for k in range(LEAD_WINDOW):
        tick = 41_000 + 5 * k
        lagging.observe_held_tick(lagging.reference_ms(int(tick - 20 + 1e3 * lagging.offset_s)) - tick)
    assert lagging.lead_ms == 0


class _HeldTick:
    """A lockstep flight's reference clock as VehicleLinks reads it: held at the newest payload sample's tick."""

    def __init__(self, tick_s: float):
        self.tick_s = tick_s

    def held(self) -> bool:
        return True

    def now_s(self, mono_ns: int | None = None) -> float:
        return self.tick_s


def _timesync_from_vehicle_1(tc1_ns: int, ts1_ns: int) -> ReceivedMessage:
    msg = mavlink.MAVLink_timesync_message(tc1_ns, ts1_ns)
    return ReceivedMessage(new_parser().parse_buffer(msg.pack(new_encoder(1, 1)))[0], ("127.0.0.1", 40001), 0, b"")


@pytest.mark.parametrize("read_at_s", [5.035, 5.040])
def test_a_delayed_timesync_answer_in_a_lockstep_flight_is_timed_at_the_next_cycles_tick(read_at_s):
    """Both legs delayed 20 ms: the answer to the request of tick 5.000 s leaves the plant at 5.040 s,
    and its datagram was read while the ground controller still held 5.035 s in some runs and 5.040 s
    in others (a round trip of 35 ms maps the clock 2.5 ms ahead; measured, 35 ms in every exchange of
    a `delay=20ms` lockstep flight). Read at either, it is timed at the next cycle's tick: 40 ms."""
    vehicle = BootClock(offset_s=100.0, drift=0.0)
    links = VehicleLinks([1], ("127.0.0.1", 0), reference=_HeldTick(read_at_s))
    try:
        clock = links.vehicles[1].clock
        links._handle(_timesync_from_vehicle_1(vehicle.boot_us(5.020) * 1000, 5_000_000_000))
        assert not clock.synced  # not timed where it happened to be read
        links.time_held_replies(5.040)
        assert clock.round_trip_s == pytest.approx(0.040, abs=1e-9)
        assert clock.offset_s == pytest.approx(100.0, abs=1e-9)
        links.time_held_replies(5.045)  # timed once
        assert clock.replies == 1
    finally:
        links.close()


def test_an_answer_within_the_tick_it_was_asked_at_is_timed_at_once():
    """Over a link that does not delay it, the answer to a request of the tick held comes while that tick
    is held: its round trip is 0, and it is not put off to the next cycle (a period late)."""
    vehicle = BootClock(offset_s=100.0, drift=0.0)
    links = VehicleLinks([1], ("127.0.0.1", 0), reference=_HeldTick(5.0))
    try:
        links._handle(_timesync_from_vehicle_1(vehicle.boot_us(5.0) * 1000, 5_000_000_000))
        clock = links.vehicles[1].clock
        assert clock.synced and clock.round_trip_s == 0.0 and clock.offset_s == pytest.approx(100.0, abs=1e-9)
    finally:
        links.close()
