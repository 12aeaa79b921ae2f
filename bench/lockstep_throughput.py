"""Lockstep throughput at scale: simulated seconds per wall second for the figure-eight, n = 3 ... 24.

Each size flies the packaged system (``lee2014``, ``lee2014_n6``, ``lee2014_n12``, ``lee2014_n24``)
with ``gcs demo --lockstep --duration 20`` from Python (``gcs.demo.run_demo``: the plant a separate
process, MAVLink and Zenoh between them), ``--runs`` times one after the other. Printed, medians
over the runs:

* **flight**: the plant's simulated seconds from the stand letting go to the landing over the wall
  seconds they took (``plant_stats.json``: ``flight_ended_s - flight_started_s`` over
  ``flight_wall_s``). In lockstep this is one MAVLink + Zenoh round trip, a control cycle and the
  plant's tick per control period.
* **start-up included**: the same simulated seconds over the whole ``run_demo`` (the plant's
  start, the set-up, the held phase on the stand, which runs in real time, and the end).
* the ground controller's compute per cycle and the plant's physics step, from the same runs.

Beside them, in the same run, the baseline of this machine: the same flight's control law and plant
step computed back to back in one process with no MAVLink or Zenoh (``bench.closed_loop``, n = 3),
which bounds what any wire could reach. Issue 13's targets: >= 10x real time at n = 3, >= 3x at
n = 24 (``python -m bench.lockstep_throughput [--runs N] [--sizes 3 6 12 24]``).
"""

from __future__ import annotations

import argparse
import json
import statistics
import tempfile
import time
from pathlib import Path

from gcs.demo import DemoConfig, run_demo
from protocol.system import load_system

from gcs.trajectory import figure_eight
from protocol.state import resting_state

from .closed_loop import simulate

SYSTEMS = {3: "lee2014", 6: "lee2014_n6", 12: "lee2014_n12", 24: "lee2014_n24"}
START = (0.0, 4.2, -0.5)  # the figure-eight's own start, at rest (NED m), as bench.wire_flights
DURATION_S = 20.0


def fly(n: int, out: Path) -> dict:
    """One lockstep figure-eight of the n-vehicle system; its throughput figures."""
    name = SYSTEMS[n]
    started = time.monotonic()
    summary = run_demo(DemoConfig(system=load_system(name), system_name=name, duration_s=DURATION_S, lockstep=True,
                                  record_mcap=False,
                                  out=out, plots=False, progress=False, initial_position=START))
    wall = time.monotonic() - started
    plant = json.loads((out / "plant_stats.json").read_text())
    simulated = plant["flight_ended_s"] - plant["flight_started_s"]
    return {"n": n, "outcome": summary["outcome"], "flight_sim_s": simulated, "flight_wall_s": plant["flight_wall_s"],
            "flight_x": simulated / plant["flight_wall_s"], "run_wall_s": wall, "run_x": simulated / wall,
            "compute_p50_ms": summary["compute_ms"]["p50"], "physics_step_p50_ms": plant["physics_step_ms"]["p50"]}


def in_process_baseline() -> dict:
    """The flight's law and plant step with nothing between them (bench.closed_loop), n = 3."""
    system = load_system("lee2014")
    simulate(system, figure_eight(), resting_state(system.n, x0=START), 1.0, feedforward="closed_loop")  # compiled
    started = time.monotonic()
    simulate(system, figure_eight(), resting_state(system.n, x0=START), DURATION_S, feedforward="closed_loop")
    wall = time.monotonic() - started
    return {"sim_s": DURATION_S, "wall_s": wall, "x": DURATION_S / wall}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--runs", type=int, default=3)
    parser.add_argument("--sizes", type=int, nargs="+", default=sorted(SYSTEMS), choices=sorted(SYSTEMS))
    parser.add_argument("--out", type=Path, default=Path("bench/results"))
    args = parser.parse_args(argv)
    baseline = in_process_baseline()
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for n in args.sizes:
            runs = [fly(n, Path(tmp) / f"n{n}_{k}") for k in range(args.runs)]
            row = {"n": n, "outcomes": [r["outcome"] for r in runs]}
            for key in ("flight_x", "run_x", "flight_sim_s", "flight_wall_s", "run_wall_s", "compute_p50_ms",
                        "physics_step_p50_ms"):
                row[key] = statistics.median(r[key] for r in runs)
            rows.append(row)
            print(f"n = {n}: {row['flight_x']:.2f}x real time in flight, {row['run_x']:.2f}x start-up included "
                  f"({row['outcomes']})", flush=True)
    lines = [
        f"Lockstep figure-eight ({DURATION_S:g} s, return and landing included), medians of {args.runs} runs; "
        f"baseline in the same run: the law and plant step in one process, n = 3, "
        f"{baseline['x']:.1f}x real time ({baseline['wall_s']:.1f} s for {baseline['sim_s']:g} s)",
        "",
        "| n | flight: sim s per wall s | start-up included | flight sim s / wall s | whole run wall s | "
        "GCS compute p50 (ms) | plant physics step p50 (ms) | target | outcomes |",
        "|---:|---:|---:|---:|---:|---:|---:|---:|---|",
    ]
    for r in rows:
        target = {3: ">= 10x", 24: ">= 3x"}.get(r["n"], "")
        lines.append(f"| {r['n']} | {r['flight_x']:.2f} | {r['run_x']:.2f} | {r['flight_sim_s']:.1f} / "
                     f"{r['flight_wall_s']:.1f} | {r['run_wall_s']:.1f} | {r['compute_p50_ms']:.2f} | "
                     f"{r['physics_step_p50_ms']:.3f} | {target} | {', '.join(r['outcomes'])} |")
    text = "\n".join(lines)
    print(text)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "lockstep_throughput.md").write_text(text + "\n")
    (args.out / "lockstep_throughput.json").write_text(json.dumps({"baseline": baseline, "rows": rows}, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
