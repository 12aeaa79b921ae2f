"""What the ground controller knows of each real autopilot: one file each behind one interface
(:mod:`.base`): mode numbers, the parameters to read, set and verify, the set-up sequence's
autopilot-specific steps, the SET_ATTITUDE_TARGET fields it reads, how it disarms and what its
failsafe does. The sequence itself is :mod:`gcs.setup`.

The vehicle's HEARTBEAT says which autopilot it is (``autopilot``: ArduPilot 3, PX4 12); the
system description's ``autopilot`` per vehicle says which it is meant to be, and the two must agree.
``ideal`` (the default, our own emulation, which speaks ArduPilot's MAVLink) is no real autopilot
and claims nothing: a vehicle declared so is flown as its HEARTBEAT says (``gcs demo --firmware px4``
on ``lee2014``, or real vehicles flown with a description that does not say).
"""

from __future__ import annotations

from protocol.mavlink_link import mavlink

from ..vehicles import VehicleError
from .ardupilot import ArduPilot
from .base import Autopilot
from .px4 import PX4

BY_HEARTBEAT = {mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA: ArduPilot, mavlink.MAV_AUTOPILOT_PX4: PX4}
# The system description's profiles that name a real autopilot, and the HEARTBEAT each must send.
DECLARED = {"ardupilot": ArduPilot, "px4": PX4}


def for_vehicle(system_id: int, heartbeat_autopilot: int, declared: str) -> Autopilot:
    """The autopilot of vehicle ``system_id``, from its HEARTBEAT, checked against its declared profile.

    Raises VehicleError for an autopilot we cannot fly or one that is not the declared one.
    """
    kind = BY_HEARTBEAT.get(heartbeat_autopilot)
    if kind is None:
        name = mavlink.enums["MAV_AUTOPILOT"].get(heartbeat_autopilot)
        raise VehicleError(f"vehicle {system_id}: its HEARTBEAT says autopilot {heartbeat_autopilot} "
                           f"({name.name if name else 'unknown'}); only ArduPilot and PX4 are flown")
    if DECLARED.get(declared, kind) is not kind:
        raise VehicleError(f"vehicle {system_id} is declared {declared!r} in the system description, but its "
                           f"HEARTBEAT says {kind.name}: wrong system id, or the wrong description")
    return kind()


__all__ = ["ArduPilot", "Autopilot", "PX4", "for_vehicle"]
