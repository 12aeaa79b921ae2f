"""The largest n that holds 100 Hz and 200 Hz control in real time on this machine.

For each size (``lee2014``, ``lee2014_n6``, ``lee2014_n12``, ``lee2014_n24``) and rate, one real-time
figure-eight (``gcs demo``, 20 s, from its start at rest; the plant's telemetry and the ground
controller at that rate, the plant's physics at 1 kHz), beside the machine's own baseline in the
same run: a bare busy-waiting loop at that rate (``bench.realtime.bare_loop_baseline``), whose
missed periods are the virtual machine taking its CPU away.

A size **holds** a rate when the flight lands, at most 1 % of its control periods go without a
setpoint (``missed_control_periods``: a tick whose state no setpoint answered before the next),
and the loop latency p99 is under one period. ``python -m bench.realtime_scale [--sizes ...]
[--rates ...]``.
"""

from __future__ import annotations

import argparse
import json
import tempfile
from pathlib import Path

from gcs.demo import DemoConfig, run_demo
from protocol.system import load_system

from .realtime import bare_loop_baseline

SYSTEMS = {3: "lee2014", 6: "lee2014_n6", 12: "lee2014_n12", 24: "lee2014_n24"}
START = (0.0, 4.2, -0.5)
MISSED_LIMIT = 0.01  # share of the control periods


def fly(n: int, rate_hz: float, out: Path) -> dict:
    name = SYSTEMS[n]
    s = run_demo(DemoConfig(system=load_system(name), system_name=name, duration_s=20.0, control_rate_hz=rate_hz,
                            record_mcap=False,
                            out=out, plots=False, progress=False, initial_position=START))
    plant = json.loads((out / "plant_stats.json").read_text())
    periods = int(round((plant["flight_ended_s"] - plant["flight_started_s"]) * rate_hz)) if plant.get("flight_ended_s") else 0
    missed = s.get("missed_control_periods") or 0
    # A flight that crashed or never finished its trajectory has no RMS, and may have no latency
    # figures: it is a row that does not hold, not the end of the benchmark.
    nan = float("nan")
    lat = s.get("loop_latency_ms") or {"p50": nan, "p99": nan}
    rms = s.get("payload_position_rms_m")
    holds = (s["outcome"] == "landed" and periods > 0 and missed <= MISSED_LIMIT * periods
             and lat["p99"] < 1000.0 / rate_hz)
    return {"n": n, "rate_hz": rate_hz, "outcome": s["outcome"], "rms_mm": nan if rms is None else 1e3 * rms,
            "latency_p50_ms": lat["p50"], "latency_p99_ms": lat["p99"], "missed": missed, "periods": periods,
            "compute_p50_ms": (s.get("compute_ms") or {}).get("p50", nan), "holds": holds}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--sizes", type=int, nargs="+", default=sorted(SYSTEMS), choices=sorted(SYSTEMS))
    parser.add_argument("--rates", type=float, nargs="+", default=[100.0, 200.0])
    parser.add_argument("--out", type=Path, default=Path("bench/results"))
    args = parser.parse_args(argv)
    baselines = {rate: bare_loop_baseline(period_s=1.0 / rate, spin=True) for rate in args.rates}
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for rate in args.rates:
            for n in args.sizes:
                rows.append(fly(n, rate, Path(tmp) / f"n{n}_{rate:g}"))
                r = rows[-1]
                print(f"n = {n} at {rate:g} Hz: {r['outcome']}, {r['missed']} of {r['periods']} periods missed, "
                      f"latency p99 {r['latency_p99_ms']:.2f} ms: {'holds' if r['holds'] else 'does not hold'}",
                      flush=True)
    lines = ["Real time, one figure-eight per size and rate; baseline in the same run: a bare busy-waiting loop "
             "for 10 s at each rate",
             "", "| rate | baseline: periods missed | n | outcome | payload RMS (mm) | latency p50 / p99 (ms) | "
             "periods missed | GCS compute p50 (ms) | holds |", "|---:|---:|---:|---|---:|---:|---:|---:|---|"]
    for r in rows:
        b = baselines[r["rate_hz"]]
        lines.append(f"| {r['rate_hz']:g} Hz | {b['missed_periods']} of {b['periods']} | {r['n']} | {r['outcome']} | "
                     f"{r['rms_mm']:.3f} | {r['latency_p50_ms']:.2f} / {r['latency_p99_ms']:.2f} | "
                     f"{r['missed']} of {r['periods']} | {r['compute_p50_ms']:.2f} | {'yes' if r['holds'] else 'no'} |")
    for rate in args.rates:
        held = [r["n"] for r in rows if r["rate_hz"] == rate and r["holds"]]
        lines.append(f"\nlargest n holding {rate:g} Hz: {max(held) if held else 'none'}")
    text = "\n".join(lines)
    print(text)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "realtime_scale.md").write_text(text + "\n")
    (args.out / "realtime_scale.json").write_text(json.dumps({"baselines": baselines, "rows": rows}, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
