"""What a flight is given and what it returns: :class:`FlyConfig`, :class:`FlightResult`.

``gcs fly`` and ``gcs demo`` build a FlyConfig; :func:`gcs.ground_station.fly` flies it
(:mod:`gcs.loop` has the control cycle) and returns a FlightResult.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from protocol import zenoh_link
from protocol.system import System

from .metrics import FlightLog, final_window_errors

# Against a plant in lockstep: it waits for us, so waiting longer for a late sample costs nothing and
# keeps the run exact and deterministic (in real time a control period is all there is). This machine
# stalls for up to ~0.25 s; the plant's lockstep timeout is as long (impaired links, firmware) or
# longer (2 s otherwise: sitl_plant/lockstep.py).
LOCKSTEP_INPUT_WAIT_S = 0.5
# In lockstep, how long a cycle waits for a vehicle's attitude once the tick's Zenoh samples are in:
# the plant sent it before them, so it is in the socket already unless its link dropped or delayed it.
LOCKSTEP_ATTITUDE_WAIT_S = 0.005


class ConnectionTimeout(RuntimeError):
    """Something the ground controller needs did not show up in time; the message says what."""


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
    startup_timeout_s: float = 300.0  # longest wait for a plant that says it is starting (see gcs.ground_station.wait_for_everything)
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
    lost_after_s: float = 3.0      # a vehicle silent this long is lost: hold (see FlightLoop._check_lost)
    rejoin: bool = True            # vehicles held by their autopilots taken back when the lost one's link returns (gcs.rejoin)
    held_wait_s: float = 60.0      # a held flight that could still rejoin waits this long past its end for the link
    hold_stop_s: float = 2.0       # how long the payload takes to come smoothly to a stop for that hold
    land_wait_s: float = 10.0      # longest wait over the stand for the payload to settle before disarming
    arm_timeout_s: float = 60.0    # how long refused arming is retried (ArduCopter SITL: ~20 s of pre-arm failures)
    estimate_wait_s: float = 120.0  # longest wait for the vehicles' EKFs to have a position (0: no wait; gcs.setup)
    signing_key_file: str | None = None  # MAVLink 2 signing key (protocol.mavlink_signing); None: $PAYLOAD_SITL_SIGNING_KEY or none
    give_signing_key: bool = False  # send the vehicles the key (SETUP_SIGNING) before set-up: over a trusted link only


@dataclass
class FlightResult:
    log: FlightLog
    outcome: str                   # "landed", "crashed", "interrupted", "timeout", "held" (gcs.lost_vehicles)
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
