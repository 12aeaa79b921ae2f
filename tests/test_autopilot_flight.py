"""The ground controller flies the plant's ArduPilot and PX4 profiles over the wire, in lockstep.

Set-up sequences themselves are tested against scripted vehicles in test_setup.py; here the
whole `gcs demo` runs against the profiles that behave as the real autopilots (sitl_plant/autopilots).
"""

from __future__ import annotations

import json

import numpy as np

from gcs.demo import DemoConfig, run_demo
from gcs.metrics import FlightLog, tracking_errors
from protocol.system import load_system

START = (0.0, 4.2, -0.5)  # the figure-eight's own start, at rest


def test_lee2014_ardupilot_flies_the_figure_eight_within_a_centimetre_and_lands_disarmed(tmp_path):
    out = tmp_path / "ardupilot"
    summary = run_demo(DemoConfig(system=load_system("lee2014_ardupilot"), system_name="lee2014_ardupilot",
                                  duration_s=20.0, lockstep=True, out=out,
                                  plots=False, progress=False, initial_position=START))
    assert summary["outcome"] == "landed", summary["outcome"]
    log = FlightLog.load_npz(out / "states.npz")
    errors = tracking_errors(log, 10.0, 20.0)
    assert errors.payload_position_rms_m <= 0.01, errors  # the floor for this profile
    assert log.tension[log.t >= 2.0].min() > 0.0
    plant = json.loads((out / "plant_stats.json").read_text())
    assert plant["outcome"] == "landed"
    # ArduCopter refuses an ordinary disarm while it thinks it flies: the ground controller forced it.
    assert summary["input_counters"]["forced_disarms"] == 3


def test_a_mixed_fleet_is_set_up_each_vehicle_as_its_autopilot_and_takes_off(tmp_path):
    """One ideal, one ArduPilot, one PX4 vehicle: each gets its own sequence (PX4: the stream first,
    OFFBOARD; ArduPilot: GUID_OPTIONS, GUIDED_NOGPS) and all three fly the ground controller's setpoints."""
    out = tmp_path / "mixed"
    system = load_system("lee2014_ardupilot").with_autopilots(["ideal", "ardupilot", "px4"])
    summary = run_demo(DemoConfig(system=system, system_name="lee2014_ardupilot", duration_s=2.0, lockstep=True,
                                  out=out, plots=False, progress=False, initial_position=START,
                                  plant_args=("--autopilot", "ideal,ardupilot,px4")))
    plant = json.loads((out / "plant_stats.json").read_text())
    assert plant["flight_started_s"] is not None, plant
    for v in plant["vehicles"]:
        assert v["setpoints_accepted"] > 200, v  # a second of 200 Hz setpoints, at least, flown by each
    assert summary["setpoints_sent"] > 0
    assert np.isfinite(summary["loop_latency_ms"]["p50"])
