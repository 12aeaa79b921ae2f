"""Layer 5: latency, loss, blackouts, duplication and reordering, over real sockets and Zenoh."""

from __future__ import annotations

import json

import numpy as np
import pytest

from gcs.demo import DemoConfig, run_demo
from gcs.metrics import tracking_errors
from gcs.metrics import FlightLog
from protocol.impairment import ImpairedLink, ImpairmentSpecError, parse
from protocol.system import load_system
from sitl_plant.clock import BootClock

from .sitl_helpers import fly_and_check_a_lost_px4_held, fly_and_check_a_lost_px4_rejoined, tlog_stamps

SYSTEM = load_system("lee2014")
SYSTEM_PERIOD_S = 0.005  # the control period and the plant's telemetry tick (200 Hz)
START = (0.0, 4.2, -0.5)  # the figure-eight's own start, at rest (the paper's start is 1.27 m away)


# -- the impairment model ------------------------------------------------------------


def test_spec_scopes_units_and_overrides():
    plan = parse("delay=20ms,jitter=5ms,loss=10%,down.loss=0.2,v2.up.loss=50%,zenoh.delay=0.01s,seed=7", [1, 2, 3])
    assert plan.seed == 7
    assert plan.link(1, "up").delay == pytest.approx(0.020) and plan.link(1, "up").jitter == pytest.approx(0.005)
    assert plan.link(1, "up").loss == pytest.approx(0.10) and plan.link(1, "down").loss == pytest.approx(0.20)
    assert plan.link(2, "up").loss == pytest.approx(0.50) and plan.link(2, "down").loss == pytest.approx(0.20)
    assert plan.link(2, "up").delay == pytest.approx(0.020)
    assert plan.zenoh.delay == pytest.approx(0.010) and plan.zenoh.loss == 0.0
    assert parse("", [1]).is_null and parse(None).is_null


@pytest.mark.parametrize("spec, message", [
    ("delay=fast", "expected a time"), ("loss=120%", "outside"), ("v7.loss=1%", "no vehicle with id 7"),
    ("blackout=5", r"START\+LENGTH"), ("wobble=3", "unknown key"), ("loss", "key=value"), ("burst=0.5", "at least 1"),
    ("seed=-1", "whole number >= 0"), ("seed=x", "whole number >= 0"),
])
def test_bad_specs_are_rejected_with_the_item_named(spec, message):
    with pytest.raises(ImpairmentSpecError, match=message):
        parse(spec, [1, 2, 3])


def _run(link, count=20000, flight_time=None):
    return [link.offer(i, 0.0, flight_time) for i in range(count)]


def test_each_kind_of_message_keeps_its_own_random_stream():
    """Heartbeats and commands are sent on the wall clock, and a stream's phase is set while the plant
    is held: their number before a given setpoint differs from run to run. With one random stream per
    link that shifted every later setpoint's draw; each kind (the MAVLink message id) has its own."""
    spec = parse("loss=30%,jitter=5ms,delay=10ms,duplicate=10%").link(1, "up")
    alone, mixed = ImpairedLink(spec, 3, 0), ImpairedLink(spec, 3, 0)
    setpoints_alone = [alone.offer(i, 0.0, kind=82) for i in range(500)]
    setpoints_mixed = []
    for i in range(500):
        for _ in range(i % 3):  # other traffic in between, more or less of it
            mixed.offer("heartbeat", 0.0, kind=0)
        setpoints_mixed.append(mixed.offer(i, 0.0, kind=82))
    assert setpoints_mixed == setpoints_alone
    assert 0.25 < sum(not o for o in setpoints_alone) / 500 < 0.35  # and they are random draws all the same
    # The flight's start restarts every kind's stream: the set-up's traffic shifts nothing after it.
    alone.restart_random_stream(), mixed.restart_random_stream()
    assert [alone.offer(i, 1.0, kind=82) for i in range(50)] == [mixed.offer(i, 1.0, kind=82) for i in range(50)]


def test_a_keyed_packet_has_the_same_fate_whenever_it_comes_and_shifts_no_stream():
    """The plant keys a setpoint that answers a set-up tick by that tick: whether it arrives before the
    flight's draws restart or after is the processes' race, and must change neither its own fate nor
    the flight's draws (a CI run's sweep cell parted at the second cycle so, loss only)."""
    spec = parse("loss=50%,jitter=5ms").link(1, "up")
    early, late, untouched = ImpairedLink(spec, 3, 0), ImpairedLink(spec, 3, 0), ImpairedLink(spec, 3, 0)
    fates_early = [early.offer(k, 0.0, kind=82, key=4500 + 5 * k) for k in range(40)]  # before the restart
    for link in (early, late, untouched):
        link.restart_random_stream()
    fates_late = [late.offer(k, 0.0, kind=82, key=4500 + 5 * k) for k in range(40)]  # after it
    assert fates_early == fates_late
    assert 10 < sum(not f for f in fates_early) < 30  # random all the same: about half lost
    flight = [untouched.offer(i, 1.0, kind=82) for i in range(50)]
    assert [early.offer(i, 1.0, kind=82) for i in range(50)] == [late.offer(i, 1.0, kind=82) for i in range(50)] == flight


def test_bernoulli_and_bursty_loss_rates():
    bern = ImpairedLink(parse("loss=10%").link(1, "up"), 0, 0)
    drops = np.array([len(o) == 0 for o in _run(bern)])
    assert abs(drops.mean() - 0.10) < 0.01
    ge = ImpairedLink(parse("loss=10%,burst=8").link(1, "up"), 0, 0)
    drops = np.array([len(o) == 0 for o in _run(ge, 50000)])
    edges = np.diff(np.r_[0, drops.astype(int), 0])
    bursts = np.flatnonzero(edges == -1) - np.flatnonzero(edges == 1)
    assert abs(drops.mean() - 0.10) < 0.02
    assert 6.5 < bursts.mean() < 9.5  # mean burst length 8, where Bernoulli loss gives ~1.1


def test_delay_jitter_duplicate_reorder_and_blackout():
    link = ImpairedLink(parse("delay=20ms,jitter=5ms,duplicate=10%,reorder=10%,reorder_gap=30ms,blackout=1+2").link(1, "up"), 3, 0)
    out = _run(link, 5000, flight_time=0.5)
    delays = np.array([rel for o in out for rel, _ in o[:1]])
    assert delays.min() >= 0.015 - 1e-12 and (delays <= 0.025 + 1e-12).mean() > 0.85
    assert (delays > 0.04).mean() == pytest.approx(0.10, abs=0.02)  # reordered: held back 30 ms more
    assert np.mean([len(o) == 2 for o in out]) == pytest.approx(0.10, abs=0.02)
    assert all(len(link.offer(0, 0.0, flight_time=t)) == 0 for t in (1.0, 2.0, 2.99))
    assert len(link.offer(0, 0.0, flight_time=3.0)) >= 1
    assert link.counters.dropped_blackout == 3


def test_impairment_is_reproducible_by_seed():
    spec = parse("delay=20ms,jitter=5ms,loss=10%,burst=3,duplicate=5%,reorder=5%").link(1, "down")
    a, b, c = (_run(ImpairedLink(spec, seed, 0), 2000) for seed in (1, 1, 2))
    assert a == b and a != c


# -- flying through faults (lockstep: deterministic and quick) ------------------------


def _fly(tmp_path, name, duration, impair, **kw):
    out = tmp_path / name
    summary = run_demo(DemoConfig(system=SYSTEM, duration_s=duration, lockstep=True, out=out, plots=False,
                                  record_mcap=False,  # run.mcap is tested once, in tests/test_recording.py
                                  progress=False, impair=impair, initial_position=START, **kw))
    return summary, FlightLog.load_npz(out / "states.npz")


def test_delay_jitter_and_loss_tracked_within_2cm_with_compensation(tmp_path):
    summary, log = _fly(tmp_path, "delay", 15.0, "delay=20ms,jitter=5ms,loss=10%")
    assert summary["outcome"] == "landed"
    assert summary["payload_position_rms_m"] <= 0.02, summary
    counters = summary["impairment"]["counters"]
    for key in ("vehicle 1 up", "vehicle 3 down"):
        c = counters[key]
        assert 0.07 < c["dropped_loss"] / c["offered"] < 0.13, (key, c)
        # every packet offered is accounted for: passed (delayed: 20 +- 5 ms is never 0) or dropped
        assert c["offered"] == c["passed"] + c["dropped_loss"] + c["dropped_blackout"] and c["delayed"] == c["passed"]


def test_duplicates_and_reordering_never_move_the_state_backwards(tmp_path):
    # A jitter of +-4 ms on 5 ms spacing reorders MAVLink packets (when two delays differ by more
    # than 5 ms); duplicates on both paths.
    spec = "delay=10ms,jitter=4ms,duplicate=10%,zenoh.duplicate=10%"
    summary, log = _fly(tmp_path, "dupreorder", 6.0, spec)
    assert summary["outcome"] == "landed"
    assert np.all(np.diff(log.t) > 0)  # the ground station's state time only moves forward
    plant = json.loads((tmp_path / "dupreorder" / "plant_stats.json").read_text())
    c = summary["input_counters"]
    assert c["stale_zenoh_samples"] > 10 and c["stale_vehicle_samples"] > 10  # old and repeated samples dropped
    assert summary["setpoints_sent"] == 3 * summary["control_cycles"]  # one setpoint per vehicle per cycle
    # The only rejections: setpoints sent before the disarm command that jitter let arrive after it.
    reasons = {r for v in plant["vehicles"] for r in v["setpoints_rejected"]}
    assert reasons <= {"not_armed"} and summary["setpoints_rejected"] <= 3 * 3, plant["vehicles"]
    assert tracking_errors(log, 4.0, 6.0).payload_position_max_m < 0.05


def test_zenoh_loss_then_one_vehicle_blackout_each_flagged_and_recovered(tmp_path):
    """One flight, two faults: the payload and link samples lost for 1 s from 4 s (dead reckoning
    spans it; no vehicle misses a setpoint), then vehicle 2's MAVLink cut both ways for 2 s from 8 s
    (flagged stale, its own failsafe engages, the others' do not; fresh again after).

    Flown with ``--max-input-age 1.2`` (not the default 1.5 s; longer than the payload's 1 s gap, so
    that gap withholds nothing): vehicle 2 gets no setpoint computed from its data once that is
    1.2 s old, and gets them again with its first fresh telemetry; vehicles 1 and 3 get one every tick.
    """
    summary, log = _fly(tmp_path, "faults", 15.0, "zenoh.blackout=4+1,v2.blackout=8+2",
                        fly_options=dict(max_input_age_s=1.2))
    assert summary["outcome"] == "landed"  # no crash, every process alive to the end
    events = summary["input_events"]
    stale = [t for t, text in events if text.startswith("payload stale")]
    fresh = [t for t, text in events if text == "payload fresh again"]
    assert stale and 4.0 <= stale[0] <= 4.5 and fresh and 5.0 <= fresh[0] <= 5.1, events
    assert summary["input_counters"]["dead_reckoning_cycles"] > 150
    assert tracking_errors(log, 7.0, 8.0).payload_position_max_m < 0.05  # recovered before the next fault
    flagged = [t for t, text in events if text.startswith("vehicle 2 stale")]
    assert flagged and 8.19 <= flagged[0] <= 8.3, events  # --stale-after's default, 0.2 s
    assert any(text == "vehicle 2 fresh again" for _, text in events)
    # vehicle 2's own failsafe engaged once (its blackout), nobody's for the Zenoh loss
    assert summary["vehicle_setpoint_timeouts"] == [0, 1, 0]
    after = tracking_errors(log, 14.0, 15.0)  # within 5 s of the blackout's end
    assert after.payload_position_max_m < 0.05, after
    # --max-input-age, from the tlog: the stamps (time_boot_ms, the vehicle's clock) of what vehicle 2
    # sent last before its blackout and first after it, and of the setpoints around that gap.
    telemetry, setpoints = tlog_stamps(tmp_path / "faults" / "telemetry.tlog")
    last_heard, heard_again = _widest_gap(telemetry[2])
    assert 1990 <= heard_again - last_heard <= 2010, (last_heard, heard_again)  # the 2 s blackout
    last_sent, sent_again = _widest_gap(setpoints[2])
    assert 1190 <= last_sent - last_heard <= 1200, (last_heard, last_sent)  # withheld once 1.2 s old
    assert 0 <= sent_again - heard_again <= 5, (heard_again, sent_again)  # back with the fresh data
    # Vehicles 1 and 3, on clocks of their own (offsets of minutes): no gap at all in flight, blackouts
    # or not. From the flight's first tick on, where the ground controller maps their clocks exactly:
    # on the stand it maps them to a few ms only, and a suite run beside two busy loops stamped the
    # stand's last answers 5 ms behind, so its first flight setpoint followed them by 10 ms (no tick missed).
    plant = json.loads((tmp_path / "faults" / "plant_stats.json").read_text())
    first_tick_s = plant["flight_started_s"] + SYSTEM_PERIOD_S
    for vid in (1, 3):
        clock = BootClock(plant["vehicles"][vid - 1]["clock_offset_s"], plant["vehicles"][vid - 1]["clock_drift"])
        in_flight = np.unique(setpoints[vid])
        in_flight = in_flight[in_flight >= clock.boot_ms(first_tick_s) - 1]
        assert len(in_flight) > 3000, (vid, len(in_flight))
        assert np.diff(in_flight).max() < 10, vid  # ticks 5 ms apart (6 with drift)


def _widest_gap(stamps) -> tuple[int, int]:
    """The two stamps either side of the longest gap between consecutive (sorted, distinct) stamps."""
    ms = np.unique(stamps)
    i = int(np.argmax(np.diff(ms)))
    return int(ms[i]), int(ms[i + 1])


def test_vehicle_lost_for_good_rank_checked_and_the_rest_hold(tmp_path):
    """Vehicle 2 silent from 4 s to 11 s, flown with ``--stale-after 0.5 --lost-after 4`` (not the
    defaults, 0.2 and 3 s; the blackout test above holds the first): flagged stale 0.5 s after its
    last data, declared lost 4 s after it, rank(P) of vehicles 1 and 3 is 5, the payload is brought to
    a stop and held by the two left, vehicle 2 gets no setpoint again (not even when its telemetry
    returns), and the flight still ends on the stand. (Lost at 6.0 s or 6.5 s, with --lost-after 2 or
    2.5, the two left crash over the stand at the end: docs/faults.md.)"""
    summary, log = _fly(tmp_path, "lost", 14.0, "v2.blackout=4+7",
                        fly_options={"stale_after_s": 0.5, "lost_after_s": 4.0})
    [lost] = summary["lost_vehicles"]
    assert lost["vehicles"] == [2] and lost["remaining"] == [1, 3] and lost["rank"] == 5, lost
    assert 7.99 <= lost["at_s"] <= 8.5 and lost["action"].startswith("hold"), lost  # last data from 3.995 s
    flagged = [t for t, text in summary["input_events"] if text.startswith("vehicle 2 stale")]
    assert flagged and 4.49 <= flagged[0] <= 4.7, summary["input_events"]
    events = [text for _, text in summary["input_events"]]
    assert any("LOST" in text and "rank(P) = 5 < 6" in text for text in events), events
    assert any("not rejoined" in text for text in events), events
    plant = json.loads((tmp_path / "lost" / "plant_stats.json").read_text())
    assert plant["vehicles"][1]["setpoints_accepted"] <= 4.0 * 200 + 5  # none after the blackout began
    assert summary["outcome"] == "landed"
    hold = log.t >= 13.5  # 5.5 s after the loss
    hold &= log.t < 14.0
    error = np.linalg.norm(log.x0[hold] - log.x0_des[hold], axis=1)
    # held near the stop point and closing on it (no integral on the unknown link before); measured
    # 0.375 m falling to 0.29 m (2026-12-23)
    assert error.max() < 0.45 and error[-1] < error[0], error


def test_a_lost_px4_and_the_two_left_are_held_by_px4s_own_hold(tmp_path):
    """On the emulated px4 profile (tests.sitl_helpers.fly_and_check_a_lost_px4_held): vehicle 2 lost at
    COM_OF_LOSS_T, the two left handed to Hold as well, PX4's own position control holding all three.
    Before (the two-vehicle payload law, the same run): crashed 7.0 s into the flight. Measured since:
    the payload swings out 1.5 m as they brake, settles within 8 s, then stays within 2 cm over
    [15, 19] s (limit 6 cm), tensions above 3.3 N throughout (2026-12-25)."""
    fly_and_check_a_lost_px4_held(tmp_path / "px4-lost")


def test_a_lost_px4_held_by_px4s_own_hold_is_rejoined_when_its_link_is_back_and_the_payload_landed(tmp_path):
    """The same loss, and vehicle 2's telemetry back at 11 s (tests.sitl_helpers.fly_and_check_a_lost_px4_rejoined,
    gcs.rejoin), after the flight's own time: it waits for it, takes all three back at 12 s, all in
    OFFBOARD at 12.7 s, and flies the payload 8.4 m home in 13.7 s and lands it. Measured (2026-12-25,
    fourteenth session): within 3.3-3.4 cm of its reference from the stream on (limit 6 cm; 7.6 cm
    without gcs.internal_forces), tensions above 3.6 N. Before the rejoin: the flight ended held."""
    # the flight's time over at 10.5 s, before the link is back at 11 s: it waits for it (--held-wait)
    fly_and_check_a_lost_px4_rejoined(tmp_path / "px4-rejoined", (), rejoin_error_m=0.06,  # measured 3.3-3.4 cm
                                      duration_s=5.5)                                      # (7.5-7.7 before gcs.internal_forces)


def test_lockstep_runs_with_lost_packets_and_samples_repeat_bit_for_bit(tmp_path):
    """MAVLink loss both ways and Zenoh loss: two lockstep runs fly the same, to the last bit. The plant
    says when it has sent all of a tick (protocol.zenoh_link, "tick end"), so a lost sample or attitude
    is known lost at once instead of after a wait on the wall clock, which the plant's own lockstep
    timeout raced (90 lockstep timeouts of 0.5 s in 3 s of flight, and runs that parted, before it).
    Over a delayed link they do not repeat bit for bit: docs/faults.md, "Lockstep with impairment"."""
    runs = [_fly(tmp_path, f"run{k}", 2.0, "loss=10%,zenoh.loss=5%") for k in range(2)]
    (first, a), (second, b) = runs
    assert first["outcome"] == second["outcome"] == "landed"
    assert first["input_counters"]["dead_reckoning_cycles"] > 10  # the lost payload samples were flown through
    assert first["lockstep_timeouts"] == second["lockstep_timeouts"] == 0
    for key in ("t", "x0", "q", "R", "thrust"):
        np.testing.assert_array_equal(getattr(a, key), getattr(b, key), err_msg=key)
