"""The plant as the physics of one PX4 SITL instance: PX4's ``simulator_mavlink`` interface.

``src/modules/simulation/simulator_mavlink/SimulatorMavlink.cpp`` (PX4 main 02e73e3b6f, the
source of ``../shared/px4``). PX4 is the TCP client: ``simulator_mavlink start -c 4560+N``
keeps connecting to 127.0.0.1:4560 + N (``SimulatorMavlink::run``), so the plant listens there.
Over that connection (MAVLink 2):

* the plant sends HIL_SENSOR (``handle_message_hil_sensor``, ``update_sensors``): IMU 0's
  ``time_usec`` *is* PX4's clock (``px4_clock_settime``), and only fields whose group bits are all
  set in ``fields_updated`` are read (accel 0x7, gyro 0x38, mag 0x1C0, baro 0x1A00); specific force
  m/s^2 and rates rad/s (body FRD), field gauss, pressure hPa, temperature deg C;
* and HIL_GPS at 10 Hz (``handle_message_hil_gps``: degE7, mm, cm/s, fix type 3);
* PX4 answers every HIL_SENSOR, once all its tasks have run for that step, with one
  HIL_ACTUATOR_CONTROLS (``send_controls``): controls[0..3] the motors in [0, 1], all zero while
  disarmed, ``mode`` bit 128 armed. Before its output modules run it answers nothing, so during
  boot the sensors keep coming without waiting (what Gazebo's plugin does).

The world: home at PX4's default (47.397742 N, 8.545594 E, 488 m), the plant's NED origin; the
ISA atmosphere; the geomagnetic field there (WMM: 0.21 G north, 0.01 G east, 0.43 G down).

The sensors are noisy, as PX4's own simulated ones: PX4 takes a value that does not change at
all for a stuck sensor (``DataValidator``: ``ERROR_FLAG_STALE_DATA``) and stops publishing it, and
its estimator then never aligns its heading. The noise is Gaussian with the standard deviations
of PX4's simulators (``SensorBaroSim.cpp``: 1 Pa; ``SensorMagSim.cpp``: 0.02, 0.02, 0.03 G;
``sih.cpp`` ``reconstruct_sensors_signals`` at rest: 0.1 m/s^2, 0.01 rad/s), drawn from a seeded
generator per vehicle, so lockstep runs repeat.
"""

from __future__ import annotations

import math
import socket
from collections import deque
import time

import numpy as np

from protocol.mavlink_link import PortInUseError, mavlink, pack_next

SIMULATOR_PORT = 4560  # + instance (px4-rc.mavlinksim)
HOME_LAT_DEG, HOME_LON_DEG, HOME_ALT_M = 47.397742, 8.545594, 488.0
MAG_NED_GAUSS = np.array([0.2136, 0.0123, 0.4290])
EARTH_RADIUS_M = 6378137.0
SENSOR_FIELDS = 0x7 | 0x38 | 0x1C0 | 0x1A00  # accel, gyro, mag, baro (SimulatorMavlink.hpp)
ACCEL_NOISE_MPS2, GYRO_NOISE_RADPS = 0.1, 0.01
MAG_NOISE_GAUSS = np.array([0.02, 0.02, 0.03])
BARO_NOISE_HPA = 0.01


def isa_pressure_hpa(altitude_m: float) -> float:
    """ISA static pressure at ``altitude_m`` above mean sea level (troposphere)."""
    return 1013.25 * (1.0 - 2.25577e-5 * altitude_m) ** 5.25588


class SimulatorLink:
    """One PX4 instance's simulator connection: sensors out, motor outputs in."""

    def __init__(self, instance: int, system_id: int = 1, seed: int = 0):
        self.port = SIMULATOR_PORT + instance
        self.listener = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        self.listener.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # TCP: a stopped run's TIME_WAIT
        try:
            self.listener.bind(("127.0.0.1", self.port))
        except OSError as exc:
            self.listener.close()
            raise PortInUseError(f"cannot listen on TCP 127.0.0.1:{self.port} for PX4 instance {instance}'s simulator: "
                                 f"{exc.strerror} (another plant with PX4 firmware running?)") from exc
        self.listener.listen(1)
        self.conn: socket.socket | None = None
        self.encoder = mavlink.MAVLink(None, srcSystem=system_id, srcComponent=51)
        self._parser = mavlink.MAVLink(None)
        self._parser.robust_parsing = True
        self._pending: deque = deque()
        self.controls = np.zeros(16)
        self.armed = False
        self.replies = 0  # HIL_ACTUATOR_CONTROLS received
        self.sensors_sent = 0
        self.last_reply_usec = -1
        self._noise = np.random.default_rng([seed, system_id, 0x5E75])

    def accept(self, timeout_s: float) -> bool:
        self.listener.settimeout(timeout_s)
        try:
            self.conn, _ = self.listener.accept()
        except socket.timeout:
            return False
        self.conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        return True

    def send_sensors(self, time_usec: int, gyro, specific_force, R: np.ndarray, position, velocity,
                     with_gps: bool) -> None:
        altitude = HOME_ALT_M - float(position[2])
        noise = self._noise.standard_normal(10)
        accel = np.asarray(specific_force, dtype=float) + ACCEL_NOISE_MPS2 * noise[0:3]
        rates = np.asarray(gyro, dtype=float) + GYRO_NOISE_RADPS * noise[3:6]
        mag = R.T @ MAG_NED_GAUSS + MAG_NOISE_GAUSS * noise[6:9]
        pressure = isa_pressure_hpa(altitude) + BARO_NOISE_HPA * noise[9]
        temperature = 15.0 - 0.0065 * altitude
        data = pack_next(mavlink.MAVLink_hil_sensor_message(
            time_usec, *map(float, accel), *map(float, rates), *map(float, mag),
            pressure, 0.0, altitude, temperature, SENSOR_FIELDS, 0), self.encoder)
        if with_gps:
            data += self._gps(time_usec, position, velocity, altitude)
        self.conn.sendall(data)
        self.sensors_sent += 1

    def _gps(self, time_usec: int, position, velocity, altitude: float) -> bytes:
        north, east = float(position[0]), float(position[1])
        lat = HOME_LAT_DEG + math.degrees(north / EARTH_RADIUS_M)
        lon = HOME_LON_DEG + math.degrees(east / (EARTH_RADIUS_M * math.cos(math.radians(HOME_LAT_DEG))))
        vn, ve, vd = (float(v) for v in velocity)
        ground = math.hypot(vn, ve)
        cog = int(round(math.degrees(math.atan2(ve, vn)) % 360.0 * 100)) if ground > 0.05 else 65535
        return pack_next(mavlink.MAVLink_hil_gps_message(
            time_usec, 3, int(round(lat * 1e7)), int(round(lon * 1e7)), int(round(altitude * 1000)), 30, 40,
            int(round(ground * 100)), int(round(vn * 100)), int(round(ve * 100)), int(round(vd * 100)), cog, 12,
            0), self.encoder)

    def receive(self, timeout_s: float) -> bool:
        """The next HIL_ACTUATOR_CONTROLS, waiting up to ``timeout_s`` for it (0: only what has come);
        True if one came."""
        deadline = time.monotonic() + timeout_s
        while True:
            while self._pending:
                if self._take(self._pending.popleft()):
                    return True
            remaining = deadline - time.monotonic()
            self.conn.settimeout(max(remaining, 0.0))  # 0: non-blocking, one look
            try:
                data = self.conn.recv(65536)
            except (socket.timeout, BlockingIOError):
                return False
            if not data:
                raise ConnectionError("PX4 closed its simulator connection")
            self._pending.extend(self._parser.parse_buffer(data) or [])

    def _take(self, msg) -> bool:
        if msg.get_type() != "HIL_ACTUATOR_CONTROLS":
            return False
        self.controls[:] = msg.controls
        self.armed = bool(msg.mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED)
        self.last_reply_usec = int(msg.time_usec)
        self.replies += 1
        return True

    def close(self) -> None:
        for s in (self.conn, self.listener):
            if s is not None:
                try:
                    s.close()
                except OSError:
                    pass
