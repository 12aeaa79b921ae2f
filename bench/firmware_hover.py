"""A simple ground-station script: three vehicles, real firmware or emulated, take off with the payload
and hold a hover, in lockstep with the plant.

What a lab would write first against ``sitl-plant --firmware``: it reads the payload's state from
the plant's Zenoh samples and sends every vehicle the same level attitude, tilted a little to
hold the payload over its start, with a collective from the payload's height error:

* ArduCopter (GUIDED_NOGPS, GUID_OPTIONS 0): the thrust field is a climb rate (0.5 holds the
  height; ``mode_guided.cpp`` ``set_angle``: (t - 0.5) 2 WPNAV_SPEED_UP up, 2 WPNAV_SPEED_DN down);
* PX4 (OFFBOARD, type_mask 7): the thrust field is the collective, about the vehicle's hover
  thrust (``tuning.hover_thrust_fraction``);
* the emulated ``ideal`` vehicle (GUIDED_NOGPS, thrust as thrust): the same collective.

Everything it does happens on the plant's clock: each payload sample is answered with a setpoint
to every vehicle (which in lockstep is what lets the plant go on), HEARTBEATs once a simulated
second, the mode change and arming at fixed simulated times, retried a second later if refused.
So two runs do the same thing at the same simulated instants.

``python -m bench.firmware_hover ardupilot`` (or px4, or --emulated ardupilot) flies it once and
prints what happened.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import signal
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import zenoh

from gcs.demo import stop_plant
from protocol import zenoh_link
from protocol.mavlink_link import UdpEndpoint, command_long, gcs_heartbeat, mavlink
from protocol.system import load_system
from sitl_plant.firmware.tuning import hover_thrust_fraction

from .firmware_steps import quaternion_from_euler

ARDUPILOT_GUIDED_NOGPS = 20
PX4_OFFBOARD = 6  # main mode, DO_SET_MODE param2 (px4_custom_mode.h)
CLIMB_M = 0.8  # the hover: this far above the payload's start
MODE_AT_S, ARM_AT_S = 2.0, 2.5  # simulated time (plant) of the first mode change and arming attempt
WPNAV_SPEED_UP, WPNAV_SPEED_DN = 2.5, 1.5  # m/s, ArduCopter's defaults


@dataclass
class HoverRun:
    """What one run did: the payload samples (plant time s, flight time s, phase, x0 (3), R0 (9)) and
    the plant's stats."""

    samples: np.ndarray
    stats: dict
    texts: list = field(default_factory=list)
    wall_s: float = 0.0
    held_wall_s: float = 0.0  # wall time from the first sample to the flight's start (boot, arming, spool-up)
    flight_wall_s: float = 0.0  # wall time of the flight part
    plant_log: str = ""
    timed_out: bool = False  # the run was cut off before its flight was over

    @property
    def flight(self) -> np.ndarray:
        return self.samples[self.samples[:, 2] == zenoh_link.PHASE_FLYING] if len(self.samples) else self.samples

    def summary(self) -> dict:
        fl = self.flight
        out = {"outcome": "timed out" if self.timed_out else self.stats.get("outcome"), "wall_s": round(self.wall_s, 1),
               "flight_started_s": self.stats.get("flight_started_s"),
               "held_sim_per_wall": (self.stats["flight_started_s"] / self.held_wall_s
                                     if self.held_wall_s and self.stats.get("flight_started_s") else None),
               "flight_s": float(fl[-1, 1]) if len(fl) else 0.0}
        if len(fl):
            start = self.samples[0, 3:6]
            settled = fl[fl[:, 1] >= min(3.0, fl[-1, 1] / 2)]
            out.update(height_m=float(start[2] - fl[-1, 5]), max_horizontal_m=float(np.max(np.hypot(*(settled[:, 3:5] - start[:2]).T))),
                       height_error_m=float(np.max(np.abs(start[2] - CLIMB_M - settled[:, 5]))),
                       sim_per_wall=float(fl[-1, 1] / self.flight_wall_s) if self.flight_wall_s else None)
        return out


def fly_hover(firmware: str | None, *, emulated: str | None = None, hover_s: float = 6.0, lockstep: bool = True,
              kill: tuple[int, float] | None = None, timeout_s: float = 400.0, workdir: Path | None = None,
              plant_args: tuple = (), system_name: str = "lee2014") -> HoverRun:
    """One run: ``firmware`` (``ardupilot``, ``px4``, or a ``--firmware`` list) or ``emulated`` (a profile);
    ``kill`` = (vehicle id, flight time s): SIGKILL that vehicle's firmware then."""
    system = load_system(system_name)
    kind = (firmware or emulated).split(",")[0].split("=")[0]
    own = workdir is None
    workdir = Path(tempfile.mkdtemp(prefix="hover-")) if own else Path(workdir)
    gs = UdpEndpoint(("127.0.0.1", 0), 255, 190)
    endpoint = f"unixsock-stream/{workdir / 'zenoh.sock'}"
    stats_file = workdir / "plant_stats.json"
    cmd = [sys.executable, "-m", "sitl_plant.cli", "--system", system_name, "--gcs", "%s:%d" % gs.address, "--vehicle-ports", "0,0,0",
           "--zenoh-listen", endpoint, "--stats-file", str(stats_file), "-v", "--firmware-dir", str(workdir / "firmware"),
           *(["--lockstep"] if lockstep else []), *(["--firmware", firmware] if firmware else ["--autopilot", emulated]),
           *plant_args]
    session = zenoh.open(zenoh_link.session_config([], [endpoint]))
    states = zenoh_link.PlantStateSubscriber(session, zenoh_link.DEFAULT_PREFIX, system.n)
    log_path = workdir / "plant.log"
    started = time.monotonic()
    with open(log_path, "w") as log:
        plant = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT)
    script = _Script(system, kind, gs)
    rows, texts = [], []
    flight_started_wall = first_sample_wall = None
    pending = pending_since = last_seq = None
    timed_out = False
    try:
        deadline = started + timeout_s
        while True:
            if plant.poll() is not None:
                break
            if time.monotonic() > deadline:
                timed_out = True
                break
            texts += script.read_mavlink()
            if pending is None:
                states.poll()
                if states.payload is None or states.payload.header.seq == last_seq:
                    time.sleep(0.0002)
                    continue
                pending, pending_since = states.payload, time.monotonic()
                last_seq = pending.header.seq
            # An emulated vehicle in lockstep sends its attitude of a tick just before the tick's sample:
            # wait a little for it, so that the answer carries that tick's stamp.
            if (firmware is None and pending.header.phase == zenoh_link.PHASE_FLYING
                    and not script.all_fresh() and time.monotonic() - pending_since < 0.05):
                time.sleep(0.0001)
                continue
            sample, pending = pending, None
            h = sample.header
            rows.append([h.sim_time, h.flight_time, h.phase, *sample.x0, *sample.R0.ravel()])
            first_sample_wall = first_sample_wall or time.monotonic()
            if h.phase == zenoh_link.PHASE_FLYING and flight_started_wall is None:
                flight_started_wall = time.monotonic()
            if kill is not None and h.phase == zenoh_link.PHASE_FLYING and h.flight_time >= kill[1]:
                _kill_firmware(workdir / "firmware", kill[0])
                kill = None
            if h.phase in (zenoh_link.PHASE_CRASHED, zenoh_link.PHASE_LANDED) or h.flight_time >= hover_s:
                break
            script.answer(sample)
        flight_wall = time.monotonic() - flight_started_wall if flight_started_wall else 0.0
    finally:
        stop_plant(plant, timeout_s=30)
        states.close()
        session.close()
        gs.close()
    stats = json.loads(stats_file.read_text()) if stats_file.exists() else {}
    held_wall = (flight_started_wall or time.monotonic()) - (first_sample_wall or time.monotonic())
    return HoverRun(np.array(rows).reshape(-1, 15), stats, texts, time.monotonic() - started, held_wall, flight_wall,
                    log_path.read_text(errors="replace"), timed_out)


def _kill_firmware(firmware_dir: Path, vehicle_id: int) -> None:
    pid = int(next(firmware_dir.glob(f"*/vehicle-{vehicle_id}/firmware.pid")).read_text())
    os.kill(pid, signal.SIGKILL)


class _Script:
    """The ground station's side: one decision per payload sample, on the sample's clock."""

    def __init__(self, system, kind: str, gs: UdpEndpoint):
        self.system, self.kind, self.gs = system, kind, gs
        self.addresses: dict[int, tuple] = {}  # vehicle id -> its UDP address, from its packets
        self.acks: dict[tuple[int, int], int] = {}  # (vehicle id, command) -> result
        self.armed: dict[int, bool] = {}
        self.attitude_ms: dict[int, int] = {}  # vehicle id -> the stamp of its newest ATTITUDE_QUATERNION
        self.fresh: set[int] = set()  # vehicles whose ATTITUDE_QUATERNION came since the last answer
        self.streams_asked: set[int] = set()
        self.hover = hover_thrust_fraction(system)
        self.next_heartbeat = 0.0
        self.next_mode, self.next_arm = MODE_AT_S, ARM_AT_S
        self.start = None
        self.integral = 0.0
        self.last_t = None

    def read_mavlink(self) -> list[str]:
        texts = []
        for rx in self.gs.receive():
            msg, sysid = rx.message, rx.message.get_srcSystem()
            self.addresses[sysid] = rx.address
            kind = msg.get_type()
            if kind == "ATTITUDE_QUATERNION":
                self.attitude_ms[sysid] = msg.time_boot_ms
                self.fresh.add(sysid)
            elif kind == "COMMAND_ACK":
                self.acks[(sysid, msg.command)] = msg.result
            elif kind == "HEARTBEAT" and msg.type != mavlink.MAV_TYPE_GCS:
                self.armed[sysid] = bool(msg.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED)
            elif kind == "STATUSTEXT":
                texts.append(f"{sysid}: {msg.text}")
        return texts

    def all_fresh(self) -> bool:
        return all(vid in self.fresh for vid in self.addresses)

    def answer(self, sample) -> None:
        h = sample.header
        t = h.sim_time
        if self.start is None:
            self.start = sample.x0.copy()
        ids = [int(v) for v in self.system.vehicle_ids]
        for vid in ids:  # commands first: they then reach the vehicle before this tick's setpoint
            if vid not in self.addresses:
                continue
            if vid not in self.streams_asked:  # its attitude at the telemetry rate: its clock, for the stamps
                self.streams_asked.add(vid)
                self.gs.send(command_long(vid, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL,
                                          mavlink.MAVLINK_MSG_ID_ATTITUDE_QUATERNION, 5000), self.addresses[vid])
            if t >= self.next_heartbeat:
                self.gs.send(gcs_heartbeat(), self.addresses[vid])
            if t >= self.next_mode:
                mode = PX4_OFFBOARD if self.kind == "px4" else ARDUPILOT_GUIDED_NOGPS
                self.gs.send(command_long(vid, mavlink.MAV_CMD_DO_SET_MODE, 1, mode, 0), self.addresses[vid])
            if t >= self.next_arm and self.acks.get((vid, mavlink.MAV_CMD_COMPONENT_ARM_DISARM)) != mavlink.MAV_RESULT_ACCEPTED:
                self.gs.send(command_long(vid, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1), self.addresses[vid])
        if t >= self.next_heartbeat:
            self.next_heartbeat = t + 1.0
        if t >= self.next_mode:
            self.next_mode = math.inf
        if t >= self.next_arm:
            self.next_arm = t + 1.0  # a retry in a second if refused (it is not sent once accepted)
        q, thrusts = self._setpoint(sample)
        for row, vid in enumerate(ids):
            if vid in self.addresses:
                # Stamped with the vehicle's own time of the state answered: an emulated vehicle's plant
                # matches it to its tick (a firmware vehicle's answers count as they come).
                stamp = self.attitude_ms.get(vid, 0)
                self.gs.send(mavlink.MAVLink_set_attitude_target_message(stamp, vid, 1, 0b00000111, q,
                                                                         0.0, 0.0, 0.0, thrusts[row]), self.addresses[vid])
        self.fresh.clear()

    def _setpoint(self, sample):
        x, v = sample.x0, sample.v0
        flying = sample.header.phase == zenoh_link.PHASE_FLYING
        # Hold the payload over its start: the acceleration a PD asks for, as a tilt of every vehicle.
        a = -1.0 * (x[:2] - self.start[:2]) - 1.5 * v[:2]
        tilt = math.radians(10.0)
        pitch = -max(-tilt, min(tilt, math.atan2(a[0], 9.81)))
        roll = max(-tilt, min(tilt, math.atan2(a[1], 9.81)))
        q = quaternion_from_euler(roll, pitch, 0.0) if flying else [1.0, 0.0, 0.0, 0.0]
        low = x[2] - (self.start[2] - CLIMB_M)  # m below the hover height
        t = sample.header.sim_time
        dt = 0.0 if self.last_t is None else t - self.last_t
        self.last_t = t
        if self.kind == "ardupilot":
            climb = max(-1.0, min(1.0, 1.0 * low)) if flying else 0.5  # m/s up; on the stand, climb to spool up
            value = 0.5 + (climb / (2 * WPNAV_SPEED_UP) if climb >= 0 else climb / (2 * WPNAV_SPEED_DN))
            return q, [value] * self.system.n
        if flying:
            self.integral += low * dt
        gain = 1.0 + (4.0 * low + 3.0 * v[2] + 1.0 * self.integral) / 9.81  # v[2] > 0: sinking
        return q, list(np.clip(self.hover * gain / (math.cos(roll) * math.cos(pitch)), 0.05, 0.9))


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m bench.firmware_hover", description=__doc__.split("\n\n")[0])
    p.add_argument("firmware", nargs="?", default=None, help="ardupilot, px4, or a --firmware list")
    p.add_argument("--emulated", default=None, help="fly an emulated profile instead (ardupilot, px4)")
    p.add_argument("--hover", type=float, default=6.0, help="s of flight")
    p.add_argument("--real-time", action="store_true", help="not in lockstep")
    p.add_argument("--timeout", type=float, default=400.0, help="wall s before the run is cut off")
    args = p.parse_args(argv)
    run = fly_hover(args.firmware, emulated=args.emulated, hover_s=args.hover, lockstep=not args.real_time,
                    timeout_s=args.timeout)
    print(json.dumps(run.summary(), indent=1))
    print("\n".join(dict.fromkeys(run.texts)))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
