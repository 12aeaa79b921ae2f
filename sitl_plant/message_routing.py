"""The plant's traffic: datagrams timestamped on arrival, handled between physics steps (the ground
stations' and firmwares' first, a flood from elsewhere bounded), each way through its link
impairment, and the Zenoh samples published.

In real time (and with a firmware in the loop) a thread of their own reads the sockets, so that an
arrival is stamped when it happens, whatever the main loop is doing. In a lockstep flight of emulated
vehicles the main loop reads them itself, between physics steps and while it waits for setpoints,
asleep in ``select()`` on the sockets: a setpoint then wakes the thread that steps the plant, not a
second thread that hands it over (which cost 0.1-0.2 ms of each 1 ms lockstep tick; docs/performance.md,
"Where a lockstep tick's wall time went"). Nothing arrives in lockstep while the plant steps but the
odd straggler, so the stamps are as good.

A mixin of :class:`sitl_plant.server.PlantServer`: it uses the server's sockets (``endpoints``,
firmware fleets), vehicles, guards, inboxes, impairment links and publishers.
"""

from __future__ import annotations

import heapq
import logging
import queue
import select
import time

from protocol.mavlink_link import mavlink, message_id, waiting_datagrams

# Bounded work under a flood of datagrams (ours are a dozen per tick): the receiving thread reads at
# most RECEIVE_BURST from a socket before the next, queues at most INBOX_LIMIT, and the main loop
# handles at most INBOX_PER_CALL between two physics steps.
RECEIVE_BURST = 64
INBOX_LIMIT = 4096
INBOX_PER_CALL = 64

log = logging.getLogger("sitl_plant")


class MessageRouting:
    """PlantServer's receiving, handling and sending (see the module docstring)."""

    # Set by PlantServer.run: the sockets read, as {socket: (vehicle index, from its firmware)}, and
    # whether the main loop reads them (a lockstep flight of emulated vehicles) or the receiving thread.
    _sockets: dict = {}
    _main_loop_reads = False

    def _socket_sources(self) -> dict:
        """Each vehicle's socket, and what the firmwares send (to pass on): {socket: (index, from firmware)}."""
        sockets = {e.sock: (i, False) for i, e in enumerate(self.endpoints)}
        for fleet in self.firmware_fleets:
            sockets.update({sock: (i, True) for sock, i in fleet.telemetry_sockets()})
        return sockets

    def _receive_loop(self):
        """The receiving thread: timestamp datagrams as they arrive; the main loop handles them between
        physics steps."""
        while not self._stop.is_set():
            try:
                ready, _, _ = select.select(list(self._sockets), [], [], 0.05)
            except (OSError, ValueError):  # closed: the plant is stopping
                return
            self._read_datagrams(ready)

    def _read_datagrams(self, sockets) -> None:
        """Timestamp and queue what is waiting on ``sockets`` (non-blocking)."""
        for sock in sockets:
            i, from_firmware = self._sockets[sock]
            # at most RECEIVE_BURST, then the next socket: a flood on one cannot starve the others
            for data, address in waiting_datagrams(sock, RECEIVE_BURST):
                item = (i, data, address, time.monotonic_ns(), from_firmware)
                if from_firmware or address == self.vehicles[i].gcs_address:
                    self._inbox_trusted.put(item)
                elif self._inbox.qsize() >= INBOX_LIMIT:
                    self.stats.inbox_overflows += 1  # a flood: dropped here, not queued without end
                else:
                    self._inbox.put(item)

    def _ready_sockets(self, timeout_s: float) -> list:
        """The sockets with a datagram waiting, after at most ``timeout_s`` (0: at once)."""
        try:
            return select.select(list(self._sockets), [], [], timeout_s)[0]
        except (OSError, ValueError):  # a socket closed under us: the loop is stopping
            time.sleep(timeout_s)
            return []

    def _await_datagrams(self, timeout_s: float) -> None:
        """A pause of the lockstep wait: until a datagram is waiting (at most ``timeout_s``) where the
        main loop reads the sockets, else 0.1 ms (the receiving thread queues them meanwhile)."""
        if self._main_loop_reads:
            self._ready_sockets(timeout_s)
        else:
            time.sleep(0.0001)

    def _process_inbox(self):
        """What arrived, up to INBOX_PER_CALL datagrams (called every physics step, and while lockstep
        waits), the ground stations' and firmwares' first: the physics goes on under a flood from
        elsewhere, which waits in the inbox or is dropped."""
        if self._main_loop_reads:  # one select() for all, not a failing recvfrom() per idle socket
            self._read_datagrams(self._ready_sockets(0.0))
        for _ in range(INBOX_PER_CALL):
            try:
                i, data, address, arrival_ns, from_firmware = self._inbox_trusted.get_nowait()
            except queue.Empty:
                try:
                    i, data, address, arrival_ns, from_firmware = self._inbox.get_nowait()
                except queue.Empty:
                    return
            if from_firmware:
                self._relay_from_firmware(i, data, address)
                continue
            guard = self.guards[i]
            for rx in self.endpoints[i].decode(data, address, arrival_ns):
                if guard is not None and not guard.admit(rx):
                    continue
                kind = rx.message.get_type()
                stamp = None
                if kind == "SET_ATTITUDE_TARGET":
                    stamp = self._answered_tick(i, rx.message)
                    self._raw_setpoint_tick[i] = max(self._raw_setpoint_tick[i], stamp)
                    self._note_setpoint(i, self._stamp_ms(i, rx.message))
                    self._tick_answered.add((stamp, i))  # the ground controller answered this state (before impairment)
                elif kind == "COMMAND_LONG" and rx.message.command == mavlink.MAV_CMD_COMPONENT_ARM_DISARM:
                    # Counted on arrival too: a delayed uplink keeps the vehicle armed for a while after the
                    # ground controller has stopped commanding it, and lockstep must not wait for it meanwhile.
                    # param1 0 is a disarm, 1 an arm (MAVLink common.xml, MAV_CMD_COMPONENT_ARM_DISARM, 400).
                    self._disarm_asked[i] = rx.message.param1 == 0
                if self._uplinks is None:
                    self._handle(i, rx)
                    continue
                for release, item in self._uplinks[i].offer(rx, self.sim_time, self._flight_time(), rx.message.get_msgId(),
                                                            key=self._uplink_draw_key(stamp)):
                    if release <= self.sim_time + 1e-12:
                        self._handle(i, item)
                    else:
                        heapq.heappush(self._incoming, (release, next(self._order), i, item))

    def _uplink_draw_key(self, stamp: int | None) -> int | None:
        """The key of a setpoint's own impairment draws (``ImpairedLink.offer``), for one that answers a
        tick before the flight's draws began; None (the kind's stream) otherwise.

        The ground controller answers the set-up's ticks on the wall clock, so whether its answer to
        the last of them arrives before the plant restarts its draws (the first tick in flight) or
        after is a race: in lockstep the plant steps from that tick to the next in a fraction of a
        millisecond. On the flight's stream that answer took the first draw in some runs and not in
        others, and two runs with loss parted at the second cycle (a CI run's sweep: 0.3374 against
        0.3356 m). Drawn by its stamp, its fate is the same in every run."""
        if stamp is None or (self._flying_draws_from_ms is not None and stamp >= self._flying_draws_from_ms):
            return None
        return stamp

    def _relay_from_firmware(self, i, data, address):
        """A firmware vehicle's datagram: noted (its HEARTBEAT), passed on from the vehicle's socket."""
        vehicle = self.vehicles[i]
        self._fleet_of(i).note_source(i, address)
        vehicle.from_firmware(data)
        self._send(i, data, vehicle.gcs_address or self.config.gcs_address)

    def _fleet_of(self, i):
        return next(f for f in self.firmware_fleets if i in f.indices)

    def _answered_tick(self, i, msg) -> int:
        """The tick whose state a setpoint answers: by its stamp, on the vehicle's clock; for a firmware
        vehicle, the newest state sent (a ground station cannot be expected to know which of the
        firmware's own messages came from which plant tick)."""
        if self._is_firmware(i):
            return self._released_tick
        return self._state_tick_ms(i, int(msg.time_boot_ms))

    def _stamp_ms(self, i, msg) -> float:
        """A setpoint's stamp in plant ms, not rounded to a tick (a firmware vehicle's: the newest state sent)."""
        if self._is_firmware(i):
            return float(self._released_tick)
        return self._stamp_sim_ms(i, int(msg.time_boot_ms))

    def _is_firmware(self, i) -> bool:
        return getattr(self.vehicles[i], "to_firmware", None) is not None

    def _handle(self, i, rx):
        vehicle = self.vehicles[i]
        msg = rx.message
        if not vehicle.addressed_to_us(msg):
            return  # for another vehicle or component: each autopilot has its own rules
        guard = self.guards[i]
        if guard is None or guard.may_redirect_telemetry(rx):
            vehicle.gcs_address = rx.address
        before, armed_before = vehicle.accepted, vehicle.armed
        try:
            vehicle.handle(msg, self.sim_time, lambda m, i=i, a=rx.address: self._send(i, self.endpoints[i].pack(m), a))
        except Exception as exc:  # a message no rule foresaw: counted and dropped, never the end of the loop
            self._handler_error(vehicle, msg, exc)
            return
        if guard is not None:
            guard.handled(rx, armed_before, vehicle.armed)
        if vehicle.accepted > before:
            self._record_latency(vehicle, rx.arrival_ns)

    def _handler_error(self, vehicle, msg, exc: Exception) -> None:
        key = f"{msg.get_type()}: {type(exc).__name__}"
        if key not in self.stats.handler_errors:
            log.error("vehicle %d: %s from %d/%d raised %r; dropped (and every such message from now on, counted)",
                      vehicle.system_id, msg.get_type(), msg.get_srcSystem(), msg.get_srcComponent(), exc)
        self.stats.handler_errors[key] = self.stats.handler_errors.get(key, 0) + 1

    def _flight_time(self) -> float | None:
        return None if self.flight_start is None else (self._step_index - self._flight_start_step) * self.dt

    def _send(self, i, data: bytes, address, state_tick_ms: int | None = None) -> None:
        """A MAVLink packet from vehicle i, through its downlink impairment.

        ``state_tick_ms``: the packet carries the state of that tick (ATTITUDE_QUATERNION),
        which in lockstep the ground controller is then waited for to answer.
        """
        if self._downlinks is None:
            self._release_mavlink(i, data, address, state_tick_ms)
            return
        for release, item in self._downlinks[i].offer(data, self.sim_time, self._flight_time(), message_id(data)):
            if release <= self.sim_time + 1e-12:
                self._release_mavlink(i, item, address, state_tick_ms)
            else:
                heapq.heappush(self._outgoing, (release, next(self._order), "mavlink", (i, state_tick_ms), item, address))

    def _release_mavlink(self, i, data, address, state_tick_ms):
        self.endpoints[i].send_raw(data, address)
        # A vehicle's state alone is answered only while no payload sample is on its way (a Zenoh gap):
        # otherwise the ground controller rightly waits for that sample, and so would we.
        if state_tick_ms is not None and not any(entry[2] == "payload" for entry in self._outgoing):
            self._awaiting_tick = max(self._awaiting_tick or -1, state_tick_ms)

    def _put(self, samples: tuple, tick_ms: int) -> None:
        """This tick's (payload, links, Zenoh timestamp) samples, through the Zenoh impairment.

        Both come from one source over one path, so they share one fate (delay, loss,
        duplication): the ground controller never holds half a tick.
        """
        if self._zenoh_impaired is None:
            self._release_samples(samples, tick_ms)
            return
        for release, item in self._zenoh_impaired.offer(samples, self.sim_time, self._flight_time()):
            if release <= self.sim_time + 1e-12:
                self._release_samples(item, tick_ms)
            else:
                heapq.heappush(self._outgoing, (release, next(self._order), "payload", tick_ms, item, None))

    def _release_samples(self, samples: tuple, tick_ms: int) -> None:
        payload, links, stamp = samples
        # Links first: when the payload sample arrives its tick is complete. Both carry the Zenoh
        # timestamp (wall clock) of the tick's measurement, as a motion-capture system stamps its
        # frames: a receiver can tell how old a sample is however long it was under way.
        self._pub_links.put(links, timestamp=stamp)
        self._pub_payload.put(payload, timestamp=stamp)
        self._awaiting_tick = max(self._awaiting_tick or -1, tick_ms)
        self._released_tick = max(self._released_tick, tick_ms)

    def _flush(self) -> None:
        """Deliver the delayed packets whose time has come, in both directions."""
        now = self.sim_time + 1e-12
        while self._incoming and self._incoming[0][0] <= now:
            _, _, i, rx = heapq.heappop(self._incoming)
            self._handle(i, rx)
        while self._outgoing and self._outgoing[0][0] <= now:
            _, _, kind, a, data, address = heapq.heappop(self._outgoing)
            if kind == "mavlink":
                self._release_mavlink(a[0], data, address, a[1])
            else:
                self._release_samples(data, a)
