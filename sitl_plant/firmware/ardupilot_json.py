"""The plant as the physics of one ArduCopter SITL instance: ArduPilot's JSON interface.

``libraries/SITL/SIM_JSON.cpp`` (ArduPilot master 90700977c5). Started with ``--model
JSON:127.0.0.1``, the firmware sends one servo packet per physics step to UDP 9002 + 10 i
(or the port ``--sim-port-out`` names) and waits for the answer, which must come to the packet's source:

* servo packet, little-endian: ``uint16 magic`` (18458 with 16 channels, 29569 with 32),
  ``uint16 frame_rate`` (the rate it would like), ``uint32 frame_count``, ``uint16 pwm[n]``
  (microseconds, motor i on channel i for a quad);
* answer: one JSON object on its own line, ``"\\n{...}\\n"``, with no space after a colon (the
  firmware's parser reads ``"key":[`` literally): ``timestamp`` (s; the firmware's clock advances by
  its steps, truncated to whole microseconds: :meth:`JsonLink.timestamp_for`), ``imu.gyro`` (rad/s,
  body FRD), ``imu.accel_body`` (specific force, m/s^2,
  body FRD: ``[0, 0, -9.81]`` at rest), ``position`` and ``velocity`` (NED, m and m/s, from
  home), ``quaternion`` ([w, x, y, z], body to NED); ``no_time_sync: 1`` so that the firmware
  does not pace itself to the wall clock (the plant does, or runs as fast as it can).

Without an answer the firmware waits, resending its servo packet every second or so, with the
same ``frame_count``; an answer it cannot parse is ignored and the packet repeated.
"""

from __future__ import annotations

import json
import math
import socket
import struct
import time

import numpy as np

from protocol.mavlink_link import PortInUseError

MAGIC_16, MAGIC_32 = 18458, 29569
_SERVO_16 = struct.Struct("<HHI16H")
_SERVO_32 = struct.Struct("<HHI32H")
JSON_PORT = 9002  # + 10 * instance (SITL_cmdline.cpp --sim-port-out)


class FirmwareGone(RuntimeError):
    """An instance stopped answering (its process exited); the message says which."""


class JsonLink:
    """One instance's physics socket: servo packets in, sensor answers out."""

    def __init__(self, port: int = 0, host: str = "127.0.0.1"):
        """Listen on UDP ``port`` (0: any free one; the firmware is then told with ``--sim-port-out``)."""
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            self.sock.bind((host, port))
        except OSError as exc:
            self.sock.close()
            raise PortInUseError(f"cannot bind UDP {host}:{port} for ArduPilot's JSON physics: {exc.strerror}") from exc
        self.port = self.sock.getsockname()[1]
        self.address = None  # the firmware's, learnt from its first packet
        self.frame_count = -1
        self.frame_rate = 0
        self.pwm = np.full(16, 1000, dtype=np.int64)
        self.packets = 0
        self.repeats = 0  # packets whose frame_count we had answered already (it resent, or we were late)
        self.bad_packets = 0
        # The firmware's clock as SIM_JSON::recv_fdm keeps it: time_now_us += deltat * 1e6 (truncated
        # to whole us), deltat our timestamp less the last one; both start at 0 (SIM_Aircraft).
        self.firmware_us = 0
        self._timestamp = 0.0

    def receive(self, timeout_s: float) -> bool:
        """Wait up to ``timeout_s`` for the next new servo packet; True if one came (``pwm`` holds it)."""
        deadline = time.monotonic() + timeout_s
        while True:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                return False
            self.sock.settimeout(remaining)
            try:
                data, address = self.sock.recvfrom(512)
            except (socket.timeout, BlockingIOError):
                return False
            except OSError:
                continue
            if len(data) == _SERVO_16.size and struct.unpack_from("<H", data)[0] == MAGIC_16:
                fields = _SERVO_16.unpack(data)
            elif len(data) == _SERVO_32.size and struct.unpack_from("<H", data)[0] == MAGIC_32:
                fields = _SERVO_32.unpack(data)
            else:
                self.bad_packets += 1
                continue
            self.address = address
            _, self.frame_rate, frame_count = fields[:3]
            if frame_count == self.frame_count:
                self.repeats += 1
                continue
            self.frame_count = frame_count
            self.pwm = np.array(fields[3:3 + 16], dtype=np.int64)
            self.packets += 1
            return True

    def timestamp_for(self, target_us: int) -> float:
        """The timestamp that moves the firmware's clock to exactly ``target_us``: a step of 1 ms written
        as a difference of two doubles is a hair over or under 1000 us, and the firmware truncates."""
        last, now_us = self._timestamp, self.firmware_us
        t = last + (target_us - now_us) / 1e6
        for _ in range(64):
            reached = int(float(now_us) + (t - last) * 1e6)
            if reached == target_us:
                return t
            t = math.nextafter(t, math.inf if reached < target_us else -math.inf)
        raise ArithmeticError(f"no timestamp moves the firmware's clock from {now_us} to {target_us} us")

    def answer(self, firmware_us: int, gyro, accel_body, position, velocity, quaternion) -> None:
        """Send the state at the firmware's time ``firmware_us`` (see the module docstring for frames and units)."""
        timestamp = self.timestamp_for(firmware_us)
        doc = {"timestamp": timestamp,
               "imu": {"gyro": _list(gyro), "accel_body": _list(accel_body)},
               "position": _list(position), "velocity": _list(velocity), "quaternion": _list(quaternion),
               "no_time_sync": 1}
        if self.address is not None:
            self.sock.sendto(("\n" + json.dumps(doc, separators=(",", ":")) + "\n").encode(), self.address)
            self._timestamp, self.firmware_us = timestamp, firmware_us

    def close(self) -> None:
        self.sock.close()


def _list(values) -> list[float]:
    return [float(v) for v in values]
