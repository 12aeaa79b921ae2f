"""MAVLink 2 over UDP: endpoints, message builders and tlog files shared by both sides.

Uses pymavlink's generated ArduPilot dialect (a superset of common) directly,
not ``mavutil``: one encoder per endpoint, and every datagram parsed on its own,
so a malformed datagram is counted and dropped without corrupting the next.
Byte streams (TCP, serial: :mod:`.mavlink_connections`) go through :class:`StreamDecoder`,
which counts and drops what is not a frame the same way.
"""

from __future__ import annotations

import math
import socket
import struct
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from . import mavlink_frames
from .geometry import quaternion_to_rotation

# ArduPilot Copter custom modes used here (ArduCopter/mode.h).
COPTER_MODES = {"STABILIZE": 0, "GUIDED": 4, "LOITER": 5, "RTL": 6, "LAND": 9, "GUIDED_NOGPS": 20}
GUIDED_NOGPS = COPTER_MODES["GUIDED_NOGPS"]

# PX4 main modes (src/modules/commander/px4_custom_mode.h, PX4_CUSTOM_MAIN_MODE_*); a HEARTBEAT's
# custom_mode is main << 16 | sub << 24, and DO_SET_MODE takes (custom flag, main, sub).
PX4_MAIN_MODES = {"MANUAL": 1, "ALTCTL": 2, "POSCTL": 3, "AUTO": 4, "ACRO": 5, "OFFBOARD": 6, "STABILIZED": 7}
PX4_OFFBOARD = PX4_MAIN_MODES["OFFBOARD"]
PX4_AUTO = PX4_MAIN_MODES["AUTO"]
PX4_AUTO_LOITER = 3  # PX4_CUSTOM_SUB_MODE_AUTO_LOITER: Hold, as the commander names it


def px4_custom_mode(main: int, sub: int = 0) -> int:
    """The HEARTBEAT custom_mode of PX4 main mode ``main`` and sub mode ``sub`` (``px4_custom_mode.h``)."""
    return (main << 16) | (sub << 24)


def px4_main_mode(custom_mode: int) -> int:
    return (int(custom_mode) >> 16) & 0xFF

# SET_ATTITUDE_TARGET type_mask bits.
IGNORE_ROLL_RATE, IGNORE_PITCH_RATE, IGNORE_YAW_RATE = 1, 2, 4
IGNORE_THROTTLE, IGNORE_ATTITUDE = 64, 128
ALL_RATES = IGNORE_ROLL_RATE | IGNORE_PITCH_RATE | IGNORE_YAW_RATE

GCS_SYSTEM_ID = 255
GCS_COMPONENT_ID = 190  # MAV_COMP_ID_MISSIONPLANNER, what ground stations use
AUTOPILOT_COMPONENT_ID = 1
DEFAULT_GCS_PORT = 14550
FORCE_ARM_MAGIC = 21196

QUATERNION_UNIT_TOLERANCE = 1e-3  # ArduPilot drops attitude targets outside this
# At most this many datagrams per UdpEndpoint.receive(): a control period's telemetry is a handful
# (three vehicles: about seven), so a flood is cut off long before it can starve a loop.
DATAGRAMS_PER_RECEIVE = 256


def new_encoder(system_id: int, component_id: int) -> mavlink.MAVLink:
    """A MAVLink 2 encoder that sends as ``system_id``/``component_id``."""
    return mavlink.MAVLink(None, srcSystem=system_id, srcComponent=component_id)


def pack_next(message, encoder: mavlink.MAVLink) -> bytes:
    """``message`` as the next packet of ``encoder``'s link: packed with its sequence number, which
    then advances. pymavlink advances it only in ``MAVLink.send``, not in ``MAVLink_message.pack``,
    so packets packed alone all carried sequence 0, and a receiver that counts its losses from the
    sequence counted 254-255 lost before each one: PX4 (``MavlinkReceiver::update_rx_stats``, its
    receive statistics) and pymavlink's ``mavfile.post_message`` (``mav_loss``, which
    MAVProxy's ``link`` shows). (The MAVLink C library's ``mavlink_parse_char`` has that count
    commented out.)"""
    data = mavlink_frames.pack(message, encoder) or message.pack(encoder)
    encoder.seq = (encoder.seq + 1) % 256
    encoder.total_packets_sent += 1
    encoder.total_bytes_sent += len(data)
    return data


@dataclass
class ReceivedMessage:
    """A decoded message, where it came from and when it arrived (monotonic ns)."""

    message: object
    address: tuple
    arrival_ns: int
    raw: bytes


@dataclass
class EndpointCounters:
    datagrams: int = 0
    messages: int = 0
    bad_datagrams: int = 0  # datagrams with no valid packet (bad CRC, garbage, truncated)
    send_errors: int = 0


@dataclass
class StreamCounters(EndpointCounters):
    """A byte stream's counters: ``datagrams`` counts reads, ``bad_datagrams`` runs of bytes that were
    no valid frame (dropped), ``bad_bytes`` their bytes; ``connects``/``disconnects`` the peer's."""

    bad_bytes: int = 0
    connects: int = 0
    disconnects: int = 0


class PortInUseError(OSError):
    """A UDP endpoint could not bind its address; the message names it."""


class MavlinkTransport:
    """What every connection does alike: pack with its encoder, and sign and check signatures once
    :meth:`use_signing` is called (:mod:`.mavlink_signing`). Subclasses set ``encoder``, implement
    ``send_raw`` and pass what they decode through :meth:`_admitted`."""

    encoder: mavlink.MAVLink
    signing = None  # a protocol.mavlink_signing.Signing, or None: nothing signed, nothing checked

    def use_signing(self, signing, link_id: int) -> None:
        """Sign everything sent from now on with ``link_id``, and take only frames ``signing`` admits."""
        signing.sign_with(self.encoder, link_id)
        self.signing = signing

    def pack(self, message, address=None) -> bytes:
        """``message`` as this connection sends it to ``address`` (signed, when signing is on)."""
        if self.signing is not None:
            self.signing.before_send(self.encoder)
        return pack_next(message, self.encoder)

    def send(self, message, address=None) -> bytes:
        return self.send_raw(self.pack(message, address), address)

    def send_raw(self, data: bytes, address=None, record: bool = True) -> bytes:
        """Send an already packed message; ``record=False`` keeps it out of the tlog (a signing key)."""
        raise NotImplementedError

    def _admitted(self, received: list["ReceivedMessage"]) -> list["ReceivedMessage"]:
        if self.signing is None or not received:
            return received
        return [rx for rx in received if self.signing.admit(rx.message, rx.raw)]


class UdpEndpoint(MavlinkTransport):
    """One non-blocking UDP socket speaking MAVLink 2.

    ``receive()`` drains the socket; each datagram is decoded on its own. Every
    packet sent or received can be copied to a :class:`TlogWriter`.
    """

    def __init__(self, bind: tuple[str, int], system_id: int, component_id: int, tlog: "TlogWriter | None" = None):
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        # No SO_REUSEADDR: on UDP it lets a second socket bind the same port and silently take its
        # datagrams (a second ground station, or a port handed out twice); a clear EADDRINUSE is better.
        try:
            self.sock.bind(bind)
        except OSError as exc:
            self.sock.close()
            raise PortInUseError(f"cannot bind UDP {bind[0]}:{bind[1]}: {exc.strerror} "
                                 "(another ground station or vehicle on that port?)") from exc
        self.sock.setblocking(False)
        self.encoder = new_encoder(system_id, component_id)
        self._peer_sequences: dict = {}  # address -> the next sequence number of what goes there
        self._parser = new_parser()
        self.counters = EndpointCounters()
        self.tlog = tlog

    @property
    def address(self) -> tuple[str, int]:
        return self.sock.getsockname()

    def pack(self, message, address=None) -> bytes:
        """As :meth:`MavlinkTransport.pack`, numbered in the sequence of what this socket sends to
        ``address``: one socket serving several vehicles, each sent only its own packets, is to each
        of them a link of its own, whose losses it counts from the sequence of what reaches it (PX4's
        ``MavlinkReceiver::update_rx_stats``, per sender). One sequence for all would step by about
        the number of vehicles at each, a loss of all but one packet in n. Without an address (a
        vehicle's own socket, which has one peer), the socket's one sequence."""
        if address is None:
            return super().pack(message)
        self.encoder.seq = self._peer_sequences.get(address, 0)
        data = super().pack(message)
        self._peer_sequences[address] = self.encoder.seq
        return data

    def fileno(self) -> int:
        return self.sock.fileno()

    def send_raw(self, data: bytes, address: tuple[str, int], record: bool = True) -> bytes:
        try:
            self.sock.sendto(data, address)
        except OSError:
            self.counters.send_errors += 1
        if self.tlog is not None and record:
            self.tlog.write(data)
        return data

    # Replies go to an address learned from the vehicle's packets (a UDP socket serves many vehicles).
    learns_peers = True

    def filenos(self) -> list[int]:
        return [self.sock.fileno()]

    def decode(self, data: bytes, address, arrival_ns: int) -> list[ReceivedMessage]:
        """Decode one datagram; invalid content is counted and yields nothing, and so do frames
        whose signature is refused (counted by the signing)."""
        return self._admitted(decode_datagram(self._parser, self.counters, self.tlog, data, address, arrival_ns))

    def receive(self) -> list[ReceivedMessage]:
        """What is waiting, up to :data:`DATAGRAMS_PER_RECEIVE` datagrams: a sender that floods the
        socket cannot hold the caller's loop (the rest waits for the next call, or the kernel drops it)."""
        out = []
        for _ in range(DATAGRAMS_PER_RECEIVE):
            try:
                data, address = self.sock.recvfrom(4096)
            except (BlockingIOError, InterruptedError):
                return out
            except OSError:  # e.g. ICMP port unreachable reported on a later call
                continue
            out.extend(self.decode(data, address, time.monotonic_ns()))
        return out

    def close(self) -> None:
        self.sock.close()


def waiting_datagrams(sock: socket.socket, limit: int | None = None):
    """The datagrams waiting on a non-blocking UDP socket, as ``(data, address)``, at most ``limit``.
    Ends at the first error as well as when none is left (BlockingIOError): a closed socket or
    loopback's ICMP "port unreachable" must not end the caller's receive loop."""
    taken = 0
    while limit is None or taken < limit:
        try:
            yield sock.recvfrom(65536)
        except OSError:
            return
        taken += 1


def new_parser() -> mavlink.MAVLink:
    parser = mavlink.MAVLink(None)
    parser.robust_parsing = True
    return parser


def decode_datagram(parser: mavlink.MAVLink, counters: EndpointCounters, tlog: "TlogWriter | None", data: bytes,
                    address, arrival_ns: int) -> list[ReceivedMessage]:
    """Decode one datagram on its own (the parser's buffer emptied first); a datagram without a valid
    packet is counted in ``counters.bad_datagrams`` and yields nothing."""
    counters.datagrams += 1
    try:
        message = mavlink_frames.decode(data)  # the common case, one plain frame, without the byte parser
        if message is not None:
            good = [message]
        else:
            parser.buf = bytearray()
            parser.buf_index = 0
            good = [m for m in parser.parse_buffer(data) or [] if m.get_type() != "BAD_DATA"]
    except Exception:  # pymavlink raises on some malformed input even in robust mode
        good = []
    if not good:
        counters.bad_datagrams += 1
        return []
    counters.messages += len(good)
    if tlog is not None:
        tlog.write(data)
    return [ReceivedMessage(m, address, arrival_ns, bytes(m.get_msgbuf())) for m in good]


_V1, _V2 = mavlink.PROTOCOL_MARKER_V1, mavlink.PROTOCOL_MARKER_V2
_SIGNED = mavlink.MAVLINK_IFLAG_SIGNED


def message_id(frame: bytes) -> int | None:
    """The message id in a MAVLink frame's header (v2: 24 bits at bytes 7-9; v1: byte 5), or None
    for bytes too short to be a frame's or without a start marker. The frame is not checked."""
    if len(frame) >= 10 and frame[0] == _V2:
        return frame[7] | frame[8] << 8 | frame[9] << 16
    if len(frame) >= 6 and frame[0] == _V1:
        return frame[5]
    return None


class StreamDecoder:
    """MAVLink frames out of a byte stream (TCP, serial), where a frame may span reads.

    Framed here rather than by ``MAVLink.parse_buffer``: on a frame that fails its CRC, pymavlink's
    robust parsing drops the whole length the bad header claims (up to 280 bytes, good frames behind
    it included); this drops one byte and looks for the next start marker, as a receiver must on a
    noisy radio. Each frame is checked by ``MAVLink.decode`` (length, CRC with the message's
    crc_extra). A frame of a message this dialect does not know cannot be checked (pymavlink returns
    it undecoded, CRC unread) and counts as bad like any other byte that is no frame. Counts go into
    a :class:`StreamCounters`; good frames into the tlog.
    """

    def __init__(self, counters: StreamCounters, tlog: "TlogWriter | None" = None):
        self.counters = counters
        self.tlog = tlog
        self._parser = new_parser()
        self._buf = bytearray()
        self._in_junk = False

    def reset(self) -> None:
        """Forget a partial frame (the stream was reconnected: its rest will not come)."""
        self._buf.clear()
        self._in_junk = False

    def _junk(self, count: int) -> None:
        self.counters.bad_bytes += count
        if not self._in_junk:
            self.counters.bad_datagrams += 1
            self._in_junk = True

    def feed(self, data: bytes, address, arrival_ns: int) -> list[ReceivedMessage]:
        self.counters.datagrams += 1
        buf = self._buf
        buf += data
        good, i, n = [], 0, len(buf)
        while i < n:
            marker = buf[i]
            if marker != _V2 and marker != _V1:
                ends = [j for j in (buf.find(_V2, i), buf.find(_V1, i)) if j >= 0]
                j = min(ends) if ends else n
                self._junk(j - i)
                i = j
                continue
            if n - i < 3:
                break  # the length (and MAVLink 2's flags) not in yet
            if marker == _V2:
                flags = buf[i + 2]
                if flags & ~_SIGNED:  # an incompatibility flag nobody defines: not a frame
                    self._junk(1)
                    i += 1
                    continue
                length = buf[i + 1] + mavlink.HEADER_LEN_V2 + 2 + (mavlink.MAVLINK_SIGNATURE_BLOCK_LEN if flags & _SIGNED else 0)
            else:
                length = buf[i + 1] + mavlink.HEADER_LEN_V1 + 2
            if n - i < length:
                break  # the rest of the frame comes with a later read
            try:
                msg = self._parser.decode(bytearray(buf[i:i + length]))
            except Exception:  # MAVError (CRC, length) or anything else pymavlink raises on bad input
                msg = None
            if msg is None or isinstance(msg, (mavlink.MAVLink_bad_data, mavlink.MAVLink_unknown)):
                self._junk(1)
                i += 1
                continue
            self._in_junk = False
            good.append((msg, bytes(buf[i:i + length])))
            i += length
        del buf[:i]
        self.counters.messages += len(good)
        if self.tlog is not None:
            for _, frame in good:
                self.tlog.write(frame)
        return [ReceivedMessage(msg, address, arrival_ns, frame) for msg, frame in good]


_TLOG_STAMP = struct.Struct(">Q")


class TlogWriter:
    """A MAVLink telemetry log: each record is an 8-byte big-endian µs timestamp (since 1970) and a packet.

    Thread-safe; readable by ``mavutil.mavlink_connection(path)`` and ``mavlogdump.py``.
    """

    # Records are kept in memory and written this many at a time: a write per packet would sit on
    # the telemetry-to-setpoint path of the ground station (six packets a control period at n = 3).
    BATCH = 512

    def __init__(self, path: str | Path):
        self._file = open(path, "wb")
        self._lock = threading.Lock()
        self._pending: list[bytes] = []
        self.records = 0

    def write(self, packet: bytes, t_us: int | None = None) -> None:
        stamp = _TLOG_STAMP.pack(int(time.time() * 1e6) if t_us is None else t_us)
        with self._lock:
            if self._file.closed:
                return
            self._pending += (stamp, packet)
            self.records += 1
            if len(self._pending) >= 2 * self.BATCH:
                self._write_pending()

    def flush(self) -> None:
        with self._lock:
            if not self._file.closed:
                self._write_pending()
                self._file.flush()

    def _write_pending(self) -> None:
        self._file.write(b"".join(self._pending))
        self._pending.clear()

    def close(self) -> None:
        with self._lock:
            if not self._file.closed:
                self._write_pending()
                self._file.close()


# --- message builders and readers (frames: NED / FRD, quaternion [w, x, y, z]) ---------


def attitude_target(time_boot_ms: int, target_system: int, q: np.ndarray, body_rate: np.ndarray, throttle: float,
                    type_mask: int = 0):
    """SET_ATTITUDE_TARGET with attitude quaternion ``q = [w, x, y, z]`` (body FRD to NED, see
    :func:`protocol.geometry.rotation_to_quaternion`), body rates (rad/s) and normalized thrust; type_mask 0
    unless told (PX4 is sent ALL_RATES: see gcs.autopilots.px4)."""
    return mavlink.MAVLink_set_attitude_target_message(
        int(time_boot_ms) & 0xFFFFFFFF, target_system, AUTOPILOT_COMPONENT_ID, int(type_mask),
        [float(v) for v in q], float(body_rate[0]), float(body_rate[1]), float(body_rate[2]), float(throttle),
    )


def command_long(target_system: int, command: int, *params: float, confirmation: int = 0):
    p = list(params) + [0.0] * (7 - len(params))
    return mavlink.MAVLink_command_long_message(target_system, AUTOPILOT_COMPONENT_ID, command, confirmation, *p)


def gcs_heartbeat():
    return mavlink.MAVLink_heartbeat_message(
        mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, mavlink.MAV_STATE_ACTIVE, 3
    )


def statustext(severity: int, text: str):
    return mavlink.MAVLink_statustext_message(severity, text.encode()[:50])


STATUSTEXT_CHUNK = 50


def statustext_chunks(severity: int, text: str, message_id: int) -> list:
    """A text longer than one STATUSTEXT as MAVLink 2 sends it: chunks of 50 bytes with the same ``id``
    (non-zero) and ``chunk_seq`` 0, 1, ... (common.xml STATUSTEXT; PX4 ``streams/STATUSTEXT.hpp``)."""
    data = text.encode()
    if len(data) <= STATUSTEXT_CHUNK:
        return [statustext(severity, text)]
    return [mavlink.MAVLink_statustext_message(severity, data[k:k + STATUSTEXT_CHUNK], message_id, seq)
            for seq, k in enumerate(range(0, len(data), STATUSTEXT_CHUNK))]


def attitude_from_message(msg) -> tuple[np.ndarray, np.ndarray]:
    """(R (3,3), body rates (3,)) of an ATTITUDE_QUATERNION message."""
    q = np.array([msg.q1, msg.q2, msg.q3, msg.q4])
    return quaternion_to_rotation(q), np.array([msg.rollspeed, msg.pitchspeed, msg.yawspeed])


def is_finite_message(msg, fields) -> bool:
    return all(math.isfinite(float(x)) for f in fields for x in np.atleast_1d(getattr(msg, f)))


@dataclass
class ModeFlags:
    armed: bool
    custom_mode: int


def heartbeat_flags(msg) -> ModeFlags:
    return ModeFlags(bool(msg.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED), int(msg.custom_mode))

