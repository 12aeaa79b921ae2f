"""PX4's multicopter position controller, compiled: trajectory setpoint -> attitude and thrust setpoint.

Followed from PX4-Autopilot main 02e73e3b6f, ``src/modules/mc_pos_control/``; it runs on every
vehicle_local_position (EKF2_PREDICT_US, 10 ms) in the modes that control position (Hold, Land,
Return here). The estimate is the plant's truth (no EKF2 lag, bias or noise).

* ``PositionControl::_positionControl``: P on position (MPC_XY_P, MPC_Z_P) added to the velocity
  feed-forward (an axis whose setpoint is NaN has no influence), horizontal velocity limited with
  priority to the position term (``ControlMath::constrainXY``), vertical between -up and down.
* ``PositionControl::_velocityControl``: PID on velocity (MPC_XY_VEL_*_ACC, MPC_Z_VEL_*_ACC; D on
  the velocity derivative through MPC_VELD_LP), vertical integral limited to +-g, vertical
  anti-windup at the thrust limits, vertical priority with MPC_THR_XY_MARG, horizontal tracking
  anti-windup (gain 2 / MPC_XY_VEL_P_ACC).
* ``PositionControl::_accelerationControl``: MPC_ACC_DECOUPLE (1): the body z axis from the
  horizontal acceleration and -g, tilt limited to MPC_TILTMAX_AIR (``ControlMath::limitTilt``),
  collective thrust from the vertical acceleration and the hover thrust, at least MPC_THR_MIN.
* ``ControlMath::thrustToAttitude`` / ``bodyzToAttitude``: the attitude setpoint at the held yaw.
* ``PositionControl::updateHoverThrust``: a new hover thrust is absorbed by the vertical integral
  so that the thrust does not jump.
* The hover thrust is the vehicle's own estimate (``mc_hover_thrust_estimator``):
  ``ZeroOrderHoverThrustEkf`` as it is (predict, ``fuseAccZ`` with its innovation gate HTE_ACC_GATE,
  the large-offset recovery, the learned acceleration noise, the HTE_VZ_THR / HTE_VXY_THR noise
  scaling, the MPC_THR_HOVER +- HTE_THR_RANGE bounds), run on every vehicle_local_position while
  armed and not landed, in every mode, reset to MPC_THR_HOVER when disarmed; the position
  controller takes it once valid (variance below 0.001, its test ratio passing once). Hanging
  under a link it learns the vehicle's share of the payload, as the real estimator does.
  Differences: the vertical acceleration is the plant's, differentiated (not EKF2's), the thrust is
  the setpoint (no unallocated part), and "in air" does not wait for 1 m of height.
"""

from __future__ import annotations

import numpy as np
from numba import njit

GRAVITY = 9.80665
POSITION_PERIOD_S = 0.01  # vehicle_local_position at EKF2_PREDICT_US (10 000 us)
HTE_ACC_VAR_INIT = 5.0  # ZeroOrderHoverThrustEkf::resetAccelNoise
HTE_NOISE_LEARNING_TC_S, HTE_LPF_TC_S = 2.0, 1.0  # zero_order_hover_thrust_ekf.hpp

PARAM_NAMES = (
    "MPC_XY_P", "MPC_Z_P", "MPC_XY_VEL_P_ACC", "MPC_XY_VEL_I_ACC", "MPC_XY_VEL_D_ACC",
    "MPC_Z_VEL_D_ACC", "MPC_TILTMAX_AIR", "MPC_THR_XY_MARG", "MPC_VELD_LP",
    "HTE_HT_NOISE", "HTE_ACC_GATE", "HTE_HT_ERR_INIT", "HTE_VXY_THR", "HTE_VZ_THR", "HTE_THR_RANGE",
)


@njit(cache=True)
def estimate(p, m, position, velocity, dt):
    """Publish the local position estimate (the truth: NED m, m/s) into ``m`` and differentiate the
    velocity through MPC_VELD_LP (``MulticopterPositionControl``: ``_vel_deriv_*_lp_filter``; MPC_VEL_LP
    0 leaves the velocity itself unfiltered)."""
    for a in range(3):
        m.position[a] = position[a]
        m.velocity[a] = velocity[a]
    alpha = 1.0
    if p.MPC_VELD_LP > 0.0:
        alpha = dt / (1.0 / (2.0 * np.pi * p.MPC_VELD_LP) + dt)
    for a in range(3):
        if m.vel_dot_started:
            m.vel_dot[a] += alpha * ((m.velocity[a] - m.vel_prev[a]) / dt - m.vel_dot[a])
        m.vel_prev[a] = m.velocity[a]
    m.vel_dot_started = 1


@njit(cache=True)
def hover_thrust_reset(p, m):
    """``MulticopterHoverThrustEstimator::reset`` (while disarmed)."""
    m.hover_thrust = min(max(p.MPC_THR_HOVER, 0.1), 0.9)
    m.hte_var = p.HTE_HT_ERR_INIT ** 2
    m.hte_acc_var = HTE_ACC_VAR_INIT
    m.hte_valid = 0


@njit(cache=True)
def hover_thrust_update(p, m, q, dt):
    """``MulticopterHoverThrustEstimator::Run`` and ``ZeroOrderHoverThrustEkf::predict`` / ``fuseAccZ``:
    the hover thrust from the vertical thrust flown and the vertical acceleration (up)."""
    if not (0.001 < dt < 1.0):
        return
    process_var = p.HTE_HT_NOISE ** 2
    m.hte_var += process_var * dt * dt
    cos_tilt = 1.0 - 2.0 * (q[1] * q[1] + q[2] * q[2])  # body z . world z
    thrust = m.thrust * cos_tilt
    acc_z = -m.vel_dot[2]
    # noise scaled up in fast vertical or horizontal motion
    scale_z = max(abs(m.velocity[2]) - p.HTE_VZ_THR + 1.0, 1.0)
    scale_xy = max(np.sqrt(m.velocity[0] ** 2 + m.velocity[1] ** 2) - p.HTE_VXY_THR + 1.0, 1.0)
    acc_var_scale = max(scale_xy, scale_z) ** 2
    hover = m.hover_thrust
    H = -GRAVITY * thrust / (hover * hover)
    R = m.hte_acc_var * acc_var_scale
    innov_var = max(H * m.hte_var * H + R, R)
    innov = acc_z - (GRAVITY * thrust / hover - GRAVITY)
    K = m.hte_var * H / innov_var
    ratio = innov * innov / (p.HTE_ACC_GATE ** 2 * innov_var)
    residual = innov
    if ratio < 1.0:
        low = min(max(p.MPC_THR_HOVER - p.HTE_THR_RANGE, 0.0), 0.8)
        high = min(max(p.MPC_THR_HOVER + p.HTE_THR_RANGE, 0.2), 0.9)
        m.hover_thrust = min(max(hover + K * innov, low), high)
        m.hte_var = min(max((1.0 - K * H) * m.hte_var, 1e-10), 1.0)
        residual = acc_z - (GRAVITY * thrust / m.hover_thrust - GRAVITY)
    elif abs(m.hte_ratio_lpf) > 0.2:  # isLargeOffsetDetected: bumpStateVariance
        m.hte_var += 1e3 * process_var * dt * dt
    alpha = dt / (HTE_LPF_TC_S + dt)
    m.hte_residual_lpf = (1.0 - alpha) * m.hte_residual_lpf + alpha * residual
    signed_ratio = min(max(ratio if innov >= 0.0 else -ratio, -1.0), 1.0)
    m.hte_ratio_lpf = (1.0 - alpha) * m.hte_ratio_lpf + alpha * signed_ratio
    alpha = dt / (HTE_NOISE_LEARNING_TC_S + dt)
    unbiased = residual - m.hte_residual_lpf
    m.hte_acc_var = min(max((1.0 - alpha) * m.hte_acc_var + alpha * (unbiased * unbiased + H * m.hte_var * H), 1.0),
                        400.0)
    valid = m.hte_var < 0.001
    if not m.hte_valid:
        valid = valid and ratio < 1.0
    m.hte_valid = 1 if valid else 0


@njit(cache=True)
def reset(p, m):
    """Entering a position-controlled mode: integrals cleared, the hover thrust in use is the valid estimate."""
    for a in range(3):
        m.vel_int[a] = 0.0
    m.hover_in_use = m.hover_thrust if m.hte_valid else p.MPC_THR_HOVER


@njit(cache=True)
def _constrain_xy(v0x, v0y, v1x, v1y, limit):
    """``ControlMath::constrainXY``: v0 + v1 limited to ``limit``, v0 (the position term) first."""
    sx, sy = v0x + v1x, v0y + v1y
    if np.sqrt(sx * sx + sy * sy) <= limit:
        return sx, sy
    n0 = np.sqrt(v0x * v0x + v0y * v0y)
    if n0 >= limit:
        return v0x / n0 * limit, v0y / n0 * limit
    dx, dy = v1x - v0x, v1y - v0y
    if np.sqrt(dx * dx + dy * dy) < 0.001:
        return v0x / n0 * limit, v0y / n0 * limit
    n1 = np.sqrt(v1x * v1x + v1y * v1y)
    if n0 < 0.001:
        return v1x / n1 * limit, v1y / n1 * limit
    # |v0 + s u1| = limit, s >= 0: s = -m + sqrt(m^2 - c)
    ux, uy = v1x / n1, v1y / n1
    m = ux * v0x + uy * v0y
    c = n0 * n0 - limit * limit
    s = -m + np.sqrt(m * m - c)
    return v0x + s * ux, v0y + s * uy


@njit(cache=True)
def position_control(p, m, dt):
    """``PositionControl::update`` on ``m.pos_sp`` / ``m.vel_sp`` (NED, NaN = not set) with the limits
    ``m.vel_limits`` (horizontal, up, down; m/s): writes ``m.q_d``, ``m.thrust_sp``."""
    # updateHoverThrust (a valid estimate only): keep the thrust continuous when the hover estimate moves
    if m.hte_valid and m.hover_thrust != m.hover_in_use:
        m.vel_int[2] += (m.acc_sp[2] - GRAVITY) * m.hover_in_use / m.hover_thrust + GRAVITY - m.acc_sp[2]
        m.hover_in_use = m.hover_thrust
    hover = m.hover_in_use
    gain_pos = (p.MPC_XY_P, p.MPC_XY_P, p.MPC_Z_P)
    gain_p = (p.MPC_XY_VEL_P_ACC, p.MPC_XY_VEL_P_ACC, p.MPC_Z_VEL_P_ACC)
    gain_i = (p.MPC_XY_VEL_I_ACC, p.MPC_XY_VEL_I_ACC, p.MPC_Z_VEL_I_ACC)
    gain_d = (p.MPC_XY_VEL_D_ACC, p.MPC_XY_VEL_D_ACC, p.MPC_Z_VEL_D_ACC)
    # _positionControl (an axis with neither a position nor a velocity setpoint, which _inputValid
    # refuses, is held at zero velocity instead)
    vel_sp = np.empty(3)
    vel_pos = np.empty(3)
    for a in range(3):
        vel_pos[a] = (m.pos_sp[a] - m.position[a]) * gain_pos[a]
        vel_sp[a] = m.vel_sp[a]
        if not np.isfinite(m.pos_sp[a]) and not np.isfinite(vel_sp[a]):
            vel_sp[a] = 0.0
        if np.isfinite(vel_pos[a]):
            vel_sp[a] = vel_pos[a] if not np.isfinite(vel_sp[a]) else vel_sp[a] + vel_pos[a]
        else:
            vel_pos[a] = 0.0
    ffx = vel_sp[0] - vel_pos[0] if np.isfinite(vel_sp[0]) else 0.0
    ffy = vel_sp[1] - vel_pos[1] if np.isfinite(vel_sp[1]) else 0.0
    vel_sp[0], vel_sp[1] = _constrain_xy(vel_pos[0], vel_pos[1], ffx, ffy, m.vel_limits[0])
    vel_sp[2] = min(max(vel_sp[2], -m.vel_limits[1]), m.vel_limits[2])
    # _velocityControl
    m.vel_int[2] = min(max(m.vel_int[2], -GRAVITY), GRAVITY)
    vel_err = np.empty(3)
    acc = np.empty(3)
    for a in range(3):
        vel_err[a] = vel_sp[a] - m.velocity[a]
        acc[a] = vel_err[a] * gain_p[a] + m.vel_int[a] - m.vel_dot[a] * gain_d[a]
        m.acc_sp[a] = acc[a]
    # _accelerationControl (decoupled: the tilt from the horizontal acceleration and -g)
    bz = np.array([-acc[0], -acc[1], GRAVITY])
    bz /= np.sqrt(bz[0] ** 2 + bz[1] ** 2 + bz[2] ** 2)
    _limit_tilt(bz, p.MPC_TILTMAX_AIR * np.pi / 180.0)
    thr_min = max(p.MPC_THR_MIN, 10e-4)
    thrust_ned_z = acc[2] * (hover / GRAVITY) - hover
    collective = min(thrust_ned_z / bz[2], -thr_min)
    thr = bz * collective
    # vertical anti-windup
    if (thr[2] >= -thr_min and vel_err[2] >= 0.0) or (thr[2] <= -p.MPC_THR_MAX and vel_err[2] <= 0.0):
        vel_err[2] = 0.0
    # vertical priority, horizontal margin
    xy = np.sqrt(thr[0] ** 2 + thr[1] ** 2)
    allocated_xy = min(xy, p.MPC_THR_XY_MARG)
    thr[2] = max(thr[2], -np.sqrt(max(p.MPC_THR_MAX ** 2 - allocated_xy ** 2, 0.0)))
    max_xy_sq = p.MPC_THR_MAX ** 2 - thr[2] ** 2
    max_xy = np.sqrt(max_xy_sq) if max_xy_sq > 0.0 else 0.0
    if xy > max_xy:
        thr[0] *= max_xy / xy
        thr[1] *= max_xy / xy
    # horizontal tracking anti-windup
    produced_x, produced_y = thr[0] * GRAVITY / hover, thr[1] * GRAVITY / hover
    if acc[0] ** 2 + acc[1] ** 2 > produced_x ** 2 + produced_y ** 2:
        arw = 2.0 / gain_p[0]
        vel_err[0] -= arw * (acc[0] - produced_x)
        vel_err[1] -= arw * (acc[1] - produced_y)
    for a in range(3):
        if np.isfinite(vel_err[a]):
            m.vel_int[a] += vel_err[a] * gain_i[a] * dt
    _thrust_to_attitude(thr, m.heading, m)


@njit(cache=True)
def _limit_tilt(body_z, max_angle):
    """``ControlMath::limitTilt`` against world up (0, 0, 1) of the thrust-direction frame."""
    dot = min(max(body_z[2], -1.0), 1.0)
    angle = min(np.arccos(dot), max_angle)
    rx, ry = body_z[0], body_z[1]
    n = np.sqrt(rx * rx + ry * ry)
    if n * n < 1.1920929e-07:
        rx, ry, n = 1.0, 0.0, 1.0
    body_z[0] = np.sin(angle) * rx / n
    body_z[1] = np.sin(angle) * ry / n
    body_z[2] = np.cos(angle)


@njit(cache=True)
def _thrust_to_attitude(thr, yaw, m):
    """``ControlMath::thrustToAttitude``: body z along -thrust, body x toward ``yaw``; q_d [w, x, y, z]."""
    bz = -thr / np.sqrt(thr[0] ** 2 + thr[1] ** 2 + thr[2] ** 2)
    yc = np.array([-np.sin(yaw), np.cos(yaw), 0.0])
    bx = np.array([yc[1] * bz[2] - yc[2] * bz[1], yc[2] * bz[0] - yc[0] * bz[2], yc[0] * bz[1] - yc[1] * bz[0]])
    if bz[2] < 0.0:
        bx = -bx
    bx /= np.sqrt(bx[0] ** 2 + bx[1] ** 2 + bx[2] ** 2)
    by = np.array([bz[1] * bx[2] - bz[2] * bx[1], bz[2] * bx[0] - bz[0] * bx[2], bz[0] * bx[1] - bz[1] * bx[0]])
    R = np.empty((3, 3))
    for i in range(3):
        R[i, 0], R[i, 1], R[i, 2] = bx[i], by[i], bz[i]
    _quaternion(R, m.q_d)
    m.thrust_sp = np.sqrt(thr[0] ** 2 + thr[1] ** 2 + thr[2] ** 2)
    m.yaw_sp_move_rate = 0.0  # PositionControl: yawspeed 0 when not set


@njit(cache=True)
def _quaternion(R, q):
    """``Quaternion(Dcm)``, matrix's branch order."""
    t = R[0, 0] + R[1, 1] + R[2, 2]
    if t > 0.0:
        t = np.sqrt(1.0 + t)
        q[0] = 0.5 * t
        t = 0.5 / t
        q[1] = (R[2, 1] - R[1, 2]) * t
        q[2] = (R[0, 2] - R[2, 0]) * t
        q[3] = (R[1, 0] - R[0, 1]) * t
    elif R[0, 0] > R[1, 1] and R[0, 0] > R[2, 2]:
        t = np.sqrt(1.0 + R[0, 0] - R[1, 1] - R[2, 2])
        q[1] = 0.5 * t
        t = 0.5 / t
        q[0] = (R[2, 1] - R[1, 2]) * t
        q[2] = (R[1, 0] + R[0, 1]) * t
        q[3] = (R[0, 2] + R[2, 0]) * t
    elif R[1, 1] > R[2, 2]:
        t = np.sqrt(1.0 - R[0, 0] + R[1, 1] - R[2, 2])
        q[2] = 0.5 * t
        t = 0.5 / t
        q[0] = (R[0, 2] - R[2, 0]) * t
        q[1] = (R[1, 0] + R[0, 1]) * t
        q[3] = (R[2, 1] + R[1, 2]) * t
    else:
        t = np.sqrt(1.0 - R[0, 0] - R[1, 1] + R[2, 2])
        q[3] = 0.5 * t
        t = 0.5 / t
        q[0] = (R[1, 0] - R[0, 1]) * t
        q[1] = (R[0, 2] + R[2, 0]) * t
        q[2] = (R[2, 1] + R[1, 2]) * t
