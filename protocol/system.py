"""System description: payload, links, vehicles, gains. Loaded from TOML and validated.

A description is one TOML file (see ``protocol/systems/lee2014.toml``)::

    name = "..."
    gravity_mps2 = 9.81
    [payload]            mass_kg, and inertia_kgm2 (3 or 3x3) or box_m (dimensions)
    [controller]         k_x0, k_v0, k_R0, k_Omega0, k_q, k_omega   (ground controller)
    [autopilot]          k_R, k_Omega, epsilon                      (vehicle attitude loop)
    [vehicle_defaults]   any vehicle key, applied to every [[vehicle]] (tables merged key by key)
    [[vehicle]]          id, attach_m, link_length_m, mass_kg, inertia_kgm2,
                         max_thrust_n, max_moment_nm, thrust_expo, yaw_reference,
                         autopilot ("ideal" | "ardupilot" | "px4"),
                         [airframe] (rotors, protocol.airframe.Airframe: for ardupilot and px4),
                         [ardupilot], [px4] (that autopilot's parameters, by their real names),
                         connection (the ground station's link to it, in pymavlink's syntax:
                         "udpin:HOST:PORT", "udpout:HOST:PORT", "tcp:HOST:PORT", "tcpin:HOST:PORT",
                         "serial:DEVICE:BAUD"; see protocol.mavlink_connections; without it the
                         vehicle is on the ground station's --bind socket)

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

from .airframe import AIRFRAME_KEYS, Airframe
from .errors import SystemConfigError
from .geometry import hat
from .mavlink_connections import ConnectionSpec, ConnectionStringError, conflict, parse_connection

MIN_VEHICLES = 3
# cond(P) = sigma_max / sigma_min of the allocation matrix (its 2-norm condition number, P in SI: the
# moment rows in metres). Above this the points are degenerate in all but name: some payload force
# or moment then takes link forces a million times larger than another of the same size, and the
# minimum-norm allocation (gcs/control.py) amplifies round-off and noise by as much. The packaged
# systems are at 2 to 3.5 (tests/test_scale.py); rank(P) < 6 is refused before this is looked at.
MAX_ALLOCATION_CONDITION = 1e6
# The autopilot personalities a vehicle can have (sitl_plant/autopilots: one each); "ideal" is the
# paper's attitude law, the others behave as ArduCopter and PX4 do (README: Autopilot profiles).
AUTOPILOTS = ("ideal", "ardupilot", "px4")
MOTOR_DRIVEN = ("ardupilot", "px4")  # profiles whose vehicles need an [airframe]


@dataclass(frozen=True, slots=True)
class ControllerGains:
    """Gains of the paper's payload and link controller (ground controller side).

    ``k_x0, k_v0`` [1/s², 1/s] position and velocity of the payload (they multiply
    ``m0``); ``k_R0, k_Omega0`` [N·m, N·m·s] payload attitude; ``k_q, k_omega``
    [1/s², 1/s] link direction. ``k_i0`` [1/s³], optional (0: the paper's PD): integral action
    on the payload position, for the constant forces real vehicles add (gcs/position_integral.py),
    one number for every axis or three (north, east, down); the payload's loop on each axis,
    ``s³ + k_v0 s² + k_x0 s + k_i0``, is stable only for ``k_i0 < k_x0 k_v0``.
    ``attitude_lead_scale``, optional (1): the fraction of 1/P by which the attitude sent to an
    autopilot that reads no rate feed-forward (PX4) leads the one commanded (gcs/autopilots/px4.py).
    ``link_gains``, optional: ``((profile, k_q, k_omega), ...)``, the link-direction gains of the
    vehicles flown by that autopilot profile (TOML: ``[controller.px4] k_q = 4``...), since the link
    loop runs through each vehicle's own attitude response; the payload's gains are one loop, shared.
    A profile not listed takes ``k_q, k_omega``.
    """

    k_x0: float
    k_v0: float
    k_R0: float
    k_Omega0: float
    k_q: float
    k_omega: float
    k_i0: float | tuple[float, float, float] = 0.0
    attitude_lead_scale: float = 1.0
    link_gains: tuple = ()

    def __post_init__(self):
        for name in ("k_x0", "k_v0", "k_R0", "k_Omega0", "k_q", "k_omega"):
            _require_positive(f"controller.{name}", getattr(self, name))
        if not (np.isfinite(self.attitude_lead_scale) and 0.0 <= self.attitude_lead_scale <= 2.0):
            raise SystemConfigError("controller.attitude_lead_scale",
                                    f"must be within [0, 2] (a fraction of each vehicle's 1/P), got {self.attitude_lead_scale}")
        for entry in self.link_gains:
            profile, k_q, k_omega = entry
            if profile not in AUTOPILOTS:
                raise SystemConfigError(f"controller.{profile}", f"not an autopilot profile; one of {AUTOPILOTS}")
            _require_positive(f"controller.{profile}.k_q", k_q)
            _require_positive(f"controller.{profile}.k_omega", k_omega)
        axes = self.k_i0_axes
        if axes.shape != (3,):
            raise SystemConfigError("controller.k_i0", f"one number or three (north, east, down), got {self.k_i0!r}")
        for k in axes:
            if not (np.isfinite(k) and k >= 0.0):
                raise SystemConfigError("controller.k_i0", f"must be finite and >= 0, got {self.k_i0}")
            if k >= self.k_x0 * self.k_v0:
                raise SystemConfigError("controller.k_i0", f"{k:g} >= k_x0 * k_v0 = {self.k_x0 * self.k_v0:g}: the "
                                        "payload's position loop s^3 + k_v0 s^2 + k_x0 s + k_i0 would be unstable")

    def link_gains_for(self, profile: str) -> tuple[float, float]:
        """(k_q, k_omega) of a vehicle flown by ``profile``."""
        for name, k_q, k_omega in self.link_gains:
            if name == profile:
                return float(k_q), float(k_omega)
        return float(self.k_q), float(self.k_omega)

    @property
    def k_i0_axes(self) -> np.ndarray:
        """``k_i0`` on each axis (north, east, down)."""
        return np.broadcast_to(np.asarray(self.k_i0, dtype=float), (3,)) if np.ndim(self.k_i0) == 0 \
            else np.asarray(self.k_i0, dtype=float)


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
    autopilots : (n,) str, each vehicle's autopilot profile (a name of AUTOPILOTS)
    airframes : (n,) Airframe or None, each vehicle's rotors
    autopilot_parameters : (n,) dict, per vehicle {"ardupilot": {name: value}, "px4": {...}}, the
        parameters each autopilot runs with beyond its defaults
    connections : (n,) ConnectionSpec or None, each vehicle's link to the ground station (None: the
        ground station's --bind socket); vehicles with equal specs share one connection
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
    autopilots: tuple = ()
    airframes: tuple = ()
    autopilot_parameters: tuple = ()
    connections: tuple = ()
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
        if not self.autopilots:
            object.__setattr__(self, "autopilots", ("ideal",) * n)
        if not self.airframes:
            object.__setattr__(self, "airframes", (None,) * n)
        if not self.autopilot_parameters:
            object.__setattr__(self, "autopilot_parameters", tuple({} for _ in range(n)))
        if not self.connections:
            object.__setattr__(self, "connections", (None,) * n)
        for name in ("autopilots", "airframes", "autopilot_parameters", "connections"):
            if len(getattr(self, name)) != n:
                raise SystemConfigError(name, f"{len(getattr(self, name))} entries for {n} vehicles")
        for i in range(n):
            label = f"vehicle[{i}] (id {self.vehicle_ids[i]})"
            if self.autopilots[i] not in AUTOPILOTS:
                raise SystemConfigError(f"{label}.autopilot", f"{self.autopilots[i]!r} is not one of {AUTOPILOTS}")
            if self.connections[i] is not None and not isinstance(self.connections[i], ConnectionSpec):
                raise SystemConfigError(f"{label}.connection", "must be a ConnectionSpec (parse_connection) or None")
        self._check_connections()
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
        condition = _condition(p)
        if not condition <= MAX_ALLOCATION_CONDITION:
            raise SystemConfigError(
                "vehicle.attach_m",
                f"cond(P) = {condition:.3g} > {MAX_ALLOCATION_CONDITION:.0e}: the attachment points are nearly "
                "degenerate (nearly on one line, or all but a few at one point), so some payload force or moment "
                f"needs link forces {condition:.3g} times larger than another; spread the points apart",
            )
        for name in shapes:
            getattr(self, name).setflags(write=False)
        self.payload_inertia.setflags(write=False)
        object.__setattr__(self, "allocation", p)
        object.__setattr__(self, "vehicle_inertia_inv", np.linalg.inv(self.vehicle_inertia))
        object.__setattr__(self, "attach_hat", hat(self.attach))
        for derived in (p, self.vehicle_inertia_inv, self.attach_hat):
            derived.setflags(write=False)

    def _check_connections(self) -> None:
        """Two vehicles' connections that cannot both be opened (one device at two rates, one port bound
        twice) are an error now, not when the ground station opens them."""
        named = [(i, c) for i, c in enumerate(self.connections) if c is not None]
        for k, (i, a) in enumerate(named):
            for j, b in named[k + 1:]:
                why = conflict(a, b)
                if why:
                    raise SystemConfigError(
                        f"vehicle[{j}] (id {self.vehicle_ids[j]}).connection",
                        f"{str(b)!r} and vehicle[{i}] (id {self.vehicle_ids[i]})'s {str(a)!r}: {why}")

    @property
    def n(self) -> int:
        """Number of vehicles."""
        return self.attach.shape[0]

    @property
    def allocation_condition(self) -> float:
        """cond(P): the 2-norm condition number sigma_max / sigma_min of :attr:`allocation` (P in SI, its
        moment rows in metres, so the number depends on the payload's size as well as its shape).
        lee2014: 3.16; at most :data:`MAX_ALLOCATION_CONDITION` in a valid system."""
        return _condition(self.allocation)

    @property
    def total_mass(self) -> float:
        """Payload plus vehicles, kg."""
        return float(self.payload_mass + self.vehicle_mass.sum())

    def without_vehicles(self, indices) -> "System":
        """The same system with the vehicles at ``indices`` removed (validated again)."""
        keep = np.setdiff1d(np.arange(self.n), np.atleast_1d(indices))
        kw = {name: getattr(self, name)[keep].copy() for name in _VEHICLE_FIELDS}
        per_vehicle = {name: tuple(getattr(self, name)[i] for i in keep)
                       for name in ("autopilots", "airframes", "autopilot_parameters", "connections")}
        return System(
            name=f"{self.name}-minus-{list(np.atleast_1d(indices))}", gravity=self.gravity,
            payload_mass=self.payload_mass, payload_inertia=self.payload_inertia.copy(),
            controller_gains=self.controller_gains, attitude_gains=self.attitude_gains, **kw, **per_vehicle,
        )

    def with_autopilots(self, profiles) -> "System":
        """The same system with each vehicle's autopilot profile replaced (one name for all, or n)."""
        profiles = (profiles,) * self.n if isinstance(profiles, str) else tuple(profiles)
        kw = {name: getattr(self, name).copy() for name in _VEHICLE_FIELDS}
        return System(
            name=self.name, gravity=self.gravity, payload_mass=self.payload_mass,
            payload_inertia=self.payload_inertia.copy(), controller_gains=self.controller_gains,
            attitude_gains=self.attitude_gains, autopilots=profiles, airframes=self.airframes,
            autopilot_parameters=self.autopilot_parameters, connections=self.connections, **kw,
        )

    def require_airframes(self) -> None:
        """Every vehicle flown by a profile that drives rotors has an airframe whose rotors give its
        max_thrust_n (else SystemConfigError)."""
        for i, profile in enumerate(self.autopilots):
            if profile not in MOTOR_DRIVEN:
                continue
            label = f"vehicle[{i}] (id {self.vehicle_ids[i]})"
            frame = self.airframes[i]
            if frame is None:
                raise SystemConfigError(f"{label}.airframe",
                                        f"the {profile} profile drives rotors: give the vehicle an [airframe] table")
            if abs(frame.max_thrust_n - self.max_thrust[i]) > 1e-9 * self.max_thrust[i]:
                raise SystemConfigError(f"{label}.max_thrust_n",
                                        f"{self.max_thrust[i]} N, but its airframe's rotors give {frame.max_thrust_n} N")


_VEHICLE_FIELDS = (
    "attach", "link_length", "vehicle_mass", "vehicle_inertia", "max_thrust", "max_moment",
    "thrust_expo", "yaw_reference", "vehicle_ids",
)


def allocation_rank(attach: np.ndarray) -> int:
    """rank(P) of the vehicles attached at ``attach`` (k, 3); the paper's (A1) needs 6."""
    attach = np.asarray(attach, dtype=float).reshape(-1, 3)
    return int(np.linalg.matrix_rank(allocation_matrix(attach))) if attach.shape[0] else 0


def allocation_condition(attach: np.ndarray) -> float:
    """cond(P) (sigma_max / sigma_min; inf below rank 6) of the vehicles attached at ``attach`` (k, 3), m."""
    attach = np.asarray(attach, dtype=float).reshape(-1, 3)
    return _condition(allocation_matrix(attach)) if attach.shape[0] else float("inf")


def _condition(p: np.ndarray) -> float:
    sigma = np.linalg.svd(p, compute_uv=False)  # P is (6, 3n), n >= 2: six singular values
    if sigma.size < 6 or sigma[-1] <= 0.0:
        return float("inf")
    return float(sigma[0] / sigma[-1])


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


def system_description(name_or_path: str | Path) -> str:
    """The TOML text of a packaged system or a file, as :func:`load_system` reads it (for a recording
    to carry the description it was flown with)."""
    return _read_description(name_or_path)[0]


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
        # per-profile link gains are [controller.<profile>] tables, not a key of their own
        _known_keys(ctrl, (*(k for k in ControllerGains.__slots__ if k != "link_gains"), *AUTOPILOTS), "controller",
                    source)
        integral = {}
        per_profile = []
        for profile in AUTOPILOTS:
            if profile in ctrl:
                table = ctrl[profile]
                if not isinstance(table, dict):
                    raise SystemConfigError(f"controller.{profile}", "must be a table: [controller.%s] k_q = ..., "
                                            "k_omega = ..." % profile, source)
                _known_keys(table, ("k_q", "k_omega"), f"controller.{profile}", source)
                per_profile.append((profile, _number(table, "k_q", f"controller.{profile}", source),
                                    _number(table, "k_omega", f"controller.{profile}", source)))
        if per_profile:
            integral["link_gains"] = tuple(per_profile)
        if "attitude_lead_scale" in ctrl:
            integral["attitude_lead_scale"] = _number(ctrl, "attitude_lead_scale", "controller", source)
        if isinstance(ctrl.get("k_i0"), list):
            integral["k_i0"] = tuple(_vector(ctrl["k_i0"], 3, "controller.k_i0", source))
        elif "k_i0" in ctrl:
            integral["k_i0"] = _number(ctrl, "k_i0", "controller", source)
        controller_gains = ControllerGains(
            **{k: _number(ctrl, k, "controller", source) for k in ControllerGains.__slots__
               if k not in ("k_i0", "attitude_lead_scale", "link_gains")}, **integral
        )
        ap = _table(doc, "autopilot", source)
        _known_keys(ap, AttitudeGains.__slots__, "autopilot", source)
        attitude_gains = AttitudeGains(**{k: _number(ap, k, "autopilot", source) for k in AttitudeGains.__slots__})

        defaults = doc.get("vehicle_defaults", {})
        vehicles = doc.get("vehicle", [])
        if not isinstance(vehicles, list) or not vehicles:
            raise SystemConfigError("vehicle", "no [[vehicle]] entries", source)
        rows = [_merged(defaults, v) for v in vehicles]
        cols: dict[str, list] = {k: [] for k in _VEHICLE_FIELDS}
        autopilots, airframes, parameters, connections = [], [], [], []
        for i, v in enumerate(rows):
            where = f"vehicle[{i}]"
            cols["vehicle_ids"].append(int(_number(v, "id", where, source)))
            cols["attach"].append(_vector(_get(v, "attach_m", where, source), 3, f"{where}.attach_m", source))
            cols["link_length"].append(_number(v, "link_length_m", where, source))
            cols["vehicle_mass"].append(_number(v, "mass_kg", where, source))
            cols["vehicle_inertia"].append(_inertia(_get(v, "inertia_kgm2", where, source), f"{where}.inertia_kgm2", source))
            # without max_thrust_n, a vehicle with an airframe has its rotors' thrust
            cols["max_thrust"].append(_number(v, "max_thrust_n", where, source)
                                      if "max_thrust_n" in v or "airframe" not in v else float("nan"))
            cols["max_moment"].append(_vector(_get(v, "max_moment_nm", where, source), 3, f"{where}.max_moment_nm", source))
            cols["thrust_expo"].append(float(v.get("thrust_expo", 0.0)))
            yaw = _vector(v.get("yaw_reference", [1.0, 0.0, 0.0]), 3, f"{where}.yaw_reference", source)
            cols["yaw_reference"].append(yaw)
            autopilots.append(str(v.get("autopilot", "ideal")))
            airframes.append(_airframe(v["airframe"], f"{where}.airframe", source) if "airframe" in v else None)
            parameters.append({profile: _parameters(v.get(profile, {}), f"{where}.{profile}", source)
                               for profile in MOTOR_DRIVEN})
            if "max_thrust_n" not in v and airframes[-1] is not None:
                cols["max_thrust"][-1] = airframes[-1].max_thrust_n
            connections.append(_connection(v, f"{where} (id {cols['vehicle_ids'][-1]})", source))
        arrays = {k: np.array(vals, dtype=int if k == "vehicle_ids" else float) for k, vals in cols.items()}
        return System(
            name=str(doc.get("name", source or "unnamed")),
            gravity=_number(doc, "gravity_mps2", "", source) if "gravity_mps2" in doc else 9.81,
            payload_mass=payload_mass,
            payload_inertia=payload_inertia,
            controller_gains=controller_gains,
            attitude_gains=attitude_gains,
            autopilots=tuple(autopilots),
            airframes=tuple(airframes),
            autopilot_parameters=tuple(parameters),
            connections=tuple(connections),
            **arrays,
        )
    except SystemConfigError as exc:
        if source and not exc.source:
            raise SystemConfigError(exc.field, exc.problem, source) from None
        raise


def _merged(defaults: dict, vehicle: dict) -> dict:
    """A vehicle's entries over the defaults; tables (airframe, parameters) are merged key by key."""
    out = dict(defaults)
    for key, value in vehicle.items():
        out[key] = {**out[key], **value} if isinstance(value, dict) and isinstance(out.get(key), dict) else value
    return out


def _airframe(table, where, source) -> Airframe:
    if not isinstance(table, dict):
        raise SystemConfigError(where, "must be a table", source)
    unknown = set(table) - set(AIRFRAME_KEYS)
    if unknown:
        raise SystemConfigError(where, f"unknown key(s) {sorted(unknown)}; known: {list(AIRFRAME_KEYS)}", source)
    if "frame" not in table or "arm_length_m" not in table or "rotor_max_thrust_n" not in table:
        raise SystemConfigError(where, "needs frame, arm_length_m and rotor_max_thrust_n", source)
    values = {key: (str(value) if key == "frame" else _number(table, key, where, source)) for key, value in table.items()}
    try:
        return Airframe(**values)
    except SystemConfigError as exc:
        raise SystemConfigError(f"{where}.{exc.field.split('.')[-1]}", exc.problem, source) from None


def _connection(vehicle, where, source) -> ConnectionSpec | None:
    if "connection" not in vehicle:
        return None
    try:
        return parse_connection(vehicle["connection"])
    except ConnectionStringError as exc:
        raise SystemConfigError(f"{where}.connection", str(exc), source) from None


def _parameters(table, where, source) -> dict:
    if not isinstance(table, dict):
        raise SystemConfigError(where, "must be a table of parameter = value", source)
    return {str(name): _number(table, name, where, source) for name in table}


def _table(doc, key, source):
    value = doc.get(key)
    if not isinstance(value, dict):
        raise SystemConfigError(key, f"missing table [{key}]", source)
    return value


def _known_keys(table, known, where, source) -> None:
    """A gain table's keys are all gains: a misspelled one (k_i0 as ki0) would be silently unused."""
    unknown = sorted(set(table) - set(known))
    if unknown:
        raise SystemConfigError(where, f"unknown key(s) {unknown}; known: {list(known)}", source)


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
