"""protocol.mavlink_frames against pymavlink itself: the same bytes packed, the same messages decoded,
over every message type of the dialect it takes, and everything else left to pymavlink."""

from __future__ import annotations

import random

import pytest

from protocol import mavlink_frames
from protocol.mavlink_link import EndpointCounters, decode_datagram, mavlink, new_encoder, new_parser

LAID_OUT = sorted(mavlink_frames._LAYOUTS)


def _random_message(message_id: int, rng: random.Random, zero_tail: int = 0):
    """A message of that type with random field values (NaN and infinities among the floats), as
    pymavlink decodes it from random payload bytes; the last ``zero_tail`` bytes zero."""
    cls = mavlink.mavlink_map[message_id]
    size = cls.unpacker.size
    payload = bytearray(rng.randbytes(size))
    payload[max(0, size - zero_tail):] = bytes(min(size, zero_tail))
    return cls(*mavlink_frames._LAYOUTS[message_id].fields(cls.unpacker.unpack(bytes(payload))))


def _same_message(ours, theirs) -> None:
    assert type(ours) is type(theirs)
    assert repr(ours.to_dict()) == repr(theirs.to_dict())  # repr: NaN fields compare equal
    for attribute in ("mlen", "seq", "srcSystem", "srcComponent", "msgId", "incompat_flags", "compat_flags"):
        assert getattr(ours.get_header(), attribute) == getattr(theirs.get_header(), attribute), attribute
    assert ours.get_msgbuf() == theirs.get_msgbuf() and ours.get_crc() == theirs.get_crc()
    assert bytes(ours.get_payload()) == bytes(theirs.get_payload()) and ours.get_signed() is theirs.get_signed() is False


def test_the_per_period_messages_and_most_of_the_dialect_take_the_struct_path():
    for name in ("ATTITUDE_QUATERNION", "LOCAL_POSITION_NED", "SET_ATTITUDE_TARGET", "ATTITUDE_TARGET", "HEARTBEAT",
                 "TIMESYNC", "COMMAND_LONG", "COMMAND_ACK", "SYSTEM_TIME", "HIL_SENSOR", "HIL_GPS"):
        assert getattr(mavlink, f"MAVLINK_MSG_ID_{name}") in mavlink_frames._LAYOUTS, name
    # text fields are pymavlink's: a char[] is stripped of its NULs when decoded
    for name in ("STATUSTEXT", "PARAM_VALUE", "PARAM_SET", "PARAM_REQUEST_READ"):
        assert getattr(mavlink, f"MAVLINK_MSG_ID_{name}") not in mavlink_frames._LAYOUTS, name
    assert len(LAID_OUT) > 150


@pytest.mark.parametrize("zero_tail", [0, 7, 10_000])  # random values; a zero tail (dropped on the wire); all zero
def test_every_laid_out_type_packs_to_pymavlinks_bytes_and_decodes_to_its_message(zero_tail):
    rng = random.Random(zero_tail)
    encoder, parser = new_encoder(17, 42), new_parser()
    for message_id in LAID_OUT:
        message = _random_message(message_id, rng, zero_tail)
        encoder.seq = rng.randrange(256)
        ours = mavlink_frames.pack(message, encoder)
        theirs = message.pack(encoder)
        assert ours == theirs, message.get_type()
        _same_message(mavlink_frames.decode(ours), parser.decode(bytearray(theirs)))


def test_a_compat_flag_and_a_payload_longer_than_the_dialects_are_decoded_as_pymavlink_does():
    encoder, parser = new_encoder(3, 1), new_parser()
    frame = bytearray(mavlink.MAVLink_local_position_ned_message(9, 1.0, 2.0, 3.0, 4.0, 5.0, 6.0).pack(encoder))
    frame[3] = 0x01  # a compat flag: ignorable by definition
    longer = frame[:-2] + b"\x05\x06\x00\x00"  # two bytes of a newer dialect's extension, then the CRC
    longer[1] += 2
    for data in (frame, longer):
        crc = mavlink.x25crc(bytes(data[1:-2]) + bytes((mavlink.MAVLink_local_position_ned_message.crc_extra,))).crc
        data[-2:] = crc.to_bytes(2, "little")
        _same_message(mavlink_frames.decode(bytes(data)), parser.decode(bytearray(data)))


def test_what_is_not_one_plain_frame_is_left_to_pymavlink():
    encoder = new_encoder(5, 1)
    good = mavlink.MAVLink_attitude_quaternion_message(7, 1.0, 0.0, 0.0, 0.0, 0.1, 0.2, 0.3).pack(encoder)
    bad_crc = good[:-1] + bytes([good[-1] ^ 0xFF])
    signed_flag = good[:2] + b"\x01" + good[3:]
    v1 = mavlink.MAVLink_attitude_quaternion_message(7, 1.0, 0.0, 0.0, 0.0, 0.1, 0.2, 0.3).pack(encoder, force_mavlink1=True)
    text = mavlink.MAVLink_statustext_message(6, b"hello").pack(encoder)
    unknown = good[:7] + b"\xee\xee\x00" + good[10:]
    for data in (bad_crc, signed_flag, v1, text, unknown, good + good, good[:-1], good + b"\x00", b"", b"\xfd"):
        assert mavlink_frames.decode(data) is None, data[:12]
    # ... and decode_datagram still counts or decodes each as pymavlink does
    counters = EndpointCounters()
    decoded = [decode_datagram(new_parser(), counters, None, data, ("127.0.0.1", 1), 0)
               for data in (bad_crc, v1, text, good + good, good)]
    assert [[rx.message.get_type() for rx in d] for d in decoded] == [
        [], ["ATTITUDE_QUATERNION"], ["STATUSTEXT"], ["ATTITUDE_QUATERNION"] * 2, ["ATTITUDE_QUATERNION"]]
    assert counters.bad_datagrams == 1 and counters.messages == 5


def test_a_signing_encoder_is_left_to_pymavlink():
    encoder = new_encoder(5, 1)
    encoder.signing.secret_key = bytes(32)
    encoder.signing.sign_outgoing = True
    assert mavlink_frames.pack(mavlink.MAVLink_heartbeat_message(2, 3, 0, 0, 4, 3), encoder) is None
