"""The host side of the serial protocol to the chair's microcontroller (see README, "Serial protocol").

Frames: COBS-encoded payload, 0x00 delimiter. Payload = type (u8), sequence number (u16 LE), body,
CRC-16/CCITT-FALSE (big-endian) over type+seq+body. The host uses the PyPI ``cobs`` package and
the standard library's CRC; the firmware has its own implementations, and the tests check that the two agree.
"""

from __future__ import annotations

import binascii
import enum
import struct
from dataclasses import dataclass

from cobs import cobs

T_WHEEL_CMD = 0x01
T_STATUS = 0x81
CMD_FMT = "<BHffB"
STATUS_FMT = "<BHIiiBBHHH"
CMD_LEN = struct.calcsize(CMD_FMT) + 2
STATUS_LEN = struct.calcsize(STATUS_FMT) + 2
MAX_FRAME = 64

FLAG_ENABLE = 0x01
FLAG_ESTOP = 0x02




class McuMode(enum.IntEnum):
    IDLE = 0
    MANUAL = 1
    AUTONOMOUS = 2
    ESTOP = 3


class Fault(enum.IntFlag):
    WATCHDOG = 0x0001
    RC_LOST = 0x0002
    RC_RANGE = 0x0004
    ESTOP_SWITCH = 0x0008
    HOST_ESTOP = 0x0010
    ODRIVE = 0x0020
    LIMITED = 0x0040
    NEEDS_IDLE = 0x0080


def fault_names(bits: int) -> tuple[str, ...]:
    return tuple(f.name.lower() for f in Fault if f & bits and f.name)


def crc16(data: bytes) -> int:
    """CRC-16/CCITT-FALSE (poly 0x1021, init 0xFFFF): the standard library's CRC-CCITT in C; the PyPI
    ``crc`` package's pure-Python loop cost more than the rest of the 250 Hz control loop."""
    return binascii.crc_hqx(data, 0xFFFF)


def frame(payload: bytes) -> bytes:
    c = crc16(payload)
    return cobs.encode(payload + bytes(((c >> 8) & 0xFF, c & 0xFF))) + b"\x00"


def seq_newer(seq: int, last: int) -> bool:
    d = (seq - last) & 0xFFFF
    return 0 < d < 0x8000


@dataclass(frozen=True)
class WheelCommand:
    seq: int
    left_rad_s: float
    right_rad_s: float
    enable: bool = False  # autonomous: the MCU applies the velocities only with this set
    estop: bool = False

    def encode(self) -> bytes:
        flags = (FLAG_ENABLE if self.enable else 0) | (FLAG_ESTOP if self.estop else 0)
        return frame(struct.pack(CMD_FMT, T_WHEEL_CMD, self.seq & 0xFFFF, self.left_rad_s, self.right_rad_s, flags))


@dataclass(frozen=True)
class McuStatus:
    seq: int
    t_us: int
    left_counts: int
    right_counts: int
    mode: McuMode
    rc_mode: McuMode
    faults: int
    ack_seq: int
    rx_errors: int

    def encode(self) -> bytes:
        """Used by simulated microcontrollers in tests; the firmware has its own encoder."""
        return frame(struct.pack(STATUS_FMT, T_STATUS, self.seq & 0xFFFF, self.t_us & 0xFFFFFFFF,
                                 self.left_counts, self.right_counts, int(self.mode), int(self.rc_mode),
                                 self.faults, self.ack_seq, self.rx_errors))


@dataclass
class LinkCounters:
    ok: int = 0
    corrupt: int = 0  # bad COBS, bad CRC, unknown type, non-finite values
    truncated: int = 0  # valid CRC but the wrong length for its type
    out_of_order: int = 0  # sequence number not newer than the last accepted
    overflow: int = 0  # no delimiter within MAX_FRAME bytes
    lost: int = 0  # gaps in the sequence numbers of accepted frames

    def rejected(self) -> int:
        return self.corrupt + self.truncated + self.out_of_order + self.overflow


class StatusDecoder:
    """Bytes from the MCU in, valid status frames out; everything else is counted and dropped."""

    def __init__(self) -> None:
        self.buf = bytearray()
        self.discard = False
        self.last_seq: int | None = None
        self.counters = LinkCounters()

    def feed(self, data: bytes) -> list[McuStatus]:
        out: list[McuStatus] = []
        for part in _split_keep(data):
            if part == b"\x00":
                msg = self._frame(bytes(self.buf))
                self.buf.clear()
                if msg is not None:
                    out.append(msg)
                continue
            if self.discard:
                continue
            self.buf.extend(part)
            if len(self.buf) > MAX_FRAME:
                self.buf.clear()
                self.discard = True
        return out

    def _frame(self, raw: bytes) -> McuStatus | None:
        c = self.counters
        if self.discard:
            self.discard = False
            c.overflow += 1
            return None
        if not raw:
            return None
        try:
            data = cobs.decode(raw)
        except cobs.DecodeError:
            c.corrupt += 1
            return None
        if len(data) < 5 or crc16(data[:-2]) != (data[-2] << 8 | data[-1]):
            c.corrupt += 1
            return None
        if data[0] != T_STATUS:
            c.corrupt += 1
            return None
        if len(data) != STATUS_LEN:
            c.truncated += 1
            return None
        _, seq, t_us, lc, rc, mode, rc_mode, faults, ack, rx_err = struct.unpack(STATUS_FMT, data[:-2])
        if mode > 3 or rc_mode > 3:
            c.corrupt += 1
            return None
        if self.last_seq is not None:
            if not seq_newer(seq, self.last_seq):
                c.out_of_order += 1
                return None
            c.lost += ((seq - self.last_seq) & 0xFFFF) - 1
        self.last_seq = seq
        c.ok += 1
        return McuStatus(seq, t_us, lc, rc, McuMode(mode), McuMode(rc_mode), faults, ack, rx_err)


def _split_keep(data: bytes) -> list[bytes]:
    """Split on 0x00 keeping each delimiter as its own item."""
    out: list[bytes] = []
    start = 0
    while True:
        i = data.find(b"\x00", start)
        if i < 0:
            if start < len(data):
                out.append(data[start:])
            return out
        if i > start:
            out.append(data[start:i])
        out.append(b"\x00")
        start = i + 1

