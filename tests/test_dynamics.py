"""Layer 1 and 2: invariants of the plant model and an independent cross-check."""

import numpy as np
import pytest

from protocol.system import load_system
from sitl_plant.dynamics import accelerations, mechanical_energy
from sitl_plant.integrator import CompiledPlant, step

from .helpers import newton_euler_accelerations, random_state


@pytest.fixture(scope="module")
def system():
    return load_system("lee2014")


@pytest.mark.parametrize("seed", range(20))
def test_reduced_equations_match_newton_euler(system, seed):
    rng = np.random.default_rng(seed)
    state = random_state(system, rng, speed=2.0)
    thrust = rng.uniform(0, 30, size=system.n)
    moment = rng.normal(size=(system.n, 3))
    ours = accelerations(system, state, thrust, moment)
    ref = newton_euler_accelerations(system, state, thrust, moment)
    for name in ("payload_accel", "payload_angular_accel", "link_angular_accel", "vehicle_angular_accel", "tension"):
        np.testing.assert_allclose(getattr(ours, name), ref[name], rtol=1e-9, atol=1e-9, err_msg=name)


def test_newton_euler_agrees_for_six_vehicles():
    from protocol.system import system_from_dict
    import tomllib
    from importlib import resources

    doc = tomllib.loads((resources.files("protocol.systems") / "lee2014.toml").read_text())
    angles = np.linspace(0, 2 * np.pi, 7)[:-1]
    doc["vehicle"] = [{"id": i + 1, "attach_m": [0.5 * np.cos(a), 0.4 * np.sin(a), -0.1 * (i % 2)]}
                      for i, a in enumerate(angles)]
    system6 = system_from_dict(doc)
    rng = np.random.default_rng(7)
    state = random_state(system6, rng)
    thrust = rng.uniform(0, 20, size=6)
    moment = rng.normal(size=(6, 3))
    ours = accelerations(system6, state, thrust, moment)
    ref = newton_euler_accelerations(system6, state, thrust, moment)
    np.testing.assert_allclose(ours.payload_accel, ref["payload_accel"], rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(ours.link_angular_accel, ref["link_angular_accel"], rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(ours.tension, ref["tension"], rtol=1e-9, atol=1e-9)


def _free_flight(system, state, steps, dt, stepper=step):
    zero_f = np.zeros(system.n)
    zero_m = np.zeros((system.n, 3))
    energies = [mechanical_energy(system, state)]
    for _ in range(steps):
        state = stepper(system, state, zero_f, zero_m, dt)
        energies.append(mechanical_energy(system, state))
    return state, np.array(energies)


@pytest.fixture(params=["numpy", "compiled"])
def stepper(request, system):
    """The integrator's step: the numpy reference, or the compiled plant the server flies.

    ``stepper.long_steps``: how many 1 ms steps the long-run invariants take. 10 s for the compiled
    plant; 2 s for the numpy reference, which is 100 times slower per step and is held to the
    compiled step to 1e-13 by test_compiled_plant_matches_the_numpy_reference.
    """
    if request.param == "numpy":
        def numpy_step(*args):
            return step(*args)
        numpy_step.long_steps = 2_000
        return numpy_step
    plants = {}

    def compiled_step(sys_, *args):
        return plants.setdefault(id(sys_), CompiledPlant(sys_)).step(*args)
    compiled_step.long_steps = 10_000
    return compiled_step


def test_energy_conserved_with_zero_thrust(system, stepper):
    """10 s (2 s for the numpy reference) at 1 kHz of a tumbling, falling system: relative energy drift < 1e-6."""
    state = random_state(system, np.random.default_rng(3), speed=1.0)
    _, energies = _free_flight(system, state, stepper.long_steps, 1e-3, stepper)
    # Normalize by the largest energy term in play (the fall makes kinetic energy grow).
    scale = max(abs(energies).max(), 1.0)
    drift = abs(energies - energies[0]).max() / scale
    assert drift < 1e-6, drift


def test_energy_conserved_without_gravity(stepper):
    """With g tiny the energy is the internal kinetic energy only: a sharper test of the scheme."""
    import dataclasses
    base = load_system("lee2014")
    system = dataclasses.replace(base, gravity=1e-12)
    state = random_state(system, np.random.default_rng(5), speed=1.0)
    _, energies = _free_flight(system, state, stepper.long_steps, 1e-3, stepper)
    drift = abs(energies - energies[0]).max() / abs(energies[0])
    assert drift < 1e-6, drift


def test_constraints_hold_after_many_steps(system, stepper):
    rng = np.random.default_rng(11)
    state = random_state(system, rng, speed=1.5)
    thrust = np.full(system.n, 12.0)
    moment = 0.01 * rng.normal(size=(system.n, 3))
    for _ in range(stepper.long_steps):
        state = stepper(system, state, thrust, moment, 1e-3)
    eye = np.eye(3)
    assert np.abs(np.linalg.norm(state.q, axis=1) - 1).max() < 1e-9
    assert np.abs(state.R0.T @ state.R0 - eye).max() < 1e-9
    assert np.abs(np.swapaxes(state.R, 1, 2) @ state.R - eye).max() < 1e-9
    assert np.abs(np.einsum("ij,ij->i", state.q, state.omega)).max() < 1e-9


def test_integrator_is_fourth_order(system, stepper):
    """Halving the step divides the error by about 16."""
    rng = np.random.default_rng(2)
    state0 = random_state(system, rng, speed=2.0)
    thrust = np.full(system.n, 10.0)
    moment = 0.05 * rng.normal(size=(system.n, 3))

    def run(dt, t_end=0.2):
        s = state0
        for _ in range(int(round(t_end / dt))):
            s = stepper(system, s, thrust, moment, dt)
        return np.concatenate([s.x0, s.R0.ravel(), s.q.ravel(), s.omega.ravel(), s.R.ravel()])

    ref = run(0.2 / 1600)
    e1 = np.abs(run(0.2 / 50) - ref).max()
    e2 = np.abs(run(0.2 / 100) - ref).max()
    assert 12 < e1 / e2 < 20, e1 / e2


@pytest.mark.parametrize("n", [3, 7])
def test_compiled_plant_matches_the_numpy_reference(n):
    """sitl_plant.plant_kernel is the same model and RKMK4 step as dynamics/integrator, to rounding."""
    from bench.systems import ring_system

    system = load_system("lee2014") if n == 3 else ring_system(n)
    plant = CompiledPlant(system)
    rng = np.random.default_rng(70 + n)
    for _ in range(5):
        state = random_state(system, rng, speed=1.5)
        thrust = rng.uniform(0, 30, n)
        moment = rng.normal(size=(n, 3))
        a, b = accelerations(system, state, thrust, moment), plant.accelerations(state, thrust, moment)
        for name in ("payload_accel", "payload_angular_accel", "link_angular_accel", "vehicle_angular_accel",
                     "tension"):
            np.testing.assert_allclose(getattr(b, name), getattr(a, name), rtol=0, atol=1e-11, err_msg=name)
        a, b = step(system, state, thrust, moment, 2e-3), plant.step(state, thrust, moment, 2e-3)
        for name in ("x0", "v0", "R0", "Omega0", "q", "omega", "R", "Omega"):
            np.testing.assert_allclose(getattr(b, name), getattr(a, name), rtol=0, atol=1e-13, err_msg=name)


def test_compiled_plant_rejects_non_finite_input(system):
    from protocol.errors import StateError

    plant = CompiledPlant(system)
    state = random_state(system, np.random.default_rng(9))
    with pytest.raises(StateError, match="non-finite"):
        plant.step(state, np.array([np.nan, 1.0, 1.0]), np.zeros((3, 3)), 1e-3)
    with pytest.raises(ValueError, match="dt"):
        plant.step(state, np.ones(3), np.zeros((3, 3)), float("nan"))


@pytest.mark.parametrize("seed", range(5))
def test_vehicle_accelerations_match_newton_euler(system, seed):
    """What a firmware's accelerometer is given (sitl_plant.firmware): each vehicle's acceleration."""
    rng = np.random.default_rng(100 + seed)
    state = random_state(system, rng, speed=2.0)
    thrust = rng.uniform(0, 30, size=system.n)
    moment = rng.normal(size=(system.n, 3))
    ours = CompiledPlant(system).vehicle_accelerations(state, thrust, moment)
    ref = newton_euler_accelerations(system, state, thrust, moment)["vehicle_accel"]
    np.testing.assert_allclose(ours, ref, rtol=1e-9, atol=1e-9)
