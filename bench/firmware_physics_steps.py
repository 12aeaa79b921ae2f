"""The real firmwares' attitude step responses through *our* physics, with the parameters the plant
writes for the paper's vehicle, beside each firmware's own built-in quad.

Each row is one flight of ``bench.firmware_steps`` (climb, hover, 20 degree roll step, level,
pitch step, level, +90 degree yaw step; SET_ATTITUDE_TARGET at 50 Hz, ATTITUDE at 200 Hz):

* ``builtin``: the firmware with its own vehicle and defaults (ArduCopter ``--model quad`` with
  ``copter.parm``; PX4 ``sihsim_quadx``): what the defaults are tuned for;
* ``paper, tuned``: the firmware on our physics (ArduPilot JSON, PX4 simulator_mavlink) flying a
  lee2014 vehicle carrying its share of the payload as a free rigid body, with the parameters of
  ``sitl_plant.firmware.tuning`` (what ``sitl-plant --firmware`` passes every instance);
* ``paper, defaults``: the same with only the frame, thrust curve and hover thrust set, the rate
  gains left at the firmware's defaults.

``python -m bench.firmware_physics_steps`` prints the table (about 3 minutes).
"""

from __future__ import annotations

import json
import tempfile
from pathlib import Path

import numpy as np

from sitl_plant.firmware import tuning
from sitl_plant.firmware.processes import COPTER_PARM

from .firmware_steps import ardupilot_json_steps, ardupilot_steps, px4_mavlink_steps, px4_steps, recording_metrics
from .profile_steps import PAPER_VEHICLE


def paper_parameters(tuned: bool) -> tuple[str, str]:
    """(ArduCopter parameter file, PX4 airframe file) for the free paper vehicle."""
    v = PAPER_VEHICLE
    hover = v.mass_kg * v.gravity_mps2 / v.airframe.max_thrust_n
    inertia = np.array(v.inertia_kgm2)
    ap = tuning.ardupilot_parameters(v.airframe, inertia, hover)
    px4 = tuning.px4_airframe(v.airframe, inertia, hover, 1)
    if not tuned:  # an inertia at which the gain scale comes out 1: the firmware's default gains
        ap = tuning.ardupilot_parameters(v.airframe, inertia / tuning.ardupilot_gain_scale(v.airframe, inertia), hover)
        px4 = tuning.px4_airframe(v.airframe, inertia / tuning.px4_gain_scale(v.airframe, inertia), hover, 1)
    return ap, px4


def run() -> dict:
    out = {}
    out["ardupilot builtin"] = recording_metrics(ardupilot_steps())
    out["px4 builtin"] = recording_metrics(px4_steps())
    for tuned in (True, False):
        ap, px4 = paper_parameters(tuned)
        label = "tuned" if tuned else "defaults"
        with tempfile.TemporaryDirectory() as d:
            parm = Path(d) / "vehicle.parm"
            parm.write_text(ap)
            out[f"ardupilot paper, {label}"] = recording_metrics(ardupilot_json_steps(PAPER_VEHICLE, [COPTER_PARM, parm]))
        out[f"px4 paper, {label}"] = recording_metrics(px4_mavlink_steps(PAPER_VEHICLE, px4))
    return out


def table(results: dict) -> str:
    lines = ["| firmware, vehicle | roll 10-90 % | roll t63 | roll overshoot | yaw 10-90 % | yaw t63 | yaw overshoot |",
             "|---|---|---|---|---|---|---|"]
    for name, m in results.items():
        r, y = m["roll"], m["yaw"]
        lines.append(f"| {name} | {r['rise_s']:.3f} s | {r['t63_s']:.3f} s | {r['overshoot_pct']:.1f} % | "
                     f"{y['rise_s']:.3f} s | {y['t63_s']:.3f} s | {y['overshoot_pct']:.1f} % |")
    return "\n".join(lines)


if __name__ == "__main__":
    results = run()
    print(table(results))
    print(json.dumps(results, indent=1))
