"""The IMU sources: a ZED2's sensor-data reports (built here from the documented layout, read by the
real backend from a pseudo-terminal standing in for its hidraw node) and the simulated world's IMU on
the bus, both as the node's ImuSample."""

from __future__ import annotations

import math
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from bd_zed2 import ACC_LSB, GYRO_LSB_DPS, TICK_S, FakeHidraw, report
from pydantic import ValidationError

from esther_base_driver.imu_source import (
    DeviceClock,
    ImuError,
    SimImuSource,
    Zed2ImuSource,
    Zed2Report,
    Zed2Settings,
    find_hidraw,
    parse_report,
)
from esther_shared import schemas as s
from esther_shared.clock import VirtualClock
from esther_shared.keys import Keys
from esther_shared.scheduler import VirtualScheduler
from esther_stack.harness import Harness

HOST_OFFSET_S = 500.0  # host clock - device clock
MIN_LATENCY_S = 0.0003
GYRO_Q = math.radians(GYRO_LSB_DPS)  # one gyro count, rad/s


class Zed:
    """A Zed2ImuSource on a virtual clock reading a FakeHidraw through its symlink."""

    def __init__(self, tmp: Path, **settings: object) -> None:
        self.dev = FakeHidraw(tmp / "zed2-imu")
        self.clock = VirtualClock()
        self.scheduler = VirtualScheduler(self.clock)
        self.got: list[s.ImuSample] = []
        self.src = Zed2ImuSource(Zed2Settings(device_path=self.dev.link, **settings),  # type: ignore[arg-type]
                                 self.got.append, self.scheduler, self.clock)
        self.src.connect()
        self.rng = np.random.default_rng(3)

    def send(self, data: bytes, arrival: float | None = None) -> None:
        """Write one report; the source reads it (at ``arrival`` on the host clock, if given)."""
        if arrival is not None:  # the source's own poll timer runs up to then (nothing to read yet)
            self.scheduler.run_until(max(self.clock.now(), arrival))
        before = self.src.reports + sum(self.src.dropped.values())
        self.dev.write(data)
        for _ in range(1000):  # a pty passes bytes on asynchronously: be patient on a busy machine
            self.src.poll()
            if self.src.reports + sum(self.src.dropped.values()) > before:
                return
            time.sleep(0.001)
        raise AssertionError("the report never arrived")

    def stream(self, n: int, t0_ticks: int = 1_000_000, gyro: tuple[float, float, float] = (0.0, 0.0, 0.0),
               accel: tuple[float, float, float] = (0.0, 0.0, 9.81), offset: float = HOST_OFFSET_S) -> list[float]:
        """``n`` reports at 400 Hz (every 64 ticks = 2.5 ms), each read after a random delay (every
        5th after the shortest). Device times, s."""
        times = []
        for i in range(n):
            ticks = t0_ticks + 64 * i
            lat = MIN_LATENCY_S if i % 5 == 0 else MIN_LATENCY_S + float(self.rng.uniform(0.0, 0.003))
            self.send(report(ticks, gyro, accel), ticks * TICK_S + offset + lat)
            times.append(ticks * TICK_S)
        return times

    def close(self) -> None:
        self.src.close()
        self.dev.close()


@pytest.fixture
def zed(tmp_path: Path) -> Iterator[Zed]:
    z = Zed(tmp_path)
    yield z
    z.close()


def test_report_layout_units_and_refusals() -> None:
    rep = parse_report(report(123_456, (1.0, -0.5, 0.25), (0.5, -1.0, 9.81)))
    assert isinstance(rep, Zed2Report)
    assert rep.ticks == 123_456
    # +-1000 deg/s and +-8 g over 16 bits: within half a count of the value encoded
    for got, want in zip(rep.gyro_rps, (1.0, -0.5, 0.25), strict=True):
        assert got == pytest.approx(want, abs=GYRO_Q / 2 + 1e-12)
    for got, want in zip(rep.accel_mps2, (0.5, -1.0, 9.81), strict=True):
        assert got == pytest.approx(want, abs=ACC_LSB / 2 + 1e-12)
    # near full scale (+-32767 counts); the bytes where the layout puts them: gX at 10, aX at 16
    data = report(0x0102030405060708, (math.radians(999.9), 0.0, 0.0), (0.0, 0.0, -(8 * 9.8189 - 0.01)))
    assert data[0] == 0x01 and data[1] == 0 and data[2:10] == bytes([8, 7, 6, 5, 4, 3, 2, 1])
    assert data[10:12] == (32765).to_bytes(2, "little", signed=True)
    assert data[20:22] == (-32764).to_bytes(2, "little", signed=True)  # aZ
    rep = parse_report(data)
    assert isinstance(rep, Zed2Report) and rep.ticks == 0x0102030405060708
    assert math.degrees(rep.gyro_rps[0]) == pytest.approx(32765 * 1000.0 / 32768.0, rel=1e-12)
    assert rep.accel_mps2[2] == pytest.approx(-32764 * 9.8189 * 8.0 / 32768.0, rel=1e-12)
    assert parse_report(report(0, (0, 0, 0), (0, 0, 0), length=61)) == "length"
    assert parse_report(report(0, (0, 0, 0), (0, 0, 0), length=62)) != "length"  # sizeof(SensData)
    assert parse_report(report(0, (0, 0, 0), (0, 0, 0), report_id=0x32)) == "report_id"
    assert parse_report(report(0, (0, 0, 0), (0, 0, 0), imu_not_valid=1)) == "imu_not_valid"


def test_samples_units_axes_and_stamps_through_the_device(tmp_path: Path) -> None:
    """The camera mounted with its x up, y right, z forward: the base frame's axes from its own."""
    z = Zed(tmp_path, mount_axes=("+z", "-y", "+x"))
    try:
        # in the IMU's axes: gravity (+g on the base's z) on its +x; a left turn (base +z) on its +x
        times = z.stream(800, gyro=(0.4, 0.0, -0.1), accel=(9.81, 0.3, 1.2))
    finally:
        z.close()
    assert z.src.dropped == {} and z.src.reports == 800 and len(z.got) == 800
    for m in z.got:
        assert isinstance(m, s.ImuSample)
        # base x = IMU z, base y = -IMU y, base z = IMU x
        assert m.gyro == pytest.approx((-0.1, 0.0, 0.4), abs=GYRO_Q / 2 + 1e-9)
        assert m.accel == pytest.approx((1.2, -0.3, 9.81), abs=ACC_LSB / 2 + 1e-9)
    # stamps: the device's clock on the host's, to the shortest delay (the only one it can know)
    off = HOST_OFFSET_S + MIN_LATENCY_S
    assert z.src.device_clock.offset == pytest.approx(off, abs=1e-6)
    stamps = np.array([m.stamp for m in z.got])
    assert np.all(np.diff(stamps) > 0)
    # after the first shortest delay (the 1st report) every stamp is its device time plus the offset
    assert np.abs(stamps - (np.array(times) + off)).max() < 1e-6
    assert np.diff(stamps) == pytest.approx(0.0025, abs=1e-9)  # 64 counts of 39.0625 us: 400 Hz


def test_bad_reports_are_counted_and_dropped(zed: Zed) -> None:
    zed.send(report(1000, (0, 0, 0), (0, 0, 9.81)))
    zed.send(report(1064, (0, 0, 0), (0, 0, 9.81), length=40))  # short
    zed.send(report(1128, (0, 0, 0), (0, 0, 9.81), report_id=0x02))  # another report
    zed.send(report(1192, (0, 0, 0), (0, 0, 9.81), imu_not_valid=1))  # flagged invalid
    zed.send(report(1256, (0, 0, 0), (0, 0, 9.81)))
    assert len(zed.got) == 2 and zed.src.reports == 2
    assert zed.src.dropped == {"length": 1, "report_id": 1, "imu_not_valid": 1}
    assert "dropped: imu_not_valid 1, length 1, report_id 1" in zed.src.summary()
    assert zed.src.brief() == "imu zed2: 2 samples, 3 dropped"
    assert zed.src.feature_errors >= 1  # a pty is no HID device: the stream request is refused, counted


def test_device_vanishes_and_comes_back(zed: Zed) -> None:
    zed.stream(10)
    zed.dev.unplug()  # the camera's USB lead pulled: end of file, and the node disappears
    assert zed.src.poll() == 0
    assert not zed.src.is_open and zed.src.disconnects == 1
    assert str(zed.dev.link) in zed.src.last_error and "device gone" in zed.src.last_error
    # reopened with back-off: tries 0.5, 1.5 and 3.5 s after (the delays doubling up to 5 s)
    t0 = zed.clock.now()
    zed.scheduler.run_until(t0 + 3.4)
    assert not zed.src.is_open and "does not exist" in zed.src.last_error  # no such device yet
    assert zed.src.silent_for(zed.clock.now()) > 3.0
    zed.dev.plug()
    zed.scheduler.run_until(t0 + 3.6)
    assert zed.src.is_open and zed.src.last_error == "" and zed.src.disconnects == 1
    n = len(zed.got)
    # the camera restarted its clock: the mapping starts afresh (nothing of the old offset is kept)
    zed.stream(10, t0_ticks=50, offset=600.0)
    assert len(zed.got) == n + 10 and zed.src.dropped == {}
    assert zed.got[-1].stamp == pytest.approx((50 + 64 * 9) * TICK_S + 600.0 + MIN_LATENCY_S, abs=1e-6)
    assert zed.src.silent_for(zed.clock.now()) < 0.01


def test_missing_device_is_a_clear_error(tmp_path: Path) -> None:
    clock = VirtualClock()
    path = tmp_path / "hidraw9"
    src = Zed2ImuSource(Zed2Settings(device_path=path), lambda m: None, VirtualScheduler(clock), clock)
    with pytest.raises(ImuError, match=rf"ZED2 IMU device {path} does not exist"):
        src.connect()
    # no path and nothing found by the scan: the error says where it looked and what for
    src = Zed2ImuSource(Zed2Settings(hidraw_class_dir=tmp_path), lambda m: None, VirtualScheduler(clock), clock)
    with pytest.raises(ImuError, match=rf"no ZED2/ZED2i sensor module found in {tmp_path} \(vendor 2b03"):
        src.connect()


def test_the_sensor_module_is_found_in_sysfs(tmp_path: Path) -> None:
    def dev(name: str, hid_id: str) -> None:
        d = tmp_path / name / "device"
        d.mkdir(parents=True)
        (d / "uevent").write_text(f"DRIVER=hid-generic\nHID_ID={hid_id}\nHID_NAME=x\n")

    dev("hidraw0", "0003:0000046D:0000C52B")  # a keyboard receiver
    dev("hidraw1", "0003:00002B03:0000F780")  # the ZED2's video interface, not its sensors
    assert find_hidraw(tmp_path) is None
    dev("hidraw2", "0003:00002B03:0000F881")  # a ZED2i's sensor module
    assert find_hidraw(tmp_path) == Path("/dev/hidraw2")


def test_mount_axes_must_be_a_rotation() -> None:
    with pytest.raises(ValidationError, match="not a rotation"):
        Zed2Settings(mount_axes=("+x", "+x", "+z"))
    with pytest.raises(ValidationError, match="not a rotation"):
        Zed2Settings(mount_axes=("+x", "+y", "-z"))  # a mirror
    with pytest.raises(ValidationError, match="mount axis"):
        Zed2Settings(mount_axes=("x", "+y", "+z"))
    assert Zed2Settings(mount_axes=("+z", "-x", "-y")).mount_axes == ("+z", "-x", "-y")


def test_device_clock_takes_the_earliest_arrival_and_restarts_on_a_reset() -> None:
    c = DeviceClock(window_s=2.0)
    rng = np.random.default_rng(2)
    for i in range(2000):
        t = 10.0 + i * 0.0025
        arrival = t + 100.0 + 0.0004 + float(rng.exponential(0.001))
        assert c.host_time(t, arrival) <= arrival + 1e-9
    assert c.offset == pytest.approx(100.0004, abs=5e-4)
    host = c.host_time(0.5, 200.0)  # the device's clock went back: a reset
    assert c.resets == 1 and host == pytest.approx(200.0) and c.offset == pytest.approx(199.5)


def test_contract_both_sources_deliver_the_same_sample(tmp_path: Path) -> None:
    """The simulated world's IMU and the ZED2's give the node the same ImuSample."""
    h = Harness(seed=1)
    keys = Keys()
    got: list[s.ImuSample] = []
    gyro, accel = (0.01, -0.02, 0.5), (0.3, 0.1, 9.81)
    with SimImuSource(got.append, h.clock, h.bus("driver"), keys) as sim:
        h.bus("world").publisher(keys.sim_chair_imu).put(s.ImuSample(stamp=0.5, gyro=gyro, accel=accel))
        h.run_for(0.01)
    z = Zed(tmp_path)
    try:
        z.send(report(12_800, gyro, accel), arrival=0.5)
    finally:
        z.close()
    assert len(got) == 1 and len(z.got) == 1 and sim.samples == 1 and z.src.samples == 1
    a, b = got[0], z.got[0]
    assert type(a) is type(b) is s.ImuSample
    assert len(a.gyro) == len(b.gyro) == 3 and len(a.accel) == len(b.accel) == 3
    assert b.gyro == pytest.approx(a.gyro, abs=GYRO_Q) and b.accel == pytest.approx(a.accel, abs=ACC_LSB)
    assert a.stamp == b.stamp == pytest.approx(0.5)
    assert sim.summary() == "imu sim: samples 1, dropped: none"
