"""Two things about PX4's OFFBOARD mode the source does not settle, measured on the real firmware.

The audit (``../shared/notes/autopilot-audit.md``) left open:

* **type_mask 0**: SET_ATTITUDE_TARGET with body rates publishes a rate setpoint beside the
  attitude setpoint, and the attitude controller publishes its own: what does a roll rate sent
  with a level attitude do in flight? Measured by hovering level with ``type_mask`` 0 and a
  roll rate of 1 rad/s in every message, against ``type_mask`` 7 (rates ignored).
* **Re-entry after an offboard loss**: does the vehicle come back to OFFBOARD when the setpoints
  resume? Measured by stopping the stream for 2 s in a hover and following HEARTBEAT.

The same two flights are flown with the emulated ``px4`` profile on PX4's SIH quad
(:mod:`bench.profile_steps`), so that a test can hold the emulation to what the firmware does.
"""

from __future__ import annotations

import shutil
import subprocess
import tempfile
import time
from pathlib import Path

import numpy as np

from protocol.mavlink_link import PX4_OFFBOARD, gcs_heartbeat, mavlink, px4_custom_mode
from sitl_plant.firmware.processes import PX4_DIR, start_px4, stop as stop_processes

from .firmware_steps import Client, Recording, quaternion_from_euler
from .profile_steps import PX4_SIH_QUAD, FreeFlight

HOVER = 0.49
ROLL_RATE = 1.0  # rad/s, sent with a level attitude
OFFBOARD_MODE = px4_custom_mode(PX4_OFFBOARD)
LEVEL = quaternion_from_euler(0.0, 0.0, 0.0)


def _summary(roll_t, roll, modes, stream_stop_s, stream_resume_s) -> dict:
    """Roll in the two hovers (mean and peak-to-peak, deg) and the mode timeline around the loss
    (the firmware's, as its HEARTBEATs tell it: they come once a second, so its times are late by up
    to a second)."""
    roll_t, roll = np.asarray(roll_t), np.degrees(np.asarray(roll))

    def window(a, b):
        sel = (roll_t >= a) & (roll_t < b)
        return {"mean_deg": float(roll[sel].mean()), "peak_to_peak_deg": float(np.ptp(roll[sel]))}

    phases = {name: window(a, b) for name, (a, b) in _ROLL_WINDOWS.items()}
    left = next((t for t, m in modes if t > stream_stop_s and m != OFFBOARD_MODE), None)
    back = next((t for t, m in modes if t > stream_resume_s and m == OFFBOARD_MODE), None)
    return {**phases, "offboard_left_after_s": None if left is None else left - stream_stop_s,
            "mode_in_loss": next((m for t, m in modes if t > stream_stop_s and m != OFFBOARD_MODE), None),
            "offboard_back_after_s": None if back is None else back - stream_resume_s}


# Times (s, from the start of the measured part) of the two hovers and the loss.
_ROLL_WINDOWS = {"type_mask_7": (1.0, 3.0), "type_mask_0_roll_rate": (4.0, 6.0)}
STREAM_STOP_S, STREAM_RESUME_S, END_S = 7.0, 9.0, 11.0


def _setpoint(t: float):
    """The measured part's setpoint at time t (None: silence)."""
    if t < 3.0:
        return LEVEL, 0.0, 7
    if t < 6.0:
        return LEVEL, ROLL_RATE, 0
    if STREAM_STOP_S <= t < STREAM_RESUME_S:
        return None
    return LEVEL, 0.0, 7


def firmware_quirks(px4_dir: Path = PX4_DIR, timeout_s: float = 180.0) -> dict:
    workdir = Path(tempfile.mkdtemp(prefix="px4-quirks-"))
    env = {"PX4_SYS_AUTOSTART": "10040", "PX4_SIM_MODEL": "sihsim_quadx", "PX4_SIMULATOR": "sihsim"}
    proc = start_px4(px4_dir, workdir, 0, env, subprocess.DEVNULL)
    client = Client(target_system=1)
    roll_t, roll, modes, texts, health = [], [], [], [], []
    deadline = time.monotonic() + timeout_s
    try:
        while client.address is None:
            client.endpoint.send(gcs_heartbeat(), ("127.0.0.1", 18570))
            client.poll()
            if time.monotonic() > deadline or proc.poll() is not None:
                raise RuntimeError("no MAVLink from px4")
            time.sleep(0.1)
        client.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, mavlink.MAVLINK_MSG_ID_ATTITUDE, 5000)
        client.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, mavlink.MAVLINK_MSG_ID_SYS_STATUS, 200000)
        while True:
            client.setpoint(LEVEL, 0.0)
            if client.command(mavlink.MAV_CMD_DO_SET_MODE, 1, 6, 0, wait_s=0.2) == 0 and \
                    client.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1, wait_s=0.2) == 0:
                break
            if time.monotonic() > deadline:
                raise RuntimeError(f"OFFBOARD/arming refused: {client.texts[-5:]}")
            time.sleep(0.05)
        start = None
        next_send = 0.0
        while True:
            client.poll()
            if client.attitude is None:
                continue
            now = client.attitude[0]
            start = now if start is None else start
            t = now - start - 3.0  # 2 s of climb and 1 s of hover first
            if t >= END_S:
                break
            if client.heartbeat is not None and (not modes or modes[-1][1] != client.heartbeat.custom_mode):
                modes.append((t, client.heartbeat.custom_mode))
            while client.texts:
                texts.append((t, client.texts.pop(0)))
            if client.sys_status is not None and (not health or health[-1][1] != _health(client.sys_status)):
                health.append((t, _health(client.sys_status)))
            roll_t.append(t)
            roll.append(client.attitude[1])
            if now >= next_send:
                next_send = now + 0.02
                sp = (LEVEL, 0.0, 7) if t < -1.0 else _setpoint(t)
                thrust = 0.6 if t < -1.0 else HOVER
                if sp is not None:
                    q, rate, mask = sp
                    client.endpoint.send(mavlink.MAVLink_set_attitude_target_message(0, 1, 1, mask, q, rate, 0.0, 0.0,
                                                                                     thrust), client.address)
            time.sleep(0.0005)
    finally:
        client.close()
        stop_processes([proc], timeout_s=10.0)
        shutil.rmtree(workdir, ignore_errors=True)
    failsafe = next((t for t, text in texts if t > STREAM_STOP_S and text.startswith("Failsafe activated")), None)
    return {**_summary(roll_t, roll, modes, STREAM_STOP_S, STREAM_RESUME_S), "heartbeat_period_s": 1.0,
            "failsafe_text_after_s": None if failsafe is None else failsafe - STREAM_STOP_S,
            # what the firmware said around the loss (its failsafe names the action it took), and the
            # HEARTBEAT modes seen then: for a run whose loss did not go as the others did
            "texts_in_loss": [(round(t, 3), text) for t, text in texts if STREAM_STOP_S - 1.0 <= t <= STREAM_RESUME_S + 1.0],
            "modes_in_loss": [(round(t, 3), f"{m:#x}") for t, m in modes if STREAM_STOP_S - 1.0 <= t <= STREAM_RESUME_S + 1.0],
            # what decides which mode the loss takes (see _health): its changes over the whole flight
            "health": [(round(t, 3), h) for t, h in health]}


# SYS_STATUS bits PX4 fills from its health report (``streams/SYS_STATUS.hpp``, ``fillOutComponent``):
# the remote control (present once a valid manual_control_setpoint arrived within COM_RC_LOSS_T,
# ``RcAndDataLinkChecks::checkAndReport``) and the local position estimate. With no manual control,
# ``Failsafe::checkModeFallback`` replaces the offboard loss's Position by NAV_RCL_ACT (Return); with
# manual control present it keeps Position, and falls to Altitude where the position cannot be flown.
_HEALTH_BITS = {"rc": mavlink.MAV_SYS_STATUS_SENSOR_RC_RECEIVER, "position": mavlink.MAV_SYS_STATUS_SENSOR_XY_POSITION_CONTROL}


def _health(msg) -> str:
    """The bits of _HEALTH_BITS as 'name:present,enabled,healthy', 0 or 1 each."""
    def bits(mask):
        return ",".join(str(int(bool(field & mask))) for field in (msg.onboard_control_sensors_present,
                        msg.onboard_control_sensors_enabled, msg.onboard_control_sensors_health))
    return " ".join(f"{name}:{bits(mask)}" for name, mask in _HEALTH_BITS.items())


def profile_quirks() -> dict:
    flight = FreeFlight("px4", PX4_SIH_QUAD, {})
    flight.send(mavlink.MAVLink_heartbeat_message(mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0, 3))
    target = lambda q, rate, mask, thrust: lambda: mavlink.MAVLink_set_attitude_target_message(  # noqa: E731
        0, 1, 1, mask, q, rate, 0.0, 0.0, thrust)
    flight.run(1.5, target(LEVEL, 0.0, 7, 0.0))
    flight.send(mavlink.MAVLink_command_long_message(1, 1, mavlink.MAV_CMD_DO_SET_MODE, 0, 1, 6, 0, 0, 0, 0, 0))
    flight.send(mavlink.MAVLink_command_long_message(1, 1, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0))
    flight.run(2.0, target(LEVEL, 0.0, 7, 0.6))
    flight.run(1.0, target(LEVEL, 0.0, 7, HOVER))
    start = flight.t
    roll_t, roll, modes = [], [], []
    record = Recording()
    while flight.t - start < END_S - 1e-9:
        t = flight.t - start
        sp = _setpoint(t)
        flight.run(0.02, target(sp[0], sp[1], sp[2], HOVER) if sp is not None else None, record)
        mode = flight.autopilot.custom_mode
        if not modes or modes[-1][1] != mode:
            modes.append((t, mode))
    for t, e in zip(record.t, record.euler):
        roll_t.append(t - start)
        roll.append(e[0])
    return _summary(roll_t, roll, modes, STREAM_STOP_S, STREAM_RESUME_S)


if __name__ == "__main__":
    import json

    print("firmware", json.dumps(firmware_quirks(), indent=1))
    print("profile", json.dumps(profile_quirks(), indent=1))
