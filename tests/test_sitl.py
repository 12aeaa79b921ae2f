"""Layer 4: plant and ground controller as separate processes over UDP and Zenoh."""

from __future__ import annotations

import json
import select
import signal
import subprocess
import sys
import time
from collections import Counter
from pathlib import Path

import numpy as np
import pytest
import zenoh

from gcs.demo import DemoConfig, run_demo
from gcs.flight import ConnectionTimeout, FlyConfig
from gcs.ground_station import fly
from gcs.report import read_recording, summarize_recording
from protocol import zenoh_link
from protocol.mavlink_link import GUIDED_NOGPS, PX4_AUTO, PX4_AUTO_LOITER, attitude_target, mavlink, px4_custom_mode
from protocol.system import load_system

from .sitl_helpers import connect, pump, pump_until, real_time_priority, running_plant, tlog_stamps

SYSTEM = load_system("lee2014")
LEVEL = np.eye(3)
HOVER_THROTTLE = SYSTEM.total_mass * SYSTEM.gravity / 3 / SYSTEM.max_thrust[0]


@pytest.fixture(scope="module")
def lockstep_demo(cold_lockstep_demo):
    """`gcs demo --lockstep`, 20 s, from a cold cache (tests/conftest.py)."""
    run, out = cold_lockstep_demo.run, cold_lockstep_demo.out
    assert run.returncode == 0, run.stdout + run.stderr
    return out, json.loads((out / "summary.json").read_text())


# The cold lockstep demo as measured (2026-12-18, tests/conftest.py's flight): RMS over [10, 20] s and
# maxima. Three times these are the regression thresholds, beside the README targets.
DEMO_MEASURED = dict(payload_position_rms_m=1.308e-4, payload_attitude_error_max=5.41e-8,
                     link_direction_error_max=7.91e-9, vehicle_attitude_error_max=9.78e-7)


def test_lockstep_demo_meets_the_tracking_thresholds(lockstep_demo):
    out, summary = lockstep_demo
    assert summary["outcome"] == "landed", summary
    assert summary["payload_position_rms_m"] <= 2e-3, summary
    assert summary["payload_attitude_error_max"] <= 1e-5, summary
    assert summary["link_direction_error_max"] <= 1e-4, summary
    assert summary["vehicle_attitude_error_max"] <= 1e-3, summary
    for name, measured in DEMO_MEASURED.items():
        assert summary[name] <= 3 * measured, (name, summary[name], measured)
    assert summary["min_tension_n"] > 0
    assert summary["setpoints_rejected"] == 0
    assert summary["setpoints_accepted"] == summary["setpoints_sent"] > 3 * 200 * 20
    assert summary["lockstep_timeouts"] == 0, summary["lockstep_timeout_at_s"]
    for name in ("summary.json", "states.npz", "telemetry.tlog", "run.mcap"):
        assert (out / name).stat().st_size > 0, name
    for name in ("fig3_errors.png", "fig2_views.png"):  # PNGs, each a full figure (~200 KB), not an empty canvas
        figure = (out / name).read_bytes()
        assert figure[:8] == b"\x89PNG\r\n\x1a\n" and len(figure) > 50_000, (name, len(figure))
    states = np.load(out / "states.npz")
    for key in ("t", "x0", "x0_des", "R0", "R0_des", "q", "q_des", "R", "R_des", "thrust", "tension"):
        assert key in states and len(states[key]) == len(states["t"]), key


def test_the_lockstep_flight_over_the_wire_gives_the_in_process_errors_to_three_digits(lockstep_demo):
    """README's claim: the same law and plant with nothing between them (bench.closed_loop.simulate,
    the demo's closed-loop feed-forward, the paper's start) fly the same errors; the MAVLink float32
    fields and the Zenoh samples cost nothing at this precision. Measured 2026-12-23: 1.3081e-4 m in
    process, 1.308e-4 m over the wire (DEMO_MEASURED)."""
    from bench.closed_loop import paper_initial_state, simulate
    from gcs.metrics import tracking_errors
    from gcs.trajectory import figure_eight

    _, summary = lockstep_demo
    in_process = tracking_errors(simulate(SYSTEM, figure_eight(), paper_initial_state(SYSTEM), 20.0,
                                          feedforward="closed_loop").log, 10.0, 20.0).as_dict()
    for name in ("payload_position_rms_m", "payload_attitude_error_max", "link_direction_error_max",
                 "vehicle_attitude_error_max", "min_tension_n"):
        assert summary[name] == pytest.approx(in_process[name], rel=5e-3), (name, summary[name], in_process[name])


def test_tlog_parses_with_pymavlink_and_holds_both_directions(lockstep_demo):
    from pymavlink import mavutil

    out, _ = lockstep_demo
    log = mavutil.mavlink_connection(str(out / "telemetry.tlog"))
    seen = {}
    stamps = []
    # link -> Counter of the steps between its packets' sequence numbers (mod 256); a link is a vehicle,
    # or the ground controller towards one vehicle (its one socket serves all three)
    sequence_steps = {}
    last_seq = {}
    while (msg := log.recv_match()) is not None:
        seen.setdefault((msg.get_srcSystem(), msg.get_type()), 0)
        seen[(msg.get_srcSystem(), msg.get_type())] += 1
        stamps.append(msg._timestamp)
        link = (msg.get_srcSystem(), msg.get_srcComponent())
        if msg.get_srcSystem() == 255:
            if msg.get_type() != "SET_ATTITUDE_TARGET":
                continue  # a heartbeat names no vehicle: the setpoints' steps are checked, one per other packet allowed
            link = (255, msg.target_system)
        if link in last_seq:
            step = (msg.get_seq() - last_seq[link]) % 256
            sequence_steps.setdefault(link, Counter())[step] += 1
        last_seq[link] = msg.get_seq()
    # Every link numbers its packets 0, 1, ... 255, 0, ... (a step other than 1 is a packet lost, as a
    # receiver counts it; none is lost on loopback in lockstep but perhaps one sent before the other
    # side was up). Each vehicle gets the ground controller's packets to it in a sequence of their own:
    # one sequence for all three would step by 3 at each.
    assert set(sequence_steps) == {(1, 1), (2, 1), (3, 1), (255, 1), (255, 2), (255, 3)}
    for link, steps in sequence_steps.items():
        others = sum(steps.values()) - steps[1]
        allowed = 2 if link[0] != 255 else sum(k for (sender, kind), k in seen.items()
                                                 if sender == 255 and kind != "SET_ATTITUDE_TARGET")
        assert steps[1] > 1000 and others <= allowed, (link, steps.most_common(4))
    for vid in (1, 2, 3):
        assert seen.get((vid, "ATTITUDE_QUATERNION"), 0) > 1000
        assert seen.get((vid, "HEARTBEAT"), 0) >= 10
        assert seen.get((vid, "COMMAND_ACK"), 0) >= 4
    assert seen[(255, "SET_ATTITUDE_TARGET")] > 3 * 200 * 20
    assert seen[(255, "COMMAND_LONG")] >= 12 and seen[(255, "HEARTBEAT")] >= 10
    assert abs(stamps[-1] - time.time()) < 3600  # real wall-clock timestamps
    dump = subprocess.run([sys.executable, "-m", "pymavlink.tools.mavlogdump", "--types", "SET_ATTITUDE_TARGET",
                           str(out / "telemetry.tlog")], capture_output=True, text=True, timeout=120)
    assert dump.returncode == 0 and dump.stdout.count("SET_ATTITUDE_TARGET") > 1000


def test_lockstep_runs_are_deterministic_whatever_the_vehicles_clocks(tmp_path):
    """Two runs whose vehicles booted at different times and run at different rates: the ground
    controller maps each clock onto the plant's, so both fly alike (which also makes two lockstep
    runs reproducible: the clocks are the only thing that differs)."""
    runs = []
    for k, seed in enumerate((0, 5)):
        out = tmp_path / f"run{k}"
        run_demo(DemoConfig(system=SYSTEM, duration_s=3.0, lockstep=True, out=out, plots=False, progress=False,
                            record_mcap=False,  # run.mcap is tested once, in tests/test_recording.py
                            plant_args=("--clock-seed", str(seed))))
        runs.append(np.load(out / "states.npz"))
        stamps, _ = tlog_stamps(out / "telemetry.tlog")
        if k == 0:
            first_stamps = stamps
    a, other = runs
    assert len(a["t"]) == len(other["t"])
    np.testing.assert_array_equal(a["t"], other["t"])
    for key in ("x0", "q", "R", "thrust"):
        # Reproducible to round-off; not always bit for bit (numpy's summation order can vary).
        np.testing.assert_allclose(a[key], other[key], rtol=1e-12, atol=1e-12, err_msg=key)
    # The clocks were real: each vehicle's first attitude stamp is its own, and none is the plant's time,
    # and the two runs' clocks differed.
    first = [stamps[v][0] for v in (1, 2, 3)]
    assert len(set(first)) == 3 and min(first) > 20_000, first
    assert first != [first_stamps[v][0] for v in (1, 2, 3)]


def guided_nogps(links, vid):
    links.require(vid, mavlink.MAV_CMD_DO_SET_MODE, mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, GUIDED_NOGPS,
                  what="enter GUIDED_NOGPS")


def test_setpoints_ignored_unless_armed_and_in_guided_nogps(tmp_path):
    with running_plant(tmp_path) as plant:
        links = connect(plant)
        v1 = links.vehicles[1].address
        send = lambda: links.endpoint.send(attitude_target(0, 1, np.array([1.0, 0, 0, 0]), np.zeros(3), 0.5), v1)
        send()
        pump(links, 0.1)
        links.arm(1)
        send()
        pump(links, 0.1)
        guided_nogps(links, 1)
        send()
        pump(links, 0.2)
        stats = plant.stop()
    v = stats["vehicles"][0]
    assert v["setpoints_rejected"] == {"not_armed": 1, "not_in_guided_nogps": 1}
    assert v["setpoints_accepted"] == 1
    assert stats["flight_started_s"] is None  # vehicles 2 and 3 never joined: still on the stand


def test_a_requested_message_goes_out_once_at_the_next_tick(tmp_path):
    """MAV_CMD_REQUEST_MESSAGE through the plant (ArduPilot's GCS_MAVLINK::handle_command_request_message,
    which the ideal vehicle answers as): EKF_STATUS_REPORT, which it sends only when asked, comes once and
    no more; a HEARTBEAT asked for just after one of its own comes at once, on the vehicle's clock well
    before the next second's (timed by the vehicle's own ATTITUDE_QUATERNION stamps, not the wall clock)."""
    with running_plant(tmp_path) as plant:
        links = connect(plant)
        v = links.vehicles[1]
        request = mavlink.MAV_CMD_REQUEST_MESSAGE
        assert links.command(1, request, mavlink.MAVLINK_MSG_ID_EKF_STATUS_REPORT) == mavlink.MAV_RESULT_ACCEPTED
        pump_until(links, lambda: v.ekf_flags is not None)
        v.ekf_flags = None
        seen = v.heartbeats
        pump_until(links, lambda: v.heartbeats >= seen + 2)  # two of its own HEARTBEATs: a second and more
        assert v.ekf_flags is None  # once, not a stream
        asked_at_ms, seen = v.attitude_boot_ms, v.heartbeats  # just after a HEARTBEAT of its own
        # (counted from before the request: its answer may come in with the ACK)
        assert links.command(1, request, mavlink.MAVLINK_MSG_ID_HEARTBEAT) == mavlink.MAV_RESULT_ACCEPTED
        pump_until(links, lambda: v.heartbeats > seen)
        # at the next 5 ms tick (a stall of this machine may queue some ticks behind it), not a second later
        assert v.attitude_boot_ms - asked_at_ms < 500, (asked_at_ms, v.attitude_boot_ms)
        assert links.command(1, request, 9999) == mavlink.MAV_RESULT_FAILED


def test_malformed_setpoints_and_datagrams_are_counted_and_dropped(tmp_path):
    with running_plant(tmp_path) as plant:
        links = connect(plant)
        guided_nogps(links, 1)
        links.arm(1)
        addr = links.vehicles[1].address
        msg = mavlink.MAVLink_set_attitude_target_message
        bad = [
            msg(0, 1, 1, 0, [0.9, 0.0, 0.0, 0.0], 0, 0, 0, 0.5),            # quaternion not unit
            msg(0, 1, 1, 0, [1.0, 0.0, 0.0, 0.0], 0, 0, 0, float("nan")),   # NaN thrust
            msg(0, 1, 1, 0, [float("nan"), 0.0, 0.0, 0.0], 0, 0, 0, 0.5),   # NaN attitude
            msg(0, 1, 1, 1 | 2, [1.0, 0.0, 0.0, 0.0], 0, 0, 0, 0.5),        # only two rate bits ignored
            msg(0, 1, 1, 64, [1.0, 0.0, 0.0, 0.0], 0, 0, 0, 0.5),           # throttle ignored
            msg(0, 1, 1, 0, [1.0, 0.0, 0.0, 0.0], 0, 0, 0, 1.5),            # thrust out of range
            msg(0, 2, 1, 0, [1.0, 0.0, 0.0, 0.0], 0, 0, 0, 0.5),            # addressed to vehicle 2
        ]
        for m in bad:
            links.endpoint.send(m, addr)
        for garbage in (b"\xfd\x09\x00\x00\x00garbage", b"", b"\x00" * 300, b"\xfe\x01"):
            links.endpoint.sock.sendto(garbage, addr)
        pump(links, 0.3)
        # the vehicle is still alive and answering
        assert links.command(1, mavlink.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES, 1) == mavlink.MAV_RESULT_ACCEPTED
        stats = plant.stop()
    v = stats["vehicles"][0]
    assert v["setpoints_accepted"] == 0
    assert v["setpoints_rejected"] == {"quaternion_not_unit": 1, "not_finite": 2, "partial_rate_mask": 1,
                                       "throttle_ignored": 1, "thrust_out_of_range": 1}
    assert v["bad_datagrams"] >= 3
    assert stats["vehicles"][1]["setpoints_accepted"] == 0  # the one addressed to 2 went to 1's socket: ignored


def _stream(links, ids, seconds, throttle=HOVER_THROTTLE, until=None):
    """Setpoints to ``ids`` every 20 ms for ``seconds``, or (``until``) until that condition holds,
    at most ``seconds``: an event waited for, not a time a stall of this machine can outlast."""
    end = time.monotonic() + seconds
    while time.monotonic() < end and not (until is not None and until()):
        links.send_attitude_targets(ids, 0, np.tile(LEVEL, (len(ids), 1, 1)), np.zeros((len(ids), 3)),
                                    np.full(len(ids), throttle))
        pump(links, 0.02)


def test_setpoint_timeout_levels_the_vehicle_and_it_recovers(tmp_path):
    with running_plant(tmp_path, "--ground", "100") as plant:
        links = connect(plant)
        for vid in (1, 2, 3):
            guided_nogps(links, vid)
            links.arm(vid)
        _stream(links, [1, 2, 3], 0.5)
        silent_from = time.monotonic()
        # vehicle 2 hears nothing until it says so (its timeout is 1 s), at most 10 s
        _stream(links, [1, 3], 10.0, until=lambda: any("setpoint timeout" in t for t in links.vehicles[2].statustext))
        silent_s = time.monotonic() - silent_from
        timed_out = list(links.vehicles[2].statustext)
        _stream(links, [1, 2, 3], 10.0, until=lambda: any("setpoints resumed" in t for t in links.vehicles[2].statustext))
        stats = plant.stop()
    assert any("setpoint timeout" in t for t in timed_out), timed_out
    # not before its 1 s, counted on the plant's clock from the last setpoint it got: up to a 20 ms
    # streaming period before our count began (0.987 s measured under load)
    assert silent_s >= 0.95, silent_s
    assert any("setpoints resumed" in t for t in links.vehicles[2].statustext)
    assert [v["setpoint_timeouts"] for v in stats["vehicles"]] == [0, 1, 0]
    assert stats["flight_started_s"] is not None


def test_ground_contact_ends_the_flight_as_a_crash(tmp_path):
    with running_plant(tmp_path) as plant:
        links = connect(plant)
        for vid in (1, 2, 3):
            guided_nogps(links, vid)
            links.arm(vid)
        def crashed():
            return any("CRASH" in t for v in links.vehicles.values() for t in v.statustext)

        _stream(links, [1, 2, 3], 10.0, throttle=0.0, until=crashed)  # motors idle: it falls 0.2 m onto the ground
        texts = [t for v in links.vehicles.values() for t in v.statustext]
        stats = plant.stop()
    assert stats["outcome"] == "crash"
    assert any("CRASH" in t for t in texts), texts
    assert stats["flight_ended_s"] - stats["flight_started_s"] < 0.5


def test_payload_and_link_states_over_zenoh(tmp_path):
    with running_plant(tmp_path) as plant:
        with zenoh.open(zenoh_link.session_config(connect=[plant.zenoh_endpoint])) as session:
            sub = zenoh_link.PlantStateSubscriber(session, zenoh_link.DEFAULT_PREFIX, 3)
            deadline = time.monotonic() + 10
            while (sub.payload is None or sub.links is None or not sub.presence.ready) and time.monotonic() < deadline:
                time.sleep(0.02)
                sub.poll()
            first = sub.payload.header
            while sub.payload.header.sim_time < first.sim_time + 0.5 and time.monotonic() < deadline:
                time.sleep(0.01)  # polled more often than the ring fills
                sub.poll()
            payload, links = sub.latest()
            # a bad sample on the same key is counted and dropped
            session.put(zenoh_link.keys().payload, b"not a sample")
            deadline = time.monotonic() + 10
            while sub.bad_samples < 1 and time.monotonic() < deadline:  # polled more often than the ring fills
                time.sleep(0.01)
                sub.poll()
            assert sub.bad_samples >= 1
            assert sub.presence.ready and not sub.presence.starting
            sub.close()
    np.testing.assert_allclose(payload.x0, [1.0, 4.8, 0.0])
    assert payload.header.phase == zenoh_link.PHASE_HELD
    # One sample a 5 ms tick of the plant's own clock (not of ours: this machine stalls).
    ticks = (payload.header.sim_time - first.sim_time) / 0.005
    assert ticks >= 99 and payload.header.seq - first.seq == round(ticks)
    np.testing.assert_allclose(links.q, np.tile([0, 0, 1.0], (3, 1)))


def test_fly_names_what_is_missing(tmp_path):
    config = FlyConfig(system=SYSTEM, bind=("127.0.0.1", 0), zenoh_connect=(f"unixsock-stream/{tmp_path / 'none.sock'}",),
                       connect_timeout_s=1.0, progress=False)
    with pytest.raises(ConnectionTimeout) as info:
        fly(config)
    text = str(info.value)
    assert "no HEARTBEAT from vehicle id(s) [1, 2, 3]" in text
    assert "payload_sitl/payload" in text and "payload_sitl/links" in text


def test_mavproxy_detects_every_vehicle(tmp_path):
    mavproxy = Path(sys.executable).with_name("mavproxy.py")
    if not mavproxy.exists():
        pytest.skip("MAVProxy is not installed in this environment (pip install MAVProxy)")
    with running_plant(tmp_path, bind_ground_station=False) as plant:  # MAVProxy binds it (udpin)
        out = _run_mavproxy(mavproxy, plant, tmp_path)
    for vid in (1, 2, 3):
        assert f"Detected vehicle {vid}:1" in out, out


def _run_mavproxy(mavproxy, plant, cwd) -> str:
    """Run MAVProxy as a ground station on the plant's GCS port until it has seen every vehicle."""
    proc = subprocess.Popen([sys.executable, str(mavproxy), f"--master=udpin:127.0.0.1:{plant.gcs_port}", "--daemon",
                             "--non-interactive"], stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, cwd=cwd)
    deadline = time.monotonic() + 20
    seen = ""
    while time.monotonic() < deadline and not all(f"Detected vehicle {v}:1" in seen for v in (1, 2, 3)):
        ready, _, _ = select.select([proc.stdout], [], [], 0.5)
        if ready:
            line = proc.stdout.readline()
            if not line:
                break
            seen += line
    proc.terminate()
    try:
        proc.wait(timeout=5)
    except subprocess.TimeoutExpired:
        proc.kill()
    return seen



def test_a_mixed_fleet_runs_each_vehicle_as_its_autopilot(tmp_path):
    """`--autopilot ideal,ardupilot,px4`: one plant, three personalities, each answering as its own."""
    with running_plant(tmp_path, "--autopilot", "ideal,ardupilot,px4") as plant:
        links = connect(plant)
        pump(links, 1.2)
        beats = {vid: links.vehicles[vid] for vid in (1, 2, 3)}
        # ArduCopter streams nothing unasked; PX4 its normal link's ATTITUDE_QUATERNION at 10 Hz; ideal at 200 Hz.
        assert beats[1].attitude is not None and beats[3].attitude is not None and beats[2].attitude is None
        assert links.command(2, mavlink.MAV_CMD_DO_SET_MODE, 1, 20) == mavlink.MAV_RESULT_ACCEPTED
        # PX4: the receiver's ACCEPTED at once, then the commander's answer: main mode 20 does not exist.
        # The two may arrive in one read or two, so wait for the second rather than take whichever came.
        assert links.command(3, mavlink.MAV_CMD_DO_SET_MODE, 1, 20) in (
            mavlink.MAV_RESULT_ACCEPTED, mavlink.MAV_RESULT_TEMPORARILY_REJECTED)
        acks = links.vehicles[3].acks
        commander = pump_until(links, lambda: acks[mavlink.MAV_CMD_DO_SET_MODE][0] != mavlink.MAV_RESULT_ACCEPTED
                               and acks[mavlink.MAV_CMD_DO_SET_MODE][0])
        assert commander == mavlink.MAV_RESULT_TEMPORARILY_REJECTED
        stats = plant.stop()
    assert [v["profile"] for v in stats["vehicles"]] == ["ideal", "ardupilot", "px4"]
    assert [v["mode"] for v in stats["vehicles"]][1] == 20
    assert stats["vehicles"][2]["nav_state"] == [4, 3]  # PX4 refused main mode 20: still AUTO_LOITER


def _wait_for_flight_time(plant, proc: subprocess.Popen, flight_time_s: float) -> None:
    """Until the plant's payload samples say it has flown ``flight_time_s``, with ``proc`` (gcs fly) still running."""
    with zenoh.open(zenoh_link.session_config(connect=[plant.zenoh_endpoint])) as session:
        sub = zenoh_link.PlantStateSubscriber(session, zenoh_link.DEFAULT_PREFIX, 3)
        deadline = time.monotonic() + 90
        while time.monotonic() < deadline and proc.poll() is None:
            time.sleep(0.01)
            sub.poll()
            if sub.payload is not None and sub.payload.header.phase == zenoh_link.PHASE_FLYING \
                    and sub.payload.header.flight_time > flight_time_s:
                break
        sub.close()
    assert proc.poll() is None, "\n".join(proc.communicate())[-3000:]  # its outcome is on stdout


def _ctrl_c_at(plant, fly_cmd: list[str], flight_time_s: float, **popen):
    """``gcs fly`` started with ``fly_cmd``, SIGINT once the plant has flown ``flight_time_s``; the process,
    its stdout and stderr once it has exited (killed after 60 s)."""
    proc = subprocess.Popen(fly_cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, **popen)
    try:
        _wait_for_flight_time(plant, proc, flight_time_s)
        proc.send_signal(signal.SIGINT)
        out, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    return proc, out, err


def test_ctrl_c_in_flight_lands_the_payload_on_its_stand_and_a_second_one_is_not_needed(tmp_path):
    """Ctrl-C in flight ends the trajectory there and flies the payload back to its stand (disarming
    in the air would drop it); the plant reports it landed, not crashed."""
    with running_plant(tmp_path, bind_ground_station=False) as plant:  # gcs fly binds it (--bind)
        fly_cmd = [sys.executable, "-m", "gcs.cli", "fly", "--bind", f"127.0.0.1:{plant.gcs_port}",
                   "--zenoh-connect", plant.zenoh_endpoint, "--trajectory", "figure8", "--duration", "60", "-q",
                   "--summary", str(tmp_path / "fly.json"), "--mcap", str(tmp_path / "fly.mcap")]
        # Started as a shell starts a background job (`gcs fly ... &`, nohup, a CI runner): SIGINT
        # ignored. Ctrl-C must land the vehicles all the same (gcs.cli.take_sigint).
        proc, out, err = _ctrl_c_at(plant, real_time_priority(fly_cmd), 3.0,
                                    preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_IGN))
        stats = plant.stop()
    assert "interrupted: flying the payload back to its stand" in err, err[-3000:]
    assert "trajectory ended at" in err and "disarming now" not in err, err[-3000:]
    assert proc.returncode == 0 and "flight landed" in out, (out, err[-3000:])
    assert stats["outcome"] == "landed", stats["outcome"]
    assert stats["sim_time_s"] < 40, stats["sim_time_s"]  # well before the 60 s trajectory's end
    # gcs fly's own summary: each vehicle's TIMESYNC round trips over the flight (loopback: well under 50 ms)
    summary = json.loads((tmp_path / "fly.json").read_text())
    assert summary["outcome"] == "landed" and "payload_position_rms_m" not in summary  # not flown to its end
    for vid in ("1", "2", "3"):
        clock = summary["vehicle_clocks"][vid]
        assert clock["timesync_replies"] >= 10 and 0 < clock["round_trip_ms"]["p50"] < 50, clock
        assert f"vehicle {vid}: TIMESYNC round trip p50" in out, out
    # --mcap with no --tlog: the recording from a tlog of its own (gone with its temporary folder)
    recording = read_recording(tmp_path / "fly.mcap")
    assert recording.flight["outcome"] == "landed" and len(recording.log.t) > 3 * 200
    assert summarize_recording(recording)["setpoints_sent"] == summary["setpoints_sent"]
    assert sorted(p.name for p in tmp_path.iterdir() if p.suffix == ".tlog") == []


def test_ctrl_c_with_the_vehicles_in_px4s_hold_ends_the_flight_held_and_disarms_nobody(tmp_path):
    """Three emulated PX4s in lockstep, vehicle 2 silent from 4 s for good: lost at 5 s (--lost-after 1),
    the two left handed to PX4's Hold (gcs.lost_vehicles). Ctrl-C then neither lands (the payload law
    cannot fly two PX4s) nor disarms in the air: the flight ends "held", the three left armed in Hold."""
    with running_plant(tmp_path, "--system", "lee2014_px4", "--lockstep", "--impair", "v2.blackout=4+100",
                       "--initial-position", "0", "4.2", "-0.5", bind_ground_station=False) as plant:
        fly_cmd = [sys.executable, "-m", "gcs.cli", "fly", "--system", "lee2014_px4", "--lockstep", "--bind",
                   f"127.0.0.1:{plant.gcs_port}", "--zenoh-connect", plant.zenoh_endpoint, "--duration", "60",
                   "--lost-after", "1", "-q", "--summary", str(tmp_path / "fly.json")]
        proc, out, err = _ctrl_c_at(plant, fly_cmd, 7.0)  # 2 s after the loss and the Hold commands
        stats = plant.stop()
    assert "interrupted: the vehicles stay in their autopilots' hold" in err, err[-3000:]
    assert "disarming now" not in err and "returning to the stand" not in err, err[-3000:]
    summary = json.loads((tmp_path / "fly.json").read_text())
    assert summary["outcome"] == "held", summary["input_events"]
    [lost] = summary["lost_vehicles"]
    assert lost["vehicles"] == [2] and lost["in_hold_at_end"] == {"1": True, "3": True}, lost
    hold = px4_custom_mode(PX4_AUTO, PX4_AUTO_LOITER)
    assert stats["outcome"] == "running" and [(v["mode"], v["armed"]) for v in stats["vehicles"]] == [(hold, True)] * 3
