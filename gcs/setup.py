"""Setting the vehicles up for a flight, and putting them down after it.

The sequence, for every vehicle, each step confirmed before the next:

0. with ``--give-signing-key``, the signing key (SETUP_SIGNING), until the vehicle signs with it;
1. its autopilot, from its HEARTBEAT, checked against the system description (:mod:`.autopilots`);
2. the streams the controller needs (SET_MESSAGE_INTERVAL, acknowledged);
3. the autopilot's parameters read, set and verified (ArduPilot: GUID_OPTIONS, ATC_ANGLE_BOOST,
   GUID_TIMEOUT; PX4: COM_OF_LOSS_T); then, for ArduPilot, its EKF with an absolute position
   (:func:`wait_for_estimates`);
4. for an autopilot that needs it (PX4), a setpoint stream at the control rate (level at the
   vehicle's heading, zero thrust) from :data:`PRESTREAM_S` before the mode change until the
   flight's first setpoints;
5. the flying mode (GUIDED_NOGPS / OFFBOARD), confirmed by the HEARTBEAT, asked for out of turn
   (MAV_CMD_REQUEST_MESSAGE) rather than waited for up to a second (all vehicles at once);
6. arming, all vehicles at once. A refusal (pre-arm checks still failing) disarms the ones that
   armed and tries again after :data:`ARM_RETRY_S`, up to ``arm_timeout_s``; then it is an error
   naming the vehicle and what it said.

Any error stops the set-up with no vehicle armed. At the end of a flight :func:`disarm_all` asks
first; a vehicle that refuses because it does not think it has landed (the payload hangs under it
over the stand, and neither land detector can see that) is disarmed by force: the policy is
README's "Faults" (Landing), in detail docs/faults.md.
"""

from __future__ import annotations

import logging
import time

import numpy as np

from protocol.mavlink_link import mavlink

from . import autopilots
from .autopilots.base import FORCE_DISARM, Autopilot, confirm_modes
from .vehicles import VehicleError, VehicleLinks

log = logging.getLogger("gcs")

POSITION_RATE_HZ = 50.0
# PX4's docs: a stream of at least 2 Hz for at least a second before OFFBOARD (offboard.md). It runs
# at the control rate: what the link carries in flight anyway, and a plant in lockstep with PX4
# firmware advances a tick per setpoint, so a slower stream would slow its clock (and the
# HEARTBEAT that confirms the mode) as much.
PRESTREAM_S = 1.5
ARM_RETRY_S = 1.0
SIGNING_START_TIMEOUT_S = 5.0


def stream_rates(control_rate_hz: float) -> dict[int, float]:
    """What the controller reads: each vehicle's attitude and rates every cycle, its position for monitoring."""
    return {mavlink.MAVLINK_MSG_ID_ATTITUDE_QUATERNION: control_rate_hz,
            mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED: POSITION_RATE_HZ}


def give_signing_key(links: VehicleLinks, ids, timeout_s: float = SIGNING_START_TIMEOUT_S) -> None:
    """Before step 1, with ``gcs fly --give-signing-key``: each vehicle is sent the key (SETUP_SIGNING,
    resent every second) until its messages arrive signed with it; VehicleError naming the vehicles
    that never sign. ArduPilot takes the key only disarmed (``GCS_MAVLINK::handle_setup_signing``)."""
    waiting = [vid for vid in ids if vid in links.signing.unsigned_until_signed]
    deadline = time.monotonic() + timeout_s
    while waiting:
        for vid in waiting:
            links.send_signing_key(vid)
        _serve(links, min(1.0, max(0.0, deadline - time.monotonic())))
        waiting = [vid for vid in waiting if vid in links.signing.unsigned_until_signed]
        if waiting and time.monotonic() >= deadline:
            raise VehicleError(f"vehicle(s) {waiting} sent no signed message within {timeout_s:g} s of being given "
                               "the key (SETUP_SIGNING): armed, a firmware without signing, or the key lost on the way; "
                               "no vehicle is armed")
    log.info("vehicles %s sign with key %s", list(ids), links.signing.id)


def identify(links: VehicleLinks, declared) -> dict[int, Autopilot]:
    """Each vehicle's autopilot (HEARTBEAT ``autopilot``), against its declared profile."""
    return {vid: autopilots.for_vehicle(vid, links.vehicles[vid].autopilot, profile)
            for vid, profile in zip(links.vehicles, declared)}


class PreStream:
    """Setpoints for the vehicles whose autopilot wants a stream before it arms: level at the heading the
    vehicle has, zero thrust (disarmed, or armed on the stand, it makes no lift). Runs from the links'
    service() (their ``keepalive``) until :meth:`stop`."""

    def __init__(self, links: VehicleLinks, ids, type_masks, rate_hz: float):
        self.links, self.ids, self.type_masks = links, list(ids), list(type_masks)
        self.period_s = 1.0 / rate_hz
        self.next_s = 0.0
        self.started_s = time.monotonic()

    def __call__(self) -> None:
        now = time.monotonic()
        if now < self.next_s or not self.ids:
            return
        self.next_s = now + self.period_s
        attitudes = np.array([_level(self.links.vehicles[vid].attitude) for vid in self.ids])
        reference = self.links.reference.now_s() if self.links.reference is not None else None
        stamp_ms = int(round(reference * 1e3)) if reference is not None else 0
        self.links.send_attitude_targets(self.ids, stamp_ms, attitudes, np.zeros((len(self.ids), 3)),
                                         np.zeros(len(self.ids)), self.type_masks)

    def stop(self) -> None:
        if self.links.keepalive is self:
            self.links.keepalive = None


def _level(attitude) -> np.ndarray:
    """Level, at the heading of ``attitude`` (body FRD to NED): what to hold on the ground."""
    if attitude is None:
        return np.eye(3)
    yaw = np.arctan2(attitude[1, 0], attitude[0, 0])
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def wait_for_estimates(links: VehicleLinks, ids, found: dict[int, Autopilot], timeout_s: float) -> None:
    """Step 3b: until every vehicle's state estimate is fit to fly on (ArduPilot: an EKF with an
    absolute position, :mod:`.autopilots.ardupilot`); VehicleError naming what each still lacks after
    ``timeout_s`` (``gcs fly --estimate-wait``; 0 skips the wait, for a vehicle with no position source)."""
    for vid in ids:
        found[vid].request_estimate_status(links, vid)
    deadline = time.monotonic() + timeout_s
    waiting = {vid: found[vid].estimate_ready(links.vehicles[vid]) for vid in ids}
    if any(waiting.values()):
        log.info("waiting for the vehicles' estimators: %s", "; ".join(f"vehicle {vid}: {why}"
                                                                       for vid, why in waiting.items() if why))
    started = time.monotonic()
    while any(waiting.values()):
        if time.monotonic() > deadline:
            raise VehicleError("; ".join(f"vehicle {vid}: {why}" for vid, why in waiting.items() if why) +
                               f" after {timeout_s:g} s (GPS, or motion capture as external navigation, not fused?"
                               " --estimate-wait 0 flies without); no vehicle is armed")
        _serve(links, 0.01)  # looked at often: the report comes at the rate asked for (step 2)
        waiting = {vid: found[vid].estimate_ready(links.vehicles[vid]) for vid in ids}
    if time.monotonic() - started > 0.5:
        log.info("the vehicles' estimators are ready after %.1f s", time.monotonic() - started)


def set_up(links: VehicleLinks, declared, control_rate_hz: float, arm_timeout_s: float,
           estimate_wait_s: float = 0.0) -> dict[int, Autopilot]:
    """Steps 1-6 of the module docstring; returns each vehicle's autopilot. VehicleError, with no
    vehicle armed, if any step fails."""
    ids = list(links.vehicles)
    found = identify(links, declared)
    for vid in ids:
        for message_id, rate_hz in stream_rates(control_rate_hz).items():
            links.set_message_interval(vid, message_id, rate_hz)
        found[vid].configure(links, vid)
        log.info("vehicle %d: %s, %s", vid, found[vid].name, found[vid].settings)
    if estimate_wait_s > 0:
        wait_for_estimates(links, ids, found, estimate_wait_s)
    streamed = [vid for vid in ids if found[vid].stream_before_arming]
    stream = None
    if streamed:
        stream = PreStream(links, streamed, [found[vid].type_mask for vid in streamed], control_rate_hz)
        links.keepalive = stream
        _serve(links, PRESTREAM_S)
    try:
        confirm_modes(links, [found[vid].enter_flying_mode(links, vid) for vid in ids])
        arm_all(links, ids, found, arm_timeout_s)
    except Exception:
        if stream is not None:
            stream.stop()
        _disarm_quietly(links, ids)
        raise
    log.info("vehicles %s armed: %s", ids, ", ".join(f"{vid} {found[vid].name}" for vid in ids))
    return found


def arm_all(links: VehicleLinks, ids, found: dict[int, Autopilot], timeout_s: float) -> None:
    """Arm every vehicle at once or none: see the module docstring, step 6."""
    deadline = time.monotonic() + timeout_s
    tries = 0
    while True:
        tries += 1
        results = links.command_each(ids, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1.0, what="arm")
        refused = {vid: r for vid, r in results.items() if r != mavlink.MAV_RESULT_ACCEPTED}
        if not refused:
            return
        armed = [vid for vid in ids if vid not in refused]
        if armed:  # all or none: the ones that armed wait disarmed for the others
            links.command_each(armed, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0.0, what="disarm")
        final = (time.monotonic() + ARM_RETRY_S > deadline
                 or not all(found[vid].retry_arming(r) for vid, r in refused.items()))
        if final:
            reasons = "; ".join(f"vehicle {vid} refused to arm: {links.refusal(vid, r)}" for vid, r in refused.items())
            raise VehicleError(f"{reasons} (after {tries} tries in {timeout_s - (deadline - time.monotonic()):.0f} s); "
                               "no vehicle is armed")
        if tries == 1:
            log.warning("arming refused (%s); trying again every %g s for up to %g s", "; ".join(
                f"vehicle {vid}: {links.refusal(vid, r)}" for vid, r in refused.items()), ARM_RETRY_S, timeout_s)
        _serve(links, ARM_RETRY_S)


def disarm_all(links: VehicleLinks, ids) -> list[int]:
    """Disarm, forcing the vehicles that refuse an ordinary disarm; returns the ids that needed force."""
    results = links.command_each(ids, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0.0, what="disarm")
    refused = [vid for vid, r in results.items() if r != mavlink.MAV_RESULT_ACCEPTED]
    if refused:
        log.info("vehicle(s) %s refused to disarm (%s): forcing it", refused,
                 "; ".join(links.refusal(vid, results[vid]) for vid in refused))
        links.command_all(refused, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0.0, FORCE_DISARM, what="disarm by force")
    return refused


def _disarm_quietly(links: VehicleLinks, ids) -> None:
    """After a failed set-up: nobody stays armed, whatever answered what (a lost ACK may hide an arming)."""
    try:
        links.command_each([vid for vid in ids if links.vehicles[vid].address is not None],
                           mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0.0, what="disarm", retries=3)
    except VehicleError as exc:
        log.error("after the failed set-up: %s", exc)


def _serve(links: VehicleLinks, seconds: float) -> None:
    until = time.monotonic() + seconds
    while time.monotonic() < until:
        links.service()
        time.sleep(0.002)
