"""ArduCopter's attitude and motor pipeline in GUIDED/GUIDED_NOGPS, compiled: one call per physics step.

Followed line by line from ArduPilot master 90700977c5 (the source of
``../shared/ardupilot/arducopter``); each function names the one it follows.
Per vehicle, every physics step: the gyro through ``INS_GYRO_FILTER``'s biquad
(``AP_InertialSensor_Backend::apply_gyro_filters``, the IMU runs at the physics
rate as SITL's does at 1 kHz); then, when a main-loop tick is due
(``SCHED_LOOP_RATE``, 400 Hz), the fast tasks in ``ArduCopter/Copter.cpp``'s order:

1. ``AC_AttitudeControl_Multi::rate_controller_run``: rate PIDs (``AC_PID::update_all``)
   on the body-rate demand the attitude controller left on the *previous* tick;
2. ``AP_MotorsMulticopter::output``: throttle filter, spool state machine,
   ``AP_MotorsMatrix::output_armed_stabilizing`` (the mixer), thrust linearisation
   (``AP_Motors_Thrust_Linearization``) to actuator values;
3. the flight mode, ``ModeGuided::angle_control_run``: ``input_quaternion`` and
   ``attitude_controller_run_quat`` (writing the next body-rate demand), then the
   throttle: the thrust itself with angle boost (``GUID_OPTIONS`` bit 3) or the
   climb rate through ``AC_PosControl``'s vertical controller;
4. the land detector (``Copter::update_land_detector``) and hover learning.

The vehicle's estimate is its true state (ArduPilot SITL's ``AHRS_EKF_TYPE 10``): no
EKF lag or bias. The GCS-facing rules (modes, arming, timeouts, parameters) are in
:mod:`.ardupilot`, which writes the demand fields of :data:`MEMORY`.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from ..motors import MAX_ROTORS
from . import rotations as qt

f8, i8 = np.float64, np.int64

# Parameters, named and in the units of ArduPilot's own (AC_AttitudeControl.cpp, AC_AttitudeControl_Multi.h,
# AP_MotorsMulticopter.cpp, AC_PosControl.cpp, AC_WPNav.cpp); see .ardupilot.DEFAULTS for the values.
PARAM_NAMES = (
    "SCHED_LOOP_RATE", "INS_GYRO_FILTER",
    "ATC_INPUT_TC", "ATC_RATE_FF_ENAB", "ATC_ACCEL_R_MAX", "ATC_ACCEL_P_MAX", "ATC_ACCEL_Y_MAX",
    "ATC_RATE_R_MAX", "ATC_RATE_P_MAX", "ATC_RATE_Y_MAX", "ATC_ANG_RLL_P", "ATC_ANG_PIT_P", "ATC_ANG_YAW_P",
    "ATC_ANGLE_BOOST", "ATC_THR_MIX_MIN", "ATC_THR_MIX_MAX",
    "ATC_RAT_RLL_P", "ATC_RAT_RLL_I", "ATC_RAT_RLL_D", "ATC_RAT_RLL_FF", "ATC_RAT_RLL_IMAX",
    "ATC_RAT_RLL_FLTT", "ATC_RAT_RLL_FLTE", "ATC_RAT_RLL_FLTD",
    "ATC_RAT_PIT_P", "ATC_RAT_PIT_I", "ATC_RAT_PIT_D", "ATC_RAT_PIT_FF", "ATC_RAT_PIT_IMAX",
    "ATC_RAT_PIT_FLTT", "ATC_RAT_PIT_FLTE", "ATC_RAT_PIT_FLTD",
    "ATC_RAT_YAW_P", "ATC_RAT_YAW_I", "ATC_RAT_YAW_D", "ATC_RAT_YAW_FF", "ATC_RAT_YAW_IMAX",
    "ATC_RAT_YAW_FLTT", "ATC_RAT_YAW_FLTE", "ATC_RAT_YAW_FLTD",
    "MOT_YAW_HEADROOM", "MOT_THST_EXPO", "MOT_SPIN_MIN", "MOT_SPIN_MAX", "MOT_SPIN_ARM", "MOT_THST_HOVER",
    "MOT_HOVER_LEARN", "MOT_SPOOL_TIME", "MOT_BAT_VOLT_MAX", "MOT_BAT_VOLT_MIN", "PILOT_THR_FILT",
    "PSC_POSZ_P", "PSC_VELZ_P", "PSC_VELZ_FLTE", "PSC_ACCZ_P", "PSC_ACCZ_I", "PSC_ACCZ_IMAX", "PSC_ACCZ_FLTE",
    "PSC_JERK_Z", "WPNAV_SPEED_UP", "WPNAV_SPEED_DN", "WPNAV_ACCEL_Z",
)
# The vehicle's surroundings, which ArduPilot measures (battery monitor, barometer) and scales by.
ENVIRONMENT_NAMES = ("battery_voltage", "air_density_ratio")
PARAMS = np.dtype([(name, f8) for name in PARAM_NAMES + ENVIRONMENT_NAMES]
                  + [("roll_factor", f8, MAX_ROTORS), ("pitch_factor", f8, MAX_ROTORS),
                     ("yaw_factor", f8, MAX_ROTORS), ("motors", i8)], align=True)

# Spool states (AP_Motors_Class.h DesiredSpoolState / SpoolState).
SHUT_DOWN, GROUND_IDLE, SPOOLING_UP, THROTTLE_UNLIMITED, SPOOLING_DOWN = 0, 1, 2, 3, 4
# What the flight mode asks of the controller this tick (written by .ardupilot).
MODE_GROUND, MODE_ANGLE, MODE_HOLD = 0, 1, 2  # not flying / GUIDED angle control / any other mode: level, climb 0
ARMING_DELAY_S = 2.0  # ArduCopter/config.h ARMING_DELAY_SEC: motors stay shut down this long after arming
LAND_DETECTOR_TRIGGER_S = 1.0  # config.h LAND_DETECTOR_TRIGGER_SEC

MEMORY = np.dtype([
    # demand, written by the protocol side (.ardupilot)
    ("armed", i8), ("armed_for_s", f8), ("mode", i8), ("use_thrust", i8), ("thrust", f8), ("climb_rate", f8),
    ("q_desired", f8, 4), ("w_desired", f8, 3), ("attitude_ignored", i8), ("reset_u", i8),
    # sensors
    ("gyro", f8, 3), ("gyro_d1", f8, 3), ("gyro_d2", f8, 3), ("gyro_started", i8),
    ("velocity", f8, 3), ("accel", f8, 3), ("accel_lpf", f8, 3), ("sensors_started", i8),
    ("loop_accum", f8),
    # attitude controller (AC_AttitudeControl)
    ("q_target", f8, 4), ("w_target", f8, 3), ("ang_vel_body", f8, 3), ("thrust_angle", f8),
    ("thrust_error_angle", f8), ("feedforward_scalar", f8), ("auto_armed", i8),
    # rate PIDs (AC_PID), per axis
    ("pid_target", f8, 3), ("pid_error", f8, 3), ("pid_derivative", f8, 3), ("pid_integrator", f8, 3),
    ("pid_started", i8), ("rpy", f8, 3), ("rpy_ff", f8, 3),
    # motors (AP_MotorsMulticopter / AP_MotorsMatrix)
    ("throttle_in", f8), ("throttle_cutoff", f8), ("throttle_filter", f8), ("throttle_avg_max", f8),
    ("throttle_out", f8), ("throttle_rpy_mix", f8), ("limit", i8, 5),  # roll, pitch, yaw, throttle_lower, throttle_upper
    ("spool", i8), ("spool_desired", i8), ("spin_up_ratio", f8), ("throttle_thrust_max", f8),
    ("actuator", f8, MAX_ROTORS), ("battery_filter", f8),
    # vertical controller (AC_PosControl U axis), metres up
    ("u_active", i8), ("u_pos", f8), ("u_vel", f8), ("u_acc", f8), ("velz_error", f8),
    ("accz_error", f8), ("accz_integrator", f8), ("hover", f8),
    # land detector
    ("land_complete", i8), ("land_counter", f8),
], align=True)

LIMIT_ROLL, LIMIT_PITCH, LIMIT_YAW, LIMIT_THR_LOWER, LIMIT_THR_UPPER = 0, 1, 2, 3, 4
GRAVITY = 9.80665
DEG = np.pi / 180.0


# --- AP_Math/control.cpp ----------------------------------------------------------------


@njit(cache=True)
def sqrt_controller(error, p, second_ord_lim, dt):
    """``sqrt_controller``: P near zero, square root (constant deceleration) beyond."""
    if second_ord_lim <= 0.0:
        out = error * p
    elif p == 0.0:
        out = np.sign(error) * np.sqrt(2.0 * second_ord_lim * abs(error))
    else:
        linear_dist = second_ord_lim / (p * p)
        if error > linear_dist:
            out = np.sqrt(2.0 * second_ord_lim * (error - linear_dist / 2.0))
        elif error < -linear_dist:
            out = -np.sqrt(2.0 * second_ord_lim * (-error - linear_dist / 2.0))
        else:
            out = error * p
    if dt > 0.0:
        limit = abs(error) / dt
        out = min(max(out, -limit), limit)
    return out


@njit(cache=True)
def inv_sqrt_controller(output, p, d_max):
    """``inv_sqrt_controller``: the error at which sqrt_controller gives ``output``."""
    if d_max > 0.0 and p == 0.0:
        return output * output / (2.0 * d_max)
    if d_max <= 0.0 and p != 0.0:
        return output / p
    if d_max <= 0.0 and p == 0.0:
        return 0.0
    if abs(output) < d_max / p:
        return output / p
    return np.sign(output) * (d_max / (p * p) * 0.5 + output * output / (2.0 * d_max))


@njit(cache=True, inline="always")
def lowpass_alpha(dt, cutoff_hz):
    """``calc_lowpass_alpha_dt``: 1 (no filter) for a cutoff of 0."""
    if cutoff_hz <= 0.0:
        return 1.0
    if dt <= 0.0:
        return 0.0
    return dt / (dt + 1.0 / (2.0 * np.pi * cutoff_hz))


# --- AC_AttitudeControl.cpp --------------------------------------------------------------


@njit(cache=True)
def input_shaping_angle(error, input_tc, accel_max, target_vel, desired_vel, max_vel, dt):
    """``input_shaping_angle`` (with ``input_shaping_ang_vel``'s acceleration-limited slew)."""
    desired_vel += sqrt_controller(error, 1.0 / max(input_tc, 0.01), accel_max, dt)
    if max_vel > 0.0:
        desired_vel = min(max(desired_vel, -max_vel), max_vel)
    if accel_max > 0.0:
        return min(max(desired_vel, target_vel - accel_max * dt), target_vel + accel_max * dt)
    return desired_vel


@njit(cache=True)
def _ang_vel_limit(w, rmax, pmax, ymax):
    """``ang_vel_limit``: per axis if either of roll/pitch is unlimited, elliptical otherwise."""
    if rmax == 0.0 or pmax == 0.0:
        if rmax > 0.0:
            w[0] = min(max(w[0], -rmax), rmax)
        if pmax > 0.0:
            w[1] = min(max(w[1], -pmax), pmax)
    else:
        r = np.sqrt((w[0] / rmax) ** 2 + (w[1] / pmax) ** 2)
        if r > 1.0:
            w[0] /= r
            w[1] /= r
    if ymax > 0.0:
        w[2] = min(max(w[2], -ymax), ymax)


@njit(cache=True)
def _thrust_heading_rotation_angles(p, m, q_body, err):
    """``thrust_vector_rotation_angles`` then ``thrust_heading_rotation_angles``: the attitude error split
    into a tilt of the thrust vector and a heading error, the heading error limited (which rewrites the
    stored target)."""
    up = np.array([0.0, 0.0, -1.0])
    t_tgt = np.empty(3)
    t_body = np.empty(3)
    qt.rotate(m.q_target, up, t_tgt)
    qt.rotate(q_body, up, t_body)
    m.thrust_angle = np.arccos(min(max(-t_body[2], -1.0), 1.0))
    cross = np.array([t_body[1] * t_tgt[2] - t_body[2] * t_tgt[1],
                      t_body[2] * t_tgt[0] - t_body[0] * t_tgt[2],
                      t_body[0] * t_tgt[1] - t_body[1] * t_tgt[0]])
    dot = t_body[0] * t_tgt[0] + t_body[1] * t_tgt[1] + t_body[2] * t_tgt[2]
    thrust_err = np.arccos(min(max(dot, -1.0), 1.0))
    m.thrust_error_angle = thrust_err
    norm = np.sqrt(cross[0] ** 2 + cross[1] ** 2 + cross[2] ** 2)
    if norm == 0.0 or thrust_err == 0.0:
        cross[:] = up
    else:
        cross /= norm
    body_inv = np.empty(4)
    qt.conj(q_body, body_inv)
    axis = np.empty(3)
    qt.rotate(body_inv, cross, axis)
    q_corr = np.empty(4)
    qt.from_axis_angle(axis * thrust_err, q_corr)
    r = np.empty(3)
    qt.to_axis_angle(q_corr, r)
    err[0] = r[0]
    err[1] = r[1]
    corr_inv = np.empty(4)
    qt.conj(q_corr, corr_inv)
    tmp = np.empty(4)
    q_head = np.empty(4)
    qt.mul(corr_inv, body_inv, tmp)
    qt.mul(tmp, m.q_target, q_head)
    qt.to_axis_angle(q_head, r)
    err[2] = r[2]
    # thrust_heading_rotation_angles: limit the heading error, and the target with it.
    heading_accel_max = min(max(p.ATC_ACCEL_Y_MAX * 0.01 * DEG / 2.0, 10.0 * DEG), 120.0 * DEG)
    if p.ATC_RAT_YAW_P != 0.0:
        heading_err_max = min(inv_sqrt_controller(1.0 / p.ATC_RAT_YAW_P, p.ATC_ANG_YAW_P, heading_accel_max), 45.0 * DEG)
        if p.ATC_ANG_YAW_P != 0.0 and abs(err[2]) > heading_err_max:
            err[2] = min(max(qt.wrap_pi(err[2]), -heading_err_max), heading_err_max)
            qt.mul(q_body, q_corr, tmp)
            yaw_q = np.empty(4)
            qt.from_axis_angle(np.array([0.0, 0.0, err[2]]), yaw_q)
            qt.mul(tmp, yaw_q, m.q_target)


@njit(cache=True)
def attitude_controller_run_quat(p, m, q_body, dt):
    """``attitude_controller_run_quat``: angle P (square-root shaped) plus the target's rate feed-forward,
    into the body-rate demand the rate controller uses on the next tick."""
    err = np.empty(3)
    _thrust_heading_rotation_angles(p, m, q_body, err)
    w = np.empty(3)
    # update_ang_vel_target_from_att_error
    gains = (p.ATC_ANG_RLL_P, p.ATC_ANG_PIT_P, p.ATC_ANG_YAW_P)
    accels = (p.ATC_ACCEL_R_MAX, p.ATC_ACCEL_P_MAX, p.ATC_ACCEL_Y_MAX)
    for a in range(3):
        accel = accels[a] * 0.01 * DEG
        if accel != 0.0:
            if a < 2:
                lim = min(max(accel / 2.0, 40.0 * DEG), 720.0 * DEG)
            else:
                lim = min(max(accel / 2.0, 10.0 * DEG), 120.0 * DEG)
            w[a] = sqrt_controller(err[a], gains[a], lim, dt)
        else:
            w[a] = gains[a] * err[a]
    _ang_vel_limit(w, p.ATC_RATE_R_MAX * DEG, p.ATC_RATE_P_MAX * DEG, p.ATC_RATE_Y_MAX * DEG)
    body_inv = np.empty(4)
    qt.conj(q_body, body_inv)
    t2b = np.empty(4)
    qt.mul(body_inv, m.q_target, t2b)
    w_ff = np.empty(3)
    qt.rotate(t2b, m.w_target, w_ff)
    gyro_z = m.gyro[2]
    m.feedforward_scalar = 1.0
    if m.thrust_error_angle > 60.0 * DEG:
        w[2] = gyro_z
    elif m.thrust_error_angle > 30.0 * DEG:
        s = 1.0 - (m.thrust_error_angle - 30.0 * DEG) / (30.0 * DEG)
        m.feedforward_scalar = s
        w[0] += w_ff[0] * s
        w[1] += w_ff[1] * s
        w[2] += w_ff[2]
        w[2] = gyro_z * (1.0 - s) + w[2] * s
    else:
        for a in range(3):
            w[a] += w_ff[a]
    m.ang_vel_body[:] = w


@njit(cache=True)
def _update_attitude_target(m, dt):
    """``update_attitude_target``: the shaped target advanced by its own rate."""
    step = np.empty(4)
    qt.from_axis_angle(m.w_target * dt, step)
    out = np.empty(4)
    qt.mul(m.q_target, step, out)
    qt.normalize(out)
    m.q_target[:] = out


@njit(cache=True)
def input_quaternion(p, m, q_body, dt):
    """``input_quaternion(attitude_desired_quat, ang_vel_body)``: shape the target toward the desired
    attitude (time constant ATC_INPUT_TC, acceleration limits ATC_ACCEL_*_MAX, feed-forward of the
    commanded body rates), then integrate the desired attitude by those rates (the firmware does so
    in place: it is the mode's stored target)."""
    _update_attitude_target(m, dt)
    w_cmd = m.w_desired.copy()
    _ang_vel_limit(w_cmd, p.ATC_RATE_R_MAX * DEG, p.ATC_RATE_P_MAX * DEG, p.ATC_RATE_Y_MAX * DEG)
    ang_vel_target = np.empty(3)
    qt.rotate(m.q_desired, w_cmd, ang_vel_target)  # as written in the firmware: rotated by the desired attitude
    if p.ATC_RATE_FF_ENAB != 0.0:
        tgt_inv = np.empty(4)
        qt.conj(m.q_target, tgt_inv)
        q_err = np.empty(4)
        qt.mul(tgt_inv, m.q_desired, q_err)
        e = np.empty(3)
        qt.to_axis_angle(q_err, e)
        accels = (p.ATC_ACCEL_R_MAX, p.ATC_ACCEL_P_MAX, p.ATC_ACCEL_Y_MAX)
        rates = (p.ATC_RATE_R_MAX, p.ATC_RATE_P_MAX, p.ATC_RATE_Y_MAX)
        for a in range(3):
            m.w_target[a] = input_shaping_angle(qt.wrap_pi(e[a]), p.ATC_INPUT_TC, accels[a] * 0.01 * DEG,
                                                m.w_target[a], ang_vel_target[a], rates[a] * DEG, dt)
    else:
        m.q_target[:] = m.q_desired
        m.w_target[:] = ang_vel_target
    step = np.empty(4)
    qt.from_axis_angle(ang_vel_target * dt, step)
    out = np.empty(4)
    qt.mul(m.q_desired, step, out)
    qt.normalize(out)
    m.q_desired[:] = out
    attitude_controller_run_quat(p, m, q_body, dt)


@njit(cache=True)
def input_rate_bf(p, m, q_body, dt):
    """``input_rate_bf_roll_pitch_yaw_rads`` (attitude ignored): body rates slewed by the acceleration limits."""
    _update_attitude_target(m, dt)
    if p.ATC_RATE_FF_ENAB != 0.0:
        accels = (p.ATC_ACCEL_R_MAX, p.ATC_ACCEL_P_MAX, p.ATC_ACCEL_Y_MAX)
        for a in range(3):
            accel = accels[a] * 0.01 * DEG
            v = m.w_desired[a]
            if accel > 0.0:
                v = min(max(v, m.w_target[a] - accel * dt), m.w_target[a] + accel * dt)
            m.w_target[a] = v
    else:
        step = np.empty(4)
        qt.from_axis_angle(m.w_desired * dt, step)
        out = np.empty(4)
        qt.mul(m.q_target, step, out)
        qt.normalize(out)
        m.q_target[:] = out
        m.w_target[:] = 0.0
    attitude_controller_run_quat(p, m, q_body, dt)


@njit(cache=True)
def _relax_to_level(m, q_body, dt):
    """On the ground (``make_safe_ground_handling``): the target is the current heading, level, at rest,
    and the integrators decay (``reset_rate_controller_I_terms_smoothly``, 0.16 s)."""
    qt.from_yaw(qt.yaw(q_body), m.q_target)
    m.w_target[:] = 0.0
    m.ang_vel_body[:] = 0.0
    decay = dt / (dt + 0.16)
    for a in range(3):
        m.pid_integrator[a] -= m.pid_integrator[a] * decay


@njit(cache=True)
def _throttle_boosted(p, m, q_body, throttle):
    """``get_throttle_boosted``: divide by the cosine of the measured tilt (ATC_ANGLE_BOOST)."""
    if p.ATC_ANGLE_BOOST == 0.0:
        return throttle
    # cos_pitch * cos_roll of the body attitude: the z-z element of its rotation matrix.
    cos_tilt = 1.0 - 2.0 * (q_body[1] * q_body[1] + q_body[2] * q_body[2])
    inverted_factor = min(max(10.0 * cos_tilt, 0.0), 1.0)
    boost = 1.0 / min(max(np.cos(m.thrust_angle), 0.1), 1.0)
    return throttle * inverted_factor * boost


@njit(cache=True)
def set_throttle_out(p, m, q_body, throttle, apply_boost, cutoff_hz):
    """``AC_AttitudeControl_Multi::set_throttle_out`` and ``set_throttle_avg_max``."""
    pre_boost = throttle
    m.throttle_cutoff = cutoff_hz
    if apply_boost:
        throttle = _throttle_boosted(p, m, q_body, throttle)
    m.throttle_in = throttle
    thr = min(max(max(throttle, pre_boost), 0.0), 1.0)
    mix = m.throttle_rpy_mix
    m.throttle_avg_max = max(thr, thr * max(0.0, 1.0 - mix) + m.hover * mix)


# --- AC_PID.cpp ------------------------------------------------------------------------


@njit(cache=True)
def _rate_pid(m, axis, target, measurement, dt, limited, kp, ki, kd, kff, imax, fltt, flte, fltd):
    """``AC_PID::update_all`` and ``update_i``: returns P + I + D; the feed-forward goes to the mixer apart."""
    if m.pid_started == 0:
        m.pid_target[axis] = target
        m.pid_error[axis] = target - measurement
        m.pid_derivative[axis] = 0.0
    else:
        m.pid_target[axis] += lowpass_alpha(dt, fltt) * (target - m.pid_target[axis])
        error_last = m.pid_error[axis]
        m.pid_error[axis] += lowpass_alpha(dt, flte) * ((m.pid_target[axis] - measurement) - m.pid_error[axis])
        if dt > 0.0:
            m.pid_derivative[axis] += lowpass_alpha(dt, fltd) * ((m.pid_error[axis] - error_last) / dt
                                                                  - m.pid_derivative[axis])
    error = m.pid_error[axis]
    integ = m.pid_integrator[axis]
    if ki != 0.0 and dt > 0.0:
        if (not limited) or (integ > 0.0 and error < 0.0) or (integ < 0.0 and error > 0.0):
            integ = min(max(integ + error * ki * dt, -imax), imax)
    else:
        integ = 0.0
    m.pid_integrator[axis] = integ
    m.rpy_ff[axis] = m.pid_target[axis] * kff
    return error * kp + m.pid_derivative[axis] * kd + integ


@njit(cache=True)
def rate_controller_run(p, m, dt):
    """``rate_controller_run_dt``: the body-rate demand of the previous tick against the filtered gyro;
    also ``update_throttle_rpy_mix`` (rises at 2/s, falls at 0.5/s toward the mode's mix)."""
    desired = p.ATC_THR_MIX_MAX if (m.armed and not m.land_complete) else p.ATC_THR_MIX_MIN
    if m.throttle_rpy_mix < desired:
        m.throttle_rpy_mix = min(m.throttle_rpy_mix + 2.0 * dt, desired)
    elif m.throttle_rpy_mix > desired:
        m.throttle_rpy_mix = max(m.throttle_rpy_mix - 0.5 * dt, desired)
    m.throttle_rpy_mix = min(max(m.throttle_rpy_mix, 0.1), 5.0)
    w = m.ang_vel_body
    m.rpy[0] = _rate_pid(m, 0, w[0], m.gyro[0], dt, m.limit[LIMIT_ROLL], p.ATC_RAT_RLL_P, p.ATC_RAT_RLL_I,
                         p.ATC_RAT_RLL_D, p.ATC_RAT_RLL_FF, p.ATC_RAT_RLL_IMAX, p.ATC_RAT_RLL_FLTT,
                         p.ATC_RAT_RLL_FLTE, p.ATC_RAT_RLL_FLTD)
    m.rpy[1] = _rate_pid(m, 1, w[1], m.gyro[1], dt, m.limit[LIMIT_PITCH], p.ATC_RAT_PIT_P, p.ATC_RAT_PIT_I,
                         p.ATC_RAT_PIT_D, p.ATC_RAT_PIT_FF, p.ATC_RAT_PIT_IMAX, p.ATC_RAT_PIT_FLTT,
                         p.ATC_RAT_PIT_FLTE, p.ATC_RAT_PIT_FLTD)
    m.rpy[2] = _rate_pid(m, 2, w[2], m.gyro[2], dt, m.limit[LIMIT_YAW], p.ATC_RAT_YAW_P, p.ATC_RAT_YAW_I,
                         p.ATC_RAT_YAW_D, p.ATC_RAT_YAW_FF, p.ATC_RAT_YAW_IMAX, p.ATC_RAT_YAW_FLTT,
                         p.ATC_RAT_YAW_FLTE, p.ATC_RAT_YAW_FLTD)
    m.rpy_ff[2] *= m.feedforward_scalar
    m.pid_started = 1


# --- AP_Motors -------------------------------------------------------------------------


@njit(cache=True)
def _lift_max(p, m, dt):
    """``update_lift_max_from_batt_voltage``: returns (lift_max, battery scale); compensation is off
    unless MOT_BAT_VOLT_MAX is set."""
    e = min(max(p.MOT_THST_EXPO, -1.0), 1.0)
    vmax, vmin = p.MOT_BAT_VOLT_MAX, p.MOT_BAT_VOLT_MIN
    if vmax <= 0.0 or vmin >= vmax or p.battery_voltage < 0.25 * vmin:
        m.battery_filter = 1.0
        return 1.0, 1.0
    vmin = max(vmin, 0.6 * vmax)
    v = min(max(p.battery_voltage, vmin), vmax)
    if m.battery_filter <= 0.0 or m.battery_filter == 1.0:
        m.battery_filter = v / vmax
    m.battery_filter += lowpass_alpha(dt, 0.5) * (v / vmax - m.battery_filter)
    f = m.battery_filter
    return f * (1.0 - e) + e * f * f, 1.0 / f


@njit(cache=True)
def _thrust_to_actuator(p, thrust, lift_max, battery_scale):
    """``thrust_to_actuator``: invert the expected thrust curve (MOT_THST_EXPO) into the spin range."""
    t = min(max(thrust, 0.0), 1.0)
    e = min(max(p.MOT_THST_EXPO, -1.0), 1.0)
    if e == 0.0:
        y = lift_max * t * battery_scale
    else:
        y = ((e - 1.0) + np.sqrt((1.0 - e) ** 2 + 4.0 * e * lift_max * t)) / (2.0 * e) * battery_scale
    y = min(max(y, 0.0), 1.0)
    return p.MOT_SPIN_MIN + (p.MOT_SPIN_MAX - p.MOT_SPIN_MIN) * y


@njit(cache=True)
def _output_logic(p, m, dt):
    """``AP_MotorsMulticopter::output_logic``: the spool state machine."""
    spool_time = max(p.MOT_SPOOL_TIME, 0.05)
    interlock = m.armed and m.armed_for_s >= ARMING_DELAY_S
    if not interlock:
        m.spool_desired = SHUT_DOWN
        m.spool = SHUT_DOWN
    limits_all = False
    if m.spool == SHUT_DOWN:
        limits_all = True
        m.spin_up_ratio = 0.0
        m.throttle_thrust_max = 0.0
        if m.spool_desired != SHUT_DOWN:
            m.spool = GROUND_IDLE
    elif m.spool == GROUND_IDLE:
        limits_all = True
        m.throttle_thrust_max = 0.0
        if m.spool_desired == SHUT_DOWN:
            m.spin_up_ratio -= dt / spool_time
            if m.spin_up_ratio <= 0.0:
                m.spin_up_ratio = 0.0
                m.spool = SHUT_DOWN
        elif m.spool_desired == THROTTLE_UNLIMITED:
            m.spin_up_ratio += dt / spool_time
            if m.spin_up_ratio >= 1.0:
                m.spin_up_ratio = 1.0
                m.spool = SPOOLING_UP
        else:
            idle = p.MOT_SPIN_ARM / p.MOT_SPIN_MIN if p.MOT_SPIN_MIN > 0.0 else 0.0
            step = dt / spool_time
            m.spin_up_ratio += min(max(idle - m.spin_up_ratio, -step), step)
    elif m.spool == SPOOLING_UP:
        if m.spool_desired != THROTTLE_UNLIMITED:
            m.spool = SPOOLING_DOWN
        else:
            m.throttle_thrust_max += dt / spool_time
            if m.throttle_thrust_max >= min(m.throttle_filter, 1.0):
                m.throttle_thrust_max = 1.0
                m.spool = THROTTLE_UNLIMITED
    elif m.spool == THROTTLE_UNLIMITED:
        m.throttle_thrust_max = 1.0
        if m.spool_desired != THROTTLE_UNLIMITED:
            m.spool = SPOOLING_DOWN
    else:  # SPOOLING_DOWN
        m.throttle_thrust_max -= dt / spool_time
        if m.spool_desired == THROTTLE_UNLIMITED:
            m.spool = SPOOLING_UP
        elif m.throttle_thrust_max <= 0.0:
            m.throttle_thrust_max = 0.0
            m.spool = GROUND_IDLE
    for k in range(5):
        m.limit[k] = 1 if limits_all else 0


@njit(cache=True)
def motors_output(p, m, dt):
    """``AP_MotorsMulticopter::output``: throttle filter, lift and compensation, spool logic,
    ``AP_MotorsMatrix::output_armed_stabilizing`` and ``output_to_motors``."""
    # update_throttle_filter
    if m.armed:
        m.throttle_filter += lowpass_alpha(dt, m.throttle_cutoff) * (m.throttle_in - m.throttle_filter)
        m.throttle_filter = min(max(m.throttle_filter, 0.0), 1.0)
    else:
        m.throttle_filter = 0.0
    lift_max, battery_scale = _lift_max(p, m, dt)
    gain = 1.0 / lift_max if lift_max > 0.0 else 1.0
    if 0.3 < p.air_density_ratio < 1.5:
        gain *= 1.0 / min(max(p.air_density_ratio, 0.5), 1.25)
    _output_logic(p, m, dt)
    n = p.motors
    if m.spool == SHUT_DOWN:
        for j in range(n):
            m.actuator[j] = 0.0
        return
    if m.spool == GROUND_IDLE:
        for j in range(n):
            m.actuator[j] = min(max(m.spin_up_ratio, 0.0), 1.0) * p.MOT_SPIN_MIN
        return
    # output_armed_stabilizing
    roll = (m.rpy[0] + m.rpy_ff[0]) * gain
    pitch = (m.rpy[1] + m.rpy_ff[1]) * gain
    yaw_thrust = (m.rpy[2] + m.rpy_ff[2]) * gain
    throttle = m.throttle_filter * gain
    avg_max = m.throttle_avg_max * gain
    thr_max = m.throttle_thrust_max * gain
    if throttle <= 0.0:
        throttle = 0.0
        m.limit[LIMIT_THR_LOWER] = 1
    if throttle >= thr_max:
        throttle = thr_max
        m.limit[LIMIT_THR_UPPER] = 1
    avg_max = min(max(avg_max, throttle), thr_max)
    best_rpy = min(0.5, avg_max)
    out = np.empty(MAX_ROTORS)
    yaw_allowed = 1.0
    for j in range(n):
        out[j] = roll * p.roll_factor[j] + pitch * p.pitch_factor[j]
        if p.yaw_factor[j] != 0.0:
            t = best_rpy + out[j]
            room = (1.0 - t) if yaw_thrust * p.yaw_factor[j] > 0.0 else t
            yaw_allowed = min(yaw_allowed, max(room, 0.0) / abs(p.yaw_factor[j]))
    yaw_allowed = max(yaw_allowed, p.MOT_YAW_HEADROOM * 0.001)
    if abs(yaw_thrust) > yaw_allowed:
        yaw_thrust = min(max(yaw_thrust, -yaw_allowed), yaw_allowed)
        m.limit[LIMIT_YAW] = 1
    rpy_low, rpy_high = 1.0, -1.0
    for j in range(n):
        out[j] += yaw_thrust * p.yaw_factor[j]
        rpy_low = min(rpy_low, out[j])
        rpy_high = max(rpy_high, out[j])
    rpy_scale = 1.0
    if rpy_high - rpy_low > 1.0:
        rpy_scale = 1.0 / (rpy_high - rpy_low)
    if avg_max + rpy_low < 0.0:
        rpy_scale = min(rpy_scale, -avg_max / rpy_low)
    rpy_high *= rpy_scale
    rpy_low *= rpy_scale
    best_rpy = -rpy_low
    thr_adj = throttle - best_rpy
    if rpy_scale < 1.0:
        m.limit[LIMIT_ROLL] = 1
        m.limit[LIMIT_PITCH] = 1
        m.limit[LIMIT_YAW] = 1
        if thr_adj > 0.0:
            m.limit[LIMIT_THR_UPPER] = 1
        thr_adj = 0.0
    elif thr_adj < 0.0:
        thr_adj = 0.0
    elif thr_adj > 1.0 - (best_rpy + rpy_high):
        thr_adj = 1.0 - (best_rpy + rpy_high)
        m.limit[LIMIT_THR_UPPER] = 1
    thr_final = best_rpy + thr_adj
    m.throttle_out = thr_final / gain
    for j in range(n):
        m.actuator[j] = _thrust_to_actuator(p, thr_final + rpy_scale * out[j], lift_max, battery_scale)


# --- AC_PosControl (U axis) -------------------------------------------------------------


@njit(cache=True)
def _init_u(p, m, up, vel_up, acc_up):
    """``init_U_controller``: targets from the present state, the accel integrator from the throttle."""
    accel_max = p.WPNAV_ACCEL_Z * 0.01
    m.u_pos, m.u_vel = up, vel_up
    m.u_acc = min(max(acc_up, -accel_max), accel_max)
    m.velz_error = 0.0
    m.accz_error = 0.0
    m.accz_integrator = (m.throttle_in - m.hover) * 1000.0
    m.u_active = 1


@njit(cache=True)
def _u_controller(p, m, q_body, climb_rate, up, vel_up, acc_up, dt):
    """``set_pos_target_U_from_climb_rate_cm`` and ``update_U_controller``: the climb rate, shaped by the
    vertical acceleration and jerk limits, through position P, velocity P and acceleration PI into
    the throttle (angle boost, 2 Hz filter)."""
    accel_max = p.WPNAV_ACCEL_Z * 0.01
    jerk = p.PSC_JERK_Z
    # shape_vel_accel toward the climb rate
    e = climb_rate - m.u_vel
    kpa = jerk / accel_max if accel_max > 0.0 else 0.0
    a = min(max(sqrt_controller(e, kpa, jerk, dt), -accel_max), accel_max)
    m.u_acc += min(max(a - m.u_acc, -jerk * dt), jerk * dt)
    m.u_pos += m.u_vel * dt + 0.5 * m.u_acc * dt * dt
    m.u_vel += m.u_acc * dt
    # position P (AC_P_1D, sqrt-shaped), velocity P, acceleration PI
    speed = max(p.WPNAV_SPEED_UP, p.WPNAV_SPEED_DN) * 0.01
    err_limit = inv_sqrt_controller(speed, p.PSC_POSZ_P, accel_max)
    pos_err = min(max(m.u_pos - up, -err_limit), err_limit)
    vel_target = sqrt_controller(pos_err, p.PSC_POSZ_P, accel_max, 0.0) + m.u_vel
    m.velz_error += lowpass_alpha(dt, p.PSC_VELZ_FLTE) * ((vel_target - vel_up) * 100.0 - m.velz_error)
    acc_target = p.PSC_VELZ_P * m.velz_error * 0.01 + m.u_acc
    m.accz_error += lowpass_alpha(dt, p.PSC_ACCZ_FLTE) * ((acc_target - acc_up) * 100.0 - m.accz_error)
    imax = max(p.PSC_ACCZ_IMAX, m.hover * 1000.0)
    limited = m.limit[LIMIT_THR_LOWER] or m.limit[LIMIT_THR_UPPER]
    if (not limited) or (m.accz_integrator > 0.0 and m.accz_error < 0.0) or (m.accz_integrator < 0.0 and m.accz_error > 0.0):
        m.accz_integrator = min(max(m.accz_integrator + m.accz_error * p.PSC_ACCZ_I * dt, -imax), imax)
    throttle = (p.PSC_ACCZ_P * m.accz_error + m.accz_integrator) * 0.001 + m.hover
    set_throttle_out(p, m, q_body, throttle, True, 2.0)


# --- ArduCopter/land_detector.cpp, Attitude.cpp ------------------------------------------


@njit(cache=True)
def _land_detector(p, m, vel_down, dt):
    """``update_land_detector``: landed once motors at their lower limit, throttle mix at its minimum,
    level, unaccelerated and not descending have held for LAND_DETECTOR_TRIGGER_S."""
    if not m.armed:
        m.land_complete = 1
        m.land_counter = 0.0
        return
    if m.land_complete:
        return
    lean = np.arccos(min(max(1.0 - 2.0 * (m.q_target[1] ** 2 + m.q_target[2] ** 2), -1.0), 1.0))
    accel = np.sqrt(m.accel_lpf[0] ** 2 + m.accel_lpf[1] ** 2 + m.accel_lpf[2] ** 2)
    if (m.limit[LIMIT_THR_LOWER] and m.throttle_rpy_mix < 1.25 * p.ATC_THR_MIX_MIN and lean <= 15.0 * DEG
            and m.thrust_error_angle <= 30.0 * DEG and accel <= 1.0 and abs(vel_down) < 1.0):
        m.land_counter += dt
        if m.land_counter >= LAND_DETECTOR_TRIGGER_S:
            m.land_complete = 1
    else:
        m.land_counter = 0.0


@njit(cache=True)
def _learn_hover(p, m, q_body, vel_down, dt):
    """``update_throttle_hover``: MOT_THST_HOVER follows the throttle in steady level flight (10 s)."""
    if p.MOT_HOVER_LEARN == 0.0 or not m.armed or m.land_complete or abs(vel_down) >= 0.6:
        return
    roll = np.arctan2(2.0 * (q_body[0] * q_body[1] + q_body[2] * q_body[3]),
                      1.0 - 2.0 * (q_body[1] ** 2 + q_body[2] ** 2))
    pitch = np.arcsin(min(max(2.0 * (q_body[0] * q_body[2] - q_body[3] * q_body[1]), -1.0), 1.0))
    if abs(roll) < 5.0 * DEG and abs(pitch) < 5.0 * DEG and m.throttle_filter > 0.0:
        m.hover += dt / (dt + 10.0) * (m.throttle_filter - m.hover)
        m.hover = min(max(m.hover, 0.125), 0.6875)


# --- one main-loop tick and the per-step driver ------------------------------------------


@njit(cache=True)
def _flight_mode(p, m, q_body, vel_up, acc_up, up, dt):
    """``ModeGuided::angle_control_run`` (and its ground handling and take-off)."""
    climb = 0.0
    if m.mode == MODE_ANGLE and not m.use_thrust:
        climb = min(max(m.climb_rate, -p.WPNAV_SPEED_DN * 0.01), p.WPNAV_SPEED_UP * 0.01)
    positive = (m.thrust if m.use_thrust else climb) > 0.0
    if m.mode == MODE_HOLD:
        positive = not m.land_complete  # altitude-holding modes keep a flying vehicle flying, and do not take off
    if m.armed and positive:
        m.auto_armed = 1
    if m.reset_u:
        _init_u(p, m, up, vel_up, acc_up)
        m.reset_u = 0
    if m.mode == MODE_GROUND or not m.armed or not m.auto_armed or (m.land_complete and not positive):
        m.spool_desired = GROUND_IDLE
        _relax_to_level(m, q_body, dt)
        set_throttle_out(p, m, q_body, 0.0, False, 0.0)
        m.u_active = 0
        return
    if m.land_complete:  # take-off: spool up first, then let go
        m.spool_desired = THROTTLE_UNLIMITED
        _relax_to_level(m, q_body, dt)
        set_throttle_out(p, m, q_body, 0.0, False, 0.0)
        if m.spool == THROTTLE_UNLIMITED:
            m.land_complete = 0
            _init_u(p, m, up, vel_up, acc_up)
        return
    m.spool_desired = THROTTLE_UNLIMITED
    if m.mode == MODE_ANGLE and m.attitude_ignored:
        input_rate_bf(p, m, q_body, dt)
    else:
        input_quaternion(p, m, q_body, dt)
    if m.mode == MODE_ANGLE and m.use_thrust:
        set_throttle_out(p, m, q_body, min(max(m.thrust, -1.0), 1.0), True, p.PILOT_THR_FILT)
    else:
        if not m.u_active:
            _init_u(p, m, up, vel_up, acc_up)
        _u_controller(p, m, q_body, climb, up, vel_up, acc_up, dt)


@njit(cache=True)
def step(params, memory, R, Om, position, velocity, dt, actuator):
    """Advance every vehicle's autopilot by one physics step of ``dt`` s.

    params, memory : (k,) PARAMS and MEMORY; R (k, 3, 3) body to NED, Om (k, 3) rad/s body,
    position, velocity (k, 3) NED: the vehicles' true state (the estimate); actuator (k, MAX_ROTORS)
    receives each motor's output in [0, 1] (the PWM fraction).
    """
    q_body = np.empty(4)
    for i in range(params.shape[0]):
        p = params[i]
        m = memory[i]
        # IMU: the gyro through INS_GYRO_FILTER's 2-pole Butterworth at the physics rate (LowPassFilter2p).
        fs = 1.0 / dt
        fc = min(p.INS_GYRO_FILTER, 0.4 * fs)
        ohm = np.tan(np.pi * fc / fs)
        c = 1.0 + 2.0 * np.cos(np.pi / 4.0) * ohm + ohm * ohm
        b0 = ohm * ohm / c
        a1 = 2.0 * (ohm * ohm - 1.0) / c
        a2 = (1.0 - 2.0 * np.cos(np.pi / 4.0) * ohm + ohm * ohm) / c
        for a in range(3):
            if fc <= 0.0:
                m.gyro[a] = Om[i, a]
                continue
            if m.gyro_started == 0:
                m.gyro_d1[a] = Om[i, a] / (1.0 + a1 + a2)
                m.gyro_d2[a] = m.gyro_d1[a]
            d0 = Om[i, a] - a1 * m.gyro_d1[a] - a2 * m.gyro_d2[a]
            m.gyro[a] = b0 * d0 + 2.0 * b0 * m.gyro_d1[a] + b0 * m.gyro_d2[a]
            m.gyro_d2[a] = m.gyro_d1[a]
            m.gyro_d1[a] = d0
        m.gyro_started = 1
        # accelerometer (earth frame, gravity removed), for the vertical controller and the land detector
        alpha = lowpass_alpha(dt, 1.0)
        for a in range(3):
            acc = (velocity[i, a] - m.velocity[a]) / dt if m.sensors_started else 0.0
            m.accel[a] = acc
            m.velocity[a] = velocity[i, a]
            m.accel_lpf[a] += alpha * (acc - m.accel_lpf[a])
        m.sensors_started = 1
        if m.armed:
            m.armed_for_s += dt
        m.loop_accum += dt
        loop_dt = 1.0 / p.SCHED_LOOP_RATE
        if m.loop_accum < loop_dt - 1e-9:
            continue
        tick = m.loop_accum
        m.loop_accum = 0.0
        qt.from_rotation(R[i], q_body)
        rate_controller_run(p, m, tick)
        motors_output(p, m, tick)
        _flight_mode(p, m, q_body, -velocity[i, 2], -m.accel[2], -position[i, 2], tick)
        _land_detector(p, m, velocity[i, 2], tick)
        _learn_hover(p, m, q_body, velocity[i, 2], tick)
    for i in range(params.shape[0]):
        for j in range(params[i].motors):
            actuator[i, j] = memory[i].actuator[j]
