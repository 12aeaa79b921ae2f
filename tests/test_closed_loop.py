"""Layer 3: the paper's example in closed loop (plant 1 kHz, controller 200 Hz, zero-order hold)."""

from concurrent.futures import ProcessPoolExecutor
import multiprocessing

import numpy as np
import pytest

from bench.closed_loop import paper_initial_state, perturbed_start, simulate
from gcs.metrics import tracking_errors
from gcs.trajectory import figure_eight
from protocol.system import load_system

PERTURBED_STARTS = 20


@pytest.fixture(scope="module")
def paper_run():
    system = load_system("lee2014")
    return simulate(system, figure_eight(), paper_initial_state(system), 20.0)


# Measured in process (2026-12-18), RMS and maxima over [10, 20] s: the regression thresholds below
# are three times these, the README targets beside them 15 to 6000 times looser.
PAPER_MEASURED = dict(payload_position_rms_m=1.361e-4, payload_attitude_error_max=1.320e-7,
                      link_direction_error_max=1.655e-8, vehicle_attitude_error_max=9.886e-7)


def test_paper_example_meets_the_tracking_thresholds(paper_run):
    e = tracking_errors(paper_run.log, 10.0, 20.0)
    assert e.payload_position_rms_m <= 2e-3, e
    assert e.payload_attitude_error_max <= 1e-5, e
    assert e.link_direction_error_max <= 1e-4, e
    assert e.vehicle_attitude_error_max <= 1e-3, e
    for name, measured in PAPER_MEASURED.items():  # and no regression hides under the targets
        assert getattr(e, name) <= 3 * measured, (name, getattr(e, name), measured)


def test_paper_example_tensions_positive_after_two_seconds(paper_run):
    log = paper_run.log
    assert log.tension[log.t >= 2.0].min() > 0.0
    assert paper_run.slack_command_cycles == 0


def test_paper_example_converges_from_its_large_initial_error(paper_run):
    start = tracking_errors(paper_run.log, 0.0, 0.5)
    end = tracking_errors(paper_run.log, 15.0, 20.0)
    assert start.payload_position_max_m > 1.0  # the paper starts 1.27 m off the reference
    assert end.payload_position_max_m < 1e-3 * start.payload_position_max_m


def _perturbed_run(seed: int):
    system = load_system("lee2014")
    trajectory = figure_eight()
    start = perturbed_start(system, trajectory, np.random.default_rng(seed))
    result = simulate(system, trajectory, start, 8.0)
    log = result.log
    return seed, tracking_errors(log, 0.0, 0.5), tracking_errors(log, 6.0, 8.0), float(log.tension[log.t >= 2].min())


def test_random_perturbed_starts_all_converge():
    """Position +-0.5 m, payload and vehicle attitudes +-30 deg, links +-20 deg, around the reference."""
    ctx = multiprocessing.get_context("spawn")  # no fork after numpy/BLAS threads start
    with ProcessPoolExecutor(max_workers=2, mp_context=ctx) as pool:
        results = list(pool.map(_perturbed_run, range(PERTURBED_STARTS)))
    failures = []
    for seed, start, end, min_tension in results:
        ok = (
            end.payload_position_max_m < 5e-3
            and end.payload_attitude_error_max < 1e-3
            and end.link_direction_error_max < 1e-3
            and end.vehicle_attitude_error_max < 1e-3
            and end.payload_position_max_m < 0.1 * max(start.payload_position_max_m, 1e-2)
            and min_tension > 0
        )
        if not ok:
            failures.append((seed, end, min_tension))
    assert not failures, failures
