"""Rotations and unit vectors shared by the plant and the ground controller.

Conventions (see README.md):
- world frame NED (e3 points down), body frame FRD;
- a rotation matrix ``R`` maps body coordinates to world coordinates;
- quaternions are ``[w, x, y, z]`` (MAVLink order) and rotate body FRD to NED.

Every function accepts a leading batch axis ("vehicles first"): ``(3,)`` or
``(n, 3)`` vectors, ``(3, 3)`` or ``(n, 3, 3)`` matrices.
"""

from __future__ import annotations

import math

import numpy as np

E1 = np.array([1.0, 0.0, 0.0])
E2 = np.array([0.0, 1.0, 0.0])
E3 = np.array([0.0, 0.0, 1.0])  # down, in NED

# Below this rotation angle the series forms of exp/log/dexp are used; their
# truncation error there is below double precision.
_SMALL_ANGLE = 1e-4


# Levi-Civita symbol: cross(a, b)_i = eps_ijk a_j b_k and hat(v)_ij = -eps_ijk v_k.
LEVI_CIVITA = np.zeros((3, 3, 3))
LEVI_CIVITA[0, 1, 2] = LEVI_CIVITA[1, 2, 0] = LEVI_CIVITA[2, 0, 1] = 1.0
LEVI_CIVITA[0, 2, 1] = LEVI_CIVITA[2, 1, 0] = LEVI_CIVITA[1, 0, 2] = -1.0


def cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Cross product along the last axis with broadcasting.

    ``np.cross`` spends tens of microseconds per call on argument handling; one
    einsum against the Levi-Civita symbol does the same product several times faster.
    """
    return np.einsum("ijk,...j,...k->...i", LEVI_CIVITA, a, b)


def hat(v: np.ndarray) -> np.ndarray:
    """Skew matrix of ``v`` (``hat(a) @ b == cross(a, b)``); ``(..., 3) -> (..., 3, 3)``."""
    return np.einsum("ijk,...k->...ij", -LEVI_CIVITA, np.asarray(v, dtype=float))


def vee(m: np.ndarray) -> np.ndarray:
    """Inverse of :func:`hat` for the skew part of ``m``; ``(..., 3, 3) -> (..., 3)``."""
    m = np.asarray(m, dtype=float)
    return 0.5 * np.stack(
        [m[..., 2, 1] - m[..., 1, 2], m[..., 0, 2] - m[..., 2, 0], m[..., 1, 0] - m[..., 0, 1]],
        axis=-1,
    )


def so3_exp(phi: np.ndarray) -> np.ndarray:
    """Rodrigues' formula, ``exp(hat(phi))``; ``(..., 3) -> (..., 3, 3)``.

    Written as ``cos(t) I + sin(t)/t hat(phi) + (1 - cos t)/t² phi phi^T`` with
    ``np.sinc`` so that ``t = 0`` needs no special case.
    """
    phi = np.asarray(phi, dtype=float)
    theta = np.sqrt(np.einsum("...i,...i->...", phi, phi))
    a = np.sinc(theta / np.pi)  # sin(t)/t
    half = np.sinc(theta / (2.0 * np.pi))
    b = 0.5 * half * half  # (1 - cos t)/t²
    return (
        np.cos(theta)[..., None, None] * np.eye(3)
        + a[..., None, None] * hat(phi)
        + b[..., None, None] * (phi[..., :, None] * phi[..., None, :])
    )


def so3_log(r: np.ndarray) -> np.ndarray:
    """Rotation vector ``phi`` with ``so3_exp(phi) == r``, angle in [0, pi]; ``(..., 3, 3) -> (..., 3)``."""
    r = np.asarray(r, dtype=float)
    cos_theta = np.clip((np.trace(r, axis1=-2, axis2=-1) - 1.0) * 0.5, -1.0, 1.0)
    theta = np.arccos(cos_theta)
    axis_sin = vee(r)  # = sin(theta) * axis
    sin_theta = np.sin(theta)
    small = theta < _SMALL_ANGLE
    near_pi = theta > np.pi - 1e-3
    scale = np.where(small, 1.0 + theta**2 / 6.0, theta / np.where(small | near_pi, 1.0, sin_theta))
    phi = scale[..., None] * axis_sin
    if np.any(near_pi):
        # Near pi, sin(theta) loses the axis; read it from the symmetric part,
        # (R + R^T)/2 - cos(theta) I = (1 - cos(theta)) a a^T, instead.
        rp = r[near_pi]
        sym = 0.5 * (rp + np.swapaxes(rp, -1, -2)) - cos_theta[near_pi][:, None, None] * np.eye(3)
        col = np.argmax(np.diagonal(sym, axis1=-2, axis2=-1), axis=-1)
        axis = sym[np.arange(len(col)), col]
        axis = axis / np.linalg.norm(axis, axis=-1, keepdims=True)
        flip = np.einsum("ij,ij->i", axis, axis_sin[near_pi]) < 0
        axis[flip] *= -1
        phi = np.array(phi)
        phi[near_pi] = theta[near_pi][:, None] * axis
    return phi


def so3_dexp_inv(phi: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Inverse of the left-trivialized differential of exp at ``phi``, applied to ``v``.

    If ``R(t) = exp(hat(phi(t))) R0`` and ``dR/dt = hat(w) R``, then
    ``dphi/dt = so3_dexp_inv(phi, w)``. Truncated after the Bernoulli term
    B2 = 1/6, which is exact to the order that a 4th-order Runge-Kutta-Munthe-Kaas
    step needs. Shapes ``(..., 3)``.
    """
    c = cross(phi, v)
    return v - 0.5 * c + cross(phi, c) / 12.0


def orthonormalize(r: np.ndarray) -> np.ndarray:
    """Nearest rotation matrix (polar decomposition by SVD); ``(..., 3, 3)``."""
    u, _, vt = np.linalg.svd(r)
    d = np.sign(np.linalg.det(u @ vt))
    u = u.copy()
    u[..., :, 2] *= d[..., None]
    return u @ vt


def attitude_error(r_des: np.ndarray, r: np.ndarray) -> np.ndarray:
    """``e_R = 1/2 vee(R_d^T R - R^T R_d)`` of the paper, in the body frame of ``r``."""
    return vee(np.swapaxes(r_des, -1, -2) @ r)  # vee() takes the skew part, which supplies the 1/2


def rotation_distance(r_des: np.ndarray, r: np.ndarray) -> np.ndarray:
    """``1/2 ||R - R_d||_F^2 = tr(I - R_d^T R)``, the error plotted in the paper's Fig. 3."""
    return 3.0 - np.einsum("...ij,...ij->...", r_des, r)


def direction_distance(q_des: np.ndarray, q: np.ndarray) -> np.ndarray:
    """``1/2 ||q - q_d||^2`` for unit vectors, the link error of the paper's Fig. 3."""
    d = q - q_des
    return 0.5 * np.einsum("...i,...i->...", d, d)


def normalize(v: np.ndarray) -> np.ndarray:
    """``v / |v|`` along the last axis."""
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def project_tangent(q: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Component of ``v`` perpendicular to the unit vector ``q`` (tangent space of S² at q)."""
    return v - np.einsum("...i,...i->...", q, v)[..., None] * q


def _quaternion_pivot_tensor() -> np.ndarray:
    """C with ``K = I4 + einsum(C, R)``: K[a, b] = 4 p_a p_b for p = [w, x, y, z] (Shepperd's matrix)."""
    c = np.zeros((4, 4, 3, 3))
    # diagonal: 4w² = 1 + r00 + r11 + r22, 4x² = 1 + r00 - r11 - r22, ...
    for a, signs in enumerate([(1, 1, 1), (1, -1, -1), (-1, 1, -1), (-1, -1, 1)]):
        for i in range(3):
            c[a, a, i, i] = signs[i]
    pairs = {  # off-diagonal: 4wx = r21 - r12, 4wy = r02 - r20, 4wz = r10 - r01, 4xy = r01 + r10, ...
        (0, 1): [((2, 1), 1), ((1, 2), -1)], (0, 2): [((0, 2), 1), ((2, 0), -1)], (0, 3): [((1, 0), 1), ((0, 1), -1)],
        (1, 2): [((0, 1), 1), ((1, 0), 1)], (1, 3): [((0, 2), 1), ((2, 0), 1)], (2, 3): [((1, 2), 1), ((2, 1), 1)],
    }
    for (a, b), terms in pairs.items():
        for (i, j), sign in terms:
            c[a, b, i, j] = c[b, a, i, j] = sign
    return c


_QUAT_PIVOT = _quaternion_pivot_tensor()


# Below this many matrices or quaternions, scalar Python arithmetic beats numpy's per-call overhead
# (about 3 µs against 20 µs for one): these conversions sit on the telemetry-to-setpoint path.
SMALL_BATCH = 16


def rotation_to_quaternion(r: np.ndarray) -> np.ndarray:
    """Rotation matrix (body FRD to NED) to unit quaternion ``[w, x, y, z]`` with ``w >= 0``.

    Shepperd's method: ``K = 4 p p^T`` is linear in R; its row with the largest
    diagonal entry, divided by the square root of that entry, is ``2 p`` to full precision.
    """
    r = np.asarray(r, dtype=float)
    if r.ndim == 2:
        return np.array(_matrix_to_quaternion(r.tolist()))
    if r.ndim == 3 and len(r) <= SMALL_BATCH:
        return np.array([_matrix_to_quaternion(m) for m in r.tolist()]).reshape(len(r), 4)
    k = np.eye(4) + np.einsum("abij,...ij->...ab", _QUAT_PIVOT, r)
    diag = np.diagonal(k, axis1=-2, axis2=-1)
    pivot = np.argmax(diag, axis=-1)[..., None]
    row = np.take_along_axis(k, pivot[..., None], axis=-2)[..., 0, :]
    q = row / np.sqrt(np.take_along_axis(diag, pivot, axis=-1))
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    return np.where(q[..., :1] < 0, -q, q)


def _matrix_to_quaternion(m: list) -> list:
    """:func:`rotation_to_quaternion` of one matrix given as nested lists, in scalar arithmetic."""
    (r00, r01, r02), (r10, r11, r12), (r20, r21, r22) = m
    rows = (  # the rows of K = 4 p p^T, as in _quaternion_pivot_tensor
        (1 + r00 + r11 + r22, r21 - r12, r02 - r20, r10 - r01),
        (r21 - r12, 1 + r00 - r11 - r22, r01 + r10, r02 + r20),
        (r02 - r20, r01 + r10, 1 - r00 + r11 - r22, r12 + r21),
        (r10 - r01, r02 + r20, r12 + r21, 1 - r00 - r11 + r22),
    )
    pivot = max(range(4), key=lambda a: rows[a][a])
    row = rows[pivot]
    norm = math.sqrt(sum(v * v for v in row))
    sign = -1.0 if row[0] < 0 else 1.0
    return [sign * v / norm for v in row]


def quaternion_to_rotation(quat: np.ndarray) -> np.ndarray:
    """Quaternion ``[w, x, y, z]`` (normalized here) to rotation matrix body FRD to NED."""
    quat = np.asarray(quat, dtype=float)
    if quat.ndim == 1:
        return np.array(_quaternion_to_matrix(*quat.tolist()))
    quat = quat / np.linalg.norm(quat, axis=-1, keepdims=True)
    w, x, y, z = quat[..., 0], quat[..., 1], quat[..., 2], quat[..., 3]
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
            np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
            np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
        ],
        axis=-2,
    )


def _quaternion_to_matrix(w: float, x: float, y: float, z: float) -> list:
    """:func:`quaternion_to_rotation` of one quaternion, in scalar arithmetic (nested lists)."""
    norm = math.sqrt(w * w + x * x + y * y + z * z)
    if norm == 0.0:  # as numpy's 0/0: NaN, which the callers' finiteness checks then reject
        return [[math.nan] * 3 for _ in range(3)]
    w, x, y, z = w / norm, x / norm, y / norm, z / norm
    return [
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ]
