"""Who may command an emulated vehicle: the sender checks the plant makes before an autopilot sees a message.

Signatures, when a key is configured, are checked first, by the vehicle's endpoint
(:mod:`protocol.mavlink_signing`); what reaches a :class:`LinkGuard` is then either signed with
the key or sent with signing off. Two checks follow, signed or not:

* **The ground station's system id**, as ArduPilot's ``GCS_MAVLINK::accept_packet``
  (``libraries/GCS_MAVLink/GCS_Common.cpp``) does with ``MAV_OPTIONS`` bit 0 ("Accept MAVLink
  only from MAV_GCS_SYSID", ``GCS::Option::GCS_SYSID_ENFORCE``) and ``MAV_GCS_SYSID`` (255 by
  default, ``GCS.cpp``): a message is taken if it comes from the vehicle's own system id, from
  the ground station's, or is RADIO / RADIO_STATUS; any other sender's is dropped. ArduPilot's
  default is off (bit 0 clear); the plant's is on, and ``sitl-plant --any-sender`` turns it off.
* **One ground station per flight**: from the moment a sender arms a vehicle until the vehicle is
  disarmed, that sender (its address, system id and component id) flies it. Commands, setpoints,
  mode changes and parameter writes from anyone else are refused and counted, and telemetry keeps
  going to the one flying it. Neither ArduPilot nor PX4 does this (each takes any sender's
  setpoints that passes the checks above); it is what a second ``gcs fly`` or a stray script on the
  network must not be able to do in the middle of somebody's flight.

Read-only requests (heartbeats, TIMESYNC, parameter reads, stream requests) from other senders are
answered: they cannot move a motor.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass

from protocol.mavlink_link import mavlink
from protocol.mavlink_signing import by_reason_and_kind

DEFAULT_GCS_SYSTEM_ID = 255  # MAV_GCS_SYSID's default (GCS.cpp), and our ground controller's id
ALWAYS_ACCEPTED = frozenset({mavlink.MAVLINK_MSG_ID_RADIO, mavlink.MAVLINK_MSG_ID_RADIO_STATUS})
# What can change how a vehicle flies: refused from anyone but the ground station flying it.
COMMANDING = frozenset({
    mavlink.MAVLINK_MSG_ID_SET_ATTITUDE_TARGET, mavlink.MAVLINK_MSG_ID_COMMAND_LONG, mavlink.MAVLINK_MSG_ID_COMMAND_INT,
    mavlink.MAVLINK_MSG_ID_SET_MODE, mavlink.MAVLINK_MSG_ID_PARAM_SET, mavlink.MAVLINK_MSG_ID_SET_POSITION_TARGET_LOCAL_NED,
    mavlink.MAVLINK_MSG_ID_SET_POSITION_TARGET_GLOBAL_INT, mavlink.MAVLINK_MSG_ID_MANUAL_CONTROL,
    mavlink.MAVLINK_MSG_ID_RC_CHANNELS_OVERRIDE, mavlink.MAVLINK_MSG_ID_SETUP_SIGNING,
    mavlink.MAVLINK_MSG_ID_MISSION_ITEM_INT, mavlink.MAVLINK_MSG_ID_MISSION_COUNT,
    mavlink.MAVLINK_MSG_ID_MISSION_SET_CURRENT, mavlink.MAVLINK_MSG_ID_MISSION_CLEAR_ALL,
})

NOT_THE_GCS = "not the ground station's system id"
NOT_FLYING_IT = "another ground station is flying it"


@dataclass(frozen=True)
class Sender:
    address: tuple
    system_id: int
    component_id: int

    def __str__(self) -> str:
        host, port = self.address[:2]
        return f"{self.system_id}/{self.component_id} at {host}:{port}"


class LinkGuard:
    """One vehicle's sender checks. :meth:`admit` before a message is handled; :meth:`handled` after,
    with the vehicle's arming before and after it, so that the sender that armed it holds it."""

    def __init__(self, vehicle_system_id: int, gcs_system_id: int = DEFAULT_GCS_SYSTEM_ID,
                 enforce_gcs_system_id: bool = True):
        self.vehicle_system_id = int(vehicle_system_id)
        self.gcs_system_id = int(gcs_system_id)
        self.enforce_gcs_system_id = bool(enforce_gcs_system_id)
        self.flown_by: Sender | None = None
        self.refused: Counter = Counter()  # (reason, message type) -> count
        self.refused_senders: Counter = Counter()  # str(Sender) -> count

    @staticmethod
    def sender_of(rx) -> Sender:
        header = rx.message.get_header()
        return Sender(tuple(rx.address), int(header.srcSystem), int(header.srcComponent))

    def admit(self, rx) -> bool:
        msg = rx.message
        msg_id = msg.get_msgId()
        if msg_id in ALWAYS_ACCEPTED:
            return True
        sender = self.sender_of(rx)
        if (self.enforce_gcs_system_id and sender.system_id not in (self.gcs_system_id, self.vehicle_system_id)):
            return self._refuse(NOT_THE_GCS, msg, sender)
        if self.flown_by is not None and sender != self.flown_by and msg_id in COMMANDING:
            return self._refuse(NOT_FLYING_IT, msg, sender)
        return True

    def may_redirect_telemetry(self, rx) -> bool:
        """Telemetry follows whoever speaks to the vehicle, except while somebody flies it."""
        return self.flown_by is None or self.sender_of(rx) == self.flown_by

    def handled(self, rx, armed_before: bool, armed_after: bool) -> None:
        if armed_after and not armed_before:
            self.flown_by = self.sender_of(rx)
        elif not armed_after:
            self.flown_by = None

    def vehicle_disarmed(self) -> None:
        """The vehicle disarmed by itself (landed, failsafe): nobody flies it now."""
        self.flown_by = None

    def _refuse(self, reason: str, msg, sender: Sender) -> bool:
        self.refused[(reason, msg.get_type())] += 1
        self.refused_senders[str(sender)] += 1
        return False

    def report(self) -> dict:
        return {"gcs_system_id": self.gcs_system_id, "enforce_gcs_system_id": self.enforce_gcs_system_id,
                "flown_by": str(self.flown_by) if self.flown_by else None, "refused": by_reason_and_kind(self.refused),
                "refused_total": sum(self.refused.values()), "refused_senders": dict(self.refused_senders)}
