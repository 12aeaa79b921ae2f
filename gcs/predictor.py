"""Delay compensation: the state predicted forward to the time a command will act.

With a known one-way delay d_down (state to ground controller) and d_up
(setpoint to vehicle), a command computed from the state of time t acts at
t + d_down + d_up. The controller's own closed-loop model gives the Taylor
coefficients of the payload state (position, velocity, attitude, angular
velocity to second order, from (ddotx0s), (dotW0s)) and the closed-loop link
acceleration (dotwif); links and vehicles are advanced along their rates. The
prediction is taken along that model, so it assumes the commands in flight are
the ones the controller would give: true near the reference, where it matters.
"""

from __future__ import annotations

import numpy as np

from protocol.geometry import orthonormalize, project_tangent, so3_exp
from protocol.state import SystemState

from .control import Controller
from .trajectory import ReferenceSample


def whole_ticks(lag_s: np.ndarray, period_s: float, tolerance_s: float) -> np.ndarray:
    """Lags ``(n,)`` s behind a lockstep plant's payload sample, each rounded to whole control periods
    where it is within ``tolerance_s`` of one (any unit, the same for all three: the flight loop also
    moves a fallback cycle's tick, in ms, onto the plant's ticks with it).

    The plant's telemetry leaves on its ticks, so a vehicle's sample is a whole number of ticks old;
    what is not is the clock mapping's error (a millisecond or so: before the flight's first exact
    TIMESYNC exchange is answered over a delayed link, the mapping is one made while the plant ran
    in real time). Uncorrected, that error moved each attitude by a different sub-millisecond
    amount from run to run: one of the reasons lockstep runs over a delayed link differ
    (docs/faults.md, "Lockstep with impairment").
    """
    ticks = np.round(lag_s / period_s) * period_s
    return np.where(np.abs(lag_s - ticks) <= tolerance_s, ticks, lag_s)


def align_vehicles(state: SystemState, lag_s: np.ndarray) -> SystemState:
    """Bring each vehicle's attitude forward by its lag ``(n,)`` s behind the payload sample, along its rate."""
    lag = np.maximum(np.asarray(lag_s, dtype=float), 0.0)
    if not np.any(lag > 0):
        return state
    return state.replace(R=state.R @ so3_exp(lag[:, None] * state.Omega))


# Longest step of a prediction: the Taylor expansion below is of second order, good for a control
# period or two; longer horizons are taken in steps, each from the state the last one reached.
PREDICTION_STEP_S = 0.01


def predict(controller: Controller, state: SystemState, trajectory, t: float, horizon_s: float) -> SystemState:
    """``state`` of time ``t`` advanced by ``horizon_s`` seconds along the controller's closed-loop model,
    in steps of at most PREDICTION_STEP_S, tracking ``trajectory`` (anything with ``.at(t)``)."""
    if horizon_s <= 0:
        return state
    steps = int(np.ceil(horizon_s / PREDICTION_STEP_S - 1e-9))
    h = horizon_s / steps
    for k in range(steps):
        state = _predict_step(controller, state, trajectory.at(t + k * h), h)
    return state


def _predict_step(controller: Controller, state: SystemState, reference: ReferenceSample, h: float) -> SystemState:
    commands = controller.update(reference.t, state, reference)
    x, v, R, W = commands.payload_jets
    powers = h ** np.arange(x.shape[0])
    x0 = powers @ x
    v0 = powers @ v
    R0 = orthonormalize(np.einsum("k,kab->ab", powers, R))
    Omega0 = powers @ W
    link_accel = commands.link_accel
    omega = state.omega + h * link_accel
    mid = state.omega + 0.5 * h * link_accel
    q = np.einsum("nab,nb->na", so3_exp(h * mid), state.q)
    return SystemState(
        x0=x0, v0=v0, R0=R0, Omega0=Omega0, q=q, omega=project_tangent(q, omega),
        R=state.R @ so3_exp(h * state.Omega), Omega=state.Omega,
    )

