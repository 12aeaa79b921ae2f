"""Per-vehicle MAVLink connections: connection strings in pymavlink's syntax, and their transports.

A vehicle's ``connection`` in the system description (see :mod:`.system`) is one of::

    udpin:HOST:PORT      bind HOST:PORT; peers are learned from their packets (one socket, many vehicles)
    udpout:HOST:PORT     send to HOST:PORT (a radio's UDP bridge, an autopilot listening); answers come back
    tcp:HOST:PORT        connect to a TCP server (ArduPilot SITL's serial0 is tcp:127.0.0.1:5760)
    tcpin:HOST:PORT      listen on HOST:PORT for the vehicle to connect
    serial:DEVICE:BAUD   a serial device (a telemetry radio); also DEVICE,BAUD and DEVICE as mavutil takes
                         them (/dev/ttyUSB0,57600; without a baud rate, mavutil's default 115200)

``udp:`` is ``udpin:`` (as in ``mavutil.mavlink_connection``, whose ``input`` defaults to True).

udpin is :class:`protocol.mavlink_link.UdpEndpoint`: it keeps a reply address per vehicle, which
mavutil's ``mavudp`` cannot (its ``write`` sends to every address it ever heard from). The others
are :class:`MavutilConnection`: opened by pymavlink's ``mavutil`` (``mavlink_connection`` /
``mavserial``), read and written without blocking, decoded, counted and logged as UDP is.
"""

from __future__ import annotations

import logging
import os
import re
import socket
import threading
import time
from dataclasses import dataclass

from .mavlink_link import (
    MavlinkTransport, PortInUseError, ReceivedMessage, StreamCounters, StreamDecoder, TlogWriter, UdpEndpoint,
    decode_datagram, new_encoder, new_parser,
)

log = logging.getLogger("mavlink")

KINDS = ("udpin", "udpout", "tcp", "tcpin", "serial")
BINDING = ("udpin", "tcpin")  # kinds that bind a local address (port 0: any free port)
DEFAULT_SERIAL_BAUD = 115200  # mavutil.mavlink_connection's baud default
# pymavlink schemes this ground station does not take (no per-vehicle reply address, or no use here).
UNSUPPORTED = ("udpbcast", "mcast", "uds", "unix", "ws", "wss", "wsserver", "csv")
EXAMPLES = "udpin:0.0.0.0:14550, udpout:192.168.1.10:14550, tcp:127.0.0.1:5760, tcpin:0.0.0.0:5760, serial:/dev/ttyUSB0:57600"

_HOST = re.compile(r"[A-Za-z0-9]([A-Za-z0-9.-]*[A-Za-z0-9])?")


class ConnectionStringError(ValueError):
    """A connection string that is not one of :data:`KINDS` in pymavlink's syntax; says what is wrong."""


@dataclass(frozen=True, slots=True)
class ConnectionSpec:
    """A parsed connection string. ``host``/``port`` for the network kinds, ``device``/``baud`` for serial."""

    kind: str
    host: str = ""
    port: int = 0
    device: str = ""
    baud: int = 0

    def __str__(self) -> str:
        return f"serial:{self.device}:{self.baud}" if self.kind == "serial" else f"{self.kind}:{self.host}:{self.port}"

    @property
    def key(self) -> tuple:
        """Vehicles whose specs have the same key share one connection (a device is one port, whatever
        the baud rate written: two rates for one device is an error, see :func:`conflict`)."""
        return ("serial", self.device) if self.kind == "serial" else (self.kind, self.host, self.port)


def parse_connection(text) -> ConnectionSpec:
    """Parse a connection string (module docstring); ConnectionStringError says what is wrong."""
    if not isinstance(text, str):
        raise ConnectionStringError(f"expected a string such as {EXAMPLES.split(', ')[0]!r}, got {text!r}")
    s = text.strip()
    if not s:
        raise ConnectionStringError(f"empty; give one of {EXAMPLES}")
    scheme, sep, rest = s.partition(":")
    scheme = scheme.lower()
    if sep and scheme in ("udpin", "udp", "udpout", "tcp", "tcpin"):
        kind = "udpin" if scheme == "udp" else scheme
        host, port = _host_port(rest, kind, s)
        return ConnectionSpec(kind, host=host, port=port)
    if sep and scheme == "serial":
        device, colon, baud = rest.rpartition(":")
        if not colon or not baud.isdigit():  # no rate given (a device name may hold colons: /dev/serial/by-path/...)
            device, baud = rest, ""
        return _serial(device, baud, s)
    if sep and scheme in UNSUPPORTED:
        raise ConnectionStringError(f"{s!r}: pymavlink's {scheme}: is not supported here; use one of {EXAMPLES}")
    if s.startswith("/") or re.fullmatch(r"(?i)COM\d+(,\d*)?", s):
        device, comma, baud = s.rpartition(",")
        if not comma or not baud.isdigit():
            device, baud = s, ""
        return _serial(device, baud, s)
    if re.fullmatch(r"[^:]+:\d+", s):
        raise ConnectionStringError(f"{s!r} gives no direction: write 'udpin:{s}' to listen there or 'udpout:{s}' "
                                    "to send there")
    raise ConnectionStringError(f"{s!r}: unknown scheme {scheme + ':' if sep else s!r}; expected one of "
                                f"{', '.join(k + ':' for k in KINDS)} or a serial device path (e.g. {EXAMPLES})")


def _host_port(rest: str, kind: str, s: str) -> tuple[str, int]:
    parts = rest.split(":")
    if len(parts) != 2:
        raise ConnectionStringError(f"{s!r}: expected {kind}:HOST:PORT (mavutil splits on ':'; IPv6 addresses "
                                    "are not supported)")
    host, port_text = parts[0].strip(), parts[1].strip()
    if not host:
        raise ConnectionStringError(f"{s!r}: no host (e.g. {kind}:{'0.0.0.0' if kind in BINDING else '127.0.0.1'}:"
                                    f"{port_text or 14550})")
    if not _HOST.fullmatch(host):
        raise ConnectionStringError(f"{s!r}: {host!r} is not an IPv4 address or host name")
    if not port_text.isdigit() or int(port_text) > 65535:
        raise ConnectionStringError(f"{s!r}: port {port_text!r} is not a number in 0..65535")
    port = int(port_text)
    if port == 0 and kind not in BINDING:
        raise ConnectionStringError(f"{s!r}: port 0 (any free port) only makes sense for a local address "
                                    f"({', '.join(BINDING)}); {kind} needs the peer's port")
    if host == "0.0.0.0" and kind not in BINDING:
        raise ConnectionStringError(f"{s!r}: 0.0.0.0 is a listening address; {kind} needs the peer's address")
    return host, port


def _serial(device: str, baud: str, s: str) -> ConnectionSpec:
    device = device.strip()
    if not device:
        raise ConnectionStringError(f"{s!r}: no serial device (e.g. serial:/dev/ttyUSB0:57600)")
    rate = int(baud) if baud else DEFAULT_SERIAL_BAUD
    if not 0 < rate <= 20_000_000:
        raise ConnectionStringError(f"{s!r}: baud rate {rate} is not a positive rate")
    return ConnectionSpec("serial", device=device, baud=rate)


def conflict(a: ConnectionSpec, b: ConnectionSpec) -> str | None:
    """Why two different connections cannot both be opened, or None."""
    if a.kind == "serial" and b.kind == "serial" and a.device == b.device and a.baud != b.baud:
        return f"one serial device at two baud rates ({a.baud} and {b.baud})"
    if (a.kind == b.kind and a.kind in BINDING and a.port == b.port and a.port != 0 and a.host != b.host
            and "0.0.0.0" in (a.host, b.host)):
        return f"both bind {a.kind} port {a.port} ({a.host} and {b.host}); write the same string to share one socket"
    return None


# --- transports ----------------------------------------------------------------------

RECONNECT_PERIOD_S = 1.0   # how often a lost tcp/serial/udpout connection is opened again
# Bytes queued beyond what the kernel took, for a stream slower than what is sent: packets beyond are
# dropped (counted), not delayed. A 57600-baud radio carries 5.8 kB/s, and one vehicle's setpoints at
# 200 Hz are 10 kB/s: a deeper queue would only make every setpoint later.
SEND_QUEUE_LIMIT = 4096
READS_PER_RECEIVE = 64     # reads per receive(): a peer that floods cannot hold the loop


_IMPORT_LOCK = threading.Lock()


def _mavutil():
    """pymavlink.mavutil, imported on first use: it costs half a second (it loads the v1.0 'all'
    dialect at import) and sets MAVLINK_DIALECT in the environment if unset, which child processes
    (a plant, MAVProxy) would then inherit; the variable is put back as it was. Under a lock: the
    dialing threads import it too."""
    with _IMPORT_LOCK:
        had = "MAVLINK_DIALECT" in os.environ
        from pymavlink import mavutil

        if not had:
            os.environ.pop("MAVLINK_DIALECT", None)
        return mavutil


class MavutilConnection(MavlinkTransport):
    """One udpout, tcp, tcpin or serial connection, opened by pymavlink's mavutil, that never blocks.

    mavutil opens it (``mavutil.mavlink_connection`` for the network kinds, ``mavutil.mavserial`` for a
    device: ``mavlink_connection`` would take a device name with a ':' for UDP and an existing file for
    a log); the bytes are then read and written on the socket or ``serial.Serial`` it opened
    (``.port``; ``.listen`` for tcpin), not through its ``recv``/``write``, because
    (pymavlink/mavutil.py):

    - ``mavtcp.recv`` returns b"" both when nothing is waiting and at end of stream (``handle_eof``
      only prints, or with ``autoreconnect`` reconnects blocking, sleeping between tries);
    - ``mavtcpin.recv`` never notices a client that closed, so it never accepts the next one;
    - ``mavtcp.write`` sends without checking how much went (a partial packet corrupts the stream),
      ``mavudp.write`` swallows every error, ``mavserial.write`` prints "Device ... is dead" and
      blocks while the device's buffer is full (pyserial's ``Serial.write`` waits for it to drain).

    Opening (``mavtcp.do_connect`` connects a blocking socket; a serial port may be missing) runs on a
    short-lived thread, retried every :data:`RECONNECT_PERIOD_S` until it works, so a vehicle that is
    not up yet, or a TCP peer or radio that went away, is reported and reconnected, never raised into
    the loop. tcpin binds at once (PortInUseError if taken) and takes the newest client that connects.
    While not connected, sends are counted in ``counters.send_errors`` and dropped (stale setpoints
    are not replayed). Streams are framed by :class:`~protocol.mavlink_link.StreamDecoder`, udpout
    datagrams decoded one by one as :class:`~protocol.mavlink_link.UdpEndpoint` does.
    """

    learns_peers = False  # replies go to the one peer of the connection

    def __init__(self, spec: ConnectionSpec, system_id: int, component_id: int, tlog: TlogWriter | None = None):
        if spec.kind not in KINDS or spec.kind == "udpin":
            raise ValueError(f"{spec}: MavutilConnection is for {', '.join(k for k in KINDS if k != 'udpin')}")
        self.spec = spec
        self.name = str(spec)
        self.source = (system_id, component_id)
        self.encoder = new_encoder(system_id, component_id)
        self.counters = StreamCounters()
        self.tlog = tlog
        self.generation = 0  # bumped whenever the file descriptors to wait on change
        self.status = "connecting"
        self._stream = spec.kind != "udpout"
        self._decoder = StreamDecoder(self.counters, tlog) if self._stream else None
        self._parser = None if self._stream else new_parser()
        self._conn = None   # the mavutil object
        self._io = None     # the socket or serial.Serial read and written; None while not connected
        self._peer = None
        self._out = bytearray()
        self._lock = threading.Lock()
        self._closed = False
        self._dialer: threading.Thread | None = None
        self._dialed = None
        self._next_dial = 0.0
        self._last_error = None
        if spec.kind == "tcpin":
            try:
                self._conn = _mavutil().mavlink_connection(f"tcpin:{spec.host}:{spec.port}", source_system=system_id,
                                                           source_component=component_id)
            except OSError as exc:
                raise PortInUseError(f"cannot listen on TCP {spec.host}:{spec.port}: {exc.strerror or exc}") from exc
            self.status = "waiting for the vehicle to connect"
        else:
            self._dial_start()

    # -- state -----------------------------------------------------------------------

    @property
    def connected(self) -> bool:
        return self._io is not None

    @property
    def address(self) -> tuple:
        """The local address listened on (tcpin), else the peer named: (host, port) or (device, baud)."""
        if self.spec.kind == "tcpin":
            return self._conn.listen.getsockname()[:2] if self._conn is not None else (self.spec.host, self.spec.port)
        return (self.spec.device, self.spec.baud) if self.spec.kind == "serial" else (self.spec.host, self.spec.port)

    @property
    def peer(self) -> tuple | None:
        """Who is at the other end now (None while not connected)."""
        return self._peer

    def filenos(self) -> list[int]:
        fds = [self._conn.listen.fileno()] if self.spec.kind == "tcpin" and self._conn is not None else []
        if self._io is not None:
            fds.append(self._io.fileno())
        return fds

    # -- opening ---------------------------------------------------------------------

    def _dial_start(self) -> None:
        self._dialer = threading.Thread(target=self._dial, name=f"mavlink {self.name}", daemon=True)
        self._dialer.start()

    def _dial(self) -> None:
        try:
            result = (self._open(), None)
        except Exception as exc:  # refused, unreachable, no such device, unresolvable name, ...
            result = (None, exc)
        with self._lock:
            if self._closed:
                if result[0] is not None:
                    _close_quietly(result[0][0])
                return
            self._dialed = result

    def _open(self):
        """(mavutil object, what to read and write, peer); runs on the dialing thread."""
        mavutil = _mavutil()
        spec, (sysid, compid) = self.spec, self.source
        if spec.kind == "serial":
            conn = mavutil.mavserial(spec.device, baud=spec.baud, source_system=sysid, source_component=compid)
            conn.port.timeout = 0  # mavserial opens with timeout=0 already: reads return what is there
            return conn, conn.port, (spec.device, spec.baud)
        if spec.kind == "tcp":
            # retries=0: one attempt (mavtcp.do_connect); the retrying is ours, without its sleeps and prints.
            conn = mavutil.mavlink_connection(f"tcp:{spec.host}:{spec.port}", source_system=sysid,
                                              source_component=compid, retries=0, autoreconnect=False)
            return conn, conn.port, conn.port.getpeername()[:2]
        conn = mavutil.mavlink_connection(f"udpout:{spec.host}:{spec.port}", source_system=sysid,
                                          source_component=compid)
        # Resolved once here: mavudp.write would resolve (and may block) on the first send.
        return conn, conn.port, (socket.gethostbyname(spec.host), spec.port)

    def _take_dialed(self) -> None:
        if self._dialer is None or self._dialer.is_alive():
            return
        self._dialer = None
        with self._lock:
            result, self._dialed = self._dialed, None
        opened, error = result if result is not None else (None, RuntimeError("the dialing thread ended"))
        if opened is None:
            reason = _reason(error)
            self.status = f"not connected: {reason}"
            if reason != self._last_error:
                log.warning("%s: cannot connect (%s); trying again every %g s", self.name, reason, RECONNECT_PERIOD_S)
                self._last_error = reason
            self._next_dial = time.monotonic() + RECONNECT_PERIOD_S
            return
        self._conn, self._io, self._peer = opened
        self._connected_now()

    def _connected_now(self) -> None:
        again = self.counters.connects > 0 or self._last_error is not None
        self.counters.connects += 1
        self.generation += 1
        self._last_error = None
        self._out.clear()
        if self._decoder is not None:
            self._decoder.reset()
        self.status = f"connected to {_format(self._peer)}"
        # A recovery is told as loudly as the failure before it was.
        (log.warning if again else log.info)("%s: %s", self.name, self.status)

    def _lost(self, reason: str) -> None:
        """The peer went away: report it, drop what was queued, reconnect (or wait for a new client)."""
        self.counters.disconnects += 1
        self.generation += 1
        _close_quietly(self._io)
        self._io, self._peer = None, None
        self._out.clear()
        if self._decoder is not None:
            self._decoder.reset()
        if self.spec.kind == "tcpin":
            self._conn.port, self._conn.fd = None, self._conn.listen.fileno()  # as mavtcpin.recv leaves it
            self.status = f"client gone ({reason}); waiting for the vehicle to connect"
            log.warning("%s: %s", self.name, self.status)
            return
        _close_quietly(self._conn)
        self._conn = None
        self.status = f"lost: {reason}"
        self._last_error = reason
        log.warning("%s: connection lost (%s); reconnecting every %g s", self.name, reason, RECONNECT_PERIOD_S)
        self._next_dial = time.monotonic()

    def _accept(self) -> None:
        """tcpin: take a waiting client; a newer one replaces the current (the vehicle reconnected)."""
        try:
            sock, addr = self._conn.listen.accept()
        except OSError:  # nobody waiting (EAGAIN), or a client that gave up before we got to it
            return
        sock.setblocking(False)
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        if self._io is not None:
            log.warning("%s: a new client (%s) replaces %s", self.name, _format(addr[:2]), _format(self._peer))
            _close_quietly(self._io)
            self.counters.disconnects += 1
        self._io, self._peer = sock, addr[:2]
        self._conn.port, self._conn.fd = sock, sock.fileno()  # kept consistent for mavutil's own use
        self._connected_now()

    # -- the loop's calls ------------------------------------------------------------

    def service(self) -> None:
        """Take a finished connection attempt, start the next one when due, send what is queued."""
        if self._closed:
            return
        if self.spec.kind == "tcpin":
            self._accept()
        else:
            self._take_dialed()
            if self._io is None and self._dialer is None and time.monotonic() >= self._next_dial:
                self._dial_start()
        if self._out:
            self._flush()

    def receive(self) -> list[ReceivedMessage]:
        if self.spec.kind == "tcpin" and not self._closed:
            self._accept()
        out: list[ReceivedMessage] = []
        for _ in range(READS_PER_RECEIVE):
            if self._io is None:
                break
            try:
                if self._stream:
                    data = self._read_stream()
                    if data is None:
                        self._lost("closed by the peer")
                        break
                    if not data:
                        break
                    out.extend(self._decoder.feed(data, self._peer, time.monotonic_ns()))
                else:
                    try:
                        data, address = self._io.recvfrom(65535)
                    except (BlockingIOError, InterruptedError):
                        break
                    except ConnectionRefusedError:  # ICMP port unreachable for an earlier send: nobody there yet
                        continue
                    out.extend(decode_datagram(self._parser, self.counters, self.tlog, data, address[:2],
                                               time.monotonic_ns()))
            except Exception as exc:  # OSError, serial.SerialException (a radio unplugged): never into the loop
                self._lost(_reason(exc))
                break
        return self._admitted(out)

    def _read_stream(self) -> bytes | None:
        """What is waiting (b"" if nothing), None at end of stream."""
        if self.spec.kind == "serial":
            return bytes(self._io.read(65536))  # pyserial raises SerialException for a device gone
        try:
            data = self._io.recv(65536)
        except (BlockingIOError, InterruptedError):
            return b""
        return data if data else None

    def send_raw(self, data: bytes, address=None, record: bool = True) -> bytes:
        """Send a packed message to the connection's peer (``address`` is not used: there is one)."""
        if self.tlog is not None and record:
            self.tlog.write(data)
        if self._io is None:
            self.counters.send_errors += 1
            return data
        if not self._stream:
            try:
                self._io.sendto(data, self._peer)
            except OSError:
                self.counters.send_errors += 1
            return data
        if len(self._out) + len(data) > SEND_QUEUE_LIMIT:  # the peer stopped reading: drop whole packets
            self.counters.send_errors += 1
            return data
        self._out += data
        self._flush()
        return data

    def _flush(self) -> None:
        try:
            while self._out:
                if self.spec.kind == "serial":
                    # os.write on pyserial's descriptor (opened O_NONBLOCK): Serial.write with
                    # write_timeout=0 retries EAGAIN in a busy loop until the device drains.
                    try:
                        sent = os.write(self._io.fileno(), self._out)
                    except (BlockingIOError, InterruptedError):
                        sent = 0
                else:
                    try:
                        sent = self._io.send(self._out)
                    except (BlockingIOError, InterruptedError):
                        sent = 0
                if sent <= 0:
                    return  # the rest when the peer has taken some (next service())
                del self._out[:sent]
        except Exception as exc:  # reset, broken pipe, device gone
            self._lost(_reason(exc))

    def close(self) -> None:
        with self._lock:
            self._closed = True
        _close_quietly(self._io)
        _close_quietly(self._conn)
        self._io = self._conn = None


def open_connection(spec: ConnectionSpec, system_id: int, component_id: int, tlog: TlogWriter | None = None):
    """The transport of ``spec``: a UdpEndpoint for udpin, a MavutilConnection otherwise."""
    if spec.kind == "udpin":
        return UdpEndpoint((spec.host, spec.port), system_id, component_id, tlog)
    return MavutilConnection(spec, system_id, component_id, tlog)


def _close_quietly(thing) -> None:
    if thing is None:
        return
    try:
        thing.close()
    except Exception:
        pass


def _reason(exc) -> str:
    text = getattr(exc, "strerror", None) or str(exc) or type(exc).__name__
    return text


def _format(address) -> str:
    if isinstance(address, tuple) and len(address) == 2:
        return f"{address[0]}:{address[1]}"
    return str(address)
