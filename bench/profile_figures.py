"""A figure per autopilot profile (issue 11): today's gains against the profile's design.

For ``ardupilot`` and ``px4``: the figure-eight over the wire in lockstep (``bench.wire_flights``),
on the same plant (the packaged ``lee2014_ardupilot`` / ``lee2014_px4``: same vehicles, same
autopilot parameters and rate tuning), flown twice by the ground controller: with the packaged
system's own controller gains, and with ``lee2014``'s (the paper's design, which assumes a
52 rad/s attitude loop). Only the six ground-controller gains differ between the two flights.

Each figure, ``docs/figures/profile_<profile>.png``:
(a) the payload position error ``|x0 - x0d|`` over the flight for both, on a log axis clipped at
    3 m (a crash ends its curve, marked);
(b) vehicle 1's commanded (``R_ic``, the ground controller's ``R_des``) and measured (its
    ATTITUDE_QUATERNION) roll and pitch over 3 s of the figure-eight, with the packaged gains;
(c) the same over the last 1.5 s before the crash with lee2014's gains.
The commanded attitude is the controller's, as ``states.npz`` records it: on PX4 the setpoint
sent is that attitude led by the body rate over MC_*_P (``gcs/autopilots/px4.py``), so (b) shows
how well the lead makes PX4 follow the command itself.

The packaged flights are those ``bench.paper_example`` wrote into ``<runs>/<profile>/`` when they
are there (``--fly`` flies them again); the lee2014-gains flights go to
``<runs>/<profile>_lee2014_gains/``.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from gcs.metrics import FlightLog
from protocol.geometry import rotation_distance

from . import wire_flights

FIGURE_PROFILES = ("ardupilot", "px4")
TODAY = "lee2014"          # the paper's gains, what the ground controller flew before issue 11
WINDOW_B_S = (10.0, 13.0)  # a few seconds of the figure-eight, for (b)
CLIP_M = 3.0


def packaged_run(key: str, runs: Path, refly: bool) -> Path:
    folder = runs / key
    row_file = folder / "row.json"
    if not refly and row_file.exists() and (folder / "states.npz").exists():
        row = json.loads(row_file.read_text())
        if row["gains"] == row["system"] and row["profile"] == key:
            print(f"{key}: the packaged flight of {folder}/ ({row['outcome']})", flush=True)
            return folder
    print(f"{key}: flying {wire_flights.profile(key).label()} ...", flush=True)
    wire_flights.fly(wire_flights.profile(key), folder)
    return folder


def today_run(key: str, runs: Path) -> Path:
    folder = runs / f"{key}_{TODAY}_gains"
    print(f"{key}: flying it with {TODAY}'s gains ...", flush=True)
    wire_flights.fly(wire_flights.profile(key), folder, gains_of=TODAY)
    return folder


def roll_pitch_deg(R: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Roll and pitch (ZYX Euler, body FRD to NED) of ``R`` (..., 3, 3), degrees."""
    roll = np.arctan2(R[..., 2, 1], R[..., 2, 2])
    pitch = -np.arcsin(np.clip(R[..., 2, 0], -1.0, 1.0))
    return np.rad2deg(roll), np.rad2deg(pitch)


def attitude_error_deg(R_des: np.ndarray, R: np.ndarray) -> np.ndarray:
    """Angle of R_des^T R, degrees (the paper's Psi = tr(I - R_des^T R) is 2 (1 - cos angle))."""
    return np.rad2deg(np.arccos(np.clip(1.0 - 0.5 * rotation_distance(R_des, R), -1.0, 1.0)))


def _attitude_panel(ax, log: FlightLog, start: float, end: float, vehicle: int, title: str) -> None:
    sel = (log.t >= start) & (log.t <= end)
    t = log.t[sel]
    roll, pitch = roll_pitch_deg(log.R[sel, vehicle])
    roll_c, pitch_c = roll_pitch_deg(log.R_des[sel, vehicle])
    ax.plot(t, roll_c, color="tab:blue", ls="--", lw=1.2, label="roll commanded")
    ax.plot(t, roll, color="tab:blue", lw=1.0, label="roll measured")
    ax.plot(t, pitch_c, color="tab:red", ls="--", lw=1.2, label="pitch commanded")
    ax.plot(t, pitch, color="tab:red", lw=1.0, label="pitch measured")
    err = attitude_error_deg(log.R_des[sel], log.R[sel])  # (k, n)
    per_vehicle = ", ".join(f"{np.sqrt(np.mean(err[:, i] ** 2)):.1f}°" for i in range(err.shape[1]))
    ax.set_title(f"{title}\nRMS angle commanded to measured, vehicles 1, 2, 3: {per_vehicle}", fontsize=10)
    ax.set(xlabel="flight time t (s)", ylabel="degrees")
    ax.legend(fontsize=8, ncol=2)
    ax.grid(alpha=0.3)


def plot_profile(key: str, packaged: Path, today: Path, path: Path) -> dict:
    """The figure of ``key``; returns the numbers it shows."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    runs = {}
    for name, folder in (("packaged", packaged), ("today", today)):
        runs[name] = (FlightLog.load_npz(folder / "states.npz"), json.loads((folder / "row.json").read_text()))
    p = wire_flights.profile(key)
    fig = plt.figure(figsize=(12, 9.5))
    grid = fig.add_gridspec(2, 2, height_ratios=(1.0, 1.0))
    ax = fig.add_subplot(grid[0, :])
    shown = {}
    for name, colour in (("packaged", "tab:green"), ("today", "tab:red")):
        log, row = runs[name]
        gains = row["gains"]
        k = wire_flights.ground_system(p, gains).controller_gains
        err = np.linalg.norm(log.x0 - log.x0_des, axis=1)
        label = (f"{gains}'s gains (k_x0 {k.k_x0:g}, k_v0 {k.k_v0:g}, k_q {k.k_q:g}, k_omega {k.k_omega:g}): "
                 f"{row['outcome']}")
        if row["payload_position_rms_m"] is not None:
            label += f", RMS over [10, 20] s {row['payload_position_rms_m'] * 1e3:.2f} mm"
        ax.semilogy(log.t, np.clip(err, 1e-5, CLIP_M), color=colour, lw=1.2, label=label)
        if row["outcome"] == "crashed":
            ax.plot(log.t[-1], min(err[-1], CLIP_M), "x", color=colour, ms=10, mew=2)
            ax.annotate(f"crashed, t = {log.t[-1]:.2f} s", (log.t[-1], min(err[-1], CLIP_M)),
                        xytext=(8, -12), textcoords="offset points", color=colour)
        shown[name] = {"gains": gains, "outcome": row["outcome"], "flight_end_s": float(log.t[-1]),
                       "payload_position_rms_m": row["payload_position_rms_m"],
                       "max_error_m": float(err.max())}
    ax.axvspan(*wire_flights.WINDOW_S, color="0.9", zorder=0, label="window of the table, [10, 20] s")
    ax.axhline(p.floor_m, color="k", ls=":", lw=1, label=f"floor, RMS {wire_flights._bound(p.floor_m)}")
    ax.set_ylim(1e-4, CLIP_M)
    ax.set_title(f"(a) payload position error $|x_0 - x_{{0d}}|$, `{key}` profile ({p.system_name}'s vehicles and "
                 f"autopilot parameters),\nthe figure-eight from its start at rest, lockstep over the wire "
                 f"(axis clipped at {CLIP_M:g} m)", fontsize=11)
    ax.set(xlabel="flight time t (s)", ylabel="m")
    ax.legend(fontsize=8, loc="upper right")
    ax.grid(alpha=0.3, which="both")

    log, row = runs["packaged"]
    _attitude_panel(fig.add_subplot(grid[1, 0]), log, *WINDOW_B_S, 0,
                    f"(b) vehicle 1, {row['gains']}'s gains, {WINDOW_B_S[0]:g} to {WINDOW_B_S[1]:g} s")
    log, row = runs["today"]
    end = float(log.t[-1])
    start = max(0.0, end - 1.5)
    _attitude_panel(fig.add_subplot(grid[1, 1]), log, start, end, 0,
                    f"(c) vehicle 1, {row['gains']}'s gains, its last {end - start:.1f} s ({row['outcome']})")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return shown


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--runs", type=Path, default=Path("bench/results/wire"), help="run folders")
    parser.add_argument("--figures", type=Path, default=Path("docs/figures"), help="where the PNGs go")
    parser.add_argument("--profiles", nargs="+", default=list(FIGURE_PROFILES), choices=FIGURE_PROFILES)
    parser.add_argument("--fly", action="store_true", help="fly the packaged flights again even if present")
    args = parser.parse_args(argv)
    summary = {}
    for key in args.profiles:
        packaged = packaged_run(key, args.runs, args.fly)
        today = today_run(key, args.runs)
        path = args.figures / f"profile_{key}.png"
        summary[key] = plot_profile(key, packaged, today, path)
        for name, s in summary[key].items():
            rms = s["payload_position_rms_m"]
            print(f"  {key}, {s['gains']}'s gains: {s['outcome']} at t = {s['flight_end_s']:.2f} s, "
                  f"max error {s['max_error_m']:.3g} m" + ("" if rms is None else f", RMS {rms * 1e3:.2f} mm"))
        print(f"  {path}")
    (args.runs / "profile_figures.json").write_text(json.dumps(summary, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
