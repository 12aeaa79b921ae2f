"""The attitude step responses figure of ``docs/autopilot_profiles.md`` (``make bench``).

20 degree roll and 90 degree yaw steps of: the real ArduCopter and PX4 SITL with their own
vehicles, the ``ardupilot`` and ``px4`` profiles on those same vehicles, and the three profiles
on the lee2014 vehicle (with its share of the payload's weight) as they ship. Prints the step
metrics as a markdown table and writes ``docs/figures/attitude_steps.png``.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from sitl_plant.firmware import ARDUCOPTER, PX4_DIR

from .firmware_steps import ROLL_STEP_DEG, YAW_STEP_DEG, ardupilot_steps, px4_steps, recording_metrics
from .profile_steps import AP_SITL_QUAD, PAPER_VEHICLE, PX4_SIH_QUAD, copter_parm_overrides, profile_steps

# A PX4 integrator maps its allocator onto the lee2014 vehicle's ESCs and propellers (the airframe's
# spin range 0.15..0.95 and thrust curve 0.65); with PX4's defaults it could not hover on them.
PX4_ON_PAPER_VEHICLE = {"THR_MDL_FAC": 0.65, "PWM_MAIN_MIN": 1150, "PWM_MAIN_MAX": 1950}


def recordings() -> dict:
    paper_hover = PAPER_VEHICLE.mass_kg * PAPER_VEHICLE.gravity_mps2 / PAPER_VEHICLE.airframe.max_thrust_n
    runs = {}
    if ARDUCOPTER.exists():
        runs["ArduCopter SITL, its quad"] = ardupilot_steps(speedup=5)
    runs["ardupilot profile, same quad"] = profile_steps("ardupilot", AP_SITL_QUAD, copter_parm_overrides())
    if (PX4_DIR / "bin" / "px4").exists():
        runs["PX4 SITL, its SIH quad"] = px4_steps()
    runs["px4 profile, same quad"] = profile_steps("px4", PX4_SIH_QUAD)
    runs["ideal, lee2014 vehicle"] = profile_steps("ideal", PAPER_VEHICLE, hover_thrust=paper_hover)
    runs["ardupilot defaults, lee2014 vehicle"] = profile_steps("ardupilot", PAPER_VEHICLE)
    runs["px4 defaults, lee2014 vehicle"] = profile_steps("px4", PAPER_VEHICLE, PX4_ON_PAPER_VEHICLE,
                                                          hover_thrust=paper_hover)
    return runs


def table(runs: dict) -> str:
    lines = ["| run | roll rise (s) | roll to 63 % (s) | roll overshoot | yaw rise (s) | yaw to 63 % (s) | yaw overshoot |",
             "|---|---:|---:|---:|---:|---:|---:|"]
    for name, rec in runs.items():
        m = recording_metrics(rec)
        r, y = m["roll"], m["yaw"]
        lines.append(f"| {name} | {r['rise_s']:.3f} | {r['t63_s']:.3f} | {r['overshoot_pct']:.1f} % | "
                     f"{y['rise_s']:.3f} | {y['t63_s']:.3f} | {y['overshoot_pct']:.1f} % |")
    return "\n".join(lines)


def plot(runs: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(12, 4.5))
    styles = {"ArduCopter SITL, its quad": ("tab:blue", "-"), "ardupilot profile, same quad": ("tab:blue", "--"),
              "PX4 SITL, its SIH quad": ("tab:orange", "-"), "px4 profile, same quad": ("tab:orange", "--"),
              "ideal, lee2014 vehicle": ("black", ":"), "ardupilot defaults, lee2014 vehicle": ("tab:cyan", "-."),
              "px4 defaults, lee2014 vehicle": ("tab:red", "-.")}
    for name, rec in runs.items():
        t, e = rec.arrays()
        color, line = styles[name]
        for ax, axis, step, target in ((axes[0], 0, "roll", ROLL_STEP_DEG), (axes[1], 2, "yaw", YAW_STEP_DEG)):
            t0 = rec.steps[step]
            sel = (t >= t0 - 0.1) & (t <= t0 + 2.0)
            angle = np.unwrap(e[:, axis])
            start = angle[np.searchsorted(t, t0)]
            ax.plot(t[sel] - t0, np.degrees(angle[sel] - start), color=color, linestyle=line, label=name)
    for ax, title, target in ((axes[0], f"{ROLL_STEP_DEG:g} deg roll step", ROLL_STEP_DEG),
                              (axes[1], f"{YAW_STEP_DEG:g} deg yaw step", YAW_STEP_DEG)):
        ax.axhline(target, color="grey", linewidth=0.5)
        ax.axhline(0.632 * target, color="grey", linewidth=0.5, linestyle=":")
        ax.set_title(title)
        ax.set_xlabel("time from the step (s)")
        ax.set_ylabel("angle (deg)")
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=7)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--out", type=Path, default=Path("bench/results"))
    args = parser.parse_args(argv)
    runs = recordings()
    text = table(runs)
    print(text)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "attitude_steps.md").write_text(text + "\n")
    (args.out / "attitude_steps.json").write_text(json.dumps({k: recording_metrics(v) for k, v in runs.items()},
                                                             indent=1))
    plot(runs, args.out / "attitude_steps.png")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
