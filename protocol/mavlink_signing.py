"""MAVLink 2 message signing: the key, the timestamps and the check, as ArduPilot's MAVLink does it.

A signed MAVLink 2 frame ends in 13 bytes: a link id, a 48-bit timestamp (10 us units since
2015-01-01 UTC) and the first 6 bytes of ``SHA-256(key + frame up to the timestamp)``
(the MAVLink signing specification, https://mavlink.io/en/guide/message_signing.html).

* **The key** is 32 bytes, kept as 64 hex digits in a file readable by its owner only
  (:func:`write_key`, ``gcs keygen``) or in the environment variable :data:`KEY_ENV`. It is
  never taken on a command line (``ps`` shows command lines to every user) and never logged:
  logs name it by :func:`key_id`, the first 8 hex digits of its SHA-256.
* **Sending**: every link signs with its own link id and a timestamp that never falls behind
  wall-clock time and never goes backwards across restarts: the last one used is stored
  (:class:`TimestampStore`) and a new process starts past it (ArduPilot stores its own,
  ``GCS_MAVLINK::save_signing_timestamp`` in ``libraries/GCS_MAVLink/GCS_Signing.cpp``).
* **Receiving** (:meth:`Signing.check`) follows the MAVLink C library's
  ``mavlink_signature_check`` (``mavlink_helpers.h``), which ArduPilot and PX4 run: the
  signature first, then the timestamp against the newest one seen on that stream (link id,
  system id, component id; one table for all links, so that a packet captured on one link
  cannot be replayed on another); a stream not seen before is accepted only if its
  timestamp is at most a minute behind ours, and at most :data:`MAX_STREAMS` streams are kept.
  pymavlink's own ``MAVLink.check_signature`` records a stream's timestamp *before* it checks
  the signature, so one forged frame with a far-future timestamp would make every genuine
  frame of that stream a "replay"; that is why the check is done here and pymavlink's parser
  is given no key.
"""

from __future__ import annotations

import hashlib
import hmac
import logging
import os
import secrets
import stat
import time
from collections import Counter
from pathlib import Path

from pymavlink.dialects.v20 import ardupilotmega as mavlink

log = logging.getLogger("signing")

KEY_ENV = "PAYLOAD_SITL_SIGNING_KEY"
KEY_BYTES = 32
EPOCH_2015_S = 1420070400  # 2015-01-01 00:00:00 UTC
UNITS_PER_S = 100_000  # the timestamp counts 10 us
NEW_STREAM_LIMIT = 60 * UNITS_PER_S  # MAVLINK_SIGNING_TIMESTAMP_LIMIT (mavlink_helpers.h): 1 minute
MAX_STREAMS = 16  # MAVLINK_MAX_SIGNING_STREAMS (mavlink_types.h)
SIGNATURE_BLOCK = mavlink.MAVLINK_SIGNATURE_BLOCK_LEN  # 13: link id, 6-byte timestamp, 6-byte signature
SAVE_EVERY_S = 10.0
AUTOPILOT_START_AHEAD_S = 60.0  # GCS_MAVLINK::load_signing_key: "a timestamp 1 minute past the last recorded"
# Accepted unsigned even with a key: a radio's own status reports, which it cannot sign
# (ArduPilot GCS_Signing.cpp ``accept_list``). ArduPilot also accepts anything unsigned on its
# channel 0 (USB); the plant's and the ground controller's links are all network or radio links.
ACCEPTED_UNSIGNED = frozenset({mavlink.MAVLINK_MSG_ID_RADIO_STATUS, mavlink.MAVLINK_MSG_ID_RADIO})

# What check() says of a frame.
SIGNED = "signed"
UNSIGNED = "unsigned"
BAD_SIGNATURE = "bad signature"
REPLAYED = "replayed"
STALE = "stale timestamp"
TOO_MANY_STREAMS = "too many streams"
ALLOWED_UNSIGNED = "unsigned, allowed"
BEFORE_KEY = "unsigned, before its key"


class SigningKeyError(ValueError):
    """A key that cannot be used: says where it came from and what is wrong (never the key)."""


def parse_key(text: str, source: str) -> bytes:
    digits = text.strip()
    if len(digits) != 2 * KEY_BYTES:
        raise SigningKeyError(f"{source}: a signing key is {2 * KEY_BYTES} hex digits, got {len(digits)} characters")
    try:
        key = bytes.fromhex(digits)
    except ValueError:
        raise SigningKeyError(f"{source}: a signing key is {2 * KEY_BYTES} hex digits; it holds something else") from None
    if not any(key):
        raise SigningKeyError(f"{source}: an all-zero key turns signing off on ArduPilot (SETUP_SIGNING); not a key")
    return key


def read_key(path: str | Path) -> bytes:
    path = Path(path)
    try:
        mode = path.stat().st_mode
        text = path.read_text()
    except OSError as exc:
        raise SigningKeyError(f"signing key {path}: {exc.strerror}") from None
    if mode & (stat.S_IRWXG | stat.S_IRWXO):
        raise SigningKeyError(f"signing key {path}: readable by others (mode {stat.S_IMODE(mode):o}); "
                              f"chmod 600 {path}")
    return parse_key(text, f"signing key {path}")


def load_key(path: str | Path | None) -> bytes | None:
    """The key from ``path``, else from the environment (:data:`KEY_ENV`), else None (no signing)."""
    if path is not None:
        return read_key(path)
    text = os.environ.get(KEY_ENV)
    if text:
        return parse_key(text, f"${KEY_ENV}")
    return None


def new_key() -> bytes:
    key = secrets.token_bytes(KEY_BYTES)
    return key if any(key) else new_key()


def write_key(path: str | Path, key: bytes) -> None:
    """Write ``key`` as hex to a new file only its owner can read (refuses to overwrite)."""
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    with os.fdopen(fd, "w") as f:
        f.write(key.hex() + "\n")


def key_id(key: bytes) -> str:
    """What logs call a key: the first 8 hex digits of its SHA-256 (says which key, not what it is)."""
    return hashlib.sha256(key).hexdigest()[:8]


def wall_timestamp(now_s: float | None = None) -> int:
    """Wall-clock time as a signing timestamp: 10 us units since 2015-01-01 UTC."""
    return int(((time.time() if now_s is None else now_s) - EPOCH_2015_S) * UNITS_PER_S)


def frame_timestamp(frame: bytes) -> int:
    return int.from_bytes(frame[-12:-6], "little")


def frame_link_id(frame: bytes) -> int:
    return frame[-SIGNATURE_BLOCK]


def is_signed(frame: bytes) -> bool:
    return len(frame) > 2 and frame[0] == mavlink.PROTOCOL_MARKER_V2 and bool(frame[2] & mavlink.MAVLINK_IFLAG_SIGNED)


def signature(key: bytes, frame: bytes) -> bytes:
    """The 6 signature bytes a frame should end with (``frame`` whole, its signature included)."""
    return hashlib.sha256(key + frame[:-6]).digest()[:6]


class TimestampStore:
    """The newest signing timestamp a process used, kept in a file across restarts."""

    def __init__(self, path: str | Path):
        self.path = Path(path)
        self._newest = 0  # saved by this process: several signers may share a store, the newest wins

    def load(self) -> int:
        try:
            return int(self.path.read_text().strip())
        except FileNotFoundError:
            return 0
        except (OSError, ValueError) as exc:
            log.warning("signing timestamps %s unreadable (%s); starting from the wall clock", self.path, exc)
            return 0

    def save(self, timestamp: int) -> None:
        self._newest = max(self._newest, int(timestamp))
        tmp = self.path.with_name(self.path.name + ".tmp")
        try:
            tmp.write_text(f"{self._newest}\n")
            os.replace(tmp, self.path)
        except OSError as exc:
            log.warning("signing timestamps %s not saved: %s", self.path, exc)


def timestamp_store_for(key_path: str | Path | None, role: str) -> TimestampStore | None:
    """Where a ``role`` ("gcs", "plant") keeps its timestamps: beside the key file; for a key from the
    environment, in $XDG_STATE_HOME (~/.local/state) under the key's id."""
    if key_path is not None:
        return TimestampStore(f"{key_path}.{role}-timestamp")
    key = load_key(None)
    if key is None:
        return None
    base = Path(os.environ.get("XDG_STATE_HOME") or Path.home() / ".local" / "state") / "payload_sitl"
    try:
        base.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        log.warning("signing timestamps: cannot create %s (%s); they will not survive a restart", base, exc)
        return None
    return TimestampStore(base / f"signing-{key_id(key)}.{role}-timestamp")


class Signing:
    """One MAVLink system's signing: the key, the stream table shared by all its links, the timestamp.
    A ground station is one system; the plant runs one per vehicle, each an autopilot of its own (one
    table for all three would see one ground station stream reach three vehicles' sockets out of order).

    :meth:`sign_with` makes an encoder sign what it packs (pymavlink signs in ``MAVLink_message.pack``);
    :meth:`check` judges a received frame; ``rejected`` counts what was refused, by verdict and
    message type."""

    def __init__(self, key: bytes, store: TimestampStore | None = None,
                 accepted_unsigned: frozenset = ACCEPTED_UNSIGNED, start_ahead_s: float = 0.0):
        if len(key) != KEY_BYTES:
            raise SigningKeyError(f"a signing key is {KEY_BYTES} bytes, got {len(key)}")
        self.key = bytes(key)
        self.id = key_id(self.key)
        self.store = store
        self.accepted_unsigned = accepted_unsigned
        stored = store.load() if store is not None else 0
        # Past the last timestamp used, and never behind the wall clock; an autopilot starts a further
        # minute ahead (``start_ahead_s``), as ArduPilot's GCS_MAVLINK::load_signing_key does to cover
        # what it used after its last save: a new stream must then be no older than the wall clock.
        self.timestamp = max(wall_timestamp(), stored + 1) + int(start_ahead_s * UNITS_PER_S)
        self._streams: dict[tuple[int, int, int], int] = {}
        self._encoders: list = []
        self._saved_at = time.monotonic()
        self.accepted = 0
        self.accepted_before_key = 0
        self.rejected: Counter = Counter()  # (verdict, message type) -> count
        # Systems whose unsigned frames are still taken: they have not been given the key yet
        # (SETUP_SIGNING). The first good signature from one ends that for it.
        self.unsigned_until_signed: set[int] = set()

    # -- sending -------------------------------------------------------------------------

    def sign_with(self, encoder, link_id: int) -> None:
        """Make ``encoder`` (a pymavlink ``MAVLink``) sign every frame with ``link_id`` (0-255)."""
        if not 0 <= int(link_id) <= 255:
            raise ValueError(f"a signing link id is 0-255, got {link_id}")
        s = encoder.signing
        s.secret_key = self.key
        s.link_id = int(link_id)
        s.sign_outgoing = True
        s.timestamp = self.timestamp
        self._encoders.append(encoder)

    def before_send(self, encoder) -> None:
        """Keep ``encoder``'s timestamp at or past the wall clock (pymavlink adds one per frame, which
        falls behind it: a receiver that restarts would then take our stream for an old one)."""
        s = encoder.signing
        now = wall_timestamp()
        if s.timestamp < now:
            s.timestamp = now
        if time.monotonic() - self._saved_at > SAVE_EVERY_S:
            self.save()

    def newest(self) -> int:
        return max([self.timestamp] + [e.signing.timestamp for e in self._encoders])

    def save(self) -> None:
        self._saved_at = time.monotonic()
        if self.store is not None:
            self.store.save(self.newest())

    # -- receiving -----------------------------------------------------------------------

    def check(self, frame: bytes, message_id: int, system_id: int, component_id: int) -> str:
        """The verdict on one received frame (whole, as it came): :data:`SIGNED` or
        :data:`ALLOWED_UNSIGNED` to take it, anything else to drop it. As the C library's parser
        (``mavlink_frame_char_buffer``), a frame refused by the signature check is still taken if its
        message is one of ``accepted_unsigned``, and so is any unsigned (or MAVLink 1) frame of one."""
        verdict = self._signature_verdict(frame, system_id, component_id)
        if verdict == SIGNED:
            self.unsigned_until_signed.discard(system_id)
        elif message_id in self.accepted_unsigned:
            return ALLOWED_UNSIGNED
        elif verdict == UNSIGNED and system_id in self.unsigned_until_signed:
            return BEFORE_KEY
        return verdict

    def _signature_verdict(self, frame: bytes, system_id: int, component_id: int) -> str:
        if not is_signed(frame) or len(frame) < mavlink.HEADER_LEN_V2 + 2 + SIGNATURE_BLOCK:
            return UNSIGNED
        if not hmac.compare_digest(signature(self.key, frame), frame[-6:]):
            return BAD_SIGNATURE
        stamp = frame_timestamp(frame)
        stream = (frame_link_id(frame), system_id, component_id)
        last = self._streams.get(stream)
        if last is None:
            if len(self._streams) >= MAX_STREAMS:
                return TOO_MANY_STREAMS
            if stamp + NEW_STREAM_LIMIT < self.timestamp:
                return STALE
        elif stamp <= last:
            return REPLAYED
        self._streams[stream] = stamp
        if stamp > self.timestamp:
            self.timestamp = stamp
        return SIGNED

    def admit(self, message, frame: bytes) -> bool:
        """Check ``message`` (decoded from ``frame``), count the verdict, say whether to take it."""
        header = message.get_header()
        verdict = self.check(frame, message.get_msgId(), header.srcSystem, header.srcComponent)
        if verdict in (SIGNED, ALLOWED_UNSIGNED, BEFORE_KEY):
            self.accepted += 1
            self.accepted_before_key += verdict == BEFORE_KEY
            return True
        self.rejected[(verdict, message.get_type())] += 1
        return False

    def report(self) -> dict:
        """Counters for stats files: accepted, and rejected by verdict then message type."""
        return {"key_id": self.id, "accepted": self.accepted, "accepted_unsigned_before_key": self.accepted_before_key,
                "rejected": by_reason_and_kind(self.rejected),
                "rejected_total": sum(self.rejected.values())}


def by_reason_and_kind(counts: Counter) -> dict[str, dict[str, int]]:
    """``{(reason, message type): n}`` as ``{reason: {message type: n}}``, for JSON reports."""
    out: dict[str, dict[str, int]] = {}
    for (reason, kind), count in sorted(counts.items()):
        out.setdefault(reason, {})[kind] = count
    return out
