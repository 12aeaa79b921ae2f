"""PX4's navigator for the failsafe modes: the trajectory setpoint that Hold, Land and Return fly.

Followed from PX4-Autopilot main 02e73e3b6f (``src/modules/navigator/``,
``src/modules/flight_mode_manager/tasks/Auto/FlightTaskAuto.cpp``). One :class:`Navigator` per
vehicle, run at the plant's telemetry tick; it reads the vehicle's position estimate from its kernel
row and writes ``pos_sp``, ``vel_sp`` (NED; NaN = not set) and ``vel_limits`` for
:mod:`.px4_position_kernel`.

* Hold (``Loiter::set_loiter_position`` -> ``setLoiterItemFromCurrentPositionWithBraking``): the
  horizontal stop point ``Navigator::preproject_stop_point``, the current position plus the braking
  distance ``computeBrakingDistanceFromVelocity(v, MPC_JERK_AUTO, MPC_ACC_HOR, 0.6 MPC_JERK_AUTO)``
  = v (v / (2 MPC_ACC_HOR) + 0.6) along the course, at the current altitude; then held there.
* Land (``Land::on_activation``, ``FlightTaskAuto::_prepareLandSetpoints``): the same stop point
  horizontally; vertically a velocity setpoint only, MPC_LAND_SPEED below MPC_LAND_ALT2 above home,
  MPC_Z_VEL_MAX_DN above MPC_LAND_ALT1, interpolated between (no range finder: no MPC_LAND_CRWL).
* Return (``RTL::computeReturnAltitude``, ``RtlDirect``, RTL_TYPE 0, RTL_LAND_DELAY 0, no rally
  points, a multicopter): to home, the position at arming. Return altitude above home RTL_RETURN_ALT,
  inside the RTL_CONE_ANG cone within RTL_MIN_DIST lower (at least 2 NAV_ACC_RAD outside the
  acceptance radius, 2 x the distance inside it), never below the current altitude. CLIMBING (if
  below it) at the current position -> MOVE_TO_LOITER, home at the return altitude -> LAND at home
  as Land above. A landed vehicle does nothing (IDLE).

Not modelled: the trajectory is not PX4's jerk-limited ``PositionSmoothing`` but a velocity- and
acceleration-limited one (MPC_XY_CRUISE, MPC_Z_V_AUTO_UP/DN, MPC_ACC_HOR, MPC_ACC_UP_MAX /
MPC_ACC_DOWN_MAX), started from the vehicle's position and velocity as PX4's is; a waypoint is
reached when that trajectory has arrived and the vehicle is within NAV_ACC_RAD horizontally and
NAV_MC_ALT_RAD vertically; the heading is held throughout (PX4's MPC_YAW_MODE 0 would turn Return's
legs toward the waypoint); no weather vane, no RTL time estimate, no mission, rally point or
VTOL approach.
"""

from __future__ import annotations

import math

import numpy as np

HOLD, LAND, RETURN = "hold", "land", "return"
CLIMBING, MOVE_TO_LOITER, RTL_LAND, IDLE = "climbing", "move_to_loiter", "land", "idle"

DEFAULTS = {  # their PX4 defaults, from the files named
    "MPC_XY_CRUISE": 5.0, "MPC_Z_V_AUTO_UP": 3.0, "MPC_Z_V_AUTO_DN": 1.5,  # multicopter_autonomous_params.c
    "MPC_ACC_HOR": 3.0, "MPC_JERK_AUTO": 4.0,
    "MPC_ACC_UP_MAX": 4.0, "MPC_ACC_DOWN_MAX": 3.0,  # multicopter_altitude_mode_params.c
    "MPC_XY_VEL_MAX": 12.0, "MPC_Z_VEL_MAX_UP": 3.0, "MPC_Z_VEL_MAX_DN": 1.5,  # ..._limits_params.c
    "MPC_LAND_SPEED": 0.7, "MPC_LAND_ALT1": 10.0, "MPC_LAND_ALT2": 5.0,  # multicopter_takeoff_land_params.c
    "RTL_RETURN_ALT": 60.0, "RTL_DESCEND_ALT": 30.0, "RTL_MIN_DIST": 10.0, "RTL_CONE_ANG": 45,  # rtl_params.c
    "NAV_ACC_RAD": 10.0, "NAV_MC_ALT_RAD": 0.8,  # navigator_params.c
}
INTEGER_PARAMS = {"RTL_CONE_ANG"}  # of DEFAULTS, INT32 on PX4 (rtl_params.c): part of px4.INTEGER_PARAMS


def braking_distance(speed: float, params: dict) -> float:
    """``math::trajectory::computeBrakingDistanceFromVelocity`` as ``Navigator::preproject_stop_point`` calls it (m)."""
    # accel_delay_max = 0.6 * jerk over the jerk: 0.6 s whatever MPC_JERK_AUTO is (and never a division by it)
    return speed * (speed / (2.0 * horizontal_acceleration(params)) + 0.6)


def horizontal_acceleration(params: dict) -> float:
    """MPC_ACC_HOR, held to its documented minimum of 2 m/s^2 (multicopter_autonomous_params.c): PX4 takes
    a PARAM_SET outside a parameter's range, and a value of 0 or less here would stop the plant."""
    return max(2.0, float(params["MPC_ACC_HOR"]))


def stop_point(position: np.ndarray, velocity: np.ndarray, params: dict) -> np.ndarray:
    """The horizontal stop point (NED m, (2,)) of a vehicle at ``position`` moving at ``velocity`` (NED)."""
    speed = float(np.hypot(velocity[0], velocity[1]))
    if speed < 1e-6:
        return position[:2].copy()
    return position[:2] + velocity[:2] / speed * braking_distance(speed, params)


def land_speed(height_m: float, params: dict) -> float:
    """``FlightTaskAuto::_prepareLandSetpoints``: the descent speed (m/s) at ``height_m`` above home."""
    low, high = params["MPC_LAND_ALT2"], max(params["MPC_LAND_ALT1"], params["MPC_LAND_ALT2"])
    slow, fast = params["MPC_LAND_SPEED"], params["MPC_Z_VEL_MAX_DN"]
    if height_m <= low:
        return slow
    if height_m >= high:
        return fast
    return slow + (height_m - low) / (high - low) * (fast - slow)


def return_altitude(position: np.ndarray, home: np.ndarray, params: dict) -> float:
    """``RTL::computeReturnAltitude`` for a multicopter returning home: the height (m, up) above home."""
    height = float(home[2] - position[2])
    maximum = params["RTL_RETURN_ALT"]
    if params["RTL_CONE_ANG"] <= 0:
        return max(height, maximum)
    distance = float(np.hypot(*(position[:2] - home[:2])))
    acceptance = params["NAV_ACC_RAD"]
    altitude = maximum
    if distance <= acceptance:
        altitude = 2.0 * distance
    else:
        if distance <= params["RTL_MIN_DIST"]:
            cone = math.radians(min(max(params["RTL_CONE_ANG"], 1.0), 89.0))
            altitude = min(distance / math.tan(cone), altitude)
        altitude = max(altitude, 2.0 * acceptance)
    # math::constrain(altitude, current, maximum): below the current height -> the current height
    return height if altitude < height else min(altitude, maximum)


class Trajectory:
    """A velocity- and acceleration-limited trajectory (NED), the stand-in for ``PositionSmoothing``."""

    def __init__(self, position: np.ndarray, velocity: np.ndarray):
        self.p = np.array(position, dtype=float)
        self.v = np.array(velocity, dtype=float)

    def toward(self, target_xy, target_z, dt: float, params: dict, descent_mps: float | None = None) -> None:
        """Advance ``dt`` s toward ``target_xy`` (2,) and ``target_z`` (m, down), or down at ``descent_mps``."""
        error = np.asarray(target_xy) - self.p[:2]
        distance = float(np.hypot(*error))
        acc_xy = horizontal_acceleration(params)
        speed = min(params["MPC_XY_CRUISE"], math.sqrt(2.0 * acc_xy * distance))
        wanted = error / distance * speed if distance > 1e-6 else np.zeros(2)
        change = wanted - self.v[:2]
        norm = float(np.hypot(*change))
        if norm > acc_xy * dt:
            change *= acc_xy * dt / norm
        self.v[:2] += change
        if descent_mps is None:
            dz = target_z - self.p[2]
            up = dz < 0.0
            acc_z = params["MPC_ACC_UP_MAX"] if up else params["MPC_ACC_DOWN_MAX"]
            limit = params["MPC_Z_V_AUTO_UP"] if up else params["MPC_Z_V_AUTO_DN"]
            wanted_z = math.copysign(min(limit, math.sqrt(2.0 * acc_z * abs(dz))), dz)
        else:
            acc_z, wanted_z = params["MPC_ACC_DOWN_MAX"], descent_mps
        self.v[2] += min(max(wanted_z - self.v[2], -acc_z * dt), acc_z * dt)
        self.p += self.v * dt
        if distance < 1e-3 and np.hypot(*self.v[:2]) < 1e-3:  # arrived: sit on the target
            self.p[:2] = target_xy
            self.v[:2] = 0.0
        if descent_mps is None and abs(target_z - self.p[2]) < 1e-3 and abs(self.v[2]) < 1e-3:
            self.p[2], self.v[2] = target_z, 0.0

    def arrived(self, target_xy, target_z) -> bool:
        return bool(np.allclose(self.p[:2], target_xy) and np.allclose(self.v, 0.0)
                    and (target_z is None or abs(self.p[2] - target_z) < 1e-6))


class Navigator:
    """The failsafe modes' setpoints for one vehicle (``memory``: its kernel row; ``params``: its parameters)."""

    def __init__(self, params: dict):
        self.params = params
        self.kind: str | None = None
        self.state = IDLE
        self.home = np.zeros(3)
        self.trajectory: Trajectory | None = None
        self.target_xy = np.zeros(2)
        self.target_z = 0.0

    def start(self, kind: str, memory, home: np.ndarray) -> None:
        """Enter Hold, Land or Return from the vehicle's present position and velocity; the setpoint is
        written at once, so the position controller never runs on a stale one."""
        position, velocity = np.array(memory["position"]), np.array(memory["velocity"])
        self.kind, self.home = kind, np.array(home, dtype=float)
        self.trajectory = Trajectory(position, velocity)
        self.target_xy, self.target_z = stop_point(position, velocity, self.params), float(position[2])
        if kind == RETURN:
            if memory["landed"]:
                self.state = IDLE  # RtlDirect::getActivationState: "don't go into RTL if landed"
            else:
                altitude = return_altitude(position, self.home, self.params)
                self.target_z = float(self.home[2] - altitude)
                self.state = CLIMBING if -position[2] + self.home[2] < altitude else MOVE_TO_LOITER
                if self.state == CLIMBING:
                    self.target_xy = position[:2].copy()
                else:
                    self.target_xy = self.home[:2].copy()
        self.update(0.0, memory)

    def stop(self) -> None:
        self.kind = None

    def update(self, dt: float, memory) -> None:
        """Advance ``dt`` s and write the trajectory setpoint into ``memory``."""
        if self.kind is None:
            return
        p = self.params
        position = np.array(memory["position"])
        height = float(self.home[2] - position[2])
        landing = self.kind == LAND or (self.kind == RETURN and self.state == RTL_LAND)
        if self.kind == RETURN and self.state == IDLE:  # landed: stay where it is
            memory["pos_sp"] = position
            memory["vel_sp"] = (np.nan, np.nan, np.nan)
            self._limits(memory)
            return
        descent = land_speed(height, p) if landing else None
        self.trajectory.toward(self.target_xy, self.target_z, dt, p, descent)
        t = self.trajectory
        memory["pos_sp"] = (t.p[0], t.p[1], np.nan if landing else t.p[2])
        memory["vel_sp"] = t.v
        self._limits(memory)
        if self.kind == RETURN and self._reached(position):
            if self.state == CLIMBING:
                self.state, self.target_xy = MOVE_TO_LOITER, self.home[:2].copy()
            elif self.state == MOVE_TO_LOITER:
                self.state = RTL_LAND

    def _reached(self, position) -> bool:
        """``MissionBlock::is_mission_item_reached_or_completed``, simplified (see the module docstring)."""
        if self.state not in (CLIMBING, MOVE_TO_LOITER) or not self.trajectory.arrived(self.target_xy, self.target_z):
            return False
        return (float(np.hypot(*(position[:2] - self.target_xy))) <= self.params["NAV_ACC_RAD"]
                and abs(position[2] - self.target_z) <= self.params["NAV_MC_ALT_RAD"])

    def _limits(self, memory) -> None:
        """MulticopterPositionControl::setVelocityLimits with FlightTaskAuto's constraints (stretched by 1.2)."""
        p = self.params
        up = min(1.2 * p["MPC_Z_V_AUTO_UP"], p["MPC_Z_VEL_MAX_UP"])
        down = max(1.2 * p["MPC_Z_V_AUTO_DN"], p["MPC_Z_VEL_MAX_DN"])
        memory["vel_limits"] = (p["MPC_XY_VEL_MAX"], up, down)
