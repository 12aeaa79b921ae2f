"""Internal forces: how the payload's load is shared among its links, where that moves no part of it.

The paper's allocation (muid) asks of the links ``mu = P^T (P P^T)^-1 [F_d; M_d]``, the minimum-norm
solution of ``P mu = [F_d; M_d]``. With n links ``P`` (6 x 3n) has a null space of dimension 3n - 6:
forces the links can exert on one another through the payload that add up to no force and no moment
on it. Which of them the law asks for decides the desired link directions ``q_id``, not the payload's
motion.

Where the law takes over links that hang some other way, that choice matters. Vehicles held by their
autopilots (:mod:`gcs.lost_vehicles`) stand where they stopped, and their links hang 20-45 degrees from
the directions of the minimum-norm allocation (a PX4 rejoin's first cycles, measured). The link loop
then asks for that whole change at once. The vehicles tilt hard to make it, and pull the payload
about while they do.

:func:`matching_internal_forces` finds the internal force that makes the desired directions the
measured ones, and :class:`InternalForceFade` takes it out smoothly. The law then starts where the
links are and moves them to its own directions at the fade's pace. The payload's wrench is the law's
own all along: the fade changes only how the links share it. This is the internal-force (null-space)
term of cooperative manipulation's load distribution (e.g. Walker, Freeman and Marcus, "Analysis of
motion and internal loading of objects grasped by multiple cooperating manipulators", IJRR 1991).

The law's exact derivatives of ``q_id`` take the allocation as constant, so the fade's own rate is
not in them; it is slow (seconds) against the link loop, and zero at both ends.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from protocol.geometry import E3
from protocol.system import System

from .control import minimum_norm_pinv

# The smallest tension, as a share of the payload's weight over n, for which the measured directions
# count as a configuration the links hold: below it a link is slack or pushing, and no internal force
# makes sense of it.
MIN_TENSION_SHARE = 0.1


def null_space_projector(system: System) -> np.ndarray:
    """``I - P^T (P P^T)^-1 P`` (3n, 3n): the part of a payload-frame link force vector that exerts no
    force and no moment on the payload."""
    p = system.allocation
    return np.eye(p.shape[1]) - minimum_norm_pinv(p) @ p


def matching_internal_forces(system: System, R0: np.ndarray, q: np.ndarray) -> np.ndarray | None:
    """The internal forces (n, 3) N, payload frame, in the null space of P, for which the allocation of
    the payload's static load (its weight, no moment) gives link forces along the measured directions
    ``q`` (n, 3) NED, with the payload's attitude ``R0``; or None where the directions cannot hold it
    (a tension found below MIN_TENSION_SHARE of its share, or no solution).

    The tensions are the least-squares solution of ``P (-R0^T q_i T_i) = [R0^T (-m0 g e3); 0]``: for a
    payload at rest on its links that system is consistent, and its solution the links' tensions.
    """
    n = system.n
    directions = -np.asarray(q, dtype=float) @ R0  # -R0^T q_i, row i: the unit force of link i on the payload
    columns = np.stack([system.allocation[:, 3 * i:3 * i + 3] @ directions[i] for i in range(n)], axis=1)
    weight = np.concatenate([R0.T @ (-system.payload_mass * system.gravity * E3), np.zeros(3)])
    tensions, *_ = np.linalg.lstsq(columns, weight, rcond=None)
    if not np.all(np.isfinite(tensions)) or tensions.min() < MIN_TENSION_SHARE * system.payload_mass * system.gravity / n:
        return None
    forces = (directions * tensions[:, None]).ravel()
    return (null_space_projector(system) @ forces).reshape(n, 3)


def smooth_fall(tau: float) -> float:
    """1 at tau <= 0 to 0 at tau >= 1, with zero first and second derivatives at both ends."""
    tau = min(max(tau, 0.0), 1.0)
    return 1.0 - tau ** 3 * (10.0 - 15.0 * tau + 6.0 * tau ** 2)


@dataclass
class InternalForceFade:
    """Internal forces held in full until ``start_s`` (flight time; None: not yet set) and faded out over
    ``duration_s`` after it."""

    forces: np.ndarray  # (n, 3) N, payload frame
    duration_s: float
    start_s: float | None = None

    def at(self, t: float) -> np.ndarray | None:
        """The forces to add to the allocation at ``t``; None once faded out."""
        if self.start_s is None:
            return self.forces
        if t >= self.start_s + self.duration_s:
            return None
        return smooth_fall((t - self.start_s) / self.duration_s) * self.forces
