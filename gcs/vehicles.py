"""The ground station's MAVLink side: each vehicle on its connection, told apart by system id.

By default one UDP socket (``--bind``) serves all vehicles; a vehicle whose system description
names a ``connection`` (udpin, udpout, tcp, tcpin, serial: :mod:`protocol.mavlink_connections`)
is on that one instead, shared with the vehicles that name the same. Works the same against the
simulated plant, ArduPilot SITL or real autopilots: vehicles are found by their HEARTBEATs,
every command is a COMMAND_LONG with ``target_system`` set, retried until its COMMAND_ACK, and
everything for a vehicle goes out on its own connection (to the address it was heard from, on a
UDP socket serving several). A vehicle's telemetry is only taken from its own connection and
from one address at a time: a second source claiming its system id is counted and flagged.
Each vehicle's telemetry times are its own clock's; :mod:`.clocks` maps them onto the
reference clock (TIMESYNC), and ``attitude_time_ms``/``position_time_ms`` are on that clock.
"""

from __future__ import annotations

import logging
import math
import select
import socket
import struct
import time
from dataclasses import dataclass, field

import numpy as np

from protocol.geometry import rotation_to_quaternion

from .address_takeover import SOURCE_TAKEOVER_S, AddressTakeover
from .clocks import ReferenceClock, VehicleClock
from protocol.mavlink_connections import ConnectionSpec, open_connection, parse_connection
from protocol.mavlink_link import (
    AUTOPILOT_COMPONENT_ID, GCS_COMPONENT_ID, GCS_SYSTEM_ID, TlogWriter, UdpEndpoint, attitude_from_message,
    attitude_target, command_long, gcs_heartbeat, mavlink,
)

log = logging.getLogger("gcs")

RESULT_NAMES = {0: "accepted", 1: "temporarily rejected", 2: "denied", 3: "unsupported", 4: "failed", 5: "in progress"}


# Commands and parameter sets are resent until acknowledged: every 0.5 s (well above a radio's
# round trip), up to 20 times. Over a link that loses half the packets each way a try succeeds one
# time in four, and 20 tries fail 0.3 % of the time where 4 failed 32 %.
COMMAND_TIMEOUT_S = 0.5
COMMAND_RETRIES = 19

# A sample whose time, mapped onto the reference clock, is this far past its own arrival is not one:
# nothing is measured after it arrives. The mapping errs by tens of milliseconds at most (45 ms seen
# on the stand with three ArduCopter firmwares in lockstep, 1-6 ms in flight); a
# forged or corrupt time_boot_ms, taken, would make every true sample after it look stale and move
# the flight's clock with it. Dropped and counted (future_samples).
FUTURE_SAMPLE_LIMIT_MS = 1000
FUTURE_RESYNC_S = 0.2  # a vehicle sending such samples is asked for its time again, at most this often
# A sample this much older than the newest taken from the vehicle is no late packet (UDP reorders by
# milliseconds): the vehicle rebooted on the same connection (a serial radio, TCP, its UDP port), and
# its samples are ordered, and its clock mapped, afresh. Kept older, they would all be "stale" until
# the new boot clock passed the old one.
BOOT_RESTART_MS = 5000


class VehicleError(RuntimeError):
    """A vehicle did not do what it was asked (no answer, or a refusal); says which and what."""


def _param_name(param_id) -> str:
    return param_id.rstrip("\x00") if isinstance(param_id, str) else param_id.decode(errors="replace").rstrip("\x00")


@dataclass
class VehicleTelemetry:
    """What the ground station knows of one vehicle, newest first."""

    system_id: int
    address: tuple | None = None
    last_heartbeat_ns: int = 0
    heartbeats: int = 0  # the autopilot's HEARTBEATs received: waits that a HEARTBEAT ends count them
    armed: bool = False
    custom_mode: int = -1
    autopilot: int = -1  # HEARTBEAT.autopilot (MAV_AUTOPILOT): who we are talking to
    attitude: np.ndarray | None = None  # (3, 3) body FRD to NED
    body_rate: np.ndarray | None = None  # (3,) rad/s
    attitude_boot_ms: int = -1  # the vehicle's own stamp (its boot clock): orders its samples
    attitude_arrival_ms: int = -1  # reference time of its arrival, for a vehicle whose clock is not mapped
    attitude_arrival_ns: int = 0
    position: np.ndarray | None = None  # (3,) m NED
    velocity: np.ndarray | None = None
    position_boot_ms: int = -1
    position_arrival_ms: int = -1
    clock: VehicleClock = field(default_factory=VehicleClock)
    acks: dict = field(default_factory=dict)  # command id -> (result, arrival ns)
    params: dict = field(default_factory=dict)
    param_errors: dict = field(default_factory=dict)  # name -> MAV_PARAM_ERROR (PX4's PARAM_ERROR)
    statustext: list = field(default_factory=list)
    statustext_id: int = 0  # id of the last STATUSTEXT, whose chunks are joined
    stale_samples: int = 0  # telemetry older than what we had, dropped
    ekf_flags: int | None = None  # the newest EKF_STATUS_REPORT's flags (ArduPilot), once asked for
    last_packet_ns: int = 0  # arrival of the last packet taken from it (any message)
    foreign_packets: int = 0  # packets with its system id from another connection or address, dropped
    address_changes: int = 0  # times its replies moved to a new address (a restart on a new port)
    takeover: AddressTakeover = field(default_factory=AddressTakeover)  # challenges to addresses claiming it
    future_samples: int = 0  # telemetry stamped later than it arrived (FUTURE_SAMPLE_LIMIT_MS), dropped
    future_resync_ns: int = 0  # when such a sample last made us ask the vehicle's time
    boot_restarts: int = 0  # samples far older than the newest (BOOT_RESTART_MS): a reboot, followed

    # Sample times on the reference clock, mapped when asked (the mapping improves as exchanges come).
    @property
    def attitude_time_ms(self) -> int:
        if self.attitude_boot_ms < 0:
            return -1
        return self.clock.reference_ms(self.attitude_boot_ms) if self.clock.synced else self.attitude_arrival_ms

    @property
    def position_time_ms(self) -> int:
        if self.position_boot_ms < 0:
            return -1
        return self.clock.reference_ms(self.position_boot_ms) if self.clock.synced else self.position_arrival_ms


@dataclass(eq=False)
class VehicleConnection:
    """One connection and the vehicles on it: ``transport`` is a UdpEndpoint (udpin, ``--bind``) or a
    :class:`protocol.mavlink_connections.MavutilConnection`."""

    name: str  # the system description's connection string, or "--bind udpin:HOST:PORT"
    transport: object
    vehicle_ids: list = field(default_factory=list)


class VehicleLinks:
    """All vehicles of a system, each on its connection; by default one local UDP socket (``bind``, the
    GCS port 14550) for all.

    ``connections``: each vehicle's connection (a ConnectionSpec, a connection string, or None for the
    ``bind`` socket), as a sequence in ``vehicle_ids``' order (``System.connections``) or a dict by
    system id. Vehicles with equal connections share one; a udpin equal to ``bind`` is that socket.
    The ``bind`` socket is only opened if some vehicle is on it.
    """

    def __init__(self, vehicle_ids, bind=("127.0.0.1", 14550), tlog: TlogWriter | None = None,
                 reference: ReferenceClock | None = None, connections=None, signing=None):
        ids = [int(v) for v in vehicle_ids]
        self.vehicles = {vid: VehicleTelemetry(vid) for vid in ids}
        specs = _per_vehicle(ids, connections)
        self.connections: list[VehicleConnection] = []
        self._route: dict[int, VehicleConnection] = {}
        by_key: dict[tuple, VehicleConnection] = {}
        bind_key = ("udpin", str(bind[0]), int(bind[1]))
        try:
            for vid in ids:
                spec = specs[vid]
                # Port 0 asks for a free port: two such sockets are two sockets, --bind's and a named one.
                key = ("--bind",) if spec is None else (spec.key if spec.key != bind_key or bind_key[2] == 0
                                                        else ("--bind",))
                if key not in by_key:
                    if key == ("--bind",):
                        transport = UdpEndpoint(tuple(bind), GCS_SYSTEM_ID, GCS_COMPONENT_ID, tlog)
                        name = "--bind udpin:%s:%d" % transport.address[:2]  # the port bound, if 0 was asked
                    else:
                        name, transport = str(spec), open_connection(spec, GCS_SYSTEM_ID, GCS_COMPONENT_ID, tlog)
                    by_key[key] = VehicleConnection(name, transport)
                    self.connections.append(by_key[key])
                by_key[key].vehicle_ids.append(vid)
                self._route[vid] = by_key[key]
        except Exception:
            for c in self.connections:
                c.transport.close()
            raise
        # Signed: every connection with a link id of its own (its index), one stream table for all.
        self.signing = signing
        if signing is not None:
            for link_id, c in enumerate(self.connections):
                c.transport.use_signing(signing, link_id)
        # What code written for one socket reads (its address, counters, encoder): the --bind socket,
        # or the first vehicle's connection when no vehicle is on it. Totals over every connection:
        # bad_datagrams; each one's: connection_of(vid).transport.counters.
        self.endpoint = by_key[("--bind",)].transport if ("--bind",) in by_key else self.connections[0].transport
        self._dialing = [c.transport for c in self.connections if not c.transport.learns_peers]
        self._poller = None  # an epoll over every connection's descriptors, when there is more than one
        self._poller_fds: list[int] = []
        self._poller_generation = -1
        self._idle = None
        self.reference = reference  # None: no reference clock (tests that only talk MAVLink)
        self.held_replies: list = []  # lockstep flight: TIMESYNC answers to earlier ticks, for time_held_replies
        self.unknown_sources = 0
        self.unknown_systems: set[int] = set()  # vehicles heard whose system id is not in the description
        self.foreign_sources: dict[tuple[int, str], int] = {}  # (system id, where from) -> packets dropped
        self.handler_errors: dict[str, int] = {}  # "TYPE: Exception" -> messages that could not be handled
        self.setpoints_sent = 0
        self._next_heartbeat = 0.0
        # Called on every service() while set-up waits (PX4's pre-arm setpoint stream): see .setup.
        self.keepalive = None

    def connection_of(self, system_id: int) -> VehicleConnection:
        """The connection vehicle ``system_id`` is on."""
        return self._route[system_id]

    def connection_status(self) -> dict[str, str]:
        """Each connection's state, by name ("connected to 127.0.0.1:5760", "lost: ...", "listening")."""
        return {c.name: getattr(c.transport, "status", None) or "listening on %s:%d" % c.transport.address[:2]
                for c in self.connections}

    @property
    def bad_datagrams(self) -> int:
        """Datagrams (or runs of stream bytes) that held no valid packet, on every connection."""
        return sum(c.transport.counters.bad_datagrams for c in self.connections)

    # -- waiting ---------------------------------------------------------------------

    def _filenos(self) -> list[int]:
        return [fd for c in self.connections for fd in c.transport.filenos()]

    def fileno(self) -> int:
        """A descriptor that is readable when any connection has input, for ``select([links], ...)``:
        the socket itself when there is one connection with one descriptor (as before), else an epoll
        descriptor over all of them, kept up to date as TCP and serial links reconnect (Linux; where
        there is no epoll, the first connection's descriptor: :meth:`wait` waits on all)."""
        if len(self.connections) == 1 and not self._dialing:
            return self.endpoint.fileno()
        if not hasattr(select, "epoll"):
            fds = self._filenos()
            if fds:
                return fds[0]
            if self._idle is None:  # nothing up: a descriptor that never becomes readable
                self._idle = socket.socketpair()
            return self._idle[0].fileno()
        generation = sum(t.generation for t in self._dialing)
        if self._poller is None or generation != self._poller_generation:
            self._poller_generation = generation
            if self._poller is None:
                self._poller = select.epoll()
            for fd in self._poller_fds:
                try:
                    self._poller.unregister(fd)
                except OSError:  # closed since: epoll dropped it by itself
                    pass
            self._poller_fds = self._filenos()
            for fd in self._poller_fds:
                self._poller.register(fd, select.EPOLLIN)
        return self._poller.fileno()

    def wait(self, timeout_s: float) -> bool:
        """Until some connection has input or ``timeout_s`` passed; True if input is waiting."""
        fds = self._filenos()
        if not fds:  # every connection down and reconnecting
            time.sleep(timeout_s)
            return False
        return bool(select.select(fds, [], [], timeout_s)[0])

    # -- receiving -------------------------------------------------------------------

    def service(self) -> int:
        """Read everything waiting, send our heartbeat when due; returns the number of messages."""
        for transport in self._dialing:
            connects = transport.counters.connects
            transport.service()  # reconnects, queued stream bytes
            if transport.counters.connects != connects:
                transport.send(gcs_heartbeat())  # at once: a vehicle reached by udpout learns us from it
        now = time.monotonic()
        if now >= self._next_heartbeat:
            self._next_heartbeat = now + 1.0
            self._send_heartbeats()
        count = 0
        for connection in self.connections:
            received = connection.transport.receive()
            for rx in received:
                try:
                    self._handle(rx, connection)
                except Exception as exc:  # a message no rule foresaw: counted and dropped, never the loop's end
                    self._handler_error(rx, exc)
            count += len(received)
        if self.keepalive is not None:
            self.keepalive()
        return count

    def _send_heartbeats(self) -> None:
        """Ours, once a second, on every connection: to each vehicle address heard on a UDP socket, and
        on a connection with one peer whether heard from or not (a udpout peer learns us from it)."""
        for connection in self.connections:
            transport = connection.transport
            if not transport.learns_peers:
                if transport.connected:
                    transport.send(gcs_heartbeat())
                continue
            for address in dict.fromkeys(self.vehicles[vid].address for vid in connection.vehicle_ids):
                if address is not None:
                    transport.send(gcs_heartbeat(), address)

    def _handle(self, rx, connection: VehicleConnection | None = None):
        msg = rx.message
        v = self.vehicles.get(msg.get_srcSystem())
        if v is None:
            self.unknown_sources += 1
            if msg.get_type() == "HEARTBEAT" and msg.type != mavlink.MAV_TYPE_GCS:
                self.unknown_systems.add(msg.get_srcSystem())
            return
        own = self._route[v.system_id]
        connection = connection or own
        if connection is not own:
            return self._foreign(v, f"{connection.name} from {_where(rx.address)}", f"not its connection {own.name}")
        if own.transport.learns_peers and v.address is not None:
            if rx.address != v.address:
                return self._other_address(v, own, rx)
            v.takeover.old_address_heard()
        v.address = rx.address
        v.last_packet_ns = rx.arrival_ns
        kind = msg.get_type()
        if kind == "HEARTBEAT":
            if msg.type == mavlink.MAV_TYPE_GCS:
                return
            if msg.get_srcComponent() != AUTOPILOT_COMPONENT_ID:
                return  # a camera or companion of the same system: its mode and arming are not the vehicle's
            v.last_heartbeat_ns = rx.arrival_ns
            v.heartbeats += 1
            v.armed = bool(msg.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED)
            v.custom_mode = int(msg.custom_mode)
            v.autopilot = int(msg.autopilot)
        elif kind == "ATTITUDE_QUATERNION":
            if (arrival_ms := self._in_order(v, msg, v.attitude_boot_ms, rx.arrival_ns)) is None:
                return
            attitude, rate = attitude_from_message(msg)
            if not all(math.isfinite(x) for x in (*attitude.flat, *rate)):
                v.stale_samples += 1
                return
            v.attitude, v.body_rate = attitude, rate
            v.attitude_boot_ms, v.attitude_arrival_ns = int(msg.time_boot_ms), rx.arrival_ns
            v.attitude_arrival_ms = arrival_ms
        elif kind == "LOCAL_POSITION_NED":
            if (arrival_ms := self._in_order(v, msg, v.position_boot_ms, rx.arrival_ns)) is None:
                return
            values = (msg.x, msg.y, msg.z, msg.vx, msg.vy, msg.vz)
            if not all(map(math.isfinite, values)):  # (on the floats: numpy's isfinite and all cost 6 us a message)
                v.stale_samples += 1  # NaN or inf: not a position
                return
            v.position, v.velocity = np.array(values[:3]), np.array(values[3:])
            v.position_boot_ms = int(msg.time_boot_ms)
            v.position_arrival_ms = arrival_ms
        elif kind == "TIMESYNC":
            self._timesync(v, msg, rx)
        elif kind == "EKF_STATUS_REPORT":
            v.ekf_flags = int(msg.flags)
        elif kind == "COMMAND_ACK":
            v.acks[int(msg.command)] = (int(msg.result), rx.arrival_ns)
        elif kind == "PARAM_VALUE":
            value = msg.param_value
            if v.autopilot == mavlink.MAV_AUTOPILOT_PX4 and msg.param_type == mavlink.MAV_PARAM_TYPE_INT32:
                # PX4 copies an integer's bytes into the float field (MavlinkParametersManager::send_param);
                # ArduPilot casts every type to float.
                value = struct.unpack("<i", struct.pack("<f", value))[0]
            v.params[_param_name(msg.param_id)] = value
        elif kind == "PARAM_ERROR":
            v.param_errors[_param_name(msg.param_id)] = int(msg.error)
        elif kind == "STATUSTEXT":
            text = msg.text.rstrip("\x00") if isinstance(msg.text, str) else msg.text.decode(errors="replace")
            if getattr(msg, "id", 0) and msg.chunk_seq > 0 and v.statustext and v.statustext_id == msg.id:
                v.statustext[-1] += text  # the next chunk of a long text (MAVLink 2 STATUSTEXT id / chunk_seq)
            else:
                v.statustext.append(text)
            v.statustext_id = getattr(msg, "id", 0)
            log.info("vehicle %d: %s", v.system_id, text)

    def _other_address(self, v: VehicleTelemetry, own: VehicleConnection, rx) -> None:
        """A packet with ``v``'s system id from another address on its UDP socket: dropped, unless it is
        the answer to the challenge that address was sent (:mod:`.address_takeover`); then the vehicle
        restarted there, and everything for it goes there from now on."""
        where = f"{own.name} from {_where(rx.address)}"
        silent_s = (rx.arrival_ns - v.last_packet_ns) / 1e9
        if silent_s < SOURCE_TAKEOVER_S:
            return self._foreign(v, where, f"it is heard from {_where(v.address)}")
        if v.takeover.answers(rx.address, rx.message):
            log.warning("vehicle %d: now heard from %s on %s (was %s, silent %.1f s; it answered a TIMESYNC "
                        "sent there): replies go there", v.system_id, _where(rx.address), own.name,
                        _where(v.address), silent_s)
            v.address_changes += 1
            v.address = rx.address
            v.last_packet_ns = rx.arrival_ns
            if not self._same_boot_clock(v, int(rx.message.tc1), rx.arrival_ns):
                self._rebooted(v, "its answer's clock is not the one mapped")
            return  # else a new path to the same autopilot (a mavlink-router restarted): all stays
        first = not v.takeover.pending  # said once per silence, however many ports claim it
        ts1 = v.takeover.challenge_due(rx.address, rx.arrival_ns)
        if ts1 is not None:
            own.transport.send(mavlink.MAVLink_timesync_message(0, ts1), rx.address)
            if first:
                log.warning("vehicle %d: silent %.1f s at %s, and %s claims its system id: a TIMESYNC is sent "
                            "there, and it becomes the vehicle's address only if it answers", v.system_id, silent_s,
                            _where(v.address), _where(rx.address))
        self._foreign(v, where, f"{_where(v.address)} silent {silent_s:.1f} s; it becomes the vehicle's address "
                                "only once it answers the TIMESYNC sent there")

    def _in_order(self, v: VehicleTelemetry, msg, newest_ms: int, arrival_ns: int) -> int | None:
        """A stamped sample (``time_boot_ms``) against the newest of its kind taken, ``newest_ms``: its
        arrival on the reference clock (ms) if it is to be taken, else None (stale, or from the future:
        counted). A jump back over BOOT_RESTART_MS is a reboot, followed."""
        boot_ms = msg.time_boot_ms
        if boot_ms < newest_ms - BOOT_RESTART_MS:
            self._rebooted(v, f"{msg.get_type()} stamped {boot_ms} ms after {newest_ms} ms")
            newest_ms = -1  # every stream of the vehicle starts afresh
        if boot_ms <= newest_ms:
            v.stale_samples += 1
            return None
        arrival_ms = self._arrival_ms(arrival_ns)
        if self._from_the_future(v, boot_ms, arrival_ms):
            self._future(v, msg, arrival_ms, arrival_ns)
            return None
        return arrival_ms

    def _same_boot_clock(self, v: VehicleTelemetry, tc1_ns: int, arrival_ns: int) -> bool:
        """Whether a TIMESYNC answer's ``tc1`` (the vehicle's time, ns) is where the vehicle's clock
        mapping puts it now, within BOOT_RESTART_MS: the same boot."""
        now = self.reference.now_s(arrival_ns) if self.reference is not None else None
        if not v.clock.synced or now is None:
            return False
        return abs(tc1_ns / 1e6 - v.clock.boot_ms(now * 1e3)) < BOOT_RESTART_MS

    @staticmethod
    def _rebooted(v: VehicleTelemetry, why: str) -> None:
        """A new boot clock: the samples are ordered, and the clock mapped, afresh."""
        v.boot_restarts += 1
        if v.boot_restarts <= 5:  # then only counted: a sender on the vehicle's own address could repeat it
            log.warning("vehicle %d: rebooted (%s): its telemetry is ordered and its clock mapped afresh", v.system_id, why)
        v.attitude_boot_ms = v.position_boot_ms = -1
        v.clock.restart()

    def _from_the_future(self, v: VehicleTelemetry, boot_ms: int, arrival_ms: int) -> bool:
        """Whether a sample stamped ``boot_ms`` maps to later than its arrival at reference time
        ``arrival_ms`` (by FUTURE_SAMPLE_LIMIT_MS). Not asked in a lockstep flight: the reference time is
        then the newest payload sample's tick, and through a gap in those samples the plant steps on
        with the vehicles (on our setpoints, or its lockstep timeout) while that tick stands still."""
        if not v.clock.synced or self.reference is None or self.reference.held():
            return False  # a sample's time is its arrival's (it cannot lead), or arrival has no time
        return arrival_ms >= 0 and v.clock.reference_ms(int(boot_ms)) - arrival_ms > FUTURE_SAMPLE_LIMIT_MS

    def _future(self, v: VehicleTelemetry, msg, arrival_ms: int, arrival_ns: int) -> None:
        if not v.future_samples:
            mapped_ms = v.clock.reference_ms(int(msg.time_boot_ms))
            log.warning("vehicle %d: %s stamped %d ms on its clock maps to %d ms on the reference clock, %d ms after "
                        "it arrived: dropped (and every such sample, counted)", v.system_id, msg.get_type(),
                        msg.time_boot_ms, mapped_ms, mapped_ms - arrival_ms)
        v.future_samples += 1
        # Forged, or the mapping is what is wrong: ask the vehicle for its time again (at most every
        # FUTURE_RESYNC_S), so that a wrong mapping is mended by the next answer, not kept for the flight.
        if arrival_ns - v.future_resync_ns > FUTURE_RESYNC_S * 1e9:
            v.future_resync_ns = arrival_ns
            self.request_timesync([v.system_id])

    def _handler_error(self, rx, exc: Exception) -> None:
        key = f"{rx.message.get_type()}: {type(exc).__name__}"
        if key not in self.handler_errors:
            log.error("%s from %d raised %r; dropped (and every such message from now on, counted)",
                      rx.message.get_type(), rx.message.get_srcSystem(), exc)
        self.handler_errors[key] = self.handler_errors.get(key, 0) + 1

    def _foreign(self, v: VehicleTelemetry, where: str, why: str) -> None:
        """A packet with a known vehicle's system id from elsewhere: dropped, counted, flagged once per source."""
        v.foreign_packets += 1
        key = (v.system_id, where)
        if key not in self.foreign_sources:
            log.warning("vehicle %d: packets with its system id on %s are dropped (%s): two vehicles with one "
                        "MAV_SYSID, or a second link to it?", v.system_id, where, why)
        self.foreign_sources[key] = self.foreign_sources.get(key, 0) + 1

    def _send(self, system_id: int, message) -> None:
        """``message`` on the vehicle's own connection (to the address it was heard from, on UDP)."""
        transport = self._route[system_id].transport
        address = self.vehicles[system_id].address
        if transport.learns_peers and address is None:
            transport.counters.send_errors += 1  # not heard yet: nowhere to send it on a shared socket
            return
        transport.send(message, address)

    def send_signing_key(self, system_id: int) -> None:
        """Give vehicle ``system_id`` our signing key (SETUP_SIGNING, as MAVProxy's ``signing setup``
        does): it then signs what it sends and, on every link but its USB one (ArduPilot's channel 0),
        takes only signed messages. The key travels in clear: send it only over a link nobody else
        can read (USB, loopback). Kept out of the tlog."""
        if self.signing is None:
            raise VehicleError("no signing key configured to give the vehicles")
        transport = self._route[system_id].transport
        address = self.vehicles[system_id].address
        message = mavlink.MAVLink_setup_signing_message(system_id, AUTOPILOT_COMPONENT_ID, list(self.signing.key),
                                                        self.signing.newest())
        transport.send_raw(transport.pack(message, address), address, record=False)

    def _arrival_ms(self, arrival_ns: int) -> int:
        """The reference time of an arrival: a sample's time for a vehicle whose clock is not mapped
        (the best there is for one that does not answer TIMESYNC)."""
        now = self.reference.now_s(arrival_ns) if self.reference is not None else None
        return int(round(now * 1e3)) if now is not None else -1

    def _timesync(self, v: VehicleTelemetry, msg, rx) -> None:
        if msg.tc1 != 0:  # the answer to one of our requests
            if self.reference is not None and (now := self.reference.now_s(rx.arrival_ns)) is not None:
                if self.reference.held() and msg.ts1 / 1e9 < now - 1e-6:
                    # Asked at an earlier tick of a lockstep flight: the link delayed it, and the plant sent
                    # it while it stepped on from the tick we hold. It is timed at the next tick's cycle
                    # (time_held_replies), not now: now is whichever tick we happen to hold when its
                    # datagram is read, which was the tick before or this one as the processes' timing fell.
                    self.held_replies.append((v, int(msg.tc1), int(msg.ts1)))
                    return
                v.clock.on_reply(int(msg.tc1), int(msg.ts1), now)
        else:  # the vehicle asks for our time (ArduPilot does, to measure its link): answer in ns
            self._send(v.system_id, mavlink.MAVLink_timesync_message(time.monotonic_ns(), msg.ts1))

    def time_held_replies(self, tick_s: float) -> None:
        """A lockstep flight's cycle for the tick ``tick_s``: the TIMESYNC answers to requests of earlier ticks
        read since the last cycle's are timed at this tick. They are what the plant sent after our last
        cycle's setpoints (it cannot step on before them) and before this tick's end (which the cycle's
        wait for its inputs reads before its last poll: gcs.input_wait): the answer the plant sent at this
        tick is timed at it, one it sent between two ticks (a link's jitter) up to a period late, and
        each the same in every run."""
        replies, self.held_replies = self.held_replies, []
        for v, tc1_ns, ts1_ns in replies:
            v.clock.on_reply(tc1_ns, ts1_ns, tick_s)

    def request_timesync(self, system_ids) -> None:
        """One TIMESYNC request to each vehicle, stamped with the reference time now (see .clocks)."""
        now = self.reference.now_s() if self.reference is not None else None
        if now is None:
            return
        request = mavlink.MAVLink_timesync_message(0, int(round(now * 1e9)))
        for vid in system_ids:
            if self.vehicles[vid].address is not None:
                self._send(vid, request)

    def unsynced(self) -> list[int]:
        """Vehicles whose clock has not been mapped yet (no TIMESYNC answer)."""
        return [vid for vid, v in self.vehicles.items() if not v.clock.synced]

    # -- commands --------------------------------------------------------------------

    def missing_heartbeats(self, max_age_s: float = 3.0) -> list[int]:
        now = time.monotonic_ns()
        return [vid for vid, v in self.vehicles.items() if v.address is None or now - v.last_heartbeat_ns > max_age_s * 1e9]

    def command(self, system_id: int, command: int, *params: float, timeout_s: float = COMMAND_TIMEOUT_S,
                retries: int = COMMAND_RETRIES) -> int:
        """Send COMMAND_LONG until acknowledged; returns the MAV_RESULT. Raises VehicleError without an answer."""
        v = self.vehicles[system_id]
        if v.address is None:
            raise VehicleError(f"vehicle {system_id}: no heartbeat yet, cannot send command {command}")
        for attempt in range(retries + 1):
            sent = time.monotonic_ns()
            self._send(system_id, command_long(system_id, command, *params, confirmation=attempt))
            deadline = time.monotonic() + timeout_s
            while time.monotonic() < deadline:
                self.service()
                ack = v.acks.get(command)
                if ack is not None and ack[1] >= sent:
                    return ack[0]
                time.sleep(0.002)
        raise VehicleError(f"vehicle {system_id}: no COMMAND_ACK for command {command} after {retries + 1} tries")

    def send_command(self, system_id: int, command: int, *params: float) -> None:
        """COMMAND_LONG once, not waited for (in flight): its COMMAND_ACK is recorded in ``acks`` as any."""
        self._send(system_id, command_long(system_id, command, *params))

    def send_mode(self, system_id: int, mode: tuple) -> None:
        """DO_SET_MODE(custom flag, *mode) once, not waited for (in flight), and a HEARTBEAT asked for out of
        turn (:meth:`request_message`): the vehicle's word for its mode now, not at its next 1 Hz beat."""
        self.send_command(system_id, mavlink.MAV_CMD_DO_SET_MODE, mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, *mode)
        self.request_message(system_id, mavlink.MAVLINK_MSG_ID_HEARTBEAT)

    def mode_answer_since(self, system_id: int, since_ns: int) -> int | None:
        """The result of the newest DO_SET_MODE ACK from the vehicle if it came at or after ``since_ns``
        (monotonic), else None. PX4 answers twice (gcs.autopilots.base.confirm_modes): the newest counts."""
        ack = self.vehicles[system_id].acks.get(mavlink.MAV_CMD_DO_SET_MODE)
        return ack[0] if ack is not None and ack[1] >= since_ns else None

    def command_all(self, system_ids, command: int, *params: float, what: str, timeout_s: float = COMMAND_TIMEOUT_S,
                    retries: int = COMMAND_RETRIES) -> None:
        """:meth:`command_each`, and VehicleError naming the first vehicle that refused."""
        for vid, result in self.command_each(system_ids, command, *params, what=what, timeout_s=timeout_s,
                                             retries=retries).items():
            if result != mavlink.MAV_RESULT_ACCEPTED:
                raise VehicleError(f"vehicle {vid} refused to {what}: {self.refusal(vid, result)}")

    def command_each(self, system_ids, command: int, *params: float, what: str, timeout_s: float = COMMAND_TIMEOUT_S,
                     retries: int = COMMAND_RETRIES) -> dict[int, int]:
        """Send one COMMAND_LONG to every vehicle at once, then collect the acks, resending to the silent
        ones; returns each vehicle's MAV_RESULT. VehicleError if some never answer.

        For arming and disarming a team together: one at a time, a delayed link would leave the
        first vehicles disarmed while the last still carry the payload.
        """
        pending, results = set(system_ids), {}
        for attempt in range(retries + 1):
            sent = time.monotonic_ns()
            for vid in pending:
                self._send(vid, command_long(vid, command, *params, confirmation=attempt))
            deadline = time.monotonic() + timeout_s
            while pending and time.monotonic() < deadline:
                self.service()
                for vid in list(pending):
                    ack = self.vehicles[vid].acks.get(command)
                    if ack is not None and ack[1] >= sent:
                        results[vid] = ack[0]
                        pending.discard(vid)
                time.sleep(0.001)
            if not pending:
                return results
        raise VehicleError(f"vehicle(s) {sorted(pending)}: no COMMAND_ACK to {what} after {retries + 1} tries")

    def refusal(self, system_id: int, result: int) -> str:
        """A refusal's result name and the vehicle's last STATUSTEXT (where it says why)."""
        said = self.vehicles[system_id].statustext
        return f"{RESULT_NAMES.get(result, result)}" + (f" ({said[-1]})" if said else "")

    def request_message(self, system_id: int, message_id: int) -> None:
        """MAV_CMD_REQUEST_MESSAGE, sent once and not waited for: the vehicle sends that message out of
        turn (ArduPilot ``GCS_MAVLINK::handle_command_request_message``, PX4
        ``MavlinkReceiver::handle_request_message_command``). Its ACK is kept like any other; lost, the
        message comes with its stream."""
        if self.vehicles[system_id].address is not None:
            self._send(system_id, command_long(system_id, mavlink.MAV_CMD_REQUEST_MESSAGE, message_id))

    def ask_streams(self, system_id: int, rates_hz: dict[int, float]) -> None:
        """SET_MESSAGE_INTERVAL for each message, sent once and not waited for: ArduPilot sends no
        ATTITUDE_QUATERNION until asked (its SRn_ rates are 0 on a new link), so the wait for the
        first attitude asks while it waits; :meth:`set_message_interval` then confirms."""
        v = self.vehicles[system_id]
        if v.address is None:
            return
        for message_id, rate_hz in rates_hz.items():
            self._send(system_id, command_long(system_id, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, message_id,
                                               1e6 / rate_hz))

    def require(self, system_id: int, command: int, *params: float, what: str) -> None:
        result = self.command(system_id, command, *params)
        if result != mavlink.MAV_RESULT_ACCEPTED:
            raise VehicleError(f"vehicle {system_id} refused to {what}: {RESULT_NAMES.get(result, result)}")

    def set_message_interval(self, system_id: int, message_id: int, rate_hz: float) -> None:
        self.require(system_id, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, message_id, 1e6 / rate_hz,
                     what=f"stream message {message_id} at {rate_hz} Hz")

    def arm(self, system_id: int, arm: bool = True) -> None:
        self.require(system_id, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1.0 if arm else 0.0,
                     what="arm" if arm else "disarm")

    def set_param(self, system_id: int, name: str, value: float, timeout_s: float = COMMAND_TIMEOUT_S,
                  retries: int = COMMAND_RETRIES, integer: bool = False) -> bool:
        """PARAM_SET (retried) and wait for the PARAM_VALUE echo; False if the vehicle did not confirm
        (no echo, a PARAM_ERROR, or an echo of another value).

        ``integer``: an INT32 parameter. PX4 refuses a PARAM_SET whose type is not the parameter's
        (MAV_PARAM_ERROR_TYPE_MISMATCH, ``MavlinkParametersManager::handle_message``) and reads an
        integer's bytes from the float field; ArduPilot casts every value to float whatever the type."""
        param_type, wire = mavlink.MAV_PARAM_TYPE_REAL32, float(value)
        if integer:
            param_type = mavlink.MAV_PARAM_TYPE_INT32
            if self.vehicles[system_id].autopilot == mavlink.MAV_AUTOPILOT_PX4:
                wire = struct.unpack("<f", struct.pack("<i", int(value)))[0]
        msg = mavlink.MAVLink_param_set_message(system_id, AUTOPILOT_COMPONENT_ID, name.encode(), wire, param_type)
        echoed = self._param_exchange(system_id, name, msg, timeout_s, retries)
        return echoed is not None and math.isclose(echoed, value, rel_tol=1e-6, abs_tol=1e-6)

    def read_param(self, system_id: int, name: str, timeout_s: float = COMMAND_TIMEOUT_S,
                   retries: int = COMMAND_RETRIES) -> float | None:
        """PARAM_REQUEST_READ (retried); the value, or None if the vehicle has no such parameter
        (PARAM_ERROR, PX4) or never answers (ArduPilot's answer to an unknown name)."""
        msg = mavlink.MAVLink_param_request_read_message(system_id, AUTOPILOT_COMPONENT_ID, name.encode(), -1)
        return self._param_exchange(system_id, name, msg, timeout_s, retries)

    def _param_exchange(self, system_id: int, name: str, msg, timeout_s: float, retries: int) -> float | None:
        v = self.vehicles[system_id]
        if v.address is None:
            raise VehicleError(f"vehicle {system_id}: no heartbeat yet, cannot ask for parameter {name}")
        v.params.pop(name, None)
        v.param_errors.pop(name, None)
        for _ in range(retries + 1):
            self._send(system_id, msg)
            deadline = time.monotonic() + timeout_s
            while time.monotonic() < deadline:
                self.service()
                if name in v.params:
                    return float(v.params[name])
                if name in v.param_errors:
                    return None
                time.sleep(0.002)
        return None

    # -- setpoints -------------------------------------------------------------------

    def send_attitude_targets(self, system_ids, state_time_ms: int, attitude, body_rate, throttle,
                              type_masks=None) -> None:
        """One SET_ATTITUDE_TARGET per vehicle: attitude (n, 3, 3), body_rate (n, 3) rad/s, throttle (n,) 0..1,
        ``type_masks`` (n,) per vehicle's autopilot (None: 0, every field used).

        Each is stamped with the time of the state it was computed from (``state_time_ms``, reference
        clock) on that vehicle's own clock: a plant in lockstep tells by it which state was answered.
        """
        quaternions = rotation_to_quaternion(attitude)
        # All packed first, then sent back to back: the last vehicle's setpoint is not held up by
        # the packing of the others' (each send also wakes the receiver, which takes a while here).
        # Each is packed by its own connection's encoder, in the sequence of what goes to that vehicle
        # (MAVLink sequence numbers are per link); one not heard from yet on a shared socket has no
        # address to go to.
        packets = []
        for i, vid in enumerate(system_ids):
            transport, address = self._route[vid].transport, self.vehicles[vid].address
            if transport.learns_peers and address is None:
                transport.counters.send_errors += 1
                continue
            packets.append((transport, address, transport.pack(attitude_target(
                self._boot_ms(vid, state_time_ms), vid, quaternions[i], body_rate[i], throttle[i],
                0 if type_masks is None else type_masks[i]), address)))
        for transport, address, data in packets:
            transport.send_raw(data, address)
        self.setpoints_sent += len(system_ids)

    def _boot_ms(self, system_id: int, reference_ms: int) -> int:
        clock = self.vehicles[system_id].clock
        return clock.boot_ms(reference_ms) if clock.synced else reference_ms

    def close(self):
        if self.signing is not None:
            self.signing.save()  # the timestamps used, for the next flight to start past them
        for connection in self.connections:
            connection.transport.close()
        if self._poller is not None:
            self._poller.close()
            self._poller = None
        for sock in self._idle or ():
            sock.close()


def _per_vehicle(ids: list[int], connections) -> dict[int, ConnectionSpec | None]:
    """Each vehicle's ConnectionSpec (None: the --bind socket) from a sequence in ``ids``' order or a dict."""
    if connections is None:
        return {vid: None for vid in ids}
    if isinstance(connections, dict):
        unknown = set(int(k) for k in connections) - set(ids)
        if unknown:
            raise ValueError(f"connections given for system id(s) {sorted(unknown)}, not among the vehicles {ids}")
        given = {int(k): c for k, c in connections.items()}
        items = [given.get(vid) for vid in ids]
    else:
        items = list(connections)
        if len(items) != len(ids):
            raise ValueError(f"{len(items)} connections for {len(ids)} vehicles")
    return {vid: (parse_connection(c) if isinstance(c, str) else c) for vid, c in zip(ids, items)}


def _where(address) -> str:
    if isinstance(address, tuple) and len(address) == 2:
        return f"{address[0]}:{address[1]}"
    return str(address)
