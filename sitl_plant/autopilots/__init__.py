"""The plant's autopilot personalities, one file each behind one interface (:mod:`.base`).

* ``ideal`` (:mod:`.ideal`): the paper's attitude law (Mi) at 52 rad/s, lenient MAVLink;
* ``ardupilot`` (:mod:`.ardupilot`, :mod:`.ardupilot_kernel`): ArduCopter in GUIDED modes;
* ``px4`` (:mod:`.px4`, :mod:`.px4_kernel`): PX4 multicopter in OFFBOARD.
"""

from __future__ import annotations

from protocol.system import System

from .base import Autopilot, Fleet


def make_fleets(system: System, clocks, telemetry_rate_hz: float, setpoint_timeout_s: float, skip=()):
    """The fleets of ``system``'s vehicles by profile, and every vehicle's autopilot in index order
    (None at the indices in ``skip``, which are flown by something else: real firmware)."""
    from .ardupilot import ArduCopterFleet
    from .ideal import IdealFleet
    from .px4 import PX4Fleet

    system.require_airframes()
    by_profile: dict[str, list[int]] = {}
    for i, profile in enumerate(system.autopilots):
        if i in skip:
            continue
        by_profile.setdefault(profile, []).append(i)
    fleets: list[Fleet] = []
    for profile, indices in by_profile.items():
        if profile == "ideal":
            fleets.append(IdealFleet(system, indices, clocks, telemetry_rate_hz, setpoint_timeout_s))
            continue
        kind = ArduCopterFleet if profile == "ardupilot" else PX4Fleet
        fleets.append(kind(indices, [system.vehicle_ids[i] for i in indices], [system.airframes[i] for i in indices],
                           [system.autopilot_parameters[i].get(profile, {}) for i in indices],
                           [clocks[i] for i in indices], telemetry_rate_hz))
    vehicles: list[Autopilot] = [None] * system.n
    for fleet in fleets:
        for autopilot in fleet.autopilots:
            vehicles[autopilot.index] = autopilot
    return fleets, vehicles
