"""A ZED2 sensor module for the tests: its 64-byte sensor-data input reports built field by field
from the documented layout (zed-open-capture's include/sensorcapture_def.hpp, the packed SensData),
and a pseudo-terminal standing in for its hidraw node (one report per write, read back whole)."""

from __future__ import annotations

import contextlib
import math
import os
import select
import struct
import tty
from pathlib import Path

GRAVITY = 9.8189
ACC_LSB = GRAVITY * 8.0 / 32768.0  # m/s^2 per count
GYRO_LSB_DPS = 1000.0 / 32768.0  # deg/s per count
TICK_S = 39062.5e-9  # one timestamp count


def counts(value: float, lsb: float) -> int:
    return max(-32768, min(32767, round(value / lsb)))


def report(ticks: int, gyro_rps: tuple[float, float, float], accel_mps2: tuple[float, float, float], *,
           report_id: int = 0x01, imu_not_valid: int = 0, length: int = 64) -> bytes:
    """One input report, in the IMU's own axes; ``length`` < 62 gives a short one."""
    b = bytearray()
    b += struct.pack("<B", report_id)  # struct_id
    b += struct.pack("<B", imu_not_valid)
    b += struct.pack("<Q", ticks)  # timestamp, 39.0625 us counts
    for g in gyro_rps:  # gX gY gZ
        b += struct.pack("<h", counts(math.degrees(g), GYRO_LSB_DPS))
    for a in accel_mps2:  # aX aY aZ
        b += struct.pack("<h", counts(a, ACC_LSB))
    b += struct.pack("<B", 0)  # frame_sync
    b += struct.pack("<B", 0)  # sync_capabilities
    b += struct.pack("<I", 0)  # frame_sync_count
    b += struct.pack("<h", 2500)  # imu_temp, 0.01 degC
    b += struct.pack("<B", 0)  # mag_valid
    b += struct.pack("<hhh", 100, -200, 300)  # mX mY mZ
    b += struct.pack("<B", 0)  # camera_moving
    b += struct.pack("<I", 0)  # camera_moving_count
    b += struct.pack("<B", 0)  # camera_falling
    b += struct.pack("<I", 0)  # camera_falling_count
    b += struct.pack("<B", 0)  # env_valid
    b += struct.pack("<h", 2400)  # temp
    b += struct.pack("<I", 101325)  # press
    b += struct.pack("<I", 4000)  # humid
    b += struct.pack("<hh", 3000, 3100)  # temp_cam_left, temp_cam_right
    assert len(b) == 62
    b += bytes(64 - len(b))  # the rest of the 64-byte HID report
    return bytes(b[:length])


class FakeHidraw:
    """A pty whose slave is the "device", reached through a symlink that can be re-pointed (unplug
    and replug). Closing the master is the device vanishing: the reader's next read sees end of file."""

    def __init__(self, link: Path) -> None:
        self.link = link
        self.master: int | None = None
        self.slave: int | None = None
        self.plug()

    def plug(self) -> None:
        self.master, self.slave = os.openpty()
        tty.setraw(self.slave)  # bytes pass untouched (no line discipline)
        tmp = self.link.with_suffix(".new")
        with contextlib.suppress(FileNotFoundError):
            tmp.unlink()
        tmp.symlink_to(os.ttyname(self.slave))
        tmp.replace(self.link)

    def write(self, data: bytes) -> None:
        """Write one report and wait until the tty has passed it to the reader's side."""
        assert self.master is not None and self.slave is not None
        os.write(self.master, data)
        select.select([self.slave], [], [], 1.0)

    def unplug(self, remove_link: bool = True) -> None:
        for fd in (self.master, self.slave):
            if fd is not None:
                os.close(fd)
        self.master = self.slave = None
        if remove_link:
            with contextlib.suppress(FileNotFoundError):
                self.link.unlink()

    def close(self) -> None:
        self.unplug(remove_link=False)
