"""The state of the payload-links-vehicles system, in the paper's notation.

This is what crosses the wire (payload and links over Zenoh, vehicles over
MAVLink) and what both the plant and the ground controller compute with.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .errors import StateError
from .geometry import E3, cross

# Tolerances used to reject a state that is off its manifold. Integrators keep
# far tighter bounds (1e-9); these only catch corrupted or mis-framed input.
UNIT_TOLERANCE = 1e-6
ORTHOGONALITY_TOLERANCE = 1e-6


@dataclass(frozen=True, slots=True)
class SystemState:
    """Full state; world frame NED (e3 down), body frames FRD.

    Attributes
    ----------
    x0 : (3,), m, payload centre of mass in NED
    v0 : (3,), m/s, its velocity in NED
    R0 : (3, 3), payload attitude, body to NED
    Omega0 : (3,), rad/s, payload angular velocity in the payload body frame
    q : (n, 3), unit vectors from each vehicle towards its attachment point, NED
    omega : (n, 3), rad/s, link angular velocities in NED, perpendicular to q
    R : (n, 3, 3), vehicle attitudes, body FRD to NED
    Omega : (n, 3), rad/s, vehicle angular velocities in their body frames
    """

    x0: np.ndarray
    v0: np.ndarray
    R0: np.ndarray
    Omega0: np.ndarray
    q: np.ndarray
    omega: np.ndarray
    R: np.ndarray
    Omega: np.ndarray

    def __post_init__(self):
        n = np.shape(self.q)[0] if np.ndim(self.q) == 2 else -1
        expected = {
            "x0": (3,), "v0": (3,), "R0": (3, 3), "Omega0": (3,),
            "q": (n, 3), "omega": (n, 3), "R": (n, 3, 3), "Omega": (n, 3),
        }
        for name, shape in expected.items():
            value = np.asarray(getattr(self, name), dtype=float)
            if value.shape != shape or n < 1:
                raise StateError(name, f"shape {value.shape}, expected {shape} with n >= 1 vehicles")
            if not np.all(np.isfinite(value)):
                raise StateError(name, "contains a non-finite value")
            object.__setattr__(self, name, value)

    @classmethod
    def unchecked(cls, x0, v0, R0, Omega0, q, omega, R, Omega) -> "SystemState":
        """Build without validation, for intermediate values computed from a valid state
        (integrator stages). Anything that came from outside goes through the constructor."""
        self = object.__new__(cls)
        for name, value in zip(cls.__slots__, (x0, v0, R0, Omega0, q, omega, R, Omega)):
            object.__setattr__(self, name, value)
        return self

    @property
    def n(self) -> int:
        return self.q.shape[0]

    def check_manifold(self, tol: float = UNIT_TOLERANCE) -> None:
        """Raise :class:`StateError` if a rotation, link direction or link rate is off its manifold."""
        eye = np.eye(3)
        if np.abs(self.R0.T @ self.R0 - eye).max() > tol or np.linalg.det(self.R0) < 0:
            raise StateError("R0", "is not a rotation matrix")
        if np.abs(np.swapaxes(self.R, -1, -2) @ self.R - eye).max() > tol or np.any(np.linalg.det(self.R) < 0):
            raise StateError("R", "is not a stack of rotation matrices")
        if np.abs(np.linalg.norm(self.q, axis=1) - 1.0).max() > tol:
            raise StateError("q", "link directions must be unit vectors")
        if np.abs(np.einsum("ij,ij->i", self.q, self.omega)).max() > ORTHOGONALITY_TOLERANCE * max(
            1.0, float(np.abs(self.omega).max())
        ):
            raise StateError("omega", "link angular velocities must be perpendicular to q")

    def replace(self, **changes) -> "SystemState":
        """A copy with some fields changed."""
        fields = {name: getattr(self, name) for name in self.__slots__}
        fields.update(changes)
        return SystemState(**fields)


def vehicle_positions(attach: np.ndarray, link_length: np.ndarray, state: SystemState) -> np.ndarray:
    """``x_i = x0 + R0 rho_i - l_i q_i``, shape (n, 3), m, NED."""
    return state.x0 + attach @ state.R0.T - link_length[:, None] * state.q


def vehicle_velocities(attach: np.ndarray, link_length: np.ndarray, state: SystemState) -> np.ndarray:
    """``v_i = v0 + R0 hat(Omega0) rho_i - l_i omega_i x q_i``, shape (n, 3), m/s, NED."""
    rate = cross(state.Omega0, attach) @ state.R0.T
    return state.v0 + rate - link_length[:, None] * cross(state.omega, state.q)


def resting_state(n: int, x0=(0.0, 0.0, 0.0), R0=None) -> SystemState:
    """Links vertical (``q_i = e3``), every body level and at rest: the paper's initial condition."""
    return SystemState(
        x0=np.array(x0, dtype=float),
        v0=np.zeros(3),
        R0=np.eye(3) if R0 is None else np.asarray(R0, dtype=float),
        Omega0=np.zeros(3),
        q=np.tile(E3, (n, 1)),
        omega=np.zeros((n, 3)),
        R=np.tile(np.eye(3), (n, 1, 1)),
        Omega=np.zeros((n, 3)),
    )


def link_rates_from_vehicles(attach, link_length, x0, v0, R0, Omega0, positions, velocities):
    """Links reconstructed from vehicle positions ``(n, 3)`` and velocities: ``(q (n,3), omega (n,3))``.

    ``q_i = (x0 + R0 rho_i - x_i) / |.|`` and ``omega_i = q_i x dq_i/dt`` with
    ``l_i dq_i/dt = v0 + R0 (Omega0 x rho_i) - v_i`` (its part along q_i removed).
    """
    d = x0 + attach @ R0.T - positions
    q = d / np.linalg.norm(d, axis=1, keepdims=True)
    q_dot = (v0 + cross(Omega0, attach) @ R0.T - velocities) / link_length[:, None]
    q_dot = q_dot - np.einsum("ij,ij->i", q, q_dot)[:, None] * q
    return q, cross(q, q_dot)
