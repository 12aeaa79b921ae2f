"""The ground controller's flight: connect, set up, stream SET_ATTITUDE_TARGET, end cleanly.

Each control cycle starts when a new payload/link sample arrives over Zenoh; it
fuses that with each vehicle's newest ATTITUDE_QUATERNION, computes the paper's
commands, and sends one SET_ATTITUDE_TARGET per vehicle whose ``time_boot_ms``
is the time of the state it was computed from. The trajectory clock is the
plant's flight time, so a held system (on its stand) is commanded with the
trajectory's start.

At the end of the trajectory (or on Ctrl-C) the payload is flown back to where it
started with a smooth point-to-point move, held there, and the vehicles are
disarmed over the stand.
"""

from __future__ import annotations

import logging
import select
import socket
import sys
import time
from dataclasses import dataclass, field

import numpy as np

from protocol import zenoh_link
from protocol.errors import StateError
from protocol.mavlink_link import TlogWriter, mavlink
from protocol.state import SystemState
from protocol.system import System, normalized_from_thrust

from .control import ControlError, Controller
from .metrics import FlightLog
from .trajectory import Hover, ReturnToRest, Then, named
from .vehicles import VehicleError, VehicleLinks

log = logging.getLogger("gcs")


POSITION_RATE_HZ = 50.0


class ConnectionTimeout(RuntimeError):
    """Something the ground controller needs did not show up in time; the message says what."""


@dataclass
class FlyConfig:
    system: System
    trajectory: str = "figure8"
    duration_s: float = 20.0
    control_rate_hz: float = 200.0
    bind: tuple = ("127.0.0.1", 14550)
    zenoh_connect: tuple = (zenoh_link.DEFAULT_ENDPOINT,)
    zenoh_listen: tuple = ()
    zenoh_config_file: str | None = None
    zenoh_prefix: str = zenoh_link.DEFAULT_PREFIX
    connect_timeout_s: float = 15.0
    return_s: float = 4.0          # smooth move back to the stand after the trajectory
    hold_s: float = 1.0            # hover over the stand before disarming
    feedforward: str = "closed_loop"
    tlog_path: str | None = None
    progress: bool = True


@dataclass
class FlightResult:
    log: FlightLog
    outcome: str                   # "landed", "crashed", "interrupted", "timeout"
    setpoints_sent: int
    cycles: int
    missed_samples: int            # payload samples (by sequence number) never processed
    saturated_cycles: int
    slack_command_cycles: int
    control_errors: int
    bad_zenoh_samples: int
    bad_datagrams: int
    compute_ms: dict = field(default_factory=dict)
    input_wait_ms: dict = field(default_factory=dict)
    timeline: list = field(default_factory=list)


def fly(config: FlyConfig) -> FlightResult:
    import zenoh

    s = config.system
    ids = [int(v) for v in s.vehicle_ids]
    tlog = TlogWriter(config.tlog_path) if config.tlog_path else None
    links = VehicleLinks(ids, config.bind, tlog)
    wake_r, wake_w = socket.socketpair()
    wake_r.setblocking(False)
    wake_w.setblocking(False)
    session = zenoh.open(zenoh_link.session_config(list(config.zenoh_listen), list(config.zenoh_connect),
                                                   config.zenoh_config_file))
    inputs = zenoh_link.PlantStateSubscriber(session, config.zenoh_prefix, s.n, wakeup=lambda: wake_w.send(b"\0"))
    try:
        _wait_for_everything(config, links, inputs)
        _set_up(config, links)
        return _stream(config, links, inputs, wake_r)
    finally:
        inputs.close()
        session.close()
        links.close()
        wake_r.close()
        wake_w.close()
        if tlog is not None:
            tlog.close()


def _wait_for_everything(config: FlyConfig, links: VehicleLinks, inputs) -> None:
    deadline = time.monotonic() + config.connect_timeout_s
    keys = zenoh_link.keys(config.zenoh_prefix)
    while True:
        links.service()
        payload, link_sample = inputs.latest()
        missing = []
        if no_hb := links.missing_heartbeats():
            missing.append(f"no HEARTBEAT from vehicle id(s) {no_hb} on UDP {links.endpoint.address}")
        no_att = [vid for vid, v in links.vehicles.items() if v.attitude is None]
        if no_att and not no_hb:
            missing.append(f"no ATTITUDE_QUATERNION from vehicle id(s) {no_att}")
        if payload is None:
            missing.append(f"no payload samples on Zenoh key {keys.payload}")
        if link_sample is None:
            missing.append(f"no link samples on Zenoh key {keys.links}")
        if not missing:
            return
        if time.monotonic() > deadline:
            raise ConnectionTimeout(f"after {config.connect_timeout_s:g} s: " + "; ".join(missing))
        time.sleep(0.01)


def _set_up(config: FlyConfig, links: VehicleLinks) -> None:
    for vid in links.vehicles:
        # The controller uses each vehicle's attitude and rates every cycle; positions only for monitoring.
        links.set_message_interval(vid, mavlink.MAVLINK_MSG_ID_ATTITUDE_QUATERNION, config.control_rate_hz)
        links.set_message_interval(vid, mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED, POSITION_RATE_HZ)
        # ArduPilot reads SET_ATTITUDE_TARGET thrust as a climb rate unless GUID_OPTIONS bit 3 is set.
        if not links.set_param(vid, "GUID_OPTIONS", 8.0):
            log.warning("vehicle %d did not confirm GUID_OPTIONS=8 (thrust as thrust); an ArduPilot "
                        "vehicle would read thrust as a climb rate", vid)
        links.set_guided_nogps(vid)
    for vid in links.vehicles:
        links.arm(vid, True)
        log.info("vehicle %d armed in GUIDED_NOGPS", vid)


def _state(s: System, payload, link_sample, links: VehicleLinks) -> SystemState:
    vs = [links.vehicles[int(v)] for v in s.vehicle_ids]
    return SystemState(
        x0=payload.x0, v0=payload.v0, R0=payload.R0, Omega0=payload.Omega0,
        q=link_sample.q, omega=link_sample.omega,
        R=np.array([v.attitude for v in vs]), Omega=np.array([v.body_rate for v in vs]),
    )


def _stream(config: FlyConfig, links: VehicleLinks, inputs, wake) -> FlightResult:
    s = config.system
    ctrl = Controller(s, feedforward=config.feedforward)
    base = named(config.trajectory) if config.trajectory != "hover" else None
    stand = inputs.latest()[0].x0.copy()
    if base is None:
        base = Hover(position=tuple(stand + np.array([0.0, 0.0, -0.5])))
    trajectory = base
    end_s = config.duration_s
    ending = False
    rows = []
    last_seq = -1
    missed = saturated = slack = control_errors = cycles = 0
    compute = []
    input_wait = []  # ms from the newest Zenoh sample's arrival to the start of the computation
    timeline = []  # (tick ms, inputs arrived ns, setpoints sent ns), monotonic clock
    outcome = "timeout"
    disarm_at = None
    next_progress = 0.0
    ids = [int(v) for v in s.vehicle_ids]
    vehicles = [links.vehicles[v] for v in ids]
    last_sample_ns = time.monotonic_ns()
    period = 1.0 / config.control_rate_hz
    ahead = None  # (reference, feed-forward, trajectory) prepared for the next tick

    def begin_return(at_s: float):
        nonlocal trajectory, ending, disarm_at
        back = ReturnToRest(trajectory.at(at_s), tuple(stand), config.return_s)
        trajectory = Then(trajectory, back, at_s)
        ending = True
        disarm_at = at_s + config.return_s + config.hold_s

    try:
        while True:
            ready, _, _ = select.select([links, wake], [], [], 0.05)
            if wake in ready:
                try:
                    while wake.recv(4096):
                        pass
                except BlockingIOError:
                    pass
            links.service()
            payload, link_sample = inputs.latest()
            if payload is None or link_sample is None or payload.header.seq <= last_seq:
                if time.monotonic_ns() - last_sample_ns > 3e9:
                    raise ConnectionTimeout("no new payload samples from the plant for 3 s")
                continue
            if link_sample.header.seq != payload.header.seq:
                continue  # the other half of this tick is still on its way
            tick_ms = int(round(payload.header.sim_time * 1000))
            # Wait (briefly) for every vehicle's attitude of this tick; use the newest after 2 ms.
            waited = time.monotonic_ns()
            while any(v.attitude_time_ms < tick_ms for v in vehicles) and time.monotonic_ns() - waited < 2e6:
                select.select([links], [], [], 0.0005)
                links.service()
            if last_seq >= 0:
                missed += max(0, payload.header.seq - last_seq - 1)
            last_seq = payload.header.seq
            last_sample_ns = time.monotonic_ns()
            phase = payload.header.phase
            t = payload.header.flight_time
            if phase == zenoh_link.PHASE_CRASHED:
                outcome = "crashed"
                break
            if phase == zenoh_link.PHASE_LANDED:
                outcome = "landed"
                break
            if not ending and t >= end_s:
                begin_return(end_s)
            if disarm_at is not None and t >= disarm_at:
                for vid in ids:
                    try:
                        links.arm(vid, False)
                    except VehicleError as exc:
                        log.error("%s", exc)
                disarm_at = None
                continue
            if disarm_at is None and ending:
                continue  # disarmed; waiting for the plant to report the landing
            started = time.perf_counter_ns()
            input_wait.append((time.monotonic_ns() - max(inputs.payload_arrival_ns, inputs.links_arrival_ns)) / 1e6)
            try:
                state = _state(s, payload, link_sample, links)
                if ahead is not None and abs(ahead[0].t - t) < 1e-9 and ahead[2] is trajectory:
                    reference, feedforward = ahead[0], ahead[1]
                else:
                    reference, feedforward = trajectory.at(t), None
                cmd = ctrl.update(t, state, reference, feedforward)
            except (StateError, ControlError) as exc:
                control_errors += 1
                log.error("no setpoint this cycle: %s", exc)
                continue
            links.send_attitude_targets(ids, tick_ms, cmd.attitude, cmd.body_rate, normalized_from_thrust(s, cmd.thrust))
            compute.append((time.perf_counter_ns() - started) / 1e6)
            timeline.append((tick_ms, max(inputs.payload_arrival_ns, inputs.links_arrival_ns), time.monotonic_ns()))
            # The reference and its feed-forward depend on time only: prepare the next tick's now,
            # off the path from state arrival to setpoint.
            if phase == zenoh_link.PHASE_FLYING:
                upcoming = trajectory.at(t + period)
                ahead = (upcoming, ctrl.link_feedforward(upcoming) if ctrl.feedforward != "zero" else None, trajectory)
            cycles += 1
            saturated += bool(cmd.thrust_saturated.any())
            slack += bool(cmd.tension_not_positive.any())
            if phase == zenoh_link.PHASE_FLYING:
                rows.append(dict(t=t, x0=state.x0, x0_des=reference.position, R0=state.R0, R0_des=reference.attitude,
                                 q=state.q, q_des=cmd.q_d, R=state.R, R_des=cmd.attitude, thrust=cmd.thrust,
                                 moment=None, tension=link_sample.tension))
            if config.progress and t >= next_progress:
                next_progress = t + 1.0
                err = np.linalg.norm(state.x0 - reference.position)
                print(f"\r  t = {t:6.2f} s  {zenoh_link.PHASE_NAMES[phase]:8s}  payload error {err * 100:7.2f} cm  "
                      f"setpoints {links.setpoints_sent}", end="", file=sys.stderr, flush=True)
    except KeyboardInterrupt:
        outcome = "interrupted"
        log.warning("interrupted: returning to the stand is skipped; disarming")
        for vid in ids:
            try:
                links.arm(vid, False)
            except VehicleError as exc:
                log.error("%s", exc)
    if config.progress:
        print(file=sys.stderr)
    comp = np.array(compute) if compute else np.zeros(1)
    wait = np.array(input_wait) if input_wait else np.zeros(1)
    return FlightResult(
        log=FlightLog.from_rows(rows) if rows else None,
        outcome=outcome,
        setpoints_sent=links.setpoints_sent,
        cycles=cycles,
        missed_samples=missed,
        saturated_cycles=saturated,
        slack_command_cycles=slack,
        control_errors=control_errors,
        bad_zenoh_samples=inputs.bad_samples,
        bad_datagrams=links.endpoint.counters.bad_datagrams,
        compute_ms={"p50": float(np.percentile(comp, 50)), "p99": float(np.percentile(comp, 99)), "max": float(comp.max())},
        input_wait_ms={"p50": float(np.percentile(wait, 50)), "p99": float(np.percentile(wait, 99)), "max": float(wait.max())},
        timeline=timeline,
    )
