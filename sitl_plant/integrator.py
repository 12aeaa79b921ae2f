"""Fixed-step geometric integrator: 4th-order Runge-Kutta-Munthe-Kaas.

The configuration lives on R³ x SO(3) x (S² x SO(3))^n. Each stage moves the
rotations by the exponential map (``R0 exp(hat(theta))``, ``R_i exp(hat(theta_i))``,
body-trivialized) and the link directions by the action of SO(3) on S²
(``exp(hat(theta)) q_i``, spatial), so ``R^T R = I`` and ``|q_i| = 1`` hold to
round-off at every step. The stage slopes are mapped through ``dexp^{-1}``
(truncated after the B2 term, enough for order 4). Velocities are vectors; the
link rate ``omega_i`` is projected onto the tangent plane of its ``q_i`` at every
stage and at the end of the step: the exact flow keeps ``q_i . omega_i = 0``, so
the projection removes only the O(h⁵) local error that would break it.
Thrust and moments are held over the step (zero-order hold).
"""

from __future__ import annotations

import numpy as np

from protocol.geometry import project_tangent, so3_dexp_inv, so3_exp
from protocol.state import SystemState
from protocol.system import System

from .dynamics import accelerations


def step(system: System, state: SystemState, thrust: np.ndarray, moment: np.ndarray, dt: float) -> SystemState:
    """Advance ``state`` by ``dt`` seconds under constant thrust ``(n,)`` N and moment ``(n, 3)`` N·m."""
    if not (np.isfinite(dt) and dt > 0):
        raise ValueError(f"dt must be finite and > 0, got {dt}")
    k1 = _slope(system, state, thrust, moment, None)
    k2 = _slope(system, _advance(state, k1, 0.5 * dt), thrust, moment, _scaled(k1, 0.5 * dt))
    k3 = _slope(system, _advance(state, k2, 0.5 * dt), thrust, moment, _scaled(k2, 0.5 * dt))
    k4 = _slope(system, _advance(state, k3, dt), thrust, moment, _scaled(k3, dt))
    combined = tuple((a + 2.0 * b + 2.0 * c + d) / 6.0 for a, b, c, d in zip(k1, k2, k3, k4))
    end = _advance(state, combined, dt)
    # The result is validated (finite, right shapes): a NaN input stops here, not later.
    return SystemState(**{name: getattr(end, name) for name in SystemState.__slots__})


# A slope is the tuple (dx0, dv0, dtheta0, dOmega0, dtheta_q, domega, dtheta_R, dOmega)
# in the Lie-algebra coordinates of the step's starting point.


def _slope(system, state, thrust, moment, offset):
    acc = accelerations(system, state, thrust, moment)
    w0, w, wq = state.Omega0, state.Omega, state.omega
    if offset is not None:
        # Body-trivialized rotations use dexp^{-1} at -theta; the spatial S² action at +theta.
        w0 = so3_dexp_inv(-offset[2], w0)
        wq = so3_dexp_inv(offset[4], wq)
        w = so3_dexp_inv(-offset[6], w)
    return (
        state.v0, acc.payload_accel, w0, acc.payload_angular_accel,
        wq, acc.link_angular_accel, w, acc.vehicle_angular_accel,
    )


def _scaled(slope, h):
    return tuple(h * s for s in slope)


def _advance(state: SystemState, slope, h: float) -> SystemState:
    dx0, dv0, dth0, dW0, dthq, dw, dthR, dW = (h * s for s in slope)
    n = state.n
    # One batched exponential for the payload, the links and the vehicles.
    rot = so3_exp(np.concatenate([dth0[None], dthq, dthR]))
    q = np.einsum("nab,nb->na", rot[1:n + 1], state.q)
    return SystemState.unchecked(
        x0=state.x0 + dx0,
        v0=state.v0 + dv0,
        R0=state.R0 @ rot[0],
        Omega0=state.Omega0 + dW0,
        q=q,
        omega=project_tangent(q, state.omega + dw),
        R=state.R @ rot[n + 1:],
        Omega=state.Omega + dW,
    )
