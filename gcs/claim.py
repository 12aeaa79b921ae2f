"""One ground controller per vehicle: a claim every other ground controller can see, over Zenoh.

A flying ``gcs fly`` holds one liveliness token per vehicle it flies,
``<prefix>/gcs/active/<vehicle id>/<its Zenoh id>``. A second one, started against the same
vehicles, declares its own, then asks who holds a token on any of them: finding another's, it
withdraws and refuses (:class:`VehiclesTaken`) before it has sent a vehicle any command or
request (its own HEARTBEAT, which commands nothing, aside). Declaring before asking makes two
started together refuse rather than both fly, as long as each one's token has reached the router
before the other asks (the declaration is not acknowledged: two started within a few
milliseconds could both fly); the one already flying never looks again, so a late-comer cannot
stop it. A token lives as long as the
session that declared it: a ground controller that crashes or loses its network frees its
vehicles when Zenoh notices (at once for a closed socket, after the lease, 10 s, otherwise), and
one whose router restarts declares its tokens again as it reconnects.

What it cannot see: a ground controller that is not on the same Zenoh network (another router, a
peer-mode session of its own to the plant: peers do not pass other peers' tokens on) or not this
program. Behind it stand the vehicles' own rules (the plant refuses commands from a second
sender once armed, ``sitl_plant/link_guard.py``; real autopilots have no such rule: README
"Deployment").
"""

from __future__ import annotations

import logging

from protocol import zenoh_link

log = logging.getLogger("gcs")

QUERY_TIMEOUT_S = 2.0


class VehiclesTaken(RuntimeError):
    """Another ground controller holds a claim on one of the vehicles this one was to fly."""


class VehicleClaim:
    """This ground controller's tokens on ``vehicle_ids``: :meth:`take` once Zenoh reaches the plant,
    :meth:`release` at the end (closing the session releases them too)."""

    def __init__(self, session, prefix: str, vehicle_ids):
        self.session = session
        self.keys = zenoh_link.keys(prefix)
        self.ids = [int(v) for v in vehicle_ids]
        self.zid = str(session.info.zid())
        self.tokens: list = []

    @property
    def taken(self) -> bool:
        return bool(self.tokens)

    def take(self) -> None:
        """Declare the tokens, then refuse (withdrawing them) if another's is on any of the vehicles."""
        self.tokens = [self.session.liveliness().declare_token(self.keys.active(vid, self.zid)) for vid in self.ids]
        others = self.holders()
        if others:
            self.release()
            by: dict[str, list[int]] = {}
            for vid, zids in sorted(others.items()):
                for zid in zids:
                    by.setdefault(zid, []).append(vid)
            held = "; ".join(f"vehicle(s) {vids} by Zenoh id {zid}" for zid, vids in sorted(by.items()))
            raise VehiclesTaken(
                f"another ground controller is flying these vehicles ({held}: liveliness tokens "
                f"{self.keys.gcs_active}/<vehicle id>/<Zenoh id>): one gcs per vehicle. Not sending them "
                "anything; land or stop the other one first")
        log.info("claimed vehicles %s as %s", self.ids, self.zid)

    def holders(self) -> dict[int, set[str]]:
        """Vehicle id -> the Zenoh ids of the other ground controllers holding a token on it."""
        others: dict[int, set[str]] = {}
        for reply in self.session.liveliness().get(f"{self.keys.gcs_active}/**", timeout=QUERY_TIMEOUT_S):
            if reply.ok is None:
                continue
            parts = str(reply.ok.key_expr)[len(self.keys.gcs_active) + 1:].split("/")
            if len(parts) != 2 or not parts[0].isdigit():
                continue
            vid, zid = int(parts[0]), parts[1]
            if vid in self.ids and zid != self.zid:
                others.setdefault(vid, set()).add(zid)
        return others

    def release(self) -> None:
        for token in self.tokens:
            try:
                token.undeclare()
            except Exception:  # the session may be closed already
                pass
        self.tokens = []
