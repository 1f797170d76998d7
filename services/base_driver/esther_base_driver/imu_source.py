"""Where the base driver's IMU samples come from.

One ABC, two backends chosen by the ``type`` tag of ``imu.source`` in the settings (as the LiDAR's
in :mod:`esther_base_driver.lidar_source`):
- ``sim``: the simulated world's IMU on the bus (``keys.sim_chair_imu``, an :class:`ImuSample`);
- ``zed2``: the sensor module of a real ZED2 / ZED2i camera, read as a USB HID device through the
  Linux hidraw driver (no ZED SDK): its 400 Hz input reports, read without blocking from the node's
  scheduler, parsed, rotated into the chair's base frame and stamped on the host's clock.

Both hand the node the same :class:`ImuSample` on the node's scheduler: gyro (rad/s) and specific
force (m/s^2, +g on z at rest) in the chair's base frame (x forward, y left, z up), stamped on the
host (court) clock.
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import math
import os
import struct
from abc import ABC, abstractmethod
from collections import Counter, deque
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from types import TracebackType
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator

from esther_shared import schemas as s
from esther_shared.bus.core import Bus, Subscription
from esther_shared.clock import Clock
from esther_shared.keys import Keys
from esther_shared.scheduler import Scheduler, Timer


class ImuError(RuntimeError):
    """The IMU source cannot be used (no such device, no permission)."""


SampleHandler = Callable[[s.ImuSample], None]


class ImuSource(ABC):
    """Delivers samples to ``handler`` on the node's scheduler once connected. One node owns it."""

    kind: str = ""

    def __init__(self, handler: SampleHandler, clock: Clock) -> None:
        self.handler = handler
        self.clock = clock
        self.samples = 0
        self.dropped: Counter[str] = Counter()  # refused input by reason (short reports, ...)
        self.connected_at = -math.inf
        self.last_sample_rx = -math.inf
        self.last_error = ""

    @abstractmethod
    def connect(self) -> None:
        """Start receiving; ImuError if the source cannot be opened."""

    @abstractmethod
    def close(self) -> None:
        """Stop receiving and release the source; safe to call twice."""

    def _emit(self, sample: s.ImuSample) -> None:
        self.samples += 1
        self.last_sample_rx = self.clock.now()
        self.handler(sample)

    def silent_for(self, now: float) -> float:
        """Seconds without a sample since the later of the connection and the last one (0: never connected)."""
        since = max(self.connected_at, self.last_sample_rx)
        return 0.0 if since == -math.inf else max(0.0, now - since)

    def summary(self) -> str:
        dropped = ", ".join(f"{k} {v}" for k, v in sorted(self.dropped.items())) or "none"
        return f"imu {self.kind}: samples {self.samples}, dropped: {dropped}"

    def brief(self) -> str:
        """The summary for the node's health line (200 characters shared with the link and LiDAR)."""
        n = sum(self.dropped.values())
        return f"imu {self.kind}: {self.samples} samples" + (f", {n} dropped" if n else "")

    def __enter__(self) -> ImuSource:
        self.connect()
        return self

    def __exit__(self, et: type[BaseException] | None, ev: BaseException | None, tb: TracebackType | None) -> None:
        self.close()


# ---------------------------------------------------------------------------------------------
# The simulated world's IMU


class SimImuSettings(BaseModel):
    model_config = ConfigDict(extra="forbid")

    type: Literal["sim"] = "sim"


class SimImuSource(ImuSource):
    """``ImuSample`` messages from the bus, every one (each drives the filter's prediction)."""

    kind = "sim"

    def __init__(self, handler: SampleHandler, clock: Clock, bus: Bus, keys: Keys) -> None:
        super().__init__(handler, clock)
        self.bus = bus
        self.keys = keys
        self._sub: Subscription | None = None

    def connect(self) -> None:
        if self._sub is None:
            self._sub = self.bus.subscribe(self.keys.sim_chair_imu, self._on_msg)
            self.connected_at = self.clock.now()

    def close(self) -> None:
        sub, self._sub = self._sub, None
        if sub is not None:
            sub.close()

    def _on_msg(self, msg: s.ImuSample, key: str) -> None:
        self._emit(msg)


# ---------------------------------------------------------------------------------------------
# A ZED2 / ZED2i sensor module over USB HID (hidraw)
#
# The report's layout, ids and scales are those of Stereolabs' zed-open-capture (MIT):
# include/sensorcapture_def.hpp (the packed ``SensData``/``RawData`` struct, REP_ID_* report ids,
# ACC_SCALE, GYRO_SCALE, TS_SCALE), src/sensorcapture.cpp (the 0x01 report id of the ZED2 and ZED2i
# sensor modules, ``imu_not_valid == 1`` as invalid, the timestamp times TS_SCALE in ns, the
# stream-enable feature report and the ~1 s keep-alive ping) and include/defines.hpp (USB ids).
# The packed struct, little-endian (the host's on every Linux the camera runs on), starts:
#   u8 struct_id (= report id), u8 imu_not_valid, u64 timestamp, i16 gX gY gZ, i16 aX aY aZ,
# then frame sync, IMU temperature, magnetometer, motion flags, environment and camera temperatures
# (unused here), 62 bytes in all; the device sends it in 64-byte input reports.

STEREOLABS_VENDOR_ID = 0x2B03
# The sensor modules' own product ids (the cameras' video interfaces have others): ZED2, ZED2i.
ZED2_SENSOR_PRODUCT_IDS = {0xF781: "ZED2", 0xF881: "ZED2i"}
REPORT_ID_SENSOR_DATA = 0x01
REPORT_ID_REQUEST_SET = 0x21  # feature report: a command to the module's MCU
REPORT_ID_STREAM_STATUS = 0x32  # feature report: [id, 1] starts the stream, [id, 0] stops it
REQUEST_PING = 0xF2  # "the host is alive": without it the module stops streaming
SENSOR_DATA_BYTES = 62  # sizeof(SensData); a shorter read is not a whole report
READ_BYTES = 64  # one full-speed HID report; hidraw returns one report per read
_HEAD = struct.Struct("<BBQ6h")
GRAVITY_MPS2 = 9.8189  # Stereolabs' DEFAULT_GRAVITY, the accelerometer scale's g
ACCEL_MPS2_PER_LSB = GRAVITY_MPS2 * 8.0 / 32768.0  # +-8 g full scale
GYRO_DPS_PER_LSB = 1000.0 / 32768.0  # +-1000 deg/s full scale
TICK_S = 39062.5e-9  # the timestamp counts units of 39.0625 us (TS_SCALE ns)
# HIDIOCSFEATURE(2): _IOC(_IOC_READ | _IOC_WRITE, 'H', 0x06, 2) from linux/hidraw.h.
_HIDIOCSFEATURE_2 = (3 << 30) | (2 << 16) | (ord("H") << 8) | 0x06

_AXES = {"+x": (0, 1.0), "-x": (0, -1.0), "+y": (1, 1.0), "-y": (1, -1.0), "+z": (2, 1.0), "-z": (2, -1.0)}


@dataclass(frozen=True)
class Zed2Report:
    """One parsed sensor-data report, in the IMU's own axes."""

    ticks: int  # device timestamp, units of TICK_S
    gyro_rps: tuple[float, float, float]
    accel_mps2: tuple[float, float, float]


def parse_report(data: bytes) -> Zed2Report | str:
    """The report's IMU data, or why it is refused ('length', 'report_id', 'imu_not_valid')."""
    if len(data) < SENSOR_DATA_BYTES:
        return "length"
    rid, not_valid, ticks, gx, gy, gz, ax, ay, az = _HEAD.unpack_from(data, 0)
    if rid != REPORT_ID_SENSOR_DATA:
        return "report_id"
    if not_valid != 0:
        return "imu_not_valid"
    g = math.radians(GYRO_DPS_PER_LSB)
    return Zed2Report(ticks, (gx * g, gy * g, gz * g),
                      (ax * ACCEL_MPS2_PER_LSB, ay * ACCEL_MPS2_PER_LSB, az * ACCEL_MPS2_PER_LSB))


Vec3 = tuple[float, float, float]


def _unit(axis: str) -> Vec3:
    i, sign = _AXES[axis]
    return (sign if i == 0 else 0.0, sign if i == 1 else 0.0, sign if i == 2 else 0.0)


def mount_matrix(axes: tuple[str, str, str]) -> tuple[Vec3, Vec3, Vec3]:
    """Rows: the base frame's x, y, z as signed IMU axes (a rotation: each axis once, det +1)."""
    r0, r1, r2 = (_unit(a) for a in axes)
    det = (r0[0] * (r1[1] * r2[2] - r1[2] * r2[1]) - r0[1] * (r1[0] * r2[2] - r1[2] * r2[0])
           + r0[2] * (r1[0] * r2[1] - r1[1] * r2[0]))
    if abs(det - 1.0) > 1e-9:
        raise ValueError(f"mount_axes {axes} is not a rotation (each IMU axis once, right-handed)")
    return r0, r1, r2


def find_hidraw(class_dir: Path) -> Path | None:
    """The /dev node of the first hidraw device whose uevent names a ZED2/ZED2i sensor module."""
    for dev in sorted(class_dir.glob("hidraw*")):
        try:
            text = (dev / "device" / "uevent").read_text()
        except OSError:
            continue
        for line in text.splitlines():
            if not line.startswith("HID_ID="):
                continue
            parts = line[7:].split(":")  # bus:vendor:product, hex
            with contextlib.suppress(ValueError, IndexError):
                if int(parts[1], 16) == STEREOLABS_VENDOR_ID and int(parts[2], 16) in ZED2_SENSOR_PRODUCT_IDS:
                    return Path("/dev") / dev.name
    return None


def _dot(u: Vec3, v: Vec3) -> float:
    return u[0] * v[0] + u[1] * v[1] + u[2] * v[2]


class Zed2Settings(BaseModel):
    model_config = ConfigDict(extra="forbid")

    type: Literal["zed2"] = "zed2"
    # The sensor module's hidraw node. Unset: the first /sys/class/hidraw entry with Stereolabs'
    # vendor id and a ZED2/ZED2i sensor product id (the numbering changes with plug order; a udev
    # symlink is steadier on the chair).
    device_path: Path | None = None
    # Where the scan looks (tests point it at a fake tree).
    hidraw_class_dir: Path = Path("/sys/class/hidraw")
    # The node reads the device this often without blocking: one 400 Hz sample period, so a report
    # waits at most that long (its stamp comes from the device's clock, not the read).
    poll_period_ms: float = Field(default=2.5, gt=0.0, le=50.0)
    # The device's clock is mapped to the host's by the smallest (arrival - device time) over this
    # window: ~800 reports, some of which met no USB or scheduling delay; short enough that the
    # crystals' drift (tens of ppm: ~0.1 ms over 2 s) does not bias the minimum.
    clock_window_s: float = Field(default=2.0, gt=0.0)
    # The base frame's x, y, z (forward, left, up) as the IMU's signed axes. Default: the identity,
    # the module's axes taken as the chair's (x forward, y left, z up), as the simulated IMU is
    # mounted; not yet checked on the chair's camera (standing, the accelerometer must read +g on z;
    # turning left, the gyro's z is positive). Another mount gives its axes, e.g. ("+z", "-x", "-y").
    mount_axes: tuple[str, str, str] = ("+x", "+y", "+z")
    # A vanished device (unplugged, reset) is reopened after this, doubling up to the maximum: a
    # USB re-enumeration takes ~0.5-2 s; 5 s keeps a dead port from filling the log.
    reopen_min_s: float = Field(default=0.5, gt=0.0)
    reopen_max_s: float = Field(default=5.0, gt=0.0)
    # The module stops streaming when the host is silent: zed-open-capture pings every 400 reports.
    ping_period_s: float = Field(default=1.0, gt=0.0)

    @field_validator("mount_axes")
    @classmethod
    def _rotation(cls, v: tuple[str, str, str]) -> tuple[str, str, str]:
        for a in v:
            if a not in _AXES:
                raise ValueError(f"mount axis {a!r}: one of {sorted(_AXES)}")
        mount_matrix(v)
        return v


class DeviceClock:
    """Host time of a device's timestamps: the device time plus the smallest (arrival - device time)
    over a sliding window (transport only delays; the earliest arrivals met no delay). A device clock
    going back (a reset) starts the window afresh."""

    def __init__(self, window_s: float) -> None:
        self.window_s = window_s
        self._win: deque[tuple[float, float]] = deque()  # (arrival, offset), offsets increasing
        self._last = -math.inf
        self.resets = 0

    @property
    def offset(self) -> float | None:
        return self._win[0][1] if self._win else None

    def reset(self) -> None:
        self._win.clear()
        self._last = -math.inf

    def host_time(self, device_s: float, arrival: float) -> float:
        if device_s < self._last:
            self.resets += 1
            self._win.clear()
        self._last = device_s
        off = arrival - device_s
        win = self._win
        while win and win[-1][1] >= off:
            win.pop()
        win.append((arrival, off))
        while win[0][0] < arrival - self.window_s:
            win.popleft()
        return device_s + win[0][1]


class Zed2ImuSource(ImuSource):
    """A ZED2/ZED2i sensor module's hidraw node, read from the node's scheduler without blocking.

    Each read returns one input report; it is parsed (:func:`parse_report`; refused reports are
    counted in ``dropped`` by reason), rotated into the base frame (``mount_axes``) and stamped
    (:class:`DeviceClock`). A read error or end of file (the device gone: hidraw answers EIO or
    ENODEV once unplugged) closes it; it is reopened with back-off while the node runs on without it.
    """

    kind = "zed2"

    def __init__(self, settings: Zed2Settings, handler: SampleHandler, scheduler: Scheduler, clock: Clock,
                 log: Any = None) -> None:
        super().__init__(handler, clock)
        self.settings = settings
        self.scheduler = scheduler
        self.log = log
        self.rot = mount_matrix(settings.mount_axes)
        self.device_clock = DeviceClock(settings.clock_window_s)
        self.path: Path | None = settings.device_path
        self.reports = 0  # accepted
        self.disconnects = 0
        self.feature_errors = 0  # stream-enable / ping requests the device refused
        self._fd: int | None = None
        self._timer: Timer | None = None
        self._reopen: Timer | None = None
        self._backoff = settings.reopen_min_s
        self._last_ping = -math.inf
        self._closed = True

    @property
    def is_open(self) -> bool:
        return self._fd is not None

    def _open(self) -> None:
        st = self.settings
        path = st.device_path or find_hidraw(st.hidraw_class_dir)
        if path is None:
            raise ImuError(f"no ZED2/ZED2i sensor module found in {st.hidraw_class_dir} (vendor "
                           f"{STEREOLABS_VENDOR_ID:04x}, products "
                           + ", ".join(f"{p:04x}" for p in ZED2_SENSOR_PRODUCT_IDS) + "); set imu.source.device_path")
        self.path = path
        try:
            fd = os.open(path, os.O_RDWR | os.O_NONBLOCK | os.O_NOCTTY)
        except FileNotFoundError:
            raise ImuError(f"ZED2 IMU device {path} does not exist (camera unplugged?)") from None
        except OSError as exc:
            hint = " (install Stereolabs' udev rule for the sensor module)" if exc.errno == errno.EACCES else ""
            raise ImuError(f"cannot open the ZED2 IMU device {path}: {exc.strerror or exc}{hint}") from None
        self._fd = fd
        self.device_clock.reset()
        self._feature(bytes([REPORT_ID_STREAM_STATUS, 1]))
        self._last_ping = self.clock.now()

    def connect(self) -> None:
        if self._fd is not None:
            return
        self._open()
        self._closed = False
        self.connected_at = self.clock.now()
        self.last_error = ""
        if self._timer is None:
            self._timer = self.scheduler.call_every(self.settings.poll_period_ms / 1e3, self._poll_tick)

    def close(self) -> None:
        self._closed = True
        for t in (self._timer, self._reopen):
            if t is not None:
                t.cancel()
        self._timer = self._reopen = None
        self._close_fd(stop_stream=True)

    def _close_fd(self, stop_stream: bool = False) -> None:
        fd, self._fd = self._fd, None
        if fd is None:
            return
        if stop_stream:
            with contextlib.suppress(OSError):
                fcntl.ioctl(fd, _HIDIOCSFEATURE_2, bytes([REPORT_ID_STREAM_STATUS, 0]))
        with contextlib.suppress(OSError):
            os.close(fd)

    def _feature(self, report: bytes) -> None:
        """Send a 2-byte feature report; a refusal is counted (a pipe or pty in tests refuses them all)."""
        if self._fd is None:
            return
        try:
            fcntl.ioctl(self._fd, _HIDIOCSFEATURE_2, report)
        except OSError:
            self.feature_errors += 1

    def summary(self) -> str:
        state = "open" if self._fd is not None else "closed"
        return (f"{super().summary()}; reports {self.reports}, disconnects {self.disconnects} "
                f"({self.path or 'no device'} {state})")

    def _poll_tick(self) -> None:
        self.poll()

    def poll(self) -> int:
        """Read every report waiting (non-blocking) and deliver the samples. Reads done."""
        fd = self._fd
        if fd is None:
            return 0
        now = self.clock.now()
        if now - self._last_ping >= self.settings.ping_period_s:
            self._last_ping = now
            self._feature(bytes([REPORT_ID_REQUEST_SET, REQUEST_PING]))
        n = 0
        # Bounded: ~1 s of reports; a stalled node catches up over a few ticks, not in one.
        while n < 512:
            try:
                data = os.read(fd, READ_BYTES)
            except (BlockingIOError, InterruptedError):
                break
            except OSError as exc:
                self._lost(f"ZED2 IMU device {self.path}: {exc.strerror or exc}")
                break
            if not data:
                self._lost(f"ZED2 IMU device {self.path}: end of file (device gone)")
                break
            n += 1
            self.feed(data, now)
        return n

    def feed(self, data: bytes, arrival: float) -> None:
        """One input report read at ``arrival`` (host clock)."""
        rep = parse_report(data)
        if isinstance(rep, str):
            self.dropped[rep] += 1
            return
        self.reports += 1
        stamp = self.device_clock.host_time(rep.ticks * TICK_S, arrival)
        r = self.rot
        g, a = rep.gyro_rps, rep.accel_mps2
        gyro = (_dot(r[0], g), _dot(r[1], g), _dot(r[2], g))
        accel = (_dot(r[0], a), _dot(r[1], a), _dot(r[2], a))
        self._emit(s.ImuSample(stamp=stamp, gyro=gyro, accel=accel))

    def _lost(self, why: str) -> None:
        self.disconnects += 1
        self.last_error = why
        if self.log is not None:
            self.log.error("%s; reopening in %.1f s", why, self._backoff)
        self._close_fd()
        self._schedule_reopen()

    def _schedule_reopen(self) -> None:
        if self._closed:
            return
        delay = self._backoff
        self._backoff = min(self._backoff * 2.0, self.settings.reopen_max_s)
        self._reopen = self.scheduler.call_later(delay, self._try_reopen)

    def _try_reopen(self) -> None:
        self._reopen = None
        if self._closed or self._fd is not None:
            return
        try:
            self._open()
        except ImuError as exc:
            self.last_error = str(exc)
            self._schedule_reopen()
            return
        self._backoff = self.settings.reopen_min_s
        self.last_error = ""
        if self.log is not None:
            self.log.warning("ZED2 IMU device %s reopened", self.path)


ImuSourceSettings = SimImuSettings | Zed2Settings
