"""The end of a flight: the return to the stand at the trajectory's end (or on Ctrl-C), the hold
over it and the disarm, only with the payload resting on the stand (disarming in the air drops it).

A mixin of :class:`gcs.loop.FlightLoop` (its return is also the end of a rejoin, :mod:`.rejoin`): it
uses the loop's ``config``, ``trajectory``, ``stand``,
``estimate``, ``links``, ``ids``, ``counts`` and ``_say``.
"""

from __future__ import annotations

import logging

import numpy as np

from .setup import disarm_all
from .trajectory import ReturnToRest, Then
from .vehicles import VehicleError

log = logging.getLogger("gcs")

# Disarm only with the payload this close to the stand and this slow (the plant's stand takes 0.1 m).
LANDING_TOLERANCE_M = 0.05
LANDING_SPEED_M_S = 0.2


class EndSequence:
    """FlightLoop's return, hold and disarm (see the module docstring)."""

    def _end_sequence(self, t: float) -> bool:
        """Switch to the return at the end of the trajectory; disarm over the stand. True: no command this cycle."""
        if not self.ending and (t >= self.config.duration_s or self.return_requested):
            at = min(t, self.config.duration_s)
            if self.return_requested:
                self._say(t, f"trajectory ended at {at:.2f} s (interrupted): returning to the stand")
            self._return_to_stand(at, ReturnToRest(self.trajectory.at(at), tuple(self.stand), self.config.return_s))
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

    def _return_to_stand(self, at: float, move: ReturnToRest) -> None:
        """From flight time ``at`` the reference is ``move`` (ending at the stand), then the hold over it and the disarm."""
        self.trajectory = Then(self.trajectory, move, at)
        self.ending = True
        self.disarm_at = at + move.duration_s + self.config.hold_s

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
