"""The ``px4`` profile's offboard-loss failsafe is PX4's (audit item G9; no sockets).

What each parameter value selects follows PX4-Autopilot main 02e73e3b6f's
``Failsafe::checkModeFallback`` (see :mod:`sitl_plant.autopilots.px4_failsafe`); the flights are
PX4's SIH quad (``bench.profile_steps.PX4_SIH_QUAD``) driven as ``tests/test_px4_profile.py`` does.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from numba import njit

from bench.firmware_steps import quaternion_from_euler
from bench.profile_steps import PX4_SIH_QUAD, FreeFlight
from protocol.geometry import quaternion_to_rotation
from protocol.mavlink_link import mavlink
from sitl_plant.autopilots import px4_kernel as k
from sitl_plant.autopilots import px4_position_kernel as pk
from sitl_plant.autopilots.px4 import custom_mode
from sitl_plant.autopilots.px4_failsafe import Action, offboard_loss_action
from sitl_plant.autopilots.px4_navigator import DEFAULTS as NAV, braking_distance, land_speed, return_altitude

from .test_px4_profile import ARM, SET_MODE, _command, _in_offboard, _target

OFFBOARD, HOLD, RETURN, LAND = custom_mode(6), custom_mode(4, 3), custom_mode(4, 5), custom_mode(4, 6)
TERMINATION = custom_mode(10)
LOSS_S = 1.3  # COM_OF_LOSS_T (1 s) and the commander's 10 Hz check, with room


class PulledFlight(FreeFlight):
    """A free flight with a constant external force (N, NED) on the vehicle in the air: a link's pull."""

    pull = np.zeros(3)

    def _step(self) -> None:
        super()._step()
        if self.pos[0, 2] < 0.0:
            self.vel[0] += self.pull / self.v.mass_kg * self.dt


def _airborne(flight_kind=FreeFlight, **params):
    """Armed in OFFBOARD, climbing off the ground and then hovering near 4 m, setpoints streaming (long
    enough for the hover thrust estimate to settle after the climb)."""
    flight = flight_kind("px4", PX4_SIH_QUAD, params)
    flight.run(0.001)
    _in_offboard(flight)
    assert _command(flight, ARM, 1)[0] == [0]
    flight.run(2.0, _target(thrust=0.6))
    flight.run(4.0, _target(thrust=0.49))
    assert flight.autopilot.taken_off and flight.autopilot.custom_mode == OFFBOARD
    return flight


def _vertical_thrust(m) -> float:
    """PositionControl::_accelerationControl at zero velocity error: |thrust_ned_z| = h (1 - vel_int_z / g)."""
    return m["hover_in_use"] * (1.0 - m["vel_int"][2] / 9.80665)


def _texts(flight):
    return [m.text for m in flight.acks if m.get_type() == "STATUSTEXT"]


# -- the selection (Failsafe::checkModeFallback, fromOffboardLossActParam, fromNavDllOrRclActParam) ----

@pytest.mark.parametrize("com_obl_rc_act, nav_rcl_act, expected", [
    (0, 2, Action.RTL), (1, 2, Action.RTL), (2, 2, Action.RTL),  # the fallbacks, no RC: NAV_RCL_ACT
    (0, 1, Action.HOLD), (0, 3, Action.LAND), (0, 5, Action.TERMINATE), (0, 6, Action.DISARM),
    (0, 0, Action.NONE), (0, 4, Action.NONE),  # Disabled, and a value the switch does not know
    (3, 1, Action.RTL), (4, 1, Action.LAND), (5, 3, Action.HOLD), (6, 1, Action.TERMINATE),
    (7, 1, Action.DISARM),  # 3-7 ignore NAV_RCL_ACT
    (9, 3, Action.LAND),  # an unknown COM_OBL_RC_ACT is the switch's default, Position, then NAV_RCL_ACT
])
def test_each_parameter_value_selects_px4_s_action(com_obl_rc_act, nav_rcl_act, expected):
    assert offboard_loss_action(com_obl_rc_act, nav_rcl_act) == expected


def test_with_manual_control_the_fallback_modes_stay():
    """The NAV_RCL_ACT replacement is only for a lost manual control (never the case in this emulation)."""
    assert [offboard_loss_action(a, 2, manual_control_lost=False) for a in (0, 1, 2, 3)] == [
        Action.FALLBACK_POSCTRL, Action.FALLBACK_ALTCTRL, Action.FALLBACK_STAB, Action.RTL]


@pytest.mark.parametrize("params, mode, armed", [
    ({}, RETURN, True),  # PX4's defaults: COM_OBL_RC_ACT 0, NAV_RCL_ACT 2
    ({"COM_OBL_RC_ACT": 1}, RETURN, True),
    ({"COM_OBL_RC_ACT": 2}, RETURN, True),
    ({"NAV_RCL_ACT": 1}, HOLD, True),
    ({"NAV_RCL_ACT": 3}, LAND, True),
    ({"NAV_RCL_ACT": 5}, TERMINATION, True),
    ({"NAV_RCL_ACT": 6}, OFFBOARD, False),  # disarmed: the user's intention is reported again
    ({"COM_OBL_RC_ACT": 3, "NAV_RCL_ACT": 1}, RETURN, True),
    ({"COM_OBL_RC_ACT": 4}, LAND, True),
    ({"COM_OBL_RC_ACT": 5}, HOLD, True),
    ({"COM_OBL_RC_ACT": 6}, TERMINATION, True),
    ({"COM_OBL_RC_ACT": 7}, OFFBOARD, False),
])
def test_each_value_is_flown_and_reported_in_heartbeat(params, mode, armed):
    """HEARTBEAT custom_mode is the nav_state flown (px4_custom_mode.h), "Failsafe activated" is said."""
    flight = _airborne(**params)
    flight.acks.clear()
    flight.run(LOSS_S)
    autopilot = flight.autopilot
    assert (autopilot.custom_mode, autopilot.armed) == (mode, armed)
    assert autopilot.heartbeat().custom_mode == mode
    assert _texts(flight)[0] == "Failsafe activated\t" and autopilot.timeouts == 1


def test_nav_rcl_act_0_is_no_failsafe_at_all():
    """NAV_RCL_ACT 0 (Disabled) gives Action::None: OFFBOARD stays, the last setpoint is flown on."""
    flight = _airborne(NAV_RCL_ACT=0)
    flight.acks.clear()
    flight.run(LOSS_S)
    assert flight.autopilot.custom_mode == OFFBOARD and flight.autopilot.armed
    assert _texts(flight) == [] and flight.autopilot.timeouts == 0


# -- the actions flown ------------------------------------------------------------------------------

def test_hold_brakes_to_the_stop_point_and_holds_it_in_3d():
    """Loiter::set_loiter_position: the stop point v (v / (2 MPC_ACC_HOR) + 0.6) ahead, at the altitude of
    entry; the position controller holds it."""
    flight = _airborne(COM_OBL_RC_ACT=5)
    forward = quaternion_from_euler(0.0, math.radians(-8.0), 0.0)
    flight.run(2.0, _target(q=forward, thrust=0.5))  # moving north (and a little up or down)
    flight.run(1.0 - 0.006)  # the last setpoint's signal runs out COM_OF_LOSS_T after it
    while flight.autopilot.custom_mode == OFFBOARD:
        position, velocity = flight.pos[0].copy(), flight.vel[0].copy()
        flight.run(0.005)
    assert flight.autopilot.custom_mode == HOLD and velocity[0] > 0.5
    target = flight.autopilot.navigator.target_xy
    expected = position[:2] + velocity[:2] / np.hypot(*velocity[:2]) * braking_distance(np.hypot(*velocity[:2]), NAV)
    assert np.allclose(target, expected, atol=0.05)
    flight.run(12.0)
    hold_point = np.array([*target, position[2]])
    assert np.linalg.norm(flight.pos[0] - hold_point) < 0.1
    assert np.linalg.norm(flight.vel[0]) < 0.05


def test_hold_comes_back_to_its_point_under_a_constant_pull():
    """A link's tension (here 2 N east and 2 N down on the 1 kg quad, 20 % of its weight each) pushes
    the vehicle off; the velocity integrators (MPC_XY_VEL_I_ACC, MPC_Z_VEL_I_ACC) and the hover thrust
    estimate bring it back to the point, not merely to a standstill near it."""
    flight = _airborne(PulledFlight, COM_OBL_RC_ACT=5)
    flight.run(LOSS_S)
    assert flight.autopilot.custom_mode == HOLD
    flight.run(8.0)
    m = flight.autopilot.memory
    hold_point = np.array(m["pos_sp"])
    assert np.linalg.norm(flight.pos[0] - hold_point) < 0.05
    weight_thrust = _vertical_thrust(m)  # what holds the vehicle up, learned by estimate and integral
    flight.pull = np.array([0.0, 2.0, 2.0])
    flight.run(3.0)
    pushed = np.linalg.norm(flight.pos[0] - hold_point)
    assert pushed > 0.1  # the pull does move it
    flight.run(25.0)
    assert np.linalg.norm(flight.pos[0] - hold_point) < 0.05 and np.linalg.norm(flight.vel[0]) < 0.02
    # at rest the P and D terms are zero: the hover thrust estimate and the vertical integral carry the down
    # pull (20 % more thrust); the horizontal integral, an acceleration (m/s^2) that the tilt turns into
    # thrust in proportion to that vertical thrust, carries the 2 N east pull on the 1 kg vehicle
    assert _vertical_thrust(m) == pytest.approx(1.2 * weight_thrust, rel=0.02)
    east = -m["vel_int"][1] * _vertical_thrust(m) / weight_thrust * PX4_SIH_QUAD.mass_kg
    assert east == pytest.approx(2.0, rel=0.05)
    assert m["hover_in_use"] > 1.1 * weight_thrust  # the estimator took over more than half of the down pull


def test_land_descends_at_mpc_land_speed_holding_its_place_and_disarms():
    """FlightTaskAuto::_prepareLandSetpoints: MPC_LAND_SPEED below MPC_LAND_ALT2; the stop point held
    horizontally; then the land detector and COM_DISARM_LAND ("Disarmed by landing")."""
    flight = _airborne(COM_OBL_RC_ACT=4, MPC_LAND_SPEED=0.5)
    flight.run(LOSS_S)
    assert flight.autopilot.custom_mode == LAND
    xy = flight.autopilot.navigator.target_xy.copy()
    assert flight.autopilot.memory["vel_sp"][2] == 0.5 and np.isnan(flight.autopilot.memory["pos_sp"][2])
    # the velocity loop's slow pole (MPC_Z_VEL_P_ACC 4, I 2: s^2 + 4 s + 2, 1.7 s) takes the rest of the drag
    flight.run(4.0)
    z0 = flight.pos[0, 2]
    flight.run(2.0)
    assert (flight.pos[0, 2] - z0) / 2.0 == pytest.approx(0.5, abs=0.025)
    assert np.linalg.norm(flight.pos[0, :2] - xy) < 0.05
    flight.acks.clear()
    flight.run(12.0)
    assert flight.pos[0, 2] == 0.0 and not flight.autopilot.armed
    assert "Disarmed by landing\t" in _texts(flight)


def test_disarm_stops_the_motors():
    flight = _airborne(COM_OBL_RC_ACT=7)
    flight.acks.clear()
    flight.run(LOSS_S)
    assert _texts(flight)[:2] == ["Failsafe activated\t", "Disarmed by failsafe\t"]
    assert not flight.autopilot.armed and np.all(flight.fleet.actuator[0] == 0.0)


def test_terminate_stops_the_motors_for_good():
    """Terminate never clears (FailsafeBase::getSelectedAction): setpoints, mode switches and arming
    do not bring the vehicle back."""
    flight = _airborne(COM_OBL_RC_ACT=6)
    flight.run(LOSS_S)
    autopilot = flight.autopilot
    assert autopilot.armed and np.all(flight.fleet.actuator[0] == 0.0)
    assert autopilot.heartbeat().system_status == mavlink.MAV_STATE_FLIGHT_TERMINATION
    flight.run(0.5, _target())
    assert autopilot.custom_mode == TERMINATION and np.all(flight.fleet.actuator[0] == 0.0)
    _command(flight, SET_MODE, 1, 6, 0)
    assert autopilot.custom_mode == TERMINATION
    flight.run(6.0, _target())  # on the ground, then disarmed by the land detector
    assert not autopilot.armed
    assert _command(flight, ARM, 1)[0] == [mavlink.MAV_RESULT_TEMPORARILY_REJECTED]


def test_return_climbs_flies_home_and_lands():
    """RTL (RtlDirect, RTL_TYPE 0): outside NAV_ACC_RAD of home, climb to RTL_RETURN_ALT above home, fly
    home, land there (the approximation in px4_navigator's docstring)."""
    flight = _airborne(RTL_RETURN_ALT=8.0)
    forward = quaternion_from_euler(0.0, math.radians(-15.0), 0.0)
    flight.run(4.0, _target(q=forward, thrust=0.52))
    flight.run(3.0, _target(thrust=0.49))
    start = flight.pos[0].copy()
    assert np.hypot(*start[:2]) > NAV["NAV_ACC_RAD"] and -start[2] < 8.0
    flight.run(LOSS_S)
    autopilot = flight.autopilot
    assert autopilot.custom_mode == RETURN and autopilot.navigator.state == "climbing"
    highest, closest_at_altitude = 0.0, math.inf
    for _ in range(int(60.0 / 0.1)):
        flight.run(0.1)
        highest = max(highest, -flight.pos[0, 2])
        if -flight.pos[0, 2] > 7.0:
            closest_at_altitude = min(closest_at_altitude, np.hypot(*flight.pos[0, :2]))
        if not autopilot.armed:
            break
    assert highest == pytest.approx(8.0, abs=0.3)
    assert closest_at_altitude < 1.0  # it flew home at the return altitude, then came down
    assert not autopilot.armed and flight.pos[0, 2] == 0.0 and np.hypot(*flight.pos[0, :2]) < 0.3


@pytest.mark.parametrize("params, mode", [({"COM_OBL_RC_ACT": 5}, HOLD), ({"COM_OBL_RC_ACT": 4}, LAND), ({}, RETURN)])
def test_setpoints_resuming_put_the_vehicle_back_in_offboard(params, mode):
    """ClearCondition::WhenConditionClears, and the user's intention still OFFBOARD: fresh setpoints end the
    mode fallback at the commander's next check, and they are flown again."""
    flight = _airborne(**params)
    flight.run(LOSS_S)
    assert flight.autopilot.custom_mode == mode
    accepted = flight.autopilot.accepted
    flight.run(0.2, _target(thrust=0.49))
    assert flight.autopilot.custom_mode == OFFBOARD and flight.autopilot.armed
    assert flight.autopilot.memory["mode"] == k.MODE_OFFBOARD and flight.autopilot.accepted > accepted


def test_a_mode_switch_takes_over_from_the_failsafe():
    """UserTakeoverAllowed::Always: a ground station's DO_SET_MODE ends the mode fallback."""
    flight = _airborne()
    flight.run(LOSS_S)
    assert _command(flight, SET_MODE, 1, 4, 3)[0] == [0, 0]  # AUTO_LOITER
    assert flight.autopilot.custom_mode == HOLD and not flight.autopilot.failsafe


# -- the navigator's formulas ---------------------------------------------------------------------

def test_land_speed_and_return_altitude_follow_px4():
    """FlightTaskAuto::_prepareLandSetpoints and RTL::computeReturnAltitude with PX4's defaults."""
    assert [land_speed(h, NAV) for h in (1.0, 5.0, 7.5, 10.0, 30.0)] == pytest.approx([0.7, 0.7, 1.1, 1.5, 1.5])
    home = np.zeros(3)
    at = lambda north, up: np.array([north, 0.0, -up])  # noqa: E731
    assert return_altitude(at(4.0, 3.0), home, NAV) == 8.0  # inside NAV_ACC_RAD: 2 x the distance
    assert return_altitude(at(2.0, 6.0), home, NAV) == 6.0  # never below the current altitude
    assert return_altitude(at(10.0, 3.0), home, NAV) == 20.0  # at RTL_MIN_DIST: the cone, at least 2 NAV_ACC_RAD
    assert return_altitude(at(50.0, 3.0), home, NAV) == 60.0  # RTL_RETURN_ALT
    assert return_altitude(at(50.0, 70.0), home, NAV) == 70.0


# -- the position controller against PX4's own unit tests (PositionControlTest.cpp, ControlMathTest.cpp) --

@njit(cache=True)
def _position_control(params, memory, dt):
    pk.position_control(params[0], memory[0], dt)


def _basic_controller():
    """PositionControlBasicTest's set-up: gains 1 / 20 / 20 / 20, limits 1 m/s, thrust 0.1 to 0.9, margin 0.3,
    tilt 1 rad, hover 0.5; the vehicle at rest at the origin, heading north."""
    params, memory = np.zeros(1, k.PARAMS), np.zeros(1, k.MEMORY)
    p, m = params[0], memory[0]
    p["MPC_XY_P"] = p["MPC_Z_P"] = 1.0
    for name in ("MPC_XY_VEL_P_ACC", "MPC_XY_VEL_I_ACC", "MPC_XY_VEL_D_ACC", "MPC_Z_VEL_P_ACC", "MPC_Z_VEL_I_ACC",
                 "MPC_Z_VEL_D_ACC"):
        p[name] = 20.0
    p["MPC_THR_MIN"], p["MPC_THR_MAX"], p["MPC_THR_XY_MARG"] = 0.1, 0.9, 0.3
    p["MPC_TILTMAX_AIR"] = math.degrees(1.0)
    m["vel_limits"] = (1.0, 1.0, 1.0)
    m["hover_thrust"] = m["hover_in_use"] = 0.5
    m["pos_sp"] = m["vel_sp"] = (np.nan, np.nan, np.nan)
    return params, memory


def _body_z(memory) -> np.ndarray:
    return quaternion_to_rotation(np.array(memory[0]["q_d"]))[:, 2]


def test_max_thrust_limit_keeps_the_horizontal_margin():
    """PositionControlBasicTest.PositionControlMaxThrustLimit."""
    params, memory = _basic_controller()
    memory[0]["pos_sp"] = (10.0, 10.0, -10.0)
    _position_control(params, memory, 0.1)
    thrust = -_body_z(memory) * memory[0]["thrust_sp"]
    assert memory[0]["thrust_sp"] == pytest.approx(0.9)
    assert thrust == pytest.approx([0.3 / math.sqrt(2.0), 0.3 / math.sqrt(2.0), -math.sqrt(0.81 - 0.09)])


def test_min_thrust_limit_and_the_tilt_limit():
    """PositionControlBasicTest.PositionControlMinThrustLimit: thrust 0.1, pitched down by the 1 rad limit."""
    params, memory = _basic_controller()
    memory[0]["pos_sp"] = (10.0, 0.0, 10.0)
    _position_control(params, memory, 0.1)
    assert memory[0]["thrust_sp"] == pytest.approx(0.1)
    body_z = _body_z(memory)
    assert math.acos(body_z[2]) == pytest.approx(1.0) and body_z[1] == pytest.approx(0.0, abs=1e-9)
    assert body_z[0] < 0.0  # thrust forward, north


def test_a_new_hover_thrust_does_not_move_the_thrust():
    """PositionControlBasicTest.UpdateHoverThrust: the integral absorbs the change."""
    params, memory = _basic_controller()
    memory[0]["hover_thrust"] = memory[0]["hover_in_use"] = 0.6
    memory[0]["hte_valid"] = 1
    memory[0]["vel_sp"] = (0.0, 0.0, 0.0)
    _position_control(params, memory, 0.1)
    assert memory[0]["thrust_sp"] == pytest.approx(0.6)
    memory[0]["hover_thrust"] = 0.7
    _position_control(params, memory, 0.1)
    assert memory[0]["thrust_sp"] == pytest.approx(0.6)


@pytest.mark.parametrize("v0, v1, expected", [
    ((5.0, 0.0), (0.0, -5.0), (5.0, 0.0)),  # v0 already at the limit
    ((0.0, 0.0), (0.0, -5.0), (0.0, -5.0)),  # v0 zero: v1 limited
    ((0.5, 0.5), (0.5, -0.5), (1.0, 0.0)),  # within the limit: the sum
    ((4.0, 0.0), (0.0, -4.0), (4.0, -3.0)),  # perpendicular: v0 kept, v1 shortened
    ((3.0, 0.0), (4.0, 3.0), (None, None)),  # general case: on the circle, along v1 from v0
])
def test_constrain_xy_priorities(v0, v1, expected):
    """ControlMathTest.ConstrainXYPriorities (limit 5), and one case against |v0 + s u1| = 5 solved here."""
    x, y = pk._constrain_xy(*v0, *v1, 5.0)
    if expected[0] is None:
        assert math.hypot(x, y) == pytest.approx(5.0)
        u = np.array(v1) / np.hypot(*v1)
        s = np.dot([x - v0[0], y - v0[1]], u)
        assert s > 0.0 and np.allclose([x, y], np.array(v0) + s * u)
    else:
        assert (x, y) == pytest.approx(expected)
