"""The contract: system descriptions, geometry conventions, state validation."""

import copy
import tomllib
from importlib import resources

import numpy as np
import pytest

from protocol import geometry
from protocol.errors import StateError, SystemConfigError
from protocol.geometry import (
    E3, attitude_error, cross, hat, orthonormalize, quaternion_to_rotation, rotation_to_quaternion,
    so3_dexp_inv, so3_exp, so3_log, vee,
)
from protocol.state import resting_state
from protocol.system import (
    MAX_ALLOCATION_CONDITION, allocation_condition, allocation_matrix, box_inertia, load_system, normalized_from_thrust,
    packaged_systems, system_from_dict, thrust_from_normalized,
)


@pytest.fixture()
def doc():
    return tomllib.loads((resources.files("protocol.systems") / "lee2014.toml").read_text())


def test_lee2014_has_the_papers_values():
    s = load_system("lee2014")
    assert "lee2014" in packaged_systems()
    assert s.n == 3 and s.payload_mass == 1.5
    np.testing.assert_allclose(s.attach, [[0.5, 0, -0.1], [-0.5, 0.4, -0.1], [-0.5, -0.4, -0.1]])
    np.testing.assert_allclose(s.payload_inertia, 1.5 / 12 * np.diag([0.68, 1.04, 1.64]))
    np.testing.assert_allclose(s.vehicle_inertia[2], np.diag([0.0820, 0.0845, 0.1377]))
    assert np.all(s.vehicle_mass == 0.755) and np.all(s.link_length == 1.0)
    assert np.linalg.matrix_rank(s.allocation) == 6 and s.allocation.shape == (6, 9)


def test_load_from_path(tmp_path, doc):
    text = (resources.files("protocol.systems") / "lee2014.toml").read_text()
    path = tmp_path / "mine.toml"
    path.write_text(text.replace('name = "lee2014"', 'name = "mine"'))
    assert load_system(path).name == "mine"
    with pytest.raises(FileNotFoundError, match="no packaged system"):
        load_system("no-such-system")


def _mutate(doc, path, value):
    d = copy.deepcopy(doc)
    target = d
    for key in path[:-1]:
        target = target[key]
    target[path[-1]] = value
    return d


@pytest.mark.parametrize(
    "path, value, field, message",
    [
        (("payload", "mass_kg"), -1.0, "payload.mass_kg", "> 0"),
        (("payload", "mass_kg"), float("nan"), "payload.mass_kg", "not finite"),
        (("vehicle_defaults", "link_length_m"), 0.0, "link_length_m", "> 0"),
        (("vehicle_defaults", "mass_kg"), -0.7, "mass_kg", "> 0"),
        (("vehicle_defaults", "inertia_kgm2"), [[1, 0.5, 0], [0, 1, 0], [0, 0, 1]], "inertia_kgm2", "symmetric"),
        (("vehicle_defaults", "inertia_kgm2"), [0.1, -0.1, 0.2], "inertia_kgm2", "positive-definite"),
        (("vehicle_defaults", "yaw_reference"), [1.0, 1.0, 0.0], "yaw_reference", "unit vector"),
        (("controller", "k_q"), 0.0, "controller.k_q", "> 0"),
        (("payload", "box_m"), [1.0, -0.8, 0.2], "payload.box_m", "> 0"),
        (("controller", "ki0"), 0.4, "controller", "unknown key\\(s\\) \\['ki0'\\]"),  # a misspelled k_i0
        (("controller", "k_i0"), 16.0, "controller.k_i0", "unstable"),  # lee2014: k_x0 k_v0 = 16
        (("controller", "attitude_lead_scale"), 2.5, "controller.attitude_lead_scale", r"within \[0, 2\]"),
        (("controller", "attitude_lead_scale"), float("nan"), "controller.attitude_lead_scale", "not finite"),
        (("controller", "px4"), {"k_q": 4.0, "k_omega": -1.0}, "controller.px4.k_omega", "> 0"),
        (("controller", "px4"), {"k_q": 4.0, "kw": 4.0}, "controller.px4", "unknown key"),
        (("controller", "px4"), 4.0, "controller.px4", "must be a table"),
        (("controller", "betaflight"), {"k_q": 4.0, "k_omega": 4.0}, "controller", "unknown key"),
        (("controller", "link_gains"), [["px4", 4.0, 4.0]], "controller", "unknown key"),
        (("autopilot", "k_r"), 8.0, "autopilot", "unknown key"),
    ],
)
def test_invalid_systems_name_the_field(doc, path, value, field, message):
    with pytest.raises(SystemConfigError, match=message) as info:
        system_from_dict(_mutate(doc, path, value), "test")
    assert field in str(info.value)


def test_too_few_vehicles_rejected(doc):
    doc["vehicle"] = doc["vehicle"][:2]
    with pytest.raises(SystemConfigError, match="at least 3"):
        system_from_dict(doc)


def test_collinear_attachments_fail_rank_condition(doc):
    for i, v in enumerate(doc["vehicle"]):
        v["attach_m"] = [0.5 * (i - 1), 0.0, 0.0]
    with pytest.raises(SystemConfigError, match=r"rank\(P\) = 5 < 6"):
        system_from_dict(doc)


def test_allocation_condition_number_is_reported():
    s = load_system("lee2014")
    sigma = np.linalg.svd(s.allocation, compute_uv=False)
    assert s.allocation_condition == pytest.approx(sigma[0] / sigma[-1]) == pytest.approx(np.linalg.cond(s.allocation))
    assert s.allocation_condition == pytest.approx(3.1575, abs=1e-4)  # lee2014's three points, P in metres
    assert allocation_condition(s.attach) == s.allocation_condition
    assert allocation_condition(s.attach[:2]) > 1e12 and allocation_condition(np.zeros((0, 3))) == np.inf  # rank < 6


@pytest.mark.parametrize("offset_m, accepted", [(1e-5, True), (1e-7, False)])
def test_nearly_collinear_attachments_are_refused_by_their_condition_number(doc, offset_m, accepted):
    """Rank 6 in floating point, but nearly on one line: at 0.1 um off the line cond(P) is 1.26e7 and
    the system is refused with the number in the message; at 10 um (1.26e5) it loads."""
    for v, y in zip(doc["vehicle"], (0.0, offset_m, -offset_m)):
        v["attach_m"] = [0.5 if y == 0.0 else -0.5, y, -0.1]
    if accepted:
        s = system_from_dict(doc)
        assert np.linalg.matrix_rank(s.allocation) == 6
        assert 1e4 < s.allocation_condition < MAX_ALLOCATION_CONDITION
        return
    attach = np.array([v["attach_m"] for v in doc["vehicle"]])
    assert np.linalg.matrix_rank(allocation_matrix(attach)) == 6  # the rank check alone would let it through
    with pytest.raises(SystemConfigError, match=r"cond\(P\) = 1\.26e\+07 > 1e\+06.*nearly degenerate") as info:
        system_from_dict(doc)
    assert info.value.field == "vehicle.attach_m"


def test_duplicate_ids_rejected(doc):
    doc["vehicle"][2]["id"] = 1
    with pytest.raises(SystemConfigError, match="duplicate vehicle id"):
        system_from_dict(doc)


def test_missing_field_is_named(doc):
    del doc["vehicle_defaults"]["link_length_m"]
    with pytest.raises(SystemConfigError, match=r"vehicle\[0\]\.link_length_m.*missing"):
        system_from_dict(doc)


def test_max_thrust_is_the_airframes_when_not_given(doc):
    del doc["vehicle_defaults"]["max_thrust_n"]
    assert np.all(system_from_dict(doc).max_thrust == 4 * doc["vehicle_defaults"]["airframe"]["rotor_max_thrust_n"])
    del doc["vehicle_defaults"]["airframe"]
    with pytest.raises(SystemConfigError, match=r"vehicle\[0\]\.max_thrust_n.*missing"):
        system_from_dict(doc)


def test_airframes_are_validated_and_match_the_thrust_they_fly_with(doc):
    doc["vehicle_defaults"]["airframe"]["frame"] = "hexa"
    with pytest.raises(SystemConfigError, match="airframe.frame.*hexa"):
        system_from_dict(doc)
    doc["vehicle_defaults"]["airframe"]["frame"] = "quad_x"
    doc["vehicle_defaults"]["airframe"]["rotor_max_thrust_n"] = 9.0
    system = system_from_dict(doc)  # an ideal vehicle flies max_thrust_n; its rotors are not used
    with pytest.raises(SystemConfigError, match=r"max_thrust_n.*40.0 N, but its airframe's rotors give 36.0 N"):
        system.with_autopilots("ardupilot").require_airframes()
    with pytest.raises(SystemConfigError, match="autopilot.*'betaflight'"):
        system.with_autopilots("betaflight")


def test_removing_vehicles_revalidates():
    s = load_system("lee2014")
    with pytest.raises(SystemConfigError, match="at least 3"):
        s.without_vehicles([0])


def test_box_inertia():
    np.testing.assert_allclose(box_inertia(12.0, (1, 2, 3)), np.diag([13, 10, 5]))


def test_hat_vee_cross():
    rng = np.random.default_rng(0)
    a, b = rng.normal(size=(2, 5, 3))
    np.testing.assert_allclose(hat(a) @ b[..., None], cross(a, b)[..., None])
    np.testing.assert_allclose(cross(a, b), np.cross(a, b))
    np.testing.assert_allclose(vee(hat(a)), a)


def test_exp_log_roundtrip_including_small_and_near_pi():
    rng = np.random.default_rng(1)
    phis = np.concatenate([rng.normal(size=(20, 3)), 1e-9 * rng.normal(size=(3, 3)),
                           (np.pi - 1e-6) * np.eye(3), [[0.0, 0.0, 0.0]]])
    phis = np.array([p if np.linalg.norm(p) <= np.pi else p / np.linalg.norm(p) * (2 * np.pi - np.linalg.norm(p)) * -1
                     for p in phis])
    R = so3_exp(phis)
    np.testing.assert_allclose(np.swapaxes(R, 1, 2) @ R, np.broadcast_to(np.eye(3), R.shape), atol=1e-14)
    np.testing.assert_allclose(so3_exp(so3_log(R)), R, atol=1e-9)


def test_dexp_inv_inverts_the_differential_of_exp():
    rng = np.random.default_rng(2)
    phi, w = 0.3 * rng.normal(size=3), rng.normal(size=3)
    h = 1e-6
    # d/dt exp(phi(t)) exp(-phi) = hat(w) with phi' = dexp_inv(phi, w), to the truncation order
    dphi = so3_dexp_inv(phi, w)
    dR = (so3_exp(phi + h * dphi) - so3_exp(phi - h * dphi)) / (2 * h)
    np.testing.assert_allclose(vee(dR @ so3_exp(phi).T), w, atol=5e-3 * np.linalg.norm(phi) ** 4 + 1e-8)


def test_quaternion_convention_body_frd_to_ned():
    # 90 degrees of yaw: body x (nose) points east in NED.
    R = quaternion_to_rotation(np.array([np.cos(np.pi / 4), 0, 0, np.sin(np.pi / 4)]))
    np.testing.assert_allclose(R @ [1, 0, 0], [0, 1, 0], atol=1e-15)
    rng = np.random.default_rng(3)
    Rs = so3_exp(rng.normal(size=(50, 3)) * 1.5)
    q = rotation_to_quaternion(Rs)
    np.testing.assert_allclose(np.linalg.norm(q, axis=1), 1.0)
    assert np.all(q[:, 0] >= 0)
    np.testing.assert_allclose(quaternion_to_rotation(q), Rs, atol=1e-12)


def test_quaternion_conversions_scalar_and_batch_paths_agree():
    # Small batches take scalar arithmetic (speed), large ones numpy: both must give the same answer.
    rng = np.random.default_rng(5)
    Rs = so3_exp(rng.normal(size=(40, 3)) * 2.0)
    Rs[0] = np.diag([1.0, -1.0, -1.0])  # w = 0: the pivot is not w
    batch = rotation_to_quaternion(Rs)
    assert len(Rs) > geometry.SMALL_BATCH
    np.testing.assert_allclose(rotation_to_quaternion(Rs[:3]), batch[:3], atol=1e-15)
    for R, q in zip(Rs, batch):
        np.testing.assert_allclose(rotation_to_quaternion(R), q, atol=1e-15)
        np.testing.assert_allclose(quaternion_to_rotation(q), quaternion_to_rotation(q[None])[0], atol=1e-15)
    assert np.isnan(quaternion_to_rotation(np.zeros(4))).all()  # a zero quaternion from a vehicle: NaN, no exception
    assert np.isnan(quaternion_to_rotation(np.array([np.nan, 0, 0, 1.0]))).all()


def test_orthonormalize_and_attitude_error():
    rng = np.random.default_rng(4)
    R = so3_exp(rng.normal(size=3))
    noisy = R + 1e-6 * rng.normal(size=(3, 3))
    fixed = orthonormalize(noisy)
    np.testing.assert_allclose(fixed.T @ fixed, np.eye(3), atol=1e-14)
    assert np.abs(fixed - R).max() < 1e-5
    small = 1e-4 * np.array([1.0, -2.0, 0.5])
    np.testing.assert_allclose(attitude_error(R, R @ so3_exp(small)), small, rtol=1e-6)


def test_thrust_curve_roundtrip_and_limits():
    s = load_system("lee2014")
    f = np.array([0.0, 12.0, 39.0])
    np.testing.assert_allclose(thrust_from_normalized(s, normalized_from_thrust(s, f)), f)
    np.testing.assert_allclose(normalized_from_thrust(s, np.array([-3.0, 1e6, 20.0])), [0.0, 1.0, 0.5])
    import dataclasses
    expo = dataclasses.replace(s, thrust_expo=np.full(3, 0.65))
    np.testing.assert_allclose(thrust_from_normalized(expo, normalized_from_thrust(expo, f)), f, atol=1e-12)
    assert normalized_from_thrust(expo, np.array([20.0]))[0] > 0.5  # expo needs more throttle for half thrust


def test_state_rejects_bad_input():
    good = resting_state(3)
    with pytest.raises(StateError, match="x0.*non-finite"):
        good.replace(x0=np.array([0.0, np.nan, 0.0]))
    with pytest.raises(StateError, match="shape"):
        good.replace(q=np.zeros((2, 3)))
    with pytest.raises(StateError, match="unit vectors"):
        good.replace(q=2 * good.q).check_manifold()
    with pytest.raises(StateError, match="perpendicular"):
        good.replace(omega=np.tile(E3, (3, 1))).check_manifold()
    with pytest.raises(StateError, match="rotation"):
        good.replace(R0=2 * np.eye(3)).check_manifold()
    good.check_manifold()


def test_a_udp_port_already_bound_is_refused_by_name():
    """No SO_REUSEADDR: a second endpoint on a port must fail, not silently take its datagrams."""
    from protocol.mavlink_link import PortInUseError, UdpEndpoint

    first = UdpEndpoint(("127.0.0.1", 0), 1, 1)
    port = first.sock.getsockname()[1]
    try:
        with pytest.raises(PortInUseError, match=f"127.0.0.1:{port}"):
            UdpEndpoint(("127.0.0.1", port), 2, 1)
    finally:
        first.sock.close()


def test_each_packet_sent_carries_the_next_sequence_number_of_its_link():
    """MAVLink's sequence number counts a link's packets mod 256 (a receiver counts its losses from it);
    pymavlink's ``MAVLink_message.pack`` alone does not advance it."""
    from protocol.mavlink_link import UdpEndpoint, gcs_heartbeat, new_parser

    sender, receiver = UdpEndpoint(("127.0.0.1", 0), 7, 1), UdpEndpoint(("127.0.0.1", 0), 8, 1)
    second = UdpEndpoint(("127.0.0.1", 0), 9, 1)
    try:
        packets = [sender.send(gcs_heartbeat(), receiver.address) for _ in range(300)]
        parser = new_parser()
        assert [parser.decode(bytearray(p)).get_seq() for p in packets] == [*range(256), *range(44)]
        assert sender.encoder.total_packets_sent == 300
        # One socket serving two peers is a link to each: each gets what is sent to it numbered in a
        # sequence of its own (else each would count every other packet lost).
        to_second = [sender.send(gcs_heartbeat(), second.address) for _ in range(3)]
        to_receiver = sender.send(gcs_heartbeat(), receiver.address)
        assert [parser.decode(bytearray(p)).get_seq() for p in to_second] == [0, 1, 2]
        assert parser.decode(bytearray(to_receiver)).get_seq() == 44
    finally:
        for endpoint in (sender, receiver, second):
            endpoint.close()


def test_waiting_datagrams_takes_what_is_waiting_up_to_the_limit_and_ends_on_errors():
    import socket

    from protocol.mavlink_link import waiting_datagrams

    # A datagram socket pair: what is sent is waiting at once (UDP on loopback is almost, not surely, so).
    receiver, sender = socket.socketpair(socket.AF_UNIX, socket.SOCK_DGRAM)
    try:
        receiver.setblocking(False)
        for k in range(5):
            sender.send(bytes([k]))
        first, rest = list(waiting_datagrams(receiver, 3)), list(waiting_datagrams(receiver))
        assert [d for d, _ in first] == [b"\x00", b"\x01", b"\x02"] and [d for d, _ in rest] == [b"\x03", b"\x04"]
        assert list(waiting_datagrams(receiver)) == []  # none left: BlockingIOError ends it
    finally:
        receiver.close()
        sender.close()
    assert list(waiting_datagrams(receiver)) == []  # a closed socket: OSError ends it, nothing raised


def test_free_udp_ports_are_distinct():
    from .sitl_helpers import free_udp_ports

    ports = free_udp_ports(50)
    assert len(set(ports)) == 50
