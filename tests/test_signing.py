"""MAVLink 2 signing (protocol.mavlink_signing): keys, timestamps, and the check in the C library's order."""

from __future__ import annotations

import logging
import os
import time

import pytest

from protocol import mavlink_signing as ms
from protocol.mavlink_link import TlogWriter, UdpEndpoint, mavlink, new_encoder, new_parser

KEY = bytes(range(1, 33))
OTHER_KEY = bytes(range(2, 34))


def _signed(key=KEY, link_id=0, timestamp=None, system_id=255, component_id=190, message=None) -> bytes:
    enc = new_encoder(system_id, component_id)
    enc.signing.secret_key, enc.signing.link_id, enc.signing.sign_outgoing = key, link_id, True
    enc.signing.timestamp = ms.wall_timestamp() if timestamp is None else timestamp
    return (message or mavlink.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3)).pack(enc)


def _check(signing, frame: bytes) -> str:
    msg = new_parser().parse_buffer(frame)[0]
    header = msg.get_header()
    return signing.check(frame, msg.get_msgId(), header.srcSystem, header.srcComponent)


def test_a_frame_signed_with_the_key_is_taken_once_and_its_replay_refused():
    signing = ms.Signing(KEY)
    frame = _signed()
    assert ms.is_signed(frame) and len(frame) == 9 + 12 + ms.SIGNATURE_BLOCK  # HEARTBEAT: 9 payload bytes
    assert _check(signing, frame) == ms.SIGNED
    assert _check(signing, frame) == ms.REPLAYED
    assert _check(signing, _signed(timestamp=ms.frame_timestamp(frame) - 5)) == ms.REPLAYED  # older, same stream
    assert _check(signing, _signed(timestamp=ms.frame_timestamp(frame) + 1)) == ms.SIGNED


def test_unsigned_wrong_key_and_tampered_frames_are_refused_radio_status_is_not():
    signing = ms.Signing(KEY)
    unsigned = mavlink.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3).pack(new_encoder(255, 190))
    assert _check(signing, unsigned) == ms.UNSIGNED
    assert _check(signing, _signed(key=OTHER_KEY)) == ms.BAD_SIGNATURE
    frame = bytearray(_signed())
    frame[-1] ^= 0x01
    assert _check(signing, bytes(frame)) == ms.BAD_SIGNATURE
    # A radio's own status cannot be signed: taken unsigned, or signed badly (GCS_Signing.cpp accept_list).
    radio = mavlink.MAVLink_radio_status_message(200, 190, 100, 90, 80, 0, 0)
    assert _check(signing, radio.pack(new_encoder(51, 68))) == ms.ALLOWED_UNSIGNED
    assert _check(signing, _signed(key=OTHER_KEY, message=radio)) == ms.ALLOWED_UNSIGNED


def test_a_forged_future_timestamp_does_not_lock_out_the_genuine_stream():
    # pymavlink's MAVLink.check_signature stores the timestamp before checking the signature: one
    # forged frame far in the future would make every genuine one a "replay". The C library's
    # order (signature first) is kept here.
    signing = ms.Signing(KEY)
    now = ms.wall_timestamp()
    assert _check(signing, _signed(key=OTHER_KEY, timestamp=now + 10 ** 9)) == ms.BAD_SIGNATURE
    assert _check(signing, _signed(timestamp=now)) == ms.SIGNED


def test_a_new_stream_more_than_a_minute_old_is_stale_and_streams_are_per_link_and_sender():
    signing = ms.Signing(KEY)
    now = signing.timestamp
    assert _check(signing, _signed(timestamp=now - ms.NEW_STREAM_LIMIT - 100)) == ms.STALE
    assert _check(signing, _signed(timestamp=now - ms.NEW_STREAM_LIMIT + 100)) == ms.SIGNED  # 59.999 s old: taken
    stamp = now + 50
    # The same timestamp on another link id, or from another component, is another stream.
    assert _check(signing, _signed(timestamp=stamp, link_id=1)) == ms.SIGNED
    assert _check(signing, _signed(timestamp=stamp, link_id=2)) == ms.SIGNED
    assert _check(signing, _signed(timestamp=stamp, link_id=1, component_id=191)) == ms.SIGNED
    assert _check(signing, _signed(timestamp=stamp, link_id=1)) == ms.REPLAYED


def test_at_most_sixteen_streams_are_kept():
    signing = ms.Signing(KEY)
    for link_id in range(ms.MAX_STREAMS):
        assert _check(signing, _signed(link_id=link_id)) == ms.SIGNED
    assert _check(signing, _signed(link_id=ms.MAX_STREAMS)) == ms.TOO_MANY_STREAMS
    assert _check(signing, _signed(link_id=3)) == ms.SIGNED  # known streams go on


def test_unsigned_telemetry_of_a_vehicle_not_yet_given_the_key_is_taken_until_it_signs():
    signing = ms.Signing(KEY)
    signing.unsigned_until_signed = {7}
    unsigned = mavlink.MAVLink_heartbeat_message(2, 3, 0, 0, 4, 3).pack(new_encoder(7, 1))
    assert _check(signing, unsigned) == ms.BEFORE_KEY
    assert _check(signing, _signed(system_id=7, component_id=1)) == ms.SIGNED
    assert _check(signing, unsigned) == ms.UNSIGNED  # it signs now: unsigned is somebody else


def test_timestamps_start_past_the_stored_one_and_never_behind_the_wall_clock(tmp_path):
    store = ms.TimestampStore(tmp_path / "ts")
    ahead = ms.wall_timestamp() + 3600 * ms.UNITS_PER_S  # as if the wall clock went back an hour
    store.save(ahead)
    signing = ms.Signing(KEY, store)
    assert signing.timestamp == ahead + 1
    enc = new_encoder(255, 190)
    signing.sign_with(enc, 4)
    frame = mavlink.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3).pack(enc)
    assert ms.frame_link_id(frame) == 4 and ms.frame_timestamp(frame) == ahead + 1
    signing.save()
    assert store.load() == ahead + 2  # pymavlink counts one per frame
    fresh = ms.Signing(KEY, ms.TimestampStore(tmp_path / "none"))
    assert fresh.timestamp >= ms.wall_timestamp() - ms.UNITS_PER_S
    # An encoder that fell behind the wall clock is moved up to it before it sends.
    enc.signing.timestamp = 5
    signing.before_send(enc)
    assert enc.signing.timestamp >= ms.wall_timestamp() - ms.UNITS_PER_S


def test_key_files_and_the_environment(tmp_path, monkeypatch):
    path = tmp_path / "key"
    ms.write_key(path, KEY)
    assert oct(path.stat().st_mode & 0o777) == "0o600"
    assert ms.load_key(path) == KEY
    with pytest.raises(FileExistsError):
        ms.write_key(path, OTHER_KEY)
    os.chmod(path, 0o644)
    with pytest.raises(ms.SigningKeyError, match="readable by others.*chmod 600"):
        ms.load_key(path)
    for text, message in (("abc", "64 hex digits, got 3"), ("zz" * 32, "holds something else"), ("00" * 32, "all-zero")):
        bad = tmp_path / f"bad-{len(text)}-{text[:2]}"
        bad.write_text(text)
        os.chmod(bad, 0o600)
        with pytest.raises(ms.SigningKeyError, match=message):
            ms.load_key(bad)
    monkeypatch.delenv(ms.KEY_ENV, raising=False)
    assert ms.load_key(None) is None
    monkeypatch.setenv(ms.KEY_ENV, OTHER_KEY.hex())
    assert ms.load_key(None) == OTHER_KEY
    with pytest.raises(ms.SigningKeyError, match=f"\\${ms.KEY_ENV}"):
        monkeypatch.setenv(ms.KEY_ENV, "12")
        ms.load_key(None)


def test_endpoints_sign_check_and_keep_the_key_out_of_logs_and_tlogs(tmp_path, caplog):
    caplog.set_level(logging.DEBUG)
    tlog = TlogWriter(tmp_path / "a.tlog")
    a = UdpEndpoint(("127.0.0.1", 0), 255, 190, tlog)
    b = UdpEndpoint(("127.0.0.1", 0), 1, 1)
    try:
        sa, sb = ms.Signing(KEY), ms.Signing(KEY)
        a.use_signing(sa, 2)
        b.use_signing(sb, 0)
        a.send(mavlink.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3), b.address)
        a.send_raw(a.pack(mavlink.MAVLink_setup_signing_message(1, 1, list(KEY), 0)), b.address, record=False)
        unsigned = UdpEndpoint(("127.0.0.1", 0), 255, 190)
        unsigned.send(mavlink.MAVLink_command_long_message(1, 1, 400, 0, 0, 21196, 0, 0, 0, 0, 0), b.address)
        got = []
        for _ in range(200):
            got += b.receive()
            if len(got) + sum(sb.rejected.values()) >= 3:
                break
            time.sleep(0.005)
        assert [rx.message.get_type() for rx in got] == ["HEARTBEAT", "SETUP_SIGNING"]
        assert sb.rejected == {(ms.UNSIGNED, "COMMAND_LONG"): 1}
        assert sb.report()["rejected"] == {"unsigned": {"COMMAND_LONG": 1}}
        unsigned.close()
    finally:
        a.close()
        b.close()
        tlog.close()
    data = (tmp_path / "a.tlog").read_bytes()
    assert tlog.records == 1 and KEY not in data
    assert KEY.hex() not in caplog.text


def test_gcs_keygen_writes_a_key_only_its_owner_reads_and_never_overwrites(tmp_path, capsys):
    from gcs.cli import main

    path = tmp_path / "new" / "signing.key"
    assert main(["keygen", str(path)]) == 0
    key = ms.load_key(path)
    assert len(key) == 32 and oct(path.stat().st_mode & 0o777) == "0o600"
    out = capsys.readouterr().out
    assert ms.key_id(key) in out and key.hex() not in out
    assert main(["keygen", str(path)]) == 2 and ms.load_key(path) == key
    assert "not overwritten" in capsys.readouterr().err
