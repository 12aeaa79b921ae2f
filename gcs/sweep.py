"""``gcs sweep``: the figure-eight over a grid of one-way delay and loss, with and without compensation.

Every cell is a lockstep demo (plant and ground controller as separate processes,
the impairment applied by the plant in simulated time), so cells are
reproducible and several run in parallel. Writes ``sweep.json`` (tracking error
per cell, the outcome, and the largest delay that stays within the threshold at
each loss rate) and ``robustness_map.png`` (one heat map per compensation setting).
"""

from __future__ import annotations

import json
import multiprocessing
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from protocol.system import load_system


@dataclass
class SweepConfig:
    system_name: str = "lee2014"
    delays_ms: tuple = (0, 20, 40, 60, 80, 100)
    losses_pct: tuple = (0, 10, 20, 30, 40, 50)
    jitter_ms: float = 0.0
    duration_s: float = 15.0
    compensation: tuple = (True, False)
    threshold_m: float = 0.05
    initial_position: tuple = (0.0, 4.2, -0.5)  # the figure-eight's start at rest
    workers: int = 2
    out: Path = Path("runs/sweep")


def _cell(args) -> dict:
    config, delay_ms, loss_pct, compensate = args
    from .demo import DemoConfig, run_demo

    system = load_system(config.system_name)
    spec = f"delay={delay_ms}ms,jitter={config.jitter_ms}ms,loss={loss_pct}%"
    out = Path(config.out) / "cells" / f"d{delay_ms}_l{loss_pct}_{'comp' if compensate else 'nocomp'}"
    try:
        summary = run_demo(DemoConfig(system=system, system_name=config.system_name, duration_s=config.duration_s,
                                      record_mcap=False,
                                      lockstep=True, out=out, plots=False, progress=False, impair=spec,
                                      initial_position=config.initial_position, compensate_s=None if compensate else 0.0))
    except Exception as exc:  # a cell that cannot run is recorded, not fatal to the sweep
        return dict(delay_ms=delay_ms, loss_pct=loss_pct, compensated=compensate, outcome=f"error: {exc}", rms_m=None)
    rms = summary.get("payload_position_rms_m")
    return dict(delay_ms=delay_ms, loss_pct=loss_pct, compensated=compensate, outcome=summary["outcome"],
                rms_m=rms if summary["outcome"] == "landed" else None)


def cell_label(outcome: str, rms_m: float | None) -> str:
    """What a cell of the map says: its RMS in cm where it landed, else how the flight ended."""
    if rms_m is not None:
        return f"{rms_m * 100:.2f}"
    if outcome.startswith("error"):
        return "no set-up"  # its set-up (arming, mode, streams) never got through: it did not fly at all
    return {"crashed": "crash"}.get(outcome, outcome)  # "held" (in the autopilots' hold), "timeout", ...


def margins(cells: list[dict], config: SweepConfig) -> dict:
    """For each compensation setting and loss rate, the largest delay whose cell and all smaller
    delays' cells landed within the threshold (None where even the smallest fails)."""
    out = {}
    for compensate in config.compensation:
        key = "with_compensation" if compensate else "without_compensation"
        out[key] = {}
        for loss in config.losses_pct:
            best = None
            for delay in sorted(config.delays_ms):
                cell = next(c for c in cells if c["delay_ms"] == delay and c["loss_pct"] == loss and c["compensated"] == compensate)
                if cell["rms_m"] is None or cell["rms_m"] > config.threshold_m:
                    break
                best = delay
            out[key][f"{loss}%"] = best
    return out


def plot_map(cells: list[dict], config: SweepConfig, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.colors import LogNorm

    fig, axes = plt.subplots(1, len(config.compensation), figsize=(6 * len(config.compensation), 5), squeeze=False)
    for ax, compensate in zip(axes[0], config.compensation):
        grid = np.full((len(config.losses_pct), len(config.delays_ms)), np.nan)
        for c in cells:
            if c["compensated"] == compensate and c["rms_m"] is not None:
                grid[config.losses_pct.index(c["loss_pct"]), config.delays_ms.index(c["delay_ms"])] = c["rms_m"]
        image = ax.imshow(np.where(np.isnan(grid), np.nan, np.maximum(grid, 1e-5)), origin="lower", cmap="viridis_r",
                          norm=LogNorm(vmin=1e-4, vmax=1.0), aspect="auto")
        for i, loss in enumerate(config.losses_pct):
            for j, delay in enumerate(config.delays_ms):
                value = grid[i, j]
                outcome = next(c["outcome"] for c in cells if c["compensated"] == compensate
                               and c["loss_pct"] == loss and c["delay_ms"] == delay)
                text = cell_label(outcome, None if np.isnan(value) else float(value))
                ax.text(j, i, text, ha="center", va="center", fontsize=8,
                        color="red" if np.isnan(value) or value > config.threshold_m else "white")
        ax.set_xticks(range(len(config.delays_ms)), [str(d) for d in config.delays_ms])
        ax.set_yticks(range(len(config.losses_pct)), [f"{p}%" for p in config.losses_pct])
        ax.set(xlabel="one-way delay (ms), both directions", ylabel="loss, both directions",
               title=f"payload RMS (cm), last 10 s, {'with' if compensate else 'without'} delay compensation")
        fig.colorbar(image, ax=ax, label="RMS (m)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def run_sweep(config: SweepConfig) -> dict:
    out = Path(config.out)
    out.mkdir(parents=True, exist_ok=True)
    jobs = [(config, d, p, c) for c in config.compensation for p in config.losses_pct for d in config.delays_ms]
    ctx = multiprocessing.get_context("spawn")
    with ProcessPoolExecutor(max_workers=max(1, config.workers), mp_context=ctx) as pool:
        cells = list(pool.map(_cell, jobs))
    result = {
        "threshold_m": config.threshold_m, "duration_s": config.duration_s, "jitter_ms": config.jitter_ms,
        "delays_ms": list(config.delays_ms), "losses_pct": list(config.losses_pct),
        "initial_position": list(config.initial_position), "cells": cells, "margins_ms": margins(cells, config),
    }
    (out / "sweep.json").write_text(json.dumps(result, indent=2))
    plot_map(cells, config, out / "robustness_map.png")
    return result


def format_margins(result: dict) -> str:
    lines = [f"largest one-way delay (ms) within {result['threshold_m'] * 100:g} cm RMS, by loss rate:"]
    for key, by_loss in result["margins_ms"].items():
        lines.append(f"  {key.replace('_', ' ')}: " + ", ".join(f"{loss}: {d if d is not None else 'none'}"
                                                               for loss, d in by_loss.items()))
    return "\n".join(lines)

