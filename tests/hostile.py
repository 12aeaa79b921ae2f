"""A hostile sender on the same network as a flight: it finds the vehicles' and the ground station's
ports in the plant's log, and sends what a test tells it to, while the flight runs (layer 5)."""

from __future__ import annotations

import ast
import re
import threading
import time
from pathlib import Path

import numpy as np

from protocol.geometry import rotation_to_quaternion, so3_exp
from protocol.mavlink_link import (
    FORCE_ARM_MAGIC, UdpEndpoint, attitude_target, command_long, mavlink, new_encoder,
)
from protocol.mavlink_signing import wall_timestamp

UP = re.compile(r"plant up: \d+ vehicles at (\[.*?\]), GCS (\(.*?\))")
TILTED = rotation_to_quaternion(so3_exp(np.array([0.6, 0.0, 0.0])))  # 34 degrees of roll


def commanding_messages(target: int) -> list:
    """One of each message that moves a vehicle: a forced disarm, a mode change to LAND, a parameter
    write, and a tilted low-thrust attitude target."""
    return [command_long(target, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0.0, FORCE_ARM_MAGIC),
            mavlink.MAVLink_set_mode_message(target, mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 9),
            mavlink.MAVLink_param_set_message(target, 1, b"GUID_TIMEOUT", 0.0, mavlink.MAV_PARAM_TYPE_REAL32),
            attitude_target(0, target, TILTED, np.zeros(3), 0.1)]


def encoder(system_id=255, component_id=190, key: bytes | None = None, link_id: int = 0):
    """An encoder as the ground station's (system 255), unsigned or signed with ``key``."""
    enc = new_encoder(system_id, component_id)
    if key is not None:
        enc.signing.secret_key, enc.signing.link_id, enc.signing.sign_outgoing = key, link_id, True
        enc.signing.timestamp = wall_timestamp()
    return enc


class Hostile(threading.Thread):
    """Runs ``attack(self)`` on its own thread once the plant in ``run_dir`` is up (``start_on``:
    "up", or "flight" for once the stand has let go). ``vehicles`` / ``gcs``: the addresses."""

    def __init__(self, run_dir: Path, attack, start_on: str = "flight", timeout_s: float = 300.0):
        super().__init__(daemon=True)
        self.log_path = Path(run_dir) / "plant.log"
        self.attack, self.start_on, self.timeout_s = attack, start_on, timeout_s
        self.socket = UdpEndpoint(("127.0.0.1", 0), 255, 190)
        self.vehicles: list[tuple] = []
        self.gcs: tuple | None = None
        self.sent = 0
        self.error: BaseException | None = None

    def run(self) -> None:
        try:
            deadline = time.monotonic() + self.timeout_s
            while time.monotonic() < deadline:
                text = self.log_path.read_text(errors="replace") if self.log_path.exists() else ""
                if (m := UP.search(text)) and (self.start_on == "up" or "flight started" in text):
                    self.vehicles = ast.literal_eval(m.group(1))
                    self.gcs = ast.literal_eval(m.group(2))
                    self.attack(self)
                    return
                time.sleep(0.01)
            raise TimeoutError(f"no plant up in {self.log_path}")
        except BaseException as exc:  # reported by finish()
            self.error = exc
        finally:
            self.socket.close()

    def send(self, message, enc, address, pace_s: float = 0.0) -> None:
        self.socket.send_raw(message.pack(enc), address)
        self.sent += 1
        if pace_s:
            time.sleep(pace_s)

    def send_raw(self, data: bytes, address) -> None:
        self.socket.send_raw(data, address)
        self.sent += 1

    def finish(self) -> None:
        self.join(timeout=60)
        if self.error is not None:
            raise self.error


def signed_frames_in_tlog(path: Path, message_id: int, system_id: int = 255) -> list[bytes]:
    """The signed frames of ``message_id`` from ``system_id`` in a tlog, whole (its records: an 8-byte
    stamp and one frame; a partly written last record is left out)."""
    data = Path(path).read_bytes()
    out, i = [], 0
    while i + 8 + 12 <= len(data):
        start = i + 8
        if data[start] != mavlink.PROTOCOL_MARKER_V2:
            break
        length = data[start + 1] + 12 + (13 if data[start + 2] & 1 else 0)
        frame = data[start:start + length]
        if len(frame) < length:
            break
        msg_id = frame[7] | frame[8] << 8 | frame[9] << 16
        if frame[2] & 1 and frame[5] == system_id and msg_id == message_id:
            out.append(frame)
        i = start + length
    return out
