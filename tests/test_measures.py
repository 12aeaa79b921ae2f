"""The measures every threshold of the suite is computed with, against closed forms and cases
worked by hand: Psi_0 / Psi_i (``rotation_distance``), Psi_q (``direction_distance``), the RMS and
window of ``tracking_errors`` and the summary's last-10-s window (``final_window_errors``).

A wrong measure would let every flight test pass for the wrong reason (../shared/notes/test-review.md
"Biggest gaps"), so these are checked on their own.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from gcs.metrics import FlightLog, final_window_errors, tracking_errors
from protocol.geometry import direction_distance, rotation_distance, so3_exp


def _rotation(axis, angle):
    axis = np.asarray(axis, dtype=float)
    return so3_exp(angle * axis / np.linalg.norm(axis))


@pytest.mark.parametrize("angle", [0.0, 1e-4, 0.3, math.pi / 2, 2.0, math.pi])
@pytest.mark.parametrize("axis", [(1, 0, 0), (0, 0, 1), (1, -2, 0.5)])
def test_rotation_distance_is_two_minus_two_cos_of_the_angle_between(axis, angle):
    """1/2 ||R - R_d||_F^2 = tr(I - R_d^T R) = 2 (1 - cos theta), theta the angle of R_d^T R, for any
    R_d: 0 when equal, 2 a quarter turn apart, 4 (its largest) half a turn apart."""
    r_des = _rotation((0.3, 0.1, -1.0), 0.7)
    r = r_des @ _rotation(axis, angle)
    assert rotation_distance(r_des, r) == pytest.approx(2.0 * (1.0 - math.cos(angle)), abs=1e-14)
    assert rotation_distance(r, r_des) == pytest.approx(2.0 * (1.0 - math.cos(angle)), abs=1e-14)
    # and it is the Frobenius form it is named after
    assert rotation_distance(r_des, r) == pytest.approx(0.5 * np.sum((r - r_des) ** 2), abs=1e-14)


def test_rotation_distance_of_a_hand_computed_pair_and_along_leading_axes():
    """R_d = I, R = a quarter turn about z: R - I has entries -1, -1 on the diagonal's first two
    places and -1, +1 off it, so 1/2 ||R - I||^2 = 1/2 (1 + 1 + 1 + 1) = 2. Stacks (K, n, 3, 3) give
    (K, n)."""
    quarter = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    assert rotation_distance(np.eye(3), quarter) == 2.0
    stack_des = np.broadcast_to(np.eye(3), (4, 3, 3, 3))
    stack = np.broadcast_to(quarter, (4, 3, 3, 3))
    assert rotation_distance(stack_des, stack).shape == (4, 3)
    assert np.all(rotation_distance(stack_des, stack) == 2.0)


@pytest.mark.parametrize("angle", [0.0, 0.01, 1.0, math.pi / 2, math.pi])
def test_direction_distance_is_one_minus_cos_of_the_angle_between(angle):
    """1/2 ||q - q_d||^2 = 1 - cos theta for unit vectors: 1 at right angles, 2 opposite."""
    q_des = np.array([0.0, 0.0, 1.0])
    q = np.array([math.sin(angle), 0.0, math.cos(angle)])
    assert direction_distance(q_des, q) == pytest.approx(1.0 - math.cos(angle), abs=1e-15)
    assert direction_distance(np.tile(q_des, (5, 3, 1)), np.tile(q, (5, 3, 1))).shape == (5, 3)


def _log(t, dx, tension=None, r_tilt=0.0, q_tilt=0.0, vehicle_tilt=0.0):
    """A flight log of len(t) rows, 3 vehicles: payload off its reference by dx (K, 3); each attitude
    and link off its own by a fixed angle."""
    k, n = len(t), 3
    x0_des = np.column_stack([np.sin(t), np.cos(t), -np.ones(k)])
    eye = np.broadcast_to(np.eye(3), (k, 3, 3)).copy()
    q_des = np.broadcast_to([0.0, 0.0, 1.0], (k, n, 3)).copy()
    q = np.broadcast_to([math.sin(q_tilt), 0.0, math.cos(q_tilt)], (k, n, 3)).copy()
    return FlightLog(
        t=np.asarray(t, dtype=float), x0=x0_des + dx, x0_des=x0_des, R0=eye @ _rotation((0, 1, 0), r_tilt), R0_des=eye,
        q=q, q_des=q_des, R=np.broadcast_to(_rotation((1, 0, 0), vehicle_tilt), (k, n, 3, 3)).copy(),
        R_des=np.broadcast_to(np.eye(3), (k, n, 3, 3)).copy(), thrust=np.full((k, n), 5.0), moment=None,
        tension=np.full((k, n), 3.0) if tension is None else tension)


def test_tracking_errors_of_a_hand_worked_log():
    """Errors of 3, 4 and 12 cm at t = 1, 2, 3 s (each along one axis or two): RMS sqrt((9 + 16 + 144)/3)
    = 7.505... cm, max 12 cm; the angles give Psi exactly as the closed forms above; the window is
    inclusive at both ends and nothing outside it counts."""
    t = np.array([0.0, 1.0, 2.0, 3.0, 4.0])
    dx = np.array([[5.0, 0, 0], [0.03, 0, 0], [0, 0.04, 0], [0.0, 0.12 * 0.6, 0.12 * 0.8], [7.0, 0, 0]])
    tension = np.full((5, 3), 3.0)
    tension[0, 1], tension[2, 2], tension[4, 0] = -9.0, 0.25, -9.0
    log = _log(t, dx, tension, r_tilt=0.1, q_tilt=0.2, vehicle_tilt=0.05)
    errors = tracking_errors(log, 1.0, 3.0)
    assert errors.payload_position_rms_m == pytest.approx(math.sqrt((0.03**2 + 0.04**2 + 0.12**2) / 3), rel=1e-12)
    assert errors.payload_position_max_m == pytest.approx(0.12, rel=1e-12)
    assert errors.payload_attitude_error_max == pytest.approx(2 * (1 - math.cos(0.1)), rel=1e-9)
    assert errors.link_direction_error_max == pytest.approx(1 - math.cos(0.2), rel=1e-9)
    assert errors.vehicle_attitude_error_max == pytest.approx(2 * (1 - math.cos(0.05)), rel=1e-9)
    assert errors.vehicle_attitude_error_rms_rad == pytest.approx(0.05, rel=1e-9)
    assert errors.min_tension_n == 0.25
    assert errors.window_s == (1.0, 3.0)
    # the whole log: the 5 m and 7 m rows and the -9 N tensions count now
    whole = tracking_errors(log, 0.0)
    assert whole.payload_position_max_m == pytest.approx(7.0) and whole.min_tension_n == -9.0
    assert whole.window_s == (0.0, 4.0)
    with pytest.raises(ValueError, match=r"no samples in \[4.5, 5.0\] s"):
        tracking_errors(log, 4.5, 5.0)


def test_the_vehicle_attitude_rms_is_over_every_vehicle_and_sample_of_the_angle():
    """Vehicle i (1, 2, 3) off its command by i * 0.01 rad at t = 0 and by 0.1 rad (vehicle 1, about
    another axis) or nothing at t = 1: RMS sqrt((0.01^2 + 0.02^2 + 0.03^2 + 0.1^2) / 6) = 0.04301... rad;
    the window [1, 1] only sqrt(0.1^2 / 3). Commands that are not the identity count the same."""
    t = np.array([0.0, 1.0])
    log = _log(t, np.zeros((2, 3)), None, r_tilt=0.0, q_tilt=0.0, vehicle_tilt=0.0)
    command = _rotation((0.2, -1.0, 0.4), 0.9)
    log.R_des[:] = command
    for i in range(3):
        log.R[0, i] = command @ _rotation((1, 0, 0), 0.01 * (i + 1))
        log.R[1, i] = command
    log.R[1, 0] = command @ _rotation((0, 1, 1), 0.1)
    both = tracking_errors(log, 0.0, 1.0).vehicle_attitude_error_rms_rad
    assert both == pytest.approx(math.sqrt((0.01**2 + 0.02**2 + 0.03**2 + 0.1**2) / 6), rel=1e-7)
    assert tracking_errors(log, 1.0, 1.0).vehicle_attitude_error_rms_rad == pytest.approx(0.1 / math.sqrt(3), rel=1e-7)


def test_the_summary_judges_the_trajectorys_last_ten_seconds_only_when_flown_to_its_end():
    t = np.arange(0.0, 20.0 + 1e-9, 0.005)
    dx = np.zeros((len(t), 3))
    dx[t < 10.0 - 1e-9, 0] = 1.0  # a metre off before the window: not counted
    dx[t >= 10.0 - 1e-9, 2] = 0.002
    log = _log(t, dx)
    errors = final_window_errors(log, 20.0)
    assert errors["window_s"] == (10.0, 20.0)
    assert errors["payload_position_rms_m"] == pytest.approx(0.002, rel=1e-12)
    short = _log(t[t <= 15.0], dx[t <= 15.0])
    assert final_window_errors(short, 20.0) == {}  # ended at 15 s: not judged on part of the window
    assert final_window_errors(_log(t[:401], dx[:401]), 2.0)["window_s"] == (0.0, 2.0)  # shorter than 10 s
