"""Attitude step responses of the real firmwares with their own built-in vehicles (no payload).

The ground truth for the emulated profiles: ``../shared/ardupilot/arducopter --model quad``
(ArduCopter SITL's built-in quad, ``SIM_Frame.cpp``, with ``copter.parm``) and
``../shared/px4`` with its SIH quad (``sihsim_quadx``). Each is flown as a user would fly
it in GUIDED_NOGPS / OFFBOARD with SET_ATTITUDE_TARGET at 50 Hz: up to a hover, then a
20 degree roll step, back level, the same in pitch, then a +90 degree yaw step; the attitude is read from
ATTITUDE at 200 Hz, timed by the firmware's own clock.
"""

from __future__ import annotations

import math
import shutil
import subprocess
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from protocol.mavlink_link import UdpEndpoint, command_long, gcs_heartbeat, mavlink
from sitl_plant.firmware.processes import ARDUCOPTER, COPTER_PARM, PX4_DIR, start_px4, stop as stop_processes

ROLL_STEP_DEG = 20.0
YAW_STEP_DEG = 90.0
SETPOINT_RATE_HZ = 50.0


@dataclass
class Recording:
    """Attitude (roll, pitch, yaw, rad) against the firmware's time (s), with when each step began."""

    t: list = field(default_factory=list)
    euler: list = field(default_factory=list)
    steps: dict = field(default_factory=dict)  # name -> start time (s)

    def arrays(self):
        return np.array(self.t), np.array(self.euler)


def quaternion_from_euler(roll: float, pitch: float, yaw: float) -> list[float]:
    cr, sr = math.cos(roll / 2), math.sin(roll / 2)
    cp, sp = math.cos(pitch / 2), math.sin(pitch / 2)
    cy, sy = math.cos(yaw / 2), math.sin(yaw / 2)
    return [cr * cp * cy + sr * sp * sy, sr * cp * cy - cr * sp * sy, cr * sp * cy + sr * cp * sy,
            cr * cp * sy - sr * sp * cy]


class Client:
    """A minimal ground station on one UDP socket: heartbeats, commands, setpoints, ATTITUDE in."""

    def __init__(self, target_system: int, target_component: int = 1):
        self.endpoint = UdpEndpoint(("127.0.0.1", 0), 255, 190)
        self.target = (target_system, target_component)
        self.address = None
        self.attitude = None  # (time s, roll, pitch, yaw)
        self.acks = {}
        self.texts = []
        self.heartbeat = None
        self.sys_status = None  # the newest SYS_STATUS
        self._next_heartbeat = 0.0

    @property
    def port(self) -> int:
        return self.endpoint.address[1]

    def poll(self, record: Recording | None = None) -> None:
        now = time.monotonic()
        if self.address is not None and now >= self._next_heartbeat:
            self._next_heartbeat = now + 1.0
            self.endpoint.send(gcs_heartbeat(), self.address)
        for rx in self.endpoint.receive():
            msg = rx.message
            if msg.get_srcSystem() != self.target[0]:
                continue
            self.address = rx.address
            kind = msg.get_type()
            if kind == "ATTITUDE":
                self.attitude = (msg.time_boot_ms / 1e3, msg.roll, msg.pitch, msg.yaw)
                if record is not None:
                    record.t.append(self.attitude[0])
                    record.euler.append(self.attitude[1:])
            elif kind == "COMMAND_ACK":
                self.acks.setdefault(msg.command, []).append(msg.result)
            elif kind == "STATUSTEXT":
                self.texts.append(msg.text)
            elif kind == "HEARTBEAT" and msg.type != mavlink.MAV_TYPE_GCS:
                self.heartbeat = msg
            elif kind == "SYS_STATUS":
                self.sys_status = msg

    def command(self, command: int, *params: float, wait_s: float = 2.0) -> int | None:
        self.acks.pop(command, None)
        self.endpoint.send(command_long(self.target[0], command, *params), self.address)
        end = time.monotonic() + wait_s
        while time.monotonic() < end:
            self.poll()
            if self.acks.get(command):
                return self.acks[command][-1]
            time.sleep(0.005)
        return None

    def set_param(self, name: str, value: float, param_type=mavlink.MAV_PARAM_TYPE_REAL32) -> None:
        self.endpoint.send(mavlink.MAVLink_param_set_message(self.target[0], self.target[1], name.encode(),
                                                             float(value), param_type), self.address)

    def setpoint(self, q, thrust: float, type_mask: int = 0b00000111) -> None:
        self.endpoint.send(mavlink.MAVLink_set_attitude_target_message(0, self.target[0], self.target[1], type_mask,
                                                                       q, 0.0, 0.0, 0.0, thrust), self.address)

    def close(self) -> None:
        self.endpoint.close()


def _fly_steps(client: Client, hover_thrust: float, climb_thrust: float, climb_s: float, record: Recording,
               settle_s: float = 3.0, hold_s: float = 3.0) -> None:
    """Setpoints at 50 Hz, paced by the firmware's clock (its ATTITUDE time): climb, settle, roll step,
    level, pitch step, level, yaw step."""
    def fly(duration_s, roll_deg, yaw_deg, thrust, name=None, pitch_deg=0.0):
        start = None
        next_send = 0.0
        while True:
            client.poll(record)
            if client.attitude is None:
                continue
            now = client.attitude[0]
            start = now if start is None else start
            if name is not None and name not in record.steps:
                record.steps[name] = now
            if now - start >= duration_s:
                return
            if now >= next_send:
                next_send = now + 1.0 / SETPOINT_RATE_HZ
                client.setpoint(quaternion_from_euler(math.radians(roll_deg), math.radians(pitch_deg),
                                                      math.radians(yaw_deg)), thrust)
            time.sleep(0.0005)

    fly(climb_s, 0.0, 0.0, climb_thrust)
    fly(settle_s, 0.0, 0.0, hover_thrust)
    tilted_thrust = hover_thrust if hover_thrust == 0.5 else hover_thrust / math.cos(math.radians(ROLL_STEP_DEG))
    fly(hold_s, ROLL_STEP_DEG, 0.0, tilted_thrust, "roll")
    fly(settle_s, 0.0, 0.0, hover_thrust)
    fly(hold_s, 0.0, 0.0, tilted_thrust, "pitch", pitch_deg=ROLL_STEP_DEG)
    fly(settle_s, 0.0, 0.0, hover_thrust)
    fly(hold_s, 0.0, YAW_STEP_DEG, hover_thrust, "yaw")


def ardupilot_steps(binary: Path = ARDUCOPTER, defaults: Path = COPTER_PARM, speedup: float = 1.0,
                    timeout_s: float = 180.0) -> Recording:
    """ArduCopter SITL, ``--model quad`` with ``copter.parm``, in GUIDED_NOGPS with GUID_OPTIONS 0
    (thrust as a climb rate; 0.5 holds the altitude)."""
    workdir = Path(tempfile.mkdtemp(prefix="arducopter-"))
    client = Client(target_system=1)
    proc = subprocess.Popen([str(binary), "--model", "quad", "--defaults", str(defaults), "-w", "--speedup", str(speedup),
                             "--serial0", f"udpclient:127.0.0.1:{client.port}", "--sysid", "1"],
                            cwd=workdir, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    record = Recording()
    deadline = time.monotonic() + timeout_s
    try:
        while client.address is None:
            client.poll()
            if time.monotonic() > deadline or proc.poll() is not None:
                raise RuntimeError("no MAVLink from arducopter")
            time.sleep(0.01)
        client.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, mavlink.MAVLINK_MSG_ID_ATTITUDE, 5000)
        client.set_param("GUID_OPTIONS", 0, mavlink.MAV_PARAM_TYPE_INT32)
        # The mode is set again before each try: at "ArduPilot Ready" the firmware resets it, and the
        # pre-arm checks pass only once its EKF has settled (tens of seconds).
        while True:
            client.command(mavlink.MAV_CMD_DO_SET_MODE, 1, 20)
            if client.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1) == mavlink.MAV_RESULT_ACCEPTED:
                break
            if time.monotonic() > deadline:
                raise RuntimeError(f"arming refused: {client.texts[-5:]}")
            time.sleep(1.0)
        if client.heartbeat is None or client.heartbeat.custom_mode != 20:
            client.command(mavlink.MAV_CMD_DO_SET_MODE, 1, 20)
        _fly_steps(client, hover_thrust=0.5, climb_thrust=0.75, climb_s=5.0, record=record)
    finally:
        client.close()
        stop_processes([proc], timeout_s=10.0)
        shutil.rmtree(workdir, ignore_errors=True)
    return record


def px4_steps(px4_dir: Path = PX4_DIR, hover_thrust: float = 0.49, timeout_s: float = 180.0) -> Recording:
    """PX4 SITL with its SIH quad (``sihsim_quadx``), in OFFBOARD with ``type_mask`` 7 (rates ignored)."""
    workdir = Path(tempfile.mkdtemp(prefix="px4-"))
    env = {"PX4_SYS_AUTOSTART": "10040", "PX4_SIM_MODEL": "sihsim_quadx", "PX4_SIMULATOR": "sihsim"}
    proc = start_px4(px4_dir, workdir, 0, env, subprocess.DEVNULL)
    client = Client(target_system=1)
    record = Recording()
    deadline = time.monotonic() + timeout_s
    try:
        while client.address is None:  # PX4 answers whoever talks to its GCS port
            client.endpoint.send(gcs_heartbeat(), ("127.0.0.1", 18570))
            client.poll()
            if time.monotonic() > deadline or proc.poll() is not None:
                raise RuntimeError("no MAVLink from px4")
            time.sleep(0.1)
        client.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, mavlink.MAVLINK_MSG_ID_ATTITUDE, 5000)
        level = quaternion_from_euler(0.0, 0.0, 0.0)
        end = time.monotonic() + 1.5
        while time.monotonic() < end:  # the offboard signal before the switch and the arming
            client.setpoint(level, 0.0)
            client.poll()
            time.sleep(0.02)
        while True:
            client.setpoint(level, 0.0)
            mode = client.command(mavlink.MAV_CMD_DO_SET_MODE, 1, 6, 0, wait_s=0.2)
            armed = client.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1, wait_s=0.2) if mode == 0 else None
            if armed == mavlink.MAV_RESULT_ACCEPTED:
                break
            if time.monotonic() > deadline:
                raise RuntimeError(f"OFFBOARD/arming refused: {client.texts[-5:]}")
            time.sleep(0.1)
        _fly_steps(client, hover_thrust=hover_thrust, climb_thrust=0.6, climb_s=2.0, record=record)
    finally:
        client.close()
        stop_processes([proc], timeout_s=10.0)
        shutil.rmtree(workdir, ignore_errors=True)
    return record


def step_metrics(t: np.ndarray, y: np.ndarray, start_s: float, target: float, window_s: float = 2.5) -> dict:
    """10-90 % rise time, time to 63 % and overshoot of ``y`` (rad) stepping from its value at ``start_s``
    to ``target`` (rad)."""
    sel = (t >= start_s) & (t <= start_s + window_s)
    tt, yy = t[sel] - start_s, y[sel]
    y0 = yy[0]
    frac = (yy - y0) / (target - y0)

    def first(level):
        idx = np.nonzero(frac >= level)[0]
        if not idx.size:
            return float("nan")
        k = idx[0]
        if k == 0:
            return 0.0
        return float(tt[k - 1] + (level - frac[k - 1]) / (frac[k] - frac[k - 1]) * (tt[k] - tt[k - 1]))

    return {"rise_s": first(0.9) - first(0.1), "t63_s": first(0.632), "overshoot_pct": float(100 * (frac.max() - 1)),
            "t10_s": first(0.1)}


def recording_metrics(record: Recording) -> dict:
    """Roll and yaw step metrics of a recording (the steps go to 20 degrees roll and to 90 degrees heading)."""
    t, e = record.arrays()
    yaw = np.unwrap(e[:, 2])
    k = np.searchsorted(t, record.steps["yaw"])
    yaw_target = yaw[k] + (math.radians(YAW_STEP_DEG) - yaw[k] + math.pi) % (2 * math.pi) - math.pi
    return {"roll": step_metrics(t, e[:, 0], record.steps["roll"], math.radians(ROLL_STEP_DEG)),
            "pitch": step_metrics(t, e[:, 1], record.steps["pitch"], math.radians(ROLL_STEP_DEG)),
            "yaw": step_metrics(t, yaw, record.steps["yaw"], yaw_target)}


if __name__ == "__main__":
    import json

    for name, run in (("ardupilot", ardupilot_steps), ("px4", px4_steps)):
        rec = run()
        print(name, json.dumps(recording_metrics(rec), indent=1))


def ardupilot_json_steps(vehicle, defaults: list[Path], binary: Path = ARDUCOPTER, timeout_s: float = 180.0) -> Recording:
    """The same flight with the real ArduCopter flying *our* physics (``--model JSON``): a free rigid body
    with ``vehicle``'s airframe (``bench.profile_steps.FreeVehicle``), through ``sitl_plant.firmware.ardupilot_json``."""
    import threading

    from sitl_plant.firmware.ardupilot_json import JsonLink
    from sitl_plant.motors import AIRFRAME, MAX_ROTORS, airframe_record, rotor_forces

    from .profile_steps import rigid_body_step

    workdir = Path(tempfile.mkdtemp(prefix="arducopter-json-"))
    client = Client(target_system=1)
    link = JsonLink(0)
    proc = subprocess.Popen([str(binary), "--model", "JSON:127.0.0.1", "--sim-port-out", str(link.port), "--defaults", ",".join(map(str, defaults)), "-w",
                             "--serial0", f"udpclient:127.0.0.1:{client.port}", "--sysid", "1"],
                            cwd=workdir, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    stop = threading.Event()
    frames = np.zeros(1, AIRFRAME)
    frames[0] = airframe_record(vehicle.airframe)
    command, actuator = np.zeros((1, MAX_ROTORS)), np.zeros((1, MAX_ROTORS))
    thrust, moment = np.zeros(1), np.zeros((1, 3))
    R, Om, pos, vel = np.eye(3), np.zeros(3), np.zeros(3), np.zeros(3)
    J, damping = np.array(vehicle.inertia_kgm2, dtype=float), np.array(vehicle.angular_damping_nms, dtype=float)
    dt = 1.0 / vehicle.physics_rate_hz

    def physics():
        t = 0.0
        while not stop.is_set():
            if not link.receive(0.5):
                continue
            actuator[0, :4] = (link.pwm[:4] - 1000.0) / 1000.0
            rotor_forces(frames, command, actuator, dt, thrust, moment)
            accel = rigid_body_step(R, Om, pos, vel, thrust[0], moment[0], J, damping, vehicle.mass_kg,
                                    vehicle.linear_drag_ns_m, vehicle.gravity_mps2, dt)
            t += dt
            specific = R.T @ (accel - np.array([0.0, 0.0, vehicle.gravity_mps2]))
            from protocol.geometry import rotation_to_quaternion
            link.answer(int(round(t * 1e6)), Om, specific, pos, vel, rotation_to_quaternion(R))

    thread = threading.Thread(target=physics, daemon=True)
    thread.start()
    record = Recording()
    deadline = time.monotonic() + timeout_s
    try:
        while client.address is None:
            client.poll()
            if time.monotonic() > deadline or proc.poll() is not None:
                raise RuntimeError("no MAVLink from arducopter")
            time.sleep(0.01)
        client.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, mavlink.MAVLINK_MSG_ID_ATTITUDE, 5000)
        client.set_param("GUID_OPTIONS", 0, mavlink.MAV_PARAM_TYPE_INT32)
        while True:
            client.command(mavlink.MAV_CMD_DO_SET_MODE, 1, 20)
            if client.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1) == mavlink.MAV_RESULT_ACCEPTED:
                break
            if time.monotonic() > deadline:
                raise RuntimeError(f"arming refused: {client.texts[-5:]}")
            time.sleep(1.0)
        _fly_steps(client, hover_thrust=0.5, climb_thrust=0.75, climb_s=5.0, record=record)
    finally:
        stop.set()
        thread.join(timeout=5)
        client.close()
        link.close()
        stop_processes([proc], timeout_s=10.0)
        shutil.rmtree(workdir, ignore_errors=True)
    return record


def px4_mavlink_steps(vehicle, airframe_text: str, px4_dir: Path = PX4_DIR, timeout_s: float = 180.0) -> Recording:
    """The same flight with the real PX4 flying *our* physics (``simulator_mavlink``, ``sitl_plant.firmware.
    px4_simulator``): a free rigid body with ``vehicle``'s airframe, the airframe file ``airframe_text``
    (``sitl_plant.firmware.tuning.px4_airframe``), HIL_SENSOR at 250 Hz, physics at 1 kHz."""
    import threading

    from sitl_plant.firmware.processes import px4_romfs
    from sitl_plant.firmware.px4_simulator import SimulatorLink
    from sitl_plant.motors import AIRFRAME, MAX_ROTORS, airframe_record, rotor_forces

    from .profile_steps import rigid_body_step

    workdir = Path(tempfile.mkdtemp(prefix="px4-mavlink-"))
    client = Client(target_system=1)
    link = SimulatorLink(0, 1)
    etc = px4_romfs(px4_dir, workdir / "etc", {22000: ("steps", airframe_text)}, telemetry=True)
    env = {"PX4_SYS_AUTOSTART": "22000", "PX4_GCS_REMOTE_PORT": str(client.port), "PX4_SIMULATOR": "", "PX4_SIM_MODEL": ""}
    proc = start_px4(px4_dir, workdir / "vehicle", 0, env, subprocess.DEVNULL, etc=etc)
    stop = threading.Event()
    frames = np.zeros(1, AIRFRAME)
    frames[0] = airframe_record(vehicle.airframe)
    f = frames[0]
    command, actuator = np.zeros((1, MAX_ROTORS)), np.zeros((1, MAX_ROTORS))
    thrust, moment = np.zeros(1), np.zeros((1, 3))
    R, Om, pos, vel = np.eye(3), np.zeros(3), np.zeros(3), np.zeros(3)
    J, damping = np.array(vehicle.inertia_kgm2, dtype=float), np.array(vehicle.angular_damping_nms, dtype=float)
    dt = 1.0 / vehicle.physics_rate_hz
    substeps = int(round(0.004 / dt))
    failure = []

    def physics():
        try:
            if not link.accept(60.0):
                raise RuntimeError("PX4 did not connect")
            t_us, answering, accel = 0, False, np.zeros(3)
            while not stop.is_set():
                t_us += 4000
                specific = R.T @ (accel - np.array([0.0, 0.0, vehicle.gravity_mps2]))
                link.send_sensors(t_us, Om, specific, R, pos, vel, with_gps=(t_us // 4000) % 25 == 1)
                if answering:
                    if not link.receive(5.0):
                        raise RuntimeError("PX4 stopped answering")
                else:
                    answering = link.receive(0.0)
                    time.sleep(0.001)
                u = np.clip(link.controls[:4], 0.0, 1.0)
                actuator[0, :4] = np.where(link.armed & (u > 0), f["spin_min"] + u * (f["spin_max"] - f["spin_min"]), 0.0)
                for _ in range(substeps):
                    rotor_forces(frames, command, actuator, dt, thrust, moment)
                    accel = rigid_body_step(R, Om, pos, vel, thrust[0], moment[0], J, damping, vehicle.mass_kg,
                                            vehicle.linear_drag_ns_m, vehicle.gravity_mps2, dt)
        except Exception as exc:  # reported by the caller
            failure.append(exc)

    thread = threading.Thread(target=physics, daemon=True)
    thread.start()
    record = Recording()
    try:
        _offboard_and_arm(client, proc, time.monotonic() + timeout_s, failure)
        hover = vehicle.mass_kg * vehicle.gravity_mps2 / vehicle.airframe.max_thrust_n
        _fly_steps(client, hover_thrust=hover, climb_thrust=min(0.9, 1.6 * hover), climb_s=2.0, record=record)
    finally:
        stop.set()
        thread.join(timeout=10)
        client.close()
        link.close()
        stop_processes([proc], timeout_s=10.0)
        shutil.rmtree(workdir, ignore_errors=True)
    return record


def _offboard_and_arm(client: Client, proc, deadline: float, failure: list) -> None:
    """OFFBOARD after 1.5 s of setpoints (PX4 refuses it without), then arm, retried until accepted."""
    while client.address is None:
        client.poll()
        if failure or time.monotonic() > deadline or proc.poll() is not None:
            raise RuntimeError(f"no MAVLink from px4 {failure}")
        time.sleep(0.01)
    client.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, mavlink.MAVLINK_MSG_ID_ATTITUDE, 5000)
    level = quaternion_from_euler(0.0, 0.0, 0.0)
    end = time.monotonic() + 1.5
    while time.monotonic() < end:
        client.setpoint(level, 0.0)
        client.poll()
        time.sleep(0.02)
    while True:
        client.setpoint(level, 0.0)
        mode = client.command(mavlink.MAV_CMD_DO_SET_MODE, 1, 6, 0, wait_s=0.2)
        armed = client.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1, wait_s=0.2) if mode == 0 else None
        if armed == mavlink.MAV_RESULT_ACCEPTED:
            return
        if failure or time.monotonic() > deadline:
            raise RuntimeError(f"OFFBOARD/arming refused: {client.texts[-5:]} {failure}")
        time.sleep(0.1)
