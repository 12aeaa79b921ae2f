"""Attitude step responses of the emulated ``ardupilot`` and ``px4`` profiles on a vehicle alone.

The same flight as :mod:`bench.firmware_steps` flies with the real firmware (climb, hover,
20 degree roll step, level, +90 degree yaw step; SET_ATTITUDE_TARGET at 50 Hz), here through
the profile's own MAVLink handling and compiled inner loop (``sitl_plant.autopilots``) on a
free rigid body with the same airframe as the firmware's built-in vehicle:

* ``AP_SITL_QUAD``: ArduCopter SITL's ``--model quad`` (``libraries/SITL/SIM_Frame.cpp`` default
  model: 3 kg, a plus frame of 0.35 m arms, hover at 39 % thrust, inertia m/4 (d/2)^2 and
  m/2 (d/2)^2, motors slewing at 150/s, rotational damping radians(400)/120 per second;
  ``SIM_Motor.cpp``'s yaw torque 0.05 d c T and its rotors' momentum drag linearised about
  hover: 0.016 N m per N, and 0.044 / 0.044 / 0.089 N m per rad/s), flown at SIM_RATE_HZ 1200
  with ``copter.parm``'s parameters and its battery and air density.
* ``PX4_SIH_QUAD``: PX4's ``sihsim_quadx`` (``simulator_sih/sih.cpp`` defaults: 1 kg, 0.025 /
  0.025 / 0.030 kg m^2, 5 N and 0.1 N m per rotor at 0.2 m, a 0.05 s motor lag, linear drag
  1 N per m/s and 0.025 N m per rad/s), stepped at its 250 Hz with the one-sample delay of its
  motor outputs.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from numba import njit

from protocol.airframe import Airframe
from protocol.system import load_system
from protocol.mavlink_link import mavlink
from sitl_plant.autopilots.ardupilot import ArduCopterFleet
from sitl_plant.autopilots.ideal import IdealFleet
from sitl_plant.autopilots.px4 import PX4Fleet
from sitl_plant.clock import BootClock
from sitl_plant.plant_kernel import _exp

from .firmware_steps import COPTER_PARM, ROLL_STEP_DEG, SETPOINT_RATE_HZ, YAW_STEP_DEG, Recording, quaternion_from_euler


@dataclass(frozen=True)
class FreeVehicle:
    """A vehicle on its own: mass (kg), inertia (kg m^2, principal, body), its rotors, air drag."""

    mass_kg: float
    inertia_kgm2: tuple
    airframe: Airframe
    angular_damping_nms: tuple = (0.0, 0.0, 0.0)  # moment per rad/s, opposing the body rates
    linear_drag_ns_m: float = 0.0
    gravity_mps2: float = 9.80665
    physics_rate_hz: float = 1000.0
    actuator_delay_steps: int = 0  # motor outputs applied this many physics steps after they are computed
    environment: dict = field(default_factory=dict)


def _ap_sitl_quad() -> FreeVehicle:
    mass, arm = 3.0, 0.35
    inertia = (mass * 0.25 * (arm / 2) ** 2, mass * 0.25 * (arm / 2) ** 2, mass * 0.5 * (arm / 2) ** 2)
    rotor_max = mass * 9.80665 / 4 / 0.39  # hoverThrOut 0.39 at the reference altitude
    frame = Airframe("quad_plus", arm, rotor_max, rotor_thrust_expo=0.65, rotor_spin_min=0.15, rotor_spin_max=0.95,
                     rotor_slew_per_s=150.0, rotor_torque_per_thrust_m=0.016)
    # Rotational damping: SIM_Frame's radians(400)/refRotRate per second, and each rotor's momentum drag
    # (SIM_Motor: 0.2 sqrt(rho A/4) times its in-plane speed times sqrt(T)), linearised at hover: a rotor
    # moving sideways (yaw) or up and down (roll, pitch) at r v is pushed back with that force at r.
    drag = 0.2 * math.sqrt(1.15778 * 0.385 / 4) * math.sqrt(mass * 9.80665 / 4)
    momentum = (2 * drag * arm ** 2, 2 * drag * arm ** 2, 4 * drag * arm ** 2)
    frame_damping = math.radians(400) / 120.0
    damping = tuple(m + frame_damping * i for m, i in zip(momentum, inertia))
    # copter.parm's battery compensation at the model's 12.6 V, and ISA air density at CMAC's 584 m
    return FreeVehicle(mass, inertia, frame, damping, physics_rate_hz=1200.0,
                       environment={"battery_voltage": 12.6, "air_density_ratio": 1.15778 / 1.225})


def _px4_sih_quad() -> FreeVehicle:
    frame = Airframe("quad_x", 0.2 * math.sqrt(2), 5.0, rotor_time_constant_s=0.05, rotor_torque_per_thrust_m=0.02)
    return FreeVehicle(1.0, (0.025, 0.025, 0.030), frame, (0.025, 0.025, 0.025), linear_drag_ns_m=1.0,
                       gravity_mps2=9.8084, physics_rate_hz=250.0, actuator_delay_steps=1)


def _paper_vehicle() -> FreeVehicle:
    """A lee2014 vehicle with its share of the payload's weight, as it hovers carrying it."""
    system = load_system("lee2014")
    mass = system.total_mass / system.n
    return FreeVehicle(mass, tuple(np.diag(system.vehicle_inertia[0])), system.airframes[0], gravity_mps2=system.gravity)


AP_SITL_QUAD = _ap_sitl_quad()
PX4_SIH_QUAD = _px4_sih_quad()
PAPER_VEHICLE = _paper_vehicle()


def copter_parm_overrides(path=COPTER_PARM) -> dict:
    """The parameters of ArduPilot's SITL ``copter.parm`` that the emulation models."""
    from sitl_plant.autopilots.ardupilot import DEFAULTS

    out = {}
    for line in path.read_text().splitlines():
        parts = line.split("#")[0].split()
        if len(parts) >= 2 and parts[0] in DEFAULTS:
            out[parts[0]] = float(parts[1])
    return out


class FreeFlight:
    """One vehicle, its autopilot spoken to as a ground station would, and rigid-body physics."""

    def __init__(self, profile: str, vehicle: FreeVehicle, parameters: dict):
        clock = BootClock(100.0, 0.0)
        if profile == "ardupilot":
            self.fleet = ArduCopterFleet([0], [1], [vehicle.airframe], [parameters], [clock], 200.0,
                                         vehicle.environment)
        elif profile == "px4":
            self.fleet = PX4Fleet([0], [1], [vehicle.airframe], [parameters], [clock], 200.0)
        else:  # the paper's law, with the lee2014 vehicle's gains and limits
            self.fleet = IdealFleet(load_system("lee2014"), [0], [clock], 200.0, 1.0)
        self.autopilot = self.fleet.autopilots[0]
        self.v = vehicle
        self.dt = 1.0 / vehicle.physics_rate_hz
        self.t = 0.0
        self.R = np.eye(3)[None]
        self.Om = np.zeros((1, 3))
        self.pos = np.zeros((1, 3))
        self.vel = np.zeros((1, 3))
        self.next_update = 0.0
        self.next_heartbeat = 0.0
        self.pending = [(np.zeros(1), np.zeros((1, 3)))] * vehicle.actuator_delay_steps
        self.acks = []  # every message the vehicle sent: answers, and what its timers said

    def send(self, msg) -> None:
        """``msg`` as if it came over the wire from a ground station (system 255, component 190)."""
        msg.pack(mavlink.MAVLink(None, 255, 190))
        if self.autopilot.addressed_to_us(msg):
            self.autopilot.handle(msg, self.t, self.acks.append)

    def run(self, seconds: float, setpoint=None, record: Recording | None = None) -> None:
        end = self.t + seconds
        next_setpoint = self.t
        next_sample = self.t
        while self.t < end - 1e-12:
            if self.t >= self.next_heartbeat - 1e-12:  # a ground station's HEARTBEAT at 1 Hz
                self.next_heartbeat += 1.0
                self.send(mavlink.MAVLink_heartbeat_message(mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID,
                                                            0, 0, 0, 3))
            if setpoint is not None and self.t >= next_setpoint - 1e-12:
                next_setpoint += 1.0 / SETPOINT_RATE_HZ
                self.send(setpoint())
            if self.t >= self.next_update - 1e-12:
                self.next_update += 0.005
                self.autopilot.update(self.t, self.acks.append)
            if record is not None and self.t >= next_sample - 1e-12:
                next_sample += 0.005
                record.t.append(self.t)
                record.euler.append(_euler(self.R[0]))
            self._step()

    def _step(self) -> None:
        thrust, moment = np.zeros(1), np.zeros((1, 3))
        state = (None, None, None, None, None, None, self.R, self.Om)
        self.fleet.forces(state, self.pos, self.vel, self.dt, thrust, moment)
        if self.pending:
            self.pending.append((thrust, moment))
            thrust, moment = self.pending.pop(0)
        v = self.v
        rigid_body_step(self.R[0], self.Om[0], self.pos[0], self.vel[0], thrust[0], moment[0],
                         np.array(v.inertia_kgm2, dtype=float), np.array(v.angular_damping_nms, dtype=float),
                         v.mass_kg, v.linear_drag_ns_m, v.gravity_mps2, self.dt)
        self.t += self.dt


@njit(cache=True)
def rigid_body_step(R, Om, pos, vel, thrust, moment, J, damping, mass, drag, g, dt):
    """Semi-implicit Euler, as ArduPilot SITL's SIM_Aircraft::update_dynamics: body rates first (principal
    inertia ``J``), the attitude by the new rates, then velocity and position; the ground (z = 0) holds
    the vehicle level and still. Returns the acceleration (NED, m/s^2) of the step."""
    w = Om.copy()
    gyro = np.array([(J[1] - J[2]) * w[1] * w[2], (J[2] - J[0]) * w[2] * w[0], (J[0] - J[1]) * w[0] * w[1]])
    for a in range(3):
        Om[a] = w[a] + (moment[a] + gyro[a] - damping[a] * w[a]) / J[a] * dt
    step = np.empty((3, 3))
    _exp(Om * dt, step)
    R[:, :] = R @ step
    accel = np.empty(3)
    for a in range(3):
        accel[a] = (g if a == 2 else 0.0) - thrust / mass * R[a, 2] - drag / mass * vel[a]
        vel[a] += accel[a] * dt
        pos[a] += vel[a] * dt
    if pos[2] >= 0.0 and vel[2] >= 0.0:
        pos[2] = 0.0
        vel[:] = 0.0
        accel[:] = 0.0
        yaw = np.arctan2(R[1, 0], R[0, 0])
        _exp(np.array([0.0, 0.0, yaw]), R)
        Om[:] = 0.0
    return accel


def _euler(R: np.ndarray) -> tuple[float, float, float]:
    return (math.atan2(R[2, 1], R[2, 2]), -math.asin(max(-1.0, min(1.0, R[2, 0]))), math.atan2(R[1, 0], R[0, 0]))


def _attitude_target(roll_deg: float, yaw_deg: float, thrust: float, type_mask: int, pitch_deg: float = 0.0):
    q = quaternion_from_euler(math.radians(roll_deg), math.radians(pitch_deg), math.radians(yaw_deg))
    return lambda: mavlink.MAVLink_set_attitude_target_message(0, 1, 1, type_mask, q, 0.0, 0.0, 0.0, thrust)


def profile_steps(profile: str, vehicle: FreeVehicle, parameters: dict | None = None,
                  hover_thrust: float = 0.49) -> Recording:
    """The firmware step flight (see :mod:`bench.firmware_steps`) with the emulated ``profile``; for px4
    and ideal, which fly the thrust they are sent, ``hover_thrust`` is the vehicle's hover."""
    flight = FreeFlight(profile, vehicle, parameters or {})
    record = Recording()
    level = _attitude_target(0.0, 0.0, 0.0, 7)
    arm = mavlink.MAVLink_command_long_message(1, 1, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0)
    if profile == "ardupilot":
        flight.send(mavlink.MAVLink_param_set_message(1, 1, b"GUID_OPTIONS", 0.0, mavlink.MAV_PARAM_TYPE_INT32))
        flight.send(mavlink.MAVLink_command_long_message(1, 1, mavlink.MAV_CMD_DO_SET_MODE, 0, 1, 20, 0, 0, 0, 0, 0))
        flight.send(arm)
        hover, climb, climb_s = 0.5, 0.75, 5.0
    else:
        if profile == "px4":
            flight.run(1.5, level)
            flight.send(mavlink.MAVLink_command_long_message(1, 1, mavlink.MAV_CMD_DO_SET_MODE, 0, 1, 6, 0, 0, 0, 0, 0))
        else:
            flight.send(mavlink.MAVLink_command_long_message(1, 1, mavlink.MAV_CMD_DO_SET_MODE, 0, 1, 20, 0, 0, 0, 0, 0))
        flight.send(arm)
        hover, climb, climb_s = hover_thrust, hover_thrust * 1.22, 2.0
    tilted = hover if profile == "ardupilot" else hover / math.cos(math.radians(ROLL_STEP_DEG))
    flight.run(climb_s, _attitude_target(0.0, 0.0, climb, 7), record)
    flight.run(3.0, _attitude_target(0.0, 0.0, hover, 7), record)
    record.steps["roll"] = flight.t
    flight.run(3.0, _attitude_target(ROLL_STEP_DEG, 0.0, tilted, 7), record)
    flight.run(3.0, _attitude_target(0.0, 0.0, hover, 7), record)
    record.steps["pitch"] = flight.t
    flight.run(3.0, _attitude_target(0.0, 0.0, tilted, 7, pitch_deg=ROLL_STEP_DEG), record)
    flight.run(3.0, _attitude_target(0.0, 0.0, hover, 7), record)
    record.steps["yaw"] = flight.t
    flight.run(3.0, _attitude_target(0.0, YAW_STEP_DEG, hover, 7), record)
    return record
