"""The control law of :mod:`gcs.control`, compiled (numba): the same equations, one machine-code call per cycle.

Why a second implementation: the numpy one (``Controller(..., backend="numpy")``)
is the readable reference that maps line by line to the paper, but a control
cycle there is ~150 numpy calls of 0.5-5 µs each, several hundred µs in all,
whatever n is. Here the same arithmetic runs as loops over vehicles and jet
orders in compiled code. The tests check that both agree to rounding on random
states, in every feed-forward mode.

Jets are Taylor coefficients, ``c[k] = f^(k)(t) / k!``, as in :mod:`gcs.taylor`;
products of jets are Cauchy products. Function names and comments follow the
numpy code (equation labels of the paper in parentheses). The kernels return an
integer status instead of raising (compiled code cannot raise our exceptions
cheaply); :class:`gcs.control.Controller` turns it into a ``ControlError``.
"""

from __future__ import annotations

import numpy as np
from numba import njit

# Status codes of :func:`link_feedforward` and :func:`update`.
OK = 0
THRUST_VANISHED = 1      # |u_i| ~ 0: the commanded attitude is undefined
THRUST_PARALLEL_B1 = 2   # b3_i parallel to the yaw reference b1_i
NOT_FINITE = 3           # a command is NaN or infinite

# Feed-forward modes (the ``feedforward`` argument of Controller).
CLOSED_LOOP = 0
REFERENCE = 1
ZERO = 2

# Jet lengths: mu_id to its second derivative along the closed loop; q_id* to its third along the reference.
_CLOSED_LOOP_JET = 3
_LINK_JET = 4


# -- 3-vector and 3x3 helpers -------------------------------------------------------

@njit(cache=True, inline="always")
def _cross_into(a, b, out, sign):
    """out += sign * (a x b)"""
    out[0] += sign * (a[1] * b[2] - a[2] * b[1])
    out[1] += sign * (a[2] * b[0] - a[0] * b[2])
    out[2] += sign * (a[0] * b[1] - a[1] * b[0])


@njit(cache=True, inline="always")
def _dot(a, b):
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


@njit(cache=True, inline="always")
def _matvec_into(m, v, out, transpose):
    """out += M v (or M^T v)"""
    for r in range(3):
        acc = 0.0
        for c in range(3):
            acc += (m[c, r] if transpose else m[r, c]) * v[c]
        out[r] += acc


# -- jets -------------------------------------------------------------------------------

@njit(cache=True)
def _normalize_jet(v):
    """Jet of ``v / |v|`` for a (L, 3) jet: ``|v|^-1`` by the power recurrence of :func:`gcs.taylor.power`."""
    L = v.shape[0]
    s = np.zeros(L)
    for k in range(L):
        for i in range(k + 1):
            s[k] += _dot(v[i], v[k - i])
    p = -0.5
    inv = np.empty(L)
    inv[0] = s[0] ** p
    for k in range(1, L):
        acc = 0.0
        for j in range(1, k + 1):
            acc += ((p + 1.0) * j - k) / k * s[j] * inv[k - j]
        inv[k] = acc / s[0]
    out = np.zeros((L, 3))
    for k in range(L):
        for i in range(k + 1):
            for a in range(3):
                out[k, a] += v[i, a] * inv[k - i]
    return out


# -- the payload level -------------------------------------------------------------------

@njit(cache=True)
def _allocate(L, R, F, M, pinv, bias, n):
    """Jets of the link forces ``mu_i = R [pinv [R^T F; M] + bias]_i`` (muid): the wrench in the
    payload frame, allocated, back to NED; Cauchy products with the jet of the rotation ``R``."""
    mu = np.zeros((L, n, 3))
    wrench = np.zeros(6)
    for k in range(L):
        wrench[:] = 0.0
        for i in range(k + 1):
            _matvec_into(R[i], F[k - i], wrench[:3], True)
        wrench[3:] = M[k]
        mu_body = pinv @ wrench
        if k == 0:
            mu_body += bias  # the allocation's constant part (Controller.degraded)
        for j in range(n):
            for i in range(L - k):  # mu[k + i] += R[i] mu_body[k]
                _matvec_into(R[i], mu_body[3 * j:3 * j + 3], mu[k + i, j], False)
    return mu


@njit(cache=True)
def _desired_link_forces(L, x, v, R, W, pos, att, w_d, m0, g, J0, pinv, bias, kx, kv, kR, kW, n):
    """Jets (length L) of ``F_d`` (Fd), ``M_d`` (Md) and ``mu_id`` (muid) from jets of the payload state."""
    F = np.zeros((L, 3))
    for k in range(L):
        for a in range(3):
            F[k, a] = m0 * (-kx * (x[k, a] - pos[k, a]) - kv * (v[k, a] - (k + 1) * pos[k + 1, a])
                            + (k + 1) * (k + 2) * pos[k + 2, a])
    F[0, 2] -= m0 * g
    rel = np.zeros((L, 3, 3))  # R0^T R0d
    for k in range(L):
        for i in range(k + 1):
            for a in range(3):
                for c in range(3):
                    acc = 0.0
                    for b in range(3):
                        acc += R[i, b, a] * att[k - i, b, c]
                    rel[k, a, c] += acc
    W_d = np.zeros((L, 3))       # R0^T R0d Omega0d
    W_d_dot = np.zeros((L, 3))   # R0^T R0d dOmega0d/dt
    w_d_dot = np.empty(3)
    for k in range(L):
        for i in range(k + 1):
            j = k - i
            _matvec_into(rel[i], w_d[j], W_d[k], False)
            for a in range(3):
                w_d_dot[a] = (j + 1) * w_d[j + 1, a]
            _matvec_into(rel[i], w_d_dot, W_d_dot[k], False)
    JW_d = np.zeros((L, 3))
    for k in range(L):
        _matvec_into(J0, W_d[k], JW_d[k], False)
    M = np.zeros((L, 3))
    for k in range(L):
        e_R = np.empty(3)
        e_R[0] = -0.5 * (rel[k, 2, 1] - rel[k, 1, 2])
        e_R[1] = -0.5 * (rel[k, 0, 2] - rel[k, 2, 0])
        e_R[2] = -0.5 * (rel[k, 1, 0] - rel[k, 0, 1])
        for a in range(3):
            M[k, a] = -kR * e_R[a] - kW * (W[k, a] - W_d[k, a])
        for i in range(k + 1):
            _cross_into(W_d[i], JW_d[k - i], M[k], 1.0)
        _matvec_into(J0, W_d_dot[k], M[k], False)
    return F, M, _allocate(L, R, F, M, pinv, bias, n)


@njit(cache=True)
def _payload_response(L, mu, R, W, attach, J0, J0_inv, m0, n):
    """Jets of ``xdd0 - g e3`` and ``dOmega0/dt`` under link forces ``mu`` (ddotx0s), (dotW0s)."""
    lin = np.zeros((L, 3))
    W_dot = np.zeros((L, 3))
    body = np.zeros(3)
    for k in range(L):
        moment = np.zeros(3)
        for j in range(n):
            body[:] = 0.0
            for i in range(k + 1):
                _matvec_into(R[i], mu[k - i, j], body, True)
            _cross_into(attach[j], body, moment, 1.0)
            for a in range(3):
                lin[k, a] += mu[k, j, a] / m0
        for i in range(k + 1):
            JW = np.zeros(3)
            _matvec_into(J0, W[k - i], JW, False)
            _cross_into(W[i], JW, moment, -1.0)
        _matvec_into(J0_inv, moment, W_dot[k], False)
    return lin, W_dot


@njit(cache=True)
def desired_link_jets(length, x0, v0, R0, W0, q, omega, pos, att, w_d, m0, g, J0, J0_inv, pinv, bias, attach,
                      kx, kv, kR, kW):
    """``F_d, M_d, mu_id`` jets of ``length`` along the closed loop, and the payload-state Taylor coefficients.

    As :meth:`gcs.control.Controller.desired_link_jets`: each pass adds one order to the
    payload state's Taylor coefficients from the accelerations the link forces give.
    """
    n = q.shape[0]
    x = np.zeros((length, 3))
    v = np.zeros((length, 3))
    R = np.zeros((length, 3, 3))
    W = np.zeros((length, 3))
    x[0], v[0], R[0], W[0] = x0, v0, R0, W0
    q_jet = np.zeros((2, n, 3))  # q, dq/dt
    for j in range(n):
        q_jet[0, j] = q[j]
        _cross_into(omega[j], q[j], q_jet[1, j], 1.0)
    L = 1
    while True:
        F, M, mu_d = _desired_link_forces(L, x, v, R, W, pos, att, w_d, m0, g, J0, pinv, bias, kx, kv, kR, kW, n)
        if L == length:
            return F, M, mu_d, x, v, R, W
        # (mui) as jets: mu_i = (q_i . mu_id) q_i, Cauchy products with the two-term jet of q_i.
        along = np.zeros((L, n))
        for j in range(n):
            for k in range(L):
                for h in range(min(k, 1) + 1):
                    along[k, j] += _dot(q_jet[h, j], mu_d[k - h, j])
        mu = np.zeros((L, n, 3))
        for j in range(n):
            for k in range(L):
                for i in range(min(k, 1) + 1):
                    for a in range(3):
                        mu[k, j, a] += along[k - i, j] * q_jet[i, j, a]
        lin, ang = _payload_response(L, mu, R, W, attach, J0, J0_inv, m0, n)
        x[L] = v[L - 1] / L
        v[L] = lin[L - 1] / L
        if L == 1:
            v[L, 2] += g
        for i in range(L):  # R[L] = (R hat(W))[L-1] / L
            Wi = W[L - 1 - i]
            for a in range(3):
                R[L, a, 0] += (R[i, a, 1] * Wi[2] - R[i, a, 2] * Wi[1]) / L
                R[L, a, 1] += (R[i, a, 2] * Wi[0] - R[i, a, 0] * Wi[2]) / L
                R[L, a, 2] += (R[i, a, 0] * Wi[1] - R[i, a, 1] * Wi[0]) / L
        W[L] = ang[L - 1] / L
        L += 1


# -- the vehicle level --------------------------------------------------------------------

@njit(cache=True)
def _attitude_from_thrust(u, b1, attitude):
    """``R_c = [b2 x b3, b2, b3]``, ``b3 = -u/|u|``, ``b2 = b3 x b1 / |b3 x b1|`` (b3i) into ``attitude``; status."""
    norm = np.sqrt(_dot(u, u))
    if norm < 1e-9:  # (NaN goes on, to be reported as not finite, as in the numpy code)
        return THRUST_VANISHED
    b3 = -u / norm
    b2 = np.zeros(3)
    _cross_into(b3, b1, b2, 1.0)
    b2_norm = np.sqrt(_dot(b2, b2))
    if b2_norm < 1e-6:
        return THRUST_PARALLEL_B1
    b2 /= b2_norm
    b1c = np.zeros(3)
    _cross_into(b2, b3, b1c, 1.0)
    attitude[:, 0] = b1c
    attitude[:, 1] = b2
    attitude[:, 2] = b3
    return OK


@njit(cache=True)
def link_feedforward(pos, att, w_d, m0, g, J0, pinv, bias, attach, vehicle_mass, link_length, b1):
    """Feed-forward along the reference (:meth:`gcs.control.Controller.link_feedforward`).

    Returns ``status, q_d, omega_d, omega_d_dot, attitude, body_rate`` (the fields of LinkFeedforward).
    """
    n = attach.shape[0]
    L = _LINK_JET
    force = np.zeros((L, 3))
    moment = np.zeros((L, 3))
    J_w = np.zeros((L + 1, 3))
    for k in range(L + 1):
        _matvec_into(J0, w_d[k], J_w[k], False)
    for k in range(L):
        for a in range(3):
            force[k, a] = m0 * (k + 1) * (k + 2) * pos[k + 2, a]
            moment[k, a] = (k + 1) * J_w[k + 1, a]  # J0 dW/dt
        for i in range(k + 1):
            _cross_into(w_d[i], J_w[k - i], moment[k], 1.0)  # W x J0 W
    force[0, 2] -= m0 * g
    mu = _allocate(L, att, force, moment, pinv, bias, n)
    q_d = np.empty((n, 3))
    omega_d = np.zeros((n, 3))
    omega_d_dot = np.zeros((n, 3))
    attitude = np.empty((n, 3, 3))
    body_rate = np.empty((n, 3))
    x = np.zeros((L, 3))
    u = np.zeros(3)
    u_dot = np.zeros(3)
    b3_dot = np.zeros(3)
    side = np.zeros(3)
    for j in range(n):
        q = _normalize_jet(mu[:, j, :])
        q = -q
        q_d[j] = q[0]
        _cross_into(q[0], q[1], omega_d[j], 1.0)        # q x dq/dt
        _cross_into(q[0], q[2], omega_d_dot[j], 2.0)    # q x d2q/dt2
        # x_j* = x0d + R0d rho_j - l_j q_j*, and u_j* = m_j (xdd_j* - g e3) + mu_j*, to first order.
        for k in range(L):
            x[k] = pos[k] - link_length[j] * q[k]
            _matvec_into(att[k], attach[j], x[k], False)
        for a in range(3):
            u[a] = vehicle_mass[j] * 2.0 * x[2, a] + mu[0, j, a]
            u_dot[a] = vehicle_mass[j] * 6.0 * x[3, a] + mu[1, j, a]
        u[2] -= vehicle_mass[j] * g
        status = _attitude_from_thrust(u, b1[j], attitude[j])
        if status != OK:
            return status, q_d, omega_d, omega_d_dot, attitude, body_rate
        c1, c2, b3 = attitude[j, :, 0], attitude[j, :, 1], attitude[j, :, 2]
        # db3/dt = -(I - b3 b3^T) du/dt / |u|; body rate (-c2.db3, c1.db3, -c1.(db3 x b1)/|b3 x b1|).
        norm = np.sqrt(_dot(u, u))
        along = _dot(b3, u_dot)
        for a in range(3):
            b3_dot[a] = -(u_dot[a] - along * b3[a]) / norm
        side[:] = 0.0
        _cross_into(b3, b1[j], side, 1.0)
        lever = np.sqrt(_dot(side, side))
        side[:] = 0.0
        _cross_into(b3_dot, b1[j], side, 1.0)
        body_rate[j, 0] = -_dot(c2, b3_dot)
        body_rate[j, 1] = _dot(c1, b3_dot)
        body_rate[j, 2] = -_dot(c1, side) / lever
    return OK, q_d, omega_d, omega_d_dot, attitude, body_rate


@njit(cache=True)
def update(mode, x0, v0, R0, W0, q, omega_measured, R_vehicle, pos, att, w_d,
           ff_omega_d, ff_omega_d_dot, ff_attitude, ff_body_rate,
           m0, g, J0, J0_inv, pinv, bias, attach, vehicle_mass, link_length, b1, max_thrust,
           kx, kv, kR, kW, kq, kw):
    """One cycle of the control law (:meth:`gcs.control.Controller.update`); ``kq``, ``kw`` (n,): each
    vehicle's link gains.

    ``ff_*`` are the feed-forward along the reference (used by modes CLOSED_LOOP for the
    body rate and REFERENCE for everything; ignored by ZERO). Returns ``status`` and the
    arrays of Commands in its field order, then the payload-state Taylor coefficients
    ``x, v, R, W`` and the closed-loop link accelerations.
    """
    n = q.shape[0]
    length = _CLOSED_LOOP_JET if mode == CLOSED_LOOP else 1
    F_jet, M_jet, mu_d_jet, xj, vj, Rj, Wj = desired_link_jets(
        length, x0, v0, R0, W0, q, omega_measured, pos, att, w_d, m0, g, J0, J0_inv, pinv, bias, attach,
        kx, kv, kR, kW)

    # Only the part of a measured link rate normal to the link moves it (the plant does the same).
    omega = np.empty((n, 3))
    for j in range(n):
        along = _dot(q[j], omega_measured[j])
        for a in range(3):
            omega[j, a] = omega_measured[j, a] - along * q[j, a]

    mu_d = mu_d_jet[0].copy()
    q_d = np.empty((n, 3))
    omega_d = np.zeros((n, 3))
    omega_d_dot = np.zeros((n, 3))
    for j in range(n):
        q_jet = _normalize_jet(mu_d_jet[:, j, :])
        q_d[j] = -q_jet[0]
        if mode == CLOSED_LOOP:
            _cross_into(q_jet[0], q_jet[1], omega_d[j], 1.0)       # (-q) x (-dq) = q x dq
            _cross_into(q_jet[0], q_jet[2], omega_d_dot[j], 2.0)
        elif mode == REFERENCE:
            omega_d[j] = ff_omega_d[j]
            omega_d_dot[j] = ff_omega_d_dot[j]

    tension_d = np.empty(n)
    mu = np.empty((n, 3))
    for j in range(n):
        tension_d[j] = -_dot(q[j], mu_d[j])
        mu[j] = -tension_d[j] * q[j]  # (mui)

    # (ai): attachment-point accelerations the link forces mu produce.
    R0_jet = np.empty((1, 3, 3))
    R0_jet[0] = R0
    W0_jet = np.empty((1, 3))
    W0_jet[0] = W0
    lin, W_dot = _payload_response(1, mu.reshape((1, n, 3)), R0_jet, W0_jet, attach, J0, J0_inv, m0, n)
    u = np.empty((n, 3))
    link_accel = np.empty((n, 3))
    attitude = np.empty((n, 3, 3))
    body_rate = np.zeros((n, 3))
    thrust_demand = np.empty(n)
    thrust = np.empty(n)
    saturated = np.empty(n, dtype=np.bool_)
    tension_not_positive = np.empty(n, dtype=np.bool_)
    lever = np.zeros(3)
    a_i = np.zeros(3)
    inner = np.zeros(3)
    u_perp = np.zeros(3)
    spatial = np.zeros(3)
    status = OK
    for j in range(n):
        lever[:] = 0.0
        _cross_into(W0, attach[j], lever, 1.0)
        body = np.zeros(3)
        _cross_into(W0, lever, body, 1.0)             # W0 x (W0 x rho)
        _cross_into(W_dot[0], attach[j], body, 1.0)   # dW0 x rho
        a_i[:] = lin[0]
        _matvec_into(R0, body, a_i, False)
        # (uip): parallel component.
        w2 = _dot(omega[j], omega[j])
        qa = _dot(q[j], a_i)
        ml = vehicle_mass[j] * link_length[j]
        # (uiperp): normal component with omega_id and its rate.
        q_dot = np.zeros(3)
        _cross_into(omega[j], q[j], q_dot, 1.0)
        e_q = np.zeros(3)
        _cross_into(q_d[j], q[j], e_q, 1.0)
        q_omega_d = _dot(q[j], omega_d[j])
        q_omega_d_dot = _dot(q[j], omega_d_dot[j])
        for a in range(3):
            e_omega = omega[j, a] - omega_d[j, a] + q_omega_d * q[j, a]   # omega + hat(q)^2 omega_d
            proj_dot = q_omega_d_dot * q[j, a] - omega_d_dot[j, a]        # hat(q)^2 domega_d/dt
            inner[a] = -kq[j] * e_q[a] - kw[j] * e_omega - q_omega_d * q_dot[a] - proj_dot
        along = _dot(q[j], inner)
        for a in range(3):
            link_accel[j, a] = inner[a] - along * q[j, a]  # the closed-loop domega_i/dt (dotwif)
        u_perp[:] = 0.0
        _cross_into(q[j], inner, u_perp, ml)
        for a in range(3):
            u_par = mu[j, a] + (ml * w2 + vehicle_mass[j] * qa) * q[j, a]
            u[j, a] = u_par + u_perp[a] + vehicle_mass[j] * (a_i[a] - qa * q[j, a])
        status = _attitude_from_thrust(u[j], b1[j], attitude[j])
        if status != OK:
            break
        if mode != ZERO:
            # Body rate of R_ic* expressed in the body frame of R_ic (they coincide at convergence).
            spatial[:] = 0.0
            _matvec_into(ff_attitude[j], ff_body_rate[j], spatial, False)
            _matvec_into(attitude[j], spatial, body_rate[j], True)
        thrust_demand[j] = -(u[j, 0] * R_vehicle[j, 0, 2] + u[j, 1] * R_vehicle[j, 1, 2] + u[j, 2] * R_vehicle[j, 2, 2])
        thrust[j] = min(max(thrust_demand[j], 0.0), max_thrust[j])
        saturated[j] = thrust_demand[j] < 0.0 or thrust_demand[j] > max_thrust[j]
        tension_not_positive[j] = tension_d[j] <= 0.0
        if not (np.all(np.isfinite(attitude[j])) and np.all(np.isfinite(body_rate[j])) and np.isfinite(thrust[j])):
            status = NOT_FINITE
            break
    return (status, attitude, body_rate, thrust, thrust_demand, saturated, u, F_jet[0].copy(), M_jet[0].copy(),
            mu_d, q_d, omega_d, tension_d, tension_not_positive, xj, vj, Rj, Wj, link_accel)
