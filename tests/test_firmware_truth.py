"""The emulated profiles against the real firmware (``../shared/ardupilot``, ``../shared/px4``).

Both are flown the same way, the firmware with its own built-in vehicle and the profile on a
free rigid body with that vehicle's airframe (``bench.firmware_steps``, ``bench.profile_steps``):
20 degree roll and pitch steps and a 90 degree yaw step must agree within 15 % in 10-90 % rise
time and in time to 63 %. And PX4's two OFFBOARD behaviours the source leaves open, measured on
the firmware (``bench.px4_offboard_quirks``), must be the profile's.
"""

from __future__ import annotations

import json

import pytest

from bench.firmware_steps import ardupilot_steps, px4_steps, recording_metrics
from bench.profile_steps import AP_SITL_QUAD, PX4_SIH_QUAD, copter_parm_overrides, profile_steps
from bench.px4_offboard_quirks import OFFBOARD_MODE, firmware_quirks, profile_quirks
from sitl_plant.firmware import ARDUCOPTER, PX4_DIR

TOLERANCE = 0.15

needs_arducopter = pytest.mark.skipif(not ARDUCOPTER.exists(), reason=f"no ArduCopter SITL build at {ARDUCOPTER}")
needs_px4 = pytest.mark.skipif(not (PX4_DIR / "bin" / "px4").exists(), reason=f"no PX4 SITL build at {PX4_DIR}")


def _compare(firmware: dict, profile: dict) -> None:
    print(json.dumps({"firmware": firmware, "profile": profile}))
    for axis in ("roll", "pitch", "yaw"):
        for metric in ("rise_s", "t63_s"):
            f, p = firmware[axis][metric], profile[axis][metric]
            assert abs(p - f) <= TOLERANCE * f, f"{axis} {metric}: firmware {f:.3f} s, profile {p:.3f} s"


@needs_arducopter
def test_ardupilot_profile_steps_as_the_firmware_does():
    firmware = recording_metrics(ardupilot_steps(speedup=5))
    profile = recording_metrics(profile_steps("ardupilot", AP_SITL_QUAD, copter_parm_overrides()))
    _compare(firmware, profile)


@needs_px4
def test_px4_profile_steps_as_the_firmware_does():
    firmware = recording_metrics(px4_steps())
    profile = recording_metrics(profile_steps("px4", PX4_SIH_QUAD))
    _compare(firmware, profile)


@needs_px4
def test_px4_offboard_quirks_are_the_firmwares():
    firmware, profile = firmware_quirks(), profile_quirks()
    print(json.dumps({"firmware": firmware, "profile": profile}))
    # type_mask 0: the roll rate sent with a level attitude is flown between attitude cycles and holds
    # the vehicle off level (2.8 degrees measured); rates ignored (type_mask 7) it stays level.
    fw_off, prof_off = firmware["type_mask_0_roll_rate"]["mean_deg"], profile["type_mask_0_roll_rate"]["mean_deg"]
    assert fw_off > 1.5 and 0.65 * fw_off <= prof_off <= 1.35 * fw_off, (fw_off, prof_off)
    assert abs(firmware["type_mask_7"]["mean_deg"]) < 0.5 and abs(profile["type_mask_7"]["mean_deg"]) < 0.5
    # The loss: to Return ("Failsafe activated") about COM_OF_LOSS_T after the last setpoint. (In one
    # CI run, the second of five at 86baf85 on 2026-12-24, the firmware took Altitude, 0x20000,
    # instead, leaving OFFBOARD 1.4 s after the last setpoint; why is not known yet. PX4 takes
    # Altitude there only with a manual-control input present and the position not flyable
    # (Failsafe::checkModeFallback), so the message holds the firmware's own words, its modes and
    # its SYS_STATUS remote-control and position bits, for the next time.) ...
    assert firmware["health"], "no SYS_STATUS from the firmware: the loss could not be explained"
    assert profile["mode_in_loss"] == firmware["mode_in_loss"] != OFFBOARD_MODE, (
        firmware["modes_in_loss"], firmware["texts_in_loss"], firmware["health"])
    assert abs(profile["offboard_left_after_s"] - firmware["failsafe_text_after_s"]) < 0.2
    # ... and back to OFFBOARD by itself when setpoints come again (the firmware's HEARTBEAT, once a
    # second, bounds when; the profile must be back by then).
    assert firmware["offboard_back_after_s"] is not None and profile["offboard_back_after_s"] is not None
    assert profile["offboard_back_after_s"] <= firmware["offboard_back_after_s"] + 0.05
