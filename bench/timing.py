"""Control-law and plant-step time per cycle for n = 3 ... 48 vehicles (``make bench``).

Prints medians over repeated runs, side by side: the controller as flown (the
compiled kernel of :mod:`gcs.control_kernel`), the same law in vectorized numpy
(its readable reference), the per-vehicle-loop implementation, and the plant's
RKMK4 step.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from bench.naive_controller import PerVehicleController
from bench.systems import ring_system
from gcs.control import Controller
from gcs.trajectory import figure_eight
from sitl_plant.autopilots.ideal_law import AttitudeSetpoint, attitude_moment
from sitl_plant.integrator import CompiledPlant, step

SIZES = (3, 6, 12, 24, 48)


def _median_us(fn, repeats: int, calls: int) -> float:
    fn()  # warm caches
    samples = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        for _ in range(calls):
            fn()
        samples.append((time.perf_counter() - t0) / calls * 1e6)
    return float(np.median(samples))


def measure(sizes=SIZES, repeats: int = 7, calls: int = 100) -> list[dict]:
    rows = []
    trajectory = figure_eight()
    for n in sizes:
        system = ring_system(n)
        ctrl = Controller(system)
        ctrl_numpy = Controller(system, backend="numpy")
        naive = PerVehicleController(system)
        plant = CompiledPlant(system)
        ref = trajectory.at(3.0)
        state = ctrl.reference_state(ref)
        cmd = ctrl.update(3.0, state, ref)
        setpoint = AttitudeSetpoint(cmd.attitude, cmd.body_rate, cmd.thrust / system.max_thrust)
        moment = attitude_moment(system, state, setpoint)
        rows.append(dict(
            n=n,
            control_us=_median_us(lambda: ctrl.update(3.0, state, ref), repeats, calls),
            numpy_us=_median_us(lambda: ctrl_numpy.update(3.0, state, ref), repeats, calls),
            per_vehicle_loop_us=_median_us(lambda: naive.update(3.0, state, ref), repeats, calls),
            reference_sample_us=_median_us(lambda: trajectory.at(3.0), repeats, calls),
            autopilot_us=_median_us(lambda: attitude_moment(system, state, setpoint), repeats, calls),
            plant_step_us=_median_us(lambda: plant.step(state, cmd.thrust, moment, 1e-3), repeats, calls),
            plant_step_numpy_us=_median_us(lambda: step(system, state, cmd.thrust, moment, 1e-3), repeats, calls),
        ))
    return rows


def format_table(rows: list[dict]) -> str:
    lines = [
        "| n | control law, compiled (us) | same, numpy (us) | per-vehicle loop (us) | numpy / compiled "
        "| loop / compiled | plant step, compiled (us) | same, numpy (us) | autopilot (us) | reference sample (us) |",
        "|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for r in rows:
        lines.append(
            f"| {r['n']} | {r['control_us']:.0f} | {r['numpy_us']:.0f} | {r['per_vehicle_loop_us']:.0f} | "
            f"{r['numpy_us'] / r['control_us']:.1f} | {r['per_vehicle_loop_us'] / r['control_us']:.1f} | "
            f"{r['plant_step_us']:.0f} | {r['plant_step_numpy_us']:.0f} | "
            f"{r['autopilot_us']:.0f} | {r['reference_sample_us']:.0f} |"
        )
    return "\n".join(lines)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--repeats", type=int, default=7)
    parser.add_argument("--calls", type=int, default=100)
    parser.add_argument("--out", type=Path, default=Path("bench/results"))
    args = parser.parse_args(argv)
    rows = measure(repeats=args.repeats, calls=args.calls)
    table = format_table(rows)
    print(f"Per-cycle times, median of {args.repeats} runs of {args.calls} calls:\n{table}")
    base = rows[0]
    for r in rows[1:]:
        print(f"n={r['n']:>2}: control x{r['control_us'] / base['control_us']:.2f}, "
              f"plant x{r['plant_step_us'] / base['plant_step_us']:.2f} for x{r['n'] / base['n']:.0f} vehicles")
    ns = np.array([r["n"] for r in rows], dtype=float)
    for key, label in (("control_us", "control law, compiled"), ("plant_step_us", "plant step, compiled")):
        cost = np.array([r[key] for r in rows])
        slope, intercept = np.polyfit(ns, cost, 1)
        worst = np.max(np.abs(intercept + slope * ns - cost) / cost)
        print(f"{label}: {intercept:.1f} us + {slope:.2f} us per vehicle (linear fit, worst residual "
              f"{100 * worst:.0f} %)")
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "timing.json").write_text(json.dumps(rows, indent=2))
    (args.out / "timing.md").write_text(table + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
