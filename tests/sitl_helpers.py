"""Start and stop a real ``sitl-plant`` process for the over-the-wire tests."""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import zenoh

from gcs.demo import DemoConfig, run_demo, stop_plant
from gcs.metrics import FlightLog
from gcs.vehicles import VehicleLinks
from protocol import zenoh_link
from protocol.mavlink_link import PX4_AUTO, PX4_AUTO_LOITER, PX4_OFFBOARD, px4_custom_mode
from protocol.system import load_system

from .helpers import angles_deg

# How long a plant may take to get ready: on a cold numba cache it compiles its kernels first
# (about 20 s alone, 40 s beside another compiling process on 2 cores).
PLANT_STARTUP_TIMEOUT_S = 300.0


def free_udp_ports(count: int) -> list[int]:
    """``count`` distinct free UDP ports on 127.0.0.1, for programs that must be given a port to bind
    (MAVProxy's udpin, the relay): all held open until all are chosen, or the kernel may hand out
    the same port twice."""
    socks = [socket.socket(socket.AF_INET, socket.SOCK_DGRAM) for _ in range(count)]
    try:
        for sock in socks:
            sock.bind(("127.0.0.1", 0))
        return [sock.getsockname()[1] for sock in socks]
    finally:
        for sock in socks:
            sock.close()


def free_udp_port() -> int:
    return free_udp_ports(1)[0]


def free_tcp_port() -> int:
    """A free TCP port on 127.0.0.1 for a program that must be told one (Zenoh's TLS listener)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


@dataclass
class Plant:
    process: subprocess.Popen
    gcs_port: int
    vehicle_ports: list | None  # None: any free ports (the plant's vehicles' addresses come with their packets)
    zenoh_endpoint: str
    stats_file: Path
    log_file: Path
    links: VehicleLinks | None = None  # the ground station's link, bound before the plant was started

    def stats(self) -> dict:
        return json.loads(self.stats_file.read_text())

    def stop(self) -> dict:
        if self.process.poll() is None:
            self.process.send_signal(signal.SIGINT)
            self.process.wait(timeout=15)
        return self.stats()


@contextlib.contextmanager
def running_plant(tmp_path: Path, *args: str, n: int = 3, bind_ground_station: bool = True,
                  gcs_port: int | None = None):
    """A ``sitl-plant`` process, yielded once it says it is ready (its Zenoh liveliness token).

    The plant sends to the ground station's port. By default that port is bound first, here, as
    ``plant.links`` (a :class:`VehicleLinks` on port 0, the port read back; :func:`connect` takes
    it): nothing can take the port between its choice and its bind. ``bind_ground_station=False``
    is for a test that hands ``plant.gcs_port`` to another program that binds it itself (``gcs
    fly``, MAVProxy, the relay): the port is then probed free, and the window is that program's start.
    ``gcs_port``: the port of a socket the test already holds bound (no link is made here).
    """
    links = VehicleLinks(range(1, n + 1), ("127.0.0.1", 0)) if bind_ground_station and gcs_port is None else None
    if gcs_port is None:
        gcs_port = links.endpoint.address[1] if links is not None else free_udp_port()
    endpoint = f"unixsock-stream/{tmp_path / 'zenoh.sock'}"
    stats = tmp_path / "plant_stats.json"
    log = tmp_path / "plant.log"
    cmd = plant_command(f"127.0.0.1:{gcs_port}", stats, "--zenoh-listen", endpoint, *args, n=n)
    if "--lockstep" not in args:
        cmd = real_time_priority(cmd)
    try:
        with open(log, "w") as out:
            proc = subprocess.Popen(cmd, stdout=out, stderr=subprocess.STDOUT)
        plant = Plant(proc, gcs_port, None, endpoint, stats, log, links)
        try:
            _wait_until_ready(plant)
            yield plant
        finally:
            stop_plant(proc, timeout_s=15)
    finally:
        if links is not None:
            links.close()


def real_time_priority(argv: list[str]) -> list[str]:
    """``argv`` run at a raised scheduling priority (``nice -n -10``), where this process may raise it (root).

    A real-time flight needs the CPU when it asks for it: the plant steps its 1 kHz physics on the
    wall clock and the ground controller answers every 5 ms tick. Beside two busy loops of equal
    priority on this 2-core machine (issue 15's loaded run, 2026-12-23) neither got it: a real-time
    ``gcs fly`` crashed 1.7 s into its flight (306 plant overruns, 153 of 187 cycles without their
    payload sample); so did the flight through the router restart, which still does beside them at
    this priority (docs/performance.md, "The suite"). A real-time run on a shared machine is started
    the same way (README, "Real time on a busy machine"). Lockstep flights need nothing of the kind:
    the two sides wait for each other."""
    if os.geteuid() != 0 or shutil.which("nice") is None:
        return list(argv)
    return ["nice", "-n", "-10", *argv]


def plant_command(gcs: str, stats: Path, *args: str, n: int = 3) -> list[str]:
    """``sitl-plant`` sending to the ground station at ``gcs`` (host:port), its vehicles on any free
    ports, writing its stats to ``stats``, verbose (its log says when the flight starts)."""
    return [sys.executable, "-m", "sitl_plant.cli", "--gcs", gcs, "--vehicle-ports", ",".join(["0"] * n),
            "--stats-file", str(stats), "-v", *args]


def _wait_until_ready(plant: Plant) -> None:
    """Until the plant's ``alive`` token is up; fails at once, with its log, if it exits first."""
    # Not waiting for the connection on open (the plant is still starting): the token is waited for below.
    with zenoh.open(zenoh_link.session_config(connect=[plant.zenoh_endpoint], wait_for_peers=False)) as session:
        presence = zenoh_link.PlantPresence(session, zenoh_link.DEFAULT_PREFIX)
        deadline = time.monotonic() + PLANT_STARTUP_TIMEOUT_S
        try:
            while not presence.ready:
                if plant.process.poll() is not None:
                    raise RuntimeError(f"sitl-plant exited with code {plant.process.returncode}:\n"
                                       f"{plant.log_file.read_text()}")
                if time.monotonic() > deadline:
                    raise TimeoutError(f"sitl-plant not ready after {PLANT_STARTUP_TIMEOUT_S:g} s:\n"
                                       f"{plant.log_file.read_text()}")
                time.sleep(0.01)
        finally:
            presence.close()


def connect(plant: Plant, timeout_s: float = 10.0) -> VehicleLinks:
    """The ground station's link (:attr:`Plant.links`, bound before the plant started), once every
    vehicle has been heard from."""
    links = plant.links
    assert links is not None, "running_plant(..., bind_ground_station=False) has no link of its own to connect"
    deadline = time.monotonic() + timeout_s
    while links.missing_heartbeats():
        if time.monotonic() > deadline:
            raise TimeoutError(f"no heartbeat from {links.missing_heartbeats()}; plant log:\n{plant.log_file.read_text()}")
        links.service()
        time.sleep(0.01)
    return links


def pump(links: VehicleLinks, seconds: float) -> None:
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        links.service()
        time.sleep(0.002)


def pump_until(links: VehicleLinks, condition, timeout_s: float = 5.0):
    """Service the links until ``condition()`` is true (returns its value); AssertionError after
    ``timeout_s``. An event to wait on, not a sleep that a stall of this machine outlasts."""
    end = time.monotonic() + timeout_s
    while not (value := condition()):
        assert time.monotonic() < end, f"not within {timeout_s} s: {getattr(condition, '__doc__', condition)}"
        links.service()
        time.sleep(0.002)
    return value


def tlog_stamps(tlog) -> tuple[dict, dict]:
    """``time_boot_ms`` of every ATTITUDE_QUATERNION received, by vehicle, and of every
    SET_ATTITUDE_TARGET sent, by the vehicle it was sent to (each on that vehicle's clock)."""
    from pymavlink import mavutil

    log = mavutil.mavlink_connection(str(tlog))
    telemetry, setpoints = {}, {}
    while (msg := log.recv_match(type=["ATTITUDE_QUATERNION", "SET_ATTITUDE_TARGET"])) is not None:
        if msg.get_type() == "ATTITUDE_QUATERNION":
            telemetry.setdefault(msg.get_srcSystem(), []).append(msg.time_boot_ms)
        else:
            setpoints.setdefault(msg.target_system, []).append(msg.time_boot_ms)
    return telemetry, setpoints


def _fly_a_lost_px4(out: Path, plant_args: tuple, rejoin: bool, duration_s: float = 14.0) -> tuple[dict, dict, FlightLog]:
    """lee2014_px4, ``duration_s`` from the figure-eight's start, vehicle 2 silent from 4 s for 7 s and
    declared lost at COM_OF_LOSS_T (1 s), when its failsafe takes it to Hold: the two left are handed to
    Hold as well (gcs.lost_vehicles). Its telemetry is back at 11 s. The summary, the plant's stats and the log."""
    summary = run_demo(DemoConfig(system=load_system("lee2014_px4"), system_name="lee2014_px4", duration_s=duration_s,
                                  lockstep=True, out=out, plots=False, record_mcap=False, progress=False,
                                  plant_args=plant_args, impair="v2.blackout=4+7", initial_position=(0.0, 4.2, -0.5),
                                  fly_options={"lost_after_s": 1.0, "rejoin": rejoin}))
    [lost] = summary["lost_vehicles"]
    assert lost["vehicles"] == [2] and lost["remaining"] == [1, 3] and lost["rank"] == 5, lost
    assert "handed to their autopilots' hold (PX4 Hold" in lost["action"], lost
    return summary, json.loads((out / "plant_stats.json").read_text()), FlightLog.load_npz(out / "states.npz")


def fly_and_check_a_lost_px4_held(out: Path, plant_args: tuple = (), settled_within_m: float = 0.06) -> None:
    """:func:`_fly_a_lost_px4` with no rejoin (``gcs fly --no-rejoin``): all three hold the payload in Hold
    though vehicle 2's link is back, and the flight ends "held", nobody disarmed, with the payload within
    ``settled_within_m`` (each axis) over its last 4 s."""
    summary, plant, log = _fly_a_lost_px4(out, plant_args, rejoin=False)
    assert summary["outcome"] == "held", summary["input_events"]
    [lost] = summary["lost_vehicles"]
    assert "rejoined_at_s" not in lost, lost
    assert lost["in_hold_at_end"] == {"1": True, "3": True}, lost  # their HEARTBEATs show AUTO.LOITER
    assert 2 <= lost["hold_commands"] <= 2 * 3, lost  # one each, resent while no HEARTBEAT showed Hold (1 Hz)
    assert plant["outcome"] == "running"  # no crash: stopped with the vehicles still flying
    hold = px4_custom_mode(PX4_AUTO, PX4_AUTO_LOITER)
    assert [(v["mode"], v["armed"]) for v in plant["vehicles"]] == [(hold, True)] * 3  # vehicle 2 by its failsafe
    assert log.tension[log.t >= 5.0].min() > 1.0, log.tension[log.t >= 5.0].min()
    settled = log.x0[log.t >= 15.0]
    assert len(settled) > 700 and np.ptp(settled, axis=0).max() < settled_within_m, np.ptp(settled, axis=0)


def fly_and_check_a_lost_px4_rejoined(out: Path, plant_args: tuple, rejoin_error_m: float, duration_s: float = 14.0) -> None:
    """:func:`_fly_a_lost_px4` with the rejoin (gcs.rejoin): vehicle 2, back for 1 s at 12 s, is commanded
    Hold, then the full law is streamed to all and OFFBOARD commanded to all; the payload is flown from
    where it was held back to its stand and landed, all three disarmed. The law takes the links over
    where they hang (gcs.internal_forces): in the stream's first second it wants them within 5 degrees
    of where they are (measured 1.0-1.8 degrees; 19.8-21.4 without). From the switch on the payload stays
    within ``rejoin_error_m`` of its reference, and vehicle 2 shows no OFFBOARD before the command (its
    failsafe's Hold would have given way to the first setpoint). A flight whose time (``duration_s``, the 4 s
    return and 1 s hold) is over before 11 s waits for the link past it (``--held-wait``), and says so."""
    summary, plant, log = _fly_a_lost_px4(out, plant_args, rejoin=True, duration_s=duration_s)
    assert summary["outcome"] == "landed", summary["input_events"]
    waited = [t for t, text in summary["input_events"] if "waiting up to 60 s for vehicle(s) [2]" in text]
    assert waited == ([duration_s + 5.0] if duration_s + 5.0 < 11.0 else []), summary["input_events"]
    [lost] = summary["lost_vehicles"]
    # back at 11 s, 1 s steady, the Hold's ACK (0.2 s), 0.5 s of stream, a HEARTBEAT showing OFFBOARD
    assert 12.7 <= lost["rejoined_at_s"] <= 15.0, lost
    assert 4 <= lost["rejoin_commands"] <= 12, lost  # one Hold, three OFFBOARD, resent while no HEARTBEAT showed it
    assert plant["outcome"] == "landed"
    offboard = px4_custom_mode(PX4_OFFBOARD, 0)
    assert [(v["mode"], v["armed"]) for v in plant["vehicles"]] == [(offboard, False)] * 3
    assert log.tension[log.t >= 5.0].min() > 1.0, log.tension[log.t >= 5.0].min()
    [streamed_at] = [t for t, text in summary["input_events"] if "in commanded Hold: the full law streamed" in text]
    first_second = (log.t >= streamed_at) & (log.t < streamed_at + 1.0)
    link_error_deg = angles_deg(log.q[first_second], log.q_des[first_second]).max()
    assert link_error_deg < 5.0, link_error_deg
    after = log.t >= streamed_at  # the reference is the hold where the payload is from then on
    error = np.linalg.norm(log.x0[after] - log.x0_des[after], axis=1)
    assert error.max() < rejoin_error_m, error.max()
    modes = mode_timeline(out / "telemetry.tlog")
    hold = px4_custom_mode(PX4_AUTO, PX4_AUTO_LOITER)
    handed = next(ts for ts, _, kind, value in modes if kind == "command" and value == (PX4_AUTO, PX4_AUTO_LOITER))
    back_to_offboard = next(ts for ts, vid, kind, value in modes
                            if kind == "command" and vid == 2 and value == (PX4_OFFBOARD, 0) and ts > handed)
    shown = [value for ts, vid, kind, value in modes if kind == "heartbeat" and vid == 2 and handed < ts < back_to_offboard]
    assert hold in shown and offboard not in shown, [hex(m) for m in shown]


def mode_timeline(tlog: Path) -> list[tuple]:
    """In order: (tlog time, vehicle id, "heartbeat", custom_mode) for each HEARTBEAT a vehicle sent, and
    (time, target, "command", (main, sub)) for each DO_SET_MODE sent to one."""
    from pymavlink import mavutil

    log = mavutil.mavlink_connection(str(tlog))
    timeline = []
    while (msg := log.recv_match(type=["HEARTBEAT", "COMMAND_LONG"])) is not None:
        if msg.get_type() == "HEARTBEAT" and msg.get_srcComponent() == 1:
            timeline.append((msg._timestamp, msg.get_srcSystem(), "heartbeat", msg.custom_mode))
        elif msg.get_type() == "COMMAND_LONG" and msg.command == 176:  # MAV_CMD_DO_SET_MODE
            timeline.append((msg._timestamp, msg.target_system, "command", (round(msg.param2), round(msg.param3))))
    return timeline
