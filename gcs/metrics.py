"""Flight logs and the tracking errors of the paper's Fig. 3."""

from __future__ import annotations

from dataclasses import asdict, dataclass, fields
from pathlib import Path

import numpy as np

from protocol.geometry import direction_distance, rotation_distance


@dataclass(frozen=True, slots=True)
class FlightLog:
    """Time series of a flight, one row per control cycle (K rows, n vehicles).

    t (K,) s; x0, x0_des (K, 3) m NED; R0, R0_des (K, 3, 3); q, q_des (K, n, 3);
    R, R_des (K, n, 3, 3) with R_des the commanded R_ic; thrust (K, n) N applied;
    moment (K, n, 3) N·m applied (body); tension (K, n) N in the links.
    """

    t: np.ndarray
    x0: np.ndarray
    x0_des: np.ndarray
    R0: np.ndarray
    R0_des: np.ndarray
    q: np.ndarray
    q_des: np.ndarray
    R: np.ndarray
    R_des: np.ndarray
    thrust: np.ndarray
    moment: np.ndarray | None  # None where the logger cannot know it (a ground station)
    tension: np.ndarray
    wall_time: np.ndarray | None = None  # (K,) s since 1970 on the ground controller's clock (the recording's stamps)

    def save_npz(self, path: str | Path) -> None:
        np.savez_compressed(path, **{f.name: getattr(self, f.name) for f in fields(self) if getattr(self, f.name) is not None})

    @classmethod
    def load_npz(cls, path: str | Path) -> "FlightLog":
        with np.load(path) as data:
            return cls(**{f.name: data[f.name] if f.name in data else None for f in fields(cls)})

    @classmethod
    def from_rows(cls, rows: list[dict]) -> "FlightLog":
        return cls(**{f.name: None if rows[0].get(f.name) is None else np.array([r[f.name] for r in rows]) for f in fields(cls)})


@dataclass(frozen=True, slots=True)
class TrackingErrors:
    """Errors as defined in the paper's Fig. 3 over a time window.

    Attributes
    ----------
    payload_position_rms_m : RMS of |x0 - x0d|
    payload_position_max_m : max of |x0 - x0d|
    payload_attitude_error_max : max of Psi_0 = 1/2 ||R0 - R0d||²
    link_direction_error_max : max over links of Psi_q = 1/2 ||q_i - q_id||²
    vehicle_attitude_error_max : max over vehicles of Psi_i = 1/2 ||R_i - R_ic||²
    vehicle_attitude_error_rms_rad : RMS over vehicles and samples of the angle between R_i and R_ic
        (a growing oscillation of the link and attitude loops shows as this growing from window to window)
    min_tension_n : smallest link tension, N
    window_s : (start, end) of the window
    """

    payload_position_rms_m: float
    payload_position_max_m: float
    payload_attitude_error_max: float
    link_direction_error_max: float
    vehicle_attitude_error_max: float
    vehicle_attitude_error_rms_rad: float
    min_tension_n: float
    window_s: tuple

    def as_dict(self) -> dict:
        return asdict(self)


FINAL_WINDOW_S = 10.0  # the summary judges a flight over its trajectory's last 10 s (the paper's Fig. 3 spans 10 s)


def final_window_errors(log: FlightLog, duration_s: float) -> dict:
    """The tracking errors over the trajectory's last FINAL_WINDOW_S, as a dict, when the log reaches
    its end; empty otherwise (a flight cut short is not judged on part of a window)."""
    if log.t[-1] < duration_s - 1e-6:
        return {}
    return tracking_errors(log, max(0.0, duration_s - FINAL_WINDOW_S), duration_s).as_dict()


def tracking_errors(log: FlightLog, start_s: float, end_s: float | None = None) -> TrackingErrors:
    """Errors of ``log`` over ``start_s <= t <= end_s`` (end of the log by default)."""
    end = float(log.t[-1]) if end_s is None else end_s
    sel = (log.t >= start_s - 1e-9) & (log.t <= end + 1e-9)
    if not np.any(sel):
        raise ValueError(f"no samples in [{start_s}, {end}] s")
    dx = np.linalg.norm(log.x0[sel] - log.x0_des[sel], axis=1)
    psi_i = rotation_distance(log.R_des[sel], log.R[sel])
    vehicle_angle = np.arccos(np.clip(1.0 - 0.5 * psi_i, -1.0, 1.0))  # Psi = 2 (1 - cos angle)
    return TrackingErrors(
        payload_position_rms_m=float(np.sqrt(np.mean(dx**2))),
        payload_position_max_m=float(dx.max()),
        payload_attitude_error_max=float(rotation_distance(log.R0_des[sel], log.R0[sel]).max()),
        link_direction_error_max=float(direction_distance(log.q_des[sel], log.q[sel]).max()),
        vehicle_attitude_error_max=float(psi_i.max()),
        vehicle_attitude_error_rms_rad=float(np.sqrt(np.mean(vehicle_angle**2))),
        min_tension_n=float(log.tension[sel].min()),
        window_s=(float(start_s), float(end)),
    )
