"""Seeded hostile MAVLink: well-formed messages with hostile field values, mutated frames, random bytes."""

from __future__ import annotations

import random
import struct

from protocol.mavlink_link import mavlink, new_encoder

# Every message the plant's autopilots or the ground station read, first; then any message at all.
READ_BY_US = [
    "SET_ATTITUDE_TARGET", "COMMAND_LONG", "COMMAND_INT", "SET_MODE", "PARAM_SET", "PARAM_REQUEST_READ",
    "PARAM_REQUEST_LIST", "TIMESYNC", "HEARTBEAT", "REQUEST_DATA_STREAM", "SETUP_SIGNING", "ATTITUDE_QUATERNION",
    "LOCAL_POSITION_NED", "COMMAND_ACK", "PARAM_VALUE", "PARAM_ERROR", "STATUSTEXT", "SYS_STATUS", "SYSTEM_TIME",
    "ATTITUDE_TARGET", "ATTITUDE", "RADIO_STATUS",
]
CLASSES = {cls.msgname: cls for cls in mavlink.mavlink_map.values()}
HOSTILE_FLOATS = (float("nan"), float("inf"), float("-inf"), 3.4e38, -3.4e38, 1e-45, 0.0, -0.0, 1.0, -1.0, 0.5)
INT_RANGES = {"int8_t": (-128, 127), "uint8_t": (0, 255), "int16_t": (-32768, 32767), "uint16_t": (0, 65535),
              "int32_t": (-2 ** 31, 2 ** 31 - 1), "uint32_t": (0, 2 ** 32 - 1), "int64_t": (-2 ** 63, 2 ** 63 - 1),
              "uint64_t": (0, 2 ** 64 - 1), "char": None, "uint8_t_mavlink_version": (0, 255)}


def _value(rng: random.Random, kind: str):
    if kind in ("float", "double"):
        return rng.choice(HOSTILE_FLOATS) if rng.random() < 0.7 else rng.uniform(-1e6, 1e6)
    low, high = INT_RANGES[kind] or (0, 255)
    return rng.choice((low, high, 0, 1, rng.randint(low, high)))


def hostile_message(rng: random.Random, name: str | None = None, targets=(0, 1, 2, 3, 255)):
    """A well-formed message (``name``, else any) with hostile fields: NaN, inf, extremes, odd enums."""
    cls = CLASSES[name] if name else rng.choice(list(CLASSES.values()))
    lengths = dict(zip(cls.ordered_fieldnames, cls.array_lengths))
    args = []
    for field, kind in zip(cls.fieldnames, cls.fieldtypes):
        n = lengths.get(field, 0)
        if kind == "char":
            args.append(bytes(rng.randrange(256) for _ in range(rng.randint(0, n or 1))))
        elif field == "target_system":
            args.append(rng.choice(targets))
        elif n:
            args.append([_value(rng, kind) for _ in range(n)])
        else:
            args.append(_value(rng, kind))
    return cls(*args)


def frames(rng: random.Random, count: int, system_ids=(255, 254, 1, 2, 3, 0, 200)) -> list[bytes]:
    """``count`` datagrams: a third hostile well-formed messages (those we read twice as often),
    a third mutated frames, a third random bytes."""
    encoders = [new_encoder(s, rng.choice((190, 1, 0, 68))) for s in system_ids]
    out = []
    for _ in range(count):
        r = rng.random()
        if r < 2 / 3:
            name = rng.choice(READ_BY_US) if rng.random() < 0.67 else None
            try:
                frame = hostile_message(rng, name).pack(rng.choice(encoders))
            except (struct.error, TypeError, ValueError, OverflowError):
                continue  # a value pymavlink itself cannot pack
            out.append(frame if r < 1 / 3 else mutate(rng, frame))
        else:
            out.append(bytes(rng.randrange(256) for _ in range(rng.randint(0, 300))))
    return out


def mutate(rng: random.Random, frame: bytes) -> bytes:
    data = bytearray(frame)
    op = rng.randrange(7)
    if op == 0:  # flip a few bits
        for _ in range(rng.randint(1, 5)):
            i = rng.randrange(len(data))
            data[i] ^= 1 << rng.randrange(8)
    elif op == 1:  # truncated
        del data[rng.randrange(len(data)):]
    elif op == 2:  # trailing junk
        data += bytes(rng.randrange(256) for _ in range(rng.randint(1, 40)))
    elif op == 3:  # the length byte lies
        data[1] = rng.randrange(256)
    elif op == 4:  # incompatibility flags nobody defines, or "signed" without a signature
        data[2] = rng.randrange(256)
    elif op == 5:  # another message id (CRC now wrong, or an id we do not know)
        data[7:10] = rng.randrange(2 ** 24).to_bytes(3, "little")
    else:  # two frames in one datagram, the second cut
        data += data[: rng.randrange(len(data))]
    return bytes(data)
