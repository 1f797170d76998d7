"""The serial protocol: host (PyPI cobs/crc) and firmware (own implementation) agree; bad frames are counted."""

from __future__ import annotations

import struct

from bd_fakes import Rig, fw
from hypothesis import given
from hypothesis import strategies as st

from esther_base_driver import protocol as p
from esther_base_driver.link import LinkError, SerialLink, SerialLinkSettings


def test_crc_check_values() -> None:
    assert p.crc16(b"123456789") == 0x29B1
    assert fw.crc16(b"123456789") == 0x29B1


@given(st.binary(max_size=600))
def test_cobs_implementations_agree(data: bytes) -> None:
    from cobs import cobs

    enc = fw.cobs_encode(data)
    assert enc == cobs.encode(data)
    assert b"\x00" not in enc
    assert fw.cobs_decode(enc) == data


@given(st.binary(max_size=40))
def test_firmware_cobs_decode_never_crashes(data: bytes) -> None:
    out = fw.cobs_decode(data)
    assert out is None or isinstance(out, bytes)


def test_layouts_match() -> None:
    assert p.CMD_FMT == fw.CMD_FMT and p.STATUS_FMT == fw.STATUS_FMT
    assert p.CMD_LEN == fw.CMD_LEN == 14
    assert p.STATUS_LEN == fw.STATUS_LEN == 25


def status(seq: int, counts: int = 5) -> p.McuStatus:
    return p.McuStatus(seq, 1000, counts, -counts, p.McuMode.AUTONOMOUS, p.McuMode.AUTONOMOUS, 0, 3, 0)


def test_decoder_accepts_valid_and_counts_each_kind_of_bad_frame() -> None:
    d = p.StatusDecoder()
    good = status(1).encode()
    assert d.feed(good) == [status(1)]
    # corrupt: one flipped bit in the body
    bad = bytearray(status(2).encode())
    bad[5] ^= 0x10
    assert d.feed(bytes(bad)) == []
    assert d.counters.corrupt == 1
    # truncated: a valid CRC over a payload that is too short for its type
    short = struct.pack("<BH", p.T_STATUS, 3) + b"\x01\x02"
    assert d.feed(p.frame(short)) == []
    assert d.counters.truncated == 1
    # cut off mid-frame then the next frame: the broken one fails its CRC, the next one passes
    half = status(4).encode()[:10]
    assert d.feed(half + b"\x00" + status(5).encode()) == [status(5)]
    assert d.counters.corrupt == 2
    # out of order and duplicate
    assert d.feed(status(4).encode() + status(5).encode()) == []
    assert d.counters.out_of_order == 2
    # a gap is accepted and counted as lost
    assert d.feed(status(9).encode()) == [status(9)]
    assert d.counters.lost == 3 + 3  # 2..4 missing before 5, 6..8 before 9
    # line noise longer than any frame
    assert d.feed(b"\x55" * 200 + b"\x00" + status(10).encode()) == [status(10)]
    assert d.counters.overflow == 1
    # byte by byte works the same
    out = []
    for b in status(11).encode():
        out += d.feed(bytes([b]))
    assert out == [status(11)]


def test_sequence_wraps() -> None:
    assert p.seq_newer(0, 0xFFFF) and fw.seq_newer(0, 0xFFFF)
    assert not p.seq_newer(0xFFFF, 0) and not fw.seq_newer(5, 5)


def test_firmware_acts_only_on_valid_newer_frames() -> None:
    r = Rig()
    r.to_autonomous()
    r.host.inbox += p.WheelCommand(10, 2.0, 2.0, enable=True).encode()
    r.step()
    assert r.fw.wheel == [2.0, 2.0]
    bad = bytearray(p.WheelCommand(11, 9.0, 9.0, enable=True).encode())
    bad[3] = bad[3] ^ 0x10 or 0x10  # one corrupted byte, never a delimiter
    old = p.WheelCommand(9, 7.0, 7.0, enable=True).encode()
    dup = p.WheelCommand(10, 6.0, 6.0, enable=True).encode()
    short = p.frame(struct.pack("<BHf", p.T_WHEEL_CMD, 12, 5.0))
    nan = p.WheelCommand(13, float("nan"), 1.0, enable=True).encode()
    r.host.inbox += bytes(bad) + old + dup + short + nan + b"\x33" * 100 + b"\x00"
    r.step()
    assert r.fw.wheel == [2.0, 2.0]
    assert (r.fw.rx_corrupt, r.fw.rx_out_of_order, r.fw.rx_truncated, r.fw.rx_overflow) == (2, 2, 1, 1)
    # and the host sees the firmware's error count in the status frames
    d = p.StatusDecoder()
    st_ = d.feed(r.host.take())[-1]
    assert st_.rx_errors == 6 and st_.ack_seq == 10 and st_.mode == p.McuMode.AUTONOMOUS


def test_serial_link_over_loop_url_round_trips() -> None:
    link = SerialLink(SerialLinkSettings(port="loop://"))
    with link:
        link._write(status(1).encode() + status(2).encode())
        assert [m.seq for m in link.poll()] == [1, 2]


def test_serial_link_missing_device_is_a_link_error() -> None:
    link = SerialLink(SerialLinkSettings(port="/dev/does-not-exist-esther"))
    try:
        link.connect()
    except LinkError as exc:
        assert "does-not-exist" in str(exc)
    else:
        raise AssertionError("expected LinkError")
    try:
        link.poll()
    except LinkError:
        pass
    else:
        raise AssertionError("expected LinkError when not connected")
