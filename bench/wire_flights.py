"""The paper's figure-eight over the wire in lockstep, one flight per autopilot profile (issue 11).

Each flight is ``gcs demo --lockstep --initial-position 0 4.2 -0.5 --duration 20`` run from
Python (``gcs.demo.run_demo``: the plant a separate process, MAVLink and Zenoh between them), as
``tests/test_autopilot_flight.py`` flies them. The start is the figure-eight's own, at rest: the
paper's start (1.27 m off, links vertical) is a violent first second that only the ``ideal``
attitude loop survives, and by t = 10 s the ideal flight is the same from either start.

Errors over t in [10, 20] s (the paper's Fig. 3 definitions, ``gcs.metrics.tracking_errors``),
the smallest link tension over the logged flight from t = 2 s on (the return to the stand
included), and the outcome, beside the issue's floor and goal for the profile.
"""

from __future__ import annotations

import dataclasses
import json
import time
from dataclasses import dataclass
from pathlib import Path

from gcs.demo import DemoConfig, run_demo
from gcs.metrics import FlightLog, tracking_errors
from protocol.system import System, load_system

START = (0.0, 4.2, -0.5)  # the figure-eight's own start, at rest (NED m)
DURATION_S = 20.0
WINDOW_S = (10.0, 20.0)
TENSION_FROM_S = 2.0


@dataclass(frozen=True)
class Profile:
    """One row of the per-profile table: the plant's system and the autopilots it flies.

    ``floor_m`` / ``goal_m``: the issue's payload position RMS bounds. ``autopilots``: per-vehicle
    profiles given to the plant (``--autopilot``) and declared to the ground controller
    (``System.with_autopilots``); None keeps the description's.
    """

    key: str
    system_name: str
    floor_m: float
    goal_m: float | None
    autopilots: tuple | None = None
    floor_text: str = ""

    def label(self) -> str:
        fleet = "/".join(self.autopilots) if self.autopilots else self.key
        return f"{fleet} ({self.system_name})"


PROFILES = (
    # The ideal floor is issue 11's "0.13 mm unchanged": the lockstep result before the profiles
    # (README "Results" and docs/performance.md: 0.131 mm), held to the two digits the issue gives.
    Profile("ideal", "lee2014", floor_m=0.135e-3, goal_m=None, floor_text="0.13 mm (unchanged)"),
    Profile("ardupilot", "lee2014_ardupilot", floor_m=0.01, goal_m=3e-3),
    Profile("px4", "lee2014_px4", floor_m=0.05, goal_m=3e-3),
    Profile("mixed", "lee2014_px4", floor_m=0.05, goal_m=3e-3, autopilots=("ideal", "ardupilot", "px4")),
)
PROFILE_KEYS = tuple(p.key for p in PROFILES)


def profile(key: str) -> Profile:
    return next(p for p in PROFILES if p.key == key)


def ground_system(p: Profile, gains_of: str | None = None) -> System:
    """The system the ground controller flies ``p`` with: the plant's own description (vehicles,
    their autopilot parameters) and, with ``gains_of``, the controller gains of another packaged
    system instead of its own. Only the ground controller's gains then differ from the packaged
    flight: the plant is started with ``p.system_name`` either way."""
    system = load_system(p.system_name)
    if p.autopilots:
        system = system.with_autopilots(p.autopilots)
    if gains_of is not None:
        system = dataclasses.replace(system, controller_gains=load_system(gains_of).controller_gains)
    return system


def fly(p: Profile, out: Path, gains_of: str | None = None, duration_s: float = DURATION_S,
        progress: bool = False) -> dict:
    """Fly ``p`` over the wire in lockstep into the run folder ``out``; the table row (see ``row``)."""
    out = Path(out)
    plant_args = ("--autopilot", ",".join(p.autopilots)) if p.autopilots else ()
    started = time.monotonic()
    summary = run_demo(DemoConfig(system=ground_system(p, gains_of), system_name=p.system_name,
                                  record_mcap=False,
                                  duration_s=duration_s, lockstep=True, out=out, plots=False,
                                  progress=progress, initial_position=START, plant_args=plant_args))
    wall_s = time.monotonic() - started
    result = row(p, summary, FlightLog.load_npz(out / "states.npz") if (out / "states.npz").exists() else None,
                 gains_of=gains_of, wall_s=wall_s)
    (out / "row.json").write_text(json.dumps(result, indent=2))
    return result


def row(p: Profile, summary: dict, log: FlightLog | None, gains_of: str | None = None,
        wall_s: float | None = None) -> dict:
    """The table row of one flight: errors over ``WINDOW_S`` (None where the flight ended before
    it), min tension from ``TENSION_FROM_S`` on, outcome, floor and goal and whether each is met."""
    r = {"profile": p.key, "label": p.label() + (f", {gains_of}'s gains" if gains_of else ""), "system": p.system_name, "gains": gains_of or p.system_name,
         "autopilots": list(p.autopilots) if p.autopilots else None, "outcome": summary["outcome"],
         "landed": summary["outcome"] == "landed", "floor_m": p.floor_m, "goal_m": p.goal_m,
         "flight_end_s": None if log is None else float(log.t[-1]), "wall_s": wall_s,
         "setpoints_sent": summary.get("setpoints_sent"), "lockstep_timeouts": summary.get("lockstep_timeouts"),
         "fallback_cycles": (summary.get("input_counters") or {}).get("fallback_cycles"),
         "thrust_saturated_cycles": summary.get("thrust_saturated_cycles"),
         "slack_command_cycles": summary.get("slack_command_cycles")}
    errors = None
    if log is not None and log.t[-1] >= WINDOW_S[1] - 1e-6:
        errors = tracking_errors(log, *WINDOW_S).as_dict()
        errors.pop("window_s")
    for k in ("payload_position_rms_m", "payload_position_max_m", "payload_attitude_error_max",
              "link_direction_error_max", "vehicle_attitude_error_max"):
        r[k] = None if errors is None else errors[k]
    after = None if log is None else log.tension[log.t >= TENSION_FROM_S]
    r["min_tension_after_2s_n"] = None if after is None or after.size == 0 else float(after.min())
    rms = r["payload_position_rms_m"]
    ok = r["landed"] and rms is not None and r["min_tension_after_2s_n"] is not None and r["min_tension_after_2s_n"] > 0
    r["meets_floor"] = bool(ok and rms <= p.floor_m)
    r["meets_goal"] = None if p.goal_m is None else bool(ok and rms <= p.goal_m)
    return r


def _length(value_m: float | None) -> str:
    if value_m is None:
        return "—"
    if value_m < 1e-3:
        return f"{value_m * 1e3:.3f} mm"
    if value_m < 1e-2:
        return f"{value_m * 1e3:.2f} mm"
    return f"{value_m * 1e2:.2f} cm"


def _bound(value_m: float) -> str:
    return f"{value_m * 1e3:g} mm" if value_m < 1e-2 else f"{value_m * 1e2:g} cm"


def _mark(met: bool | None) -> str:
    return "" if met is None else (" (met)" if met else " (**not met**)")


def _sci(value: float | None) -> str:
    return "—" if value is None else f"{value:.2e}"


def format_table(rows: list[dict]) -> str:
    """Markdown: each profile's figures beside its floor and goal."""
    lines = ["| vehicles (system) | outcome | position RMS | floor | goal | max Psi_0 | max Psi_q | max Psi_i | "
             "min tension after 2 s (N) |",
             "|---|---|---:|---:|---:|---:|---:|---:|---:|"]
    for r in rows:
        p = profile(r["profile"])
        floor = p.floor_text or f"<= {_bound(p.floor_m)}"
        goal = "—" if p.goal_m is None else f"<= {_bound(p.goal_m)}"
        tension = r["min_tension_after_2s_n"]
        lines.append(
            f"| {r['label']} | {r['outcome']} | {_length(r['payload_position_rms_m'])} | {floor}{_mark(r['meets_floor'])} | "
            f"{goal}{_mark(r['meets_goal'])} | {_sci(r['payload_attitude_error_max'])} | "
            f"{_sci(r['link_direction_error_max'])} | {_sci(r['vehicle_attitude_error_max'])} | "
            f"{'—' if tension is None else f'{tension:.2f}'} |")
    for r in rows:
        # The plant went on without our setpoints, or a cycle ran without its tick's payload sample
        # (a loaded machine): not the exact lockstep flight, and such a cycle logs the previous
        # tick's payload state against this tick's reference (one row of 7 mm seen on lee2014).
        if (r.get("lockstep_timeouts") or 0) > 0 or (r.get("fallback_cycles") or 0) > 0:
            lines.append(f"\n{r['label']}: {r.get('lockstep_timeouts') or 0} lockstep timeout(s), "
                         f"{r.get('fallback_cycles') or 0} cycle(s) without the tick's payload sample: "
                         "not the exact lockstep flight, fly it again")
    return "\n".join(lines)
