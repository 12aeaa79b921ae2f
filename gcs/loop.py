"""The ground controller's flight: connect, set up, stream SET_ATTITUDE_TARGET, end cleanly.

Each control cycle starts when a new payload/link sample arrives over Zenoh; it
fuses that with each vehicle's newest ATTITUDE_QUATERNION, computes the paper's
commands, and sends one SET_ATTITUDE_TARGET per vehicle whose ``time_boot_ms``
is the time of the state it was computed from. The trajectory clock is the
plant's flight time, so a held system (on its stand) is commanded with the
trajectory's start.

At the end of the trajectory (or on Ctrl-C) the payload is flown back to where it
started with a smooth point-to-point move, held there, and the vehicles are
disarmed over the stand.

A vehicle whose telemetry stays away longer than ``lost_after_s`` is lost for good:
it gets no more setpoints (its own failsafe flies it), the rank of P over the
vehicles left is checked and reported, and the payload is brought smoothly to a
stop and held where it is (see :meth:`FlightLoop._check_lost`).
"""

from __future__ import annotations

import logging
import os
import select
import sys
import time
from dataclasses import dataclass, field

import numpy as np

from protocol import zenoh_link
from protocol.errors import StateError
from protocol.geometry import so3_exp
from protocol.mavlink_link import TlogWriter
from protocol.mavlink_signing import KEY_ENV, Signing, SigningKeyError, load_key, timestamp_store_for
from protocol.state import SystemState
from protocol.system import System, allocation_rank, normalized_from_thrust

from .claim import VehicleClaim
from .clocks import ReferenceClock
from .control import ControlError, Controller
from .metrics import FlightLog, final_window_errors
from .inputs import InputHealth, links_from_vehicles, reference_now
from .position_integral import PositionIntegral
from .predictor import align_vehicles, predict
from .setup import disarm_all, give_signing_key, set_up, stream_rates
from .trajectory import Hover, ReturnToRest, Then, named
from .vehicles import VehicleError, VehicleLinks

log = logging.getLogger("gcs")


GAP_INPUT_WAIT_S = 0.002
STREAM_ASK_PERIOD_S = 1.0  # while waiting for a vehicle's first attitude: ask for its streams this often

# Clock mapping (see .clocks): TIMESYNC every 0.2 s while waiting to fly, then every 40th cycle
# (5 Hz at 200 Hz) that has its payload sample, just before that cycle's setpoints: a plant in
# lockstep is then holding its clock at the state's time, so the exchange is exact. A vehicle that has not answered within
# TIMESYNC_WAIT_S of everything else being there is timed by arrival instead.
TIMESYNC_WAIT_PERIOD_S = 0.2
TIMESYNC_WAIT_S = 3.0
TIMESYNC_EVERY_CYCLES = 40
CLOCK_SYNC_WAIT_S = 0.05  # see FlightLoop._sync_clocks_exactly
# A vehicle's sample time on the reference clock is good to a millisecond or so (its stamp is in
# whole ms, and the clock mapping is an estimate): it belongs to a tick within this of the tick's
# time (ticks are 5 ms apart), and a lag behind the payload sample this small is not compensated.
CLOCK_TOLERANCE_MS = 2

# Waiting for inputs. A thread woken from sleep on a 2-core virtual machine starts 0.1-0.3 ms late
# (an idle virtual CPU halts, and waking it goes through the host), which is most of a 1 ms latency
# budget. So around the time the next tick is due, and for the first SPIN_LIMIT_S while a tick is
# half in, the loop polls without sleeping (yielding the CPU between polls, which lets Zenoh's own
# threads in); the rest of the time it sleeps on the MAVLink socket in short slices, as it cannot
# be woken by a Zenoh sample.
SPIN_LEAD_S = 0.0005
SPIN_LIMIT_S = 0.002
SLEEP_SLICE_S = 0.001


# Against a plant in lockstep: it waits for us, so waiting longer for a late sample costs nothing and
# keeps the run exact and deterministic (in real time a control period is all there is). This machine
# stalls for up to ~0.25 s; the plant's lockstep timeout (2 s) is longer, so a sample given up on here
# is given up on before the plant steps without us.
LOCKSTEP_INPUT_WAIT_S = 0.5
# In lockstep, how long a cycle waits for a vehicle's attitude once the tick's Zenoh samples are in:
# the plant sent it before them, so it is in the socket already unless its link dropped or delayed it.
LOCKSTEP_ATTITUDE_WAIT_S = 0.005


class ConnectionTimeout(RuntimeError):
    """Something the ground controller needs did not show up in time; the message says what."""


# Disarm only with the payload this close to the stand and this slow (the plant's stand takes 0.1 m).
LANDING_TOLERANCE_M = 0.05
LANDING_SPEED_M_S = 0.2

# Integral gain (1/s², per unit payload mass) that corrects the assumed force of a lost vehicle's
# link from the payload's position error: the closed loop s³ + k_v s² + k_x s + k_i (k_x = k_v = 4)
# is stable below k_i = 16; 1 corrects in a few seconds without exciting the lost link's swing.
LOST_LINK_INTEGRAL_GAIN = 1.0


@dataclass
class FlyConfig:
    system: System
    trajectory: str = "figure8"
    duration_s: float = 20.0
    control_rate_hz: float = 200.0
    bind: tuple = ("127.0.0.1", 14550)
    zenoh_connect: tuple = (zenoh_link.DEFAULT_ENDPOINT,)
    zenoh_listen: tuple = ()
    zenoh_config_file: str | None = None
    zenoh_prefix: str = zenoh_link.DEFAULT_PREFIX
    zenoh_mode: str = "peer"       # or "client": through a Zenoh router at zenoh_connect (README Deployment)
    connect_timeout_s: float = 15.0  # for the vehicles and the plant's samples, counted from the plant's readiness
    lockstep: bool = False         # the plant holds its clock while it waits for our setpoints (sitl-plant --lockstep)
    startup_timeout_s: float = 300.0  # longest wait for a plant that says it is starting (see _wait_for_everything)
    return_s: float = 4.0          # smooth move back to the stand after the trajectory
    hold_s: float = 1.0            # hover over the stand before disarming
    feedforward: str = "closed_loop"
    tlog_path: str | None = None
    progress: bool = True
    compensate_s: float = 0.0      # known delay (state to ground controller to vehicle) to predict over
    stale_after_s: float = 0.2     # an input this far behind the newest is flagged
    max_input_age_s: float = 1.5   # no setpoint is computed from payload data older than this (dead reckoning
                                   # spans shorter gaps; the vehicles' own 1 s failsafe takes over after)
    input_wait_s: float = 0.004    # how long a cycle waits for the rest of a tick's inputs (under a 5 ms period)
    attitude_wait_s: float | None = None  # the same for the vehicles' attitudes once links and payload are in
                                          # (None: input_wait_s); see _complete_tick
    lost_after_s: float = 3.0      # a vehicle silent this long is lost for good: hold (see FlightLoop._check_lost)
    hold_stop_s: float = 2.0       # how long the payload takes to come smoothly to a stop for that hold
    land_wait_s: float = 10.0      # longest wait over the stand for the payload to settle before disarming
    arm_timeout_s: float = 60.0    # how long refused arming is retried (ArduCopter SITL: ~20 s of pre-arm failures)
    estimate_wait_s: float = 120.0  # longest wait for the vehicles' EKFs to have a position (0: no wait; gcs.setup)
    signing_key_file: str | None = None  # MAVLink 2 signing key (protocol.mavlink_signing); None: $PAYLOAD_SITL_SIGNING_KEY or none
    give_signing_key: bool = False  # send the vehicles the key (SETUP_SIGNING) before set-up: over a trusted link only


@dataclass
class FlightResult:
    log: FlightLog
    outcome: str                   # "landed", "crashed", "interrupted", "timeout"
    setpoints_sent: int
    cycles: int
    missed_samples: int            # payload samples (by sequence number) never processed
    saturated_cycles: int
    slack_command_cycles: int
    control_errors: int
    bad_zenoh_samples: int
    bad_datagrams: int
    compute_ms: dict = field(default_factory=dict)
    input_wait_ms: dict = field(default_factory=dict)
    timeline: list = field(default_factory=list)
    events: list = field(default_factory=list)      # (flight time, text): inputs going stale and fresh
    counters: dict = field(default_factory=dict)
    lost_vehicles: list = field(default_factory=list)  # what was lost, when, rank(P) of the rest, what was done
    clocks: dict = field(default_factory=dict)  # vehicle id -> its clock against the reference (.clocks)

    def summary(self, duration_s: float) -> dict:
        """What the ground station itself measured, as JSON: the tracking errors over the last 10 s
        of the trajectory (when it was flown to its end), counters, timings and each vehicle's clock
        and TIMESYNC round trips. ``gcs fly --summary`` writes it; ``gcs demo`` adds the plant's."""
        summary = {"outcome": self.outcome, "duration_s": duration_s}
        if self.log is not None:
            summary.update(final_window_errors(self.log, duration_s))
        summary.update({
            "setpoints_sent": self.setpoints_sent,
            "control_cycles": self.cycles,
            "missed_payload_samples": self.missed_samples,
            "thrust_saturated_cycles": self.saturated_cycles,
            "slack_command_cycles": self.slack_command_cycles,
            "control_errors": self.control_errors,
            "bad_zenoh_samples": self.bad_zenoh_samples,
            "bad_datagrams": self.bad_datagrams,
            "compute_ms": self.compute_ms,
            "input_wait_ms": self.input_wait_ms,
            "input_events": self.events,
            "lost_vehicles": self.lost_vehicles,
            "vehicle_clocks": self.clocks,
            "input_counters": self.counters,
        })
        return summary


class GroundStation:
    """One flight's MAVLink socket and Zenoh session, bound and opened before anything is waited for.

    So a plant started afterwards can be pointed at the socket the ground station already holds
    (:attr:`mavlink_address`, any free port when ``bind`` has port 0): no free port is chosen,
    closed and hoped for. A context manager; :meth:`fly` flies once.
    """

    def __init__(self, config: FlyConfig):
        import zenoh

        self.config = config
        s = config.system
        self.tlog = TlogWriter(config.tlog_path) if config.tlog_path else None
        self.session = zenoh_link.open_session(
            zenoh_link.session_config(list(config.zenoh_listen), list(config.zenoh_connect), config.zenoh_config_file,
                                      config.zenoh_mode), ", ".join(config.zenoh_connect))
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
        _wait_for_everything(self.config, self.links, self.inputs, plant_gone, self.claim)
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


def _wait_for_everything(config: FlyConfig, links: VehicleLinks, inputs, plant_gone=None, claim=None) -> None:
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


class FlightLoop:
    """One flight's control cycles; see the module docstring for the sequence."""

    def __init__(self, config: FlyConfig, links: VehicleLinks, inputs, ctrl: Controller, autopilots=None):
        self.config, self.links, self.inputs = config, links, inputs
        s = self.system = config.system
        self.ctrl = ctrl
        self.stand = inputs.latest()[0].x0.copy()
        self.trajectory = (Hover(position=tuple(self.stand + np.array([0.0, 0.0, -0.5])))
                           if config.trajectory == "hover" else named(config.trajectory))
        self.ids = [int(v) for v in s.vehicle_ids]
        self.vehicles = [links.vehicles[v] for v in self.ids]
        self.autopilots = autopilots or {}
        self.type_masks = np.array([self.autopilots[v].type_mask if v in self.autopilots else 0 for v in self.ids])
        self.attitude_lead_s = config.system.controller_gains.attitude_lead_scale * np.array(
            [self.autopilots[v].attitude_lead_s if v in self.autopilots else (0.0,) * 3 for v in self.ids])
        self.leading = bool(self.attitude_lead_s.any())
        if self.leading:  # the autopilots' set-up logged 1/P; this is what is sent, the system's scale applied
            log.info("attitude lead (s, roll/pitch/yaw) per vehicle: %s", {v: [round(float(x), 4) for x in lead] for v, lead
                                                                          in zip(self.ids, self.attitude_lead_s)})
        gains = config.system.controller_gains
        self.integral = PositionIntegral(gains.k_x0, gains.k_i0)  # off (k_i0 = 0) unless the system asks
        self.period = 1.0 / config.control_rate_hz
        self.next_tick_ns = 0  # when the first input of the next tick is expected (monotonic)
        self.vehicle_names = [f"vehicle {v}" for v in self.ids]  # their entries in the input times and ages
        self.health = InputHealth(config.stale_after_s, ["payload", "links"] + self.vehicle_names)
        self.ending = False
        self.return_requested = False  # Ctrl-C once: end the trajectory now and land (see run)
        self.disarm_at = None
        self.rows = []
        self.last_payload_seq = -1
        self.last_cycle_ms = -1
        self.counts = dict(missed=0, saturated=0, slack=0, control_errors=0, cycles=0, fallback_cycles=0,
                           dead_reckoning_cycles=0, withheld_setpoints=0, reconstructed_links=0, forced_disarms=0,
                           zenoh_presence_losses=0)
        self.compute, self.input_wait, self.timeline = [], [], []
        self.ahead = None  # (reference time, reference, feed-forward, trajectory) prepared for the next tick
        self.estimate = None  # (flight time, state) last used, the base of predictions through input gaps
        self.in_gap = False  # the last cycle had no payload sample
        self.next_progress = 0.0
        self.lost: set[int] = set()  # vehicle ids lost for good this flight
        self.lost_events: list[dict] = []
        self.back_reported: set[int] = set()
        self.waiting_over_stand = False
        self.last_phase = None
        self.plant_present = inputs.presence.ready  # the plant's liveliness token seen (Zenoh reaches it: router, network, plant)
        self.presence_losses_seen = inputs.presence.losses  # its disappearances before the flight are not the flight's

    # -- inputs ----------------------------------------------------------------------

    def _poll(self) -> bool:
        """Read all MAVLink and Zenoh input waiting; True if any came."""
        received = self.links.service() > 0
        return self.inputs.poll() or received

    def _pause(self, waiting_since_ns: int) -> None:
        """One idle moment of a wait for inputs due now: the CPU is only yielded (to Zenoh's threads,
        say) for the first ``SPIN_LIMIT_S``, then the wait goes on in short sleeps."""
        if time.monotonic_ns() - waiting_since_ns < SPIN_LIMIT_S * 1e9:
            os.sched_yield()
        else:
            select.select([self.links], [], [], SLEEP_SLICE_S / 2)

    def _wait(self) -> None:
        """Until some input arrives, or 50 ms.

        Polls without sleeping from ``SPIN_LEAD_S`` before the next tick is due until
        ``SPIN_LIMIT_S`` after; sleeps in select() on the MAVLink socket otherwise, in slices
        of ``SLEEP_SLICE_S`` (Zenoh samples cannot wake it: see ``PlantStateSubscriber``).
        """
        end = time.monotonic_ns() + 50_000_000
        while not self._poll():
            now = time.monotonic_ns()
            if now >= end:
                return
            spin_from = self.next_tick_ns - int(SPIN_LEAD_S * 1e9)
            if now < spin_from:
                select.select([self.links], [], [], min(SLEEP_SLICE_S, (spin_from - now) / 1e9))
            elif now > self.next_tick_ns + SPIN_LIMIT_S * 1e9:  # the tick is late: stop spinning for it
                select.select([self.links], [], [], SLEEP_SLICE_S)
            else:
                os.sched_yield()

    def _times(self, payload, link_sample) -> dict:
        times = {"payload": payload.header.sim_time, "links": link_sample.header.sim_time}
        for vid, v in zip(self.ids, self.vehicles):
            times[f"vehicle {vid}"] = v.attitude_time_ms / 1000.0
        return times

    def _complete_tick(self, payload):
        """Give the rest of this tick (links, attitudes) up to ``input_wait_s`` to arrive.

        Only vehicles whose telemetry kept up with the payload samples last cycle are waited for:
        one that lags (a delayed link) will not catch up within the wait.
        """
        cfg = self.config
        tick_ms = int(round(payload.header.sim_time * 1000))
        start = time.monotonic_ns()
        deadline = start + cfg.input_wait_s * 1e9
        lag_limit_ms = 1000.0 * self.period
        keeping_up = [v for v in self.vehicles if self.last_cycle_ms - v.attitude_time_ms < lag_limit_ms]
        links_in_ns = None
        while True:
            # Read what is already here before looking at the clock: a stall of this process must not
            # make it miss packets that arrived in time (it would make lockstep runs irreproducible).
            self._poll()
            link_sample = self.inputs.latest()[1]
            links_in = link_sample.header.seq >= payload.header.seq
            if links_in and all(v.attitude_time_ms >= tick_ms - CLOCK_TOLERANCE_MS for v in keeping_up):
                return
            now = time.monotonic_ns()
            if links_in and cfg.attitude_wait_s is not None:
                # The plant sends a tick's attitudes before its Zenoh samples, so once those are in, an
                # attitude still missing was lost or delayed on its link: a long wait only slows lockstep.
                links_in_ns = links_in_ns or now
                if now >= links_in_ns + cfg.attitude_wait_s * 1e9:
                    return
            if now >= deadline:
                return
            self._pause(start)

    def _await_payload(self, tick_ms: int) -> bool:
        """Wait for the payload sample of ``tick_ms``; True if a new one came.

        Up to ``input_wait_s`` while samples have been arriving, but only ``GAP_INPUT_WAIT_S``
        once a gap has begun (the last cycle went without one): nothing is coming then.

        A new sample up to a period before ``tick_ms`` counts as that tick's: ``tick_ms`` is a
        vehicle's time as mapped by TIMESYNC, and a firmware can map a few ms ahead of its true
        time. ArduPilot answers with the request's estimated receive time, corrected for serial
        transmission (``GCS_MAVLINK::timesync_receive_timestamp_ns``), but stamps its attitude with
        ``AP_HAL::millis()`` at sending: 4 ms apart on the SITL firmware in lockstep. PX4 answers
        with its lockstep time, up to a 4 ms sensor step behind the plant's tick. Waiting for a
        payload sample that late (in lockstep the plant holds it until we answer) stalled every other
        tick for the whole wait.
        """
        # The last cycle had no payload sample; if that tick's sample came after all (late, not lost:
        # a firmware's attitude goes out while the plant is still stepping to the tick, before the
        # tick's payload sample), it was no gap, and this tick's sample is worth the full wait.
        # (The last cycle's time is a vehicle's, as mapped: a period of slack, as for earliest_ms below.)
        period_ms = int(round(self.period * 1000))
        newest_ms = int(round(self.inputs.latest()[0].header.sim_time * 1000))
        in_gap = self.in_gap and newest_ms < self.last_cycle_ms - CLOCK_TOLERANCE_MS - period_ms
        limit = min(self.config.input_wait_s, GAP_INPUT_WAIT_S) if in_gap else self.config.input_wait_s
        earliest_ms = tick_ms - CLOCK_TOLERANCE_MS - period_ms
        start = time.monotonic_ns()
        deadline = start + limit * 1e9
        while True:
            self._poll()  # read before the clock, as in _complete_tick
            payload = self.inputs.latest()[0]
            sample_ms = int(round(payload.header.sim_time * 1000))
            if payload.header.seq > self.last_payload_seq and sample_ms > self.last_cycle_ms and sample_ms >= earliest_ms:
                return True
            if time.monotonic_ns() >= deadline:
                return False
            self._pause(start)

    # -- the loop --------------------------------------------------------------------

    def run(self) -> FlightResult:
        """Fly until the plant reports the payload landed or crashed.

        Ctrl-C (SIGINT) once in flight ends the trajectory where it is: the payload is flown back to
        its stand and landed as at the trajectory's end (disarming in the air would drop it). Ctrl-C
        again, or before take-off, disarms at once, where the vehicles are.
        """
        outcome = None
        while outcome is None:
            try:
                outcome = self._fly()
            except KeyboardInterrupt:
                if self.last_phase != zenoh_link.PHASE_FLYING:
                    outcome = "interrupted"
                    log.warning("interrupted before take-off: disarming now (the payload is on its stand)")
                    self._disarm_all()
                elif self.return_requested or self.ending:
                    outcome = "interrupted"
                    log.warning("interrupted again: disarming now, where the vehicles are")
                    self._disarm_all()
                else:
                    self.return_requested = True
                    log.warning("interrupted: flying the payload back to its stand and landing "
                                "(Ctrl-C again: disarm now)")
        if self.config.progress:
            print(file=sys.stderr)
        return self._result(outcome)

    def _fly(self) -> str:
        """The control loop; returns the plant's outcome ("landed" or "crashed")."""
        last_input_ns = time.monotonic_ns()
        while True:
            self._wait()
            payload, link_sample = self.inputs.latest()
            # a tick is commanded once: a payload sample of a tick already commanded is only stored
            new_payload = (payload.header.seq > self.last_payload_seq
                           and int(round(payload.header.sim_time * 1000)) > self.last_cycle_ms)
            if (self.config.lockstep and payload.header.phase == zenoh_link.PHASE_FLYING
                    and self.last_phase != zenoh_link.PHASE_FLYING and payload.header.seq > self.last_payload_seq):
                # The flight's first tick, which the plant holds until it is answered: commanded whatever
                # tick a cycle before it took from the vehicles' telemetry (their clocks' mapping, before
                # the flight, is only as good as real-time exchanges with a held firmware make it).
                new_payload = True
            newest_attitude_ms = max(v.attitude_time_ms for v in self.vehicles)
            new_attitude = (newest_attitude_ms - CLOCK_TOLERANCE_MS
                            > max(self.last_cycle_ms, int(round(payload.header.sim_time * 1000))))
            if not new_payload and new_attitude:
                # Vehicles report a newer tick than the payload: give its payload sample a moment.
                new_payload = self._await_payload(newest_attitude_ms)
                payload, link_sample = self.inputs.latest()
            if not new_payload and not new_attitude:
                if time.monotonic_ns() - last_input_ns > 3e9:
                    raise ConnectionTimeout("no new payload samples or vehicle telemetry from the plant for 3 s")
                continue
            last_input_ns = time.monotonic_ns()
            skipped = False
            if new_payload:
                self._complete_tick(payload)
                payload, link_sample = self.inputs.latest()
                # a sample missed before this one: the plant may have stepped on without us (a lockstep
                # timeout), and this tick's vehicle samples are no measure of the mapping's lead
                skipped = self.last_payload_seq >= 0 and payload.header.seq - self.last_payload_seq > 1
                if self.last_payload_seq >= 0:
                    self.counts["missed"] += max(0, payload.header.seq - self.last_payload_seq - 1)
                self.last_payload_seq = payload.header.seq
                state_ms = int(round(payload.header.sim_time * 1000))
            else:  # no payload sample for this tick: fly on the vehicles' telemetry, payload predicted
                self.counts["fallback_cycles"] += 1
                state_ms = newest_attitude_ms
            self._expect_next_tick(state_ms, new_payload)
            self.in_gap = not new_payload
            phase = payload.header.phase
            if phase != self.last_phase and phase == zenoh_link.PHASE_FLYING and self.config.lockstep:
                self._sync_clocks_exactly()  # before any of this tick's vehicle times is looked at
            self.last_phase = phase
            if new_payload and not skipped and self.config.lockstep and phase == zenoh_link.PHASE_FLYING:
                self._measure_clock_leads(state_ms)  # after the flight's first exact mapping, above
            if phase in (zenoh_link.PHASE_CRASHED, zenoh_link.PHASE_LANDED):
                return "crashed" if phase == zenoh_link.PHASE_CRASHED else "landed"
            # Flight time of the state used: the payload sample's (exact, from the plant's step count),
            # moved on by how far the vehicles' tick is past it in a cycle without a payload sample.
            t = payload.header.flight_time
            if not new_payload:
                t += state_ms / 1000.0 - payload.header.sim_time
            times = self._times(payload, link_sample)
            held = self.config.lockstep and new_payload and phase == zenoh_link.PHASE_FLYING
            now = reference_now(times, self.vehicle_names, CLOCK_TOLERANCE_MS / 1e3, held)
            ages = self.health.update(times, t, now=now)
            self._watch_presence(t)
            self._check_lost(t, ages)
            if self._end_sequence(t):
                continue
            self._cycle(t, state_ms, payload, link_sample, ages, phase)

    def _watch_presence(self, t: float) -> None:
        """Flag the plant's liveliness token going and coming back: Zenoh lost the path to the plant
        (a router restarted, a network cut, the plant's session closed), which stale samples alone
        cannot tell from a slow plant. The samples' own staleness drives what is flown."""
        presence = self.inputs.presence
        present, losses = presence.ready, presence.losses
        new_losses = losses - self.presence_losses_seen
        if present == self.plant_present and not new_losses:
            return
        for _ in range(new_losses):  # each one, however short: the flag alone can be back before we look
            self.counts["zenoh_presence_losses"] += 1
            self._say(t, "Zenoh: plant's liveliness token gone (router, network or plant down?)")
        self.presence_losses_seen = losses
        if present and (new_losses or not self.plant_present):
            self._say(t, "Zenoh: plant present again (liveliness token back)")
        self.plant_present = present

    def _measure_clock_leads(self, tick_ms: int) -> None:
        """A lockstep tick the plant holds: how far each vehicle's clock mapping runs past it
        (:meth:`gcs.clocks.VehicleClock.observe_held_tick`)."""
        for vid, v in zip(self.ids, self.vehicles):
            if v.clock.synced and v.attitude_boot_ms >= 0:
                v.clock.observe_held_tick(v.attitude_time_ms - tick_ms)

    def _sync_clocks_exactly(self) -> None:
        """At the start of a lockstep flight: map every vehicle's clock before the first setpoint.

        While the plant was held it ran in real time, and a TIMESYNC exchange then is good to a
        few milliseconds at best (the plant's clock and ours do not keep step exactly); the first
        setpoints must say which state they answer to within half a period, or the plant would
        take one for another. From now on the plant holds its clock at this state's time until our
        setpoints arrive, so an exchange now is exact: wait for the answers (a few tenths of a ms
        here), up to ``CLOCK_SYNC_WAIT_S`` for a link that delays them.
        """
        synced = [vid for vid in self.ids if self.links.vehicles[vid].clock.synced]
        before = {vid: self.links.vehicles[vid].clock.replies for vid in synced}
        self.links.request_timesync(synced)
        deadline = time.monotonic() + CLOCK_SYNC_WAIT_S
        started = time.monotonic()
        while any(self.links.vehicles[vid].clock.replies == before[vid] for vid in synced):
            if time.monotonic() > deadline:
                break
            if not self.links.service():
                select.select([self.links], [], [], 0.0005)
        # In the run's summary: whether the flight started on exact mappings (a firmware, held, cannot answer).
        self.counts["flight_start_sync"] = dict(
            answered=sum(self.links.vehicles[vid].clock.replies != before[vid] for vid in synced), asked=len(synced),
            wait_ms=round((time.monotonic() - started) * 1e3, 2))

    def _expect_next_tick(self, state_ms: int, new_payload: bool) -> None:
        """The next tick's first input is due a period after this tick's first one arrived."""
        arrivals = [v.attitude_arrival_ns for v in self.vehicles
                    if abs(v.attitude_time_ms - state_ms) <= CLOCK_TOLERANCE_MS]
        if new_payload:
            arrivals += [self.inputs.payload_arrival_ns, self.inputs.links_arrival_ns]
        if arrivals:
            self.next_tick_ns = min(arrivals) + int(self.period * 1e9)

    def _end_sequence(self, t: float) -> bool:
        """Switch to the return at the end of the trajectory; disarm over the stand. True: no command this cycle."""
        if not self.ending and (t >= self.config.duration_s or self.return_requested):
            at = min(t, self.config.duration_s)
            if self.return_requested:
                self._say(t, f"trajectory ended at {at:.2f} s (interrupted): returning to the stand")
            self.trajectory = Then(self.trajectory, ReturnToRest(self.trajectory.at(at), tuple(self.stand),
                                                                 self.config.return_s), at)
            self.ending = True
            self.disarm_at = at + self.config.return_s + self.config.hold_s
        if self.disarm_at is not None and t >= self.disarm_at:
            if not self._over_stand() and t < self.disarm_at + self.config.land_wait_s:
                if not self.waiting_over_stand:
                    self.waiting_over_stand = True
                    self._say(t, f"payload not settled on the stand yet; holding over it up to "
                                 f"{self.config.land_wait_s:g} s before disarming")
                return False
            if not self._over_stand():
                self._say(t, f"disarming with the payload {self._stand_offset():.2f} m from the stand: it will drop",
                          error=True)
            self._disarm_all()
            self.disarm_at = None
            return True
        return self.ending and self.disarm_at is None  # disarmed: waiting for the plant to report the landing

    def _check_lost(self, t: float, ages: dict) -> None:
        """Declare vehicles silent for ``lost_after_s`` lost for good, and hold what is left.

        The lost vehicle's link still hangs on the payload and its autopilot's failsafe
        (level, hover thrust) flies it: near a hover that is close to what the controller
        would command it, so the law keeps its full model and the payload is brought to a
        smooth stop where it is and held there; the trajectory is abandoned. rank(P) over
        the vehicles left says whether they could still control the payload on their own
        (the paper's (A1)); below 6 they cannot, and this hold is the safest thing left.
        """
        cfg = self.config
        for vid in sorted(self.lost - self.back_reported):
            if ages[f"vehicle {vid}"] <= cfg.stale_after_s:
                self.back_reported.add(vid)
                self._say(t, f"vehicle {vid} telemetry back; not rejoined (lost for good this flight)")
        newly = [vid for vid in self.ids if vid not in self.lost and ages[f"vehicle {vid}"] > cfg.lost_after_s]
        if not newly:
            return
        self.lost.update(newly)
        remaining = [vid for vid in self.ids if vid not in self.lost]
        rank = allocation_rank(self.system.attach[[self.ids.index(v) for v in remaining]])
        verdict = (f"rank(P) = {rank} < 6: they cannot control the payload's attitude on their own"
                   if rank < 6 else "rank(P) = 6: they could still control the payload")
        self.ctrl = self.ctrl.degraded([self.ids.index(v) for v in newly])
        # Lost links' forces, NED, from their assumed hover share; corrected by _estimate_lost_link_forces.
        self.lost_force = self.ctrl.lost_link_forces() @ self.estimate[1].R0.T
        self.ahead = None  # prepared with the old allocation
        action = "none (already returning to the stand)" if self.ending else self._hold(t)
        self._say(t, f"vehicle(s) {', '.join(map(str, newly))} LOST (no telemetry for {cfg.lost_after_s:g} s); "
                     f"vehicles left {remaining}: {verdict}; action: {action}", error=True)
        self.lost_events.append(dict(vehicles=newly, at_s=round(t, 3), remaining=remaining, rank=rank, action=action))

    def _estimate_lost_link_forces(self, state: SystemState, reference) -> np.ndarray:
        """Integral action on the payload position, spent on the lost links' assumed forces (payload frame).

        Their real force is unknown (their failsafe, not the controller, flies them); a constant
        error in it shows as a steady payload position error, which this removes. (Feeding back
        a measured link tension instead made the hold chatter: a rigid link's tension answers
        the other vehicles' commands at once.)
        """
        error = state.x0 - reference.position
        k = LOST_LINK_INTEGRAL_GAIN * self.system.payload_mass * self.period / len(self.ctrl.lost)
        self.lost_force += k * error
        return self.lost_force @ state.R0  # payload frame, as Controller.update takes them

    def _hold(self, t: float) -> str:
        """Bring the reference smoothly to rest near where it is and hold there; says what it did."""
        now = self.trajectory.at(t)
        # Stop where a constant deceleration from the present velocity would: about v T / 2 ahead.
        stop = now.position + 0.5 * self.config.hold_stop_s * now.velocity
        self.trajectory = Then(self.trajectory, ReturnToRest(now, tuple(stop), self.config.hold_stop_s), t)
        return (f"hold: payload brought to rest in {self.config.hold_stop_s:g} s at "
                f"({stop[0]:.2f}, {stop[1]:.2f}, {stop[2]:.2f}) m NED and held there")

    def _say(self, t: float, text: str, error: bool = False) -> None:
        (log.error if error else log.warning)("t=%.3f s: %s", t, text)
        self.health.events.append((round(t, 3), text))

    def _stand_offset(self) -> float:
        return float(np.linalg.norm(self.estimate[1].x0 - self.stand)) if self.estimate else float("inf")

    def _over_stand(self) -> bool:
        """The payload rests close enough above the stand to disarm (it would drop otherwise)."""
        return (self._stand_offset() < LANDING_TOLERANCE_M
                and float(np.linalg.norm(self.estimate[1].v0)) < LANDING_SPEED_M_S)

    def _disarm_all(self):
        try:
            forced = disarm_all(self.links, self.ids)
        except VehicleError as exc:
            log.error("%s", exc)
            return
        if forced:
            self.counts["forced_disarms"] = len(forced)

    def _state(self, payload, link_sample, ages) -> SystemState:
        q, omega = link_sample.q, link_sample.omega
        cfg = self.config
        if (ages["links"] > cfg.stale_after_s and ages["payload"] <= cfg.stale_after_s
                and all(v.position is not None for v in self.vehicles)):
            # Link samples are missing but the payload is not: the vehicles' own positions give the links.
            q, omega = links_from_vehicles(self.system, payload, np.array([v.position for v in self.vehicles]),
                                           np.array([v.velocity for v in self.vehicles]))
            self.counts["reconstructed_links"] += 1
        return SystemState(
            x0=payload.x0, v0=payload.v0, R0=payload.R0, Omega0=payload.Omega0, q=q, omega=omega,
            R=np.array([v.attitude for v in self.vehicles]), Omega=np.array([v.body_rate for v in self.vehicles]),
        )

    def _cycle(self, t, state_ms, payload, link_sample, ages, phase):
        cfg = self.config
        started = time.perf_counter_ns()
        self.links.reference.observe()
        self.input_wait.append((time.monotonic_ns() - max(self.inputs.payload_arrival_ns, self.inputs.links_arrival_ns)) / 1e6)
        fresh = [i for i, vid in enumerate(self.ids)
                 if vid not in self.lost and ages[f"vehicle {vid}"] <= cfg.max_input_age_s]
        gap = ages["payload"] > 0.5 * self.period  # this tick's payload sample is missing
        dead_reckoning = gap and self.estimate is not None
        if ages["payload"] > cfg.max_input_age_s or not fresh:
            self.counts["withheld_setpoints"] += len(self.ids)
            return
        try:
            measured = self._state(payload, link_sample, ages)
            if phase == zenoh_link.PHASE_HELD:
                # On the stand nothing moves: the measured state is the state at any time, and a
                # prediction (over input ages that depend on the machine's timing) would only make
                # the commands waiting for the start differ from run to run.
                now = state = measured
            elif dead_reckoning:
                # No payload sample for this tick: carry the last estimate on along the closed-loop
                # model, one control period at a time, with the vehicles' measured attitudes.
                # (The vehicles' positions cannot stand in: with links near vertical they do not
                # determine the payload's horizontal position.)
                base_t, base = self.estimate
                now = predict(self.ctrl, base.replace(R=measured.R, Omega=measured.Omega), self.trajectory, base_t,
                              t - base_t)
                self.counts["dead_reckoning_cycles"] += 1
            else:
                # Vehicles' attitudes brought up to the payload sample's time (their lag is measured),
                # then the whole state over the payload sample's own age.
                resolution = CLOCK_TOLERANCE_MS / 1e3 + 1e-9
                lag = np.array([ages[f"vehicle {vid}"] - ages["payload"] for vid in self.ids])
                lag[lag <= resolution] = 0.0
                now = align_vehicles(measured, lag)
                if ages["payload"] > resolution:
                    now = predict(self.ctrl, now, self.trajectory, t - ages["payload"], ages["payload"])
            if phase != zenoh_link.PHASE_HELD:
                # The known delay still to come: the command computed now acts that much later.
                state = predict(self.ctrl, now, self.trajectory, t, cfg.compensate_s) if cfg.compensate_s > 0 else now
            self.estimate = (t, now)
            t_ref = t + cfg.compensate_s
            ahead = self.ahead
            if ahead is not None and abs(ahead[0] - t_ref) < 1e-9 and ahead[3] is self.trajectory:
                reference, feedforward = ahead[1], ahead[2]
            else:
                reference, feedforward = self.trajectory.at(t_ref), None
            lost_forces = self._estimate_lost_link_forces(now, reference) if self.ctrl.lost else None
            tracked = reference  # what the flight is judged against; the law may be given a shifted one
            if self.integral.active:
                if phase == zenoh_link.PHASE_FLYING and not self.ctrl.lost:  # lost vehicles: the hold's own integral
                    self.integral.update(now.x0 - reference.position, self.period)
                reference = self.integral.apply(reference)
            cmd = self.ctrl.update(t_ref, state, reference, feedforward, lost_forces)
        except (StateError, ControlError) as exc:
            self.counts["control_errors"] += 1
            log.error("no setpoint this cycle: %s", exc)
            return
        send = [self.ids[i] for i in fresh]
        self.counts["withheld_setpoints"] += len(self.ids) - len(send)
        self.timeline.append((state_ms, max(self.inputs.payload_arrival_ns, self.inputs.links_arrival_ns), time.monotonic_ns()))
        idx = np.array(fresh)
        if self.counts["cycles"] % TIMESYNC_EVERY_CYCLES == 0 and not gap:
            # Only with this tick's payload sample in: through a gap in them the reference clock as
            # we reckon it stands still in lockstep (its newest sample's time), and the exchange would be wrong.
            self.links.request_timesync(send)
        if self.links.keepalive is not None:
            self.links.keepalive = None  # the set-up's stream (PX4) ends with the flight's first setpoints
        attitude = cmd.attitude[idx]
        if self.leading:  # ahead by each autopilot's lag, for those that read no rate feed-forward
            attitude = attitude @ so3_exp(cmd.body_rate[idx] * self.attitude_lead_s[idx])
        self.links.send_attitude_targets(send, state_ms, attitude, cmd.body_rate[idx],
                                         normalized_from_thrust(self.system, cmd.thrust)[idx], self.type_masks[idx])
        self.compute.append((time.perf_counter_ns() - started) / 1e6)
        self.last_cycle_ms = state_ms
        self.counts["cycles"] += 1
        self.counts["saturated"] += bool(cmd.thrust_saturated.any())
        self.counts["slack"] += bool(cmd.tension_not_positive.any())
        if phase == zenoh_link.PHASE_FLYING:
            # the reference and feed-forward of the next tick depend on time only: prepare them now
            upcoming_t = t_ref + self.period
            upcoming = self.trajectory.at(upcoming_t)
            ff = self.ctrl.link_feedforward(upcoming) if self.ctrl.feedforward != "zero" else None
            self.ahead = (upcoming_t, upcoming, ff, self.trajectory)
            at_t = tracked if t_ref == t else self.trajectory.at(t)  # log against the reference of the state's own time
            self.rows.append(dict(t=t, x0=measured.x0, x0_des=at_t.position, R0=measured.R0, R0_des=at_t.attitude,
                                  q=measured.q, q_des=cmd.q_d, R=measured.R, R_des=cmd.attitude, thrust=cmd.thrust,
                                  moment=None, tension=link_sample.tension, wall_time=time.time()))
        if cfg.progress and t >= self.next_progress:
            self.next_progress = t + 1.0
            err = np.linalg.norm(payload.x0 - self.trajectory.at(t).position)
            print(f"\r  t = {t:6.2f} s  {zenoh_link.PHASE_NAMES[phase]:8s}  payload error {err * 100:7.2f} cm  "
                  f"setpoints {self.links.setpoints_sent}", end="", file=sys.stderr, flush=True)

    def _result(self, outcome) -> FlightResult:
        def pct(values):
            a = np.array(values) if values else np.zeros(1)
            return {"p50": float(np.percentile(a, 50)), "p99": float(np.percentile(a, 99)), "max": float(a.max())}

        c = self.counts
        return FlightResult(
            log=FlightLog.from_rows(self.rows) if self.rows else None,
            outcome=outcome,
            setpoints_sent=self.links.setpoints_sent,
            cycles=c["cycles"],
            missed_samples=c["missed"],
            saturated_cycles=c["saturated"],
            slack_command_cycles=c["slack"],
            control_errors=c["control_errors"],
            bad_zenoh_samples=self.inputs.bad_samples,
            bad_datagrams=self.links.bad_datagrams,
            compute_ms=pct(self.compute),
            input_wait_ms=pct(self.input_wait),
            timeline=self.timeline,
            events=self.health.events,
            lost_vehicles=self.lost_events,
            clocks={vid: v.clock.summary() for vid, v in zip(self.ids, self.vehicles)},
            counters={**{k: v for k, v in c.items() if k not in ("missed", "saturated", "slack", "control_errors", "cycles")},
                      "stale_zenoh_samples": self.inputs.stale_samples,
                      # valid samples on the plant's keys from a second Zenoh publisher, dropped
                      "foreign_zenoh_samples": self.inputs.foreign_samples,
                      "foreign_zenoh_publishers": self.inputs.foreign_publishers,
                      "stale_vehicle_samples": sum(v.stale_samples for v in self.vehicles),
                      # packets with a vehicle's id from a connection or address not its own, dropped
                      "foreign_packets": {vid: v.foreign_packets for vid, v in zip(self.ids, self.vehicles)},
                      "foreign_sources": [[sysid, where, count] for (sysid, where), count
                                          in self.links.foreign_sources.items()],
                      "handler_errors": self.links.handler_errors,
                      # telemetry dropped for its signature (unsigned, wrong key, replayed), by kind
                      "signing": self.links.signing.report() if self.links.signing is not None else None},
        )
