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

A slope is one flat vector of Lie-algebra coordinates at the step's start,
laid out as ``[dx0, dv0, dtheta0, dOmega0 | dtheta_q (n,3), domega (n,3),
dtheta_R (n,3), dOmega (n,3)]``, so that the Runge-Kutta combinations are
single array operations.
"""

from __future__ import annotations

import numpy as np

from protocol.geometry import so3_dexp_inv, so3_exp
from protocol.state import SystemState, resting_state
from protocol.system import System

from . import plant_kernel
from .dynamics import Accelerations, accelerations


def step(system: System, state: SystemState, thrust: np.ndarray, moment: np.ndarray, dt: float) -> SystemState:
    """Advance ``state`` by ``dt`` seconds under constant thrust ``(n,)`` N and moment ``(n, 3)`` N·m."""
    if not (np.isfinite(dt) and dt > 0):
        raise ValueError(f"dt must be finite and > 0, got {dt}")
    n = state.n
    # Rotation vectors that are body-trivialized (payload, vehicles) enter dexp^-1 with a minus sign.
    sign = np.ones((2 * n + 1, 1))
    sign[0] = -1.0
    sign[n + 1:] = -1.0
    k1 = _slope(system, state, thrust, moment, None, sign)
    k2 = _slope(system, _advance(state, k1, 0.5 * dt), thrust, moment, 0.5 * dt * k1, sign)
    k3 = _slope(system, _advance(state, k2, 0.5 * dt), thrust, moment, 0.5 * dt * k2, sign)
    k4 = _slope(system, _advance(state, k3, dt), thrust, moment, dt * k3, sign)
    end = _advance(state, (k1 + 2.0 * (k2 + k3) + k4) / 6.0, dt)
    # The result is validated (finite, right shapes): a NaN input stops here, not later.
    return SystemState(end.x0, end.v0, end.R0, end.Omega0, end.q, end.omega, end.R, end.Omega)


def _rotation_rows(flat: np.ndarray, n: int) -> np.ndarray:
    """The (2n+1, 3) rotation-vector rows (payload, links, vehicles) of a flat slope."""
    v = flat[12:].reshape(4, n, 3)
    return np.concatenate([flat[6:9][None], v[0], v[2]])


def _slope(system, state, thrust, moment, offset, sign) -> np.ndarray:
    acc = accelerations(system, state, thrust, moment)
    n = state.n
    rates = np.concatenate([state.Omega0[None], state.omega, state.Omega])
    if offset is not None:
        theta = sign * _rotation_rows(offset, n)
        rates = so3_dexp_inv(theta, rates)
    return np.concatenate([
        state.v0, acc.payload_accel, rates[0], acc.payload_angular_accel,
        rates[1:n + 1].ravel(), acc.link_angular_accel.ravel(), rates[n + 1:].ravel(), acc.vehicle_angular_accel.ravel(),
    ])


def _advance(state: SystemState, slope: np.ndarray, h: float) -> SystemState:
    n = state.n
    inc = h * slope
    rot = so3_exp(_rotation_rows(inc, n))  # one batched exponential for payload, links, vehicles
    v = inc[12:].reshape(4, n, 3)
    q = np.einsum("nab,nb->na", rot[1:n + 1], state.q)
    omega = state.omega + v[1]
    omega = omega - np.einsum("ij,ij->i", q, omega)[:, None] * q
    return SystemState.unchecked(
        x0=state.x0 + inc[0:3],
        v0=state.v0 + inc[3:6],
        R0=state.R0 @ rot[0],
        Omega0=state.Omega0 + inc[9:12],
        q=q,
        omega=omega,
        R=state.R @ rot[n + 1:],
        Omega=state.Omega + v[3],
    )


class CompiledPlant:
    """:func:`step` and :func:`sitl_plant.dynamics.accelerations` for one system, compiled
    (:mod:`sitl_plant.plant_kernel`): the same results to rounding, ~20x faster at n = 3.

    Inputs are made C-contiguous float64, so that one compiled signature serves every
    call; the kernels are compiled (or loaded from numba's cache) at construction.
    """

    def __init__(self, system: System):
        c = np.ascontiguousarray
        self.system = system
        self._constants = (float(system.payload_mass), float(system.gravity), c(system.payload_inertia, dtype=float),
                           c(system.attach, dtype=float), c(system.vehicle_mass, dtype=float),
                           c(system.link_length, dtype=float), c(system.vehicle_inertia, dtype=float),
                           c(system.vehicle_inertia_inv, dtype=float))
        rest = resting_state(system.n, x0=(0.0, 0.0, -1.0))
        self.step(rest, np.zeros(system.n), np.zeros((system.n, 3)), 1e-3)
        self.vehicle_kinematics(rest)

    @staticmethod
    def state_arrays(state: SystemState) -> tuple:
        """The state's fields as contiguous float64 arrays, in SystemState's order."""
        c = np.ascontiguousarray
        return (c(state.x0, dtype=float), c(state.v0, dtype=float), c(state.R0, dtype=float),
                c(state.Omega0, dtype=float), c(state.q, dtype=float), c(state.omega, dtype=float),
                c(state.R, dtype=float), c(state.Omega, dtype=float))

    def vehicle_accelerations(self, state: SystemState, thrust, moment) -> np.ndarray:
        """Every vehicle's acceleration (n, 3), m/s^2 NED, under thrust (n,) N and moment (n, 3) N m."""
        acc = self.accelerations(state, thrust, moment)
        x0, v0, R0, W0, q, omega, _, _ = self.state_arrays(state)
        return plant_kernel.vehicle_accelerations(R0, W0, q, omega, acc.payload_accel, acc.payload_angular_accel,
                                                  acc.link_angular_accel, self._constants[3], self._constants[5])

    def vehicle_kinematics(self, state: SystemState) -> tuple[np.ndarray, np.ndarray]:
        """Every vehicle's position and velocity (n, 3), m and m/s NED."""
        x0, v0, R0, W0, q, omega, _, _ = self.state_arrays(state)
        return plant_kernel.vehicle_kinematics(x0, v0, R0, W0, q, omega, self._constants[3], self._constants[5])

    @staticmethod
    def _arrays(state: SystemState, thrust, moment):
        c = np.ascontiguousarray
        return (c(state.x0, dtype=float), c(state.v0, dtype=float), c(state.R0, dtype=float),
                c(state.Omega0, dtype=float), c(state.q, dtype=float), c(state.omega, dtype=float),
                c(state.R, dtype=float), c(state.Omega, dtype=float), c(thrust, dtype=float), c(moment, dtype=float))

    def accelerations(self, state: SystemState, thrust, moment) -> Accelerations:
        out = plant_kernel.accelerations(*self._arrays(state, thrust, moment), *self._constants)
        return Accelerations(*out)

    def step(self, state: SystemState, thrust, moment, dt: float) -> SystemState:
        """As :func:`step`: ``state`` advanced by ``dt`` s under constant thrust (n,) N and moment (n, 3) N·m."""
        if not (np.isfinite(dt) and dt > 0):
            raise ValueError(f"dt must be finite and > 0, got {dt}")
        end, finite = plant_kernel.step(*self._arrays(state, thrust, moment), float(dt), *self._constants)
        if not finite:
            return SystemState(*end)  # validation names the non-finite field
        return SystemState.unchecked(*end)
