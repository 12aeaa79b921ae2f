"""System description: payload, links, vehicles, gains. Loaded from TOML and validated.

A description is one TOML file (see ``protocol/systems/lee2014.toml``)::

    name = "..."
    gravity_mps2 = 9.81
    [payload]            mass_kg, and inertia_kgm2 (3 or 3x3) or box_m (dimensions)
    [controller]         k_x0, k_v0, k_R0, k_Omega0, k_q, k_omega   (ground controller)
    [autopilot]          k_R, k_Omega, epsilon                      (vehicle attitude loop)
    [vehicle_defaults]   any vehicle key, applied to every [[vehicle]]
    [[vehicle]]          id, attach_m, link_length_m, mass_kg, inertia_kgm2,
                         max_thrust_n, max_moment_nm, thrust_expo, yaw_reference

Arrays are stacked with vehicles on the leading axis. All units SI; frames as in
README.md (world NED, body FRD, ``attach_m`` in the payload body frame).
"""

from __future__ import annotations

import tomllib
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from .errors import SystemConfigError
from .geometry import hat

MIN_VEHICLES = 3


@dataclass(frozen=True, slots=True)
class ControllerGains:
    """Gains of the paper's payload and link controller (ground controller side).

    ``k_x0, k_v0`` [1/s², 1/s] position and velocity of the payload (they multiply
    ``m0``); ``k_R0, k_Omega0`` [N·m, N·m·s] payload attitude; ``k_q, k_omega``
    [1/s², 1/s] link direction.
    """

    k_x0: float
    k_v0: float
    k_R0: float
    k_Omega0: float
    k_q: float
    k_omega: float

    def __post_init__(self):
        for name in ("k_x0", "k_v0", "k_R0", "k_Omega0", "k_q", "k_omega"):
            _require_positive(f"controller.{name}", getattr(self, name))


@dataclass(frozen=True, slots=True)
class AttitudeGains:
    """Gains of the vehicle attitude loop (Mi): ``M = -k_R/eps² e_R - k_Omega/eps e_Omega + ...``."""

    k_R: float
    k_Omega: float
    epsilon: float

    def __post_init__(self):
        for name in ("k_R", "k_Omega", "epsilon"):
            _require_positive(f"autopilot.{name}", getattr(self, name))

    @property
    def attitude_gain(self) -> float:
        """``k_R / eps²`` [N·m]."""
        return self.k_R / self.epsilon**2

    @property
    def rate_gain(self) -> float:
        """``k_Omega / eps`` [N·m·s]."""
        return self.k_Omega / self.epsilon


@dataclass(frozen=True, slots=True)
class System:
    """A validated payload-links-vehicles system.

    Attributes (n vehicles)
    ----------
    payload_mass : float, kg
    payload_inertia : (3, 3), kg·m², payload body frame
    attach : (n, 3), m, attachment points rho_i in the payload body frame
    link_length : (n,), m
    vehicle_mass : (n,), kg
    vehicle_inertia : (n, 3, 3), kg·m², vehicle body (FRD) frames
    max_thrust : (n,), N, thrust at normalized throttle 1
    max_moment : (n, 3), N·m, per-axis moment limits of the vehicles
    thrust_expo : (n,), thrust curve shape, 0 linear .. 1 quadratic (ArduPilot MOT_THST_EXPO)
    yaw_reference : (n, 3), unit vectors b1_i in NED that each vehicle's nose is steered towards
    vehicle_ids : (n,), MAVLink system ids
    gravity : float, m/s², along +e3 (down)
    """

    name: str
    gravity: float
    payload_mass: float
    payload_inertia: np.ndarray
    attach: np.ndarray
    link_length: np.ndarray
    vehicle_mass: np.ndarray
    vehicle_inertia: np.ndarray
    max_thrust: np.ndarray
    max_moment: np.ndarray
    thrust_expo: np.ndarray
    yaw_reference: np.ndarray
    vehicle_ids: np.ndarray
    controller_gains: ControllerGains
    attitude_gains: AttitudeGains
    allocation: np.ndarray = field(init=False, repr=False)  # the paper's P, (6, 3n)
    vehicle_inertia_inv: np.ndarray = field(init=False, repr=False)  # (n, 3, 3)
    attach_hat: np.ndarray = field(init=False, repr=False)  # hat(rho_i), (n, 3, 3)

    def __post_init__(self):
        n = self.attach.shape[0]
        _require_positive("gravity_mps2", self.gravity)
        _require_positive("payload.mass_kg", self.payload_mass)
        _require_spd("payload.inertia_kgm2", self.payload_inertia)
        if n < MIN_VEHICLES:
            raise SystemConfigError(
                "vehicle", f"{n} vehicle(s) given; the controller needs at least {MIN_VEHICLES} (rank(P) >= 6)"
            )
        shapes = {
            "attach": (n, 3), "link_length": (n,), "vehicle_mass": (n,), "vehicle_inertia": (n, 3, 3),
            "max_thrust": (n,), "max_moment": (n, 3), "thrust_expo": (n,), "yaw_reference": (n, 3),
            "vehicle_ids": (n,),
        }
        for name, shape in shapes.items():
            arr = getattr(self, name)
            if arr.shape != shape:
                raise SystemConfigError(name, f"shape {arr.shape}, expected {shape}")
            if not np.all(np.isfinite(arr)):
                raise SystemConfigError(name, "contains a non-finite value")
        for i in range(n):
            label = f"vehicle[{i}] (id {self.vehicle_ids[i]})"
            _require_positive(f"{label}.link_length_m", self.link_length[i])
            _require_positive(f"{label}.mass_kg", self.vehicle_mass[i])
            _require_positive(f"{label}.max_thrust_n", self.max_thrust[i])
            _require_spd(f"{label}.inertia_kgm2", self.vehicle_inertia[i])
            if np.any(self.max_moment[i] <= 0):
                raise SystemConfigError(f"{label}.max_moment_nm", "every axis limit must be > 0")
            if not 0.0 <= self.thrust_expo[i] <= 1.0:
                raise SystemConfigError(f"{label}.thrust_expo", f"{self.thrust_expo[i]} is outside [0, 1]")
            if abs(np.linalg.norm(self.yaw_reference[i]) - 1.0) > 1e-6:
                raise SystemConfigError(f"{label}.yaw_reference", "must be a unit vector")
            if self.vehicle_ids[i] < 1 or self.vehicle_ids[i] > 255:
                raise SystemConfigError(f"{label}.id", "MAVLink system ids are 1..255")
        ids, counts = np.unique(self.vehicle_ids, return_counts=True)
        if np.any(counts > 1):
            raise SystemConfigError("vehicle.id", f"duplicate vehicle id(s) {ids[counts > 1].tolist()}")
        p = allocation_matrix(self.attach)
        rank = np.linalg.matrix_rank(p)
        if rank < 6:
            raise SystemConfigError(
                "vehicle.attach_m",
                f"rank(P) = {rank} < 6 (the paper's condition (A1)): the attachment points cannot "
                "produce every payload force and moment; use at least 3 points not on one line",
            )
        for name in shapes:
            getattr(self, name).setflags(write=False)
        self.payload_inertia.setflags(write=False)
        object.__setattr__(self, "allocation", p)
        object.__setattr__(self, "vehicle_inertia_inv", np.linalg.inv(self.vehicle_inertia))
        object.__setattr__(self, "attach_hat", hat(self.attach))
        for derived in (p, self.vehicle_inertia_inv, self.attach_hat):
            derived.setflags(write=False)

    @property
    def n(self) -> int:
        """Number of vehicles."""
        return self.attach.shape[0]

    @property
    def total_mass(self) -> float:
        """Payload plus vehicles, kg."""
        return float(self.payload_mass + self.vehicle_mass.sum())

    def without_vehicles(self, indices) -> "System":
        """The same system with the vehicles at ``indices`` removed (validated again)."""
        keep = np.setdiff1d(np.arange(self.n), np.atleast_1d(indices))
        kw = {name: getattr(self, name)[keep].copy() for name in _VEHICLE_FIELDS}
        return System(
            name=f"{self.name}-minus-{list(np.atleast_1d(indices))}", gravity=self.gravity,
            payload_mass=self.payload_mass, payload_inertia=self.payload_inertia.copy(),
            controller_gains=self.controller_gains, attitude_gains=self.attitude_gains, **kw,
        )


_VEHICLE_FIELDS = (
    "attach", "link_length", "vehicle_mass", "vehicle_inertia", "max_thrust", "max_moment",
    "thrust_expo", "yaw_reference", "vehicle_ids",
)


def allocation_rank(attach: np.ndarray) -> int:
    """rank(P) of the vehicles attached at ``attach`` (k, 3); the paper's (A1) needs 6."""
    attach = np.asarray(attach, dtype=float).reshape(-1, 3)
    return int(np.linalg.matrix_rank(allocation_matrix(attach))) if attach.shape[0] else 0


def allocation_matrix(attach: np.ndarray) -> np.ndarray:
    """The paper's ``P = [I ... I; hat(rho_1) ... hat(rho_n)]``, shape (6, 3n)."""
    n = attach.shape[0]
    top = np.tile(np.eye(3), (1, n))
    bottom = np.concatenate(list(hat(attach)), axis=1)
    return np.vstack([top, bottom])


def box_inertia(mass: float, dims) -> np.ndarray:
    """Inertia of a uniform box of ``dims = (a, b, c)`` metres along body x, y, z."""
    a, b, c = (float(d) for d in dims)
    return mass / 12.0 * np.diag([b * b + c * c, a * a + c * c, a * a + b * b])


# --- thrust curve: normalized throttle (MAVLink) <-> newtons (everywhere else) -------


def thrust_from_normalized(system: System, throttle: np.ndarray) -> np.ndarray:
    """Thrust in N of normalized throttle ``(n,)`` in [0, 1] (clipped), through each vehicle's curve.

    The curve is ArduPilot's: ``f / f_max = (1 - expo) * u + expo * u²``.
    """
    u = np.clip(np.asarray(throttle, dtype=float), 0.0, 1.0)
    e = system.thrust_expo
    return system.max_thrust * ((1.0 - e) * u + e * u * u)


def normalized_from_thrust(system: System, thrust: np.ndarray) -> np.ndarray:
    """Normalized throttle in [0, 1] for thrust ``(n,)`` in N; thrust outside [0, f_max] is clipped."""
    y = np.clip(np.asarray(thrust, dtype=float) / system.max_thrust, 0.0, 1.0)
    e = system.thrust_expo
    linear = e < 1e-9
    safe_e = np.where(linear, 1.0, e)
    # Root of e u² + (1 - e) u - y = 0 in [0, 1], written to avoid cancellation.
    root = 2.0 * y / ((1.0 - e) + np.sqrt((1.0 - e) ** 2 + 4.0 * safe_e * y))
    return np.where(linear, y, root)


# --- loading -------------------------------------------------------------------------


def load_system(name_or_path: str | Path) -> System:
    """Load and validate a system: a packaged name (``"lee2014"``) or a path to a TOML file.

    Raises
    ------
    SystemConfigError
        naming the field that is missing or invalid.
    FileNotFoundError
        if neither a packaged system nor a file of that name exists.
    """
    text, source = _read_description(name_or_path)
    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise SystemConfigError("<toml>", f"not valid TOML: {exc}", source) from exc
    return system_from_dict(doc, source)


def packaged_systems() -> list[str]:
    """Names of the systems shipped with the package."""
    files = resources.files("protocol.systems")
    return sorted(p.name[:-5] for p in files.iterdir() if p.name.endswith(".toml"))


def _read_description(name_or_path: str | Path) -> tuple[str, str]:
    path = Path(name_or_path)
    if path.suffix == ".toml" or path.exists():
        if not path.is_file():
            raise FileNotFoundError(f"system description {path} does not exist")
        return path.read_text(), str(path)
    packaged = resources.files("protocol.systems") / f"{name_or_path}.toml"
    if not packaged.is_file():
        raise FileNotFoundError(
            f"no packaged system {name_or_path!r} (have {packaged_systems()}) and no such file"
        )
    return packaged.read_text(), f"packaged system {name_or_path!r}"


def system_from_dict(doc: dict[str, Any], source: str = "") -> System:
    """Build a :class:`System` from the parsed TOML document (see module docstring)."""
    try:
        payload = _table(doc, "payload", source)
        payload_mass = _number(payload, "mass_kg", "payload", source)
        if "inertia_kgm2" in payload:
            payload_inertia = _inertia(payload["inertia_kgm2"], "payload.inertia_kgm2", source)
        elif "box_m" in payload:
            dims = _vector(payload["box_m"], 3, "payload.box_m", source)
            if np.any(dims <= 0):
                raise SystemConfigError("payload.box_m", "box dimensions must be > 0", source)
            payload_inertia = box_inertia(payload_mass, dims)
        else:
            raise SystemConfigError("payload", "give inertia_kgm2 or box_m", source)

        ctrl = _table(doc, "controller", source)
        controller_gains = ControllerGains(
            **{k: _number(ctrl, k, "controller", source) for k in ControllerGains.__slots__}
        )
        ap = _table(doc, "autopilot", source)
        attitude_gains = AttitudeGains(**{k: _number(ap, k, "autopilot", source) for k in AttitudeGains.__slots__})

        defaults = doc.get("vehicle_defaults", {})
        vehicles = doc.get("vehicle", [])
        if not isinstance(vehicles, list) or not vehicles:
            raise SystemConfigError("vehicle", "no [[vehicle]] entries", source)
        rows = [{**defaults, **v} for v in vehicles]
        cols: dict[str, list] = {k: [] for k in _VEHICLE_FIELDS}
        for i, v in enumerate(rows):
            where = f"vehicle[{i}]"
            cols["vehicle_ids"].append(int(_number(v, "id", where, source)))
            cols["attach"].append(_vector(_get(v, "attach_m", where, source), 3, f"{where}.attach_m", source))
            cols["link_length"].append(_number(v, "link_length_m", where, source))
            cols["vehicle_mass"].append(_number(v, "mass_kg", where, source))
            cols["vehicle_inertia"].append(_inertia(_get(v, "inertia_kgm2", where, source), f"{where}.inertia_kgm2", source))
            cols["max_thrust"].append(_number(v, "max_thrust_n", where, source))
            cols["max_moment"].append(_vector(_get(v, "max_moment_nm", where, source), 3, f"{where}.max_moment_nm", source))
            cols["thrust_expo"].append(float(v.get("thrust_expo", 0.0)))
            yaw = _vector(v.get("yaw_reference", [1.0, 0.0, 0.0]), 3, f"{where}.yaw_reference", source)
            cols["yaw_reference"].append(yaw)
        arrays = {k: np.array(vals, dtype=int if k == "vehicle_ids" else float) for k, vals in cols.items()}
        return System(
            name=str(doc.get("name", source or "unnamed")),
            gravity=_number(doc, "gravity_mps2", "", source) if "gravity_mps2" in doc else 9.81,
            payload_mass=payload_mass,
            payload_inertia=payload_inertia,
            controller_gains=controller_gains,
            attitude_gains=attitude_gains,
            **arrays,
        )
    except SystemConfigError as exc:
        if source and not exc.source:
            raise SystemConfigError(exc.field, exc.problem, source) from None
        raise


def _table(doc, key, source):
    value = doc.get(key)
    if not isinstance(value, dict):
        raise SystemConfigError(key, f"missing table [{key}]", source)
    return value


def _get(table, key, where, source):
    if key not in table:
        raise SystemConfigError(f"{where}.{key}" if where else key, "missing", source)
    return table[key]


def _number(table, key, where, source) -> float:
    value = _get(table, key, where, source)
    name = f"{where}.{key}" if where else key
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise SystemConfigError(name, f"expected a number, got {value!r}", source)
    if not np.isfinite(value):
        raise SystemConfigError(name, f"{value} is not finite", source)
    return float(value)


def _vector(value, size, name, source) -> np.ndarray:
    try:
        arr = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        raise SystemConfigError(name, f"expected {size} numbers, got {value!r}", source) from None
    if arr.shape != (size,):
        raise SystemConfigError(name, f"expected {size} numbers, got shape {arr.shape}", source)
    if not np.all(np.isfinite(arr)):
        raise SystemConfigError(name, "contains a non-finite value", source)
    return arr


def _inertia(value, name, source) -> np.ndarray:
    arr = np.asarray(value, dtype=float)
    if arr.shape == (3,):
        arr = np.diag(arr)
    if arr.shape != (3, 3):
        raise SystemConfigError(name, "give 3 principal moments or a 3x3 matrix", source)
    return arr


def _require_positive(name: str, value: float) -> None:
    if not np.isfinite(value) or value <= 0:
        raise SystemConfigError(name, f"must be finite and > 0, got {value}")


def _require_spd(name: str, m: np.ndarray) -> None:
    if m.shape != (3, 3) or not np.all(np.isfinite(m)):
        raise SystemConfigError(name, "must be a finite 3x3 matrix")
    if not np.allclose(m, m.T, rtol=1e-9, atol=1e-12):
        raise SystemConfigError(name, "must be symmetric")
    if np.linalg.eigvalsh(m).min() <= 0:
        raise SystemConfigError(name, "must be positive-definite")
