"""The optional integral action on the payload position (controller.k_i0, gcs/position_integral.py)."""

import numpy as np
import pytest

from gcs.position_integral import CLIP_M, INTEGRATE_WITHIN_M, LIMIT_M, PositionIntegral
from gcs.trajectory import figure_eight
from protocol.errors import SystemConfigError
from protocol.system import ControllerGains, load_system

GAINS = dict(k_x0=2.0, k_v0=2.8, k_R0=1.6, k_Omega0=0.8, k_q=4.0, k_omega=4.0)


def test_k_i0_is_optional_and_bounded_by_the_payload_loops_stability():
    assert load_system("lee2014").controller_gains.k_i0 == 0.0  # the paper's PD, unchanged
    assert ControllerGains(**GAINS, k_i0=0.45).k_i0 == 0.45
    with pytest.raises(SystemConfigError, match="k_x0 \\* k_v0 = 5.6"):
        ControllerGains(**GAINS, k_i0=5.6)  # Routh: s^3 + 2.8 s^2 + 2 s + 5.6 has roots on the axis
    with pytest.raises(SystemConfigError, match="controller.k_i0"):
        ControllerGains(**GAINS, k_i0=-0.1)
    with pytest.raises(SystemConfigError, match="controller.k_i0"):
        ControllerGains(**GAINS, k_i0=float("nan"))


def test_a_constant_small_error_is_integrated_into_a_shift_of_the_reference():
    integral = PositionIntegral(k_x0=2.0, k_i0=0.5)
    for _ in range(200):  # 1 s at 200 Hz
        integral.update(np.array([0.02, -0.01, 0.0]), 0.005)
    np.testing.assert_allclose(integral.shift, 0.25 * np.array([0.02, -0.01, 0.0]), rtol=1e-12)
    reference = figure_eight().at(3.0)
    shifted = integral.apply(reference)
    np.testing.assert_allclose(shifted.position, reference.position - integral.shift)
    np.testing.assert_allclose(shifted.position_jet[0], shifted.position)
    np.testing.assert_array_equal(shifted.position_jet[1:], reference.position_jet[1:])  # derivatives untouched
    np.testing.assert_array_equal(shifted.attitude, reference.attitude)


def test_large_errors_are_not_integrated_and_the_shift_is_clipped_and_limited():
    integral = PositionIntegral(k_x0=1.0, k_i0=1.0)
    integral.update(np.array([INTEGRATE_WITHIN_M * 1.01, 0.0, 0.0]), 1.0)  # a take-off transient: not integrated
    assert not integral.shift.any()
    integral.update(np.array([0.0, INTEGRATE_WITHIN_M * 0.9, 0.0]), 1.0)  # integrated at no more than CLIP_M
    np.testing.assert_allclose(integral.shift, [0.0, CLIP_M, 0.0])
    for _ in range(1000):
        integral.update(np.array([0.0, 0.0, 0.1]), 1.0)
    assert np.linalg.norm(integral.shift) == pytest.approx(LIMIT_M)


def test_without_k_i0_nothing_is_shifted():
    integral = PositionIntegral(k_x0=4.0, k_i0=0.0)
    assert not integral.active
    reference = figure_eight().at(1.0)
    assert integral.apply(reference) is reference


def test_k_i0_per_axis_integrates_only_the_axes_given():
    gains = ControllerGains(**GAINS, k_i0=(0.0, 0.0, 0.5))
    np.testing.assert_array_equal(gains.k_i0_axes, [0.0, 0.0, 0.5])
    np.testing.assert_array_equal(ControllerGains(**GAINS, k_i0=0.45).k_i0_axes, [0.45] * 3)
    with pytest.raises(SystemConfigError, match="k_x0 \\* k_v0 = 5.6"):
        ControllerGains(**GAINS, k_i0=(0.0, 6.0, 0.5))  # each axis is its own third-order loop
    with pytest.raises(SystemConfigError, match="one number or three"):
        ControllerGains(**GAINS, k_i0=(0.1, 0.2))
    integral = PositionIntegral(k_x0=2.0, k_i0=gains.k_i0)
    assert integral.active
    for _ in range(200):  # 1 s at 200 Hz
        integral.update(np.array([0.02, -0.01, 0.03]), 0.005)
    np.testing.assert_allclose(integral.shift, [0.0, 0.0, 0.25 * 0.03], rtol=1e-12)
    assert not PositionIntegral(k_x0=2.0, k_i0=(0.0, 0.0, 0.0)).active


def test_k_i0_per_axis_loads_from_a_system_description(tmp_path):
    from pathlib import Path

    text = (Path(__file__).resolve().parents[1] / "protocol" / "systems" / "lee2014.toml").read_text().replace("k_omega = 20.0", "k_omega = 20.0\nk_i0 = [0, 0, 0.3]")
    (tmp_path / "s.toml").write_text(text)
    assert load_system(str(tmp_path / "s.toml")).controller_gains.k_i0 == (0.0, 0.0, 0.3)
    (tmp_path / "bad.toml").write_text(text.replace("k_i0 = [0, 0, 0.3]", "k_i0 = [0, 0.3]"))
    with pytest.raises(SystemConfigError, match="controller.k_i0"):
        load_system(str(tmp_path / "bad.toml"))
