"""Parameters that fit a real firmware to a vehicle of the system description.

ArduCopter's and PX4's default gains are tuned for their SITL vehicles, and their hover
thrust for a vehicle alone. For the paper's vehicle carrying its share of the payload the
plant writes, per vehicle (docs/firmware_in_the_loop.md "The parameters" lists every line):

* the frame (rotor geometry, spin directions, thrust curve, ESC range) from its airframe;
* the hover thrust from its share of the payload's weight, hanging at rest (:func:`hover_shares`);
* the rate-loop gains scaled by how much slower the vehicle turns per unit of the firmware's
  normalised torque than the SITL vehicle the defaults were tuned on (:func:`ardupilot_authority`,
  :func:`px4_authority`): the rate loop then closes at the same bandwidth, which is what the
  defaults were chosen for. Attitude (angle) gains are in rad/s per rad and stay as they are.
"""

from __future__ import annotations

import math
import re
from pathlib import Path

import numpy as np

from protocol.airframe import Airframe
from protocol.system import System

# The vehicles the firmwares' defaults were tuned and measured on (../shared/*/README.md):
# ArduCopter SITL --model quad (libraries/SITL/SIM_Frame.cpp default model: 3 kg, plus frame of
# 0.35 m arms, hover at 39 % thrust, inertia m/4 (d/2)^2 and m/2 (d/2)^2; SIM_Motor's yaw torque
# linearised about hover, 0.016 N m per N), and PX4's sihsim_quadx (simulator_sih/sih.cpp
# defaults: 1 kg, 0.025 / 0.025 / 0.030 kg m^2, 5 N and 0.1 N m per rotor at 0.2 m).
_AP_QUAD_MASS, _AP_QUAD_ARM = 3.0, 0.35
ARDUPILOT_SITL_QUAD = (
    Airframe("quad_plus", _AP_QUAD_ARM, _AP_QUAD_MASS * 9.80665 / 4 / 0.39, rotor_thrust_expo=0.65,
             rotor_spin_min=0.15, rotor_spin_max=0.95, rotor_slew_per_s=150.0, rotor_torque_per_thrust_m=0.016),
    (_AP_QUAD_MASS * 0.25 * (_AP_QUAD_ARM / 2) ** 2, _AP_QUAD_MASS * 0.25 * (_AP_QUAD_ARM / 2) ** 2,
     _AP_QUAD_MASS * 0.5 * (_AP_QUAD_ARM / 2) ** 2),
)
PX4_SIH_QUAD = (
    Airframe("quad_x", 0.2 * math.sqrt(2), 5.0, rotor_time_constant_s=0.05, rotor_torque_per_thrust_m=0.02),
    (0.025, 0.025, 0.030),
)
FILES = Path(__file__).with_name("files")

# PX4's allocator takes each rotor's yaw moment per thrust from CA_ROTORi_KM; sihsim_quadx sets 0.05,
# which its own normalisation cancels for a symmetric frame.
PX4_SIH_KM = 0.05


def hover_shares(system: System) -> np.ndarray:
    """Mass (kg) each vehicle holds up in a hover at rest with vertical links: its own and the part of
    the payload's weight that balances the payload's forces and moments (least-norm for n > 3)."""
    rho = system.attach
    # Vertical link forces T_i at rho_i: sum T_i = m0 g, and no moment about the payload's centre.
    A = np.vstack([np.ones(system.n), rho[:, 1], rho[:, 0]])
    tension = np.linalg.pinv(A) @ np.array([system.payload_mass * system.gravity, 0.0, 0.0])
    return system.vehicle_mass + tension / system.gravity


def hover_thrust_fraction(system: System) -> np.ndarray:
    """Each vehicle's hover thrust as a fraction of its rotors' full thrust (what MOT_THST_HOVER and
    MPC_THR_HOVER hold once the firmware's thrust curve is linearised to the rotors')."""
    return hover_shares(system) * system.gravity / np.array([a.max_thrust_n for a in system.airframes])


def ardupilot_authority(airframe: Airframe, inertia) -> np.ndarray:
    """Angular acceleration (rad/s^2, roll pitch yaw) per unit of ArduCopter's roll/pitch/yaw input.

    ``AP_MotorsMatrix::add_motor`` gives a rotor at angle a the factors cos(a + 90 deg) (roll) and
    cos(a) (pitch); ``normalise_rpy_factors`` scales each column to a largest magnitude of 0.5, and
    yaw factors of +-1 to 0.5. With the thrust curve linearised, a unit input moves each rotor's
    thrust by its factor times its full thrust.
    """
    angles = np.radians([a for a, _ in _frame(airframe)])
    roll, pitch = np.cos(angles + np.pi / 2), np.cos(angles)
    roll, pitch = 0.5 * roll / np.abs(roll).max(), 0.5 * pitch / np.abs(pitch).max()
    yaw = 0.5 * airframe.rotor_spins()
    xy = airframe.rotor_positions()
    t = airframe.rotor_max_thrust_n
    moment = np.array([np.sum(-xy[:, 1] * roll) * -t, np.sum(xy[:, 0] * pitch) * t,
                       np.sum(yaw * airframe.rotor_spins()) * airframe.rotor_torque_per_thrust_m * t])
    return np.abs(moment) / np.asarray(inertia, dtype=float)


def px4_mix(airframe: Airframe, km: float | None = None) -> np.ndarray:
    """PX4's normalised allocation (rotors x [tau_x, tau_y, tau_z, F_x, F_y, F_z]) for ``airframe``.

    ``ActuatorEffectivenessRotors::computeEffectivenessMatrix`` (moment ct (p x a) - ct km a, thrust
    ct a, axis a = -z) and ``ControlAllocationPseudoInverse::normalizeControlAllocationMatrix``.
    """
    km = airframe.rotor_torque_per_thrust_m if km is None else km
    xy = airframe.rotor_positions()
    spins = airframe.rotor_spins()
    B = np.zeros((6, len(spins)))
    B[0], B[1], B[2], B[5] = -xy[:, 1], xy[:, 0], spins * km, -1.0
    mix = np.linalg.pinv(B)
    n_r, n_p = np.sum(np.abs(mix[:, 0]) > 1e-3), np.sum(np.abs(mix[:, 1]) > 1e-3)
    s_rp = max(math.sqrt(np.sum(mix[:, 0] ** 2) / (n_r / 2)), math.sqrt(np.sum(mix[:, 1] ** 2) / (n_p / 2)))
    scale = np.array([s_rp, s_rp, np.max(mix[:, 2]), 1.0, 1.0, np.sum(np.abs(mix[:, 5])) / np.sum(np.abs(mix[:, 5]) > 1e-6)])
    mix = mix / scale
    mix[np.abs(mix) < 1e-3] = 0.0
    return mix


def px4_authority(airframe: Airframe, inertia, km: float | None = None) -> np.ndarray:
    """Angular acceleration (rad/s^2) per unit of PX4's normalised torque setpoint, the rotors' thrust
    linear in their command (THR_MDL_FAC undoing the thrust curve)."""
    mix = px4_mix(airframe, km)
    xy = airframe.rotor_positions()
    t = airframe.rotor_max_thrust_n
    moment = np.array([np.sum(-xy[:, 1] * mix[:, 0]), np.sum(xy[:, 0] * mix[:, 1]),
                       np.sum(airframe.rotor_spins() * airframe.rotor_torque_per_thrust_m * mix[:, 2])]) * t
    return np.abs(moment) / np.asarray(inertia, dtype=float)


def ardupilot_gain_scale(airframe: Airframe, inertia) -> np.ndarray:
    """Factor on ArduCopter's rate-loop gains (roll, pitch, yaw) for this vehicle."""
    reference = ardupilot_authority(*ARDUPILOT_SITL_QUAD)
    return reference / ardupilot_authority(airframe, inertia)


def px4_gain_scale(airframe: Airframe, inertia) -> np.ndarray:
    """Factor on PX4's rate-loop gains (roll, pitch, yaw) for this vehicle."""
    reference = px4_authority(*PX4_SIH_QUAD, km=PX4_SIH_KM)
    # sihsim's rotors make 0.1 N m of drag torque at full thrust whatever CA_ROTORi_KM says
    return reference / px4_authority(airframe, inertia)


# ArduCopter's rate-loop defaults (roll, pitch: AC_AttitudeControl_Multi.cpp) and copter.parm's (yaw): P, I, D
ARDUPILOT_RATE_DEFAULTS = {"RLL": (0.135, 0.135, 0.0036), "PIT": (0.135, 0.135, 0.0036), "YAW": (0.3, 0.02, 0.0)}


def ardupilot_parameters(airframe: Airframe, inertia, hover: float) -> str:
    """The ArduCopter parameter file for one vehicle (``files/arducopter.parm`` filled in): its frame,
    ``hover`` (thrust fraction, MOT_THST_HOVER) and rate gains for its ``inertia`` (kg m^2, principal)."""
    values = {"FRAME_TYPE": 1 if airframe.frame == "quad_x" else 0, "MOT_THST_EXPO": airframe.rotor_thrust_expo,
              "MOT_SPIN_MIN": airframe.rotor_spin_min, "MOT_SPIN_MAX": airframe.rotor_spin_max,
              "MOT_THST_HOVER": round(hover, 4)}
    for axis, k in zip(("RLL", "PIT", "YAW"), ardupilot_gain_scale(airframe, inertia)):
        p, i, d = ARDUPILOT_RATE_DEFAULTS[axis]
        values.update({f"ATC_RAT_{axis}_P": round(p * k, 4), f"ATC_RAT_{axis}_I": round(i * k, 4),
                       f"ATC_RAT_{axis}_D": round(d * k, 5)})
    return fill(FILES / "arducopter.parm", values)


def px4_airframe(airframe: Airframe, inertia, hover: float, system_id: int) -> str:
    """The PX4 airframe file for one vehicle (``files/px4_airframe`` filled in): its rotors, thrust
    curve, rate gains for its ``inertia``, and (appended) its system id and hover thrust fraction."""
    scale = px4_gain_scale(airframe, inertia)
    xy, spins = airframe.rotor_positions(), airframe.rotor_spins()
    rotors = "\n".join(f"param set-default CA_ROTOR{j}_PX {xy[j, 0]:.4f}\n"
                       f"param set-default CA_ROTOR{j}_PY {xy[j, 1]:.4f}\n"
                       f"param set-default CA_ROTOR{j}_KM {spins[j] * airframe.rotor_torque_per_thrust_m:.4f}"
                       for j in range(len(spins)))
    text = fill(FILES / "px4_airframe", dict(
        CA_ROTOR_COUNT=len(spins), CA_ROTORS=rotors, THR_MDL_FAC=airframe.rotor_thrust_expo,
        MC_ROLLRATE_K=round(float(scale[0]), 4), MC_PITCHRATE_K=round(float(scale[1]), 4),
        MC_YAWRATE_K=round(float(scale[2]), 4)))
    return text + (f"\n# This vehicle: its system id, and its hover thrust for its share of the payload\n"
                   f"param set MAV_SYS_ID {system_id}\n"
                   f"param set-default MPC_THR_HOVER {hover:.4f}\n")


def fill(template: Path, values: dict) -> str:
    """``template``'s text with each ``{NAME}`` replaced by ``values[NAME]`` (the files' own braces,
    such as the shell's ``${R}``, are left alone)."""
    text = template.read_text()
    for name, value in values.items():
        text = text.replace("{" + name + "}", str(value))
    if missing := sorted(set(re.findall(r"(?<!\$)\{([A-Z][A-Z0-9_]+)\}", text))):
        raise KeyError(f"{template.name}: no value for {missing}")
    return text


def _frame(airframe: Airframe):
    from protocol.airframe import FRAMES

    return FRAMES[airframe.frame]
