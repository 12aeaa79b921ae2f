"""The paper's numerical example: table of tracking errors and the figures of its Fig. 2 and Fig. 3.

Runs the figure-eight from the paper's initial conditions (plant 1 kHz,
controller 200 Hz, zero-order hold) three times: with the derivatives of q_id
along the closed loop (the default), along the reference only, and set to zero.
Errors over t in [10, 20] s against the targets of the issue.

Then the figure-eight over the wire in lockstep, one flight per autopilot profile (``ideal``,
``ardupilot``, ``px4`` and a mixed fleet, ``bench.wire_flights``), one after another: a second
table with each profile's figures beside the floor and goal of issue 11, written to
``profiles_table.md`` and ``profiles_summary.json``, the run folders under ``wire/<profile>/``.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

from bench import wire_flights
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
    parser.add_argument("--profiles", nargs="*", default=list(wire_flights.PROFILE_KEYS),
                        choices=wire_flights.PROFILE_KEYS,
                        help="over-the-wire flights, about a minute each (none: the in-process table only)")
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
    if args.profiles:
        fly_profiles(args.profiles, args.out)
    return 0


def fly_profiles(keys, out: Path) -> list[dict]:
    """The figure-eight over the wire in lockstep per profile, one after another (each flight is
    a plant and a ground controller busy on the two cores); the table printed and written."""
    rows = []
    for key in keys:
        p = wire_flights.profile(key)
        print(f"over the wire, lockstep: {p.label()} ...", flush=True)
        try:
            r = wire_flights.fly(p, out / "wire" / key)
        except Exception as exc:  # a flight that could not start is a row of the table, not the end of the bench
            r = wire_flights.row(p, {"outcome": f"error ({type(exc).__name__}: {exc})"}, None)
        print(f"  {r['outcome']}" + ("" if r["wall_s"] is None else f", {r['wall_s']:.0f} s wall"), flush=True)
        rows.append(r)
    table = wire_flights.format_table(rows)
    print(f"Per profile, over the wire in lockstep from the figure-eight's start at rest "
          f"(--initial-position 0 4.2 -0.5), errors over t in [10, 20] s:\n{table}")
    (out / "profiles_table.md").write_text(table + "\n")
    (out / "profiles_summary.json").write_text(json.dumps(rows, indent=2))
    missed = [r["profile"] for r in rows if not r["meets_floor"]]
    if missed:
        print(f"not within the issue's floor (landed, RMS at most the floor, tensions positive): {', '.join(missed)}")
    return rows


if __name__ == "__main__":
    raise SystemExit(main())
