"""The run's MCAP recording (gcs/recording.py) and the report rebuilt from it alone (gcs/report.py)."""

from __future__ import annotations

import json
import subprocess
import sys
from collections import Counter

import numpy as np
import pytest
from mcap.reader import make_reader
from pymavlink import mavutil

from gcs.metrics import FlightLog
from gcs.recording import mavlink_schema, write_recording
from gcs.report import RecordingError, read_recording
from protocol.mavlink_link import GCS_SYSTEM_ID, mavlink
from protocol.system import system_description


@pytest.fixture(scope="module")
def demo_run(cold_lockstep_demo):
    """The suite's one `gcs demo --lockstep` (tests/conftest.py): its run folder."""
    assert cold_lockstep_demo.run.returncode == 0, cold_lockstep_demo.run.stderr
    return cold_lockstep_demo.out


def _tlog_counts(path) -> Counter:
    """Messages per (direction, system, type) as pymavlink reads the tlog."""
    log = mavutil.mavlink_connection(str(path))
    counts = Counter()
    while (m := log.recv_match()) is not None:
        if m.get_type() != "BAD_DATA":
            way = "to" if m.get_srcSystem() == GCS_SYSTEM_ID else "from"
            system = getattr(m, "target_system", 0) if way == "to" else m.get_srcSystem()
            counts[f"/mavlink/{way}/{system}/{m.get_type()}"] += 1
    return counts


def test_the_mcap_holds_every_tlog_message_and_every_state_with_schemas(demo_run):
    """Read back with the mcap reader: per channel, the tlog's message count; every message parses as
    JSON and has the fields its JSON schema names; the three state channels once per cycle in flight."""
    log = FlightLog.load_npz(demo_run / "states.npz")
    counts, fields_missing, schemas = Counter(), [], {}
    with open(demo_run / "run.mcap", "rb") as stream:
        reader = make_reader(stream)
        for schema, channel, message in reader.iter_messages():
            counts[channel.topic] += 1
            assert schema.encoding == "jsonschema" and channel.message_encoding == "json"
            doc = schemas.setdefault(schema.id, json.loads(schema.data))
            record = json.loads(message.data)
            if set(doc["properties"]) != set(record):
                fields_missing.append((channel.topic, set(doc["properties"]) ^ set(record)))
        attachments = [a.name for a in reader.iter_attachments()]
        metadata = {m.name: m.metadata for m in reader.iter_metadata()}
    expected = _tlog_counts(demo_run / "telemetry.tlog")
    mavlink_counts = {t: c for t, c in counts.items() if t.startswith("/mavlink/")}
    assert mavlink_counts == dict(expected)
    for vid in (1, 2, 3):  # both ways for every vehicle
        assert counts[f"/mavlink/from/{vid}/ATTITUDE_QUATERNION"] > 1000
        assert counts[f"/mavlink/to/{vid}/SET_ATTITUDE_TARGET"] > 1000
    assert counts["/payload"] == counts["/links"] == counts["/vehicles"] == len(log.t)
    assert not fields_missing, fields_missing[:5]
    assert attachments == ["system.toml"]
    assert json.loads(metadata["flight"]["outcome"]) == "landed"
    assert json.loads(metadata["flight"]["autopilots"]) == ["ideal", "ideal", "ideal"]


def test_the_report_from_the_recording_alone_matches_the_summary_written_in_flight(demo_run, tmp_path):
    """`gcs report RUN_DIR`, with states.npz and the tlog moved away: the same tracking errors (bit
    for bit: JSON floats round-trip), the same setpoint count, and both figures drawn."""
    flown = json.loads((demo_run / "summary.json").read_text())
    alone = tmp_path / "run"
    alone.mkdir()
    (alone / "run.mcap").write_bytes((demo_run / "run.mcap").read_bytes())
    run = subprocess.run([sys.executable, "-m", "gcs.cli", "report", str(alone)], capture_output=True, text=True,
                         timeout=300)
    assert run.returncode == 0, run.stderr
    report = json.loads((alone / "report" / "summary.json").read_text())
    for key in ("outcome", "duration_s", "payload_position_rms_m", "payload_position_max_m",
                "payload_attitude_error_max", "link_direction_error_max", "vehicle_attitude_error_max",
                "min_tension_n", "window_s", "setpoints_sent"):
        assert report[key] == flown[key], key
    assert report["setpoints_sent"] > 3 * 200 * 20
    # The rebuilt log is the flight's: every column equal.
    rebuilt, saved = read_recording(alone / "run.mcap").log, FlightLog.load_npz(demo_run / "states.npz")
    for name in ("t", "x0", "x0_des", "R0", "R0_des", "q", "q_des", "R", "R_des", "thrust", "tension"):
        np.testing.assert_array_equal(getattr(rebuilt, name), getattr(saved, name), err_msg=name)
    for figure in ("fig3_errors.png", "fig2_views.png"):
        assert (alone / "report" / figure).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n", figure
    assert "payload position RMS" in run.stdout


def test_a_schema_is_built_from_pymavlinks_own_field_list():
    schema = mavlink_schema(mavlink.MAVLink_set_attitude_target_message)
    assert schema["properties"]["q"] == {"type": "array", "items": {"type": "number"}, "maxItems": 4}
    assert schema["properties"]["type_mask"] == {"type": "integer"}
    assert schema["properties"]["body_roll_rate"] == {"type": "number", "description": "rad/s"}
    assert mavlink_schema(mavlink.MAVLink_statustext_message)["properties"]["text"] == {"type": "string"}


def test_nan_fields_are_written_as_null_and_a_file_without_our_parts_is_refused(tmp_path):
    """MAVLink's NaN ("not given") is not JSON: it is written as null. A recording without the
    system description (not written by gcs) is refused by name, as is a file that is not MCAP."""
    tlog = tmp_path / "t.tlog"
    link = mavlink.MAVLink(None, srcSystem=GCS_SYSTEM_ID)
    packet = link.set_attitude_target_encode(0, 2, 1, 0, [1, 0, 0, 0], float("nan"), 0, 0, 0.5).pack(link)
    tlog.write_bytes((1_700_000_000_000_000).to_bytes(8, "big") + packet)
    path = tmp_path / "r.mcap"
    counts = write_recording(path, tlog, None, system_description("lee2014"), {"outcome": "landed"})
    assert counts == {"/mavlink/to/2/SET_ATTITUDE_TARGET": 1}
    with open(path, "rb") as stream:
        (_, _, message), = make_reader(stream).iter_messages()
    assert json.loads(message.data)["body_roll_rate"] is None
    assert read_recording(path).log is None
    bare = tmp_path / "bare.mcap"
    from mcap.writer import Writer

    with open(bare, "wb") as stream:
        writer = Writer(stream)
        writer.start()
        writer.finish()
    with pytest.raises(RecordingError, match="no 'system.toml' attachment"):
        read_recording(bare)
    write_recording(tmp_path / "bad-system.mcap", tlog, None, "payload = [not toml", {"outcome": "landed"})
    with pytest.raises(RecordingError, match="system.toml is not a valid system description"):
        read_recording(tmp_path / "bad-system.mcap")
    (tmp_path / "junk.mcap").write_bytes(b"not an mcap file at all")
    with pytest.raises(RecordingError, match="not a readable MCAP"):
        read_recording(tmp_path / "junk.mcap")
