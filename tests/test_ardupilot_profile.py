"""The ``ardupilot`` profile accepts and refuses what ArduCopter does (no sockets).

Each test names the ArduPilot function (master 90700977c5) whose behaviour it holds the
emulation to; the vehicle is ArduCopter SITL's own quad (``bench.profile_steps.AP_SITL_QUAD``).
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from bench.firmware_steps import quaternion_from_euler
from bench.profile_steps import AP_SITL_QUAD, FreeFlight, copter_parm_overrides
from protocol.mavlink_link import mavlink
from sitl_plant.autopilots import ardupilot_kernel as k
from sitl_plant.firmware import COPTER_PARM
from sitl_plant.firmware.processes import SHARED_ENV

# The vehicle flies with ArduPilot SITL's own parameter file, which lives with the firmware build.
pytestmark = pytest.mark.skipif(not COPTER_PARM.exists(), reason=f"no ArduPilot SITL parameter file at {COPTER_PARM} "
                                f"(set {SHARED_ENV} to the directory holding ardupilot/ and px4/)")

ARM, SET_MODE, INTERVAL = (mavlink.MAV_CMD_COMPONENT_ARM_DISARM, mavlink.MAV_CMD_DO_SET_MODE,
                           mavlink.MAV_CMD_SET_MESSAGE_INTERVAL)
LEVEL = quaternion_from_euler(0.0, 0.0, 0.0)


def _flight(**params) -> FreeFlight:
    """The SITL quad with SITL's parameters (copter.parm: a plus frame, FRAME_TYPE 0)."""
    return FreeFlight("ardupilot", AP_SITL_QUAD, {**copter_parm_overrides(), **params})


def _command(flight, command, *params):
    flight.acks.clear()
    p = list(params) + [0.0] * (7 - len(params))
    flight.send(mavlink.MAVLink_command_long_message(1, 1, command, 0, *p))
    acks = [m for m in flight.acks if m.get_type() == "COMMAND_ACK"]
    texts = [m.text for m in flight.acks if m.get_type() == "STATUSTEXT"]
    return (acks[-1].result if acks else None), texts


def _target(q=LEVEL, thrust=0.5, mask=7, rates=(0.0, 0.0, 0.0)):
    return lambda: mavlink.MAVLink_set_attitude_target_message(0, 1, 1, mask, q, *rates, thrust)


def _airborne(guid_options=0) -> FreeFlight:
    """Armed in GUIDED_NOGPS, taken off, hovering."""
    flight = _flight(GUID_OPTIONS=guid_options)
    assert _command(flight, SET_MODE, 1, 20)[0] == mavlink.MAV_RESULT_ACCEPTED
    assert _command(flight, ARM, 1)[0] == mavlink.MAV_RESULT_ACCEPTED
    climb = 0.75 if guid_options == 0 else 0.42
    flight.run(4.0, _target(thrust=climb))
    flight.run(2.0, _target(thrust=0.5 if guid_options == 0 else 0.37))
    assert not flight.autopilot.landed
    return flight


def test_modes_and_their_numbers():
    """Copter::set_mode, GCS_MAVLINK::_set_mode_common: custom flag needed; unknown numbers fail."""
    flight = _flight()
    assert flight.autopilot.custom_mode == 0  # STABILIZE at boot
    assert _command(flight, SET_MODE, 0, 20)[0] == mavlink.MAV_RESULT_DENIED  # no custom-mode flag
    result, texts = _command(flight, SET_MODE, 1, 42)
    assert result == mavlink.MAV_RESULT_FAILED and texts == ["No such mode 42"]
    assert _command(flight, SET_MODE, 1, 4)[0] == mavlink.MAV_RESULT_ACCEPTED and flight.autopilot.custom_mode == 4
    flight.acks.clear()
    flight.send(mavlink.MAVLink_set_mode_message(1, 1, 20))  # the SET_MODE message: no ACK
    assert flight.autopilot.custom_mode == 20 and not [m for m in flight.acks if m.get_type() == "COMMAND_ACK"]


def test_attitude_targets_only_in_guided_modes_and_stored_while_disarmed():
    """handle_message_set_attitude_target: `if (!copter.flightmode->in_guided_mode()) return;` and no armed check."""
    flight = _flight()
    flight.send(_target()())
    assert flight.autopilot.accepted == 0 and flight.autopilot.rejected["not_in_guided_mode"] == 1
    for mode in (4, 20):
        _command(flight, SET_MODE, 1, mode)
        flight.send(_target()())
    assert flight.autopilot.accepted == 2 and not flight.autopilot.armed


def test_malformed_targets_are_dropped_as_the_firmware_drops_them():
    """throttle ignored, |q|^2 off 1 by 1e-3 or more (Quaternion::is_unit_length), some rate bits: init(true)."""
    flight = _flight()
    _command(flight, SET_MODE, 1, 20)
    flight.send(_target(mask=7 | 64)())
    flight.send(_target(q=[1.0006, 0.0, 0.0, 0.0])())  # |q|^2 - 1 = 1.2e-3
    flight.send(_target(mask=1 | 2)())
    flight.send(_target(q=[1.0004, 0.0, 0.0, 0.0])())  # 8e-4: taken
    rejected = flight.autopilot.rejected
    assert (rejected["throttle_ignored"], rejected["quaternion_not_unit"], rejected["partial_rate_mask"]) == (1, 1, 1)
    assert flight.autopilot.accepted == 1


@pytest.mark.parametrize("thrust, climb", [(0.75, 1.25), (0.5, 0.0), (0.25, -0.75), (1.3, 2.5)])
def test_without_guid_options_bit_3_thrust_is_a_climb_rate(thrust, climb):
    """handle_message_set_attitude_target: 0.5 holds, up to WPNAV_SPEED_UP above, WPNAV_SPEED_DN below."""
    flight = _flight()
    _command(flight, SET_MODE, 1, 20)
    flight.send(_target(thrust=thrust)())
    m = flight.autopilot.memory
    assert m["use_thrust"] == 0 and m["climb_rate"] == pytest.approx(climb)


def test_with_guid_options_bit_3_thrust_is_thrust_and_the_climb_rate_holds_altitude():
    """GUID_OPTIONS bit 3 (SetAttitudeTarget_ThrustAsThrust); without it 0.5 is an altitude hold."""
    flight = _flight(GUID_OPTIONS=8)
    _command(flight, SET_MODE, 1, 20)
    flight.send(_target(thrust=0.3)())
    assert flight.autopilot.memory["use_thrust"] == 1 and flight.autopilot.memory["thrust"] == pytest.approx(0.3)
    held = _airborne(guid_options=0)
    z0 = held.pos[0, 2]
    held.run(3.0, _target(thrust=0.5))
    assert abs(held.pos[0, 2] - z0) < 0.3  # the altitude controller holds it
    thrust = _airborne(guid_options=8)
    z0 = thrust.pos[0, 2]
    thrust.run(3.0, _target(thrust=0.5))  # well above the 0.39 hover: as thrust, it climbs
    assert thrust.pos[0, 2] < z0 - 2.0


@pytest.mark.parametrize("boost", [1, 0])
def test_angle_boost_divides_the_thrust_by_the_cosine_of_the_tilt(boost):
    """AC_AttitudeControl_Multi::get_throttle_boosted (ATC_ANGLE_BOOST, on by default)."""
    flight = _flight(GUID_OPTIONS=8, ATC_ANGLE_BOOST=boost)
    _command(flight, SET_MODE, 1, 20)
    _command(flight, ARM, 1)
    flight.run(4.0, _target(thrust=0.45))
    flight.run(1.5, _target(q=quaternion_from_euler(math.radians(30), 0.0, 0.0), thrust=0.4))
    m = flight.autopilot.memory
    expected = 0.4 / math.cos(m["thrust_angle"]) if boost else 0.4
    assert m["throttle_in"] == pytest.approx(expected, rel=1e-6)
    assert math.degrees(m["thrust_angle"]) == pytest.approx(30.0, abs=2.0)


def test_guid_timeout_levels_and_holds_then_setpoints_resume():
    """ModeGuided::angle_control_run: after GUID_TIMEOUT (3 s) level at the target heading, climb rate 0;
    the vehicle stays in GUIDED_NOGPS and takes the next setpoint."""
    flight = _airborne(guid_options=8)
    flight.run(1.0, _target(q=quaternion_from_euler(math.radians(10), 0.0, 0.0), thrust=0.37))
    flight.run(2.9)  # silence, shorter than GUID_TIMEOUT
    assert flight.autopilot.timeouts == 0 and flight.autopilot.memory["use_thrust"] == 1
    flight.run(0.2)
    m = flight.autopilot.memory
    assert flight.autopilot.timeouts == 1 and m["use_thrust"] == 0 and m["climb_rate"] == 0.0
    assert abs(m["q_desired"][1]) < 1e-9 and abs(m["q_desired"][2]) < 1e-9  # level
    # The altitude controller takes over from the present climb or sink and brings it to a stop
    # (at WPNAV_ACCEL_Z, 1 m/s^2), then holds where it stopped.
    flight.run(8.0)
    assert abs(flight.vel[0, 2]) < 0.2
    z0 = flight.pos[0, 2]
    flight.run(2.0)
    assert flight.autopilot.custom_mode == 20 and abs(flight.pos[0, 2] - z0) < 0.3
    flight.send(_target(thrust=0.4)())
    assert flight.autopilot.memory["use_thrust"] == 1 and not flight.autopilot.timed_out


def test_arming_rules_and_the_motors_arming_delay():
    """handle_command_component_arm_disarm (param1 1 / 0 / else UNSUPPORTED), Mode::allows_arming,
    ARMING_DELAY_SEC: the motors stay shut down 2 s after arming."""
    flight = _flight()
    assert _command(flight, ARM, 0.5)[0] == mavlink.MAV_RESULT_UNSUPPORTED
    _command(flight, SET_MODE, 1, 6)  # RTL
    assert _command(flight, ARM, 1) == (mavlink.MAV_RESULT_FAILED, ["Arm: Rtl mode not armable"])
    _command(flight, SET_MODE, 1, 20)
    assert _command(flight, ARM, 1) == (mavlink.MAV_RESULT_ACCEPTED, ["Arming motors"])
    flight.run(1.9, _target(thrust=0.75))
    assert flight.autopilot.memory["spool"] == k.SHUT_DOWN and np.all(flight.fleet.actuator[0, :4] == 0.0)
    flight.run(1.0, _target(thrust=0.75))
    assert flight.autopilot.memory["spool"] == k.THROTTLE_UNLIMITED and not flight.autopilot.landed


def test_disarm_is_refused_in_the_air_unless_forced():
    """AP_Arming_Copter::disarm: FAILED, with no text, unless land_complete or param2 21196."""
    flight = _airborne()
    assert _command(flight, ARM, 0) == (mavlink.MAV_RESULT_FAILED, [])
    assert flight.autopilot.armed
    assert _command(flight, ARM, 0, 21196) == (mavlink.MAV_RESULT_ACCEPTED, ["Disarming motors"])
    assert not flight.autopilot.armed


def test_parameters_as_gcs_param_handles_them():
    """GCS_MAVLINK::handle_param_set: case-insensitive names, echoed with index 65535; unknown names,
    NaN and inf get no answer; PARAM_REQUEST_READ of an unknown name gets none either."""
    flight = _flight()
    flight.acks.clear()
    flight.send(mavlink.MAVLink_param_set_message(1, 1, b"guid_options", 8.0, mavlink.MAV_PARAM_TYPE_REAL32))
    (echo,) = flight.acks
    assert (echo.param_id, echo.param_value, echo.param_index) == ("GUID_OPTIONS", 8.0, 65535)
    flight.acks.clear()
    for name, value in ((b"NO_SUCH_PARAM", 1.0), (b"GUID_TIMEOUT", float("nan")), (b"GUID_TIMEOUT", float("inf"))):
        flight.send(mavlink.MAVLink_param_set_message(1, 1, name, value, mavlink.MAV_PARAM_TYPE_REAL32))
    flight.send(mavlink.MAVLink_param_request_read_message(1, 1, b"NO_SUCH_PARAM", -1))
    assert flight.acks == [] and flight.autopilot.params["GUID_TIMEOUT"] == 3.0


def test_heartbeat_fields():
    """GCS_MAVLINK_Copter::base_mode and vehicle_system_status in GUIDED_NOGPS."""
    flight = _flight()
    _command(flight, SET_MODE, 1, 20)
    hb = flight.autopilot.heartbeat()
    assert (hb.type, hb.autopilot, hb.custom_mode) == (mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA, 20)
    assert (hb.base_mode, hb.system_status) == (89, mavlink.MAV_STATE_STANDBY)
    flight = _airborne()
    hb = flight.autopilot.heartbeat()
    assert (hb.base_mode, hb.system_status) == (209, mavlink.MAV_STATE_ACTIVE)


def test_streams_and_their_intervals():
    """Copter's SRn_* default to 0 (only HEARTBEAT); GCS_MAVLINK::set_message_interval in whole ms,
    DENIED faster than the loop allows (3 ms at 400 Hz is the shortest) or with param3 set."""
    flight = _flight()
    assert flight.autopilot.intervals_us == {mavlink.MAVLINK_MSG_ID_HEARTBEAT: 1_000_000}
    att = mavlink.MAVLINK_MSG_ID_ATTITUDE_QUATERNION
    assert _command(flight, INTERVAL, att, 5000)[0] == mavlink.MAV_RESULT_ACCEPTED
    assert flight.autopilot.intervals_us[att] == 5000
    assert _command(flight, INTERVAL, att, 2000)[0] == mavlink.MAV_RESULT_DENIED
    assert _command(flight, INTERVAL, att, 3000)[0] == mavlink.MAV_RESULT_ACCEPTED
    assert _command(flight, INTERVAL, att, 5000, 1)[0] == mavlink.MAV_RESULT_DENIED


def test_a_requested_message_is_queued_once_and_its_stream_keeps_its_interval():
    """GCS_MAVLINK::handle_command_request_message: an id with a message is sent once (send_message) and
    ACCEPTED, its stream untouched; an id with none (mavlink_id_to_ap_message_id gives MSG_LAST) FAILED.
    param1 is cast as C casts it, (uint32_t): 0.9 is HEARTBEAT's 0."""
    flight = _flight()
    heartbeat, ekf = mavlink.MAVLINK_MSG_ID_HEARTBEAT, mavlink.MAVLINK_MSG_ID_EKF_STATUS_REPORT
    assert _command(flight, mavlink.MAV_CMD_REQUEST_MESSAGE, heartbeat)[0] == mavlink.MAV_RESULT_ACCEPTED
    assert _command(flight, mavlink.MAV_CMD_REQUEST_MESSAGE, ekf)[0] == mavlink.MAV_RESULT_ACCEPTED
    assert flight.autopilot.requested == {heartbeat, ekf}
    assert flight.autopilot.intervals_us == {heartbeat: 1_000_000}  # no stream started or moved
    for no_message in (9999, float("nan"), -1.0):
        assert _command(flight, mavlink.MAV_CMD_REQUEST_MESSAGE, no_message)[0] == mavlink.MAV_RESULT_FAILED
    assert flight.autopilot.requested == {heartbeat, ekf}
    flight.autopilot.requested.clear()
    assert _command(flight, mavlink.MAV_CMD_REQUEST_MESSAGE, 0.9)[0] == mavlink.MAV_RESULT_ACCEPTED
    assert flight.autopilot.requested == {heartbeat}


def test_timesync_is_answered_with_the_vehicle_clock():
    """GCS_MAVLINK::handle_timesync: tc1 = our time in ns, ts1 echoed."""
    flight = _flight()
    flight.acks.clear()
    flight.send(mavlink.MAVLink_timesync_message(0, 123456789))
    (reply,) = flight.acks
    assert reply.ts1 == 123456789 and reply.tc1 == flight.autopilot.clock.boot_us(flight.t) * 1000
