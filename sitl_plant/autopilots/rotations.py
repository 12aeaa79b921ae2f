"""Rotation arithmetic for the compiled autopilot kernels, as the firmwares do it.

Quaternions are ``[w, x, y, z]``, Hamilton product, rotating body FRD to NED, as in
ArduPilot's ``AP_Math/quaternion.cpp`` and PX4's ``matrix/Quaternion.hpp``. Every
function writes into an ``out`` array (no allocation on the hot path) unless it
returns a scalar.
"""

from __future__ import annotations

import numpy as np
from numba import njit


@njit(cache=True, inline="always")
def mul(a, b, out):
    """``out = a * b`` (Hamilton)."""
    w = a[0] * b[0] - a[1] * b[1] - a[2] * b[2] - a[3] * b[3]
    x = a[0] * b[1] + a[1] * b[0] + a[2] * b[3] - a[3] * b[2]
    y = a[0] * b[2] - a[1] * b[3] + a[2] * b[0] + a[3] * b[1]
    z = a[0] * b[3] + a[1] * b[2] - a[2] * b[1] + a[3] * b[0]
    out[0] = w
    out[1] = x
    out[2] = y
    out[3] = z


@njit(cache=True, inline="always")
def conj(a, out):
    """Inverse of a unit quaternion."""
    out[0] = a[0]
    out[1] = -a[1]
    out[2] = -a[2]
    out[3] = -a[3]


@njit(cache=True, inline="always")
def normalize(a):
    n = np.sqrt(a[0] * a[0] + a[1] * a[1] + a[2] * a[2] + a[3] * a[3])
    if n > 0.0:
        for k in range(4):
            a[k] /= n


@njit(cache=True, inline="always")
def rotate(q, v, out):
    """``out = R(q) v``: a vector in the quaternion's "from" frame expressed in its "to" frame."""
    w, x, y, z = q[0], q[1], q[2], q[3]
    vx, vy, vz = v[0], v[1], v[2]
    # t = 2 (q_xyz x v); out = v + w t + q_xyz x t
    tx = 2.0 * (y * vz - z * vy)
    ty = 2.0 * (z * vx - x * vz)
    tz = 2.0 * (x * vy - y * vx)
    out[0] = vx + w * tx + (y * tz - z * ty)
    out[1] = vy + w * ty + (z * tx - x * tz)
    out[2] = vz + w * tz + (x * ty - y * tx)


@njit(cache=True, inline="always")
def from_axis_angle(v, out):
    """``exp`` of the rotation vector ``v`` (rad): angle |v| about v/|v|; identity for v = 0."""
    t = np.sqrt(v[0] * v[0] + v[1] * v[1] + v[2] * v[2])
    if t == 0.0:
        out[0] = 1.0
        out[1] = 0.0
        out[2] = 0.0
        out[3] = 0.0
        return
    s = np.sin(0.5 * t) / t
    out[0] = np.cos(0.5 * t)
    out[1] = v[0] * s
    out[2] = v[1] * s
    out[3] = v[2] * s


@njit(cache=True, inline="always")
def to_axis_angle(q, out):
    """Rotation vector of ``q``, angle wrapped to [-pi, pi] (ArduPilot ``Quaternion::to_axis_angle``)."""
    l = np.sqrt(q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
    if l == 0.0:
        out[0] = q[1]
        out[1] = q[2]
        out[2] = q[3]
        return
    angle = 2.0 * np.arctan2(l, q[0])
    angle = wrap_pi(angle)
    out[0] = q[1] / l * angle
    out[1] = q[2] / l * angle
    out[2] = q[3] / l * angle


@njit(cache=True, inline="always")
def wrap_pi(a):
    while a > np.pi:
        a -= 2.0 * np.pi
    while a < -np.pi:
        a += 2.0 * np.pi
    return a


@njit(cache=True)
def from_rotation(R, out):
    """Quaternion of the rotation matrix ``R`` (body to NED), w >= 0 (Shepperd's method)."""
    tr = R[0, 0] + R[1, 1] + R[2, 2]
    if tr > 0.0:
        s = 2.0 * np.sqrt(tr + 1.0)
        out[0] = 0.25 * s
        out[1] = (R[2, 1] - R[1, 2]) / s
        out[2] = (R[0, 2] - R[2, 0]) / s
        out[3] = (R[1, 0] - R[0, 1]) / s
    elif R[0, 0] > R[1, 1] and R[0, 0] > R[2, 2]:
        s = 2.0 * np.sqrt(1.0 + R[0, 0] - R[1, 1] - R[2, 2])
        out[0] = (R[2, 1] - R[1, 2]) / s
        out[1] = 0.25 * s
        out[2] = (R[0, 1] + R[1, 0]) / s
        out[3] = (R[0, 2] + R[2, 0]) / s
    elif R[1, 1] > R[2, 2]:
        s = 2.0 * np.sqrt(1.0 + R[1, 1] - R[0, 0] - R[2, 2])
        out[0] = (R[0, 2] - R[2, 0]) / s
        out[1] = (R[0, 1] + R[1, 0]) / s
        out[2] = 0.25 * s
        out[3] = (R[1, 2] + R[2, 1]) / s
    else:
        s = 2.0 * np.sqrt(1.0 + R[2, 2] - R[0, 0] - R[1, 1])
        out[0] = (R[1, 0] - R[0, 1]) / s
        out[1] = (R[0, 2] + R[2, 0]) / s
        out[2] = (R[1, 2] + R[2, 1]) / s
        out[3] = 0.25 * s
    if out[0] < 0.0:
        for k in range(4):
            out[k] = -out[k]


@njit(cache=True, inline="always")
def yaw(q):
    """Euler (3-2-1) yaw of ``q`` (rad)."""
    return np.arctan2(2.0 * (q[0] * q[3] + q[1] * q[2]), 1.0 - 2.0 * (q[2] * q[2] + q[3] * q[3]))


@njit(cache=True, inline="always")
def from_yaw(psi, out):
    """Level attitude with heading ``psi`` (``Quaternion::from_euler(0, 0, psi)``)."""
    out[0] = np.cos(0.5 * psi)
    out[1] = 0.0
    out[2] = 0.0
    out[3] = np.sin(0.5 * psi)


@njit(cache=True)
def level_attitude(R):
    """The level attitude (3, 3) with the heading of ``R``: what a failsafe holds."""
    nx, ny = R[0, 0], R[1, 0]
    norm = np.sqrt(nx * nx + ny * ny)
    if norm < 1e-6:
        nx, ny, norm = 1.0, 0.0, 1.0
    nx /= norm
    ny /= norm
    out = np.zeros((3, 3))
    out[0, 0], out[1, 0] = nx, ny      # nose, level
    out[0, 1], out[1, 1] = -ny, nx     # right wing: e3 x nose
    out[2, 2] = 1.0                    # body z down
    return out
