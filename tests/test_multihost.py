"""Layer 4 across hosts (issue 13): a Zenoh router, the plant and the ground controller each on a
network host of its own (network namespaces on a bridge, tests/netns.py), plant and ground
controller Zenoh clients of the router, MAVLink straight between their hosts.

Three flights: the figure-eight in lockstep, tracked as on one host, while a second ``gcs fly``
against the same vehicles is refused; and two whose router is restarted mid-flight, in lockstep
(the plant holds its clock through the gap) and in real time (the ground controller dead-reckons
through it).
"""

from __future__ import annotations

import json
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from gcs.demo import stop_plant
from gcs.flight import FlyConfig
from gcs.metrics import FlightLog, tracking_errors

from . import netns
from .sitl_helpers import PLANT_STARTUP_TIMEOUT_S, plant_command, real_time_priority

START = ("0", "4.2", "-0.5")  # the figure-eight's own start, at rest (as tests/test_faults.py)
ROUTER_PORT = 7447
GCS_PORT = 14550
MODE = ("--lockstep",)


@pytest.fixture(scope="module")
def net():
    try:
        with netns.hosts("router", "plant", "gcs") as hosts:
            yield hosts
    except netns.NetnsUnavailable as exc:
        print(f"multi-host tests skipped: {exc}")
        pytest.skip(f"cannot create network namespaces: {exc}")


class Processes:
    """Processes started in the hosts, each logging to a file; all stopped (SIGINT, then SIGKILL) at the end."""

    def __init__(self, folder: Path, real_time: bool = False):
        self.folder = folder
        self.real_time = real_time  # a real-time flight: its processes at a raised priority (real_time_priority)
        self.started: list[subprocess.Popen] = []

    def start(self, host: netns.Host, name: str, argv: list[str]) -> tuple[subprocess.Popen, Path]:
        log = self.folder / f"{name}.log"
        if self.real_time:
            argv = real_time_priority(argv)
        with open(log, "w") as out:
            proc = subprocess.Popen(host.command(*argv), stdout=out, stderr=subprocess.STDOUT)
        self.started.append(proc)
        return proc, log

    def stop_all(self) -> None:
        for proc in reversed(self.started):
            stop_plant(proc, timeout_s=15)


def _wait_for_log(proc, log: Path, seen, what: str, timeout_s: float):
    """Until ``seen(text of log)`` returns something other than None; that. Fails with the log, naming
    ``what`` was awaited, if the process exits first or ``timeout_s`` passes."""
    deadline = time.monotonic() + timeout_s
    while (found := seen(log.read_text(errors="replace"))) is None:
        if proc.poll() is not None:
            raise AssertionError(f"exited with {proc.returncode} before {what}:\n{log.read_text()}")
        if time.monotonic() > deadline:
            raise AssertionError(f"no {what} within {timeout_s:g} s:\n{log.read_text()}")
        time.sleep(0.01)
    return found


def _wait_for_line(proc, log: Path, text: str, timeout_s: float) -> float:
    """Until ``text`` is in ``log``; the monotonic time it was seen."""
    return _wait_for_log(proc, log, lambda t: time.monotonic() if text in t else None, repr(text), timeout_s)


def _router(procs, host, name="router"):
    proc, log = procs.start(host, name, [sys.executable, "-m", "gcs.cli", "router", "--listen",
                                         f"tcp/{host.address}:{ROUTER_PORT}"])
    _wait_for_line(proc, log, "listening on", 30)
    return proc


def _zenoh_client(net) -> list[str]:
    return ["--zenoh-mode", "client", "--zenoh-connect", f"tcp/{net['router'].address}:{ROUTER_PORT}"]


def _plant(procs, net, tmp_path, *args):
    gcs = f"{net['gcs'].address}:{GCS_PORT}"
    argv = plant_command(gcs, tmp_path / "plant_stats.json", "--vehicle-host", net["plant"].address,
                         *_zenoh_client(net), "--initial-position", *START, *args)
    return procs.start(net["plant"], "plant", argv)


def _fly(net, tmp_path, name, port, *args, quiet=True) -> list[str]:
    return [sys.executable, "-m", "gcs.cli", "fly", "--bind", f"{net['gcs'].address}:{port}", *_zenoh_client(net),
            *(["-q"] if quiet else []), "--summary", str(tmp_path / f"{name}.json"), "--log-npz", str(tmp_path / f"{name}.npz"), *args]


def test_figure_eight_across_three_hosts_in_lockstep_and_a_second_gcs_is_refused(net, tmp_path):
    """10 s lockstep figure-eight, router, plant and ground controller on three hosts: tracked within
    the suite's lockstep threshold for a flight from rest (RMS <= 0.5 mm past 6 s, tests/test_fuzz.py
    and tests/test_security.py). A second ``gcs fly`` started in flight exits 1 naming the claim, and
    never reaches a vehicle."""
    began = time.monotonic()
    procs = Processes(tmp_path)
    try:
        _router(procs, net["router"])
        plant, plant_log = _plant(procs, net, tmp_path, "--lockstep")
        first, first_log = procs.start(net["gcs"], "gcs1", _fly(net, tmp_path, "gcs1", GCS_PORT, "--lockstep",
                                                                "--duration", "10"))
        _wait_for_line(plant, plant_log, "flight started", PLANT_STARTUP_TIMEOUT_S)
        asked = time.monotonic()
        second = subprocess.run(net["gcs"].command(*_fly(net, tmp_path, "gcs2", GCS_PORT + 1, "--lockstep",
                                                         "--duration", "10")),
                                capture_output=True, text=True, timeout=60)
        refused_s = time.monotonic() - asked
        first.wait(timeout=120)
    finally:
        procs.stop_all()
    elapsed = time.monotonic() - began
    assert second.returncode == 1, second.stderr
    assert "another ground controller is flying these vehicles" in second.stderr, second.stderr
    assert first.returncode == 0, first_log.read_text()[-3000:]
    summary = json.loads((tmp_path / "gcs1.json").read_text())
    stats = json.loads((tmp_path / "plant_stats.json").read_text())
    rms = tracking_errors(FlightLog.load_npz(tmp_path / "gcs1.npz"), 6.0, 10.0).payload_position_rms_m
    print(f"\nthree hosts, lockstep 10 s: RMS over [6, 10] s {rms * 1e3:.3f} mm; second gcs refused after "
          f"{refused_s:.1f} s (exit {second.returncode}); test {elapsed:.1f} s")
    assert summary["outcome"] == "landed" and stats["outcome"] == "landed"
    assert rms <= 5e-4, rms
    assert stats["lockstep_timeouts"] == 0, stats["lockstep_timeout_at_s"]
    # The second one sent the vehicles nothing: no command refused by the plant's one-sender rule.
    assert not any(v["link_guard"]["refused"] for v in stats["vehicles"]), [v["link_guard"] for v in stats["vehicles"]]
    assert summary["input_counters"]["zenoh_presence_losses"] == 0


# The router is stopped at RESTART_AT_S of flight time, read from the ground controller's progress
# line. It was 3 s of wall time, which a fast lockstep run had nearly flown through: the plant's token
# came back at 11.69 s of a 12 s flight, leaving no second after it to measure (a suite run of
# 2026-12-24). Measured since 2026-12-17: the token back 0.15 s of flight time after it went in
# lockstep (the plant holds its clock meanwhile), 1.27-1.77 s in real time (docs/deployment.md).
RESTART_AT_S = 3.0
RESTART_FLIGHT_S = 10.0
PROGRESS_TIME = re.compile(r"t = +(-?[0-9.]+) s")


def _wait_for_flight_time(proc, log: Path, flight_s: float, timeout_s: float) -> float:
    """Until the ground controller's progress line (one a second of flight time: gcs.loop) says
    ``flight_s`` or later; its flight time then."""
    def reached(text):
        times = [float(t) for t in PROGRESS_TIME.findall(text)]
        return times[-1] if times and times[-1] >= flight_s else None
    return _wait_for_log(proc, log, reached, f"flight time {flight_s:g} s", timeout_s)


def _fly_through_a_router_restart(net, tmp_path, *mode) -> tuple[dict, dict, list, list, FlightLog, str]:
    """A RESTART_FLIGHT_S figure-eight whose router is stopped (SIGTERM) at RESTART_AT_S of flight
    time (the ground controller's progress line), and started again. Checks what holds in either mode (``gcs fly`` exits 0, both sides say landed, the
    plant's token flagged gone once and back once) and returns the summary, the plant's stats, the
    times gone and back, the ground controller's log, and a line of figures to print."""
    began = time.monotonic()
    procs = Processes(tmp_path, real_time="--lockstep" not in mode)
    try:
        router = _router(procs, net["router"])
        plant, plant_log = _plant(procs, net, tmp_path, *mode)
        gcs, gcs_log = procs.start(net["gcs"], "gcs", _fly(net, tmp_path, "gcs", GCS_PORT, "--duration", f"{RESTART_FLIGHT_S:g}",
                                                           *mode, quiet=False))
        _wait_for_line(plant, plant_log, "flight started", PLANT_STARTUP_TIMEOUT_S)
        stopped_at_s = _wait_for_flight_time(gcs, gcs_log, RESTART_AT_S, 60)
        down = time.monotonic()
        router.send_signal(signal.SIGTERM)
        router.wait(timeout=10)
        stopped = time.monotonic()
        _router(procs, net["router"], "router2")
        up = time.monotonic()
        gcs.wait(timeout=120)
    finally:
        procs.stop_all()
    elapsed = time.monotonic() - began
    assert gcs.returncode == 0, gcs_log.read_text()[-3000:]
    summary = json.loads((tmp_path / "gcs.json").read_text())
    stats = json.loads((tmp_path / "plant_stats.json").read_text())
    events = summary["input_events"]
    gone = [t for t, text in events if text.startswith("Zenoh: plant's liveliness token gone")]
    back = [t for t, text in events if text.startswith("Zenoh: plant present again")]
    assert len(gone) == 1 and len(back) == 1 and gone[0] <= back[0], events
    assert summary["outcome"] == "landed" and stats["outcome"] == "landed"
    assert summary["input_counters"]["zenoh_presence_losses"] == 1
    log = FlightLog.load_npz(tmp_path / "gcs.npz")
    timeouts = [v["setpoint_timeouts"] for v in stats["vehicles"]]
    figures = (f"router stopped at flight time {stopped_at_s:.2f} s, {stopped - down:.2f} s from SIGTERM to exit, {up - stopped:.2f} s to listen again; plant's token "
               f"gone at flight time {gone[0]:.3f} s, back at {back[0]:.3f} s; events {[text for _, text in events]}; "
               f"dead-reckoned cycles {summary['input_counters']['dead_reckoning_cycles']}, lockstep timeouts "
               f"{stats['lockstep_timeouts']}, vehicle setpoint timeouts {timeouts}; test {elapsed:.1f} s")
    return summary, stats, gone, back, log, figures


def test_router_restart_mid_flight_is_flagged_and_the_flight_recovers(net, tmp_path):
    """Lockstep figure-eight; at RESTART_AT_S of flight the router is stopped (SIGTERM) and
    started again. The ground controller flags the plant's token gone and back (input events,
    ``zenoh_presence_losses``), the clients reconnect by themselves, the flight goes on and lands;
    the times and the error after are printed. In lockstep the plant holds its clock while no
    setpoint comes, so the gap costs little simulated time (the real-time flight is the next test)."""
    summary, stats, gone, back, log, figures = _fly_through_a_router_restart(net, tmp_path, *MODE)
    after = tracking_errors(log, back[0] + 1.0, RESTART_FLIGHT_S)
    print(f"\nrouter restart, lockstep (the plant held its clock meanwhile): {figures}; error after "
          f"[{back[0] + 1.0:.1f}, {RESTART_FLIGHT_S:g}] s RMS {after.payload_position_rms_m * 1e3:.2f} mm, max "
          f"{after.payload_position_max_m * 1e3:.2f} mm")
    assert after.payload_position_max_m < 0.05, after  # recovered: tests/test_faults.py's bound after a gap


def test_router_restart_in_a_real_time_flight_is_dead_reckoned_through_and_the_flight_recovers(net, tmp_path):
    """The same restart in real time, where the plant does not wait: the payload and link samples
    stop for as long as the router is away (1.27 s and 1.77 s from the token gone to back in two runs,
    2026-12-23: the new router's start plus the clients' reconnection back-off). The ground controller
    flies the gap on dead reckoning up to --max-input-age (1.5 s) and withholds every setpoint after
    that until the samples return (159 in the 1.77 s run: 53 cycles of three); no vehicle's own 1 s
    setpoint failsafe is reached. The tracking is back within 2 s of the samples' return: 0.55 mm
    RMS, 2.1 mm max in both runs (0.2-0.3 mm in the same flight without a restart)."""
    summary, stats, gone, back, log, figures = _fly_through_a_router_restart(net, tmp_path)
    after = tracking_errors(log, back[0] + 2.0, RESTART_FLIGHT_S)
    counters = summary["input_counters"]
    print(f"\nrouter restart, real time: {figures}; withheld setpoints {counters['withheld_setpoints']}; error after "
          f"[{back[0] + 2.0:.1f}, {RESTART_FLIGHT_S:g}] s RMS {after.payload_position_rms_m * 1e3:.2f} mm, "
          f"max {after.payload_position_max_m * 1e3:.2f} mm")
    gap_s = back[0] - gone[0]  # the samples' gap, to within the liveliness token's few milliseconds
    rate_hz, max_input_age_s = FlyConfig.control_rate_hz, FlyConfig.max_input_age_s  # gcs fly's defaults, as flown
    n = len(stats["vehicles"])
    assert counters["dead_reckoning_cycles"] > 0.5 * min(gap_s, max_input_age_s) * rate_hz, counters
    withheld_cycles = counters["withheld_setpoints"] / n
    expected = max(0.0, gap_s - max_input_age_s) * rate_hz
    assert abs(withheld_cycles - expected) <= 15, (gap_s, counters)  # 75 ms for the token's timing
    if gap_s - max_input_age_s < 0.9:  # the vehicles' own failsafe: 1 s without a setpoint
        assert all(v["setpoint_timeouts"] == 0 for v in stats["vehicles"]), stats["vehicles"]
    assert after.payload_position_max_m < 0.05, after  # recovered: the same bound as in lockstep
