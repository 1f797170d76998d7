"""The WAM bridge protocol: framed, checksummed binary messages over TCP (see README.md).

Frame (little-endian)::

    magic  u16  0x7AE5  (bytes E5 7A)
    ver    u8   1
    type   u8   FrameType
    seq    u32  per direction, +1 per frame
    len    u16  payload bytes
    payload
    crc    u32  CRC-32 (zlib/IEEE 802.3) of ver..payload

A receiver resynchronises on the magic after a bad frame (bad CRC, unknown type, wrong length).
"""

from __future__ import annotations

import enum
import struct
import zlib
from dataclasses import dataclass

import numpy as np

from esther_shared.geometry import F64

MAGIC = b"\xe5\x7a"
VERSION = 1
_HEAD = struct.Struct("<2sBBIH")
_CRC = struct.Struct("<I")
MAX_PAYLOAD = 1024


class FrameType(enum.IntEnum):
    HELLO = 1  # driver -> WAM: f32 setpoint rate (Hz), f32 watchdog (ms)
    HELLO_ACK = 2  # WAM -> driver: 7 x (q_min, q_max, v_max, a_max) f64, the limits it enforces
    SETPOINT = 3  # driver -> WAM: f64 stamp, q[7], qd[7], qdd[7]
    FEEDBACK = 4  # WAM -> driver: f64 stamp, q[7], qd[7], u8 status
    HOLD = 5  # driver -> WAM: brake to rest now and hold (no payload)


class WamStatus(enum.IntEnum):
    TRACKING = 0
    WATCHDOG_HOLD = 1  # no setpoint within the watchdog: braked and holding
    LIMIT_FAULT = 2  # a setpoint broke a limit: refused, braked and holding
    HOLDING = 3  # after HOLD, or before the first setpoint


PAYLOAD_SIZE = {
    FrameType.HELLO: 8,
    FrameType.HELLO_ACK: 7 * 4 * 8,
    FrameType.SETPOINT: 8 + 21 * 8,
    FrameType.FEEDBACK: 8 + 14 * 8 + 1,
    FrameType.HOLD: 0,
}


class ProtocolError(ValueError):
    pass


def encode(ftype: FrameType, seq: int, payload: bytes) -> bytes:
    if len(payload) != PAYLOAD_SIZE[ftype]:
        raise ProtocolError(f"{ftype.name} payload must be {PAYLOAD_SIZE[ftype]} bytes, not {len(payload)}")
    head = _HEAD.pack(MAGIC, VERSION, int(ftype), seq & 0xFFFFFFFF, len(payload))
    body = head[2:] + payload
    return MAGIC + body + _CRC.pack(zlib.crc32(body))


@dataclass(frozen=True)
class Frame:
    ftype: FrameType
    seq: int
    payload: bytes


class FrameDecoder:
    """Feed bytes as they arrive; get whole, valid frames. Counts what it had to drop."""

    def __init__(self) -> None:
        self.buf = bytearray()
        self.bad_crc = 0
        self.bad_frames = 0

    def feed(self, data: bytes) -> list[Frame]:
        self.buf += data
        out: list[Frame] = []
        while True:
            i = self.buf.find(MAGIC)
            if i < 0:
                del self.buf[: max(len(self.buf) - 1, 0)]
                return out
            if i > 0:
                del self.buf[:i]
            if len(self.buf) < _HEAD.size:
                return out
            _, ver, ftype, seq, n = _HEAD.unpack_from(self.buf)
            if ver != VERSION or n > MAX_PAYLOAD or ftype not in PAYLOAD_SIZE or \
                    PAYLOAD_SIZE[FrameType(ftype)] != n:
                self.bad_frames += 1
                del self.buf[:2]
                continue
            total = _HEAD.size + n + _CRC.size
            if len(self.buf) < total:
                return out
            body = bytes(self.buf[2 : _HEAD.size + n])
            (crc,) = _CRC.unpack_from(self.buf, _HEAD.size + n)
            if zlib.crc32(body) != crc:
                self.bad_crc += 1
                del self.buf[:2]
                continue
            out.append(Frame(FrameType(ftype), seq, bytes(self.buf[_HEAD.size : _HEAD.size + n])))
            del self.buf[:total]


def hello(rate_hz: float, watchdog_ms: float) -> bytes:
    return struct.pack("<ff", rate_hz, watchdog_ms)


def parse_hello(p: bytes) -> tuple[float, float]:
    a, b = struct.unpack("<ff", p)
    return float(a), float(b)


def hello_ack(q_min: F64, q_max: F64, v_max: F64, a_max: F64) -> bytes:
    return np.stack([q_min, q_max, v_max, a_max], axis=1).astype("<f8").tobytes()


def parse_hello_ack(p: bytes) -> tuple[F64, F64, F64, F64]:
    m = np.frombuffer(p, dtype="<f8").reshape(7, 4)
    return m[:, 0].copy(), m[:, 1].copy(), m[:, 2].copy(), m[:, 3].copy()


def setpoint(stamp: float, q: F64, qd: F64, qdd: F64) -> bytes:
    return struct.pack("<d", stamp) + np.concatenate([q, qd, qdd]).astype("<f8").tobytes()


def parse_setpoint(p: bytes) -> tuple[float, F64, F64, F64]:
    (stamp,) = struct.unpack_from("<d", p)
    v = np.frombuffer(p, dtype="<f8", offset=8)
    return float(stamp), v[:7].copy(), v[7:14].copy(), v[14:21].copy()


def feedback(stamp: float, q: F64, qd: F64, status: WamStatus) -> bytes:
    return struct.pack("<d", stamp) + np.concatenate([q, qd]).astype("<f8").tobytes() + bytes([int(status)])


def parse_feedback(p: bytes) -> tuple[float, F64, F64, WamStatus]:
    """ProtocolError for a non-finite value or an unknown status (a frame can pass its CRC and still be wrong)."""
    (stamp,) = struct.unpack_from("<d", p)
    v = np.frombuffer(p, dtype="<f8", offset=8, count=14)
    if not (np.isfinite(v).all() and np.isfinite(stamp)):
        raise ProtocolError("FEEDBACK with a non-finite value")
    try:
        status = WamStatus(p[-1])
    except ValueError:
        raise ProtocolError(f"FEEDBACK with unknown status {p[-1]}") from None
    return float(stamp), v[:7].copy(), v[7:].copy(), status
