"""The ground controller's set-up sequence (gcs.setup, gcs.autopilots) against scripted vehicles.

Each fake vehicle is a UDP socket on 127.0.0.1 answering as the real autopilot does where these
tests look (ArduPilot: GCS_MAVLINK::handle_param_set echoes, an unknown name gets no answer; PX4:
PARAM_ERROR for unknown names, Commander::handle_command's double ACK of DO_SET_MODE and arming
refused without the offboard signal, modeCheck.cpp), with a switch per refusal. The plant's own
profiles are flown through the same sequence in tests/test_sitl.py and test_autopilot_flight.py.
"""

from __future__ import annotations

import struct
import threading
import time

import pytest

from gcs import autopilots
from gcs.setup import PRESTREAM_S, disarm_all, set_up
from gcs.vehicles import VehicleError, VehicleLinks
from protocol.mavlink_link import (
    ALL_RATES, FORCE_ARM_MAGIC, GUIDED_NOGPS, PX4_OFFBOARD, UdpEndpoint, mavlink, px4_custom_mode,
)


class FakeVehicle(threading.Thread):
    """One vehicle: HEARTBEAT at 5 Hz, ATTITUDE_QUATERNION once asked, the answers the tests need."""

    def __init__(self, system_id: int, autopilot: int, gcs_address, **behaviour):
        super().__init__(daemon=True)
        self.endpoint = UdpEndpoint(("127.0.0.1", 0), system_id, 1)
        self.system_id, self.autopilot, self.gcs = system_id, autopilot, gcs_address
        self.params = ({"GUID_OPTIONS": 1.0, "ATC_ANGLE_BOOST": 1.0, "GUID_TIMEOUT": 3.0}
                       if autopilot == mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA else {"COM_OF_LOSS_T": 1.0, "COM_OBL_RC_ACT": 0})
        self.behaviour = behaviour
        self.armed, self.mode, self.log = False, 0, []
        self.last_setpoint_s = -1e9
        self.type_masks = set()
        self.arm_refusals = behaviour.get("arm_refusals", 0)
        self.stop_event = threading.Event()
        self.ekf_reports = False  # EKF_STATUS_REPORT asked for (ArduPilot)
        self.started_s = time.monotonic()

    def run(self):
        next_hb = 0.0
        while not self.stop_event.is_set():
            if time.monotonic() >= next_hb:
                next_hb = time.monotonic() + 0.2
                self._heartbeat()
                if self.ekf_reports:
                    # EKF3 in constant-position mode until GPS is fused (behaviour "ekf_position_after_s")
                    fused = time.monotonic() - self.started_s >= self.behaviour.get("ekf_position_after_s", 0.0)
                    flags = (mavlink.EKF_ATTITUDE | mavlink.EKF_POS_HORIZ_ABS if fused else
                             mavlink.EKF_ATTITUDE | mavlink.EKF_CONST_POS_MODE)
                    self.endpoint.send(mavlink.MAVLink_ekf_status_report_message(flags, 0, 0, 0, 0, 0), self.gcs)
            for rx in self.endpoint.receive():
                self._handle(rx.message)
            time.sleep(0.001)

    def _heartbeat(self):
        base = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (mavlink.MAV_MODE_FLAG_SAFETY_ARMED if self.armed else 0)
        self.endpoint.send(mavlink.MAVLink_heartbeat_message(mavlink.MAV_TYPE_QUADROTOR, self.autopilot, base,
                                                             self.mode, 4, 3), self.gcs)

    def _reply(self, msg):
        self.endpoint.send(msg, self.gcs)

    def _ack(self, command, result):
        self._reply(mavlink.MAVLink_command_ack_message(command, result))

    def _handle(self, msg):
        kind = msg.get_type()
        px4 = self.autopilot == mavlink.MAV_AUTOPILOT_PX4
        if kind == "SET_ATTITUDE_TARGET":
            self.last_setpoint_s = time.monotonic()
            self.type_masks.add(msg.type_mask)
            self.log.append("setpoint")
        elif kind == "PARAM_REQUEST_READ":
            name = msg.param_id
            if name in self.params:
                self._reply(self._param_value(name))
            elif px4:
                self._reply(mavlink.MAVLink_param_error_message(self.system_id, 1, name.encode(), -1,
                                                                mavlink.MAV_PARAM_ERROR_DOES_NOT_EXIST))
        elif kind == "PARAM_SET":
            name = msg.param_id
            value = msg.param_value
            if px4 and isinstance(self.params.get(name), int):
                # MavlinkParametersManager::handle_message: the type must be the parameter's, and an
                # integer's bytes travel in the float field
                if msg.param_type != mavlink.MAV_PARAM_TYPE_INT32:
                    self.log.append(f"set {name}: type mismatch")
                    return self._reply(mavlink.MAVLink_param_error_message(self.system_id, 1, name.encode(), -1, 7))
                value = struct.unpack("<i", struct.pack("<f", value))[0]
            self.log.append(f"set {name}={value:g}")
            if name in self.behaviour.get("refuse_params", ()):
                return  # no answer at all: a name an older ArduPilot does not have, or every echo lost on the link
            if name in self.behaviour.get("deny_params", ()) and name in self.params:
                # GCS_MAVLINK::handle_param_set (GCS_Param.cpp), a parameter not settable over MAVLink:
                # "Param write denied", and the unchanged value echoed
                self._reply(mavlink.MAVLink_statustext_message(4, f"Param write denied ({name})".encode()))
                return self._reply(self._param_value(name))
            if name in self.params:
                self.params[name] = value
                self._reply(self._param_value(name))
        elif kind == "COMMAND_LONG":
            self._command(msg, px4)
        elif kind == "TIMESYNC" and msg.tc1 == 0:
            # GCS_MAVLINK::handle_timesync (ArduPilot), MavlinkTimesync::handle_message (PX4): ts1 echoed
            self._reply(mavlink.MAVLink_timesync_message(time.monotonic_ns(), msg.ts1))

    def _param_value(self, name):
        value = self.params[name]
        if isinstance(value, int) and self.autopilot == mavlink.MAV_AUTOPILOT_PX4:  # PX4: an integer's bytes
            as_float = struct.unpack("<f", struct.pack("<i", value))[0]
            return mavlink.MAVLink_param_value_message(name.encode(), as_float, mavlink.MAV_PARAM_TYPE_INT32,
                                                       len(self.params), 0)
        return mavlink.MAVLink_param_value_message(name.encode(), float(value), 9, len(self.params), 0)

    def _command(self, msg, px4):
        c = msg.command
        if c == mavlink.MAV_CMD_REQUEST_MESSAGE:
            self.log.append(f"request {int(msg.param1)}")
            if self.behaviour.get("requests_unsupported"):  # a firmware older than the command
                return self._ack(c, mavlink.MAV_RESULT_UNSUPPORTED)
            self._ack(c, mavlink.MAV_RESULT_ACCEPTED)
            if int(msg.param1) == mavlink.MAVLINK_MSG_ID_HEARTBEAT:
                self._heartbeat()
        elif c == mavlink.MAV_CMD_SET_MESSAGE_INTERVAL:
            self.ekf_reports |= int(msg.param1) == mavlink.MAVLINK_MSG_ID_EKF_STATUS_REPORT
            self._ack(c, mavlink.MAV_RESULT_ACCEPTED)
            self._reply(mavlink.MAVLink_attitude_quaternion_message(1, 1, 0, 0, 0, 0, 0, 0))
        elif c == mavlink.MAV_CMD_DO_SET_MODE:
            self.log.append("mode")
            if px4:
                self._ack(c, mavlink.MAV_RESULT_ACCEPTED)  # the MAVLink receiver, at once
                if int(msg.param2) != PX4_OFFBOARD:
                    return self._ack(c, mavlink.MAV_RESULT_TEMPORARILY_REJECTED)
                self.mode = px4_custom_mode(PX4_OFFBOARD)
                return self._ack(c, mavlink.MAV_RESULT_ACCEPTED)
            if self.behaviour.get("refuse_mode"):
                return self._ack(c, mavlink.MAV_RESULT_FAILED)
            if not self.behaviour.get("accept_mode_only"):  # else: ACCEPTED, the HEARTBEAT never shows it
                self.mode = int(msg.param2)
            self._ack(c, mavlink.MAV_RESULT_ACCEPTED)
        elif c == mavlink.MAV_CMD_COMPONENT_ARM_DISARM:
            if msg.param1 == 0.0:
                self.log.append("disarm" + (" forced" if msg.param2 == FORCE_ARM_MAGIC else ""))
                if self.armed and self.behaviour.get("airborne") and msg.param2 != FORCE_ARM_MAGIC:
                    return self._ack(c, mavlink.MAV_RESULT_FAILED)
                self.armed = False
                return self._ack(c, mavlink.MAV_RESULT_ACCEPTED)
            self.log.append("arm")
            no_signal = px4 and time.monotonic() - self.last_setpoint_s > 1.0
            if no_signal or self.arm_refusals > 0:
                self.arm_refusals -= 1
                self._reply(mavlink.MAVLink_statustext_message(3, b"Arm: Gyros inconsistent" if not px4 else
                                                               b"Arming denied: No offboard signal"))
                return self._ack(c, mavlink.MAV_RESULT_TEMPORARILY_REJECTED if px4 else mavlink.MAV_RESULT_FAILED)
            self.armed = True
            self._ack(c, mavlink.MAV_RESULT_ACCEPTED)

    def stop(self):
        self.stop_event.set()
        self.join(2)
        self.endpoint.close()


@pytest.fixture
def fleet():
    """A function making links and fake vehicles: fleet([(id, autopilot, behaviour), ...])."""
    made = []

    def make(specs):
        links = VehicleLinks([s[0] for s in specs], ("127.0.0.1", 0))
        vehicles = [FakeVehicle(vid, ap, links.endpoint.address, **beh) for vid, ap, beh in specs]
        for v in vehicles:
            v.start()
        made.append((links, vehicles))
        deadline = time.monotonic() + 5
        while links.missing_heartbeats() and time.monotonic() < deadline:
            links.service()
            time.sleep(0.01)
        return links, vehicles

    yield make
    for links, vehicles in made:
        for v in vehicles:
            v.stop()
        links.close()


AP, PX = mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA, mavlink.MAV_AUTOPILOT_PX4


def test_ardupilot_is_armed_only_once_its_ekf_has_an_absolute_position(fleet):
    links, (v1, v2) = fleet([(1, AP, {"ekf_position_after_s": 1.5}), (2, AP, {})])
    started = time.monotonic()
    set_up(links, ["ardupilot", "ardupilot"], 50.0, arm_timeout_s=5, estimate_wait_s=10)
    assert v1.armed and v2.armed and time.monotonic() - v1.started_s >= 1.5
    assert v1.log.index("arm") > v1.log.index("set ATC_ANGLE_BOOST=0")
    assert time.monotonic() - started < 5


def test_an_ekf_that_never_has_a_position_is_an_error_naming_the_vehicle_and_nobody_arms(fleet):
    links, (v1, v2) = fleet([(1, AP, {}), (2, AP, {"ekf_position_after_s": 1e9})])
    with pytest.raises(VehicleError, match=r"vehicle 2: EKF without an absolute horizontal position "
                                           r"\(EKF_STATUS_REPORT flags 0x81\) after 1 s.*--estimate-wait 0"):
        set_up(links, ["ardupilot", "ardupilot"], 50.0, arm_timeout_s=5, estimate_wait_s=1.0)
    assert not v1.armed and not v2.armed and "arm" not in v1.log + v2.log


def test_ardupilot_set_up_reads_modifies_and_writes_guid_options_and_turns_angle_boost_off(fleet):
    links, (v1,) = fleet([(1, AP, {})])
    found = set_up(links, ["ardupilot"], 50.0, arm_timeout_s=5)
    assert isinstance(found[1], autopilots.ArduPilot)
    assert v1.params["GUID_OPTIONS"] == 1 | 8  # the user's bit 0 kept
    assert v1.params["ATC_ANGLE_BOOST"] == 0
    assert found[1].setpoint_timeout_s == 3.0
    assert v1.mode == GUIDED_NOGPS and v1.armed


def test_guid_options_not_confirmed_is_fatal_and_nobody_arms(fleet):
    """ArduCopter refuses a parameter it will not let a ground station set with its unchanged value and
    a STATUSTEXT; the error names both. (A name it does not have gets no answer at all: the PX4 case
    below times out on that path.)"""
    links, (v1, v2) = fleet([(1, AP, {}), (2, AP, {"deny_params": ("GUID_OPTIONS",)})])
    with pytest.raises(VehicleError, match=r"vehicle 2: could not set GUID_OPTIONS = 9 \(echoed 1: Param write denied "
                                           r"\(GUID_OPTIONS\)\).*climb rate"):
        set_up(links, ["ardupilot", "ardupilot"], 50.0, arm_timeout_s=5)
    assert not v1.armed and not v2.armed and "arm" not in v1.log + v2.log


def test_mode_refused_names_the_vehicle_and_nobody_arms(fleet):
    links, (v1, v2) = fleet([(1, AP, {}), (2, AP, {"refuse_mode": True})])
    with pytest.raises(VehicleError, match="vehicle 2 refused to enter GUIDED_NOGPS: failed"):
        set_up(links, ["ardupilot", "ardupilot"], 50.0, arm_timeout_s=5)
    assert not v1.armed and not v2.armed


def test_a_mode_accepted_but_never_shown_in_the_heartbeat_is_an_error_and_nobody_arms(fleet):
    """gcs.autopilots.base.confirm_modes gives up after MODE_CONFIRM_HEARTBEATS HEARTBEATs without the
    mode, besides those it asked for out of turn (counted, not timed: the fake vehicle sends five a
    second and answers a request at once, so that is under a second)."""
    links, (v1, v2) = fleet([(1, AP, {}), (2, AP, {"accept_mode_only": True})])
    start = time.monotonic()
    with pytest.raises(VehicleError, match=r"vehicle 2 accepted GUIDED_NOGPS but its next \d+ HEARTBEATs did not show it "
                                           r"\(custom_mode 0x0\)"):
        set_up(links, ["ardupilot", "ardupilot"], 50.0, arm_timeout_s=5)
    assert time.monotonic() - start < 5.0  # three HEARTBEATs at 5 Hz, not a wall-clock wait
    assert not v1.armed and not v2.armed and "arm" not in v1.log + v2.log
    assert v2.log.count(f"request {mavlink.MAVLINK_MSG_ID_HEARTBEAT}") == autopilots.base.MODE_HEARTBEAT_REQUESTS


def test_the_mode_is_confirmed_by_a_heartbeat_asked_for_at_once(fleet):
    """After a mode's ACCEPTED, confirm_modes asks for a HEARTBEAT out of turn (MAV_CMD_REQUEST_MESSAGE, which
    ArduPilot's GCS_MAVLINK::handle_command_request_message and PX4's
    MavlinkReceiver::handle_request_message_command answer), instead of waiting up to a second for the
    next; a vehicle that does not know the command is confirmed by its own HEARTBEATs."""
    links, (v1, v2, v3) = fleet([(1, AP, {}), (2, AP, {"requests_unsupported": True}), (3, PX, {})])
    set_up(links, ["ardupilot", "ardupilot", "px4"], 50.0, arm_timeout_s=5)
    heartbeat = f"request {mavlink.MAVLINK_MSG_ID_HEARTBEAT}"
    for v in (v1, v2, v3):
        assert v.armed and v.log.index("mode") < v.log.index(heartbeat) < v.log.index("arm"), v.log
    # Asked once where the answer showed the mode; PX4's second ACK may come before that answer and be
    # asked after too; vehicle 2's requests are UNSUPPORTED, and its own HEARTBEATs confirm it.
    assert v1.log.count(heartbeat) == 1 and v3.log.count(heartbeat) in (1, 2), (v1.log, v3.log)
    assert 1 <= v2.log.count(heartbeat) <= autopilots.base.MODE_HEARTBEAT_REQUESTS


def test_arming_refused_for_a_while_is_retried_all_or_none(fleet):
    links, (v1, v2) = fleet([(1, AP, {}), (2, AP, {"arm_refusals": 2})])
    set_up(links, ["ardupilot", "ardupilot"], 50.0, arm_timeout_s=10)
    assert v1.armed and v2.armed
    # vehicle 1 armed on each try and was disarmed again while vehicle 2 still refused
    assert v1.log.count("arm") == 3 and v1.log.count("disarm") == 2


def test_arming_refused_to_the_end_is_an_error_with_the_reason_and_nobody_armed(fleet):
    links, (v1, v2) = fleet([(1, AP, {}), (2, AP, {"arm_refusals": 100})])
    with pytest.raises(VehicleError, match=r"vehicle 2 refused to arm: failed \(Arm: Gyros inconsistent\).*no vehicle is armed"):
        set_up(links, ["ardupilot", "ardupilot"], 50.0, arm_timeout_s=2.5)
    assert not v1.armed and not v2.armed


def test_px4_streams_before_offboard_and_arming_and_ignores_body_rates(fleet):
    links, (v1,) = fleet([(1, PX, {})])
    started = time.monotonic()
    found = set_up(links, ["px4"], 50.0, arm_timeout_s=5)
    assert isinstance(found[1], autopilots.PX4) and found[1].setpoint_timeout_s == 1.0
    first_mode = v1.log.index("mode")
    assert v1.log[:first_mode].count("setpoint") >= 2 * PRESTREAM_S * 10  # >= 10 Hz for PRESTREAM_S before
    assert v1.mode == px4_custom_mode(PX4_OFFBOARD) and v1.armed
    assert v1.type_masks == {ALL_RATES}
    # no GUID_OPTIONS or boost on PX4; the offboard-loss action set to Hold, as an INT32
    assert [entry for entry in v1.log if entry.startswith("set ")] == ["set COM_OBL_RC_ACT=5"]
    assert v1.params["COM_OBL_RC_ACT"] == 5 and found[1].settings["COM_OBL_RC_ACT"] == 5
    assert time.monotonic() - started < PRESTREAM_S + 3
    links.keepalive = None


def test_px4_offboard_loss_action_not_confirmed_is_fatal_and_nobody_arms(fleet):
    links, (v1,) = fleet([(1, PX, {"refuse_params": ("COM_OBL_RC_ACT",)})])
    with pytest.raises(VehicleError, match=r"vehicle 1: could not set COM_OBL_RC_ACT = 5 \(no PARAM_VALUE echo\); "
                                           r"without it a vehicle that loses its setpoints flies its NAV_RCL_ACT"):
        set_up(links, ["px4"], 50.0, arm_timeout_s=1.5)
    assert not v1.armed and "mode" not in v1.log


def test_px4_armed_without_a_prior_stream_is_refused_with_its_reason(fleet, monkeypatch):
    monkeypatch.setattr(autopilots.PX4, "stream_before_arming", False)
    links, (v1,) = fleet([(1, PX, {})])
    with pytest.raises(VehicleError, match=r"vehicle 1 refused to arm: temporarily rejected \(Arming denied: No offboard signal\)"):
        set_up(links, ["px4"], 50.0, arm_timeout_s=1.5)
    assert not v1.armed


def test_declared_profile_must_match_the_heartbeat(fleet):
    links, (v1,) = fleet([(1, PX, {})])
    with pytest.raises(VehicleError, match="vehicle 1 is declared 'ardupilot'.*HEARTBEAT says PX4"):
        set_up(links, ["ardupilot"], 50.0, arm_timeout_s=5)
    assert not v1.armed and v1.log == []


def test_a_disarm_refused_in_the_air_is_forced(fleet):
    links, (v1, v2) = fleet([(1, AP, {"airborne": True}), (2, AP, {})])
    set_up(links, ["ardupilot", "ardupilot"], 50.0, arm_timeout_s=5)
    assert disarm_all(links, [1, 2]) == [1]
    assert not v1.armed and not v2.armed
    assert v1.log[-2:] == ["disarm", "disarm forced"] and v2.log[-1] == "disarm"


def test_a_vehicle_declared_ideal_is_flown_as_its_heartbeat_says(fleet):
    """`ideal` is our emulation, not a real autopilot: `gcs demo --firmware px4` on lee2014, or real
    vehicles under a description that does not say, are set up as what they are."""
    links, (v1,) = fleet([(1, PX, {})])
    found = set_up(links, ["ideal"], 50.0, arm_timeout_s=5)
    assert isinstance(found[1], autopilots.PX4) and v1.armed
    links.keepalive = None
