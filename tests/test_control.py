"""Layer 2: the controller's claims checked against the plant model."""

import dataclasses

import numpy as np
import pytest

from bench.naive_controller import PerVehicleController
from gcs import taylor
from gcs.control import Controller, ControlError
from gcs.trajectory import Hover, PointToPoint, figure_eight
from protocol.geometry import E3, cross, project_tangent, so3_exp
from protocol.state import SystemState
from protocol.system import load_system
from sitl_plant.dynamics import accelerations

from .helpers import random_state


@pytest.fixture(scope="module")
def system():
    return load_system("lee2014")


def _simplified(system, state, cmd):
    """The paper's simplified model: each vehicle's thrust vector is exactly u_i."""
    on_command = state.replace(R=cmd.attitude)
    return on_command, accelerations(system, on_command, np.linalg.norm(cmd.force, axis=1), np.zeros((system.n, 3)))


@pytest.mark.parametrize("seed", range(5))
def test_links_at_q_d_deliver_exactly_F_d_and_M_d(system, seed):
    rng = np.random.default_rng(seed)
    ctrl = Controller(system)
    ref = figure_eight().at(rng.uniform(0, 20))
    state = random_state(system, rng, speed=0.5)
    q_d = ctrl.update(0.0, state, ref).q_d  # q_d depends on the payload only
    state = state.replace(q=q_d, omega=project_tangent(q_d, state.omega))
    cmd = ctrl.update(0.0, state, ref)
    np.testing.assert_allclose(cmd.q_d, state.q, atol=1e-12)
    _, acc = _simplified(system, state, cmd)
    J0 = system.payload_inertia
    np.testing.assert_allclose(system.payload_mass * (acc.payload_accel - system.gravity * E3), cmd.F_d, atol=1e-9)
    wrench = J0 @ acc.payload_angular_accel + cross(state.Omega0, J0 @ state.Omega0)
    np.testing.assert_allclose(wrench, cmd.M_d, atol=1e-9)
    np.testing.assert_allclose(acc.tension, cmd.tension_d, atol=1e-9)


@pytest.mark.parametrize("seed", range(5))
def test_link_error_dynamics_are_the_papers(system, seed):
    """Under the simplified model, domega_i/dt = -k_q e_q - k_omega e_omega - (q.w_d) dq - hat(q)^2 dw_d (dotwif)."""
    rng = np.random.default_rng(100 + seed)
    ctrl = Controller(system)
    state = random_state(system, rng, speed=0.5)
    cmd = ctrl.update(0.0, state, figure_eight().at(3.0))
    _, acc = _simplified(system, state, cmd)
    # omega_d_dot is not part of Commands; recover it from the jets to rebuild the right-hand side.
    _, _, mu_jet = ctrl.desired_link_jets(state, figure_eight().at(3.0), 3)
    qd = -taylor.normalize(mu_jet)
    wd = cross(qd[0], qd[1])
    wd_dot = cross(qd[0], 2 * qd[2])
    np.testing.assert_allclose(cmd.omega_d, wd, atol=1e-12)
    k = system.controller_gains
    q, w = state.q, state.omega
    e_q = cross(cmd.q_d, q)
    e_w = w - project_tangent(q, wd)
    qwd = np.einsum("ij,ij->i", q, wd)[:, None]
    expected = -k.k_q * e_q - k.k_omega * e_w - qwd * cross(w, q) + project_tangent(q, wd_dot)
    np.testing.assert_allclose(acc.link_angular_accel, expected, atol=1e-9)


def _flow_displace(system, state, acc, h):
    """Move ``state`` by ``h`` along its velocity (first order; central differences cancel the rest)."""
    return SystemState(
        x0=state.x0 + h * state.v0, v0=state.v0 + h * acc.payload_accel,
        R0=state.R0 @ so3_exp(h * state.Omega0), Omega0=state.Omega0 + h * acc.payload_angular_accel,
        q=np.einsum("nab,nb->na", so3_exp(h * state.omega), state.q),
        omega=state.omega + h * acc.link_angular_accel, R=state.R, Omega=state.Omega,
    )


@pytest.mark.parametrize("seed", range(4))
def test_closed_loop_derivatives_of_the_desired_link_forces_are_exact(system, seed):
    """The jets of mu_id equal central differences along the closed-loop flow (simplified model)."""
    rng = np.random.default_rng(200 + seed)
    ctrl = Controller(system)
    traj = figure_eight()
    t = rng.uniform(0, 20)
    state = random_state(system, rng, speed=0.5)
    cmd = ctrl.update(t, state, traj.at(t))
    on_cmd, acc = _simplified(system, state, cmd)
    _, _, jet = ctrl.desired_link_jets(state, traj.at(t), 3)
    h = 1e-5

    def mu_jet_at(sign):
        s = _flow_displace(system, state, acc, sign * h)
        return ctrl.desired_link_jets(s, traj.at(t + sign * h), 3)[2]

    plus, minus = mu_jet_at(+1), mu_jet_at(-1)
    first = (plus[0] - minus[0]) / (2 * h)
    second = (plus[1] - minus[1]) / (2 * h)  # derivative of the first-derivative jet
    np.testing.assert_allclose(jet[1], first, rtol=1e-6, atol=1e-6 * np.abs(jet[1]).max())
    np.testing.assert_allclose(2 * jet[2], second, rtol=1e-5, atol=1e-5 * np.abs(jet[2]).max())


def test_reference_feedforward_matches_finite_differences(system):
    ctrl = Controller(system)
    traj = figure_eight()
    t, h = 4.2, 1e-5
    ff = ctrl.link_feedforward(traj.at(t))
    qp, qm = ctrl.link_feedforward(traj.at(t + h)), ctrl.link_feedforward(traj.at(t - h))
    q_dot = (qp.q_d - qm.q_d) / (2 * h)
    np.testing.assert_allclose(ff.omega_d, cross(ff.q_d, q_dot), atol=1e-8)
    np.testing.assert_allclose(ff.omega_d_dot, (qp.omega_d - qm.omega_d) / (2 * h), atol=1e-6)
    r_dot = (qp.attitude - qm.attitude) / (2 * h)
    rate = np.einsum("nba,nbc->nac", ff.attitude, r_dot)
    np.testing.assert_allclose(ff.body_rate, np.stack([rate[:, 2, 1], rate[:, 0, 2], rate[:, 1, 0]], -1), atol=1e-7)


@pytest.mark.parametrize("seed", range(3))
def test_vectorized_controller_matches_per_vehicle_loop(system, seed):
    rng = np.random.default_rng(300 + seed)
    state = random_state(system, rng, speed=0.5)
    ref = figure_eight().at(rng.uniform(0, 20))
    cmd = Controller(system).update(0.0, state, ref)
    attitude, body_rate, thrust = PerVehicleController(system).update(0.0, state, ref)
    np.testing.assert_allclose(cmd.attitude, attitude, atol=1e-12)
    np.testing.assert_allclose(cmd.body_rate, body_rate, atol=1e-12)
    np.testing.assert_allclose(cmd.thrust, thrust, atol=1e-10)


def test_hover_equilibrium_stays_put(system):
    """An exact hover (links along the allocated forces, thrust balancing weight) does not move."""
    from sitl_plant.integrator import step

    ctrl = Controller(system)
    x_hover = np.array([0.3, -0.2, -2.0])
    ref = Hover(position=tuple(x_hover)).at(0.0)
    level = SystemState(x0=x_hover, v0=np.zeros(3), R0=np.eye(3), Omega0=np.zeros(3),
                        q=np.tile(E3, (3, 1)), omega=np.zeros((3, 3)),
                        R=np.tile(np.eye(3), (3, 1, 1)), Omega=np.zeros((3, 3)))
    mu = ctrl.update(0.0, level, ref).mu_d
    q = -mu / np.linalg.norm(mu, axis=1, keepdims=True)
    u = mu - system.vehicle_mass[:, None] * system.gravity * E3  # vehicle statics: u_i = mu_i - m_i g e3
    b3 = -u / np.linalg.norm(u, axis=1, keepdims=True)
    b2 = cross(b3, np.tile([1.0, 0, 0], (3, 1)))
    b2 /= np.linalg.norm(b2, axis=1, keepdims=True)
    R = np.stack([cross(b2, b3), b2, b3], axis=-1)
    state = level.replace(q=q, R=R)
    thrust = np.linalg.norm(u, axis=1)
    acc = accelerations(system, state, thrust, np.zeros((3, 3)))
    assert np.abs(acc.payload_accel).max() < 1e-12
    assert np.abs(acc.link_angular_accel).max() < 1e-12
    np.testing.assert_allclose(acc.tension, np.linalg.norm(mu, axis=1), rtol=1e-12)
    for _ in range(2000):
        state = step(system, state, thrust, np.zeros((3, 3)), 1e-3)
    assert np.abs(state.x0 - x_hover).max() < 1e-9
    assert np.abs(state.q - q).max() < 1e-9


def test_thrust_saturation_and_slack_tension_are_reported(system):
    weak = dataclasses.replace(system, max_thrust=np.full(3, 5.0))
    cmd = Controller(weak).update(0.0, random_state(weak, np.random.default_rng(0)), Hover().at(0.0))
    assert cmd.thrust_saturated.all()
    assert np.all(cmd.thrust == 5.0)
    assert np.all(cmd.thrust_demand > 5.0)
    # A link pointing away from the desired force carries no commanded tension.
    state = random_state(system, np.random.default_rng(1)).replace(q=np.tile(-E3, (3, 1)), omega=np.zeros((3, 3)))
    cmd = Controller(system).update(0.0, state, Hover().at(0.0))
    assert cmd.tension_not_positive.all()
    assert np.all(cmd.tension_d <= 0)


def test_degenerate_command_raises_a_control_error(system):
    state = random_state(system, np.random.default_rng(0))
    ctrl = Controller(system)
    bad_b1 = dataclasses.replace(system, yaw_reference=np.tile(E3, (3, 1)))
    from protocol.state import resting_state
    with pytest.raises(ControlError, match="yaw reference"):  # thrust straight up, nose reference straight down
        Controller(bad_b1).update(0.0, resting_state(3, x0=(0, 0, -1)), Hover(position=(0, 0, -1)).at(0.0))
    with pytest.raises(ValueError, match="feedforward"):
        Controller(system, feedforward="finite-difference")
    cmd = ctrl.update(0.0, state, Hover().at(0.0))  # and a valid one gives a command for every vehicle
    assert cmd.thrust.shape == (3,) and np.all(np.isfinite(cmd.thrust)) and np.all(np.isfinite(cmd.attitude))


def test_point_to_point_is_smooth_and_arrives():
    move = PointToPoint(start=(0, 0, -1), end=(2, -1, -3), duration_s=4.0, t_start=1.0)
    np.testing.assert_allclose(move.at(0.0).position, [0, 0, -1])
    np.testing.assert_allclose(move.at(5.0).position, [2, -1, -3])
    for t in (1.0, 5.0):  # velocity, acceleration, jerk and snap vanish at both ends
        np.testing.assert_allclose(move.at(t).position_jet[1:5], 0.0, atol=1e-12)
    mid = move.at(3.0)
    h = 1e-5
    np.testing.assert_allclose(mid.velocity, (move.at(3 + h).position - move.at(3 - h).position) / (2 * h), atol=1e-8)


def _assert_same_commands(a, b):
    for field in dataclasses.fields(a):
        x, y = getattr(a, field.name), getattr(b, field.name)
        for xx, yy in zip(x, y) if isinstance(x, tuple) else [(x, y)]:
            np.testing.assert_allclose(xx, yy, rtol=0, atol=1e-11, err_msg=field.name)


@pytest.mark.parametrize("n", [3, 7])
@pytest.mark.parametrize("feedforward", ["closed_loop", "reference", "zero"])
def test_compiled_law_matches_the_numpy_reference(n, feedforward):
    """gcs.control_kernel is the same law as Controller's numpy methods, to rounding, on random states."""
    from bench.systems import ring_system

    system = load_system("lee2014") if n == 3 else ring_system(n)
    compiled = Controller(system, feedforward=feedforward)
    reference = Controller(system, feedforward=feedforward, backend="numpy")
    rng = np.random.default_rng(400 + n)
    trajectory = figure_eight()
    for _ in range(5):
        state = random_state(system, rng, speed=0.5)
        ref = trajectory.at(rng.uniform(0, 20))
        _assert_same_commands(compiled.update(1.0, state, ref), reference.update(1.0, state, ref))
        ff_c, ff_n = compiled.link_feedforward(ref), reference.link_feedforward(ref)
        _assert_same_commands(ff_c, ff_n)
        # A feed-forward computed ahead of time gives the same commands.
        _assert_same_commands(compiled.update(1.0, state, ref, ff_n), reference.update(1.0, state, ref, ff_n))
        # and so does the allocation without a lost vehicle
        lost_c, lost_n = compiled.degraded([1]), reference.degraded([1])
        _assert_same_commands(lost_c.update(1.0, state, ref), lost_n.update(1.0, state, ref))


def test_compiled_law_reports_bad_input_like_the_numpy_reference(system):
    from protocol.state import resting_state

    state = random_state(system, np.random.default_rng(5))
    nan_state = SystemState.unchecked(np.array([np.nan, 0.0, 0.0]), state.v0, state.R0, state.Omega0,
                                      state.q, state.omega, state.R, state.Omega)
    bad_b1 = dataclasses.replace(system, yaw_reference=np.tile(E3, (3, 1)))
    hover = Hover(position=(0, 0, -1)).at(0.0)
    for backend in ("compiled", "numpy"):
        with pytest.raises(ControlError, match="non-finite"):
            Controller(system, backend=backend).update(0.0, nan_state, Hover().at(0.0))
        with pytest.raises(ControlError, match="yaw reference"):
            Controller(bad_b1, backend=backend).update(0.0, resting_state(3, x0=(0, 0, -1)), hover)
    with pytest.raises(ValueError, match="backend"):
        Controller(system, backend="fortran")


@pytest.mark.parametrize("n, lost, full_rank", [(6, [2], True), (3, [1], False)])
def test_degraded_allocation_spends_the_wrench_on_the_vehicles_left(n, lost, full_rank):
    """Lost links carry their assumed force; the rest make up F_d, M_d, exactly when rank(P) of
    the rest is 6, in the least-squares sense when it is not (the residual is what they cannot make)."""
    from bench.systems import ring_system
    from protocol.system import allocation_rank

    system = load_system("lee2014") if n == 3 else ring_system(n)
    keep = [i for i in range(n) if i not in lost]
    assert (allocation_rank(system.attach[keep]) == 6) == full_rank
    rng = np.random.default_rng(90 + n)
    for backend in ("compiled", "numpy"):
        ctrl = Controller(system, backend=backend).degraded(lost)
        given = rng.normal(size=(len(lost), 3))
        state = random_state(system, rng, speed=0.3)
        cmd = ctrl.update(0.0, state, figure_eight().at(2.0), lost_link_forces=given)
        mu_body = cmd.mu_d @ state.R0  # R0^T mu_d, per link
        np.testing.assert_allclose(mu_body[lost], given, atol=1e-12)
        default = ctrl.update(0.0, state, figure_eight().at(2.0)).mu_d @ state.R0
        np.testing.assert_allclose(default[lost], ctrl.lost_link_forces(), atol=1e-12)
        wanted = np.concatenate([state.R0.T @ cmd.F_d, cmd.M_d])
        residual = wanted - system.allocation @ mu_body.ravel()
        columns = np.concatenate([np.arange(3 * i, 3 * i + 3) for i in keep])
        np.testing.assert_allclose(system.allocation[:, columns].T @ residual, 0.0, atol=1e-10)
        if full_rank:
            np.testing.assert_allclose(residual, 0.0, atol=1e-10)
        else:
            assert np.linalg.norm(residual) > 1e-3  # a random state asks for what two vehicles cannot give
    with pytest.raises(ValueError, match="lost"):
        Controller(system).degraded([n])
    with pytest.raises(ControlError, match="lost_link_forces"):
        Controller(system).degraded(lost).update(0.0, state, Hover().at(0.0), lost_link_forces=np.full((1, 3), np.nan))


def test_link_gains_per_autopilot_profile_give_each_vehicle_its_own_link_loop(system):
    """ControllerGains.link_gains: a vehicle flown by a profile listed takes that profile's k_q, k_omega
    (a mixed fleet's ArduCopter its 9, 6, its PX4 4, 4); the rest the table's own. Each link's error
    dynamics are then the paper's with its own gains, in the compiled law as in the numpy one."""
    gains = dataclasses.replace(system.controller_gains, link_gains=(("ardupilot", 9.0, 6.0), ("px4", 4.0, 3.0)))
    mixed = dataclasses.replace(system.with_autopilots(("ideal", "ardupilot", "px4")), controller_gains=gains)
    ctrl = Controller(mixed)
    k = system.controller_gains
    np.testing.assert_array_equal(ctrl.k_q, [k.k_q, 9.0, 4.0])
    np.testing.assert_array_equal(ctrl.k_omega, [k.k_omega, 6.0, 3.0])
    rng = np.random.default_rng(7)
    state = random_state(mixed, rng, speed=0.5)
    ref = figure_eight().at(3.0)
    cmd = ctrl.update(0.0, state, ref)
    _assert_same_commands(cmd, Controller(mixed, backend="numpy").update(0.0, state, ref))
    _, acc = _simplified(mixed, state, cmd)
    _, _, mu_jet = ctrl.desired_link_jets(state, ref, 3)
    qd = -taylor.normalize(mu_jet)
    wd, wd_dot = cross(qd[0], qd[1]), cross(qd[0], 2 * qd[2])
    q, w = state.q, state.omega
    qwd = np.einsum("ij,ij->i", q, wd)[:, None]
    expected = (-ctrl.k_q[:, None] * cross(cmd.q_d, q) - ctrl.k_omega[:, None] * (w - project_tangent(q, wd))
                - qwd * cross(w, q) + project_tangent(q, wd_dot))
    np.testing.assert_allclose(acc.link_angular_accel, expected, atol=1e-9)
    # The same fleet on one gain set would command other link accelerations for vehicles 2 and 3 only.
    plain = Controller(system.with_autopilots(("ideal", "ardupilot", "px4"))).update(0.0, state, ref)
    np.testing.assert_allclose(plain.thrust[0], cmd.thrust[0], rtol=0, atol=1e-12)
    assert np.abs(plain.thrust[1:] - cmd.thrust[1:]).max() > 1e-6
