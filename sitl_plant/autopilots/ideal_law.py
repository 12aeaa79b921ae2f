"""The ``ideal`` profile's inner loop: the paper's attitude tracking law (Mi).

It tracks a commanded attitude ``R_c`` with body-rate feed-forward ``Omega_c`` and
applies the commanded normalized throttle through the vehicle's thrust curve. A
MAVLink attitude target has no angular acceleration, so the ``dOmega_c/dt`` term of
(Mi) is zero here. :func:`attitude_moment` is the readable numpy law (the in-process
closed loop flies it); :func:`compiled_moment` is the same law compiled, which the
plant runs every physics step for its ``ideal`` vehicles.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numba import njit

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


@njit(cache=True)
def compiled_moment(R, Om, R_c, Omega_c, J, k_R, k_Omega, max_moment, out):
    """:func:`attitude_moment` for one vehicle: R, R_c (3, 3), Om, Omega_c (3,), J (3, 3); k_R = k_R/eps^2,
    k_Omega = k_Omega/eps; the clipped moment (N m, body) is written into ``out`` (3,)."""
    A = np.empty((3, 3))  # R_c^T R
    for a in range(3):
        for b in range(3):
            A[a, b] = R_c[0, a] * R[0, b] + R_c[1, a] * R[1, b] + R_c[2, a] * R[2, b]
    e_R = np.array([0.5 * (A[2, 1] - A[1, 2]), 0.5 * (A[0, 2] - A[2, 0]), 0.5 * (A[1, 0] - A[0, 1])])
    rate_c = np.empty(3)  # R^T R_c Omega_c = A^T Omega_c
    for a in range(3):
        rate_c[a] = A[0, a] * Omega_c[0] + A[1, a] * Omega_c[1] + A[2, a] * Omega_c[2]
    JW = np.empty(3)
    Jx = np.empty(3)
    wxr = np.array([Om[1] * rate_c[2] - Om[2] * rate_c[1], Om[2] * rate_c[0] - Om[0] * rate_c[2],
                    Om[0] * rate_c[1] - Om[1] * rate_c[0]])
    for a in range(3):
        JW[a] = J[a, 0] * Om[0] + J[a, 1] * Om[1] + J[a, 2] * Om[2]
        Jx[a] = J[a, 0] * wxr[0] + J[a, 1] * wxr[1] + J[a, 2] * wxr[2]
    gyro = np.array([Om[1] * JW[2] - Om[2] * JW[1], Om[2] * JW[0] - Om[0] * JW[2], Om[0] * JW[1] - Om[1] * JW[0]])
    for a in range(3):
        m = -k_R * e_R[a] - k_Omega * (Om[a] - rate_c[a]) + gyro[a] - Jx[a]
        out[a] = min(max(m, -max_moment[a]), max_moment[a])
