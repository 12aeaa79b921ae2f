"""Vehicles flown by real autopilot firmware: the plant is their physics and passes their MAVLink on.

``sitl-plant --firmware ardupilot[=PATH]`` (or ``px4[=DIR]``) starts one firmware process per
vehicle (:mod:`.processes`) and serves as each one's simulator: ArduPilot's JSON interface
(:mod:`.ardupilot_json`) or PX4's ``simulator_mavlink`` (:mod:`.px4_simulator`). Every physics
step (every fourth for PX4, at its 250 Hz sensor rate) each instance gets its vehicle's state
at the plant's time and answers with its motor outputs computed from it; the coupled model
steps only once every instance has answered, so n firmwares share one clock, the plant's.
The outputs turn the vehicle's rotors (:mod:`sitl_plant.motors`).

The firmware's MAVLink goes through the plant: its telemetry port is a socket of the plant's,
which passes every datagram on, unchanged, from the vehicle's own UDP socket (the one an
emulated vehicle would use), and passes back what the ground station sends there. So a ground
station talks to a firmware vehicle exactly as to an emulated one, and the plant's lockstep,
impairment and counters work for both.

Before the plant announces itself ready it boots every instance ("pre-roll"): at rest on the
stand, as fast as the firmware goes, until each has sent its first HEARTBEAT. Each firmware's
clock then reads the plant's time plus that pre-roll, exactly (:class:`sitl_plant.clock.BootClock`).

A firmware that dies is reported (plant log, stats) and its rotors stop; the plant goes on.
"""

from __future__ import annotations

import logging
import shutil
import socket
import tempfile
import time
from pathlib import Path

import numpy as np

from protocol.geometry import rotation_to_quaternion
from protocol.mavlink_link import mavlink, waiting_datagrams

from ..autopilots.base import Autopilot, Fleet, Setpoint
from ..clock import BootClock
from ..motors import AIRFRAME, MAX_ROTORS, airframe_record, rotor_forces
from . import processes, tuning
from .ardupilot_json import JsonLink
from .px4_simulator import SimulatorLink

log = logging.getLogger("sitl_plant")

EXCHANGE_TIMEOUT_S = 2.0  # longest wait for one instance's answer to one step (ArduPilot resends after ~1 s)
BOOT_TIMEOUT_S = 120.0  # from start to its first HEARTBEAT
PX4_SENSOR_PERIOD_S = 0.004  # HIL_SENSOR at 250 Hz (IMU_INTEG_RATE in px4-rc.simulator); HIL_GPS every 25th
PX4_BOOT_PACE = 4.0  # before PX4 answers, its sensors come at this many times real time



class FirmwareFailed(RuntimeError):
    """A firmware instance did not start, or stopped; the message says which and where its log is."""


class FirmwareVehicle(Autopilot):
    """A vehicle whose autopilot is a firmware process: the plant only passes its MAVLink on.

    It reads what goes by, without changing it: the firmware's HEARTBEAT (armed, mode) and the
    ground station's setpoints (counted, for the plant's lockstep and latency figures).
    """

    def __init__(self, index: int, system_id: int, profile: str, to_firmware):
        super().__init__(index, system_id, BootClock(0.0, 0.0), 200.0)
        self.profile = profile
        self.to_firmware = to_firmware  # send(bytes) to the firmware's telemetry port
        self._mode = 0
        self.forwarded = 0
        self.relayed = 0
        self.spun_up = False  # set by the fleet: every rotor started (and the firmware's ramp done)
        self.turning_for_s = None  # time since the last of its rotors reached its ESC's start, this arming
        self.rotors_started = np.zeros(MAX_ROTORS, dtype=bool)  # each rotor at its ESC's start once, this arming
        self.outputs_armed = False  # set by the fleet: its motor outputs say it is armed
        self.heartbeat_armed = False  # what its last HEARTBEAT said
        self._parser = mavlink.MAVLink(None)
        self._parser.robust_parsing = True

    def default_intervals(self, telemetry_rate_hz: float) -> dict[int, int]:
        return {}  # the firmware sends its own streams

    @property
    def armed(self) -> bool:
        """From its motor outputs (set by the fleet every exchange), not from its HEARTBEAT: that comes
        once a second, when the firmware's MAVLink thread gets to it, and the plant's decisions on it
        (the stand's release, lockstep) must fall on the same step every run."""
        return self.outputs_armed

    @property
    def custom_mode(self) -> int:
        return self._mode

    @property
    def ready_to_fly(self) -> bool:
        """Armed, with its rotors turning."""
        return self.outputs_armed and self.spun_up

    def addressed_to_us(self, msg) -> bool:
        return True  # the firmware applies its own rules

    def handle(self, msg, now_s: float, reply) -> None:
        self.to_firmware(bytes(msg.get_msgbuf()))
        self.forwarded += 1
        if msg.get_type() == "SET_ATTITUDE_TARGET":
            self.accepted += 1  # passed on; the firmware itself decides whether it takes it
            self.setpoint = Setpoint(np.eye(3), np.zeros(3), float(msg.thrust), int(msg.time_boot_ms), int(msg.type_mask))

    def from_firmware(self, data: bytes) -> bool:
        """Note what the firmware's datagram says of it (its HEARTBEAT: armed, mode); True if it held one."""
        self.relayed += 1
        if not _holds_heartbeat(data):
            return False  # nothing to read, and no time spent parsing
        self._parser.buf, self._parser.buf_index = bytearray(), 0
        try:
            messages = self._parser.parse_buffer(data) or []
        except Exception:
            return False
        seen = False
        for msg in messages:
            if (msg.get_type() == "HEARTBEAT" and msg.get_srcSystem() == self.system_id
                    and msg.type != mavlink.MAV_TYPE_GCS):
                self.heartbeat_armed = bool(msg.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED)
                self._mode = int(msg.custom_mode)
                seen = True
        return seen

    def heartbeat(self):
        return None

    def report(self) -> dict:
        return {**super().report(), "heartbeat_armed": self.heartbeat_armed, "forwarded_to_firmware": self.forwarded,
                "relayed_from_firmware": self.relayed}


class FirmwareFleet(Fleet):
    """The firmware vehicles of one kind: processes, physics links, telemetry sockets, rotors."""

    kind = "firmware"
    step_period_s = 0.0  # physics time between two exchanges (0: every step)
    # How long every rotor must have been past its ESC's start before the vehicle counts as ready to
    # fly (the stand lets go): the firmware's own throttle ramp after that, if it has one.
    throttle_ramp_s = 0.0

    def __init__(self, indices, system, path: Path, workroot: Path | None, dt: float):
        self.system = system
        self.path = Path(path)
        self._own_workroot = workroot is None
        self.workroot = Path(tempfile.mkdtemp(prefix=f"{self.kind}-")) if workroot is None else Path(workroot) / self.kind
        self.workroot.mkdir(parents=True, exist_ok=True)
        self.dt = dt
        self.period_steps = max(1, int(round(self.step_period_s / dt))) if self.step_period_s else 1
        if self.step_period_s and abs(self.period_steps * dt - self.step_period_s) > 1e-9:
            raise ValueError(f"{self.kind} firmware needs a physics rate that is a multiple of {1 / self.step_period_s:g} Hz")
        n = len(indices)
        self.frames = np.zeros(n, AIRFRAME)
        self.rotor_command = np.zeros((n, MAX_ROTORS))
        self.actuator = np.zeros((n, MAX_ROTORS))
        self._thrust = np.zeros(n)
        self._moment = np.zeros((n, 3))
        self.dead: set[int] = set()
        self.processes: list = []
        self.logs: list[Path] = []
        self.base_us = np.zeros(n, dtype=np.int64)  # each firmware's clock at the plant's time 0
        self.exchanges = np.zeros(n, dtype=np.int64)
        self.timeouts = np.zeros(n, dtype=np.int64)
        self.telemetry = []  # per vehicle: the plant's socket the firmware sends its MAVLink to
        self.firmware_address: list = [None] * n
        autopilots = []
        for row, i in enumerate(indices):
            self.frames[row] = airframe_record(system.airframes[i])
            sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            sock.bind(("127.0.0.1", 0))
            sock.setblocking(False)
            self.telemetry.append(sock)
            autopilots.append(FirmwareVehicle(i, int(system.vehicle_ids[i]), self.kind,
                                              lambda data, row=row: self._to_firmware(row, data)))
        super().__init__(autopilots)

    # -- MAVLink relay -------------------------------------------------------------

    def _to_firmware(self, row: int, data: bytes) -> None:
        address = self.firmware_address[row] or self.default_firmware_address(row)
        if address is not None and row not in self.dead:
            try:
                self.telemetry[row].sendto(data, address)
            except OSError:
                pass

    def default_firmware_address(self, row: int):
        """Where to reach the firmware's MAVLink before it has sent anything (None: wait for it)."""
        return None

    def telemetry_sockets(self) -> list[tuple[socket.socket, int]]:
        """(socket, vehicle index) of each firmware's MAVLink, for the plant's receiver thread."""
        return [(sock, a.index) for sock, a in zip(self.telemetry, self.autopilots)]

    def note_source(self, index: int, address) -> None:
        self.firmware_address[self._row(index)] = address

    def _row(self, index: int) -> int:
        return int(np.nonzero(self.indices == index)[0][0])

    def _drain_telemetry(self) -> None:
        """Read the firmwares' MAVLink ourselves (before the plant's receiver runs): their HEARTBEATs."""
        for row, sock in enumerate(self.telemetry):
            for data, address in waiting_datagrams(sock):
                self.firmware_address[row] = address
                if self.autopilots[row].from_firmware(data):
                    self._heard[row] = True

    # -- processes -----------------------------------------------------------------

    def start(self, sensors, stop_event) -> None:
        """Start every instance and boot it on the stand (``sensors()``: the state at rest, as
        :meth:`exchange` takes it) until each has sent a HEARTBEAT; then set the clocks."""
        self._heard = [False] * len(self.autopilots)
        self.launch()
        self.preroll(sensors, stop_event)
        for row, autopilot in enumerate(self.autopilots):
            autopilot.clock = BootClock(self.base_us[row] / 1e6, 0.0)
        log.info("%s: %d instances up; clocks at plant time 0: %s ms", self.kind, len(self.autopilots),
                 [int(b // 1000) for b in self.base_us])

    def launch(self) -> None:
        raise NotImplementedError

    def preroll(self, sensors, stop_event) -> None:
        raise NotImplementedError

    def _workdir(self, row: int) -> Path:
        d = self.workroot / f"vehicle-{self.autopilots[row].system_id}"
        d.mkdir(parents=True, exist_ok=True)
        return d

    def _open_log(self, row: int):
        path = self._workdir(row) / "firmware.log"
        self.logs.append(path)
        return open(path, "wb")

    def _started(self, row: int, proc) -> None:
        """Keep the process; its pid goes beside its log, for whoever needs to find it (a test kills one)."""
        self.processes.append(proc)
        (self._workdir(row) / "firmware.pid").write_text(f"{proc.pid}\n")

    def _exited(self, row: int) -> str | None:
        proc = self.processes[row]
        if proc.poll() is None:
            return None
        return f"vehicle {self.autopilots[row].system_id}: {self.kind} exited with code {proc.returncode}{self._log_tail(row)}"

    def _log_tail(self, row: int, lines: int = 12) -> str:
        try:
            text = self.logs[row].read_text(errors="replace").splitlines()[-lines:]
        except (OSError, IndexError):
            return ""
        return "; its log ends:\n    " + "\n    ".join(text) if text else ""

    def check_alive(self) -> None:
        """Report an instance whose process has exited, once; its rotors stop."""
        for row in range(len(self.processes)):
            if row not in self.dead and (reason := self._exited(row)):
                self._declare_dead(row, reason)

    def _declare_dead(self, row: int, reason: str) -> None:
        self.dead.add(row)
        self.actuator[row] = 0.0
        self.autopilots[row].outputs_armed = False
        log.error("%s; its rotors stop", reason)

    # -- physics -------------------------------------------------------------------

    def exchange(self, step_index: int, t: float, sensors) -> None:
        """Every instance's answer to the state at plant time ``t`` (if this step is one of its steps):
        ``sensors()`` gives (R, gyro, specific force, position, velocity) of every vehicle."""
        if step_index % self.period_steps:
            return
        R, gyro, accel, pos, vel = sensors()
        rows = [r for r in range(len(self.autopilots)) if r not in self.dead]
        for row in rows:
            i = self.autopilots[row].index
            try:
                self._send(row, int(self.base_us[row]) + int(round(t * 1e6)), R[i], gyro[i], accel[i], pos[i], vel[i])
            except ConnectionError as exc:
                # An instance that died between two checks of its process: its socket says so first
                # (a broken pipe), and it is reported as check_alive would, not raised out of the plant.
                self._declare_dead(row, f"vehicle {self.autopilots[row].system_id}: {self.kind}: {exc}")
        for row in rows:
            if row not in self.dead:
                self._receive_outputs(row)

    def _receive_outputs(self, row: int) -> None:
        try:
            got = self._receive(row, EXCHANGE_TIMEOUT_S)
        except (ConnectionError, OSError) as exc:
            self._declare_dead(row, f"vehicle {self.autopilots[row].system_id}: {self.kind}: {exc}")
            return
        if got:
            self.exchanges[row] += 1
            return
        self.timeouts[row] += 1
        if reason := self._exited(row):
            self._declare_dead(row, reason)
        else:
            log.warning("vehicle %d: %s gave no outputs within %.1f s; the last ones stay", self.autopilots[row].system_id,
                        self.kind, EXCHANGE_TIMEOUT_S)

    def _send(self, row, firmware_us, R, gyro, accel, pos, vel) -> None:
        raise NotImplementedError

    def _receive(self, row: int, timeout_s: float) -> bool:
        raise NotImplementedError

    def forces(self, state_arrays, vehicle_position, vehicle_velocity, dt, thrust, moment) -> None:
        rotor_forces(self.frames, self.rotor_command, self.actuator, dt, self._thrust, self._moment)
        for row, autopilot in enumerate(self.autopilots):
            f = self.frames[row]
            # Each rotor once at its ESC's start, not all at one step: an armed ESC keeps a started motor
            # turning at idle. On the stand a firmware that has detected take-off winds its rate
            # integrators up against the frozen attitude (PX4: "Takeoff detected" during the stand's
            # hold; measured: two motors of two vehicles at PWM 1000 for good), and one rotor can sit
            # at its minimum while the others pass their start.
            autopilot.rotors_started[:f["rotors"]] |= self.actuator[row, :f["rotors"]] >= f["spin_min"]
            turning = bool(np.all(autopilot.rotors_started[:f["rotors"]]))
            if not autopilot.outputs_armed:
                autopilot.rotors_started[:] = False
                autopilot.turning_for_s = None
            elif turning and autopilot.turning_for_s is None:
                autopilot.turning_for_s = 0.0
            elif autopilot.turning_for_s is not None:
                autopilot.turning_for_s += dt
            # Not "every rotor still past it": held on the stand, the firmware's rate integrators wind up
            # (the vehicle cannot answer them) and some rotor is soon back at its minimum for good.
            autopilot.spun_up = autopilot.turning_for_s is not None and autopilot.turning_for_s >= self.throttle_ramp_s
        thrust[self.rows] = self._thrust
        moment[self.rows] = self._moment

    def report(self) -> dict:
        return {"kind": self.kind, "binary": str(self.path),
                "vehicles": [{"id": a.system_id, "exchanges": int(self.exchanges[r]), "timeouts": int(self.timeouts[r]),
                              "dead": r in self.dead, "clock_at_plant_zero_us": int(self.base_us[r])}
                             for r, a in enumerate(self.autopilots)]}

    def _make_links(self, make) -> None:
        """``self.links``: each row's physics link, ``make(row)``. If one cannot be made (its port taken:
        PortInUseError) the ones made so far are closed and the work folder removed before the error goes
        on: the plant never started, and nothing else would."""
        self.links = []
        try:
            for row in range(len(self.autopilots)):
                self.links.append(make(row))
        except BaseException:
            self.close()
            raise

    def close(self) -> None:
        processes.stop(self.processes)
        for sock in self.telemetry:
            sock.close()
        if self._own_workroot:
            shutil.rmtree(self.workroot, ignore_errors=True)


class ArduPilotFirmwareFleet(FirmwareFleet):
    """ArduCopter SITL instances on the plant's physics (``--model JSON``), one per vehicle (ArduPilot's
    SITL adds its own sensor noise, ``SIM_*_RND``, to the state it is given)."""

    kind = "ardupilot"
    # AP_MotorsMulticopter::output_logic: GROUND_IDLE brings the rotors to MOT_SPIN_MIN, then
    # SPOOLING_UP ramps the throttle limit from 0 over MOT_SPOOL_TIME (0.5 s, the default our
    # arducopter.parm keeps). Let go as soon as the rotors pass their start, the payload fell with
    # 11 % of its weight carried (release_thrust_ratio 0.11) and hit the ground 1.1 s later.
    throttle_ramp_s = 0.5

    def __init__(self, indices, system, path, workroot, dt, seed: int = 0):
        super().__init__(indices, system, path, workroot, dt)
        self._make_links(lambda row: JsonLink())

    def parameter_file(self, row: int) -> Path:
        """This vehicle's parameters (:func:`.tuning.ardupilot_parameters`), written to its directory."""
        i = self.autopilots[row].index
        text = tuning.ardupilot_parameters(self.system.airframes[i], np.diag(self.system.vehicle_inertia[i]),
                                           float(tuning.hover_thrust_fraction(self.system)[i]))
        path = self._workdir(row) / "cooperative-lift.parm"
        path.write_text(text)
        return path

    def launch(self) -> None:
        for row, autopilot in enumerate(self.autopilots):
            parm = self.parameter_file(row)
            port = self.telemetry[row].getsockname()[1]
            self._started(row, processes.start_arducopter(self.path, self._workdir(row), row, autopilot.system_id,
                                                          [processes.COPTER_PARM, parm], self.links[row].port, port,
                                                          self._open_log(row)))

    def preroll(self, sensors, stop_event) -> None:
        n = len(self.autopilots)
        deadline = time.monotonic() + BOOT_TIMEOUT_S
        for row in range(n):  # the first servo packet: the firmware has booted
            while not self.links[row].receive(0.2):
                if reason := self._exited(row):
                    raise FirmwareFailed(reason)
                if time.monotonic() > deadline or stop_event.is_set():
                    raise FirmwareFailed(f"vehicle {self.autopilots[row].system_id}: no servo packet from {self.path} "
                                         f"on UDP {self.links[row].port} within {BOOT_TIMEOUT_S:g} s{self._log_tail(row)}")
        R, gyro, accel, pos, vel = sensors()
        step_us = int(round(self.dt * 1e6))
        clock = 0
        while not all(self._heard):
            clock += step_us
            for row, autopilot in enumerate(self.autopilots):
                i = autopilot.index
                self._send(row, clock, R[i], gyro[i], accel[i], pos[i], vel[i])
            for row in range(n):
                if not self._receive(row, EXCHANGE_TIMEOUT_S):
                    raise FirmwareFailed(self._exited(row) or f"vehicle {self.autopilots[row].system_id}: ArduCopter "
                                         f"stopped answering while booting{self._log_tail(row)}")
            if clock % 100_000 == 0:
                self._drain_telemetry()
                if time.monotonic() > deadline or stop_event.is_set():
                    missing = [a.system_id for a, h in zip(self.autopilots, self._heard) if not h]
                    raise FirmwareFailed(f"no HEARTBEAT from ArduCopter vehicles {missing} within {BOOT_TIMEOUT_S:g} s")
        self.base_us[:] = clock + step_us

    def _send(self, row, firmware_us, R, gyro, accel, pos, vel) -> None:
        self.links[row].answer(firmware_us, gyro, accel, pos, vel, rotation_to_quaternion(R))

    def _receive(self, row: int, timeout_s: float) -> bool:
        link = self.links[row]
        if not link.receive(timeout_s):
            return False
        # AP_MotorsMatrix outputs: motor j on channel j, 1000-2000 us (MOT_PWM_MIN/MAX)
        rotors = int(self.frames[row]["rotors"])
        self.actuator[row, :rotors] = np.clip((link.pwm[:rotors] - 1000.0) / 1000.0, 0.0, 1.0)
        # Disarmed, AP_MotorsMulticopter::output_min holds every motor at MOT_PWM_MIN; armed, at least MOT_SPIN_ARM.
        self.autopilots[row].outputs_armed = bool(np.any(link.pwm[:rotors] > 1000))
        return True

    def report(self) -> dict:
        out = super().report()
        for entry, link in zip(out["vehicles"], self.links):
            entry.update(servo_packets=link.packets, repeated_packets=link.repeats, bad_packets=link.bad_packets)
        return out

    def close(self) -> None:
        super().close()
        for link in self.links:
            link.close()


class PX4FirmwareFleet(FirmwareFleet):
    """PX4 SITL instances on the plant's physics (``simulator_mavlink``), one per vehicle."""

    kind = "px4"
    step_period_s = PX4_SENSOR_PERIOD_S

    def __init__(self, indices, system, path, workroot, dt, seed: int = 0):
        super().__init__(indices, system, path, workroot, dt)
        self._make_links(lambda row: SimulatorLink(row, int(system.vehicle_ids[indices[row]]), seed))
        self._answering = [False] * len(indices)  # PX4 has begun answering each HIL_SENSOR (its lockstep)
        self._sensor_count = np.zeros(len(indices), dtype=np.int64)

    def default_firmware_address(self, row: int):
        return ("127.0.0.1", 18570 + row)  # its GCS link's own port (px4-rc.mavlink)

    def romfs(self) -> Path:
        """A ROMFS for these instances (:func:`.processes.px4_romfs`) with an airframe per vehicle
        (:func:`.tuning.px4_airframe`)."""
        hover = tuning.hover_thrust_fraction(self.system)
        airframes = {}
        for row, autopilot in enumerate(self.autopilots):
            i = autopilot.index
            airframes[self.airframe_number(row)] = (
                f"cooperative_lift_{autopilot.system_id}",
                tuning.px4_airframe(self.system.airframes[i], np.diag(self.system.vehicle_inertia[i]), float(hover[i]),
                                    autopilot.system_id))
        return processes.px4_romfs(self.path, self.workroot / "etc", airframes)

    @staticmethod
    def airframe_number(row: int) -> int:
        return 22000 + row

    def launch(self) -> None:
        etc = self.romfs()
        for row, autopilot in enumerate(self.autopilots):
            env = {"PX4_SYS_AUTOSTART": str(self.airframe_number(row)), "PX4_GCS_REMOTE_PORT": str(self.telemetry[row].getsockname()[1])}
            for key in ("PX4_SIMULATOR", "PX4_SIM_MODEL", "PX4_SIM_HOST_ADDR", "PX4_SIM_HOSTNAME"):
                env[key] = ""
            self._started(row, processes.start_px4(self.path, self._workdir(row), row, env, self._open_log(row), etc=etc))

    def preroll(self, sensors, stop_event) -> None:
        n = len(self.autopilots)
        deadline = time.monotonic() + BOOT_TIMEOUT_S
        for row in range(n):
            while not self.links[row].accept(0.2):
                if reason := self._exited(row):
                    raise FirmwareFailed(reason)
                if time.monotonic() > deadline or stop_event.is_set():
                    raise FirmwareFailed(f"vehicle {self.autopilots[row].system_id}: PX4 did not connect to TCP "
                                         f"{self.links[row].port} within {BOOT_TIMEOUT_S:g} s{self._log_tail(row)}")
        R, gyro, accel, pos, vel = sensors()
        step_us = int(round(PX4_SENSOR_PERIOD_S * 1e6))
        clock = 0
        started = time.monotonic()
        while not (all(self._heard) and all(self._answering)):
            clock += step_us
            for row, autopilot in enumerate(self.autopilots):
                i = autopilot.index
                self._send(row, clock, R[i], gyro[i], accel[i], pos[i], vel[i])
            for row in range(n):
                if self._answering[row] and not self._receive(row, EXCHANGE_TIMEOUT_S):
                    raise FirmwareFailed(self._exited(row) or f"vehicle {self.autopilots[row].system_id}: PX4 "
                                         f"stopped answering while booting{self._log_tail(row)}")
                if not self._answering[row] and self._receive(row, 0.0):
                    self._answering[row] = True
            if not all(self._answering):  # booting: its tasks run on the wall clock, so do not race them
                lag = started + clock / 1e6 / PX4_BOOT_PACE - time.monotonic()
                if lag > 0:
                    time.sleep(lag)
            if clock % 100_000 == 0:
                self._drain_telemetry()
                for row in range(n):
                    if reason := self._exited(row):
                        raise FirmwareFailed(reason)
                if time.monotonic() > deadline or stop_event.is_set():
                    raise FirmwareFailed(f"PX4 vehicles not up within {BOOT_TIMEOUT_S:g} s: HEARTBEAT {self._heard}, "
                                         f"answering {self._answering}")
        self.base_us[:] = clock + step_us

    def _send(self, row, firmware_us, R, gyro, accel, pos, vel) -> None:
        self._sensor_count[row] += 1
        with_gps = self._sensor_count[row] % 25 == 1  # 10 Hz
        try:
            self.links[row].send_sensors(firmware_us, gyro, accel, R, pos, vel, with_gps)
        except OSError as exc:
            raise ConnectionError(f"cannot send to PX4: {exc}") from exc

    def _receive(self, row: int, timeout_s: float) -> bool:
        link = self.links[row]
        if not self._answering[row] and timeout_s > 0:
            timeout_s = 0.0  # not in lockstep yet: nothing to wait for
        if not link.receive(timeout_s):
            return False
        f = self.frames[row]
        rotors = int(f["rotors"])
        # PX4's motor outputs in [0, 1] (PWMSim: (pwm - 1000) / 1000) span the ESC's calibrated range;
        # SimulatorMavlink::actuator_controls_from_outputs zeroes them when disarmed and sets mode bit
        # 128 when armed. Armed, 0 is the range's bottom, PWM_MAIN_MIN: a real ESC idles there, turning
        # without thrust (a motor commanded to zero by a saturated mixer keeps turning). Disarmed: stopped.
        u = np.clip(link.controls[:rotors], 0.0, 1.0)
        self.actuator[row, :rotors] = np.where(link.armed, f["spin_min"] + u * (f["spin_max"] - f["spin_min"]), 0.0)
        self.autopilots[row].outputs_armed = link.armed  # HIL_ACTUATOR_CONTROLS.mode bit 128
        return True

    def _receive_outputs(self, row: int) -> None:
        if not self._answering[row]:
            self._answering[row] = self.links[row].receive(0.0)
            return
        super()._receive_outputs(row)

    def report(self) -> dict:
        out = super().report()
        for entry, link in zip(out["vehicles"], self.links):
            entry.update(sensor_messages=link.sensors_sent, actuator_messages=link.replies)
        return out

    def close(self) -> None:
        super().close()
        for link in self.links:
            link.close()


def _holds_heartbeat(data: bytes) -> bool:
    """Whether a datagram of MAVLink frames holds a HEARTBEAT (message id 0), read from the frame
    headers alone (MAVLink 2: 0xFD, length, flags, ..., 24-bit id at bytes 7-9; MAVLink 1: 0xFE, id at 5)."""
    k, end = 0, len(data)
    while k + 6 < end:
        magic = data[k]
        if magic == 0xFD:
            if k + 9 < end and data[k + 7] == 0 and data[k + 8] == 0 and data[k + 9] == 0:
                return True
            k += 12 + data[k + 1] + (13 if data[k + 2] & 0x01 else 0)
        elif magic == 0xFE:
            if data[k + 5] == 0:
                return True
            k += 8 + data[k + 1]
        else:
            return True  # not frames as we know them: let the parser judge
    return False


FLEETS = {"ardupilot": ArduPilotFirmwareFleet, "px4": PX4FirmwareFleet}


def sensor_frame(R: np.ndarray, accel: np.ndarray, gravity: float) -> np.ndarray:
    """What every vehicle's accelerometer measures: the specific force (n, 3), m/s^2, body FRD, its
    acceleration less gravity (the link's pull is part of it): ``R^T (a - g e3)``."""
    f = accel.copy()
    f[:, 2] -= gravity
    return np.einsum("nji,nj->ni", R, f)
