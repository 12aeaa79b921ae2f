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

Here: the server, its main loop, the physics step and the telemetry tick. Its options and
counters are :mod:`.plant_config`; receiving, handling and sending :mod:`.message_routing`;
lockstep :mod:`.lockstep`; the report :mod:`.plant_report`.
"""

from __future__ import annotations

import itertools
import logging
import math
import queue
import signal
import threading
import time

import numpy as np

from protocol.geometry import rotation_to_quaternion
from protocol.mavlink_link import AUTOPILOT_COMPONENT_ID, UdpEndpoint, mavlink, statustext
from protocol.mavlink_signing import AUTOPILOT_START_AHEAD_S, Signing, key_id, load_key, timestamp_store_for
from protocol.state import resting_state, vehicle_positions, vehicle_velocities
from protocol import impairment, zenoh_link

from .autopilots import make_fleets
from .autopilots.base import (
    ATTITUDE_QUATERNION_ID, ATTITUDE_TARGET_ID, EKF_STATUS_REPORT_ID, HEARTBEAT_ID, LOCAL_POSITION_NED_ID, SYS_STATUS_ID,
    SYSTEM_TIME_ID,
)
from .clock import vehicle_clocks
from .firmware.fleets import FLEETS as FIRMWARE_FLEETS, FirmwareFailed, FirmwareFleet, sensor_frame
from .integrator import CompiledPlant
from .link_guard import LinkGuard
from .lockstep import Lockstep, lockstep_timeout_for
from .message_routing import MessageRouting
from .plant_config import PlantConfig, PlantStats
from .plant_report import PlantReport

log = logging.getLogger("sitl_plant")


class PlantServer(MessageRouting, Lockstep, PlantReport):
    """The plant: the vehicles, the physics, the ticks; its traffic (:mod:`.message_routing`), lockstep
    (:mod:`.lockstep`) and report (:mod:`.plant_report`) are concerns of their own, mixed in."""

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
        try:
            for kind in sorted({spec.kind for spec in firmware if spec is not None}):
                specs = [(i, spec) for i, spec in enumerate(firmware) if spec is not None and spec.kind == kind]
                paths = {spec.path for _, spec in specs}
                if len(paths) > 1:
                    raise ValueError(f"firmware: one {kind} build per plant, got {sorted(map(str, paths))}")
                self.firmware_fleets.append(FIRMWARE_FLEETS[kind]([i for i, _ in specs], s, paths.pop(),
                                                                  config.firmware_dir, self.dt, seed=config.clock_seed))
        except BaseException:  # the plant never runs: the fleets made so far close their sockets and folders
            for fleet in self.firmware_fleets:
                fleet.close()
            raise
        for fleet in self.firmware_fleets:
            self.fleets.append(fleet)
            for autopilot in fleet.autopilots:
                self.vehicles[autopilot.index] = autopilot
        self._thrust = np.zeros(n)
        self._moment = np.zeros((n, 3))
        self._kinematics = None  # (state, vehicle positions, velocities) of the state last computed
        ports = config.vehicle_ports or tuple(14560 + 10 * i for i in range(n))
        self.endpoints = []
        try:  # a port taken (PortInUseError) or a bad key: what was made so far is closed before the error goes on
            for i in range(n):
                self.endpoints.append(UdpEndpoint((config.bind_host, ports[i]), int(s.vehicle_ids[i]),
                                                  AUTOPILOT_COMPONENT_ID))
            # Signatures and senders are checked for the emulated vehicles; a firmware checks its own.
            # Each vehicle is an autopilot of its own, with its own stream table; its link id is its index.
            key = load_key(config.signing_key_file)
            store = timestamp_store_for(config.signing_key_file, "plant") if key else None
        except BaseException:
            for e in self.endpoints:
                e.close()
            for fleet in self.firmware_fleets:
                fleet.close()
            raise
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
        self._last_tick_sent_ms: int | None = None  # the newest key of _tick_sent_ns (max() of 2000 keys cost 20 us a tick)
        self._tick_answered: set = set()
        # What has been read from the sockets (message_routing): from each vehicle's ground station (the
        # address its telemetry goes to) and its firmware, always queued and handled first; from anyone
        # else, bounded. A flood from elsewhere then cannot push the ground station's setpoints out.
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
        # Each MAVLink message id has its own random stream on each link (protocol.impairment.ImpairedLink):
        # heartbeats and commands, which the ground station times by its wall clock, and streams whose
        # phase was set while the plant ran held, cannot shift the loss pattern of the setpoints and
        # attitudes of a lockstep run.
        self._uplinks = [impairment.ImpairedLink(plan.link(v, "up"), plan.seed, 2 * i) for i, v in enumerate(ids)] if active else None
        self._downlinks = [impairment.ImpairedLink(plan.link(v, "down"), plan.seed, 2 * i + 1) for i, v in enumerate(ids)] if active else None
        self._zenoh_impaired = impairment.ImpairedLink(plan.zenoh, plan.seed, 10_000) if active else None
        self.lockstep_timeout_s = lockstep_timeout_for(config.lockstep_timeout_s, active, bool(self.firmware_fleets))
        self._outgoing: list = []  # heap: (release sim time, order, kind, vehicle, data, address)
        self._incoming: list = []  # heap: (release sim time, order, vehicle, ReceivedMessage)
        self._order = itertools.count()
        self._raw_setpoint_tick = [-1] * n  # newest stamp of a setpoint datagram that reached each socket
        # Lockstep's reckoning of which tick each setpoint answers (sitl_plant.lockstep.Lockstep._answers):
        self._newest_setpoint_ms = [-math.inf] * n  # the newest stamp, in plant ms, not rounded to a tick
        self._setpoint_arrivals = [0] * n
        self._credited: list = [None] * n  # in flight: (tick ms, stamp ms, arrivals) of the last answer credited
        self._disarm_asked = [False] * n  # the last arm/disarm command that reached each socket was a disarm
        self._awaiting_tick: int | None = None  # lockstep: a payload sample of this tick was released to the GCS
        self._flying_draws_from_ms: int | None = None  # the first tick whose setpoints draw from the flight's streams
        self._released_tick = -1  # the newest tick whose payload sample was released
        self._pub_tick_end = None  # lockstep: the tick-end publisher, declared in run()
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
            # In real time a late sample is worth less than a stalled plant: DROP (after about 1 ms of
            # back-pressure). In lockstep the plant waits for the ground controller anyway, and a
            # dropped sample costs it the lockstep input wait (0.5 s) and an exact run: a cold-cache
            # lockstep demo in a test run on two workers lost 2 of 5000 payload samples so, each answered 503 ms late
            # from dead reckoning (0.39 mm RMS instead of 0.131). BLOCK there.
            congestion = zenoh.CongestionControl.BLOCK if cfg.lockstep else zenoh.CongestionControl.DROP
            self._pub_payload = session.declare_publisher(keys.payload, congestion_control=congestion, express=True)
            self._pub_links = session.declare_publisher(keys.links, congestion_control=congestion, express=True)
            # Lockstep: after all of each tick (protocol.zenoh_link, "tick end"); unimpaired, it is no measurement.
            self._pub_tick_end = (session.declare_publisher(keys.tick_end, congestion_control=congestion, express=True)
                                  if self.config.lockstep else None)
            self._sockets = self._socket_sources()
            # Firmware flights keep the receiving thread in lockstep too: the firmware paces them, and its
            # relayed telemetry is stamped as it comes (message_routing's docstring).
            self._main_loop_reads = cfg.lockstep and not self.firmware_fleets
            if not self._main_loop_reads:
                threading.Thread(target=self._receive_loop, name="mavlink-rx", daemon=True).start()
            # Said before the token goes up: whoever sees the plant ready can read where its vehicles are
            # (a test read the log between the two on a loaded machine, and found no line).
            log.info("plant up: %d vehicles at %s, GCS %s, zenoh %s, %s", self.system.n, self.vehicle_addresses,
                     cfg.gcs_address, cfg.zenoh_listen or cfg.zenoh_connect, "lockstep" if cfg.lockstep else f"real time x{cfg.speed}")
            token = session.liveliness().declare_token(keys.alive)
            starting.undeclare()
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

    # -- main loop -------------------------------------------------------------------

    def _main_loop(self):
        cfg = self.config
        wall_dt = self.dt / cfg.speed
        next_wall = time.monotonic()
        step_index = 0
        while not self._stop.is_set():
            self._process_inbox()
            tick_step = step_index % self.steps_per_tick == 0
            if tick_step:
                t0 = time.perf_counter_ns()
                self._tick()
                self._tick_ns.append(time.perf_counter_ns() - t0)
            self._flush()
            if tick_step and self._pub_tick_end is not None:
                self._pub_tick_end.put(self._tick_end_sample(), timestamp=self._session.new_timestamp())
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

    def _restart_impairment(self, tick_ms: int):
        """The links' random draws start at the flight's start: the set-up before it runs on the wall
        clock (commands, retries, held telemetry), and its traffic must not shift them. Setpoints that
        answer ticks before ``tick_ms`` may still arrive after this, or not, as the processes' timing
        falls: they take draws of their own (``_uplink_draw_key``), so they cannot shift the new ones."""
        self._flying_draws_from_ms = tick_ms
        if self._uplinks is None:
            return
        for link in [*self._uplinks, *self._downlinks, self._zenoh_impaired]:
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
            self._restart_impairment(tick_ms)  # the first tick of telemetry in flight
        if flying and self._last_tick_sent_ms is not None:
            prev = self._last_tick_sent_ms
            # a control period is missed when some armed vehicle got no setpoint computed from its state
            self.stats.ticks_without_setpoint += int(any((prev, v.index) not in self._tick_answered
                                                         for v in self.vehicles if v.armed and not self._disarm_asked[v.index]))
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
        xi = vehicle_positions(s.attach, s.link_length, st)
        vi = vehicle_velocities(s.attach, s.link_length, st)

        def send_positions():
            for i in range(s.n):
                if self._due(i, LOCAL_POSITION_NED_ID):
                    self._send(i, self.endpoints[i].pack(mavlink.MAVLink_local_position_ned_message(
                        boot_ms[i], *xi[i], *vi[i])), addresses[i])

        payload_bytes, link_bytes = self._zenoh_samples()
        self._tick_sent_ns[tick_ms] = time.monotonic_ns()
        self._last_tick_sent_ms = tick_ms
        for i, data, address in attitude:  # the ground controller's inputs first
            self._send(i, data, address, tick_ms)
        if self.config.lockstep:
            # In lockstep the positions go before the Zenoh samples too: a cycle that rebuilds the links
            # from them (links stale) must find this tick's in every run, not as the processes' timing
            # falls. In real time they follow the samples, which are worth more the sooner they leave.
            send_positions()
        self._put((payload_bytes, link_bytes, self._session.new_timestamp()), tick_ms)
        if not self.config.lockstep:
            send_positions()
        if len(self._tick_sent_ns) > 2000:
            for k in sorted(self._tick_sent_ns)[:1000]:
                del self._tick_sent_ns[k]
            self._tick_answered = {a for a in self._tick_answered if a[0] in self._tick_sent_ns}
        for i, v in enumerate(self.vehicles):
            address, endpoint = addresses[i], self.endpoints[i]
            send = lambda m, i=i, a=address, endpoint=endpoint: self._send(i, endpoint.pack(m), a)
            v.update(self.sim_time, send)
            if self.guards[i] is not None and not v.armed:
                self.guards[i].vehicle_disarmed()  # landed or a failsafe: nobody flies it now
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
        requested = self.vehicles[i].requested
        if message_id in requested:  # asked for once (MAV_CMD_REQUEST_MESSAGE): now, and the stream keeps its time
            requested.discard(message_id)
            return True
        interval = self.vehicles[i].intervals_us.get(message_id, -1)
        if interval < 0:
            return False
        key = (i, message_id)
        due_at = self._next_emit.get(key, 0.0)
        if self.sim_time + 1e-9 >= due_at:
            self._next_emit[key] = max(due_at + interval / 1e6, self.sim_time) if due_at else self.sim_time + interval / 1e6
            return True
        return False

    def _tick_end_sample(self) -> bytes:
        return zenoh_link.encode_tick_end(zenoh_link.Header(self.stats.ticks, self.sim_time, self._flight_time() or 0.0, self.phase))

    def _zenoh_samples(self) -> tuple[bytes, bytes]:
        st = self.state
        # From whole step counts, so that lockstep runs see bit-identical trajectory times.
        flight_time = 0.0 if self.flight_start is None else (self._step_index - self._flight_start_step) * self.dt
        header = zenoh_link.Header(self.seq, self.sim_time, flight_time, self.phase)
        self.seq += 1
        return (zenoh_link.encode_payload(header, st.x0, st.v0, st.R0, st.Omega0),
                zenoh_link.encode_links(header, st.q, st.omega, self.tension, self.slack_events))


def _once(compute):
    """``compute`` called at most once, however often the result is asked for."""
    result = []

    def get():
        if not result:
            result.append(compute())
        return result[0]
    return get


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
