"""The byte-stream parsers: the host's status decoder, the firmware's command parser (run on the host)
and the WAM bridge's frame decoder, fed at least N_INPUTS malformed frames each.

Each malformed frame (bit flips, truncation, merged frames, oversized runs, wrong CRC, a valid CRC
on the wrong length or type, random bytes, a replayed or out-of-order sequence number) is followed
by a genuine frame in a stream cut at random places: nothing but the genuine frames may come out
(nothing malformed is acted on), every genuine frame must come out after the garbage
(resynchronisation), and each malformed frame must be counted.
"""

from __future__ import annotations

import struct
from collections.abc import Callable
from typing import Any

import numpy as np
import pytest
from fuzz_harness import N_INPUTS
from fuzz_inputs import Tally

from esther_arm_driver import protocol as ap
from esther_base_driver import protocol as bp
from esther_base_driver.sim_mcu import load_firmware

fw = load_firmware()


class Garbage:
    """Malformed versions of a genuine frame. ``frame_of(seq)`` encodes a genuine frame;
    ``reframe(body)`` frames a body (type..payload) with a valid check."""

    def __init__(self, rng: np.random.Generator, frame_of: Callable[[int], bytes],
                 reframe: Callable[[bytes], bytes], max_frame: int) -> None:
        self.rng = rng
        self.frame_of = frame_of
        self.reframe = reframe
        self.max_frame = max_frame
        self.kinds: dict[str, int] = {}

    def _i(self, hi: int, lo: int = 0) -> int:
        return int(self.rng.integers(lo, hi)) if hi > lo else lo

    def make(self, seq: int, good: bytes, body: bytes, last_genuine: int) -> bytes:
        """One malformed frame near ``seq`` (``good``: the genuine frame of seq; ``body`` its body;
        ``last_genuine``: the newest sequence number already accepted, for replays)."""
        kind = self._i(9)
        names = ("bitflip", "truncated", "merged", "oversized", "bad_check", "short_body", "wrong_type",
                 "random", "replayed")
        self.kinds[names[kind]] = self.kinds.get(names[kind], 0) + 1
        if kind == 0:  # 1-3 bit flips (the CRCs detect every such error)
            b = bytearray(good[:-1])
            for i in self.rng.choice(len(b), size=self._i(4, 1), replace=False):
                b[int(i)] ^= 1 << self._i(8)
            return bytes(b)
        if kind == 1:
            return good[: self._i(len(good) - 1, 1)]
        if kind == 2:  # two frames run together (the delimiter or a byte between them lost)
            other = self.frame_of(seq + 1)
            return good[:-1] + other[self._i(3):-1]
        if kind == 3:
            return self.rng.integers(1, 256, self._i(4 * self.max_frame, self.max_frame + 1), dtype=np.uint8).tobytes()
        if kind == 4:  # the check itself wrong
            framed = bytearray(self.reframe(body))
            framed[-2 if framed[-1] == 0 else -1] ^= 0x5A
            return bytes(framed)
        if kind == 5:  # a valid check over a body of the wrong length
            cut = body[: self._i(len(body) - 1, 1)] if self._i(2) else body + bytes(self._i(9, 1))
            return self.reframe(cut)
        if kind == 6:  # a valid check over a body of an unknown type
            return self.reframe(bytes([self._i(256) | 0x40]) + body[1:])
        if kind == 7:
            return self.rng.bytes(self._i(80, 1))
        return self.frame_of(max(0, last_genuine - self._i(40)))  # a genuine frame again, or an older one


def _stream(chunks: list[bytes], rng: np.random.Generator) -> list[bytes]:
    """The bytes of ``chunks`` cut at random places, as a serial port or a socket delivers them."""
    data = b"".join(chunks)
    cuts = np.sort(rng.integers(0, len(data), size=max(1, len(data) // 24)))
    out, last = [], 0
    for c in (*cuts.tolist(), len(data)):
        out.append(data[last:c])
        last = c
    return out


def _status(seq: int) -> bp.McuStatus:
    return bp.McuStatus(seq & 0xFFFF, (seq * 4000) & 0xFFFFFFFF, seq * 3, -seq, bp.McuMode.AUTONOMOUS,
                        bp.McuMode.AUTONOMOUS, 0, seq & 0xFFFF, 0)


@pytest.mark.slow
def test_host_status_decoder(record_tally: Any) -> None:
    rng = np.random.default_rng(11)

    def body(seq: int) -> bytes:
        st = _status(seq)
        return struct.pack(bp.STATUS_FMT, bp.T_STATUS, st.seq, st.t_us, st.left_counts, st.right_counts,
                           int(st.mode), int(st.rc_mode), st.faults, st.ack_seq, st.rx_errors)

    g = Garbage(rng, lambda q: _status(q).encode(), bp.frame, bp.MAX_FRAME)
    dec = bp.StatusDecoder()
    seq = 100
    assert dec.feed(_status(seq - 1).encode()) == [_status(seq - 1)]  # the link is up
    genuine: list[bp.McuStatus] = []
    got: list[bp.McuStatus] = []
    batch: list[bytes] = []
    n_bad = 0
    while n_bad < N_INPUTS:
        bad = g.make(seq, _status(seq).encode(), body(seq), seq - 1)
        n_bad += 1
        genuine.append(_status(seq + 1))
        batch += [bad, b"\x00", genuine[-1].encode()]
        seq += 2  # the bad frame took seq (or replays an older one), the genuine one is seq + 1
        if len(batch) >= 3000 or n_bad == N_INPUTS:
            for part in _stream(batch, rng):
                got += dec.feed(part)
            batch = []
    c = dec.counters
    # Garbage first, then the genuine frame: only genuine frames come out, all of them, in order
    # (a replayed genuine frame is refused as out of order, never passed on again).
    assert got == genuine
    assert c.ok == len(genuine) + 1 and c.lost == len(genuine)  # each garbage frame took a sequence number
    # Every malformed frame counted (one cut in two by a flipped 0x00 counts twice).
    assert c.rejected() >= n_bad, (c, g.kinds)
    tally = Tally("parser base_driver host StatusDecoder")
    tally.add("serial", n_bad + len(genuine), c.rejected(), len(genuine))
    tally.notes = (f"corrupt {c.corrupt}, truncated {c.truncated}, out of order {c.out_of_order}, "
                   f"overflow {c.overflow}")
    record_tally(tally)


class _Host:
    def __init__(self) -> None:
        self.inbox = b""
        self.out: list[bytes] = []

    def read(self) -> bytes:
        data, self.inbox = self.inbox, b""
        return data

    def write(self, data: bytes) -> None:
        self.out.append(data)


def _cmd(seq: int) -> bp.WheelCommand:
    return bp.WheelCommand(seq & 0xFFFF, 0.001 * (seq % 5000), -0.002 * (seq % 3000), enable=True)


def _cmd_body(seq: int, left: float | None = None) -> bytes:
    c = _cmd(seq)
    return struct.pack(bp.CMD_FMT, bp.T_WHEEL_CMD, c.seq, c.left_rad_s if left is None else left, c.right_rad_s,
                       bp.FLAG_ENABLE)


@pytest.mark.slow
def test_firmware_command_parser(record_tally: Any) -> None:
    rng = np.random.default_rng(12)
    g = Garbage(rng, lambda q: _cmd(q).encode(), fw.encode_frame, fw.MAX_FRAME)
    host = _Host()
    f = fw.Firmware(host, None, None)
    seq = 100
    host.inbox = _cmd(seq - 1).encode()
    f._read_host(0)
    assert f.rx_ok == 1
    n_bad = n_good = 0
    t_us = 0
    batch: list[bytes] = []
    expected = {(seq - 1) & 0xFFFF: (_cmd(seq - 1).left_rad_s, _cmd(seq - 1).right_rad_s)}
    last_genuine = seq - 1

    def drain() -> None:
        nonlocal t_us
        for part in _stream(batch, rng):
            host.inbox = part
            t_us += 4000
            f._read_host(t_us)
            # Whatever the firmware holds as its command is a genuine one, never a malformed one.
            assert expected.get(f.last_seq) == (np.float32(f.cmd_left), np.float32(f.cmd_right))
        batch.clear()

    while n_bad < N_INPUTS:
        if n_bad % 10 == 0:  # a NaN wheel speed under a valid CRC
            bad = fw.encode_frame(_cmd_body(seq, float("nan")))
        else:
            bad = g.make(seq, _cmd(seq).encode(), _cmd_body(seq), last_genuine)
        n_bad += 1
        batch += [bad, b"\x00"]
        seq += 1
        if n_bad % 8 == 0:  # the per-byte loop is the cost: a genuine command after every 8th bad frame
            c = _cmd(seq)
            expected[c.seq] = (np.float32(c.left_rad_s), np.float32(c.right_rad_s))
            batch.append(c.encode())
            last_genuine = seq
            n_good += 1
            seq += 1
        if len(batch) >= 3000 or n_bad == N_INPUTS:
            drain()
    assert f.rx_ok == n_good + 1, "a genuine command was lost after garbage"
    assert f.last_seq == _cmd(seq - 1).seq and n_bad % 8 == 0
    assert f.rx_errors() >= n_bad
    tally = Tally("parser base_driver firmware")
    tally.add("serial", n_bad + n_good, f.rx_errors(), n_good)
    tally.notes = (f"corrupt {f.rx_corrupt}, truncated {f.rx_truncated}, out of order {f.rx_out_of_order}, "
                   f"overflow {f.rx_overflow}")
    record_tally(tally)


def _fb_payload(seq: int) -> bytes:
    q = np.full(7, 0.001 * (seq % 1000))
    return ap.feedback(seq * 0.002, q, -q, ap.WamStatus.TRACKING)


@pytest.mark.slow
def test_wam_bridge_feedback_parser(record_tally: Any) -> None:
    from esther_arm_driver.backend import WamBridgeSettings
    from esther_arm_driver.wam_bridge import WamBridgeBackend

    rng = np.random.default_rng(13)

    def frame_of(q: int) -> bytes:
        return ap.encode(ap.FrameType.FEEDBACK, q, _fb_payload(q))

    def reframe(body: bytes) -> bytes:
        return ap.MAGIC + body + struct.pack("<I", __import__("zlib").crc32(body))

    g = Garbage(rng, frame_of, reframe, ap.MAX_PAYLOAD)
    be = WamBridgeBackend(WamBridgeSettings(), 500.0, lambda: 0.0)
    seq = 100
    be._receive(frame_of(seq - 1))
    assert be.feedback() is not None
    n_bad = n_good = 0
    batch: list[bytes] = []
    genuine = {_fb_payload(seq - 1)[8:-1]}  # joint angles and speeds of every genuine frame

    def drain() -> None:
        for part in _stream(batch, rng):
            be._receive(part)
            fb = be.feedback()
            assert fb is not None and be._last_rx_seq is not None
            # The feedback held is always a genuine frame's.
            assert fb.q.tobytes() + fb.qd.tobytes() in genuine
        batch.clear()

    while n_bad < N_INPUTS:
        k = n_bad % 10
        if k == 0:  # a valid frame carrying an unknown status
            bad = ap.encode(ap.FrameType.FEEDBACK, seq, _fb_payload(seq)[:-1] + bytes([200]))
        elif k == 1:  # a valid frame carrying NaN joint angles
            bad = ap.encode(ap.FrameType.FEEDBACK, seq, ap.feedback(0.0, np.full(7, np.nan), np.zeros(7),
                                                                   ap.WamStatus.TRACKING))
        else:
            bad = g.make(seq, frame_of(seq), frame_of(seq)[2:-4], seq - 1)
        n_bad += 1
        batch += [bad, frame_of(seq + 1)]
        # The genuine payloads of both slots: a frame cut short of its last CRC byte and followed by
        # another frame is whole again when that frame's first byte equals the lost one (1 in 256).
        genuine.add(_fb_payload(seq)[8:-1])
        genuine.add(_fb_payload(seq + 1)[8:-1])
        n_good += 1
        seq += 2
        if len(batch) >= 3000 or n_bad == N_INPUTS:
            drain()
    batch += [frame_of(seq), frame_of(seq + 1)]  # a truncated frame last may hold one back: flush
    drain()
    d = be.decoder
    counted = d.bad_crc + d.bad_frames + be.out_of_order + be.bad_payloads
    assert be._last_rx_seq == seq + 1
    tally = Tally("parser arm_driver WAM bridge")
    tally.add("tcp", n_bad + n_good, counted, n_good)
    tally.notes = (f"bad crc {d.bad_crc}, bad header {d.bad_frames}, out of order {be.out_of_order}, "
                   f"bad payload {be.bad_payloads}, gaps {be.seq_gaps}")
    record_tally(tally)
    # Noise without a magic is skipped, not counted as a frame; everything else is.
    assert counted >= n_bad - g.kinds.get("random", 0) - g.kinds.get("oversized", 0)
