"""Real-time SITL over loopback: the demo flown several times, beside what the machine itself allows.

Prints, in one run and side by side:
- the baseline of this machine: a bare Python loop that only keeps a 200 Hz
  schedule (no work at all), by sleeping and by busy-waiting, its lateness and the
  share of 5 ms periods it misses (a busy-waiting loop misses one only when the
  virtual machine takes its CPU away);
- for each real-time demo (plant and ground controller as separate processes,
  MAVLink/UDP and Zenoh on loopback, n = 3, 200 Hz): payload RMS over the last
  10 s, loop latency (state time to setpoint arrival at the plant) p50/p99/max,
  missed control periods, controller compute time;
- medians over the runs;
- the ratios issue 13 asks this shared machine to show: latency p50 over that of a bare
  two-process UDP + Zenoh echo (``bench.echo_baseline``, target <= 3x), and missed periods over
  the bare busy-waiting loop's (target <= 1.5x), both baselines measured in the same run.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from bench.echo_baseline import measure as echo_baseline
from gcs.demo import DemoConfig, run_demo
from protocol.system import load_system


def bare_loop_baseline(seconds: float = 10.0, period_s: float = 0.005, spin: bool = False) -> dict:
    """Lateness of a loop that does nothing but keep a ``period_s`` schedule: by sleeping, or (``spin``)
    by reading the clock until each period starts, which never gives up the CPU of its own accord."""
    late = []
    next_t = time.monotonic()
    for _ in range(int(seconds / period_s)):
        next_t += period_s
        if spin:
            while time.monotonic() < next_t:
                pass
        else:
            delay = next_t - time.monotonic()
            if delay > 0:
                time.sleep(delay)
        late.append((time.monotonic() - next_t) * 1e3)
    a = np.array(late)
    return {"lateness_p50_ms": float(np.percentile(a, 50)), "lateness_p99_ms": float(np.percentile(a, 99)),
            "lateness_max_ms": float(a.max()), "missed_periods": int((a > period_s * 1e3).sum()), "periods": len(a)}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--runs", type=int, default=3)
    parser.add_argument("--duration", type=float, default=20.0)
    parser.add_argument("--out", type=Path, default=Path("bench/results/realtime"))
    args = parser.parse_args(argv)
    system = load_system("lee2014")
    base = bare_loop_baseline()
    spin = bare_loop_baseline(spin=True)
    for name, b in (("sleep", base), ("busy-wait", spin)):
        print(f"machine baseline, bare 200 Hz {name} loop for 10 s: lateness p50 {b['lateness_p50_ms']:.3f} ms, "
              f"p99 {b['lateness_p99_ms']:.2f} ms, max {b['lateness_max_ms']:.1f} ms, "
              f"{b['missed_periods']} of {b['periods']} periods missed")
    echo = echo_baseline()
    print(f"machine baseline, bare two-process UDP + Zenoh echo at 200 Hz for 10 s: latency p50 {echo['p50_ms']:.3f} ms, "
          f"p99 {echo['p99_ms']:.2f} ms, max {echo['max_ms']:.1f} ms ({echo['replies']} of {echo['expected']} replies)")
    rows = []
    for k in range(args.runs):
        s = run_demo(DemoConfig(system=system, duration_s=args.duration, out=args.out / f"run{k}", plots=False,
                                record_mcap=False,
                                progress=False))
        lat = s["loop_latency_ms"]
        # the control periods of the whole flight, the return to the stand and the hold included
        plant = json.loads((args.out / f"run{k}" / "plant_stats.json").read_text())
        periods = int(round((plant["flight_ended_s"] - plant["flight_started_s"]) * 200))
        rows.append(dict(rms_mm=1e3 * s["payload_position_rms_m"], p50=lat["p50"], p99=lat["p99"], max=lat["max"],
                         missed=s["missed_control_periods"], periods=periods, compute_p50=s["compute_ms"]["p50"],
                         outcome=s["outcome"]))
    print("| run | payload RMS last 10 s (mm) | latency p50 (ms) | p99 (ms) | max (ms) | missed periods | GCS compute p50 (ms) |")
    print("|---:|---:|---:|---:|---:|---:|---:|")
    for k, r in enumerate(rows):
        print(f"| {k} | {r['rms_mm']:.3f} | {r['p50']:.2f} | {r['p99']:.2f} | {r['max']:.0f} | "
              f"{r['missed']} of {r['periods']} | {r['compute_p50']:.2f} |")
    med = {key: float(np.median([r[key] for r in rows])) for key in ("rms_mm", "p50", "p99", "max", "missed", "compute_p50")}
    print(f"| median | {med['rms_mm']:.3f} | {med['p50']:.2f} | {med['p99']:.2f} | {med['max']:.0f} | "
          f"{med['missed']:.0f} | {med['compute_p50']:.2f} |")
    print("targets: RMS <= 5 mm, p50 <= 1 ms, p99 <= 3 ms, no missed periods")
    latency_ratio = med["p50"] / echo["p50_ms"]
    # per 5000 periods, so that flights and the 10 s baseline loop compare; one missed period floors the baseline
    missed_rate = med["missed"] / float(np.median([r["periods"] for r in rows])) * 5000
    spin_rate = max(spin["missed_periods"], 1) / spin["periods"] * 5000
    print(f"ratios: latency p50 {med['p50']:.2f} ms over the echo's {echo['p50_ms']:.3f} ms = {latency_ratio:.1f}x "
          f"(target <= 3x); missed periods {missed_rate:.1f} per 5000 over the busy-waiting loop's "
          f"{spin_rate:.1f} (at least 1 counted) = {missed_rate / spin_rate:.1f}x (target <= 1.5x)")
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "realtime.json").write_text(json.dumps({"baseline": base, "baseline_busy_wait": spin, "echo": echo,
                                                        "runs": rows, "median": med,
                                                        "latency_over_echo": latency_ratio,
                                                        "missed_over_busy_wait": missed_rate / spin_rate}, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
