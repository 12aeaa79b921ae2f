"""One flight from the outside: the ground station's sockets, the wait for the vehicles and the
plant, the set-up, then :class:`gcs.loop.FlightLoop`.

:class:`GroundStation` binds its MAVLink socket and opens its Zenoh session before anything is
waited for; :func:`wait_for_everything` waits for every vehicle's HEARTBEAT and attitude and the
plant's samples (and takes the claim on the vehicles, :mod:`gcs.claim`); :func:`fly` is the two.
"""

from __future__ import annotations

import logging
import time

from protocol import zenoh_link
from protocol.mavlink_link import TlogWriter
from protocol.mavlink_signing import KEY_ENV, Signing, SigningKeyError, load_key, timestamp_store_for

from .claim import VehicleClaim
from .clocks import ReferenceClock
from .control import Controller
from .flight import ConnectionTimeout, FlightResult, FlyConfig
from .loop import FlightLoop
from .setup import give_signing_key, set_up, stream_rates
from .vehicles import VehicleLinks

log = logging.getLogger("gcs")

STREAM_ASK_PERIOD_S = 1.0  # while waiting for a vehicle's first attitude: ask for its streams this often
# TIMESYNC every 0.2 s while waiting to fly (gcs.loop has the rate in flight); a vehicle that has not
# answered within TIMESYNC_WAIT_S of everything else being there is timed by arrival instead.
TIMESYNC_WAIT_PERIOD_S = 0.2
TIMESYNC_WAIT_S = 3.0


class GroundStation:
    """One flight's MAVLink socket and Zenoh session, bound and opened before anything is waited for.

    So a plant started afterwards can be pointed at the socket the ground station already holds
    (:attr:`mavlink_address`, any free port when ``bind`` has port 0): no free port is chosen,
    closed and hoped for. A context manager; :meth:`fly` flies once.
    """

    def __init__(self, config: FlyConfig):
        self.config = config
        s = config.system
        self.tlog = TlogWriter(config.tlog_path) if config.tlog_path else None
        # Not waiting for the plant to be connected: `gcs demo` starts its plant after this (pointed
        # at our socket), and open() would wait out Zenoh's 500 ms for it every flight. Nothing here
        # needs the connection before the plant's liveliness tokens show it (wait_for_everything).
        self.session = zenoh_link.open_session(
            zenoh_link.session_config(list(config.zenoh_listen), list(config.zenoh_connect), config.zenoh_config_file,
                                      config.zenoh_mode, wait_for_peers=False), ", ".join(config.zenoh_connect))
        try:
            self.inputs = zenoh_link.PlantStateSubscriber(self.session, config.zenoh_prefix, s.n)
            self.claim = VehicleClaim(self.session, config.zenoh_prefix, s.vehicle_ids)
            self.links = VehicleLinks([int(v) for v in s.vehicle_ids], config.bind, self.tlog,
                                      ReferenceClock(self.inputs, config.lockstep), connections=s.connections,
                                      signing=flight_signing(config))
        except Exception:
            self.session.close()
            raise

    @property
    def mavlink_address(self) -> tuple[str, int]:
        return self.links.endpoint.address

    def fly(self, plant_gone=None) -> FlightResult:
        """Wait for the vehicles and the plant, set the vehicles up, fly, land.

        ``plant_gone``: for a plant this process started, a function that returns why it is
        gone (it exited) or None while it runs; the wait for its start then ends at once.
        """
        # Compiled (or loaded from numba's cache) before any vehicle is armed: on a cold cache this
        # takes tens of seconds, which armed vehicles would spend waiting for setpoints.
        ctrl = Controller(self.config.system, feedforward=self.config.feedforward)
        wait_for_everything(self.config, self.links, self.inputs, plant_gone, self.claim)
        if self.config.give_signing_key:
            give_signing_key(self.links, list(self.links.vehicles))
        found = set_up(self.links, self.config.system.autopilots, self.config.control_rate_hz, self.config.arm_timeout_s,
                       self.config.estimate_wait_s)
        return FlightLoop(self.config, self.links, self.inputs, ctrl, found).run()

    def close(self) -> None:
        self.claim.release()
        self.inputs.close()
        self.session.close()
        self.links.close()
        if self.tlog is not None:
            self.tlog.close()

    def __enter__(self) -> "GroundStation":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def flight_signing(config: FlyConfig) -> Signing | None:
    """The flight's signing (None without a key). Giving the vehicles the key, their unsigned
    telemetry is taken until each signs (:func:`gcs.setup.give_signing_key`)."""
    key = load_key(config.signing_key_file)
    if key is None:
        if config.give_signing_key:
            raise SigningKeyError(f"--give-signing-key: no key (--signing-key FILE or ${KEY_ENV})")
        return None
    signing = Signing(key, timestamp_store_for(config.signing_key_file, "gcs"))
    if config.give_signing_key:
        signing.unsigned_until_signed = {int(v) for v in config.system.vehicle_ids}
    log.info("MAVLink signing on (key %s)", signing.id)
    return signing


def fly(config: FlyConfig) -> FlightResult:
    """Fly a plant (or real vehicles) that is already running or starting."""
    with GroundStation(config) as station:
        return station.fly()


def wait_for_everything(config: FlyConfig, links: VehicleLinks, inputs, plant_gone=None, claim=None) -> None:
    """Until every vehicle's HEARTBEAT and attitude and the payload and link samples are in.

    ``claim`` (:class:`gcs.claim.VehicleClaim`) is taken as soon as Zenoh reaches the plant, before
    any vehicle is waited for: a second ground controller refuses at once (VehiclesTaken), and one
    that does not hear the vehicles (they send to the first one's address) refuses all the same.

    The connect timeout counts from when the plant is ready, not from our start: while the
    plant says it is starting (its ``starting`` liveliness token: it compiles its kernels on
    first use), or, for a plant this process started, until it says it is ready, the wait goes
    on, up to ``startup_timeout_s``. A plant that exits ends the wait at once, with its reason.
    """
    started = time.monotonic()
    deadline = started + config.connect_timeout_s
    keys = zenoh_link.keys(config.zenoh_prefix)
    presence = inputs.presence
    told = False
    next_sync = 0.0
    sync_deadline = None  # set once all else is in: vehicles that never answer TIMESYNC are timed by arrival
    next_stream_ask = 0.0
    while True:
        links.service()
        inputs.poll()
        links.reference.observe()
        payload, link_sample = inputs.latest()
        if claim is not None and not claim.taken and (presence.ready or presence.starting or payload is not None):
            claim.take()
        missing = []
        if no_hb := links.missing_heartbeats():
            others = (f" (heard system id(s) {sorted(links.unknown_systems)}, not in the system description: "
                      "is each vehicle's MAV_SYSID / MAV_SYS_ID set?)" if links.unknown_systems else "")
            missing.append(f"no HEARTBEAT from vehicle id(s) {no_hb} on UDP {links.endpoint.address}{others}")
        no_att = [vid for vid, v in links.vehicles.items() if v.attitude is None]
        # Nothing goes to a vehicle before this ground controller holds the claim on the vehicles
        # (gcs.claim): a second one must refuse having asked or commanded nothing (its HEARTBEAT aside).
        may_send = claim is None or claim.taken
        if no_att and may_send and time.monotonic() >= next_stream_ask:
            next_stream_ask = time.monotonic() + STREAM_ASK_PERIOD_S
            for vid in no_att:
                links.ask_streams(vid, stream_rates(config.control_rate_hz))
        if no_att and not no_hb:
            missing.append(f"no ATTITUDE_QUATERNION from vehicle id(s) {no_att}")
        if payload is None:
            missing.append(f"no payload samples on Zenoh key {keys.payload}")
        if link_sample is None:
            missing.append(f"no link samples on Zenoh key {keys.links}")
        if not missing:
            # Clocks last, polling often: the mapping takes the newest payload sample's arrival (as we
            # saw it) for the reference's time then, and a late look would skew it.
            if time.monotonic() >= next_sync:
                next_sync = time.monotonic() + TIMESYNC_WAIT_PERIOD_S
                links.request_timesync(list(links.vehicles))
            unsynced = links.unsynced()
            if not unsynced:
                return
            sync_deadline = sync_deadline or time.monotonic() + TIMESYNC_WAIT_S
            if time.monotonic() >= sync_deadline:
                log.warning("vehicle(s) %s do not answer TIMESYNC: their telemetry is timed by its arrival", unsynced)
                return
            time.sleep(0.001)
            continue
        if plant_gone is not None and (reason := plant_gone()):
            raise ConnectionTimeout(f"{reason}; " + "; ".join(missing))
        now = time.monotonic()
        starting = not presence.ready and (presence.starting or plant_gone is not None)
        if starting:
            if now - started > config.startup_timeout_s:
                raise ConnectionTimeout(f"the plant did not get ready within {config.startup_timeout_s:g} s "
                                        f"(liveliness token {keys.alive} never appeared); " + "; ".join(missing))
            if not told and now - started > 1.0:
                told = True
                log.warning("waiting for the plant to get ready (on first use it compiles its kernels, "
                            "about half a minute)")
            deadline = now + config.connect_timeout_s
        elif now > deadline:
            if payload is None and not presence.ready:
                endpoints = ", ".join(config.zenoh_connect or config.zenoh_listen) or config.zenoh_config_file
                missing.append(f"no plant on Zenoh either (no liveliness token {keys.alive} via {endpoints}): "
                               "is sitl-plant running, with this endpoint and prefix?")
            raise ConnectionTimeout(f"after {config.connect_timeout_s:g} s: " + "; ".join(missing))
        time.sleep(0.01)
