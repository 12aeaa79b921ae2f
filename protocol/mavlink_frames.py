"""MAVLink 2 frames packed and parsed with one ``struct`` call each: the same bytes and the same
message objects as pymavlink's, at a fraction of its cost.

Every control period carries, per vehicle, an ATTITUDE_QUATERNION and a LOCAL_POSITION_NED one way
and a SET_ATTITUDE_TARGET the other. pymavlink spends about 3 us packing one and 5-8 us parsing one
(``MAVLink_message._pack``: a header object, a float conversion of the protocol version per call, a
byte loop to strip the payload's trailing zeros; ``MAVLink.parse_buffer``: the byte-stream parser's
state machine around ``MAVLink.decode``): at 24 vehicles about 0.7 ms of a lockstep tick of 5-6 ms
between the two processes (docs/performance.md, "The MAVLink codec"). The frame itself is one
struct layout, the CRC one ``x25crc`` call.

What is done here is what pymavlink's generated code does (``MAVLink_message._pack``,
``MAVLink.decode`` of ``pymavlink.dialects.v20.ardupilotmega``), from each message class's own
tables (``unpacker``, ``ordered_fieldnames``, ``lengths``, ``orders``, ``crc_extra``), for the
message types that have no text fields (a ``char[]`` is stripped of its NULs on decode) and only
for unsigned frames. Anything else, and anything that is not exactly one well-formed frame, is left
to pymavlink (the callers fall back): signing, MAVLink 1, garbage, bad CRCs, several frames in one
datagram. ``tests/test_mavlink_frames.py`` holds both paths to the same bytes and objects over
every such message type of the dialect.
"""

from __future__ import annotations

import itertools
import struct

from pymavlink.dialects.v20 import ardupilotmega as mavlink

_MARKER = mavlink.PROTOCOL_MARKER_V2
_HEADER = struct.Struct("<BBBBBBBHB")  # MAVLink_header.pack, MAVLink 2
_CRC = struct.Struct("<H")
_FRAME_OVERHEAD = mavlink.HEADER_LEN_V2 + 2  # header and CRC, no signature


class _Layout:
    """One message type's wire layout, from its pymavlink class.

    Its two conversions are compiled once from the class's tables into one expression each, as
    pymavlink's generator writes its ``pack`` methods: a call per field or element would cost more
    than the struct call itself."""

    __slots__ = ("message_class", "message_id", "id_low", "id_high", "wire", "crc_extra", "wire_values", "fields")

    def __init__(self, message_class):
        self.message_class = message_class
        self.message_id = message_class.id
        self.id_low, self.id_high = message_class.id & 0xFFFF, message_class.id >> 16
        self.wire = message_class.unpacker
        self.crc_extra = bytes((message_class.crc_extra,))
        lengths = message_class.lengths  # per field in wire order; an array's element count
        # packing: the message's values in wire order, an array element by element (pymavlink's pack())
        values = [f"m.{name}" if n == 1 else ", ".join(f"m.{name}[{k}]" for k in range(n))
                  for name, n in zip(message_class.ordered_fieldnames, lengths)]
        self.wire_values = eval(f"lambda m: ({', '.join(values)},)")  # noqa: S307 - the dialect's own field names
        # decoding: the constructor's arguments (its field order) out of the unpacked tuple, an array as a list
        starts = list(itertools.accumulate([0, *lengths[:-1]]))
        arguments = [f"t[{starts[k]}]" if lengths[k] == 1 else f"list(t[{starts[k]}:{starts[k] + lengths[k]}])"
                     for k in message_class.orders]
        self.fields = eval(f"lambda t: ({', '.join(arguments)},)")  # noqa: S307

    def payload(self, message) -> bytes:
        return self.wire.pack(*self.wire_values(message))


def _layouts() -> dict[int, _Layout]:
    return {cls.id: _Layout(cls) for cls in mavlink.mavlink_map.values()
            if not any(t.startswith("char") for t in cls.fieldtypes)}


_LAYOUTS = _layouts()


def pack(message, encoder: mavlink.MAVLink) -> bytes | None:
    """``message`` as ``encoder`` would pack it, unsigned (``MAVLink_message._pack``), with the
    encoder's sequence number; None for a message this module leaves to pymavlink, or where the
    encoder signs. The sequence number is not advanced (pymavlink's ``pack`` does not either), and
    the message object is left as it was built (pymavlink's also keeps the frame on it, which
    nothing here reads)."""
    layout = _LAYOUTS.get(message.get_msgId())  # not message.id: a field of some (RAW_IMU's IMU id)
    if layout is None or encoder.signing.sign_outgoing:
        return None
    payload = layout.payload(message).rstrip(b"\x00") or b"\x00"  # MAVLink 2 drops trailing zeros, keeps one byte
    header = _HEADER.pack(_MARKER, len(payload), 0, 0, encoder.seq, encoder.srcSystem, encoder.srcComponent,
                          layout.id_low, layout.id_high)
    body = header[1:] + payload
    return header[:1] + body + _CRC.pack(mavlink.x25crc(body + layout.crc_extra).crc)


def decode(data: bytes):
    """The message of a datagram that is exactly one unsigned MAVLink 2 frame of a type this module
    packs, with a good CRC, as ``MAVLink.decode`` builds it; None for anything else (for pymavlink's
    parser to decode, or count as bad)."""
    size = len(data)
    if size < _FRAME_OVERHEAD or data[0] != _MARKER or data[2] != 0 or data[1] + _FRAME_OVERHEAD != size:
        return None
    layout = _LAYOUTS.get(data[7] | data[8] << 8 | data[9] << 16)
    if layout is None:
        return None
    crc = data[-2] | data[-1] << 8
    if mavlink.x25crc(data[1:-2] + layout.crc_extra).crc != crc:
        return None
    payload = data[mavlink.HEADER_LEN_V2:-2]
    wire_size = layout.wire.size
    if len(payload) < wire_size:
        payload += bytes(wire_size - len(payload))  # the trailing zeros the sender dropped
    message = layout.message_class(*layout.fields(layout.wire.unpack(payload[:wire_size])))
    frame = bytearray(data)
    message._signed = False
    message._msgbuf = frame
    message._payload = frame[6:-2]  # as MAVLink.decode sets it (from byte 6 for either version)
    message._crc = crc
    message._header = mavlink.MAVLink_header(layout.message_id, 0, data[3], data[1], data[4], data[5], data[6])
    return message
