"""What ``sitl-plant`` is given and what it counts: :class:`PlantConfig`, :class:`PlantStats`."""

from __future__ import annotations

from dataclasses import dataclass, field

from protocol import zenoh_link
from protocol.mavlink_link import DEFAULT_GCS_PORT
from protocol.state import SystemState
from protocol.system import System

from .link_guard import DEFAULT_GCS_SYSTEM_ID


@dataclass
class PlantConfig:
    """Options of ``sitl-plant`` (defaults documented in README.md)."""

    system: System
    initial_state: SystemState | None = None        # default: the paper's x0 = [1, 4.8, 0], at rest, links vertical
    physics_rate_hz: float = 1000.0
    telemetry_rate_hz: float = 200.0
    gcs_address: tuple = ("127.0.0.1", DEFAULT_GCS_PORT)
    vehicle_ports: tuple | None = None              # default: 14560 + 10 (i - 1) per vehicle; 0 = any free port
    bind_host: str = "127.0.0.1"
    zenoh_listen: tuple = (zenoh_link.DEFAULT_ENDPOINT,)
    zenoh_connect: tuple = ()
    zenoh_config_file: str | None = None
    zenoh_prefix: str = zenoh_link.DEFAULT_PREFIX
    zenoh_mode: str = "peer"                         # or "client": through a Zenoh router (README Deployment)
    lockstep: bool = False
    # How long lockstep holds the clock for a setpoint before it steps without one; None: the
    # lockstep module's default for this plant (lockstep_timeout_for: 0.5 s where ticks go unanswered
    # in normal running, 2 s where only a stalled or gone ground controller leaves one unanswered).
    lockstep_timeout_s: float | None = None
    speed: float = 1.0                               # real-time mode: simulated seconds per wall second
    setpoint_timeout_s: float = 1.0
    ground_down_m: float | None = None               # NED z of the ground; default 0.2 m below the payload's start
    stand_radius_m: float = 0.1                      # a disarmed payload this close to its start has landed
    stats_file: str | None = None
    duration_s: float | None = None                  # stop after this much simulated time (None: until signalled)
    impair: str | None = None                        # link impairment spec (protocol.impairment), in simulated time
    clock_seed: int = 0                              # the vehicles' boot clock offsets and drifts (see .clock)
    firmware: tuple = ()                             # per vehicle: a firmware.FirmwareSpec (real firmware) or None
    firmware_dir: str | None = None                  # keep the firmwares' working directories and logs here
    signing_key_file: str | None = None              # MAVLink 2 signing key (protocol.mavlink_signing); None: $PAYLOAD_SITL_SIGNING_KEY or none
    gcs_system_id: int = DEFAULT_GCS_SYSTEM_ID       # whose commands the vehicles take (MAV_GCS_SYSID)
    enforce_gcs_system_id: bool = True               # MAV_OPTIONS bit 0: drop every other sender's (link_guard)


@dataclass
class PlantStats:
    ticks: int = 0
    overruns: int = 0
    lockstep_timeouts: int = 0
    lockstep_timeout_at_s: list = field(default_factory=list)  # sim time of each timeout and what it waited for
    # In flight, answers credited at the straggler wait's end, their stamps short by half a period or
    # more (a mapping moved back, or one behind at the flight's first tick:
    # sitl_plant.lockstep.Lockstep._answers): each cost that wait.
    lockstep_resyncs: int = 0
    latency_ms: list = field(default_factory=list)
    ticks_without_setpoint: int = 0
    slack_ticks: int = 0
    outcome: str = "running"
    flight_started_s: float | None = None
    flight_ended_s: float | None = None
    flight_wall_s: float | None = None  # wall-clock seconds from the flight's start to its end (lockstep throughput)
    release_thrust_ratio: float | None = None  # the vehicles' summed thrust over the system's weight when the stand let go
    inbox_overflows: int = 0  # datagrams dropped because INBOX_LIMIT were already waiting (a flood)
    handler_errors: dict = field(default_factory=dict)  # "TYPE: Exception" -> messages an autopilot failed on
