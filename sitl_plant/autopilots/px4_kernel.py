"""PX4's multicopter attitude, rate and allocation pipeline, compiled: one call per physics step.

Followed from PX4-Autopilot main 02e73e3b6f (the source of ``../shared/px4``); each
function names the one it follows. Per vehicle, every physics step is a gyro sample
(``VehicleAngularVelocity``: published at the sample rate up to IMU_GYRO_RATEMAX):

1. the gyro through a 2nd-order low-pass at IMU_GYRO_CUTOFF (``LowPassFilter2p``), its
   derivative through a 1st-order one at IMU_DGYRO_CUTOFF (``AlphaFilter``);
2. ``MulticopterRateControl`` / ``RateControl::update``: PID (D on the measurement), the
   integrator limited and frozen on the ground, the yaw torque through MC_YAW_TQ_CUTOFF;
3. ``ControlAllocationSequentialDesaturation`` (MC_AIRMODE 0) with the normalised
   pseudo-inverse of the rotors' effectiveness (``ControlAllocationPseudoInverse``), the
   unallocated torque fed back as the rate integrators' saturation flags;
4. ``FunctionMotors`` (THR_MDL_FAC) and the PWM mapping to actuator values;
5. at IMU_INTEG_RATE (the attitude estimate's rate), ``AttitudeControl::update``: the
   quaternion P law with the reduced (tilt) attitude and MC_YAW_WEIGHT, the yaw-rate
   feed-forward, the rate limits; its output is the rate setpoint from the next sample on.
   A rate setpoint that SET_ATTITUDE_TARGET publishes (``type_mask`` 0) is flown until then:
   measured on the real firmware, a 1 rad/s roll rate sent at 50 Hz with a level attitude
   holds the SIH quad 2.8 degrees off level (``bench.px4_offboard_quirks``).

In the modes that control position (Hold, Land, Return: ``MODE_POSITION``), every
vehicle_local_position (10 ms) runs :mod:`.px4_position_kernel` (``mc_pos_control``) on the
trajectory setpoint that :mod:`.px4_navigator` writes, and its attitude and thrust setpoint
feed step 5. In the other modes that PX4 flies with stick input (Position, Altitude, Stabilized
without sticks: ``MODE_ALTITUDE``) the vehicle holds level at its heading with a vertical-velocity
loop, a stand-in whose navigation is not modelled. ``MODE_OFF`` (Terminate) cuts the motors.
The estimate is the true state (no EKF2 lag or bias).
"""

from __future__ import annotations

import numpy as np
from numba import njit

from ..motors import MAX_ROTORS
from . import px4_position_kernel as pk
from . import rotations as rot

f8, i8 = np.float64, np.int64

PARAM_NAMES = (
    "IMU_GYRO_RATEMAX", "IMU_INTEG_RATE", "IMU_GYRO_CUTOFF", "IMU_DGYRO_CUTOFF",
    "MC_ROLL_P", "MC_PITCH_P", "MC_YAW_P", "MC_YAW_WEIGHT",
    "MC_ROLLRATE_MAX", "MC_PITCHRATE_MAX", "MC_YAWRATE_MAX",
    "MC_ROLLRATE_P", "MC_ROLLRATE_I", "MC_ROLLRATE_D", "MC_ROLLRATE_FF", "MC_ROLLRATE_K",
    "MC_PITCHRATE_P", "MC_PITCHRATE_I", "MC_PITCHRATE_D", "MC_PITCHRATE_FF", "MC_PITCHRATE_K",
    "MC_YAWRATE_P", "MC_YAWRATE_I", "MC_YAWRATE_D", "MC_YAWRATE_FF", "MC_YAWRATE_K",
    "MC_RR_INT_LIM", "MC_PR_INT_LIM", "MC_YR_INT_LIM", "MC_YAW_TQ_CUTOFF",
    "THR_MDL_FAC", "PWM_MAIN_MIN", "PWM_MAIN_MAX",
    "MPC_THR_HOVER", "MPC_Z_VEL_P_ACC", "MPC_Z_VEL_I_ACC", "MPC_THR_MIN", "MPC_THR_MAX",
) + pk.PARAM_NAMES
PARAMS = np.dtype([(name, f8) for name in PARAM_NAMES]
                  + [("mix", f8, (MAX_ROTORS, 6)), ("effectiveness", f8, (6, MAX_ROTORS)), ("motors", i8)],
                  align=True)

# What the vehicle flies (written by .px4).
MODE_OFF, MODE_OFFBOARD, MODE_ALTITUDE, MODE_POSITION = 0, 1, 2, 3
LNDMC_Z_VEL_MAX = 0.25  # land_detector_params_mc.c, m/s
MINIMUM_YAW_MARGIN = 0.15  # ControlAllocationSequentialDesaturation.hpp
GRAVITY = 9.80665
DEG = np.pi / 180.0

MEMORY = np.dtype([
    # demand, written by .px4
    ("armed", i8), ("mode", i8), ("attitude_enabled", i8),
    ("q_d", f8, 4), ("yaw_sp_move_rate", f8), ("thrust_sp", f8),      # vehicle_attitude_setpoint
    ("rates_sp", f8, 3), ("rates_thrust", f8), ("rates_fresh", i8),   # a vehicle_rates_setpoint from MAVLink
    # sensors (VehicleAngularVelocity)
    ("gyro", f8, 3), ("gyro_d1", f8, 3), ("gyro_d2", f8, 3), ("gyro_prev", f8, 3), ("gyro_accel", f8, 3),
    ("gyro_started", i8), ("since_publish", f8), ("since_attitude", f8),
    # controllers
    ("rate_setpoint", f8, 3), ("thrust", f8), ("integrator", f8, 3), ("yaw_torque", f8),
    ("sat_pos", i8, 3), ("sat_neg", i8, 3), ("torque", f8, 3),
    ("vz_integrator", f8), ("heading", f8), ("heading_set", i8),
    # position control (.px4_position_kernel): the estimate, the trajectory setpoint (NaN = unset)
    ("position", f8, 3), ("velocity", f8, 3), ("vel_prev", f8, 3), ("vel_dot", f8, 3), ("vel_dot_started", i8),
    ("since_position", f8), ("pos_sp", f8, 3), ("vel_sp", f8, 3), ("vel_limits", f8, 3),
    ("vel_int", f8, 3), ("acc_sp", f8, 3), ("hover_in_use", f8), ("position_active", i8),
    # the hover thrust estimator (ZeroOrderHoverThrustEkf)
    ("hover_thrust", f8), ("hte_var", f8), ("hte_acc_var", f8), ("hte_residual_lpf", f8), ("hte_ratio_lpf", f8),
    ("hte_valid", i8),
    # land detector (MulticopterLandDetector, simplified)
    ("maybe_landed", i8), ("landed", i8), ("low_for_s", f8),
    ("actuator", f8, MAX_ROTORS),
], align=True)


@njit(cache=True)
def attitude_update(p, m, q):
    """``AttitudeControl::update``: rate setpoint (body, rad/s) for attitude ``q`` toward ``m.q_d``."""
    yaw_w = min(max(p.MC_YAW_WEIGHT, 0.0), 1.0)
    k_yaw = p.MC_YAW_P / yaw_w if yaw_w > 1e-4 else p.MC_YAW_P
    qd = m.q_d.copy()
    rot.normalize(qd)
    e_z = np.empty(3)
    e_z_d = np.empty(3)
    ez = np.array([0.0, 0.0, 1.0])
    rot.rotate(q, ez, e_z)
    rot.rotate(qd, ez, e_z_d)
    # qd_red = Quat(e_z, e_z_d): the shortest arc from the body's z axis to the desired one
    cr = np.array([e_z[1] * e_z_d[2] - e_z[2] * e_z_d[1], e_z[2] * e_z_d[0] - e_z[0] * e_z_d[2],
                   e_z[0] * e_z_d[1] - e_z[1] * e_z_d[0]])
    dt = e_z[0] * e_z_d[0] + e_z[1] * e_z_d[1] + e_z[2] * e_z_d[2]
    qd_red = np.empty(4)
    if np.sqrt(cr[0] ** 2 + cr[1] ** 2 + cr[2] ** 2) < 1e-5 and dt < 0.0:
        # opposite: rotate about the axis of the smallest component of e_z
        axis = np.zeros(3)
        a = np.argmin(np.abs(e_z))
        axis[a] = 1.0
        c2 = np.array([e_z[1] * axis[2] - e_z[2] * axis[1], e_z[2] * axis[0] - e_z[0] * axis[2],
                       e_z[0] * axis[1] - e_z[1] * axis[0]])
        qd_red[0], qd_red[1], qd_red[2], qd_red[3] = 0.0, c2[0], c2[1], c2[2]
    else:
        qd_red[0] = dt + 1.0
        qd_red[1], qd_red[2], qd_red[3] = cr[0], cr[1], cr[2]
    rot.normalize(qd_red)
    if abs(qd_red[1]) > 1.0 - 1e-5 or abs(qd_red[2]) > 1.0 - 1e-5:
        qd_red[:] = qd
    else:
        tmp = np.empty(4)
        rot.mul(qd_red, q, tmp)
        qd_red[:] = tmp
    inv = np.empty(4)
    rot.conj(qd_red, inv)
    qd_dyaw = np.empty(4)
    rot.mul(inv, qd, qd_dyaw)
    _canonical(qd_dyaw)
    w = min(max(qd_dyaw[0], -1.0), 1.0)
    z = min(max(qd_dyaw[3], -1.0), 1.0)
    yaw_q = np.array([np.cos(yaw_w * np.arccos(w)), 0.0, 0.0, np.sin(yaw_w * np.arcsin(z))])
    rot.mul(qd_red, yaw_q, qd)
    rot.conj(q, inv)
    qe = np.empty(4)
    rot.mul(inv, qd, qe)
    _canonical(qe)
    gains = (p.MC_ROLL_P, p.MC_PITCH_P, k_yaw)
    limits = (p.MC_ROLLRATE_MAX * DEG, p.MC_PITCHRATE_MAX * DEG, p.MC_YAWRATE_MAX * DEG)
    rate = np.empty(3)
    for a in range(3):
        rate[a] = 2.0 * qe[a + 1] * gains[a]
    if np.isfinite(m.yaw_sp_move_rate):
        world_z_in_body = np.empty(3)
        rot.rotate(inv, ez, world_z_in_body)
        for a in range(3):
            rate[a] += world_z_in_body[a] * m.yaw_sp_move_rate
    for a in range(3):
        m.rate_setpoint[a] = min(max(rate[a], -limits[a]), limits[a])


@njit(cache=True, inline="always")
def _canonical(q):
    """``Quaternion::canonical``: the sign that makes the first non-zero element positive."""
    for k in range(4):
        if abs(q[k]) > 1.1920929e-07:
            if q[k] < 0.0:
                for j in range(4):
                    q[j] = -q[j]
            return


@njit(cache=True)
def rate_update(p, m, dt, landed):
    """``RateControl::update``: torque (normalised) from the rate error; the integrator is updated after
    the output, shrinks with large errors, is limited, frozen in a saturated direction and on the ground."""
    kp = (p.MC_ROLLRATE_P * p.MC_ROLLRATE_K, p.MC_PITCHRATE_P * p.MC_PITCHRATE_K, p.MC_YAWRATE_P * p.MC_YAWRATE_K)
    ki = (p.MC_ROLLRATE_I * p.MC_ROLLRATE_K, p.MC_PITCHRATE_I * p.MC_PITCHRATE_K, p.MC_YAWRATE_I * p.MC_YAWRATE_K)
    kd = (p.MC_ROLLRATE_D * p.MC_ROLLRATE_K, p.MC_PITCHRATE_D * p.MC_PITCHRATE_K, p.MC_YAWRATE_D * p.MC_YAWRATE_K)
    kff = (p.MC_ROLLRATE_FF, p.MC_PITCHRATE_FF, p.MC_YAWRATE_FF)
    lim = (p.MC_RR_INT_LIM, p.MC_PR_INT_LIM, p.MC_YR_INT_LIM)
    for a in range(3):
        err = m.rate_setpoint[a] - m.gyro[a]
        m.torque[a] = kp[a] * err + m.integrator[a] - kd[a] * m.gyro_accel[a] + kff[a] * m.rate_setpoint[a]
        if not landed:
            e = err
            if m.sat_pos[a]:
                e = min(e, 0.0)
            if m.sat_neg[a]:
                e = max(e, 0.0)
            f = e / (400.0 * DEG)
            i_factor = max(0.0, 1.0 - f * f)
            value = m.integrator[a] + i_factor * ki[a] * e * dt
            if np.isfinite(value):
                m.integrator[a] = min(max(value, -lim[a]), lim[a])
    # MulticopterRateControl: the yaw torque through a first-order low-pass (MC_YAW_TQ_CUTOFF)
    if p.MC_YAW_TQ_CUTOFF > 0.0:
        tau = 1.0 / (2.0 * np.pi * p.MC_YAW_TQ_CUTOFF)
        m.yaw_torque += dt / (tau + dt) * (m.torque[2] - m.yaw_torque)
        m.torque[2] = m.yaw_torque


@njit(cache=True)
def _gain(d, u, n, u_min, u_max):
    """``ControlAllocationSequentialDesaturation::computeDesaturationGain``."""
    kmin, kmax = 0.0, 0.0
    for i in range(n):
        if abs(d[i]) < 0.2:
            continue
        if u[i] < u_min:
            k = (u_min - u[i]) / d[i]
            kmin, kmax = min(kmin, k), max(kmax, k)
        if u[i] > u_max:
            k = (u_max - u[i]) / d[i]
            kmin, kmax = min(kmin, k), max(kmax, k)
    return kmin + kmax


@njit(cache=True)
def _desaturate(u, d, n, u_min, u_max, increase_only):
    k = _gain(d, u, n, u_min, u_max)
    if increase_only and k < 0.0:
        return
    for i in range(n):
        u[i] += k * d[i]
    k2 = 0.5 * _gain(d, u, n, u_min, u_max)
    for i in range(n):
        u[i] += k2 * d[i]


@njit(cache=True)
def allocate(p, torque, thrust, u):
    """``mixAirmodeDisabled``: thrust and roll/pitch first, yaw last with 15 % extra room; clipped to [0, 1]."""
    n = p.motors
    mix = p.mix
    d = np.empty(n)
    for i in range(n):
        u[i] = mix[i, 0] * torque[0] + mix[i, 1] * torque[1] + mix[i, 5] * (-thrust)
    for col, increase_only in ((5, True), (0, False), (1, False)):
        for i in range(n):
            d[i] = mix[i, col]
        _desaturate(u, d, n, 0.0, 1.0, increase_only)
    for i in range(n):
        u[i] += mix[i, 2] * torque[2]
        d[i] = mix[i, 2]
    _desaturate(u, d, n, 0.0, 1.0 + MINIMUM_YAW_MARGIN, False)
    for i in range(n):
        d[i] = mix[i, 5]
    _desaturate(u, d, n, 0.0, 1.0, True)
    for i in range(n):
        u[i] = min(max(u[i], 0.0), 1.0)


@njit(cache=True)
def _saturation_flags(p, m, thrust, u):
    """``ControlAllocator::publish_control_allocator_status``: which torque axes were not achieved."""
    n = p.motors
    unallocated = np.empty(3)
    total = 0.0
    for a in range(3):
        allocated = 0.0
        for i in range(n):
            allocated += p.effectiveness[a, i] * u[i]
        unallocated[a] = m.torque[a] - allocated
        total += unallocated[a] ** 2
    for a in range(3):
        if total < 1e-6:
            m.sat_pos[a], m.sat_neg[a] = 0, 0
        else:
            m.sat_pos[a] = 1 if unallocated[a] > 1.1920929e-07 else 0
            m.sat_neg[a] = 1 if unallocated[a] < -1.1920929e-07 else 0


@njit(cache=True)
def _hold(p, m, q, vel_down, dt, climb_up):
    """Level at the held heading, vertical speed ``climb_up`` (m/s): the stand-in for PX4's altitude modes."""
    if not m.heading_set:
        m.heading = rot.yaw(q)
        m.heading_set = 1
    rot.from_yaw(m.heading, m.q_d)
    m.yaw_sp_move_rate = np.nan
    err = climb_up - (-vel_down)
    m.vz_integrator = min(max(m.vz_integrator + p.MPC_Z_VEL_I_ACC * err * dt, -GRAVITY), GRAVITY)
    accel = p.MPC_Z_VEL_P_ACC * err + m.vz_integrator
    tilt = max(1.0 - 2.0 * (q[1] * q[1] + q[2] * q[2]), 0.5)
    m.thrust_sp = min(max(p.MPC_THR_HOVER * (1.0 + accel / GRAVITY) / tilt, p.MPC_THR_MIN), p.MPC_THR_MAX)


@njit(cache=True)
def step(params, memory, R, Om, position, velocity, dt, actuator):
    """Advance every vehicle's autopilot by one physics step (one gyro sample) of ``dt`` s.

    params, memory : (k,) PARAMS and MEMORY; R (k, 3, 3), Om (k, 3) rad/s body, position (k, 3) m NED,
    velocity (k, 3) m/s NED:
    the true state; actuator (k, MAX_ROTORS) receives each motor output in [0, 1] (PWM fraction).
    """
    q = np.empty(4)
    u = np.empty(MAX_ROTORS)
    for i in range(params.shape[0]):
        p = params[i]
        m = memory[i]
        fs = 1.0 / dt
        # LowPassFilter2p at IMU_GYRO_CUTOFF on every sample; disabled at or above half the rate
        fc = p.IMU_GYRO_CUTOFF
        if 0.0 < fc < fs / 2.0:
            ohm = np.tan(np.pi * fc / fs)
            c = 1.0 + 2.0 * np.cos(np.pi / 4.0) * ohm + ohm * ohm
            b0 = ohm * ohm / c
            a1 = 2.0 * (ohm * ohm - 1.0) / c
            a2 = (1.0 - 2.0 * np.cos(np.pi / 4.0) * ohm + ohm * ohm) / c
        else:
            b0, a1, a2 = 1.0, 0.0, 0.0
        d_alpha = (1.0 / fs) / (1.0 / (2.0 * np.pi * p.IMU_DGYRO_CUTOFF) + 1.0 / fs) if p.IMU_DGYRO_CUTOFF > 0.0 else 1.0
        for a in range(3):
            if m.gyro_started == 0:
                m.gyro_d1[a] = Om[i, a] / (1.0 + a1 + a2)
                m.gyro_d2[a] = m.gyro_d1[a]
                m.gyro_prev[a] = Om[i, a]
            d0 = Om[i, a] - a1 * m.gyro_d1[a] - a2 * m.gyro_d2[a]
            m.gyro[a] = b0 * d0 + 2.0 * b0 * m.gyro_d1[a] + b0 * m.gyro_d2[a]
            m.gyro_d2[a] = m.gyro_d1[a]
            m.gyro_d1[a] = d0
            m.gyro_accel[a] += d_alpha * ((m.gyro[a] - m.gyro_prev[a]) * fs - m.gyro_accel[a])
            m.gyro_prev[a] = m.gyro[a]
        m.gyro_started = 1
        # the rate loop runs on published samples (at most IMU_GYRO_RATEMAX), the attitude loop at IMU_INTEG_RATE
        m.since_publish += dt
        m.since_attitude += dt
        publish_min = min(max(1.0 / p.IMU_GYRO_RATEMAX - 0.5 * dt, 125e-6), 0.01)
        if m.since_publish < publish_min - 1e-9:
            continue
        rate_dt = m.since_publish
        m.since_publish = 0.0
        rot.from_rotation(R[i], q)
        vel_down = velocity[i, 2]
        m.since_position += rate_dt
        if m.since_position >= pk.POSITION_PERIOD_S - 1e-9:  # a vehicle_local_position
            position_dt = m.since_position
            m.since_position = 0.0
            pk.estimate(p, m, position[i], velocity[i], position_dt)
            if not m.armed:  # the hover thrust estimator starts again on every flight
                pk.hover_thrust_reset(p, m)
            elif not m.landed:
                pk.hover_thrust_update(p, m, q, position_dt)
            if m.mode == MODE_POSITION:
                if not m.heading_set:
                    m.heading = rot.yaw(q)
                    m.heading_set = 1
                if not m.position_active:
                    pk.reset(p, m)
                    m.position_active = 1
                pk.position_control(p, m, position_dt)
                if m.landed:  # MulticopterPositionControl: not flying -> no thrust, no integral windup
                    pk.reset(p, m)
                    m.thrust_sp = 0.0
        if m.mode != MODE_POSITION:
            m.position_active = 0
        if m.mode == MODE_ALTITUDE:
            _hold(p, m, q, vel_down, rate_dt, 0.0)
        elif m.mode != MODE_POSITION:
            m.heading_set = 0
            m.vz_integrator = 0.0
        if m.rates_fresh:  # a vehicle_rates_setpoint from MAVLink: taken until the attitude loop's next one
            m.rate_setpoint[:] = m.rates_sp
            for a in range(3):
                if not np.isfinite(m.rate_setpoint[a]):
                    m.rate_setpoint[a] = m.gyro[a]
            m.thrust = m.rates_thrust
            m.rates_fresh = 0
        # MulticopterLandDetector::_get_maybe_landed_state: minimal thrust, no rotation, no vertical movement.
        # Without climb-rate control (OFFBOARD attitude) minimal is MPC_MANTHR_MIN + 0.01; with it, 10 % of
        # the range from MPC_THR_MIN to the hover thrust, and only after a commanded descent
        # (_get_ground_contact_state: _in_descend, a velocity setpoint down of at least 1.1 LNDMC_Z_VEL_MAX).
        rotating = np.sqrt(m.gyro[0] ** 2 + m.gyro[1] ** 2) > 20.0 * DEG
        if m.mode == MODE_POSITION:
            minimal = p.MPC_THR_MIN + (m.hover_in_use - p.MPC_THR_MIN) * 0.1
            descending = m.vel_sp[2] >= 1.1 * LNDMC_Z_VEL_MAX or m.maybe_landed
        else:
            minimal, descending = 0.09, m.mode != MODE_ALTITUDE
        low = (not m.armed) or (m.thrust <= minimal and descending and not rotating and abs(vel_down) < LNDMC_Z_VEL_MAX)
        m.low_for_s = m.low_for_s + rate_dt if low else 0.0
        m.maybe_landed = 1 if (not m.armed or m.low_for_s >= 1.0 / 3.0) else 0
        m.landed = 1 if (not m.armed or m.low_for_s >= 2.0 / 3.0) else 0
        if not m.armed or m.mode == MODE_OFF:  # disarmed, or terminated (actuator_armed.termination)
            for a in range(3):
                m.integrator[a] = 0.0
            m.yaw_torque = 0.0
            m.thrust = 0.0
            for j in range(p.motors):
                m.actuator[j] = 0.0
            continue
        rate_update(p, m, rate_dt, m.maybe_landed or m.landed)
        allocate(p, m.torque, m.thrust, u)
        _saturation_flags(p, m, m.thrust, u)
        # The gyro sample wakes the rate loop first (vehicle_angular_velocity); the attitude estimate of
        # the same sample then wakes mc_att_control, whose rate setpoint the rate loop takes from the next
        # sample on. So a rate setpoint MAVLink published in between is flown for a sample or more.
        if m.attitude_enabled and m.since_attitude >= 1.0 / p.IMU_INTEG_RATE - 1e-9:
            m.since_attitude = 0.0
            attitude_update(p, m, q)
            m.thrust = m.thrust_sp
        # FunctionMotors: undo THR_MDL_FAC (rel_thrust = f x^2 + (1 - f) x); PWM between PWM_MAIN_MIN and MAX,
        # pwm_out_sim's whole microseconds; the actuator value is the PWM fraction of 1000..2000 us.
        f = p.THR_MDL_FAC
        for j in range(p.motors):
            x = u[j]
            if f > 0.0:
                x = (-(1.0 - f) + np.sqrt((1.0 - f) ** 2 + 4.0 * f * x)) / (2.0 * f)
            pwm = np.floor(p.PWM_MAIN_MIN + x * (p.PWM_MAIN_MAX - p.PWM_MAIN_MIN) + 0.5)
            m.actuator[j] = (pwm - 1000.0) / 1000.0
    for i in range(params.shape[0]):
        for j in range(params[i].motors):
            actuator[i, j] = memory[i].actuator[j]
