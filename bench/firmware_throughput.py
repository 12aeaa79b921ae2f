"""Lockstep throughput with real firmware in the loop, n = 3, beside the emulated plant, in one run.

Every configuration flies ``bench.firmware_hover`` (take-off with the payload, 6 s of hover, the
ground-station script answering every payload sample) in lockstep, three times; printed are the
medians of simulated seconds per wall second over the flight and over the set-up before it
(boot, arming, spool-up: the plant runs as fast as the script answers), and of the plant's
physics step (which for firmware includes every instance's exchange):

* ``firmware ardupilot`` / ``firmware px4``: ``sitl-plant --firmware`` (3 ArduCopter / PX4 SITL);
* ``emulated ideal``: the paper's attitude law (the plant with no firmware at all);
* ``emulated px4``: the px4 profile, given the parameters the firmware gets (``lee2014`` with
  ``sitl_plant.firmware.tuning``'s values per vehicle), since at PX4's defaults it cannot hover
  this vehicle.

The emulated ``ardupilot`` profile is not in the table: with this script it drops the payload onto
the ground 0.35 s after the stand lets go, where the real ArduCopter sags 1 cm and climbs
(docs/firmware_in_the_loop.md).

``python -m bench.firmware_throughput [--runs N]``.
"""

from __future__ import annotations

import argparse
import re
import statistics
import tempfile
from importlib import resources
from pathlib import Path

import numpy as np

from protocol.system import load_system
from sitl_plant.firmware import tuning

from .firmware_hover import fly_hover

CONFIGS = (("firmware ardupilot", dict(firmware="ardupilot")), ("firmware px4", dict(firmware="px4")),
           ("emulated ideal", dict(firmware=None, emulated="ideal")),
           ("emulated px4", dict(firmware=None, emulated="px4", tuned=True)))


def tuned_system_file(directory: Path) -> Path:
    """lee2014 with each vehicle's [px4] table holding what ``sitl-plant --firmware px4`` gives its PX4."""
    system = load_system("lee2014")
    text = (resources.files("protocol.systems") / "lee2014.toml").read_text()
    head, *vehicles = text.split("[[vehicle]]")
    hover = tuning.hover_thrust_fraction(system)
    blocks = []
    for i, block in enumerate(vehicles):
        frame = system.airframes[i]
        k = tuning.px4_gain_scale(frame, np.diag(system.vehicle_inertia[i]))
        span = 1000.0 * (frame.rotor_spin_max - frame.rotor_spin_min)
        params = {"THR_MDL_FAC": frame.rotor_thrust_expo, "MPC_THR_HOVER": round(float(hover[i]), 4),
                  "MC_ROLLRATE_K": round(float(k[0]), 4), "MC_PITCHRATE_K": round(float(k[1]), 4),
                  "MC_YAWRATE_K": round(float(k[2]), 4),
                  # the ESC range the plant maps the firmware's outputs onto
                  "PWM_MAIN_MIN": 1000.0 + 1000.0 * frame.rotor_spin_min, "PWM_MAIN_MAX": 1000.0 + 1000.0 * frame.rotor_spin_min + span}
        blocks.append("[[vehicle]]" + block.rstrip() + "\n[vehicle.px4]\n" + "\n".join(f"{n} = {v}" for n, v in params.items()) + "\n\n")
    path = directory / "lee2014_px4_tuned.toml"
    path.write_text(re.sub(r'name = "lee2014"', 'name = "lee2014_px4_tuned"', head) + "".join(blocks))
    return path


def measure(runs: int = 3) -> dict:
    out = {}
    with tempfile.TemporaryDirectory() as d:
        system_file = tuned_system_file(Path(d))
        for name, kw in CONFIGS:
            system_name = str(system_file) if kw.get("tuned") else "lee2014"
            out[name] = [_one(kw, system_name) for _ in range(runs)]
    return out


def _one(kw: dict, system_name: str) -> dict:
    run = fly_hover(kw.get("firmware"), emulated=kw.get("emulated"), system_name=system_name)
    s = run.summary()
    step = run.stats.get("physics_step_ms", {})
    return {"outcome": s["outcome"], "flight_s": s["flight_s"], "flight_sim_per_wall": s.get("sim_per_wall"),
            "setup_sim_per_wall": s.get("held_sim_per_wall"), "step_p50_ms": step.get("p50")}


def _flown(runs) -> str:
    return ", ".join(f"{r['flight_s']:.2f}" for r in runs)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m bench.firmware_throughput", description=__doc__.split("\n\n")[0])
    p.add_argument("--runs", type=int, default=3)
    args = p.parse_args(argv)
    results = measure(args.runs)
    print(f"lockstep, n = 3, medians of {args.runs} runs (simulated s per wall s)")
    print(f"{'configuration':22s} {'flight':>8s} {'set-up':>8s} {'step p50':>9s}  s flown of each run")
    for name, runs in results.items():
        med = lambda key: statistics.median(r[key] for r in runs if r[key] is not None) if any(r[key] for r in runs) else float("nan")
        print(f"{name:22s} {med('flight_sim_per_wall'):8.2f} {med('setup_sim_per_wall'):8.2f} "
              f"{med('step_p50_ms'):7.3f}ms  {_flown(runs)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
