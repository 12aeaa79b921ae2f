"""Emulated autopilot inner loop: the paper's attitude tracking law (Mi).

It tracks a commanded attitude ``R_c`` with body-rate feed-forward ``Omega_c`` and
applies the commanded normalized throttle through the vehicle's thrust curve,
as an ArduPilot copter in GUIDED_NOGPS with "thrust as thrust" (GUID_OPTIONS bit 3)
does with SET_ATTITUDE_TARGET. A MAVLink attitude target has no angular
acceleration, so the ``dOmega_c/dt`` term of (Mi) is zero here.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from protocol.geometry import attitude_error, cross
from protocol.state import SystemState
from protocol.system import System, thrust_from_normalized


@dataclass(frozen=True, slots=True)
class AttitudeSetpoint:
    """What one SET_ATTITUDE_TARGET per vehicle carries.

    Attributes
    ----------
    attitude : (n, 3, 3), commanded R_c, body FRD to NED
    body_rate : (n, 3), rad/s, commanded body rates (body frame of R_c)
    throttle : (n,), normalized thrust in [0, 1]
    """

    attitude: np.ndarray
    body_rate: np.ndarray
    throttle: np.ndarray


def attitude_moment(system: System, state: SystemState, setpoint: AttitudeSetpoint) -> np.ndarray:
    """Moments (n, 3), N·m body, of (Mi) toward ``setpoint``, clipped to each vehicle's limits.

    ``M = -k_R/eps² e_R - k_Omega/eps e_Omega + Omega x J Omega - J hat(Omega) R^T R_c Omega_c``.
    """
    g = system.attitude_gains
    R, W = state.R, state.Omega
    J = system.vehicle_inertia
    e_R = attitude_error(setpoint.attitude, R)
    rate_c = np.einsum("nba,nbc,nc->na", R, setpoint.attitude, setpoint.body_rate)  # R^T R_c Omega_c
    e_W = W - rate_c
    JW = np.einsum("nab,nb->na", J, W)
    moment = (
        -g.attitude_gain * e_R
        - g.rate_gain * e_W
        + cross(W, JW)
        - np.einsum("nab,nb->na", J, cross(W, rate_c))
    )
    return np.clip(moment, -system.max_moment, system.max_moment)


def applied_thrust(system: System, setpoint: AttitudeSetpoint, armed: np.ndarray | bool = True) -> np.ndarray:
    """Thrust (n,), N, the motors produce for the commanded throttle; zero when disarmed."""
    return np.where(armed, thrust_from_normalized(system, setpoint.throttle), 0.0)
