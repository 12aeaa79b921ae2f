"""The plant's model and integrator (:mod:`sitl_plant.dynamics`, :mod:`sitl_plant.integrator`), compiled (numba).

Why: the numpy step is ~40 array calls per stage, about 0.55 ms per 1 ms physics
step at n = 3. In real time that held the plant's interpreter (and the thread
that timestamps arriving setpoints) for more than half of every millisecond.
Here the same equations run as compiled loops over vehicles. The numpy modules
stay the readable reference; the tests check that both agree to rounding.

The state travels as separate arrays ``x0, v0, R0, W0, q, omega, R, Om`` (the
fields of SystemState); a slope is the flat vector documented in
:mod:`sitl_plant.integrator`.
"""

from __future__ import annotations

import numpy as np
from numba import njit


@njit(cache=True, inline="always")
def _cross(a, b, out):
    out[0] = a[1] * b[2] - a[2] * b[1]
    out[1] = a[2] * b[0] - a[0] * b[2]
    out[2] = a[0] * b[1] - a[1] * b[0]


@njit(cache=True, inline="always")
def _dot(a, b):
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


@njit(cache=True)
def _solve_spd(a, b):
    """Solve ``a x = b`` for a symmetric positive-definite ``a`` (Cholesky); small dense systems."""
    n = a.shape[0]
    c = np.zeros((n, n))
    for j in range(n):
        d = a[j, j]
        for k in range(j):
            d -= c[j, k] * c[j, k]
        c[j, j] = np.sqrt(d)
        for i in range(j + 1, n):
            s = a[i, j]
            for k in range(j):
                s -= c[i, k] * c[j, k]
            c[i, j] = s / c[j, j]
    y = np.empty(n)
    for i in range(n):
        s = b[i]
        for k in range(i):
            s -= c[i, k] * y[k]
        y[i] = s / c[i, i]
    x = np.empty(n)
    for i in range(n - 1, -1, -1):
        s = y[i]
        for k in range(i + 1, n):
            s -= c[k, i] * x[k]
        x[i] = s / c[i, i]
    return x


@njit(cache=True)
def accelerations(x0, v0, R0, W0, q, omega_in, R, Om, thrust, moment, m0, g, J0, attach, m, l, Jv, Jv_inv):
    """:func:`sitl_plant.dynamics.accelerations`: returns ``payload_accel, payload_angular_accel,
    link_angular_accel, vehicle_angular_accel, tension``."""
    n = q.shape[0]
    omega = np.empty((n, 3))
    u = np.empty((n, 3))
    qu = np.empty(n)
    w2 = np.empty(n)
    A = np.empty((n, 3, 3))        # R0 hat(rho_i)
    centripetal = np.empty((n, 3))  # R0 hat(W0)^2 rho_i
    r = np.empty((n, 3))
    lhs = np.zeros((6, 6))
    rhs = np.zeros(6)
    t1 = np.empty(3)
    t2 = np.empty(3)
    for a in range(3):
        lhs[a, a] = m0
        for b in range(3):
            lhs[3 + a, 3 + b] = J0[a, b]
    for i in range(n):
        along = _dot(q[i], omega_in[i])
        for a in range(3):
            omega[i, a] = omega_in[i, a] - along * q[i, a]
            u[i, a] = -thrust[i] * R[i, a, 2]
        qu[i] = _dot(q[i], u[i])
        w2[i] = _dot(omega[i], omega[i])
        rho = attach[i]
        for a in range(3):  # A = R0 hat(rho): columns R0 (e_c x rho)... written out
            A[i, a, 0] = R0[a, 1] * rho[2] - R0[a, 2] * rho[1]
            A[i, a, 1] = R0[a, 2] * rho[0] - R0[a, 0] * rho[2]
            A[i, a, 2] = R0[a, 0] * rho[1] - R0[a, 1] * rho[0]
        _cross(W0, rho, t1)
        _cross(W0, t1, t2)
        for a in range(3):
            centripetal[i, a] = R0[a, 0] * t2[0] + R0[a, 1] * t2[1] + R0[a, 2] * t2[2]
        qc = _dot(q[i], centripetal[i])
        for a in range(3):
            r[i, a] = qu[i] * q[i, a] - m[i] * l[i] * w2[i] * q[i, a] - m[i] * qc * q[i, a]
        # q^T A (row 3-vector) carries every Q_i = q q^T term: Q A = q (q^T A).
        qA = np.zeros(3)
        for b in range(3):
            for a in range(3):
                qA[b] += q[i, a] * A[i, a, b]
        for a in range(3):
            rhs[a] += r[i, a]
            for b in range(3):
                lhs[a, b] += m[i] * q[i, a] * q[i, b]
                lhs[a, 3 + b] -= m[i] * q[i, a] * qA[b]
                lhs[3 + b, a] -= m[i] * q[i, a] * qA[b]
                lhs[3 + a, 3 + b] += m[i] * qA[a] * qA[b]
            for c in range(3):
                rhs[3 + a] -= A[i, c, a] * r[i, c]
    JW = np.empty(3)
    for a in range(3):
        JW[a] = J0[a, 0] * W0[0] + J0[a, 1] * W0[1] + J0[a, 2] * W0[2]
    _cross(W0, JW, t1)
    for a in range(3):
        rhs[3 + a] -= t1[a]
    sol = _solve_spd(lhs, rhs)
    payload_accel = sol[:3].copy()
    payload_angular_accel = sol[3:].copy()
    link_angular_accel = np.empty((n, 3))
    vehicle_angular_accel = np.empty((n, 3))
    tension = np.empty(n)
    acc = np.empty(3)
    for i in range(n):
        for a in range(3):
            acc[a] = (payload_accel[a] + centripetal[i, a] - A[i, a, 0] * payload_angular_accel[0]
                      - A[i, a, 1] * payload_angular_accel[1] - A[i, a, 2] * payload_angular_accel[2])
            t2[a] = acc[a] - u[i, a] / m[i]
        _cross(q[i], t2, t1)
        for a in range(3):
            link_angular_accel[i, a] = t1[a] / l[i]
        tension[i] = m[i] * _dot(q[i], acc) + m[i] * l[i] * w2[i] - qu[i]
        for a in range(3):
            JW[a] = Jv[i, a, 0] * Om[i, 0] + Jv[i, a, 1] * Om[i, 1] + Jv[i, a, 2] * Om[i, 2]
        _cross(Om[i], JW, t1)
        for a in range(3):
            t2[a] = moment[i, a] - t1[a]
        for a in range(3):
            vehicle_angular_accel[i, a] = Jv_inv[i, a, 0] * t2[0] + Jv_inv[i, a, 1] * t2[1] + Jv_inv[i, a, 2] * t2[2]
    payload_accel[2] += g
    return payload_accel, payload_angular_accel, link_angular_accel, vehicle_angular_accel, tension


@njit(cache=True)
def _exp(phi, out):
    """Rodrigues' formula ``exp(hat(phi))`` into ``out`` (3, 3), as :func:`protocol.geometry.so3_exp`."""
    t = np.sqrt(_dot(phi, phi))
    if t == 0.0:
        a = 1.0
        b = 0.5
    else:
        a = np.sin(t) / t
        half = np.sin(0.5 * t) / (0.5 * t)
        b = 0.5 * half * half
    c = np.cos(t)
    out[0, 0] = c + b * phi[0] * phi[0]
    out[0, 1] = -a * phi[2] + b * phi[0] * phi[1]
    out[0, 2] = a * phi[1] + b * phi[0] * phi[2]
    out[1, 0] = a * phi[2] + b * phi[1] * phi[0]
    out[1, 1] = c + b * phi[1] * phi[1]
    out[1, 2] = -a * phi[0] + b * phi[1] * phi[2]
    out[2, 0] = -a * phi[1] + b * phi[2] * phi[0]
    out[2, 1] = a * phi[0] + b * phi[2] * phi[1]
    out[2, 2] = c + b * phi[2] * phi[2]


@njit(cache=True)
def _rotation_offsets(n):
    """Offsets in a flat slope of the 2n+1 rotation-vector rows (payload, links, vehicles) and their signs:
    body-trivialized rotations (payload, vehicles) enter dexp^-1 with a minus sign."""
    offsets = np.empty(2 * n + 1, dtype=np.int64)
    signs = np.empty(2 * n + 1)
    offsets[0] = 6
    signs[0] = -1.0
    for i in range(n):
        offsets[1 + i] = 12 + 3 * i
        signs[1 + i] = 1.0
        offsets[1 + n + i] = 12 + 6 * n + 3 * i
        signs[1 + n + i] = -1.0
    return offsets, signs


@njit(cache=True)
def _slope(x0, v0, R0, W0, q, omega, R, Om, thrust, moment, offset, has_offset, m0, g, J0, attach, m, l, Jv, Jv_inv):
    n = q.shape[0]
    pa, pw, la, va, _ = accelerations(x0, v0, R0, W0, q, omega, R, Om, thrust, moment, m0, g, J0, attach, m, l,
                                      Jv, Jv_inv)
    out = np.empty(12 + 12 * n)
    out[0:3] = v0
    out[3:6] = pa
    out[9:12] = pw
    for i in range(n):
        out[12 + 3 * n + 3 * i:12 + 3 * n + 3 * i + 3] = la[i]
        out[12 + 9 * n + 3 * i:12 + 9 * n + 3 * i + 3] = va[i]
    offsets, signs = _rotation_offsets(n)
    c = np.empty(3)
    cc = np.empty(3)
    theta = np.empty(3)
    for k in range(2 * n + 1):
        if k == 0:
            rate = W0
        elif k <= n:
            rate = omega[k - 1]
        else:
            rate = Om[k - 1 - n]
        o = offsets[k]
        if has_offset:  # dexp^-1 truncated after B2 (protocol.geometry.so3_dexp_inv)
            for a in range(3):
                theta[a] = signs[k] * offset[o + a]
            _cross(theta, rate, c)
            _cross(theta, c, cc)
            for a in range(3):
                out[o + a] = rate[a] - 0.5 * c[a] + cc[a] / 12.0
        else:
            out[o:o + 3] = rate
    return out


@njit(cache=True)
def _advance(x0, v0, R0, W0, q, omega, R, Om, slope, h):
    n = q.shape[0]
    offsets, _ = _rotation_offsets(n)
    rot = np.empty((3, 3))
    phi = np.empty(3)
    for a in range(3):
        phi[a] = h * slope[6 + a]
    _exp(phi, rot)
    nR0 = R0 @ rot
    nq = np.empty((n, 3))
    nomega = np.empty((n, 3))
    nR = np.empty((n, 3, 3))
    nOm = np.empty((n, 3))
    for i in range(n):
        o = offsets[1 + i]
        for a in range(3):
            phi[a] = h * slope[o + a]
        _exp(phi, rot)
        for a in range(3):
            nq[i, a] = rot[a, 0] * q[i, 0] + rot[a, 1] * q[i, 1] + rot[a, 2] * q[i, 2]
            nomega[i, a] = omega[i, a] + h * slope[12 + 3 * n + 3 * i + a]
        along = _dot(nq[i], nomega[i])
        for a in range(3):
            nomega[i, a] -= along * nq[i, a]
        o = offsets[1 + n + i]
        for a in range(3):
            phi[a] = h * slope[o + a]
        _exp(phi, rot)
        nR[i] = R[i] @ rot
        for a in range(3):
            nOm[i, a] = Om[i, a] + h * slope[12 + 9 * n + 3 * i + a]
    nx0 = np.empty(3)
    nv0 = np.empty(3)
    nW0 = np.empty(3)
    for a in range(3):
        nx0[a] = x0[a] + h * slope[a]
        nv0[a] = v0[a] + h * slope[3 + a]
        nW0[a] = W0[a] + h * slope[9 + a]
    return nx0, nv0, nR0, nW0, nq, nomega, nR, nOm


@njit(cache=True)
def step(x0, v0, R0, W0, q, omega, R, Om, thrust, moment, dt, m0, g, J0, attach, m, l, Jv, Jv_inv):
    """One RKMK4 step (:func:`sitl_plant.integrator.step`); returns the new state's arrays."""
    none = np.empty(0)
    k1 = _slope(x0, v0, R0, W0, q, omega, R, Om, thrust, moment, none, False, m0, g, J0, attach, m, l, Jv, Jv_inv)
    s = _advance(x0, v0, R0, W0, q, omega, R, Om, k1, 0.5 * dt)
    k2 = _slope(s[0], s[1], s[2], s[3], s[4], s[5], s[6], s[7], thrust, moment, 0.5 * dt * k1, True,
                m0, g, J0, attach, m, l, Jv, Jv_inv)
    s = _advance(x0, v0, R0, W0, q, omega, R, Om, k2, 0.5 * dt)
    k3 = _slope(s[0], s[1], s[2], s[3], s[4], s[5], s[6], s[7], thrust, moment, 0.5 * dt * k2, True,
                m0, g, J0, attach, m, l, Jv, Jv_inv)
    s = _advance(x0, v0, R0, W0, q, omega, R, Om, k3, dt)
    k4 = _slope(s[0], s[1], s[2], s[3], s[4], s[5], s[6], s[7], thrust, moment, dt * k3, True,
                m0, g, J0, attach, m, l, Jv, Jv_inv)
    combined = (k1 + 2.0 * (k2 + k3) + k4) / 6.0
    end = _advance(x0, v0, R0, W0, q, omega, R, Om, combined, dt)
    finite = (np.all(np.isfinite(end[0])) and np.all(np.isfinite(end[1])) and np.all(np.isfinite(end[2]))
              and np.all(np.isfinite(end[3])) and np.all(np.isfinite(end[4])) and np.all(np.isfinite(end[5]))
              and np.all(np.isfinite(end[6])) and np.all(np.isfinite(end[7])))
    return end, finite


@njit(cache=True)
def vehicle_kinematics(x0, v0, R0, W0, q, omega, attach, l):
    """Each vehicle's position ``x0 + R0 rho_i - l_i q_i`` and velocity
    ``v0 + R0 (W0 x rho_i) - l_i (omega_i x q_i)``, (n, 3) each, NED (as :mod:`protocol.state`)."""
    n = q.shape[0]
    pos = np.empty((n, 3))
    vel = np.empty((n, 3))
    w_rho = np.empty(3)
    w_q = np.empty(3)
    for i in range(n):
        _cross(W0, attach[i], w_rho)
        _cross(omega[i], q[i], w_q)
        for a in range(3):
            r = R0[a, 0] * attach[i, 0] + R0[a, 1] * attach[i, 1] + R0[a, 2] * attach[i, 2]
            rv = R0[a, 0] * w_rho[0] + R0[a, 1] * w_rho[1] + R0[a, 2] * w_rho[2]
            pos[i, a] = x0[a] + r - l[i] * q[i, a]
            vel[i, a] = v0[a] + rv - l[i] * w_q[a]
    return pos, vel


@njit(cache=True)
def vehicle_accelerations(R0, W0, q, omega, payload_accel, payload_angular_accel, link_angular_accel, attach, l):
    """Each vehicle's acceleration (n, 3), m/s^2 NED, the second derivative of ``x0 + R0 rho_i - l_i q_i``:
    ``a0 + R0 (dW0 x rho_i + W0 x (W0 x rho_i)) - l_i (domega_i x q_i + omega_i x (omega_i x q_i))``."""
    n = q.shape[0]
    out = np.empty((n, 3))
    t1 = np.empty(3)
    t2 = np.empty(3)
    body = np.empty(3)
    wq = np.empty(3)
    wwq = np.empty(3)
    dwq = np.empty(3)
    for i in range(n):
        _cross(payload_angular_accel, attach[i], t1)
        _cross(W0, attach[i], t2)
        _cross(W0, t2, body)
        _cross(omega[i], q[i], wq)
        _cross(omega[i], wq, wwq)
        _cross(link_angular_accel[i], q[i], dwq)
        for a in range(3):
            rotated = 0.0
            for b in range(3):
                rotated += R0[a, b] * (t1[b] + body[b])
            out[i, a] = payload_accel[a] + rotated - l[i] * (dwq[a] + wwq[a])
    return out
