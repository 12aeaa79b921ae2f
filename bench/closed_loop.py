"""The paper's closed loop in one process: plant at 1 kHz, controller at 200 Hz, zero-order hold.

This joins ``sitl_plant`` and ``gcs`` directly (allowed for tests and benchmarks);
the product joins them over MAVLink and Zenoh instead. The command path is the
same as over the wire: the controller's attitude, body rate and thrust become a
normalized attitude setpoint that the emulated autopilot tracks at plant rate.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from gcs.control import Controller, Feedforward
from gcs.metrics import FlightLog
from protocol.geometry import cross, project_tangent, so3_exp
from protocol.state import SystemState
from protocol.system import System, normalized_from_thrust
from sitl_plant.autopilots.ideal_law import AttitudeSetpoint, applied_thrust, attitude_moment
from sitl_plant.integrator import CompiledPlant


@dataclass(frozen=True, slots=True)
class ClosedLoopResult:
    log: FlightLog
    final_state: SystemState
    saturated_cycles: int          # control cycles in which some vehicle's thrust demand was clipped
    slack_command_cycles: int      # control cycles in which some commanded tension was <= 0


def paper_initial_state(system: System) -> SystemState:
    """The paper's initial conditions: x0 = [1, 4.8, 0], links vertical, all at rest and level."""
    from protocol.state import resting_state

    return resting_state(system.n, x0=(1.0, 4.8, 0.0))


def perturbed_start(
    system: System,
    trajectory,
    rng: np.random.Generator,
    position_m: float = 0.5,
    attitude_deg: float = 30.0,
    link_deg: float = 20.0,
) -> SystemState:
    """The state on the reference at t = 0, perturbed at random.

    Payload position by up to ``position_m`` per axis; payload and vehicle
    attitudes by a rotation of up to ``attitude_deg`` about a random axis; each
    link direction tilted by up to ``link_deg``. Rates are those of the reference.
    """
    base = Controller(system).reference_state(trajectory.at(0.0))
    n = system.n

    def random_rotations(count, max_deg):
        axis = rng.normal(size=(count, 3))
        axis /= np.linalg.norm(axis, axis=1, keepdims=True)
        return so3_exp(axis * np.deg2rad(rng.uniform(0, max_deg, size=(count, 1))))

    tilt_axis = cross(base.q, rng.normal(size=(n, 3)))
    tilt_axis /= np.linalg.norm(tilt_axis, axis=1, keepdims=True)
    tilt = so3_exp(tilt_axis * np.deg2rad(rng.uniform(0, link_deg, size=(n, 1))))
    q = np.einsum("nab,nb->na", tilt, base.q)
    return base.replace(
        x0=base.x0 + rng.uniform(-position_m, position_m, size=3),
        R0=base.R0 @ random_rotations(1, attitude_deg)[0],
        q=q,
        omega=project_tangent(q, base.omega),
        R=base.R @ random_rotations(n, attitude_deg),
    )


def simulate(
    system: System,
    trajectory,
    initial_state: SystemState,
    duration_s: float,
    plant_dt: float = 1e-3,
    control_period: float = 5e-3,
    feedforward: Feedforward = "reference",
    controller: Controller | None = None,
) -> ClosedLoopResult:
    """Fly ``trajectory`` from ``initial_state`` for ``duration_s`` seconds.

    ``control_period`` must be a whole number of ``plant_dt`` steps. One log row
    is written per control cycle, with the state the command was computed from.
    """
    ratio = control_period / plant_dt
    if abs(ratio - round(ratio)) > 1e-9 or round(ratio) < 1:
        raise ValueError("control_period must be a whole multiple of plant_dt")
    steps_per_cycle = int(round(ratio))
    ctrl = controller or Controller(system, feedforward=feedforward)
    plant = CompiledPlant(system)
    state = initial_state
    rows = []
    saturated = slack = 0
    cycles = int(round(duration_s / control_period))
    for k in range(cycles + 1):
        t = k * control_period
        reference = trajectory.at(t)
        cmd = ctrl.update(t, state, reference)
        saturated += bool(cmd.thrust_saturated.any())
        slack += bool(cmd.tension_not_positive.any())
        setpoint = AttitudeSetpoint(cmd.attitude, cmd.body_rate, normalized_from_thrust(system, cmd.thrust))
        thrust = applied_thrust(system, setpoint)
        moment = attitude_moment(system, state, setpoint)
        rows.append(dict(
            t=t, x0=state.x0, x0_des=reference.position, R0=state.R0, R0_des=reference.attitude,
            q=state.q, q_des=cmd.q_d, R=state.R, R_des=cmd.attitude, thrust=thrust, moment=moment,
            tension=plant.accelerations(state, thrust, moment).tension,
        ))
        if k == cycles:
            break
        for _ in range(steps_per_cycle):
            moment = attitude_moment(system, state, setpoint)
            state = plant.step(state, thrust, moment, plant_dt)
    return ClosedLoopResult(FlightLog.from_rows(rows), state, saturated, slack)
