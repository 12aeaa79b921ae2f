"""The paper's full dynamic model: payload, massless rigid links, n quadrotors.

Equations (ddotx0), (dotW0), (dotwi), (dotWi) of Lee (CDC 2014), with the erratum
``M_q = m0 I + sum m_i q_i q_i^T``. Written with ``A_i = R0 hat(rho_i)`` the payload
equations are one symmetric positive-definite 6x6 system::

    [ M_q                 -sum m_i Q_i A_i          ] [ xdd0 - g e3 ]   [ sum r_i                          ]
    [ -sum m_i A_i^T Q_i   J0 + sum m_i A_i^T Q_i A_i ] [ Omegad0     ] = [ -sum A_i^T r_i - Omega0 x J0 Omega0 ]

with ``Q_i = q_i q_i^T`` and ``r_i = u_i_par - m_i l_i |w_i|² q_i - m_i Q_i R0 hat(Omega0)² rho_i``.
Everything is vectorized over vehicles.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from protocol.geometry import E3, cross
from protocol.state import SystemState, vehicle_positions, vehicle_velocities
from protocol.system import System


@dataclass(frozen=True, slots=True)
class Accelerations:
    """Second derivatives of the configuration, and the link tensions.

    Attributes
    ----------
    payload_accel : (3,), m/s², ``xdd0`` in NED
    payload_angular_accel : (3,), rad/s², ``dOmega0/dt`` in the payload body frame
    link_angular_accel : (n, 3), rad/s², ``domega_i/dt`` in NED (perpendicular to q_i)
    vehicle_angular_accel : (n, 3), rad/s², ``dOmega_i/dt`` in vehicle body frames
    tension : (n,), N, pull of each link (positive when taut); the link pushes when negative
    """

    payload_accel: np.ndarray
    payload_angular_accel: np.ndarray
    link_angular_accel: np.ndarray
    vehicle_angular_accel: np.ndarray
    tension: np.ndarray


def thrust_vectors(state: SystemState, thrust: np.ndarray) -> np.ndarray:
    """``u_i = -f_i R_i e3``, (n, 3), N, NED."""
    return -np.asarray(thrust, dtype=float)[:, None] * state.R[:, :, 2]


def accelerations(system: System, state: SystemState, thrust: np.ndarray, moment: np.ndarray) -> Accelerations:
    """Accelerations of the full model under vehicle thrusts and moments.

    Parameters
    ----------
    system : System
    state : SystemState
        ``omega_i`` is taken perpendicular to ``q_i`` (its parallel part, which
        does not move the link, is ignored).
    thrust : (n,), N, along ``-R_i e3`` (up for a level vehicle)
    moment : (n, 3), N·m, in each vehicle's body frame
    """
    m = system.vehicle_mass
    l = system.link_length
    g_e3 = system.gravity * E3
    q = state.q
    omega = state.omega - np.einsum("ij,ij->i", q, state.omega)[:, None] * q

    u = thrust_vectors(state, thrust)
    qu = np.einsum("ij,ij->i", q, u)
    u_par = qu[:, None] * q
    w2 = np.einsum("ij,ij->i", omega, omega)
    A = state.R0 @ system.attach_hat  # R0 hat(rho_i), (n, 3, 3)
    centripetal = cross(state.Omega0, cross(state.Omega0, system.attach)) @ state.R0.T  # R0 hat(W0)^2 rho
    Qq = q[:, :, None] * q[:, None, :]
    r = u_par - (m * l * w2)[:, None] * q - m[:, None] * np.einsum("nab,nb->na", Qq, centripetal)

    mQ = m[:, None, None] * Qq
    B = np.einsum("nab,nbc->ac", mQ, A)
    J0 = system.payload_inertia
    lhs = np.empty((6, 6))
    lhs[:3, :3] = system.payload_mass * np.eye(3) + mQ.sum(axis=0)
    lhs[:3, 3:] = -B
    lhs[3:, :3] = -B.T
    lhs[3:, 3:] = J0 + np.einsum("nba,nbc->ac", A, np.einsum("nab,nbc->nac", mQ, A))
    rhs = np.empty(6)
    rhs[:3] = r.sum(axis=0)
    rhs[3:] = -np.einsum("nba,nb->a", A, r) - cross(state.Omega0, J0 @ state.Omega0)
    sol = np.linalg.solve(lhs, rhs)
    rel_accel, payload_angular_accel = sol[:3], sol[3:]

    # Acceleration of each attachment point relative to gravity, the paper's a_i (ai0).
    a = rel_accel + centripetal - A @ payload_angular_accel
    link_angular_accel = cross(q, a - u / m[:, None]) / l[:, None]
    tension = m * np.einsum("ij,ij->i", q, a) + m * l * w2 - qu

    J = system.vehicle_inertia
    Jw = np.einsum("nab,nb->na", J, state.Omega)
    vehicle_angular_accel = np.einsum(
        "nab,nb->na", system.vehicle_inertia_inv, np.asarray(moment, dtype=float) - cross(state.Omega, Jw)
    )
    return Accelerations(
        payload_accel=rel_accel + g_e3,
        payload_angular_accel=payload_angular_accel,
        link_angular_accel=link_angular_accel,
        vehicle_angular_accel=vehicle_angular_accel,
        tension=tension,
    )


def mechanical_energy(system: System, state: SystemState) -> float:
    """Kinetic plus gravitational potential energy, J (the paper's T and U; U = 0 at x = 0)."""
    xi = vehicle_positions(system.attach, system.link_length, state)
    vi = vehicle_velocities(system.attach, system.link_length, state)
    kinetic = 0.5 * system.payload_mass * state.v0 @ state.v0
    kinetic += 0.5 * state.Omega0 @ system.payload_inertia @ state.Omega0
    kinetic += 0.5 * np.einsum("i,ij,ij->", system.vehicle_mass, vi, vi)
    kinetic += 0.5 * np.einsum("ni,nij,nj->", state.Omega, system.vehicle_inertia, state.Omega)
    potential = -system.gravity * (system.payload_mass * state.x0[2] + system.vehicle_mass @ xi[:, 2])
    return float(kinetic + potential)

