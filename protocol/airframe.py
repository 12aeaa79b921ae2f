"""A vehicle's airframe: its rotors, where they are, which way they turn, how they answer.

What both sides agree on for vehicles whose autopilot drives rotors (the plant's
``ardupilot`` and ``px4`` profiles, and real firmware in the loop): the plant turns
motor outputs into thrust and moment with it (:mod:`sitl_plant.motors`), and a ground
controller can read the vehicle's limits from it.

Rotors are listed in ArduPilot's and PX4's motor order (ArduPilot
``AP_MotorsMatrix::setup_quad_matrix``, PX4 ``CA_ROTOR0..3`` of the ``10016_none_iris``
airframe), as (angle clockwise from the nose seen from above, degrees; spin: +1
counter-clockwise seen from above, whose reaction torque yaws the body nose-right):

* ``quad_x``: 1 front-right CCW, 2 back-left CCW, 3 front-left CW, 4 back-right CW;
* ``quad_plus``: 1 right CCW, 2 left CCW, 3 front CW, 4 back CW.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .errors import SystemConfigError

FRAMES = {
    "quad_x": ((45.0, 1.0), (-135.0, 1.0), (-45.0, -1.0), (135.0, -1.0)),
    "quad_plus": ((90.0, 1.0), (-90.0, 1.0), (0.0, -1.0), (180.0, -1.0)),
}


@dataclass(frozen=True, slots=True)
class Airframe:
    """One vehicle's rotors.

    frame : a key of :data:`FRAMES`
    arm_length_m : centre to each rotor
    rotor_max_thrust_n : one rotor's thrust at full command
    rotor_thrust_expo : the rotor's own curve, thrust / max = (1 - e) c + e c^2 of its command c
        (what ArduPilot's MOT_THST_EXPO and PX4's THR_MDL_FAC are set to undo)
    rotor_spin_min, rotor_spin_max : the actuator range (0 = 1000 us, 1 = 2000 us) over which the
        command c goes from 0 to 1 (below spin_min the rotor makes no thrust)
    rotor_time_constant_s : first-order lag of the command (0: none)
    rotor_slew_per_s : the most the command changes per second (0: no limit)
    rotor_torque_per_thrust_m : reaction torque about the rotor axis per newton of thrust
    """

    frame: str
    arm_length_m: float
    rotor_max_thrust_n: float
    rotor_thrust_expo: float = 0.0
    rotor_spin_min: float = 0.0
    rotor_spin_max: float = 1.0
    rotor_time_constant_s: float = 0.0
    rotor_slew_per_s: float = 0.0
    rotor_torque_per_thrust_m: float = 0.016

    def __post_init__(self):
        if self.frame not in FRAMES:
            raise SystemConfigError("airframe.frame", f"{self.frame!r} is not one of {sorted(FRAMES)}")
        for name in ("arm_length_m", "rotor_max_thrust_n", "rotor_torque_per_thrust_m"):
            value = getattr(self, name)
            if not (np.isfinite(value) and value > 0):
                raise SystemConfigError(f"airframe.{name}", f"must be finite and > 0, got {value}")
        for name in ("rotor_time_constant_s", "rotor_slew_per_s"):
            value = getattr(self, name)
            if not (np.isfinite(value) and value >= 0):
                raise SystemConfigError(f"airframe.{name}", f"must be finite and >= 0, got {value}")
        if not 0.0 <= self.rotor_thrust_expo <= 1.0:
            raise SystemConfigError("airframe.rotor_thrust_expo", f"{self.rotor_thrust_expo} is outside [0, 1]")
        if not 0.0 <= self.rotor_spin_min < self.rotor_spin_max <= 1.0:
            raise SystemConfigError("airframe.rotor_spin_min", "need 0 <= rotor_spin_min < rotor_spin_max <= 1")

    @property
    def rotors(self) -> int:
        return len(FRAMES[self.frame])

    @property
    def max_thrust_n(self) -> float:
        return self.rotors * self.rotor_max_thrust_n

    def rotor_positions(self) -> np.ndarray:
        """(rotors, 2) x, y of each rotor in the body frame (FRD), m."""
        angles = np.radians([a for a, _ in FRAMES[self.frame]])
        return self.arm_length_m * np.column_stack([np.cos(angles), np.sin(angles)])

    def rotor_spins(self) -> np.ndarray:
        return np.array([s for _, s in FRAMES[self.frame]])


AIRFRAME_KEYS = tuple(Airframe.__slots__)
