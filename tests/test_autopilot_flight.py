"""The ground controller flies the plant's ArduPilot and PX4 profiles over the wire, in lockstep.

Set-up sequences themselves are tested against scripted vehicles in test_setup.py; here the
whole `gcs demo` runs against the profiles that behave as the real autopilots (sitl_plant/autopilots).
"""

from __future__ import annotations

import json

from gcs.demo import DemoConfig, run_demo
from gcs.metrics import FlightLog, tracking_errors
from protocol.system import load_system

from .helpers import ATTITUDE_ERROR_GROWTH_LIMIT, attitude_error_growth

START = (0.0, 4.2, -0.5)  # the figure-eight's own start, at rest


def test_lee2014_ardupilot_flies_the_figure_eight_within_a_centimetre_and_lands_disarmed(tmp_path):
    out = tmp_path / "ardupilot"
    summary = run_demo(DemoConfig(system=load_system("lee2014_ardupilot"), system_name="lee2014_ardupilot",
                                  record_mcap=False,  # run.mcap is tested once, in tests/test_recording.py
                                  duration_s=20.0, lockstep=True, out=out,
                                  plots=False, progress=False, initial_position=START))
    assert summary["outcome"] == "landed", summary["outcome"]
    log = FlightLog.load_npz(out / "states.npz")
    errors = tracking_errors(log, 10.0, 20.0)
    assert errors.payload_position_rms_m <= 0.01, errors  # the floor for this profile
    assert log.tension[log.t >= 2.0].min() > 0.0
    assert attitude_error_growth(log) <= ATTITUDE_ERROR_GROWTH_LIMIT, attitude_error_growth(log)
    plant = json.loads((out / "plant_stats.json").read_text())
    assert plant["outcome"] == "landed"
    # ArduCopter refuses an ordinary disarm while it thinks it flies: the ground controller forced it.
    assert summary["input_counters"]["forced_disarms"] == 3
    assert summary["input_counters"]["future_vehicle_samples"] == 0, summary["input_counters"]


def _figure_eight(tmp_path, name, system, system_name, plant_args=()):
    out = tmp_path / name
    summary = run_demo(DemoConfig(system=system, system_name=system_name, duration_s=20.0, lockstep=True, out=out,
                                  record_mcap=False,  # run.mcap is tested once, in tests/test_recording.py
                                  plots=False, progress=False, initial_position=START, plant_args=plant_args))
    log = FlightLog.load_npz(out / "states.npz")
    # each profile's telemetry, mapped by TIMESYNC, never looks later than it arrived
    assert summary["input_counters"]["future_vehicle_samples"] == 0, summary["input_counters"]
    return summary, log, tracking_errors(log, 10.0, 20.0)


def test_lee2014_px4_flies_the_figure_eight_within_five_centimetres_and_lands_disarmed(tmp_path):
    summary, log, errors = _figure_eight(tmp_path, "px4", load_system("lee2014_px4"), "lee2014_px4")
    assert summary["outcome"] == "landed", summary["outcome"]
    assert errors.payload_position_rms_m <= 0.05, errors  # the floor for this profile
    assert log.tension[log.t >= 2.0].min() > 0.0
    assert summary["input_counters"]["forced_disarms"] == 3  # PX4: "Disarming denied: not landed"
    assert attitude_error_growth(log) <= ATTITUDE_ERROR_GROWTH_LIMIT, attitude_error_growth(log)


def test_a_mixed_fleet_flies_the_figure_eight_within_five_centimetres(tmp_path):
    """One ideal, one ArduPilot, one PX4 vehicle, each set up as its autopilot (PX4: the stream first,
    OFFBOARD, its attitude led; ArduPilot: GUID_OPTIONS, GUIDED_NOGPS), on lee2014_px4's gains."""
    profiles = ("ideal", "ardupilot", "px4")
    summary, log, errors = _figure_eight(tmp_path, "mixed", load_system("lee2014_px4").with_autopilots(profiles),
                                         "lee2014_px4", plant_args=("--autopilot", ",".join(profiles)))
    assert summary["outcome"] == "landed", summary["outcome"]
    assert errors.payload_position_rms_m <= 0.05, errors
    assert log.tension[log.t >= 2.0].min() > 0.0
    assert attitude_error_growth(log) <= ATTITUDE_ERROR_GROWTH_LIMIT, attitude_error_growth(log)
