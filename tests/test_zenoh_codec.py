"""The Zenoh wire layout v1 (protocol/zenoh_link.py): a byte-level fixture written out by hand,
round trips, and every rejection the module and README list (bad magic, version, kind, size,
link count, non-finite values, non-unit quaternion or link direction, unknown phase)."""

from __future__ import annotations

import struct

import numpy as np
import pytest

from protocol.geometry import so3_exp
from protocol.zenoh_link import (PHASE_FLYING, CodecError, Header, decode_links, decode_payload, decode_tick_end,
                                 encode_links, encode_payload, encode_tick_end)

# seq 1, sim_time 0.5 s, flight_time 0.25 s, phase 1 (flying): the 36-byte "<4sHHQddHH" header
# little-endian, IEEE doubles 0.5 = 0x3FE0..., 0.25 = 0x3FD0..., 1.0 = 0x3FF0..., 2.0 = 0x4000...
PAYLOAD_HEADER = bytes.fromhex("5053544c" "0100" "0100" "0100000000000000" "000000000000e03f" "000000000000d03f"
                               "0100" "0000")
LINKS_HEADER = bytes.fromhex("5053544c" "0100" "0200" "0100000000000000" "000000000000e03f" "000000000000d03f"
                             "0100" "0100")
TICK_END = bytes.fromhex("5053544c" "0100" "0300" "0100000000000000" "000000000000e03f" "000000000000d03f"
                         "0100" "0000")  # kind 3, count 0, no body
ONE, TWO, ZERO = bytes.fromhex("000000000000f03f"), bytes.fromhex("0000000000000040"), bytes(8)
# x0 = (1, 2, 0), v0 = 0, R0 = I (quaternion w, x, y, z = 1, 0, 0, 0), Omega0 = 0: 13 doubles, 104 bytes
PAYLOAD_BODY = ONE + TWO + ZERO + ZERO * 3 + ONE + ZERO * 3 + ZERO * 3
# one link: q = (0, 0, 1), omega = 0, tension 2 N, slack_events 7 (u32): 60 bytes, no padding
LINK_BODY = ZERO + ZERO + ONE + ZERO * 3 + TWO + bytes.fromhex("07000000")
HEADER = Header(seq=1, sim_time=0.5, flight_time=0.25, phase=PHASE_FLYING)


def test_the_payload_sample_is_byte_for_byte_the_documented_layout():
    data = encode_payload(HEADER, [1.0, 2.0, 0.0], np.zeros(3), np.eye(3), np.zeros(3))
    assert len(PAYLOAD_HEADER) == 36 and len(PAYLOAD_BODY) == 104
    assert data == PAYLOAD_HEADER + PAYLOAD_BODY
    sample = decode_payload(PAYLOAD_HEADER + PAYLOAD_BODY)
    assert sample.header == HEADER
    assert sample.x0.tolist() == [1.0, 2.0, 0.0] and np.array_equal(sample.R0, np.eye(3))


def test_the_link_sample_is_byte_for_byte_the_documented_layout():
    data = encode_links(HEADER, [[0.0, 0.0, 1.0]], [[0.0, 0.0, 0.0]], [2.0], [7])
    assert len(LINK_BODY) == 60
    assert data == LINKS_HEADER + LINK_BODY
    sample = decode_links(data, expected_links=1)
    assert sample.header == HEADER and sample.tension.tolist() == [2.0] and sample.slack_events.tolist() == [7]


def test_the_tick_end_sample_is_the_header_alone():
    assert encode_tick_end(HEADER) == TICK_END and decode_tick_end(TICK_END) == HEADER


def test_round_trips_keep_every_value():
    rng = np.random.default_rng(5)
    r0 = so3_exp(np.array([0.3, -1.2, 2.0]))
    header = Header(seq=2**40 + 3, sim_time=123.456, flight_time=-0.0, phase=3)
    x0, v0, omega0 = rng.normal(size=3), rng.normal(size=3), rng.normal(size=3)
    p = decode_payload(encode_payload(header, x0, v0, r0, omega0))
    assert p.header == header
    assert np.array_equal(p.x0, x0) and np.array_equal(p.v0, v0) and np.array_equal(p.Omega0, omega0)
    np.testing.assert_allclose(p.R0, r0, atol=1e-15)  # through a quaternion: to rounding
    q = rng.normal(size=(6, 3))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    omega, tension, slack = rng.normal(size=(6, 3)), rng.uniform(-1, 9, 6), np.arange(6, dtype=np.uint32)
    links = decode_links(encode_links(header, q, omega, tension, slack))
    assert np.array_equal(links.q, q) and np.array_equal(links.omega, omega)
    assert np.array_equal(links.tension, tension) and np.array_equal(links.slack_events, slack)


def _replace(data: bytes, offset: int, fmt: str, value) -> bytes:
    patched = bytearray(data)
    struct.pack_into(fmt, patched, offset, value)
    return bytes(patched)


GOOD_PAYLOAD = PAYLOAD_HEADER + PAYLOAD_BODY
GOOD_LINKS = LINKS_HEADER + LINK_BODY


@pytest.mark.parametrize("data, decode, message", [
    (GOOD_PAYLOAD[:20], decode_payload, "shorter than the 36-byte header"),
    (b"PSTX" + GOOD_PAYLOAD[4:], decode_payload, "bad magic"),
    (_replace(GOOD_PAYLOAD, 4, "<H", 2), decode_payload, "layout version 2, this build reads 1"),
    (GOOD_LINKS, decode_payload, "sample kind 2, expected 1"),
    (GOOD_PAYLOAD, decode_links, "sample kind 1, expected 2"),
    (_replace(GOOD_PAYLOAD, 16, "<d", float("nan")), decode_payload, "header times not finite"),
    (_replace(GOOD_PAYLOAD, 32, "<H", 9), decode_payload, "unknown phase"),
    (GOOD_PAYLOAD + b"\0", decode_payload, "payload sample of 141 bytes, expected 140"),
    (_replace(GOOD_PAYLOAD, 36 + 8, "<d", float("inf")), decode_payload, "non-finite value"),
    (_replace(GOOD_PAYLOAD, 36 + 48, "<d", 0.9), decode_payload, "quaternion is not unit length"),
    (GOOD_LINKS[:-1], decode_links, "does not hold 1 links"),
    (_replace(GOOD_LINKS, 34, "<H", 2), decode_links, "does not hold 2 links"),
    (_replace(GOOD_LINKS, 36 + 24, "<d", float("nan")), decode_links, "non-finite value"),
    (_replace(GOOD_LINKS, 36 + 48, "<d", float("-inf")), decode_links, "non-finite value"),
    (_replace(GOOD_LINKS, 36 + 16, "<d", 1.1), decode_links, "not a unit vector"),
    (GOOD_PAYLOAD, decode_tick_end, "sample kind 1, expected 3"),
    (TICK_END + b"\0", decode_tick_end, "tick-end sample of 37 bytes"),
    (_replace(TICK_END, 34, "<H", 1), decode_tick_end, r"\(count 1\)"),
])
def test_every_malformed_sample_is_a_codec_error_saying_what_is_wrong(data, decode, message):
    with pytest.raises(CodecError, match=message):
        decode(data)


def test_a_link_sample_for_another_fleet_size_is_refused():
    with pytest.raises(CodecError, match="link sample has 1 links, the system has 3"):
        decode_links(GOOD_LINKS, expected_links=3)
