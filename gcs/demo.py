"""``gcs demo``: start ``sitl-plant`` as a child process, fly the figure-eight, write a run folder.

The run folder holds ``summary.json`` (tracking errors over the last 10 s of the
trajectory, setpoint counts, loop latency), ``states.npz`` (the ground
station's view of the flight), ``telemetry.tlog`` (every MAVLink packet both
ways), ``run.mcap`` (both of those as one MCAP recording, :mod:`.recording`) and the figures of
the paper's Fig. 2 and Fig. 3.
"""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import tempfile
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from protocol.system import System, system_description

from .flight import LOCKSTEP_ATTITUDE_WAIT_S, LOCKSTEP_INPUT_WAIT_S, FlyConfig
from .ground_station import GroundStation


@dataclass
class DemoConfig:
    system: System
    system_name: str = "lee2014"
    duration_s: float = 20.0
    control_rate_hz: float = 200.0  # the ground controller's rate and the plant's telemetry rate
    lockstep: bool = False
    out: Path = Path("runs/demo")
    plots: bool = True
    gcs_port: int = 0              # 0: any free port (the demo is self-contained); 14550 is the convention
    zenoh_endpoint: str | None = None  # None: a Unix socket of the run's own
    feedforward: str = "closed_loop"
    plant_args: tuple = ()
    progress: bool = True
    impair: str | None = None      # link impairment applied by the plant (simulated time)
    initial_position: tuple | None = None  # payload start, NED m (default: the plant's, the paper's)
    compensate_s: float | None = None  # known delay to predict over; None: the impairment's mean delays
    trajectory: str = "figure8"    # or "hover": 0.5 m above the stand (gcs fly --trajectory)
    signing_key_file: str | None = None  # sign both ways with this key; real firmware is given it (SETUP_SIGNING)
    record_mcap: bool = True       # write run.mcap after the flight (about 3 s for a 20 s flight of three)
    fly_options: dict = field(default_factory=dict)  # FlyConfig fields to override (gcs fly's options:
                                   # stale_after_s, lost_after_s, land_wait_s, ...)


def run_demo(config: DemoConfig) -> dict:
    out = Path(config.out)
    out.mkdir(parents=True, exist_ok=True)
    stats_file = out / "plant_stats.json"
    fly_config = FlyConfig(
        system=config.system, trajectory=config.trajectory, duration_s=config.duration_s,
        control_rate_hz=config.control_rate_hz, bind=("127.0.0.1", config.gcs_port),
        zenoh_connect=(), tlog_path=str(out / "telemetry.tlog"), feedforward=config.feedforward,
        progress=config.progress, compensate_s=compensation_s(config), lockstep=config.lockstep,
        # In lockstep the plant waits for us, so waiting longer for a late sample costs nothing and
        # keeps the run exact and deterministic; in real time a control period is all there is.
        input_wait_s=LOCKSTEP_INPUT_WAIT_S if config.lockstep else FlyConfig.input_wait_s,
        attitude_wait_s=LOCKSTEP_ATTITUDE_WAIT_S if config.lockstep else None,
        # The plant's emulated vehicles read the key file; a firmware is given the key over its
        # serial0, the link a USB cable would be.
        signing_key_file=config.signing_key_file,
        give_signing_key=config.signing_key_file is not None and "--firmware" in config.plant_args,
    )
    fly_config = replace(fly_config, **config.fly_options)
    # No port is chosen free and handed on: the ground station binds its own UDP port first and
    # the plant is pointed at it, the vehicles bind any free port (the ground station learns them
    # from their packets), and Zenoh runs over a Unix socket in a directory of this run's own.
    with tempfile.TemporaryDirectory(prefix="payload-sitl-") as private:
        endpoint = config.zenoh_endpoint or f"unixsock-stream/{Path(private) / 'zenoh.sock'}"
        fly_config.zenoh_connect = (endpoint,)
        with GroundStation(fly_config) as station:
            cmd = [sys.executable, "-m", "sitl_plant.cli", "--system", config.system_name,
                   "--gcs", "%s:%d" % station.mavlink_address, "--vehicle-ports", ",".join(["0"] * config.system.n),
                   "--zenoh-listen", endpoint, "--stats-file", str(stats_file), "-v",
                   "--telemetry-rate", f"{config.control_rate_hz:g}", *config.plant_args]
            if config.lockstep:
                cmd.append("--lockstep")
            if config.impair:
                cmd += ["--impair", config.impair]
            if config.initial_position is not None:
                cmd += ["--initial-position", *(str(v) for v in config.initial_position)]
            if config.signing_key_file is not None:
                cmd += ["--signing-key", str(config.signing_key_file)]
            with open(out / "plant.log", "w") as plant_log:
                plant = subprocess.Popen(cmd, stdout=plant_log, stderr=subprocess.STDOUT)
                try:
                    result = station.fly(plant_gone=lambda: _exit_reason(plant, out / "plant.log"))
                finally:
                    stop_plant(plant)
    plant_stats = json.loads(stats_file.read_text()) if stats_file.exists() else {}
    summary = summarize(config, result, plant_stats)
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    if config.record_mcap:
        from .recording import RECORDING_NAME, flight_metadata, write_recording

        write_recording(out / RECORDING_NAME, out / "telemetry.tlog", result.log, system_description(config.system_name),
                        flight_metadata(config.system, config.system_name, config.trajectory, config.duration_s,
                                        summary["outcome"]))
    if result.log is not None:
        result.log.save_npz(out / "states.npz")
        if config.plots:
            from .plots import plot_errors, plot_views

            plot_errors(config.system, result.log, out / "fig3_errors.png")
            plot_views(config.system, result.log, out / "fig2_views.png")
    return summary


def _exit_reason(plant: subprocess.Popen, log_path: Path) -> str | None:
    """Why the plant is gone (its exit code and last log line), or None while it runs."""
    code = plant.poll()
    if code is None:
        return None
    lines = [line for line in log_path.read_text(errors="replace").splitlines() if line.strip()]
    return f"sitl-plant exited with code {code}" + (f" ({lines[-1].strip()})" if lines else "") + f", see {log_path}"


def stop_plant(plant: subprocess.Popen, timeout_s: float = 10.0) -> None:
    """SIGINT (the plant writes its stats and closes its sockets on it), SIGKILL after ``timeout_s``."""
    if plant.poll() is None:
        plant.send_signal(signal.SIGINT)
        try:
            plant.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            plant.kill()
            plant.wait()


def compensation_s(config: DemoConfig) -> float:
    """The delay to compensate, as given, or from the impairment: what the ground controller cannot
    measure, i.e. the delay of its freshest input (the Zenoh samples) plus the uplink's (vehicle 1).
    How far each vehicle's telemetry lags behind the payload samples is measured from time stamps."""
    if config.compensate_s is not None:
        return config.compensate_s
    from protocol.impairment import parse

    plan = parse(config.impair, [int(v) for v in config.system.vehicle_ids])
    return plan.zenoh.delay + plan.link(int(config.system.vehicle_ids[0]), "up").delay


def summarize(config: DemoConfig, result, plant_stats: dict) -> dict:
    """The ground station's summary (``FlightResult.summary``) with what the plant measured."""
    summary = result.summary(config.duration_s)
    vehicles = plant_stats.get("vehicles", [])
    summary.update({
        "allocation_condition": config.system.allocation_condition,  # cond(P) of the system flown (protocol/system.py)
        "lockstep": config.lockstep,
        "impairment": plant_stats.get("impairment"),
        "compensated_delay_s": compensation_s(config),
        "setpoints_received": sum(v["setpoints_accepted"] for v in vehicles) + sum(
            sum(v["setpoints_rejected"].values()) for v in vehicles),
        "setpoints_accepted": sum(v["setpoints_accepted"] for v in vehicles),
        "setpoints_rejected": sum(sum(v["setpoints_rejected"].values()) for v in vehicles),
        "loop_latency_ms": plant_stats.get("latency_ms"),
        "missed_control_periods": plant_stats.get("ticks_without_setpoint"),
        "plant_overruns": plant_stats.get("overruns"),
        "lockstep_timeouts": plant_stats.get("lockstep_timeouts"),
        "lockstep_timeout_at_s": plant_stats.get("lockstep_timeout_at_s"),
        "slack_events": plant_stats.get("slack_events"),
        "plant_outcome": plant_stats.get("outcome"),
        "latency_breakdown_ms": latency_breakdown(result.timeline, plant_stats.get("setpoint_timeline", [])),
        "vehicle_setpoint_timeouts": [v["setpoint_timeouts"] for v in vehicles],
    })
    return summary


def latency_breakdown(gcs_timeline, plant_timeline) -> dict | None:
    """Split the loop latency (one monotonic clock on one machine) into its legs, p50/p99 each:
    plant to ground controller (state sent to inputs complete), ground controller (inputs to
    setpoints sent), ground controller to plant (sent to arrival)."""
    gcs = {tick: (arrived, sent) for tick, arrived, sent in gcs_timeline}
    legs = {"plant_to_gcs": [], "gcs_processing": [], "gcs_to_plant": []}
    for tick, _, state_sent, arrival in plant_timeline:
        if tick in gcs:
            arrived, sent = gcs[tick]
            legs["plant_to_gcs"].append((arrived - state_sent) / 1e6)
            legs["gcs_processing"].append((sent - arrived) / 1e6)
            legs["gcs_to_plant"].append((arrival - sent) / 1e6)
    if not legs["plant_to_gcs"]:
        return None
    return {k: {"p50": float(np.percentile(v, 50)), "p99": float(np.percentile(v, 99))} for k, v in legs.items()}


def format_summary(summary: dict) -> str:
    lat = summary.get("loop_latency_ms") or {}
    rows = [
        ("outcome", summary["outcome"]),
        ("allocation cond(P)", _fmt(summary.get("allocation_condition"))),
        ("payload position RMS (last 10 s)", _fmt(summary.get("payload_position_rms_m"), "m")),
        ("max payload attitude error Psi_0", _fmt(summary.get("payload_attitude_error_max"))),
        ("max link direction error Psi_q", _fmt(summary.get("link_direction_error_max"))),
        ("max vehicle attitude error Psi_i", _fmt(summary.get("vehicle_attitude_error_max"))),
        ("min tension", _fmt(summary.get("min_tension_n"), "N")),
        ("setpoints sent / accepted / rejected", f"{summary['setpoints_sent']} / {summary['setpoints_accepted']} / {summary['setpoints_rejected']}"),
        ("loop latency p50 / p99 / max", f"{_fmt(lat.get('p50'), 'ms')} / {_fmt(lat.get('p99'), 'ms')} / {_fmt(lat.get('max'), 'ms')}"),
        ("missed control periods", summary.get("missed_control_periods")),
        ("controller compute p50 / p99", f"{summary['compute_ms']['p50']:.2f} / {summary['compute_ms']['p99']:.2f} ms"),
        ("wait for inputs p50 / p99", f"{summary['input_wait_ms']['p50']:.2f} / {summary['input_wait_ms']['p99']:.2f} ms"),
    ]
    legs = summary.get("latency_breakdown_ms")
    if legs:
        rows.append(("latency legs p50: plant->gcs / gcs / gcs->plant",
                     " / ".join(f"{legs[k]['p50']:.2f}" for k in ("plant_to_gcs", "gcs_processing", "gcs_to_plant")) + " ms"))
    width = max(len(k) for k, _ in rows)
    return "\n".join(f"  {k:<{width}}  {v}" for k, v in rows)


def _fmt(value, unit=""):
    if value is None:
        return "n/a"
    return f"{value:.3g} {unit}".rstrip()
