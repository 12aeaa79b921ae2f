"""The ``px4`` profile accepts and refuses what PX4 does (no sockets).

Each test names the PX4 function (main 02e73e3b6f) whose behaviour it holds the emulation
to; the vehicle is PX4's SIH quad (``bench.profile_steps.PX4_SIH_QUAD``).
"""

from __future__ import annotations

import dataclasses
import struct

import numpy as np
import pytest

from bench.firmware_steps import quaternion_from_euler
from bench.profile_steps import PX4_SIH_QUAD, FreeFlight
from protocol.mavlink_link import mavlink
from sitl_plant.autopilots.px4 import PARAM_ERROR_TYPE_MISMATCH, custom_mode

ARM, SET_MODE = mavlink.MAV_CMD_COMPONENT_ARM_DISARM, mavlink.MAV_CMD_DO_SET_MODE
LEVEL = quaternion_from_euler(0.0, 0.0, 0.0)
OFFBOARD = custom_mode(6)
RETURN = custom_mode(4, 5)
DENIED_TEXT = "Arming denied: Resolve system health failures first\t"


def _flight(vehicle=PX4_SIH_QUAD, **params) -> FreeFlight:
    flight = FreeFlight("px4", vehicle, params)
    flight.run(0.001)  # its first ground-station HEARTBEAT
    return flight


def _command(flight, command, *params, component=1):
    flight.acks.clear()
    p = list(params) + [0.0] * (7 - len(params))
    flight.send(mavlink.MAVLink_command_long_message(1, component, command, 0, *p))
    acks = [m.result for m in flight.acks if m.get_type() == "COMMAND_ACK"]
    texts = [m.text for m in flight.acks if m.get_type() == "STATUSTEXT"]
    return acks, texts


def _target(q=LEVEL, thrust=0.49, mask=7, rates=(0.0, 0.0, 0.0), component=1):
    return lambda: mavlink.MAVLink_set_attitude_target_message(0, 1, component, mask, q, *rates, thrust)


def _in_offboard(flight, stream_s=1.5):
    flight.run(stream_s, _target(thrust=0.0))
    assert _command(flight, SET_MODE, 1, 6, 0)[0] == [0, 0]


def _airborne(vehicle=PX4_SIH_QUAD) -> FreeFlight:
    flight = _flight(vehicle)
    _in_offboard(flight)
    assert _command(flight, ARM, 1)[0] == [0]
    flight.run(2.0, _target(thrust=0.6))
    flight.run(1.0, _target(thrust=0.49))
    assert flight.autopilot.taken_off
    return flight


def test_modes_their_encoding_and_two_acks_per_do_set_mode():
    """px4_custom_mode.h (main << 16 | sub << 24), Commander::handle_command: the MAVLink receiver
    ACKs DO_SET_MODE at once and the commander again; an unknown main mode is TEMPORARILY_REJECTED."""
    flight = _flight()
    assert flight.autopilot.custom_mode == custom_mode(4, 3) == 50593792  # AUTO_LOITER at boot
    assert _command(flight, SET_MODE, 1, 20)[0] == [0, mavlink.MAV_RESULT_TEMPORARILY_REJECTED]  # ArduPilot's number
    assert _command(flight, SET_MODE, 1, 6, 0)[0] == [0, 0]  # OFFBOARD, allowed while disarmed
    assert flight.autopilot.custom_mode == OFFBOARD == 0x00060000


def test_offboard_sequence_stream_then_mode_then_arm():
    """offboardCheck.cpp / modeCheck.cpp: no arming in OFFBOARD without a recent offboard signal."""
    flight = _flight()
    _command(flight, SET_MODE, 1, 6, 0)
    assert _command(flight, ARM, 1) == ([mavlink.MAV_RESULT_TEMPORARILY_REJECTED], [DENIED_TEXT[:50], DENIED_TEXT[50:]])
    flight.run(0.5, _target())
    assert _command(flight, ARM, 1) == ([0], ["Armed by external command\t"])


def test_a_setpoint_outside_offboard_keeps_the_signal_but_is_not_used():
    """handle_message_set_attitude_target: offboard_control_mode is published in any mode; the
    setpoints only in OFFBOARD."""
    flight = _flight()
    flight.run(0.2, _target())
    assert flight.autopilot.rejected["not_in_offboard"] == 10 and flight.autopilot.accepted == 0
    assert flight.autopilot.offboard_signal(flight.t)


def test_switching_an_armed_vehicle_to_offboard_needs_the_signal():
    """UserModeIntention::change: while armed, OFFBOARD only if it can run (an offboard signal)."""
    flight = _airborne()
    _command(flight, SET_MODE, 1, 3, 0)  # Position
    flight.run(1.2)  # no setpoints: the signal goes
    acks, texts = _command(flight, SET_MODE, 1, 6, 0)  # from component 190, a ground station: it is told
    assert acks == [0, mavlink.MAV_RESULT_TEMPORARILY_REJECTED]
    assert texts == ["Switching to Offboard is currently not available\t"]


def test_offboard_loss_falls_back_to_return_and_comes_back():
    """Failsafe::checkModeFallback: COM_OF_LOSS_T (1 s), no RC -> NAV_RCL_ACT Return; OFFBOARD again when
    setpoints resume (measured on the real firmware: bench.px4_offboard_quirks)."""
    flight = _airborne()
    flight.run(0.95)
    assert flight.autopilot.custom_mode == OFFBOARD
    flight.acks.clear()
    flight.run(0.3)
    assert flight.autopilot.custom_mode == RETURN and flight.autopilot.timeouts == 1
    assert [m.text for m in flight.acks if m.get_type() == "STATUSTEXT"] == ["Failsafe activated\t"]
    flight.run(0.2, _target())
    assert flight.autopilot.custom_mode == OFFBOARD


def test_type_mask_0_rates_act_until_the_attitude_controller_runs_again():
    """MavlinkReceiver publishes a rate setpoint beside the attitude setpoint; mc_att_control replaces
    it on its next cycle (IMU_INTEG_RATE, 250 Hz), while the rate loop runs at the gyro's rate (1 kHz)."""
    flight = _airborne(dataclasses.replace(PX4_SIH_QUAD, physics_rate_hz=1000.0, actuator_delay_steps=0))
    m = flight.autopilot.memory
    flight.run(0.0121)
    flight.send(_target(mask=0, rates=(1.0, 0.0, 0.0))())
    flight.run(flight.dt)  # the next gyro sample: the rate loop takes the MAVLink rates
    assert m["rate_setpoint"][0] == pytest.approx(1.0)
    flight.run(0.004)  # by then the attitude controller has run: its own setpoint, near zero
    assert abs(m["rate_setpoint"][0]) < 0.2


def test_commands_and_setpoints_need_our_component_or_zero():
    """MavlinkReceiver::evaluate_target_ok: a wrong target_component is dropped without an ACK."""
    flight = _flight()
    assert _command(flight, SET_MODE, 1, 6, 0, component=2)[0] == []
    flight.send(_target(component=2)())
    assert not flight.autopilot.offboard_signal(flight.t)


def test_parameters_as_px4_answers_them():
    """MavlinkParametersManager: unknown names get PARAM_ERROR; PARAM_SET needs target_system ours (not 0);
    a type that differs from the parameter's is refused; INT32 travels byte-copied in the float field."""
    flight = _flight()
    flight.acks.clear()
    flight.send(mavlink.MAVLink_param_set_message(1, 1, b"GUID_OPTIONS", 8.0, mavlink.MAV_PARAM_TYPE_REAL32))
    (reply,) = flight.acks
    assert reply.get_type() == "PARAM_ERROR" and reply.error == mavlink.MAV_PARAM_ERROR_DOES_NOT_EXIST
    flight.acks.clear()
    flight.send(mavlink.MAVLink_param_set_message(0, 1, b"MC_ROLL_P", 5.0, mavlink.MAV_PARAM_TYPE_REAL32))
    assert flight.acks == []  # target_system 0 is not ours
    flight.send(mavlink.MAVLink_param_set_message(1, 1, b"COM_RC_IN_MODE", 2.0, mavlink.MAV_PARAM_TYPE_REAL32))
    (mismatch,) = flight.acks
    assert mismatch.error == PARAM_ERROR_TYPE_MISMATCH
    flight.acks.clear()
    as_float = struct.unpack("<f", struct.pack("<i", 2))[0]
    flight.send(mavlink.MAVLink_param_set_message(1, 1, b"COM_RC_IN_MODE", as_float, mavlink.MAV_PARAM_TYPE_INT32))
    (echo,) = flight.acks
    assert echo.param_type == mavlink.MAV_PARAM_TYPE_INT32 and struct.unpack("<i", struct.pack("<f", echo.param_value))[0] == 2
    flight.acks.clear()
    flight.send(mavlink.MAVLink_param_set_message(1, 1, b"MC_ROLL_P", 5.0, mavlink.MAV_PARAM_TYPE_REAL32))
    assert flight.acks[0].param_value == 5.0 and flight.fleet.params[0]["MC_ROLL_P"] == 5.0


def test_disarm_is_refused_in_the_air_unless_forced_and_odd_arm_values_get_no_ack():
    """Commander: "Disarming denied: not landed" (TEMPORARILY_REJECTED) unless 21196; lroundf(param1) not
    0 or 1: no ACK at all."""
    flight = _airborne()
    assert _command(flight, ARM, 0) == ([mavlink.MAV_RESULT_TEMPORARILY_REJECTED], ["Disarming denied: not landed\t"])
    assert _command(flight, ARM, 0.7)[0] == [0]  # rounds to 1: already armed, accepted
    assert _command(flight, ARM, 2)[0] == []
    assert _command(flight, ARM, 0, 21196)[0] == [0] and not flight.autopilot.armed


def test_heartbeat_fields():
    """streams/HEARTBEAT.hpp: autopilot PX4, base_mode from the control flags, UNINIT until it can arm."""
    flight = _flight()
    hb = flight.autopilot.heartbeat()
    assert (hb.autopilot, hb.type, hb.custom_mode) == (mavlink.MAV_AUTOPILOT_PX4, mavlink.MAV_TYPE_QUADROTOR, 50593792)
    _command(flight, SET_MODE, 1, 6, 0)
    assert flight.autopilot.heartbeat().system_status == mavlink.MAV_STATE_UNINIT  # OFFBOARD without a signal
    flight = _airborne()
    hb = flight.autopilot.heartbeat()
    assert (hb.base_mode, hb.system_status, hb.custom_mode) == (145, mavlink.MAV_STATE_ACTIVE, OFFBOARD)


def test_a_requested_message_is_sent_once_by_its_stream_and_unknown_ids_are_denied():
    """MavlinkReceiver::handle_request_message_command: the message's stream sends it once (ACCEPTED) and
    keeps its rate; an id with no stream DENIED. param1 is read as (uint16_t)roundf(param1): 0.4 is
    HEARTBEAT's 0, 0.5 SYS_STATUS's 1."""
    flight = _flight()
    intervals = dict(flight.autopilot.intervals_us)
    heartbeat = mavlink.MAVLINK_MSG_ID_HEARTBEAT
    assert _command(flight, mavlink.MAV_CMD_REQUEST_MESSAGE, heartbeat)[0] == [mavlink.MAV_RESULT_ACCEPTED]
    assert flight.autopilot.requested == {heartbeat} and flight.autopilot.intervals_us == intervals
    for no_stream in (9999, float("nan")):
        assert _command(flight, mavlink.MAV_CMD_REQUEST_MESSAGE, no_stream)[0] == [mavlink.MAV_RESULT_DENIED]
    assert flight.autopilot.requested == {heartbeat}
    flight.autopilot.requested.clear()
    for value in (0.4, 0.5):
        assert _command(flight, mavlink.MAV_CMD_REQUEST_MESSAGE, value)[0] == [mavlink.MAV_RESULT_ACCEPTED]
    assert flight.autopilot.requested == {heartbeat, mavlink.MAVLINK_MSG_ID_SYS_STATUS}


def test_default_streams_are_the_normal_link_s():
    """mavlink_main.cpp MAVLINK_MODE_NORMAL: ATTITUDE_QUATERNION 10 Hz, LOCAL_POSITION_NED 1 Hz."""
    intervals = _flight().autopilot.intervals_us
    assert intervals[mavlink.MAVLINK_MSG_ID_ATTITUDE_QUATERNION] == 100_000
    assert intervals[mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED] == 1_000_000
    assert np.isin([mavlink.MAVLINK_MSG_ID_HEARTBEAT, mavlink.MAVLINK_MSG_ID_ATTITUDE_TARGET], list(intervals)).all()
