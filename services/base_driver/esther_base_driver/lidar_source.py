"""Where the base driver's LiDAR revolutions come from.

One ABC, two backends chosen by the ``type`` tag of ``lidar.source`` in the settings (as the
microcontroller link in :mod:`esther_base_driver.link`):
- ``sim``: the simulated world's scans on the bus (``keys.sim_lidar``, a :class:`LidarScan`);
- ``velodyne``: a real Velodyne Puck (VLP-16): its UDP data packets, read without blocking from the
  node's scheduler, decoded by velodyne-decoder and assembled into whole revolutions at the
  azimuth wrap.

Both hand the node the same :class:`Scan`, on the node's scheduler: one revolution in the sensor
frame (x forward, y left, z up), its start time on the host's clock, its duration and, when the
source knows them, each point's firing time.
"""

from __future__ import annotations

import contextlib
import math
import socket
import struct
from abc import ABC, abstractmethod
from collections import Counter, deque
from collections.abc import Callable
from dataclasses import dataclass
from types import TracebackType
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray
from pydantic import BaseModel, ConfigDict, Field

from esther_base_driver.safety import decode_scan
from esther_shared import schemas as s
from esther_shared.bus.core import Bus, Subscription
from esther_shared.clock import Clock
from esther_shared.keys import Keys
from esther_shared.scheduler import Scheduler, Timer

F64 = NDArray[np.float64]


class LidarError(RuntimeError):
    """The LiDAR source cannot be used (the port is taken, the socket failed)."""


@dataclass(frozen=True)
class Scan:
    """One revolution. ``times_s``: each point's firing time after ``stamp`` (None: from its azimuth,
    the simulated sensor's rule: it turns counter-clockwise from +x, ``duration_s * azimuth / 2 pi``)."""

    points: F64  # (n, 3), sensor frame, m, firing order
    stamp: float  # start of the revolution, host (court) clock, s
    duration_s: float
    times_s: F64 | None = None

    @property
    def end(self) -> float:
        return self.stamp + self.duration_s


ScanHandler = Callable[[Scan], None]


class LidarSource(ABC):
    """Delivers revolutions to ``handler`` on the node's scheduler once connected. One node owns it."""

    kind: str = ""

    def __init__(self, handler: ScanHandler, clock: Clock) -> None:
        self.handler = handler
        self.clock = clock
        self.scans = 0
        self.dropped: Counter[str] = Counter()  # refused input by reason (malformed packets, ...)
        self.connected_at = -math.inf
        self.last_scan_rx = -math.inf

    @abstractmethod
    def connect(self) -> None:
        """Start receiving; LidarError if the source cannot be opened."""

    @abstractmethod
    def close(self) -> None:
        """Stop receiving and release the source; safe to call twice."""

    def _emit(self, scan: Scan) -> None:
        self.scans += 1
        self.last_scan_rx = self.clock.now()
        self.handler(scan)

    def silent_for(self, now: float) -> float:
        """Seconds without a scan since the later of the connection and the last scan (0: never connected)."""
        since = max(self.connected_at, self.last_scan_rx)
        return 0.0 if since == -math.inf else max(0.0, now - since)

    def summary(self) -> str:
        dropped = ", ".join(f"{k} {v}" for k, v in sorted(self.dropped.items())) or "none"
        return f"lidar {self.kind}: scans {self.scans}, dropped: {dropped}"

    def __enter__(self) -> LidarSource:
        self.connect()
        return self

    def __exit__(self, et: type[BaseException] | None, ev: BaseException | None, tb: TracebackType | None) -> None:
        self.close()


# ---------------------------------------------------------------------------------------------
# The simulated world's scans


class SimLidarSettings(BaseModel):
    model_config = ConfigDict(extra="forbid")

    type: Literal["sim"] = "sim"


class SimLidarSource(LidarSource):
    """``LidarScan`` messages from the bus (latest only: a scan the node has not taken yet is stale)."""

    kind = "sim"

    def __init__(self, handler: ScanHandler, clock: Clock, bus: Bus, keys: Keys, log: Any = None) -> None:
        super().__init__(handler, clock)
        self.bus = bus
        self.keys = keys
        self.log = log
        self._sub: Subscription | None = None

    def connect(self) -> None:
        if self._sub is None:
            self._sub = self.bus.subscribe(self.keys.sim_lidar, self._on_msg, latest_only=True)
            self.connected_at = self.clock.now()

    def close(self) -> None:
        sub, self._sub = self._sub, None
        if sub is not None:
            sub.close()

    def _on_msg(self, msg: s.LidarScan, key: str) -> None:
        try:
            pts = decode_scan(msg.points_b64, msg.count)
        except ValueError as exc:
            self.dropped["malformed"] += 1
            if self.log is not None:
                self.log.warning("lidar scan refused: %s", exc)
            return
        self._emit(Scan(pts, msg.stamp, msg.duration_s))


# ---------------------------------------------------------------------------------------------
# A Velodyne Puck (VLP-16) over UDP

PACKET_BYTES = 1206  # the data packet's UDP payload: 12 blocks of 100 bytes, timestamp, 2 factory bytes
BLOCKS = 12
BLOCK_BYTES = 100
BLOCK_FLAG = b"\xff\xee"
PRODUCT_VLP16 = 0x22
# Single-return modes: strongest (0x37), last (0x38). Dual (0x39) packs two returns of each firing
# into pairs of blocks; the assembly below expects one point per firing and refuses it.
RETURN_MODES = {0x37: "strongest", 0x38: "last"}
HOUR_US = 3_600_000_000
# A Puck turns at 300-1200 rpm: a revolution takes 50-200 ms. Anything outside (with margin) is a
# revolution cut short by lost packets or a sensor restart, not a turn.
MIN_REVOLUTION_S = 0.04
MAX_REVOLUTION_S = 0.25
# Points further apart in time than this (the packets of ~10 deg at 20 Hz lost) leave a sector out:
# the revolution is not delivered (map registration and obstacles expect the whole turn); one or two
# lost packets (1.3 ms each) are tolerated.
MAX_GAP_S = 0.01
# A revolution never holds more points than this (16 rings x ~1800 firings at 300 rpm): more means
# the azimuth never wraps (a stuck encoder), and the buffer is dropped rather than grown for ever.
MAX_POINTS = 60_000


class VelodyneSettings(BaseModel):
    model_config = ConfigDict(extra="forbid")

    type: Literal["velodyne"] = "velodyne"
    # Every interface: the Puck sends to the address set in its web page (often broadcast).
    host: str = "0.0.0.0"
    # The Puck's factory data port (its position/telemetry packets go to 8308). 0: any free port (tests).
    port: int = Field(default=2368, ge=0, le=65535)
    # The node reads the socket this often without blocking: ~4 of the 754 packets a second per read;
    # the arrival time of a packet is the read's time (the clock offset below takes the earliest).
    poll_period_ms: float = Field(default=5.0, gt=0.0, le=100.0)
    # Kernel buffer for the packets between two reads: 1 MiB holds ~1.1 s of packets (1206 B at
    # 754/s), a stalled node's worth; the default (~200 kB) holds a quarter of that.
    receive_buffer_bytes: int = Field(default=1 << 20, ge=65536)
    # The Puck's clock is mapped to the host's by the smallest (arrival - sensor time) seen over this
    # window: long enough to hold packets that met no queueing (there are ~1500 in 2 s), short enough
    # that the two crystals' drift (tens of ppm: ~0.1 ms over 2 s) does not bias the minimum.
    clock_window_s: float = Field(default=2.0, gt=0.0)


class PuckClock:
    """Host time of the Puck's packet stamps.

    The Puck stamps each packet with microseconds past the hour from its own clock (free-running, or
    set by a GPS's PPS). Transport only ever delays a packet, so the offset host - sensor is the
    smallest (arrival - sensor time) over a sliding window: the packets that met no queueing give it,
    and the window follows the drift between the two clocks. The hour wrap is unwrapped (a stamp
    more than half an hour below the last one starts a new hour); a sensor clock that jumps (a reboot,
    a GPS fix) moves the offset: a jump forward (offset smaller) is taken at once, a jump back within
    ``window_s``, as the minimum leaves the window. Arrival times are those of the node's reads: the
    minimum is set by the packets that arrived just before a read, at 754 packets a second one of
    every few reads.
    """

    def __init__(self, window_s: float) -> None:
        self.window_s = window_s
        self._last_us: int | None = None
        self._hours = 0
        self._win: deque[tuple[float, float]] = deque()  # (arrival, offset), offsets increasing

    @property
    def offset(self) -> float | None:
        return self._win[0][1] if self._win else None

    def host_time(self, t_us: int, arrival: float) -> float:
        hours = self._hours
        if self._last_us is not None:
            if t_us < self._last_us - HOUR_US // 2:
                hours = self._hours = self._hours + 1  # past the top of the hour
            elif t_us > self._last_us + HOUR_US // 2:
                hours -= 1  # a straggler from before the top of the hour: keep the last stamp
        if hours == self._hours:
            self._last_us = t_us
        sensor = t_us * 1e-6 + 3600.0 * hours
        off = arrival - sensor
        win = self._win
        while win and win[-1][1] >= off:
            win.pop()
        win.append((arrival, off))
        while win[0][0] < arrival - self.window_s:
            win.popleft()
        return sensor + win[0][1]


def check_packet(data: bytes) -> str:
    """Why a datagram is not a single-return VLP-16 data packet ('' if it is one)."""
    if len(data) != PACKET_BYTES:
        return "length"
    for b in range(BLOCKS):
        o = b * BLOCK_BYTES
        if data[o:o + 2] != BLOCK_FLAG:
            return "block_flag"
        if struct.unpack_from("<H", data, o + 2)[0] >= 36000:
            return "azimuth"
    if data[1205] != PRODUCT_VLP16:
        return "product"
    if data[1204] not in RETURN_MODES:
        return "return_mode"
    if struct.unpack_from("<I", data, 1200)[0] >= HOUR_US:
        return "timestamp"
    return ""


class VelodyneSource(LidarSource):
    """A Puck's data packets from a UDP socket, read from the node's scheduler without blocking.

    Each packet is checked (length, block flags, azimuths, product and return mode, timestamp;
    anything else is counted in ``dropped`` and ignored), stamped on the host's clock
    (:class:`PuckClock`) and decoded by velodyne-decoder into points with their firing times. The
    Puck turns clockwise seen from above: in the decoder's frame (x forward at azimuth 0, y left) a
    point's angle atan2(y, x) decreases with time, and a revolution ends where the azimuth
    (clockwise from +x) wraps past 360 deg. A revolution is stamped at its first wrap, lasts until
    the next (both interpolated between the firings either side) and carries every point's time.
    The partial revolution before the first wrap is not delivered.
    """

    kind = "velodyne"

    def __init__(self, settings: VelodyneSettings, handler: ScanHandler, scheduler: Scheduler, clock: Clock) -> None:
        super().__init__(handler, clock)
        self.settings = settings
        self.scheduler = scheduler
        self._sock: socket.socket | None = None
        self._timer: Timer | None = None
        self.packets = 0  # accepted
        self.last_packet_rx = -math.inf
        self.puck_clock = PuckClock(settings.clock_window_s)
        self.return_mode = ""
        self.last_error = ""
        self._decoder: Any = None
        self._vd: Any = None
        self._chunks: list[tuple[F64, F64]] = []
        self._count = 0
        self._rev_start: float | None = None
        self._last_az = -math.inf
        self._last_t = -math.inf
        self._broken = False

    @property
    def address(self) -> tuple[str, int]:
        """The bound address (the real port when ``port`` is 0)."""
        if self._sock is None:
            return self.settings.host, self.settings.port
        host, port = self._sock.getsockname()[:2]
        return str(host), int(port)

    def connect(self) -> None:
        if self._sock is not None:
            return
        import velodyne_decoder as vd

        st = self.settings
        self._vd = vd
        self._decoder = vd.ScanDecoder(vd.Config(model=vd.Model.VLP16))
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            with contextlib.suppress(OSError):  # the kernel caps it (net.core.rmem_max): best effort
                sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, st.receive_buffer_bytes)
            sock.bind((st.host, st.port))
            sock.setblocking(False)
        except OSError as exc:
            sock.close()
            raise LidarError(f"cannot receive the Puck's packets on UDP {st.host}:{st.port}: {exc.strerror or exc}"
                             + (" (another driver or a second base driver holds the port)"
                                if exc.errno == 98 else "")) from None
        self._sock = sock
        self.connected_at = self.clock.now()
        self._reset_revolution()
        self._timer = self.scheduler.call_every(st.poll_period_ms / 1e3, self._poll_tick)

    def close(self) -> None:
        timer, self._timer = self._timer, None
        if timer is not None:
            timer.cancel()
        sock, self._sock = self._sock, None
        if sock is not None:
            sock.close()

    def summary(self) -> str:
        host, port = self.address
        return f"{super().summary()}; packets {self.packets} on {host}:{port}"

    def _poll_tick(self) -> None:
        self.poll()

    def poll(self) -> int:
        """Read every packet waiting (non-blocking); deliver the revolutions completed. Packets read."""
        sock = self._sock
        if sock is None:
            return 0
        now = self.clock.now()
        n = 0
        # Bounded: a flood (another sender on the port) must not hold the node's loop for ever.
        while n < 4096:
            try:
                data = sock.recv(2048)
            except (BlockingIOError, InterruptedError):
                break
            except OSError as exc:
                self.dropped["socket_error"] += 1
                self.last_error = str(exc)
                break
            n += 1
            self.feed(data, now)
        return n

    def feed(self, data: bytes, arrival: float) -> None:
        """One datagram received at ``arrival`` (host clock)."""
        why = check_packet(data)
        if why:
            self.dropped[why] += 1
            return
        self.packets += 1
        self.last_packet_rx = arrival
        self.return_mode = RETURN_MODES[data[1204]]
        t0 = self.puck_clock.host_time(struct.unpack_from("<I", data, 1200)[0], arrival)
        vd = self._vd
        try:
            _, pts = self._decoder.decode(vd.PacketVector([vd.VelodynePacket(t0, data)]))
        except Exception:  # a packet the decoder cannot take must not stop the driver
            self.dropped["decode"] += 1
            return
        pts = np.asarray(pts)
        if len(pts) == 0:
            return  # nothing returned (open sky, or the sensor blinded): no azimuth to follow
        xyz = pts[:, :3].astype(np.float64)
        times = t0 + pts[:, 4].astype(np.float64)
        gap = float(times[0]) - self._last_t
        if gap > MAX_GAP_S:
            self._broken = True  # the revolution the gap falls in
            if gap > MIN_REVOLUTION_S:
                self._last_az = -math.inf  # a whole turn may have passed: no wrap is read across it
        az = np.mod(-np.arctan2(xyz[:, 1], xyz[:, 0]), 2.0 * math.pi)  # clockwise from +x
        prev_az = np.concatenate(([self._last_az], az[:-1]))
        prev_t = np.concatenate(([self._last_t], times[:-1]))
        cuts = np.flatnonzero(az < prev_az - math.pi)
        start = 0
        for i in cuts:
            frac = (2.0 * math.pi - prev_az[i]) / (az[i] + 2.0 * math.pi - prev_az[i])
            t_wrap = float(prev_t[i] + frac * (times[i] - prev_t[i]))
            self._add(xyz[start:i], times[start:i])
            self._finish(t_wrap)
            start = int(i)
        self._add(xyz[start:], times[start:])
        self._last_az, self._last_t = float(az[-1]), float(times[-1])

    def _reset_revolution(self) -> None:
        self._chunks = []
        self._count = 0
        self._rev_start = None
        self._last_az = -math.inf  # no wrap before the first point
        self._last_t = -math.inf
        self._broken = False

    def _add(self, xyz: F64, times: F64) -> None:
        if len(xyz) == 0:
            return
        if self._count + len(xyz) > MAX_POINTS:
            self.dropped["no_wrap"] += 1
            self._chunks, self._count, self._rev_start = [], 0, None
            return
        self._chunks.append((xyz, times))
        self._count += len(xyz)

    def _finish(self, t_wrap: float) -> None:
        start, chunks, broken = self._rev_start, self._chunks, self._broken
        self._rev_start, self._chunks, self._count, self._broken = t_wrap, [], 0, False
        if start is None or not chunks:
            return  # the partial revolution before the first wrap
        duration = t_wrap - start
        if broken or not MIN_REVOLUTION_S <= duration <= MAX_REVOLUTION_S:
            self.dropped["incomplete_scan"] += 1
            return
        xyz = np.concatenate([c[0] for c in chunks])
        times = np.concatenate([c[1] for c in chunks]) - start
        self._emit(Scan(xyz, start, duration, np.clip(times, 0.0, duration)))


LidarSourceSettings = SimLidarSettings | VelodyneSettings
