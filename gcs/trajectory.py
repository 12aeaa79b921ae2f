"""Payload reference trajectories with exact derivatives.

Each trajectory's ``.at(t)`` returns a :class:`ReferenceSample`: the desired
payload position and attitude with their derivatives as values, plus the Taylor
jets (see :mod:`gcs.taylor`) from which the controller derives the feed-forward
of the links and vehicles. Positions in NED (m), attitudes body to NED, angular
velocities in the payload body frame.
"""

from __future__ import annotations

from dataclasses import dataclass
from math import factorial

import numpy as np

from protocol.geometry import E3, so3_exp

from . import taylor

# Highest derivative of the desired position carried in a sample's jet. The
# controller needs order 6: the vehicles' commanded body rates depend on the
# third derivative of the desired link directions, which depend on the fourth
# derivative of the desired force (x0d^(6)) and the third of the desired moment
# (x0d^(6) through the attitude reference).
JET_ORDER = 6


@dataclass(frozen=True, slots=True)
class ReferenceSample:
    """Desired payload motion at time ``t``.

    Attributes
    ----------
    t : float, s
    position, velocity, acceleration : (3,), m, m/s, m/s², NED
    attitude : (3, 3), desired R0d, body to NED
    angular_velocity, angular_acceleration : (3,), rad/s, rad/s², payload body frame (Omega0d and its rate)
    position_jet : (JET_ORDER + 1, 3), Taylor coefficients of x0d
    attitude_jet : (JET_ORDER, 3, 3), Taylor coefficients of R0d
    angular_velocity_jet : (JET_ORDER - 1, 3), Taylor coefficients of Omega0d
    """

    t: float
    position: np.ndarray
    velocity: np.ndarray
    acceleration: np.ndarray
    attitude: np.ndarray
    angular_velocity: np.ndarray
    angular_acceleration: np.ndarray
    position_jet: np.ndarray
    attitude_jet: np.ndarray
    angular_velocity_jet: np.ndarray


def _sample(t: float, position_jet: np.ndarray, attitude_jet: np.ndarray) -> ReferenceSample:
    omega_jet = taylor.vee_of_skew_product(attitude_jet, taylor.derivative(attitude_jet))
    return ReferenceSample(
        t=float(t),
        position=position_jet[0],
        velocity=position_jet[1],
        acceleration=2.0 * position_jet[2],
        attitude=attitude_jet[0],
        angular_velocity=omega_jet[0],
        angular_acceleration=omega_jet[1],
        position_jet=position_jet,
        attitude_jet=attitude_jet,
        angular_velocity_jet=omega_jet,
    )


def heading_attitude_jet(velocity_jet: np.ndarray) -> np.ndarray:
    """R0d with its first axis along the horizontal velocity and its third axis down.

    The paper's example: ``R0d = [v/|v|, e3 x v/|v|, e3]`` (its path is level).
    """
    horizontal = velocity_jet.copy()
    horizontal[..., 2] = 0.0
    b1 = taylor.normalize(horizontal)
    e3 = taylor.constant(E3, b1.shape[0])
    b2 = taylor.cross(e3, b1)
    return np.stack([b1, b2, e3], axis=-1)


@dataclass(frozen=True, slots=True)
class FigureEight:
    """The paper's figure-eight (a Lissajous curve), attitude tangent to the path.

    ``x0d(t) = centre + amplitude * sin(2 pi frequency t + phase)`` per axis. The
    defaults are the paper's ``[1.2 sin(0.4 pi t), 4.2 cos(0.2 pi t), -0.5]``.
    """

    centre: tuple = (0.0, 0.0, -0.5)
    amplitude: tuple = (1.2, 4.2, 0.0)
    frequency_hz: tuple = (0.2, 0.1, 0.0)
    phase: tuple = (0.0, np.pi / 2, 0.0)

    def at(self, t: float) -> ReferenceSample:
        w = 2.0 * np.pi * np.asarray(self.frequency_hz)
        amp = np.asarray(self.amplitude)
        ph = np.asarray(self.phase)
        k = np.arange(JET_ORDER + 1)[:, None]
        fact = np.array([factorial(i) for i in range(JET_ORDER + 1)], dtype=float)[:, None]
        # d^k/dt^k sin(w t + ph) = w^k sin(w t + ph + k pi/2)
        pos = amp * w**k * np.sin(w * t + ph + k * np.pi / 2) / fact
        pos[0] += np.asarray(self.centre)
        return _sample(t, pos, heading_attitude_jet(taylor.derivative(pos)))


@dataclass(frozen=True, slots=True)
class Hover:
    """Hold the payload at ``position`` (NED, m) with heading ``yaw_rad`` about e3."""

    position: tuple = (0.0, 0.0, -1.0)
    yaw_rad: float = 0.0

    def at(self, t: float) -> ReferenceSample:
        pos = taylor.constant(np.asarray(self.position, dtype=float), JET_ORDER + 1)
        att = taylor.constant(so3_exp(self.yaw_rad * E3), JET_ORDER)
        return _sample(t, pos, att)


# s(tau) = 126 tau^5 - 420 tau^6 + 540 tau^7 - 315 tau^8 + 70 tau^9: rises from 0 to 1
# with its first four derivatives zero at both ends (velocity to snap continuous).
_SMOOTH_STEP = np.polynomial.Polynomial([0, 0, 0, 0, 0, 126, -420, 540, -315, 70])


@dataclass(frozen=True, slots=True)
class PointToPoint:
    """Move the payload from ``start`` to ``end`` (NED, m) in ``duration_s`` from ``t_start``.

    The profile is the degree-9 polynomial that starts and stops with zero
    velocity, acceleration, jerk and snap; the heading ``yaw_rad`` is held.
    Before ``t_start`` it holds ``start``, after the move ``end``.
    """

    start: tuple
    end: tuple
    duration_s: float
    t_start: float = 0.0
    yaw_rad: float = 0.0

    def __post_init__(self):
        if not (np.isfinite(self.duration_s) and self.duration_s > 0):
            raise ValueError(f"duration_s must be > 0, got {self.duration_s}")

    def at(self, t: float) -> ReferenceSample:
        start = np.asarray(self.start, dtype=float)
        delta = np.asarray(self.end, dtype=float) - start
        tau = (t - self.t_start) / self.duration_s
        coeffs = np.zeros(JET_ORDER + 1)
        if tau >= 1.0:
            coeffs[0] = 1.0
        elif tau > 0.0:
            poly = _SMOOTH_STEP
            for k in range(JET_ORDER + 1):
                coeffs[k] = poly(tau) / factorial(k) / self.duration_s**k
                poly = poly.deriv()
        pos = coeffs[:, None] * delta
        pos[0] += start
        att = taylor.constant(so3_exp(self.yaw_rad * E3), JET_ORDER)
        return _sample(t, pos, att)


def figure_eight(**kwargs) -> FigureEight:
    """The paper's figure-eight reference (keyword arguments override its parameters)."""
    return FigureEight(**kwargs)


@dataclass(frozen=True, slots=True)
class Then:
    """``first`` until ``switch_s``, ``second`` after (both sampled at the same absolute time)."""

    first: object
    second: object
    switch_s: float

    def at(self, t: float) -> ReferenceSample:
        return self.first.at(t) if t < self.switch_s else self.second.at(t)


def yaw_of(attitude: np.ndarray) -> float:
    """Heading (rad, about e3 down) of a body-to-NED rotation."""
    return float(np.arctan2(attitude[1, 0], attitude[0, 0]))


def named(name: str, **kwargs):
    """Trajectory by command-line name: ``figure8``, ``hover``."""
    if name in ("figure8", "figure-eight", "figure_eight"):
        return FigureEight(**kwargs)
    if name == "hover":
        return Hover(**kwargs)
    raise ValueError(f"unknown trajectory {name!r}: use figure8 or hover")


def _hermite_to_rest(start_derivs: np.ndarray, end_value: np.ndarray, duration: float) -> np.ndarray:
    """Coefficients (10, d) in tau = (t - t0)/duration of the degree-9 polynomial that starts with the
    given value and first four time derivatives ``start_derivs`` (5, d) and ends at ``end_value`` at rest."""
    rows, rhs = [], []
    for k in range(5):  # p^(k)(0) = start^(k) * duration^k
        rows.append([factorial(j) / factorial(j - k) * 0.0**(j - k) if j >= k else 0.0 for j in range(10)])
        rhs.append(start_derivs[k] * duration**k)
    for k in range(5):  # p(1) = end, p^(k)(1) = 0 for k >= 1
        rows.append([factorial(j) / factorial(j - k) if j >= k else 0.0 for j in range(10)])
        rhs.append(end_value if k == 0 else np.zeros_like(end_value))
    return np.linalg.solve(np.array(rows), np.array(rhs))


@dataclass(frozen=True)
class ReturnToRest:
    """From a reference sample in motion back to ``end`` (NED, m) at rest, in ``duration_s``.

    Position and heading are degree-9 polynomials that match the sample's value
    and first four derivatives at ``start.t`` (no jump in velocity, acceleration,
    jerk or snap) and arrive with all of them zero. The attitude is pure heading
    (level payload), as in the paper's reference. After the move it holds ``end``.
    """

    start: ReferenceSample
    end: tuple
    duration_s: float

    def __post_init__(self):
        pos = taylor.values(self.start.position_jet)[:5]
        w = taylor.values(self.start.angular_velocity_jet)[:4, 2]  # heading rate and its derivatives
        yaw0 = yaw_of(self.start.attitude)
        object.__setattr__(self, "_pos", _hermite_to_rest(pos, np.asarray(self.end, dtype=float), self.duration_s))
        yaw_end = yaw0 + w[0] * self.duration_s / 2.0  # coast a little in heading, then stop
        object.__setattr__(self, "_yaw", _hermite_to_rest(np.concatenate([[yaw0], w])[:, None], np.array([yaw_end]),
                                                          self.duration_s))

    def at(self, t: float) -> ReferenceSample:
        tau = min(max((t - self.start.t) / self.duration_s, 0.0), 1.0)
        coeffs = np.zeros((JET_ORDER + 1, 10))
        for order in range(JET_ORDER + 1):
            j = np.arange(order, 10)
            falling = np.array([factorial(x) / factorial(x - order) for x in j])
            coeffs[order, j] = falling * tau ** (j - order) / factorial(order) / self.duration_s**order
        if tau >= 1.0:
            coeffs[1:] = 0.0
        pos = coeffs @ self._pos  # Taylor coefficients of position
        yaw = (coeffs @ self._yaw)[:, 0]
        # R0d = Rz(yaw(t)) as a jet: cos and sin of a jet by their Taylor recurrences.
        c, s_ = _cos_sin_jet(yaw)
        zero = np.zeros_like(c)
        one = taylor.constant(1.0, len(c))
        att = np.stack([np.stack([c, -s_, zero], -1), np.stack([s_, c, zero], -1), np.stack([zero, zero, one], -1)], -2)
        return _sample(t, pos, att[:JET_ORDER])


def _cos_sin_jet(a: np.ndarray):
    """Jets of cos(a), sin(a) for a scalar jet a: s' = c a', c' = -s a'."""
    L = len(a)
    c, s_ = np.zeros(L), np.zeros(L)
    c[0], s_[0] = np.cos(a[0]), np.sin(a[0])
    da = np.arange(1, L) * a[1:]  # coefficients of a'
    for k in range(1, L):
        # k c_k = -sum_{j<k} s_j (a')_{k-1-j},  k s_k = sum_{j<k} c_j (a')_{k-1-j}
        c[k] = -np.dot(s_[:k], da[k - 1::-1][:k]) / k
        s_[k] = np.dot(c[:k], da[k - 1::-1][:k]) / k
    return c, s_
