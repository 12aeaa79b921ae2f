"""Shared test fixtures: random states, an independent Newton-Euler model, and how a figure-eight
flight's attitude-tracking error grows from one period to the next."""

from __future__ import annotations

import numpy as np

from gcs.metrics import tracking_errors
from protocol.geometry import E3, cross, hat, normalize, so3_exp
from protocol.state import SystemState, vehicle_positions
from protocol.system import System


def random_state(system: System, rng: np.random.Generator, speed: float = 1.0) -> SystemState:
    """A random state on the manifold, with velocities of order ``speed``."""
    n = system.n
    q = normalize(E3 + 0.6 * rng.normal(size=(n, 3)))
    omega = speed * rng.normal(size=(n, 3))
    omega -= np.einsum("ij,ij->i", q, omega)[:, None] * q
    return SystemState(
        x0=rng.normal(size=3),
        v0=speed * rng.normal(size=3),
        R0=so3_exp(rng.normal(size=3)),
        Omega0=speed * rng.normal(size=3),
        q=q,
        omega=omega,
        R=so3_exp(0.5 * rng.normal(size=(n, 3))),
        Omega=speed * rng.normal(size=(n, 3)),
    )


def newton_euler_accelerations(system: System, state: SystemState, thrust, moment):
    """Accelerations by Newton-Euler with the link tensions as unknowns (Lagrange multipliers).

    Unknowns: payload acceleration xdd0 (3), payload angular acceleration (3),
    vehicle accelerations xdd_i (3n), tensions t_i (n). Equations: Newton for the
    payload and each vehicle (massless link: equal and opposite pulls along q_i),
    Euler for the payload, and the second time derivative of each length
    constraint |x0 + R0 rho_i - x_i|² = l_i². Solved as one dense linear system;
    shares no code with the plant's reduced equations.
    """
    n = system.n
    m0, J0, g = system.payload_mass, system.payload_inertia, system.gravity
    R0, W0 = state.R0, state.Omega0
    rho, l = system.attach, system.link_length
    u = -np.asarray(thrust)[:, None] * state.R[:, :, 2]
    q = state.q
    qdot = cross(state.omega, q)
    size = 6 + 4 * n
    A = np.zeros((size, size))
    b = np.zeros(size)
    ix0, iW, ixi, it = 0, 3, 6, 6 + 3 * n
    # payload translation: m0 xdd0 + sum t_i q_i = m0 g e3  (link pulls payload along -q_i)
    A[0:3, ix0:ix0 + 3] = m0 * np.eye(3)
    for i in range(n):
        A[0:3, it + i] = q[i]
    b[0:3] = m0 * g * E3
    # payload rotation: J0 Wd0 + W0 x J0 W0 = sum rho_i x (R0^T (-t_i q_i))
    A[3:6, iW:iW + 3] = J0
    for i in range(n):
        A[3:6, it + i] = cross(rho[i], R0.T @ q[i])
    b[3:6] = -cross(W0, J0 @ W0)
    for i in range(n):
        r = slice(6 + 3 * i, 9 + 3 * i)
        # vehicle: m_i xdd_i - t_i q_i = m_i g e3 + u_i
        A[r, ixi + 3 * i:ixi + 3 * i + 3] = system.vehicle_mass[i] * np.eye(3)
        A[r, it + i] = -q[i]
        b[r] = system.vehicle_mass[i] * g * E3 + u[i]
        # constraint: d = x0 + R0 rho - x_i = l q;  d.dd + |dd|^2 ... second derivative of |d|^2:
        # d . (xdd0 + R0 (hat(Wd0) + hat(W0)^2) rho - xdd_i) + |ddot|^2 = 0
        d = l[i] * q[i]
        row = it + i
        A[row, ix0:ix0 + 3] = d
        A[row, iW:iW + 3] = -d @ R0 @ hat(rho[i])
        A[row, ixi + 3 * i:ixi + 3 * i + 3] = -d
        b[row] = -d @ (R0 @ cross(W0, cross(W0, rho[i]))) - (l[i] ** 2) * qdot[i] @ qdot[i]
    sol = np.linalg.solve(A, b)
    xdd0, Wd0 = sol[0:3], sol[3:6]
    xdd = sol[6:6 + 3 * n].reshape(n, 3)
    tension = sol[it:]
    # link angular acceleration from l qdd = xdd0 + R0 (hat(Wd0) + hat(W0)^2) rho - xdd_i
    qdd = (xdd0 + (cross(Wd0, rho) + cross(W0, cross(W0, rho))) @ R0.T - xdd) / l[:, None]
    omega_dot = cross(q, qdd)
    Jw = np.einsum("nab,nb->na", system.vehicle_inertia, state.Omega)
    vehicle_alpha = np.linalg.solve(system.vehicle_inertia, (np.asarray(moment) - cross(state.Omega, Jw))[..., None])[..., 0]
    positions = vehicle_positions(rho, l, state)
    return dict(payload_accel=xdd0, payload_angular_accel=Wd0, link_angular_accel=omega_dot,
                vehicle_angular_accel=vehicle_alpha, tension=tension, vehicle_accel=xdd, vehicle_position=positions)


# A figure-eight flight's vehicles track their attitude commands no worse one period (10 s) later than
# before: above 1, an oscillation of the link and attitude loops is growing. lee2014_px4 at k_omega 4:
# 1.70 on the px4 profile, 2.27-2.40 on three real PX4s (it grew through the landing's hover and once
# kept the payload off its stand); at k_omega 3: 0.88 and 0.81-0.83; the mixed fleet 0.95;
# lee2014_ardupilot 0.99 on the ardupilot profile and 1.01 on three real ArduCopters (2026-12-24).
ATTITUDE_ERROR_GROWTH_LIMIT = 1.25


def attitude_error_growth(log) -> float:
    """The vehicles' attitude-tracking error (RMS angle between each R_i and its command) over [15, 20] s
    of a figure-eight against the same stretch of the eight one period earlier, [5, 10] s."""
    return (tracking_errors(log, 15.0, 20.0).vehicle_attitude_error_rms_rad
            / tracking_errors(log, 5.0, 10.0).vehicle_attitude_error_rms_rad)


def angles_deg(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The angle, in degrees, between unit vectors along the last axis of ``a`` and ``b``."""
    return np.degrees(np.arccos(np.clip(np.einsum("...i,...i->...", a, b), -1.0, 1.0)))
