"""Internal forces (gcs.internal_forces): the law taken over where the links hang, the payload's wrench unchanged.

The held configurations here are built as a payload at rest whose links share its weight with some
internal force: the minimum-norm allocation plus a random null-space vector of P, its link directions
what a motion-capture sample of it would give."""

from __future__ import annotations

import numpy as np
import pytest

from gcs.control import ControlError, Controller
from gcs.internal_forces import InternalForceFade, matching_internal_forces, null_space_projector, smooth_fall
from gcs.trajectory import Hover
from protocol.geometry import so3_exp
from protocol.system import load_system

from .helpers import angles_deg

SYSTEM = load_system("lee2014_px4")
REFERENCE = Hover(position=(0.0, 0.0, -1.0)).at(0.0)


def held_configuration(seed: int, R0: np.ndarray = np.eye(3), scale_n: float = 3.0):
    """(internal forces (n, 3) payload frame, link directions (n, 3) NED) of a payload at rest with attitude R0."""
    weight = np.concatenate([R0.T @ np.array([0.0, 0.0, -SYSTEM.payload_mass * SYSTEM.gravity]), np.zeros(3)])
    internal = null_space_projector(SYSTEM) @ np.random.default_rng(seed).normal(0.0, scale_n, 3 * SYSTEM.n)
    mu = (np.linalg.pinv(SYSTEM.allocation) @ weight + internal).reshape(SYSTEM.n, 3)
    return internal.reshape(SYSTEM.n, 3), -(mu @ R0.T) / np.linalg.norm(mu, axis=1)[:, None]


def test_the_null_space_projector_is_one_and_exerts_no_wrench():
    n_proj = null_space_projector(SYSTEM)
    np.testing.assert_allclose(n_proj @ n_proj, n_proj, atol=1e-12)  # a projector
    np.testing.assert_allclose(SYSTEM.allocation @ n_proj, 0.0, atol=1e-12)  # onto the null space of P
    assert round(float(np.trace(n_proj))) == 3 * SYSTEM.n - 6  # of dimension 3n - 6


@pytest.mark.parametrize("seed", [0, 1, 2])
@pytest.mark.parametrize("backend", ["compiled", "numpy"])
def test_with_the_matching_internal_forces_the_law_wants_the_links_where_they_hang(seed, backend):
    R0 = so3_exp(np.array([0.0, 0.0, 0.4]))  # the payload turned, held at its heading (gcs.rejoin's Hover)
    reference = Hover(position=(0.0, 0.0, -1.0), yaw_rad=0.4).at(0.0)
    internal, q = held_configuration(seed, R0)
    controller = Controller(SYSTEM, backend=backend)
    state = controller.reference_state(reference).replace(q=q)
    np.testing.assert_allclose(state.R0, R0, atol=1e-12)
    found = matching_internal_forces(SYSTEM, R0, q)
    np.testing.assert_allclose(found, internal, atol=1e-9)  # the links' own share, recovered from directions alone
    without = controller.update(0.0, state, reference)
    matched = controller.update(0.0, state, reference, internal_forces=found)
    assert angles_deg(without.q_d, q).max() > 10.0  # the minimum-norm allocation wants them elsewhere
    assert angles_deg(matched.q_d, q).max() < 1e-5
    # the same wrench on the payload: only its sharing changed
    np.testing.assert_allclose(matched.F_d, without.F_d, atol=1e-12)
    np.testing.assert_allclose(matched.M_d, without.M_d, atol=1e-12)
    np.testing.assert_allclose(matched.mu_d.sum(axis=0), without.mu_d.sum(axis=0), atol=1e-9)


def test_with_the_payload_tilted_from_its_reference_the_law_asks_a_moment_and_the_links_move_a_little():
    R0 = so3_exp(np.array([0.05, -0.03, 0.0]))  # 3 degrees off level: its attitude loop asks to right it
    _, q = held_configuration(0, R0)
    controller = Controller(SYSTEM)
    state = controller.reference_state(REFERENCE).replace(R0=R0, q=q)
    matched = controller.update(0.0, state, REFERENCE, internal_forces=matching_internal_forces(SYSTEM, R0, q))
    assert angles_deg(matched.q_d, q).max() < 2.0  # measured 0.94 degrees; 12.7-44.7 without


def test_links_that_cannot_hold_the_payload_give_no_internal_forces():
    _, q = held_configuration(0)
    slack = q.copy()
    slack[1] = -slack[1]  # link 2 would push: a negative tension
    assert matching_internal_forces(SYSTEM, np.eye(3), slack) is None
    horizontal = q.copy()
    horizontal[:, 2] = 0.0  # nothing holds the weight up
    horizontal /= np.linalg.norm(horizontal, axis=1)[:, None]
    assert matching_internal_forces(SYSTEM, np.eye(3), horizontal) is None


@pytest.mark.parametrize("bad, message", [
    (np.tile([1.0, 0.0, 0.0], (3, 1)), "not in the null space"),  # 3 N along x on the payload
    (np.zeros((2, 3)), "shape"),
    (np.full((3, 3), np.nan), "finite"),
])
def test_forces_that_would_move_the_payload_or_are_malformed_are_refused(bad, message):
    state = Controller(SYSTEM).reference_state(REFERENCE)
    with pytest.raises(ControlError, match=message):
        Controller(SYSTEM).update(0.0, state, REFERENCE, internal_forces=bad)


def test_the_fade_holds_until_started_then_falls_smoothly_to_none():
    forces = np.arange(9.0).reshape(3, 3)
    fade = InternalForceFade(forces, duration_s=6.0)
    assert fade.at(100.0) is forces  # not started: held in full
    fade.start_s = 10.0
    np.testing.assert_array_equal(fade.at(9.0), forces)
    np.testing.assert_array_equal(fade.at(10.0), forces)
    np.testing.assert_allclose(fade.at(13.0), forces / 2)  # symmetric about its middle
    assert fade.at(16.0) is None
    # zero slope at both ends, monotonic between
    h = 1e-4
    assert abs(smooth_fall(h) - 1.0) < 1e-10 and abs(smooth_fall(1 - h)) < 1e-10
    samples = [smooth_fall(tau) for tau in np.linspace(0.0, 1.0, 101)]
    assert all(a >= b for a, b in zip(samples, samples[1:]))
