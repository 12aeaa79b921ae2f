"""The paper's numerical example: table of tracking errors and the figures of its Fig. 2 and Fig. 3.

Runs the figure-eight from the paper's initial conditions (plant 1 kHz,
controller 200 Hz, zero-order hold) three times: with the derivatives of q_id
along the closed loop (the default), along the reference only, and set to zero.
Errors over t in [10, 20] s against the targets of the issue.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

from bench.closed_loop import paper_initial_state, simulate
from gcs.metrics import FlightLog, tracking_errors
from gcs.trajectory import figure_eight
from protocol.system import load_system

VARIANTS = ("closed_loop", "reference", "zero")
TARGETS = {
    "payload_position_rms_m": 2e-3,
    "payload_attitude_error_max": 1e-5,
    "link_direction_error_max": 1e-4,
    "vehicle_attitude_error_max": 1e-3,
}


def run_variant(args) -> dict:
    feedforward, duration, out = args
    system = load_system("lee2014")
    result = simulate(system, figure_eight(), paper_initial_state(system), duration, feedforward=feedforward)
    log = result.log
    errors = tracking_errors(log, 10.0, duration).as_dict()
    errors["min_tension_after_2s_n"] = float(log.tension[log.t >= 2.0].min())
    errors["thrust_saturated_cycles"] = result.saturated_cycles
    errors["slack_command_cycles"] = result.slack_command_cycles
    log.save_npz(out / f"paper_{feedforward}.npz")
    return {"feedforward": feedforward, **errors}


def format_table(rows: list[dict]) -> str:
    head = ("| q_id derivatives | position RMS (m) | max Psi_0 | max Psi_q | max Psi_i | min tension after 2 s (N) |\n"
            "|---|---:|---:|---:|---:|---:|")
    lines = [head, "| **target** | <= 2e-3 | <= 1e-5 | <= 1e-4 | <= 1e-3 | > 0 |"]
    for r in rows:
        lines.append(
            f"| {r['feedforward']} | {r['payload_position_rms_m']:.2e} | {r['payload_attitude_error_max']:.2e} | "
            f"{r['link_direction_error_max']:.2e} | {r['vehicle_attitude_error_max']:.2e} | {r['min_tension_after_2s_n']:.2f} |"
        )
    return "\n".join(lines)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--out", type=Path, default=Path("bench/results"), help="folder for the table, logs, figures")
    parser.add_argument("--duration", type=float, default=20.0, help="seconds of flight (>= 10)")
    parser.add_argument("--variants", nargs="+", default=list(VARIANTS), choices=VARIANTS)
    args = parser.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    ctx = multiprocessing.get_context("spawn")
    with ProcessPoolExecutor(max_workers=2, mp_context=ctx) as pool:
        rows = list(pool.map(run_variant, [(v, args.duration, args.out) for v in args.variants]))
    table = format_table(rows)
    print(f"Paper example, errors over t in [10, {args.duration:g}] s:\n{table}")
    (args.out / "paper_table.md").write_text(table + "\n")
    (args.out / "paper_summary.json").write_text(json.dumps(rows, indent=2))
    from gcs.plots import plot_errors, plot_views

    system = load_system("lee2014")
    for variant in args.variants:
        log = FlightLog.load_npz(args.out / f"paper_{variant}.npz")
        plot_errors(system, log, args.out / f"fig3_errors_{variant}.png")
        plot_views(system, log, args.out / f"fig2_views_{variant}.png")
    print(f"figures and logs in {args.out}/")
    failed = [r["feedforward"] for r in rows if r["feedforward"] == "closed_loop"
              and any(r[k] > v for k, v in TARGETS.items())]
    if failed:
        print("the default controller misses a target (see table)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
