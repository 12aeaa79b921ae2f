"""Rotors: the actuator commands an autopilot writes become each vehicle's thrust and moment.

Each vehicle of the ``ardupilot`` and ``px4`` profiles (and, later, each real firmware in
the loop) drives its rotors; the plant's model takes one thrust along the body's -z axis
and one moment per vehicle, which the rotors add up to:

* a rotor's command ``c = (a - spin_min) / (spin_max - spin_min)`` in [0, 1] from the actuator
  value ``a`` (the PWM fraction, 0 = 1000 us, 1 = 2000 us); below ``spin_min`` it makes no thrust;
* ``c`` follows its demand with a first-order lag ``time_constant_s`` and at most ``slew_per_s``
  per second (PX4's SIH: a lag of 0.05 s, ``sih.cpp`` ``read_motors``; ArduPilot's SITL motors:
  a slew of 150/s, ``SIM_Motor.cpp`` ``calculate_forces``);
* thrust ``T = T_max ((1 - e) c + e c^2)``, ``e`` the rotor's own thrust curve (the curve
  ArduPilot's ``MOT_THST_EXPO`` and PX4's ``THR_MDL_FAC`` linearise; ``SIM_Motor.cpp``
  ``calc_thrust`` has the same form);
* a rotor at ``(x, y)`` in the body frame (FRD) pushing up adds ``(-y T, x T, 0)`` and its
  reaction torque ``spin * k_m * T`` about z, ``spin = +1`` for a rotor turning
  counter-clockwise seen from above (it yaws the body nose-right; ArduPilot's yaw factor
  +1, PX4's ``KM > 0``).

The rotors and their order are the vehicle's :class:`protocol.airframe.Airframe`.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from protocol.airframe import Airframe

MAX_ROTORS = 8

# The compiled airframe of one vehicle. Positions in m (body FRD), thrusts in N.
AIRFRAME = np.dtype([
    ("rotors", np.int64),
    ("x", np.float64, MAX_ROTORS), ("y", np.float64, MAX_ROTORS), ("spin", np.float64, MAX_ROTORS),
    ("max_thrust", np.float64), ("expo", np.float64), ("spin_min", np.float64), ("spin_max", np.float64),
    ("time_constant", np.float64), ("slew", np.float64), ("torque_per_thrust", np.float64),
], align=True)

def airframe_record(airframe: Airframe) -> np.ndarray:
    """One vehicle's rotors as the compiled kernels take them (a 0-d record of :data:`AIRFRAME`)."""
    rec = np.zeros((), AIRFRAME)
    positions, spins = airframe.rotor_positions(), airframe.rotor_spins()
    n = len(spins)
    rec["rotors"] = n
    rec["x"][:n], rec["y"][:n], rec["spin"][:n] = positions[:, 0], positions[:, 1], spins
    rec["max_thrust"], rec["expo"] = airframe.rotor_max_thrust_n, airframe.rotor_thrust_expo
    rec["spin_min"], rec["spin_max"] = airframe.rotor_spin_min, airframe.rotor_spin_max
    rec["time_constant"], rec["slew"] = airframe.rotor_time_constant_s, airframe.rotor_slew_per_s
    rec["torque_per_thrust"] = airframe.rotor_torque_per_thrust_m
    return rec


@njit(cache=True)
def rotor_forces(frames, command, actuator, dt, thrust, moment):
    """Advance every rotor by ``dt`` s toward its actuator value and sum the result.

    frames : (k,) AIRFRAME; command : (k, MAX_ROTORS), each rotor's command c in [0, 1],
    updated in place; actuator : (k, MAX_ROTORS) in [0, 1]; thrust (k,) N and moment (k, 3)
    N m (body) are written.
    """
    for i in range(frames.shape[0]):
        f = frames[i]
        thrust[i] = 0.0
        moment[i, 0] = 0.0
        moment[i, 1] = 0.0
        moment[i, 2] = 0.0
        span = f.spin_max - f.spin_min
        for j in range(f.rotors):
            demand = (actuator[i, j] - f.spin_min) / span
            demand = min(max(demand, 0.0), 1.0)
            c = command[i, j]
            if f.time_constant > 0.0:
                c += (demand - c) * (1.0 - np.exp(-dt / f.time_constant))
            else:
                c = demand
            if f.slew > 0.0:
                step = f.slew * dt
                c = min(max(c, command[i, j] - step), command[i, j] + step)
            command[i, j] = c
            t = f.max_thrust * ((1.0 - f.expo) * c + f.expo * c * c)
            thrust[i] += t
            moment[i, 0] -= f.y[j] * t
            moment[i, 1] += f.x[j] * t
            moment[i, 2] += f.spin[j] * f.torque_per_thrust * t
