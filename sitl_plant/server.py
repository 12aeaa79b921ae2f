"""The plant process: n simulated quadrotors that speak MAVLink over UDP, plus payload and links over Zenoh.

Vehicle i (1-based) is MAVLink system i, component 1, on its own UDP socket. It
sends to the ground station's address (default 127.0.0.1:14550) and answers
whoever talks to it on that socket. Payload and link states go out over Zenoh.

Time. ``sim_time`` starts at 0 when the plant starts; the Zenoh samples carry it
(``sim_time_s``). Each vehicle stamps its MAVLink with its own boot clock
(:mod:`.clock`: an offset and a drift of its own), as real autopilots do, and
answers TIMESYNC with it. The system is held at its
initial state, as if on a stand, until every vehicle is armed, in GUIDED_NOGPS
and receiving setpoints; then the flight begins (``flight_time`` counts from
there). Real-time mode steps the physics at wall-clock pace (times a speed
factor). Lockstep mode, once flying, advances one control period only when every
vehicle's setpoint for that period has arrived, or after a timeout.

A flight ends as a crash when the payload centre or a vehicle reaches the ground
plane, or as a landing when every vehicle is disarmed with the payload back near
its stand and slow; either way the state is then frozen and reported.
"""

from __future__ import annotations

import heapq
import itertools
import json
import logging
import queue
import select
import signal
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from protocol.geometry import rotation_to_quaternion
from protocol.mavlink_link import AUTOPILOT_COMPONENT_ID, DEFAULT_GCS_PORT, UdpEndpoint, mavlink, statustext
from protocol.mavlink_signing import AUTOPILOT_START_AHEAD_S, Signing, key_id, load_key, timestamp_store_for
from protocol.state import SystemState, resting_state, vehicle_positions, vehicle_velocities
from protocol.system import System
from protocol import impairment, zenoh_link

from .autopilots import make_fleets
from .autopilots.base import (
    ATTITUDE_QUATERNION_ID, ATTITUDE_TARGET_ID, EKF_STATUS_REPORT_ID, HEARTBEAT_ID, LOCAL_POSITION_NED_ID, SYS_STATUS_ID,
    SYSTEM_TIME_ID,
)
from .clock import vehicle_clocks
from .firmware.fleets import FLEETS as FIRMWARE_FLEETS, FirmwareFailed, FirmwareFleet, sensor_frame
from .integrator import CompiledPlant
from .link_guard import DEFAULT_GCS_SYSTEM_ID, LinkGuard

log = logging.getLogger("sitl_plant")

# Lockstep: how long to wait for the rest of a tick's setpoints once the first is in. The ground
# controller sends them back to back, but a loaded machine can deschedule it in between for a
# long while (stalls of 0.1-0.25 s are seen here); a late one would act a step later and the run
# would not repeat. Only vehicles answered the tick before are waited for, so a vehicle the
# ground controller stops answering costs this once, not every tick.
LOCKSTEP_STRAGGLER_S = 0.3
# Bounded work under a flood of datagrams (ours are a dozen per tick): the receiving thread reads at
# most RECEIVE_BURST from a socket before the next, queues at most INBOX_LIMIT, and the main loop
# handles at most INBOX_PER_CALL between two physics steps.
RECEIVE_BURST = 64
INBOX_LIMIT = 4096
INBOX_PER_CALL = 64


@dataclass
class PlantConfig:
    """Options of ``sitl-plant`` (defaults documented in README.md)."""

    system: System
    initial_state: SystemState | None = None        # default: the paper's x0 = [1, 4.8, 0], at rest, links vertical
    physics_rate_hz: float = 1000.0
    telemetry_rate_hz: float = 200.0
    gcs_address: tuple = ("127.0.0.1", DEFAULT_GCS_PORT)
    vehicle_ports: tuple | None = None              # default: 14560 + 10 (i - 1) per vehicle; 0 = any free port
    bind_host: str = "127.0.0.1"
    zenoh_listen: tuple = (zenoh_link.DEFAULT_ENDPOINT,)
    zenoh_connect: tuple = ()
    zenoh_config_file: str | None = None
    zenoh_prefix: str = zenoh_link.DEFAULT_PREFIX
    zenoh_mode: str = "peer"                         # or "client": through a Zenoh router (README Deployment)
    lockstep: bool = False
    # How long lockstep holds the clock for a setpoint before it steps without one. Four times the
    # ground controller's own wait for a late input (gcs/loop.py LOCKSTEP_INPUT_WAIT_S), and eight
    # times the longest stall of this shared machine seen (~0.25 s): a timeout is then the ground
    # controller not answering, not the host taking the CPU away (at 0.5 s one flight in a few
    # counted one in CI).
    lockstep_timeout_s: float = 2.0
    speed: float = 1.0                               # real-time mode: simulated seconds per wall second
    setpoint_timeout_s: float = 1.0
    ground_down_m: float | None = None               # NED z of the ground; default 0.2 m below the payload's start
    stand_radius_m: float = 0.1                      # a disarmed payload this close to its start has landed
    stats_file: str | None = None
    duration_s: float | None = None                  # stop after this much simulated time (None: until signalled)
    impair: str | None = None                        # link impairment spec (protocol.impairment), in simulated time
    clock_seed: int = 0                              # the vehicles' boot clock offsets and drifts (see .clock)
    firmware: tuple = ()                             # per vehicle: a firmware.FirmwareSpec (real firmware) or None
    firmware_dir: str | None = None                  # keep the firmwares' working directories and logs here
    signing_key_file: str | None = None              # MAVLink 2 signing key (protocol.mavlink_signing); None: $PAYLOAD_SITL_SIGNING_KEY or none
    gcs_system_id: int = DEFAULT_GCS_SYSTEM_ID       # whose commands the vehicles take (MAV_GCS_SYSID)
    enforce_gcs_system_id: bool = True               # MAV_OPTIONS bit 0: drop every other sender's (link_guard)


@dataclass
class PlantStats:
    ticks: int = 0
    overruns: int = 0
    lockstep_timeouts: int = 0
    lockstep_timeout_at_s: list = field(default_factory=list)  # sim time of each timeout and what it waited for
    latency_ms: list = field(default_factory=list)
    ticks_without_setpoint: int = 0
    slack_ticks: int = 0
    outcome: str = "running"
    flight_started_s: float | None = None
    flight_ended_s: float | None = None
    flight_wall_s: float | None = None  # wall-clock seconds from the flight's start to its end (lockstep throughput)
    release_thrust_ratio: float | None = None  # the vehicles' summed thrust over the system's weight when the stand let go
    inbox_overflows: int = 0  # datagrams dropped because INBOX_LIMIT were already waiting (a flood)
    handler_errors: dict = field(default_factory=dict)  # "TYPE: Exception" -> messages an autopilot failed on


class PlantServer:
    def __init__(self, config: PlantConfig):
        self.config = config
        self.system = s = config.system
        self.plant: CompiledPlant | None = None  # compiled in run(), once a ground controller can see us start
        n = s.n
        self.dt = 1.0 / config.physics_rate_hz
        self.steps_per_tick = int(round(config.physics_rate_hz / config.telemetry_rate_hz))
        if abs(self.steps_per_tick * config.telemetry_rate_hz - config.physics_rate_hz) > 1e-6:
            raise ValueError("physics_rate_hz must be a whole multiple of telemetry_rate_hz")
        self.state = config.initial_state or resting_state(n, x0=(1.0, 4.8, 0.0))
        self.state.check_manifold()
        self.stand_position = self.state.x0.copy()
        self.ground_down = (self.state.x0[2] + 0.2) if config.ground_down_m is None else config.ground_down_m
        # Each vehicle's autopilot (its profile: ideal, ardupilot or px4), and per profile a fleet
        # whose compiled kernel runs their inner loops every physics step.
        # Real firmware flies the vehicles config.firmware names; the plant is their physics.
        firmware = tuple(config.firmware) or (None,) * n
        if len(firmware) != n:
            raise ValueError(f"firmware: {len(firmware)} entries for {n} vehicles")
        on_firmware = {i for i, spec in enumerate(firmware) if spec is not None}
        self.fleets, self.vehicles = make_fleets(s, vehicle_clocks(n, config.clock_seed), config.telemetry_rate_hz,
                                                 config.setpoint_timeout_s, skip=on_firmware)
        self.firmware_fleets: list[FirmwareFleet] = []
        for kind in sorted({spec.kind for spec in firmware if spec is not None}):
            specs = [(i, spec) for i, spec in enumerate(firmware) if spec is not None and spec.kind == kind]
            paths = {spec.path for _, spec in specs}
            if len(paths) > 1:
                raise ValueError(f"firmware: one {kind} build per plant, got {sorted(map(str, paths))}")
            fleet = FIRMWARE_FLEETS[kind]([i for i, _ in specs], s, paths.pop(), config.firmware_dir, self.dt,
                                          seed=config.clock_seed)
            self.firmware_fleets.append(fleet)
            self.fleets.append(fleet)
            for autopilot in fleet.autopilots:
                self.vehicles[autopilot.index] = autopilot
        self._thrust = np.zeros(n)
        self._moment = np.zeros((n, 3))
        self._kinematics = None  # (state, vehicle positions, velocities) of the state last computed
        ports = config.vehicle_ports or tuple(14560 + 10 * i for i in range(n))
        self.endpoints = [UdpEndpoint((config.bind_host, ports[i]), int(s.vehicle_ids[i]), AUTOPILOT_COMPONENT_ID)
                          for i in range(n)]
        # Signatures and senders are checked for the emulated vehicles; a firmware checks its own.
        # Each vehicle is an autopilot of its own, with its own stream table; its link id is its index.
        key = load_key(config.signing_key_file)
        store = timestamp_store_for(config.signing_key_file, "plant") if key else None
        self.signings = [None if key is None or i in on_firmware else Signing(key, store, start_ahead_s=AUTOPILOT_START_AHEAD_S)
                         for i in range(n)]
        for i, signing in enumerate(self.signings):
            if signing is not None:
                self.endpoints[i].use_signing(signing, link_id=i)
        if key is not None:
            log.info("MAVLink signing on (key %s)", key_id(key))
        self.guards = [None if i in on_firmware else
                       LinkGuard(int(s.vehicle_ids[i]), config.gcs_system_id, config.enforce_gcs_system_id)
                       for i in range(n)]
        self.phase = zenoh_link.PHASE_HELD
        self.sim_time = 0.0
        self._flight_started_wall: float | None = None  # time.monotonic() when the stand let go
        self.flight_start = None
        self.seq = 0
        self.stats = PlantStats()
        self.tension = np.zeros(n)
        self.slack_events = np.zeros(n, dtype=np.uint32)
        self._slack = np.zeros(n, dtype=bool)
        self._tick_sent_ns: dict[int, int] = {}
        self._tick_answered: set = set()
        # What the receiving thread has read: from each vehicle's ground station (the address its
        # telemetry goes to) and its firmware, always queued and handled first; from anyone else,
        # bounded. A flood from elsewhere then cannot push the ground station's setpoints out.
        self._inbox_trusted: queue.SimpleQueue = queue.SimpleQueue()
        self._inbox: queue.SimpleQueue = queue.SimpleQueue()
        self._stop = threading.Event()
        self._next_emit = {}
        self._applied = (np.zeros(n), np.zeros((n, 3)))
        self._step_index = 0
        self._flight_start_step = 0
        plan = impairment.parse(config.impair, [int(v) for v in s.vehicle_ids])
        self.impairment_plan = plan
        active = not plan.is_null
        ids = [int(v) for v in s.vehicle_ids]
        # Two random streams per uplink: setpoints, which come once per tick, and the rest (heartbeats,
        # commands and their retries), which the ground station times by its wall clock. One stream
        # would let wall-clock traffic shift the setpoints' loss pattern, and lockstep runs with loss
        # would not repeat.
        self._uplinks = [(impairment.ImpairedLink(plan.link(v, "up"), plan.seed, 2 * i),
                          impairment.ImpairedLink(plan.link(v, "up"), plan.seed, 20_000 + i))
                         for i, v in enumerate(ids)] if active else None
        self._downlinks = [impairment.ImpairedLink(plan.link(v, "down"), plan.seed, 2 * i + 1) for i, v in enumerate(ids)] if active else None
        self._zenoh_impaired = impairment.ImpairedLink(plan.zenoh, plan.seed, 10_000) if active else None
        self._outgoing: list = []  # heap: (release sim time, order, kind, vehicle, data, address)
        self._incoming: list = []  # heap: (release sim time, order, vehicle, ReceivedMessage)
        self._order = itertools.count()
        self._raw_setpoint_tick = [-1] * n  # newest stamp of a setpoint datagram that reached each socket
        self._awaiting_tick: int | None = None  # lockstep: a payload sample of this tick was released to the GCS
        self._released_tick = -1  # the newest tick whose payload sample was released
        self._first_arrival: dict = {}  # (tick_ms, vehicle) -> (state sent ns, setpoint arrival ns), monotonic
        self._step_ns: list = []  # wall time of each flying physics step (incl. the autopilot)
        self._tick_ns: list = []  # wall time of each telemetry tick
        self._epoch_s = time.time()  # UTC of sim_time 0, for SYSTEM_TIME

    # -- lifecycle -------------------------------------------------------------------

    @property
    def vehicle_addresses(self) -> list[tuple]:
        return [e.address for e in self.endpoints]

    def stop(self, *_):
        self._stop.set()

    def run(self) -> PlantStats:
        import zenoh

        cfg = self.config
        keys = zenoh_link.keys(cfg.zenoh_prefix)
        session = zenoh_link.open_session(zenoh_link.session_config(list(cfg.zenoh_listen), list(cfg.zenoh_connect),
                                                                   cfg.zenoh_config_file, cfg.zenoh_mode),
                                          ", ".join(cfg.zenoh_connect))
        try:
            # Up but not ready: on a cold numba cache the kernels take tens of seconds to compile, and
            # a ground controller waiting for us can tell that from "no plant there" by this token.
            starting = session.liveliness().declare_token(keys.starting)
            started = time.monotonic()
            self.plant = CompiledPlant(self.system)  # the model, compiled; sitl_plant.integrator.step is its reference
            position, velocity = self.plant.vehicle_kinematics(self.state)
            for fleet in self.fleets:
                fleet.warm_up(self.plant.state_arrays(self.state), position, velocity, self.dt)
            log.info("kernels ready in %.1f s", time.monotonic() - started)
            for fleet in self.firmware_fleets:  # each instance booted on the stand before we are ready
                fleet.start(self._sensors_at_rest, self._stop)
            self._session = session
            self._pub_payload = session.declare_publisher(keys.payload, congestion_control=zenoh.CongestionControl.DROP, express=True)
            self._pub_links = session.declare_publisher(keys.links, congestion_control=zenoh.CongestionControl.DROP, express=True)
            token = session.liveliness().declare_token(keys.alive)
            starting.undeclare()
            receiver = threading.Thread(target=self._receive_loop, name="mavlink-rx", daemon=True)
            receiver.start()
            log.info("plant up: %d vehicles at %s, GCS %s, zenoh %s, %s", self.system.n, self.vehicle_addresses,
                     cfg.gcs_address, cfg.zenoh_listen or cfg.zenoh_connect, "lockstep" if cfg.lockstep else f"real time x{cfg.speed}")
            self._main_loop()
            token.undeclare()
        except FirmwareFailed:
            self.stats.outcome = "firmware failed"
            raise
        finally:
            self._stop.set()
            for signing in self.signings:
                if signing is not None:
                    signing.save()
            session.close()
            for e in self.endpoints:
                e.close()
            for fleet in self.firmware_fleets:
                fleet.close()
            self._write_stats()
        return self.stats

    # -- receiving -------------------------------------------------------------------

    def _receive_loop(self):
        """Timestamp datagrams as they arrive; the main loop handles them between physics steps."""
        socks = {e.sock: (i, False) for i, e in enumerate(self.endpoints)}
        for fleet in self.firmware_fleets:  # and what the firmwares send, to pass on
            socks.update({sock: (i, True) for sock, i in fleet.telemetry_sockets()})
        while not self._stop.is_set():
            try:
                ready, _, _ = select.select(list(socks), [], [], 0.05)
            except (OSError, ValueError):
                return
            for sock in ready:
                i, from_firmware = socks[sock]
                for _ in range(RECEIVE_BURST):  # then the next socket: a flood on one cannot starve the others
                    try:
                        data, address = sock.recvfrom(65536)
                    except (BlockingIOError, InterruptedError):
                        break
                    except OSError:
                        break
                    item = (i, data, address, time.monotonic_ns(), from_firmware)
                    if from_firmware or address == self.vehicles[i].gcs_address:
                        self._inbox_trusted.put(item)
                    elif self._inbox.qsize() >= INBOX_LIMIT:
                        self.stats.inbox_overflows += 1  # a flood: dropped here, not queued without end
                    else:
                        self._inbox.put(item)

    def _process_inbox(self):
        """What arrived, up to INBOX_PER_CALL datagrams (called every physics step, and while lockstep
        waits), the ground stations' and firmwares' first: the physics goes on under a flood from
        elsewhere, which waits in the inbox or is dropped."""
        for _ in range(INBOX_PER_CALL):
            try:
                i, data, address, arrival_ns, from_firmware = self._inbox_trusted.get_nowait()
            except queue.Empty:
                try:
                    i, data, address, arrival_ns, from_firmware = self._inbox.get_nowait()
                except queue.Empty:
                    return
            if from_firmware:
                self._relay_from_firmware(i, data, address)
                continue
            guard = self.guards[i]
            for rx in self.endpoints[i].decode(data, address, arrival_ns):
                if guard is not None and not guard.admit(rx):
                    continue
                if rx.message.get_type() == "SET_ATTITUDE_TARGET":
                    stamp = self._answered_tick(i, rx.message)
                    self._raw_setpoint_tick[i] = max(self._raw_setpoint_tick[i], stamp)
                    self._tick_answered.add((stamp, i))  # the ground controller answered this state (before impairment)
                if self._uplinks is None:
                    self._handle(i, rx)
                    continue
                link = self._uplinks[i][0 if rx.message.get_type() == "SET_ATTITUDE_TARGET" else 1]
                for release, item in link.offer(rx, self.sim_time, self._flight_time()):
                    if release <= self.sim_time + 1e-12:
                        self._handle(i, item)
                    else:
                        heapq.heappush(self._incoming, (release, next(self._order), i, item))

    def _relay_from_firmware(self, i, data, address):
        """A firmware vehicle's datagram: noted (its HEARTBEAT), passed on from the vehicle's socket."""
        vehicle = self.vehicles[i]
        self._fleet_of(i).note_source(i, address)
        vehicle.from_firmware(data)
        self._send(i, data, vehicle.gcs_address or self.config.gcs_address)

    def _fleet_of(self, i):
        return next(f for f in self.firmware_fleets if i in f.indices)

    def _answered_tick(self, i, msg) -> int:
        """The tick whose state a setpoint answers: by its stamp, on the vehicle's clock; for a firmware
        vehicle, the newest state sent (a ground station cannot be expected to know which of the
        firmware's own messages came from which plant tick)."""
        if self._is_firmware(i):
            return self._released_tick
        return self._state_tick_ms(i, int(msg.time_boot_ms))

    def _is_firmware(self, i) -> bool:
        return getattr(self.vehicles[i], "to_firmware", None) is not None

    def _handle(self, i, rx):
        vehicle = self.vehicles[i]
        msg = rx.message
        if not vehicle.addressed_to_us(msg):
            return  # for another vehicle or component: each autopilot has its own rules
        guard = self.guards[i]
        if guard is None or guard.may_redirect_telemetry(rx):
            vehicle.gcs_address = rx.address
        before, armed_before = vehicle.accepted, vehicle.armed
        try:
            vehicle.handle(msg, self.sim_time, lambda m, i=i, a=rx.address: self._send(i, self.endpoints[i].pack(m), a))
        except Exception as exc:  # a message no rule foresaw: counted and dropped, never the end of the loop
            self._handler_error(vehicle, msg, exc)
            return
        if guard is not None:
            guard.handled(rx, armed_before, vehicle.armed)
        if vehicle.accepted > before:
            self._record_latency(vehicle, rx.arrival_ns)

    def _handler_error(self, vehicle, msg, exc: Exception) -> None:
        key = f"{msg.get_type()}: {type(exc).__name__}"
        if key not in self.stats.handler_errors:
            log.error("vehicle %d: %s from %d/%d raised %r; dropped (and every such message from now on, counted)",
                      vehicle.system_id, msg.get_type(), msg.get_srcSystem(), msg.get_srcComponent(), exc)
        self.stats.handler_errors[key] = self.stats.handler_errors.get(key, 0) + 1

    def _flight_time(self) -> float | None:
        return None if self.flight_start is None else (self._step_index - self._flight_start_step) * self.dt

    def _send(self, i, data: bytes, address, state_tick_ms: int | None = None) -> None:
        """A MAVLink packet from vehicle i, through its downlink impairment.

        ``state_tick_ms``: the packet carries the state of that tick (ATTITUDE_QUATERNION),
        which in lockstep the ground controller is then waited for to answer.
        """
        if self._downlinks is None:
            self._release_mavlink(i, data, address, state_tick_ms)
            return
        for release, item in self._downlinks[i].offer(data, self.sim_time, self._flight_time()):
            if release <= self.sim_time + 1e-12:
                self._release_mavlink(i, item, address, state_tick_ms)
            else:
                heapq.heappush(self._outgoing, (release, next(self._order), "mavlink", (i, state_tick_ms), item, address))

    def _release_mavlink(self, i, data, address, state_tick_ms):
        self.endpoints[i].send_raw(data, address)
        # A vehicle's state alone is answered only while no payload sample is on its way (a Zenoh gap):
        # otherwise the ground controller rightly waits for that sample, and so would we.
        if state_tick_ms is not None and not any(entry[2] == "payload" for entry in self._outgoing):
            self._awaiting_tick = max(self._awaiting_tick or -1, state_tick_ms)

    def _put(self, samples: tuple, tick_ms: int) -> None:
        """This tick's (payload, links, Zenoh timestamp) samples, through the Zenoh impairment.

        Both come from one source over one path, so they share one fate (delay, loss,
        duplication): the ground controller never holds half a tick.
        """
        if self._zenoh_impaired is None:
            self._release_samples(samples, tick_ms)
            return
        for release, item in self._zenoh_impaired.offer(samples, self.sim_time, self._flight_time()):
            if release <= self.sim_time + 1e-12:
                self._release_samples(item, tick_ms)
            else:
                heapq.heappush(self._outgoing, (release, next(self._order), "payload", tick_ms, item, None))

    def _release_samples(self, samples: tuple, tick_ms: int) -> None:
        payload, links, stamp = samples
        # Links first: when the payload sample arrives its tick is complete. Both carry the Zenoh
        # timestamp (wall clock) of the tick's measurement, as a motion-capture system stamps its
        # frames: a receiver can tell how old a sample is however long it was under way.
        self._pub_links.put(links, timestamp=stamp)
        self._pub_payload.put(payload, timestamp=stamp)
        self._awaiting_tick = max(self._awaiting_tick or -1, tick_ms)
        self._released_tick = max(self._released_tick, tick_ms)

    def _flush(self) -> None:
        """Deliver the delayed packets whose time has come, in both directions."""
        now = self.sim_time + 1e-12
        while self._incoming and self._incoming[0][0] <= now:
            _, _, i, rx = heapq.heappop(self._incoming)
            self._handle(i, rx)
        while self._outgoing and self._outgoing[0][0] <= now:
            _, _, kind, a, data, address = heapq.heappop(self._outgoing)
            if kind == "mavlink":
                self._release_mavlink(a[0], data, address, a[1])
            else:
                self._release_samples(data, a)

    def _state_tick_ms(self, i: int, stamp_ms: int) -> int:
        """The telemetry tick (plant ms) whose state a setpoint stamped ``stamp_ms`` answers.

        The ground station stamps each setpoint with the time of the state it was computed
        from, on that vehicle's own clock (its mapping of our clock onto the vehicle's).
        """
        period_ms = 1000.0 / self.config.telemetry_rate_hz
        sim_ms = self.vehicles[i].clock.sim_time(stamp_ms / 1e3) * 1e3
        return int(round(round(sim_ms / period_ms) * period_ms))

    def _record_latency(self, vehicle, arrival_ns):
        tick = (self._released_tick if self._is_firmware(vehicle.index)
                else self._state_tick_ms(vehicle.index, vehicle.setpoint.time_boot_ms))
        sent = self._tick_sent_ns.get(tick)
        if sent is not None and self.phase == zenoh_link.PHASE_FLYING:
            self.stats.latency_ms.append((arrival_ns - sent) / 1e6)
            if (tick, vehicle.index) not in self._first_arrival:
                self._first_arrival[(tick, vehicle.index)] = (sent, arrival_ns)

    # -- main loop -------------------------------------------------------------------

    def _main_loop(self):
        cfg = self.config
        wall_dt = self.dt / cfg.speed
        next_wall = time.monotonic()
        step_index = 0
        while not self._stop.is_set():
            self._process_inbox()
            if step_index % self.steps_per_tick == 0:
                t0 = time.perf_counter_ns()
                self._tick()
                self._tick_ns.append(time.perf_counter_ns() - t0)
            self._flush()
            if self._locked() and self._awaiting_tick is not None:
                self._wait_for_setpoints(self._awaiting_tick)
                next_wall = time.monotonic()
            self._awaiting_tick = None
            t0 = time.perf_counter_ns()
            self._physics_step()
            if self.phase == zenoh_link.PHASE_FLYING:
                self._step_ns.append(time.perf_counter_ns() - t0)
            step_index += 1
            self._step_index = step_index
            self.sim_time = step_index * self.dt
            if cfg.duration_s is not None and self.sim_time >= cfg.duration_s:
                break
            if not self._locked():
                next_wall += wall_dt
                delay = next_wall - time.monotonic()
                if delay > 0:
                    time.sleep(delay)
                elif step_index % self.steps_per_tick == 0 and delay < -wall_dt:
                    self.stats.overruns += 1  # a telemetry tick starts more than one physics step late
                if delay < -0.1:  # far behind (the machine stalled): resynchronize rather than sprint
                    next_wall = time.monotonic()

    def _locked(self) -> bool:
        """Lockstep holds the clock for the ground station in flight; with real firmware, from the start:
        a firmware's state at take-off depends on when in its time each command reached it."""
        return self.config.lockstep and (self.phase == zenoh_link.PHASE_FLYING or bool(self.firmware_fleets))

    def _wait_for_setpoints(self, tick: int):
        """Lockstep: hold simulated time until the ground controller has answered the state of ``tick``.

        Waits up to the lockstep timeout for the first setpoint computed from that
        state, then at most ``LOCKSTEP_STRAGGLER_S`` for the other armed vehicles that it
        answered last tick (the ground controller sends a cycle's setpoints back to back,
        and sends none to a vehicle whose data it holds too old). Counted on arrival at the sockets, before
        any uplink impairment, so lost setpoints do not stall the simulation.
        """
        deadline = time.monotonic() + self.config.lockstep_timeout_s
        first_seen = None
        previous_tick = tick - int(round(self.steps_per_tick * self.dt * 1000))
        flying = self.phase == zenoh_link.PHASE_FLYING
        while not self._stop.is_set():
            self._process_inbox()
            # In flight the armed vehicles; before it (real firmware), whichever the ground station answers.
            candidates = [i for i, v in enumerate(self.vehicles) if v.armed] if flying else list(range(len(self.vehicles)))
            answered = [i for i in candidates if self._raw_setpoint_tick[i] >= tick]
            # Vehicles the ground controller answered last tick are expected now; one it has stopped
            # answering (stale or lost) is not waited for, or the straggler wait would pace every tick.
            expected = [i for i in candidates if self._raw_setpoint_tick[i] >= previous_tick] or (candidates if flying else [])
            if all(i in answered for i in expected):
                return
            now = time.monotonic()
            if answered and first_seen is None:
                first_seen = now
            if first_seen is not None and now - first_seen > LOCKSTEP_STRAGGLER_S:
                return
            if now > deadline:
                self.stats.lockstep_timeouts += 1
                self.stats.lockstep_timeout_at_s.append(
                    [round(self.sim_time, 3), self.phase, sorted(set(expected) - set(answered))])
                return
            time.sleep(0.0001)

    def _restart_impairment(self):
        """The links' random draws start at the flight's start: the set-up before it runs on the wall
        clock (commands, retries, held telemetry), and its traffic must not shift them."""
        if self._uplinks is None:
            return
        for link in [*itertools.chain.from_iterable(self._uplinks), *self._downlinks, self._zenoh_impaired]:
            link.restart_random_stream()

    def _physics_step(self):
        """Every vehicle's inner loop, then (flying) the coupled model, one physics step.

        While the system is held on its stand the state is frozen, but the autopilots run (arming
        delays, spool-up), and the stand lets go on a telemetry tick once every vehicle is ready.
        """
        state = self.state
        arrays = self.plant.state_arrays(state)
        if self._kinematics is None or self._kinematics[0] is not state:
            self._kinematics = (state, *self.plant.vehicle_kinematics(state))
        _, position, velocity = self._kinematics
        if self.firmware_fleets:  # each firmware's motor outputs for this state, before the forces
            sensors = _once(lambda: self._sensors(state, position, velocity))
            for fleet in self.firmware_fleets:
                fleet.exchange(self._step_index, self.sim_time, sensors)
        for fleet in self.fleets:
            fleet.forces(arrays, position, velocity, self.dt, self._thrust, self._moment)
        if self.phase == zenoh_link.PHASE_HELD:
            # Start on a telemetry tick, so that ticks fall on whole control periods of flight time.
            at_tick = self._step_index % self.steps_per_tick == 0
            if at_tick and all(v.ready_to_fly for v in self.vehicles):
                self.phase = zenoh_link.PHASE_FLYING
                self.flight_start = self.sim_time
                self._flight_start_step = self._step_index
                self.stats.flight_started_s = self.sim_time
                self._flight_started_wall = time.monotonic()
                self.stats.release_thrust_ratio = float(self._thrust.sum() / (self.system.total_mass * self.system.gravity))
                log.info("flight started at t=%.3f s", self.sim_time)
                self._broadcast(mavlink.MAV_SEVERITY_NOTICE, f"flight started at t={self.sim_time:.3f}s")
            return
        if self.phase != zenoh_link.PHASE_FLYING:
            return
        self.state = self.plant.step(state, self._thrust, self._moment, self.dt)
        self._applied = (self._thrust.copy(), self._moment.copy())
        self._kinematics = (self.state, *self.plant.vehicle_kinematics(self.state))  # for the next step too
        self._check_end(self._kinematics[1])

    def _sensors(self, state, position, velocity):
        """Every vehicle's attitude, gyro, specific force, position and velocity, as its firmware's
        sensors take them: on the stand (and after the flight's end) at rest; in flight under the
        thrusts and moments of the last step."""
        if self.phase == zenoh_link.PHASE_FLYING:
            accel = self.plant.vehicle_accelerations(state, *self._applied)
        else:
            accel = np.zeros((self.system.n, 3))
        return state.R, state.Omega, sensor_frame(state.R, accel, self.system.gravity), position, velocity

    def _sensors_at_rest(self):
        _, position, velocity = self._kinematics or (None, *self.plant.vehicle_kinematics(self.state))
        return self._sensors(self.state, position, velocity)

    def _update_tensions(self):
        """Link tensions of the current state under the inputs in force (once per telemetry tick)."""
        if self.phase != zenoh_link.PHASE_FLYING:
            return
        thrust, moment = self._applied
        self.tension = self.plant.accelerations(self.state, thrust, moment).tension
        slack = self.tension <= 0.0
        self.slack_events += (slack & ~self._slack).astype(np.uint32)
        self.stats.slack_ticks += int(slack.any())
        self._slack = slack

    def _check_end(self, positions):
        """A crash when the payload or a vehicle (``positions`` (n, 3), NED) reaches the ground; a landing
        when all are disarmed with the payload slow and on its stand."""
        st = self.state
        if st.x0[2] >= self.ground_down or positions[:, 2].max() >= self.ground_down:
            what = "payload" if st.x0[2] >= self.ground_down else f"vehicle {int(np.argmax(positions[:, 2]) + 1)}"
            self._end(zenoh_link.PHASE_CRASHED, "crash", f"CRASH: {what} hit the ground at t={self.sim_time:.3f}s")
        elif (np.linalg.norm(st.x0 - self.stand_position) < self.config.stand_radius_m and np.linalg.norm(st.v0) < 0.3
              and not any(v.armed for v in self.vehicles)):
            self._end(zenoh_link.PHASE_LANDED, "landed", f"landed on the stand at t={self.sim_time:.3f}s")

    def _end(self, phase, outcome, text):
        self.phase = phase
        self.stats.outcome = outcome
        self.stats.flight_ended_s = self.sim_time
        if self.flight_start is not None:
            self.stats.flight_wall_s = time.monotonic() - self._flight_started_wall
        log.warning(text)
        self._broadcast(mavlink.MAV_SEVERITY_CRITICAL if outcome == "crash" else mavlink.MAV_SEVERITY_NOTICE, text)

    def _broadcast(self, severity, text):
        for i, v in enumerate(self.vehicles):
            if self._is_firmware(i):
                continue  # its MAVLink is the firmware's own: the plant adds nothing in its name
            self._send(i, self.endpoints[i].pack(statustext(severity, text)), v.gcs_address or self.config.gcs_address)

    # -- outgoing telemetry ----------------------------------------------------------

    def _tick(self):
        """Telemetry for this instant: MAVLink per vehicle, payload and links over Zenoh, timers."""
        self.stats.ticks += 1
        for fleet in self.firmware_fleets:
            fleet.check_alive()
        tick_ms = int(round(self.sim_time * 1000))
        flying = self.phase == zenoh_link.PHASE_FLYING
        if flying and self._step_index == self._flight_start_step + self.steps_per_tick:
            self._restart_impairment()  # the first tick of telemetry in flight
        if flying and self._tick_sent_ns:
            prev = max(self._tick_sent_ns)
            # a control period is missed when some armed vehicle got no setpoint computed from its state
            self.stats.ticks_without_setpoint += int(any((prev, v.index) not in self._tick_answered
                                                         for v in self.vehicles if v.armed))
        st = self.state
        s = self.system
        self._update_tensions()
        # Build this tick's state messages first, then stamp the state time and send them back to
        # back: the stamp marks when the state leaves the plant.
        quats = rotation_to_quaternion(st.R)
        addresses = [v.gcs_address or self.config.gcs_address for v in self.vehicles]
        boot_ms = [v.clock.boot_ms(self.sim_time) for v in self.vehicles]
        attitude = [(i, self.endpoints[i].pack(mavlink.MAVLink_attitude_quaternion_message(boot_ms[i], *quats[i], *st.Omega[i])),
                     addresses[i]) for i in range(s.n) if self._due(i, ATTITUDE_QUATERNION_ID)]
        payload_bytes, link_bytes = self._zenoh_samples()
        self._tick_sent_ns[tick_ms] = time.monotonic_ns()
        for i, data, address in attitude:  # the ground controller's inputs first
            self._send(i, data, address, tick_ms)
        self._put((payload_bytes, link_bytes, self._session.new_timestamp()), tick_ms)
        if len(self._tick_sent_ns) > 2000:
            for k in sorted(self._tick_sent_ns)[:1000]:
                del self._tick_sent_ns[k]
            self._tick_answered = {a for a in self._tick_answered if a[0] in self._tick_sent_ns}
        xi = vehicle_positions(s.attach, s.link_length, st)
        vi = vehicle_velocities(s.attach, s.link_length, st)
        for i, v in enumerate(self.vehicles):
            address, endpoint = addresses[i], self.endpoints[i]
            send = lambda m, i=i, a=address, endpoint=endpoint: self._send(i, endpoint.pack(m), a)
            v.update(self.sim_time, send)
            if self.guards[i] is not None and not v.armed:
                self.guards[i].vehicle_disarmed()  # landed or a failsafe: nobody flies it now
            if self._due(i, LOCAL_POSITION_NED_ID):
                send(mavlink.MAVLink_local_position_ned_message(boot_ms[i], *xi[i], *vi[i]))
            if self._due(i, ATTITUDE_TARGET_ID) and (target := v.attitude_target(boot_ms[i])) is not None:
                send(target)
            if self._due(i, HEARTBEAT_ID):
                send(v.heartbeat())
            if self._due(i, SYSTEM_TIME_ID):
                # The simulated world's UTC (a GPS would give it): the wall clock at our start plus sim time.
                send(mavlink.MAVLink_system_time_message(int((self._epoch_s + self.sim_time) * 1e6), boot_ms[i]))
            if self._due(i, EKF_STATUS_REPORT_ID):
                send(v.ekf_status_report())
            if self._due(i, SYS_STATUS_ID):
                send(mavlink.MAVLink_sys_status_message(0, 0, 0, int(min(1000, 1000 * self.stats.overruns / max(1, self.stats.ticks))),
                                                        16800, -1, -1, 0, 0, 0, 0, 0, 0))

    def _due(self, i, message_id) -> bool:
        interval = self.vehicles[i].intervals_us.get(message_id, -1)
        if interval < 0:
            return False
        key = (i, message_id)
        due_at = self._next_emit.get(key, 0.0)
        if self.sim_time + 1e-9 >= due_at:
            self._next_emit[key] = max(due_at + interval / 1e6, self.sim_time) if due_at else self.sim_time + interval / 1e6
            return True
        return False

    def _zenoh_samples(self) -> tuple[bytes, bytes]:
        st = self.state
        # From whole step counts, so that lockstep runs see bit-identical trajectory times.
        flight_time = 0.0 if self.flight_start is None else (self._step_index - self._flight_start_step) * self.dt
        header = zenoh_link.Header(self.seq, self.sim_time, flight_time, self.phase)
        self.seq += 1
        return (zenoh_link.encode_payload(header, st.x0, st.v0, st.R0, st.Omega0),
                zenoh_link.encode_links(header, st.q, st.omega, self.tension, self.slack_events))

    # -- report ----------------------------------------------------------------------

    def report(self) -> dict:
        lat = np.array(self.stats.latency_ms)
        return {
            "outcome": self.stats.outcome,
            "sim_time_s": self.sim_time,
            "flight_started_s": self.stats.flight_started_s,
            "flight_ended_s": self.stats.flight_ended_s,
            "flight_wall_s": self.stats.flight_wall_s,
            "release_thrust_ratio": self.stats.release_thrust_ratio,
            "ticks": self.stats.ticks,
            "overruns": self.stats.overruns,
            "lockstep_timeouts": self.stats.lockstep_timeouts,
            "lockstep_timeout_at_s": self.stats.lockstep_timeout_at_s[:100],
            "ticks_without_setpoint": self.stats.ticks_without_setpoint,
            "slack_ticks": self.stats.slack_ticks,
            "inbox_overflows": self.stats.inbox_overflows,
            "handler_errors": self.stats.handler_errors,
            "slack_events": self.slack_events.tolist(),
            "latency_ms": {
                "count": int(lat.size),
                "p50": float(np.percentile(lat, 50)) if lat.size else None,
                "p99": float(np.percentile(lat, 99)) if lat.size else None,
                "max": float(lat.max()) if lat.size else None,
            },
            "impairment": self._impairment_report(),
            "physics_step_ms": _percentiles(self._step_ns, 1e-6),
            "setpoint_timeline": [[tick, i, sent, arrival] for (tick, i), (sent, arrival) in self._first_arrival.items()],
            "telemetry_tick_ms": _percentiles(self._tick_ns, 1e-6),
            "vehicles": [{**v.report(), "bad_datagrams": self.endpoints[i].counters.bad_datagrams,
                          **({"link_guard": self.guards[i].report()} if self.guards[i] is not None else {}),
                          **({"signing": self.signings[i].report()} if self.signings[i] is not None else {})}
                         for i, v in enumerate(self.vehicles)],
            "firmware": [fleet.report() for fleet in self.firmware_fleets],
        }

    def _impairment_report(self) -> dict | None:
        if self._uplinks is None:
            return None
        ids = [int(v) for v in self.system.vehicle_ids]
        report = self.impairment_plan.as_dict(ids)
        report["counters"] = {
            **{f"vehicle {v} up": impairment.merged_counters([link.counters for link in self._uplinks[i]])
               for i, v in enumerate(ids)},
            **{f"vehicle {v} down": self._downlinks[i].counters.as_dict() for i, v in enumerate(ids)},
            "zenoh": self._zenoh_impaired.counters.as_dict(),
        }
        return report

    def _write_stats(self):
        if self.config.stats_file:
            Path(self.config.stats_file).write_text(json.dumps(self.report(), indent=2))


def _once(compute):
    """``compute`` called at most once, however often the result is asked for."""
    result = []

    def get():
        if not result:
            result.append(compute())
        return result[0]
    return get


def _percentiles(values, scale=1.0) -> dict:
    if not values:
        return {"count": 0}
    a = np.asarray(values, dtype=float) * scale
    return {"count": int(a.size), "p50": float(np.percentile(a, 50)), "p99": float(np.percentile(a, 99)), "max": float(a.max())}


def run(config: PlantConfig) -> int:
    """Run the plant until SIGINT/SIGTERM or ``duration_s``; returns the process exit code."""
    import sys

    # Let the receiver thread take the GIL from the physics promptly to timestamp arrivals; shorter
    # intervals cut the GCS-to-plant leg further but make physics ticks late more often.
    sys.setswitchinterval(1e-4)
    server = PlantServer(config)
    signal.signal(signal.SIGINT, server.stop)
    signal.signal(signal.SIGTERM, server.stop)
    server.run()
    return 0
