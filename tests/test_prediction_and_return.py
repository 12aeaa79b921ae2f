"""The ground controller's model-based pieces that only whole flights exercised before: the delay
predictor (gcs/predictor.py) against the in-process closed loop, the return to the stand
(gcs/trajectory.py ReturnToRest, Then) and the links rebuilt from the vehicles' positions
(gcs/inputs.py links_from_vehicles)."""

from __future__ import annotations

import dataclasses
from types import SimpleNamespace

import numpy as np
import pytest

from bench.closed_loop import paper_initial_state, simulate
from gcs.control import Controller
from gcs.inputs import links_from_vehicles
from gcs.predictor import PREDICTION_STEP_S, align_vehicles, predict
from gcs.trajectory import ReturnToRest, Then, figure_eight, yaw_of
from protocol.geometry import so3_exp
from protocol.state import vehicle_positions, vehicle_velocities
from protocol.system import load_system

SYSTEM = load_system("lee2014")
TRAJECTORY = figure_eight()
PERIOD = 0.005


def _truth(ctrl, start_t, horizon):
    """The state of ``start_t`` on the paper's flight, and the closed loop flown on from it for ``horizon``
    (simulate counts time from 0: the trajectory is shifted to match)."""
    first = simulate(SYSTEM, TRAJECTORY, paper_initial_state(SYSTEM), start_t, controller=ctrl).final_state
    return first, simulate(SYSTEM, _Shifted(start_t), first, horizon, controller=ctrl).final_state


class _Shifted:
    """The trajectory ``offset`` seconds on, its samples stamped with the shifted time."""

    def __init__(self, offset):
        self.offset = offset

    def at(self, t):
        return dataclasses.replace(TRAJECTORY.at(t + self.offset), t=t)


@pytest.mark.parametrize("horizon_ms", [5, 20, 60])
def test_the_prediction_lands_near_where_the_closed_loop_goes(horizon_ms):
    """From the in-flight state at 5 s, ``predict`` over 5, 20 and 60 ms against the closed loop flown
    there (compiled plant, ideal autopilot, commands every 5 ms): its payload position error is a
    tiny fraction of what holding the old state would cost (measured 2026-12-18: 7e-6 of it at 5 ms,
    2.6e-5 at 20 and 60 ms; asserted at 1e-4), and so are its links' (1e-4 to 7e-4 of the links'
    own turn meanwhile; asserted at 2e-3). In process: no timing, the same figures every run."""
    ctrl = Controller(SYSTEM, feedforward="closed_loop")
    start, truth = _truth(ctrl, 5.0, horizon_ms / 1e3)
    predicted = predict(ctrl, start, TRAJECTORY, 5.0, horizon_ms / 1e3)
    held_error = np.linalg.norm(start.x0 - truth.x0)
    predicted_error = np.linalg.norm(predicted.x0 - truth.x0)
    def angles(a, b):
        return np.arccos(np.clip(np.einsum("ij,ij->i", a, b), -1.0, 1.0))

    link_error, link_turn = angles(predicted.q, truth.q).max(), angles(start.q, truth.q).max()
    print(f"\n{horizon_ms} ms: payload held {held_error * 1e3:.3f} mm, predicted {predicted_error * 1e6:.3f} um; "
          f"links turned {link_turn * 1e3:.3f} mrad, predicted to {link_error * 1e6:.3f} urad")
    assert held_error > 1e-3  # the payload moves a millimetre or more meanwhile: the test can tell
    assert predicted_error < 1e-4 * held_error
    assert link_error < 2e-3 * link_turn


def test_a_long_horizon_is_taken_in_steps_and_no_horizon_is_the_state_itself():
    ctrl = Controller(SYSTEM, feedforward="closed_loop")
    state = simulate(SYSTEM, TRAJECTORY, paper_initial_state(SYSTEM), 2.0, controller=ctrl).final_state
    assert predict(ctrl, state, TRAJECTORY, 2.0, 0.0) is state
    horizon = 2.5 * PREDICTION_STEP_S  # three steps of 8.33 ms
    step = horizon / 3
    by_hand = state
    for k in range(3):
        by_hand = predict(ctrl, by_hand, TRAJECTORY, 2.0 + k * step, step)
    np.testing.assert_allclose(predict(ctrl, state, TRAJECTORY, 2.0, horizon).x0, by_hand.x0, rtol=0, atol=1e-15)


def test_vehicles_are_brought_forward_by_their_own_lag_along_their_rate():
    ctrl = Controller(SYSTEM, feedforward="closed_loop")
    state = simulate(SYSTEM, TRAJECTORY, paper_initial_state(SYSTEM), 1.0, controller=ctrl).final_state
    omega = np.array([[0.0, 0.0, 2.0], [1.0, 0.0, 0.0], [0.0, 0.5, 0.0]])
    state = state.replace(Omega=omega)
    aligned = align_vehicles(state, np.array([0.01, -0.02, 0.0]))
    np.testing.assert_allclose(aligned.R[0], state.R[0] @ so3_exp(np.array([0.0, 0.0, 0.02])), atol=1e-15)
    assert np.array_equal(aligned.R[1], state.R[1]) and np.array_equal(aligned.R[2], state.R[2])  # no negative lag
    assert align_vehicles(state, np.zeros(3)) is state


def test_the_return_to_rest_continues_the_trajectory_smoothly_and_stops_at_the_stand():
    """ReturnToRest from the figure-eight at 20 s: at the switch position, velocity and acceleration
    equal the figure-eight's (no jump in a command); at the end it is at the stand at rest, level,
    and stays there; Then switches at its time."""
    switch, stand, duration = 20.0, (1.0, 4.8, 0.0), 4.0
    start = TRAJECTORY.at(switch)
    back = ReturnToRest(start, stand, duration)
    at_switch = back.at(switch)
    for name in ("position", "velocity", "acceleration", "attitude", "angular_velocity"):
        np.testing.assert_allclose(getattr(at_switch, name), getattr(start, name), atol=1e-12, err_msg=name)
    for t in (switch + duration, switch + duration + 5.0):
        end = back.at(t)
        np.testing.assert_allclose(end.position, stand, atol=1e-12)
        assert np.abs(end.velocity).max() < 1e-12 and np.abs(end.acceleration).max() < 1e-12
        assert np.abs(end.angular_velocity).max() < 1e-12
        assert end.attitude[2, 2] == pytest.approx(1.0)  # level
    # speed along the way is finite and continuous: no step between neighbouring samples
    speeds = np.array([np.linalg.norm(back.at(switch + s).velocity) for s in np.linspace(0, duration, 401)])
    assert np.abs(np.diff(speeds)).max() < 0.05
    both = Then(TRAJECTORY, back, switch)
    assert np.array_equal(both.at(switch - 1.0).position, TRAJECTORY.at(switch - 1.0).position)
    assert np.array_equal(both.at(switch + 1.0).position, back.at(switch + 1.0).position)
    assert yaw_of(back.at(switch + duration).attitude) == pytest.approx(
        yaw_of(start.attitude) + start.angular_velocity[2] * duration / 2, abs=1e-9)


def test_links_are_rebuilt_exactly_from_the_vehicles_positions_and_velocities():
    """x_i = x0 + R0 rho_i - l_i q_i: given the payload and each vehicle's position and velocity, the
    link directions and their rates are the state's own (the path used when link samples are missing)."""
    ctrl = Controller(SYSTEM, feedforward="closed_loop")
    state = simulate(SYSTEM, TRAJECTORY, paper_initial_state(SYSTEM), 3.0, controller=ctrl).final_state
    positions = vehicle_positions(SYSTEM.attach, SYSTEM.link_length, state)
    velocities = vehicle_velocities(SYSTEM.attach, SYSTEM.link_length, state)
    payload = SimpleNamespace(x0=state.x0, v0=state.v0, R0=state.R0, Omega0=state.Omega0)
    q, omega = links_from_vehicles(SYSTEM, payload, positions, velocities)
    np.testing.assert_allclose(q, state.q, atol=1e-12)
    np.testing.assert_allclose(omega, state.omega, atol=1e-10)
    assert np.abs(np.einsum("ij,ij->i", omega, q)).max() < 1e-12  # rates normal to the links
