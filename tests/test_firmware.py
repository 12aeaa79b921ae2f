"""The firmware bridge's parts, without the firmware: clocks, encodings, parameters, options."""

import math

import numpy as np
import pytest

from protocol.mavlink_link import mavlink, new_encoder
from protocol.system import load_system
from sitl_plant.firmware import FirmwareNotFound, parse_firmware
from sitl_plant.firmware.ardupilot_json import JsonLink
from sitl_plant.firmware.fleets import _holds_heartbeat, sensor_frame
from sitl_plant.firmware.px4_simulator import SENSOR_FIELDS, SimulatorLink, isa_pressure_hpa
from sitl_plant.firmware import tuning


@pytest.fixture(scope="module")
def system():
    return load_system("lee2014")


def test_json_timestamps_move_ardupilots_clock_by_exactly_one_millisecond_a_step():
    """SIM_JSON::recv_fdm truncates time_now_us += deltat * 1e6; a plain k * 0.001 s loses a
    microsecond on some steps, and the firmware's clock would drift from the plant's."""
    link = JsonLink()
    try:
        naive_us, last = 0, 0.0
        lost = 0
        for k in range(1, 20001):
            target = 1_101_000 + 1000 * k
            t = link.timestamp_for(target)
            assert int(float(link.firmware_us) + (t - link._timestamp) * 1e6) == target
            link._timestamp, link.firmware_us = t, target
            plain = k * 0.001
            naive_us = int(float(naive_us) + (plain - last) * 1e6)
            last = plain
            lost = k * 1000 - naive_us
        assert lost > 0  # what the plain timestamps would have done
    finally:
        link.close()


def test_heartbeats_are_found_in_a_datagram_by_the_frame_headers():
    enc = new_encoder(1, 1)
    heartbeat = mavlink.MAVLink_heartbeat_message(2, 3, 0, 0, 0, 3).pack(enc)
    attitude = mavlink.MAVLink_attitude_message(1, 0, 0, 0, 0, 0, 0).pack(enc)
    assert _holds_heartbeat(heartbeat)
    assert _holds_heartbeat(attitude + attitude + heartbeat)
    assert not _holds_heartbeat(attitude + attitude)


def test_hil_sensor_carries_every_group_in_px4s_units():
    link = SimulatorLink(40, system_id=2)
    try:
        sent = []
        link.conn = type("Conn", (), {"sendall": lambda self, data: sent.append(data), "close": lambda self: None})()
        R = np.eye(3)
        link.send_sensors(1_000_000, [0.1, 0, 0], [0, 0, -9.81], R, [0, 0, -10.0], [1.0, 0, 0], with_gps=True)
        parser = mavlink.MAVLink(None)
        msgs = parser.parse_buffer(sent[0])
        sensor, gps = msgs
        assert sensor.get_type() == "HIL_SENSOR" and gps.get_type() == "HIL_GPS"
        assert sensor.fields_updated == SENSOR_FIELDS == 0x1FFF & ~0x400  # all but differential pressure
        assert sensor.time_usec == 1_000_000
        assert abs(sensor.zacc + 9.81) < 1.0 and abs(sensor.xgyro - 0.1) < 0.05
        assert abs(sensor.abs_pressure - isa_pressure_hpa(498.0)) < 0.1
        assert abs(sensor.pressure_alt - 498.0) < 1e-3
        assert gps.fix_type == 3 and gps.alt == 498_000 and gps.vn == 100
    finally:
        link.close()


def test_isa_pressure():
    assert isa_pressure_hpa(0.0) == pytest.approx(1013.25)
    assert isa_pressure_hpa(1000.0) == pytest.approx(898.75, abs=0.1)


def test_specific_force_is_what_an_accelerometer_reads(system):
    R = np.stack([np.eye(3), np.array([[1, 0, 0], [0, 0, -1], [0, 1, 0.0]])])
    at_rest = sensor_frame(R, np.zeros((2, 3)), 9.81)
    np.testing.assert_allclose(at_rest[0], [0, 0, -9.81])
    np.testing.assert_allclose(at_rest[1], R[1].T @ [0, 0, -9.81])
    falling = sensor_frame(R, np.tile([0, 0, 9.81], (2, 1)), 9.81)
    np.testing.assert_allclose(falling, 0.0, atol=1e-12)


def test_hover_shares_hold_the_payload_up_without_turning_it(system):
    shares = tuning.hover_shares(system)
    tension = (shares - system.vehicle_mass) * system.gravity
    assert tension.sum() == pytest.approx(system.payload_mass * system.gravity)
    moment = np.cross(system.attach, -tension[:, None] * np.array([0, 0, 1.0])).sum(axis=0)
    np.testing.assert_allclose(moment[:2], 0.0, atol=1e-12)
    assert shares[0] == pytest.approx(0.755 + 0.75)  # the front vehicle carries half the payload


def test_gain_scales_are_one_for_the_vehicles_the_defaults_were_tuned_on(system):
    np.testing.assert_allclose(tuning.ardupilot_gain_scale(*tuning.ARDUPILOT_SITL_QUAD), 1.0)
    frame, inertia = tuning.PX4_SIH_QUAD
    np.testing.assert_allclose(tuning.px4_authority(frame, inertia, km=tuning.PX4_SIH_KM),
                               tuning.px4_authority(*tuning.PX4_SIH_QUAD, km=tuning.PX4_SIH_KM))
    # the paper's vehicle turns about five times slower per unit input than ArduPilot's SITL quad
    scale = tuning.ardupilot_gain_scale(system.airframes[0], np.diag(system.vehicle_inertia[0]))
    assert 5.0 < scale[0] < 5.6


def test_px4_allocation_matches_its_own_for_the_sih_quad():
    """ControlAllocationPseudoInverse's normalisation: a symmetric X gets +-0.7071 roll/pitch and +-1 yaw."""
    mix = tuning.px4_mix(tuning.PX4_SIH_QUAD[0], tuning.PX4_SIH_KM)
    np.testing.assert_allclose(np.abs(mix[:, :3]), [[math.sqrt(0.5), math.sqrt(0.5), 1.0]] * 4, atol=1e-9)
    np.testing.assert_allclose(mix[:, 5], -1.0)


def test_parameter_templates_fill_and_refuse_missing_values():
    text = tuning.fill(tuning.FILES / "px4_airframe", dict(CA_ROTOR_COUNT=4, CA_ROTORS="x", THR_MDL_FAC=0.65, MC_ROLLRATE_K=1,
                                              MC_PITCHRATE_K=1, MC_YAWRATE_K=1))
    assert "${R}etc/init.d/rc.mc_defaults" in text and "THR_MDL_FAC 0.65" in text
    with pytest.raises(KeyError, match="FRAME_TYPE"):
        tuning.fill(tuning.FILES / "arducopter.parm", {})


def test_firmware_option(tmp_path):
    assert parse_firmware(None, 3) == (None, None, None)
    fake = tmp_path / "arducopter"
    fake.write_text("")
    specs = parse_firmware(f"ardupilot={fake},emulated,ardupilot={fake}", 3)
    assert specs[1] is None and specs[0].kind == "ardupilot" and specs[0].path == fake.resolve()
    with pytest.raises(FirmwareNotFound, match="nowhere"):
        parse_firmware(f"px4={tmp_path / 'nowhere'}", 3)
    with pytest.raises(ValueError, match="2 entries for 3 vehicles"):
        parse_firmware("emulated,emulated", 3)
    with pytest.raises(ValueError, match="expected ardupilot"):
        parse_firmware("betaflight", 3)


def test_a_px4_simulator_port_taken_leaves_no_work_folder_or_socket_behind(system, tmp_path, monkeypatch):
    """PX4's simulator_mavlink port is fixed (4560 + instance): held by another run, the fleet cannot be
    made (PortInUseError, by name), and what it had made (its mkdtemp folder, its telemetry sockets,
    the first instance's listener) goes with it."""
    import socket
    import tempfile

    from protocol.mavlink_link import PortInUseError
    from sitl_plant.firmware.fleets import PX4FirmwareFleet
    from sitl_plant.firmware.px4_simulator import SIMULATOR_PORT

    first = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    taken = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    try:
        first.bind(("127.0.0.1", SIMULATOR_PORT))  # free here, for the fleet's first instance
        first.close()
        taken.bind(("127.0.0.1", SIMULATOR_PORT + 1))  # the second instance's
    except OSError:
        first.close()
        taken.close()
        pytest.skip(f"TCP {SIMULATOR_PORT} or {SIMULATOR_PORT + 1} is in use here already (another PX4 run)")
    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path))
    try:
        with pytest.raises(PortInUseError, match=f"127.0.0.1:{SIMULATOR_PORT + 1}"):
            PX4FirmwareFleet([0, 1, 2], system, tmp_path / "px4", None, 0.001)
        assert list(tmp_path.iterdir()) == []  # the px4-* work folder removed
        free = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        free.bind(("127.0.0.1", SIMULATOR_PORT))  # the first instance's listener was closed
        free.close()
    finally:
        taken.close()
