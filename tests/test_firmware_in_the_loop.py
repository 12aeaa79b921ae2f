"""Real ArduCopter and PX4 firmware in the loop, the plant as their physics (layer 4).

Each test starts ``sitl-plant --firmware ...`` with three instances and flies it with the
simple ground-station script of ``bench.firmware_hover``: arm (GUIDED_NOGPS; OFFBOARD after a
setpoint stream), take off with the payload and hold a hover, in lockstep. Skipped, with the
reason, where a firmware build is absent (../shared/ardupilot, ../shared/px4).
"""

import json
import time

import numpy as np
import pytest

from bench.firmware_hover import CLIMB_M, fly_hover
from gcs.demo import DemoConfig, run_demo
from gcs.metrics import FlightLog
from protocol.mavlink_link import UdpEndpoint, gcs_heartbeat, mavlink
from protocol.system import load_system
from sitl_plant.firmware import ARDUCOPTER, PX4_DIR

from .helpers import ATTITUDE_ERROR_GROWTH_LIMIT, attitude_error_growth
from .sitl_helpers import fly_and_check_a_lost_px4_rejoined, running_plant

needs_ardupilot = pytest.mark.skipif(not ARDUCOPTER.exists(), reason=f"no ArduCopter SITL build at {ARDUCOPTER}")
needs_px4 = pytest.mark.skipif(not (PX4_DIR / "bin" / "px4").exists(), reason=f"no PX4 SITL build at {PX4_DIR}")

HOVER_S = 6.0
KILL_AT_S = 4.0  # flight time at which a test kills vehicle 3's firmware


def _assert_hovers(run):
    """Took off, and over the last half of the flight held the payload near the hover point."""
    summary = run.summary()
    assert not run.timed_out, f"run cut off: {summary}\n{run.plant_log[-3000:]}"
    assert summary["flight_s"] >= HOVER_S - 0.01, f"no full flight: {summary}\n{run.texts[-10:]}"
    fl = run.flight
    start = run.samples[0, 3:6]
    late = fl[fl[:, 1] >= HOVER_S / 2]
    height = start[2] - late[:, 5]
    assert np.all(np.abs(height - CLIMB_M) < 0.25), f"height {height.min():.3f}..{height.max():.3f} m: {summary}"
    assert np.all(np.hypot(*(late[:, 3:5] - start[:2]).T) < 0.3), summary
    assert all(v["armed"] for v in run.stats["vehicles"])
    assert all(not v["dead"] and v["timeouts"] == 0 for f in run.stats["firmware"] for v in f["vehicles"])
    return summary


@needs_ardupilot
def test_three_arducopters_carry_the_payload_two_lockstep_runs_agree_bit_for_bit_and_a_dead_one_is_reported(tmp_path):
    """Two runs, the second with vehicle 3's ArduCopter killed at KILL_AT_S of flight: bit for bit
    until then, and then its death reported (its servo packets stop: the plant waits 2 s, then finds
    the process gone) while the plant goes on. (One ArduCopter boot and arming is 20-60 s here.)"""
    first = fly_hover("ardupilot", hover_s=HOVER_S)
    _assert_hovers(first)
    second = fly_hover("ardupilot", hover_s=HOVER_S, kill=(3, KILL_AT_S), workdir=tmp_path)
    assert not second.timed_out, second.plant_log[-3000:]
    assert first.stats["flight_started_s"] == second.stats["flight_started_s"]
    # Every payload sample of the flight until the kill, bit for bit: ArduPilot's SITL runs its whole
    # loop in the plant's steps, and what the ground station sends reaches it on the same step every run.
    before = first.flight[first.flight[:, 1] < KILL_AT_S]
    assert len(before) > 0.9 * KILL_AT_S / 0.005 and len(second.flight) >= len(before)
    np.testing.assert_array_equal(before, second.flight[:len(before)])
    _assert_death_reported(second, "ardupilot", KILL_AT_S, HOVER_S)


def _assert_death_reported(run, kind, kill_at_s, hover_s):
    assert f"vehicle 3: {kind}" in run.plant_log and "its rotors stop" in run.plant_log, run.plant_log[-3000:]
    dead = {v["id"]: v["dead"] for v in run.stats["firmware"][0]["vehicles"]}
    assert dead == {1: False, 2: False, 3: True}
    # The plant kept its clock going: without vehicle 3's rotors the payload comes down, or the run ran out
    fl = run.flight
    assert fl[-1, 1] > kill_at_s + 0.2 and (run.stats["outcome"] == "crash" or fl[-1, 1] >= hover_s), run.summary()


@needs_px4
def test_three_px4s_carry_the_payload_and_two_lockstep_runs_agree_closely():
    first = fly_hover("px4", hover_s=HOVER_S)
    _assert_hovers(first)
    second = fly_hover("px4", hover_s=HOVER_S)
    _assert_hovers(second)
    # Not bit for bit: PX4 takes its MAVLink (the arming command, the setpoints) on threads outside
    # its lockstep (MavlinkReceiver, Commander), so a command can land a step early or late. Measured
    # here: the flights start within one 5 ms tick, and the payloads' paths drift apart by 1 to 7 cm
    # in 6 s of hover (the script holds the position only loosely).
    assert abs(first.stats["flight_started_s"] - second.stats["flight_started_s"]) <= 0.0101
    m = min(len(first.flight), len(second.flight))
    assert np.abs(first.flight[:m, 3:6] - second.flight[:m, 3:6]).max() < 0.15


@needs_px4
def test_a_px4_that_dies_in_flight_is_reported_and_the_plant_goes_on(tmp_path):
    """PX4's TCP connection closes (ArduCopter's death: in the bit-for-bit test above)."""
    run = fly_hover("px4", hover_s=4.0, kill=(3, 1.0), workdir=tmp_path)
    assert not run.timed_out, run.plant_log[-3000:]
    _assert_death_reported(run, "px4", 1.0, 4.0)


@needs_ardupilot
@needs_px4
def test_a_mixed_fleet_of_ardupilot_px4_and_an_emulated_vehicle(tmp_path):
    """One plant, three autopilots: each vehicle's HEARTBEAT comes from its own (MAV_AUTOPILOT_*)."""
    gs = UdpEndpoint(("127.0.0.1", 0), 255, 190)
    try:
        with running_plant(tmp_path, "--firmware", "ardupilot,px4,emulated", "--autopilot", "ardupilot",
                           gcs_port=gs.address[1]) as plant:
            seen = {}
            deadline = time.monotonic() + 30
            while len(seen) < 3 and time.monotonic() < deadline:
                for rx in gs.receive():
                    msg = rx.message
                    if msg.get_type() == "HEARTBEAT" and msg.type != mavlink.MAV_TYPE_GCS:
                        seen[msg.get_srcSystem()] = msg.autopilot
                        gs.send(gcs_heartbeat(), rx.address)
                time.sleep(0.01)
        stats = json.loads(plant.stats_file.read_text())
    finally:
        gs.close()
    assert seen == {1: mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA, 2: mavlink.MAV_AUTOPILOT_PX4,
                    3: mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA}, seen
    assert [f["kind"] for f in stats["firmware"]] == ["ardupilot", "px4"]


@needs_ardupilot
def test_gcs_fly_flies_three_arducopters_through_the_figure_eight_within_the_floor_and_lands(tmp_path):
    """The ground controller as it is, against three real ArduCopters (issue 11's row "three real
    ArduCopter firmwares", floor 2 cm): the set-up (GUID_OPTIONS, ATC_ANGLE_BOOST, GUID_TIMEOUT set
    and verified, each EKF with an absolute position), the paper's figure-eight from its start at rest,
    the return and the landing. Measured: 1.60 cm RMS over [10, 20] s, 0 fallback and dead-reckoning
    cycles, 3 lockstep timeouts (the firmwares' clocks map 1-9 ms ahead of the plant's ticks:
    gcs.clocks.VehicleClock.observe_held_tick); about 2 min here. 2026-12-24, with lockstep's tick end:
    1.60 cm, 1 lockstep timeout, 51-60 s; with the held plant's newest tick taken (sixth session):
    1.61 cm, 1 lockstep timeout (the boot's), no fallback cycle, 56-69 s."""
    summary = run_demo(DemoConfig(system=load_system("lee2014_ardupilot"), system_name="lee2014_ardupilot",
                                  record_mcap=False,  # run.mcap is tested once, in tests/test_recording.py
                                  duration_s=20.0, lockstep=True, out=tmp_path, plots=False, progress=False,
                                  plant_args=("--firmware", "ardupilot"), initial_position=(0.0, 4.2, -0.5)))
    plant = json.loads((tmp_path / "plant_stats.json").read_text())
    assert summary["outcome"] == "landed", (summary["outcome"], summary["input_events"], plant["outcome"])
    assert tuple(summary["window_s"]) == (10.0, 20.0)
    assert summary["payload_position_rms_m"] <= 0.02, summary["payload_position_rms_m"]
    log = FlightLog.load_npz(tmp_path / "states.npz")
    assert log.tension[log.t >= 2.0].min() > 0.0
    growth = attitude_error_growth(log)
    assert growth <= ATTITUDE_ERROR_GROWTH_LIMIT, growth  # 1.01 measured
    counters = summary["input_counters"]
    # A clock mapping taken for newer telemetry turned every cycle into a gap flown on dead reckoning
    # (1,000-1,900 cycles in the crashed runs); measured since: 0 or 1.
    assert counters["dead_reckoning_cycles"] <= 5, counters
    # A cycle that named a tick the plant had not reached set off a lockstep timeout at every tick
    # (docs/ground_controller_on_autopilots.md, "A chain of lockstep timeouts"): 311-600 cycles on the
    # vehicles' telemetry and 6-37 timeouts in 3 runs of 12; since, 0 and 1 (the boot's).
    assert counters["fallback_cycles"] <= 10 and plant["lockstep_timeouts"] <= 5, (counters, plant["lockstep_timeout_at_s"])
    # the real firmware's telemetry, mapped by TIMESYNC, never looks later than it arrived; nobody moved
    assert counters["future_vehicle_samples"] == 0 and not any(counters["address_changes"].values()), counters
    assert summary["control_errors"] == 0 and summary["setpoints_rejected"] == 0
    assert not any(v["armed"] for v in plant["vehicles"])


@needs_px4
def test_gcs_fly_flies_three_px4s_through_the_figure_eight_within_the_floor_and_lands(tmp_path):
    """The ground controller as it is, against three real PX4s (issue 11's row "three real PX4
    firmwares", floor 5 cm): COM_OBL_RC_ACT set and verified, the pre-arm setpoint stream, OFFBOARD,
    arming, the paper's figure-eight from its start at rest, the return and the landing, disarmed.
    Measured with lee2014_px4's attitude lead at 0.95 / MC_*_P: 2.26 and 2.85 cm RMS over [10, 20] s
    (4.43 and 4.85 cm at the full 1 / P), no dead reckoning, 5-7 lockstep timeouts; about a minute.
    2026-12-24, with lockstep's tick end: 2.65 cm, 1 lockstep timeout, 25 s. Those gains (k_omega 4)
    let a 1.3 Hz oscillation of links and attitudes grow through the flight (attitude error 2.3 times
    larger one period later) and through the hover over the stand; 2 flights in 13 disarmed with the
    payload 8-9 cm off the stand, one CI run 10 cm. At k_omega 3 (and the payload loop 3, 3.5):
    2.63-3.08 cm in 4 flights, growth 0.81-0.83, each landed without a wait over the stand."""
    summary = run_demo(DemoConfig(system=load_system("lee2014_px4"), system_name="lee2014_px4", duration_s=20.0,
                                  record_mcap=False,  # run.mcap is tested once, in tests/test_recording.py
                                  lockstep=True, out=tmp_path, plots=False, progress=False,
                                  plant_args=("--firmware", "px4"), initial_position=(0.0, 4.2, -0.5)))
    plant = json.loads((tmp_path / "plant_stats.json").read_text())
    assert summary["outcome"] == "landed", (summary["outcome"], summary["input_events"], plant["outcome"])
    assert tuple(summary["window_s"]) == (10.0, 20.0)
    assert summary["payload_position_rms_m"] <= 0.05, summary["payload_position_rms_m"]
    log = FlightLog.load_npz(tmp_path / "states.npz")
    assert log.tension[log.t >= 2.0].min() > 0.0
    growth = attitude_error_growth(log)
    assert growth <= ATTITUDE_ERROR_GROWTH_LIMIT, growth  # no oscillation growing on the real firmwares
    counters = summary["input_counters"]
    assert counters["dead_reckoning_cycles"] <= 5, counters
    assert counters["future_vehicle_samples"] == 0 and not any(counters["address_changes"].values()), counters
    assert summary["control_errors"] == 0 and summary["setpoints_rejected"] == 0
    assert not any(v["armed"] for v in plant["vehicles"])


@needs_px4
def test_three_px4s_one_lost_held_in_px4s_own_hold_then_rejoined_and_landed(tmp_path):
    """The lost-vehicle tests of the emulated px4 profile (tests/test_faults.py) on three real PX4s: vehicle
    2's own failsafe (COM_OBL_RC_ACT 5) and the mode command the ground controller sends the other two
    both end in PX4's Hold, the three hold the payload, and when vehicle 2's link is back all three are
    taken back to OFFBOARD (vehicle 2 first commanded Hold, so that the firmware's failsafe, which clears
    when setpoints resume, does not take it back alone), the payload flown home and landed. Measured
    (2026-12-25): the hold settled within 4 s of the loss, within 1.5 cm over [15, 19] s when left held;
    rejoined at 13.2 s, within 9.9 cm of the reference from the switch on (limit 25 cm), landed, tensions
    above 3.2 N; 26 s here. Only the rejoin is flown here: the held end is the same code as emulated."""
    # measured 4.9, 5.0, 5.8, 6.3 cm (8.5-9.9, 9.3 before gcs.internal_forces)
    fly_and_check_a_lost_px4_rejoined(tmp_path / "px4-lost", ("--firmware", "px4"), rejoin_error_m=0.12)
