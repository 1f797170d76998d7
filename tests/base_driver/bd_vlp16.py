"""VLP-16 data packets built from the documented format (VLP-16 user manual, single-return mode).

A packet's UDP payload is 1206 bytes: 12 data blocks of 100 bytes, each the flag 0xFFEE, the
azimuth (uint16 LE, 0.01 deg, of the block's first firing) and 32 channel records of (distance
uint16 LE in 2 mm, reflectivity uint8): two firing sequences of the 16 lasers; then the timestamp
(uint32 LE, microseconds past the hour, of the first firing of the first block) and the two
factory bytes (return mode 0x37 strongest, product 0x22 VLP-16). The lasers fire 2.304 us apart, a
firing sequence takes 55.296 us (a block 110.592 us), and the Puck turns clockwise seen from above.
"""

from __future__ import annotations

import math
import struct
from collections.abc import Callable

import numpy as np
from numpy.typing import NDArray

# Laser id -> elevation (deg) and vertical offset of the beam's origin (mm), from the manual's table.
ELEVATION_DEG = (-15, 1, -13, 3, -11, 5, -9, 7, -7, 9, -5, 11, -3, 13, -1, 15)
VERTICAL_OFFSET_MM = (11.2, -0.7, 9.7, -2.2, 8.1, -3.7, 6.6, -5.1, 5.1, -6.6, 3.7, -8.1, 2.2, -9.7, 0.7, -11.2)
FIRING_US = 2.304
SEQUENCE_US = 55.296
BLOCK_US = 2 * SEQUENCE_US
PACKET_US = 12 * BLOCK_US
HOUR_US = 3_600_000_000

# firing azimuths (deg, clockwise from +x) -> ranges (firings, 16) by laser id, m (0 or inf: no return)
Scene = Callable[[NDArray[np.float64]], NDArray[np.float64]]


def packet(block_az_deg: NDArray[np.float64], ranges_m: NDArray[np.float64], t_us: int, *,
           return_mode: int = 0x37, product: int = 0x22) -> bytes:
    """One data packet: 12 block azimuths, ranges (12, 2, 16) by laser id, timestamp."""
    out = bytearray()
    for b in range(12):
        out += b"\xff\xee" + struct.pack("<H", round(block_az_deg[b] * 100.0) % 36000)
        for k in range(2):
            for ch in range(16):
                r = ranges_m[b, k, ch]
                d = round(r / 0.002) if math.isfinite(r) and 0.0 < r < 131.0 else 0
                out += struct.pack("<HB", d, 100)
    out += struct.pack("<I", t_us % HOUR_US) + bytes((return_mode, product))
    assert len(out) == 1206
    return bytes(out)


class PuckStream:
    """Packets of a Puck turning at ``rate_hz`` over a static scene, from sensor time ``t0_us``."""

    def __init__(self, scene: Scene, *, rate_hz: float = 20.0, az0_deg: float = 0.0, t0_us: int = 0) -> None:
        self.scene = scene
        self.rate_hz = rate_hz
        self.az0_deg = az0_deg
        self.t0_us = t0_us
        self.k = 0

    @property
    def deg_per_us(self) -> float:
        return 360.0 * self.rate_hz * 1e-6

    def block_azimuths(self, k: int) -> NDArray[np.float64]:
        t_us = k * PACKET_US + BLOCK_US * np.arange(12)
        return np.mod(self.az0_deg + self.deg_per_us * t_us, 360.0)

    def sensor_time_s(self, k: int) -> float:
        """Sensor time (s, not wrapped at the hour) of packet ``k``'s first firing."""
        return (self.t0_us + k * PACKET_US) * 1e-6

    def next(self) -> tuple[float, bytes]:
        """(sensor time of its first firing, s; the packet)."""
        k = self.k
        self.k += 1
        az = self.block_azimuths(k)
        firing_az = (az[:, None] + self.deg_per_us * SEQUENCE_US * np.arange(2)[None, :]).reshape(-1)
        ranges = np.asarray(self.scene(np.mod(firing_az, 360.0)), dtype=float).reshape(12, 2, 16)
        return self.sensor_time_s(k), packet(az, ranges, round(self.t0_us + k * PACKET_US))

    def wrap_time_s(self, n: int) -> float:
        """Sensor time at which the azimuth passes 360 deg for the ``n``-th time (n = 1: the first)."""
        deg_to_go = (360.0 - self.az0_deg) % 360.0 + 360.0 * (n - 1)
        return self.t0_us * 1e-6 + deg_to_go / (360.0 * self.rate_hz)


def rings_scene(ranges_by_laser: tuple[float, ...]) -> Scene:
    """Every laser sees its own range all around (a set of concentric cylinders and cones)."""
    r = np.asarray(ranges_by_laser, dtype=float)

    def scene(az: NDArray[np.float64]) -> NDArray[np.float64]:
        return np.broadcast_to(r, (len(az), 16)).copy()

    return scene


def expected_point(r: float, laser: int, az_deg: float) -> tuple[float, float, float]:
    """A return in the sensor frame (x forward at azimuth 0, y left, z up) per the manual's geometry."""
    e = math.radians(ELEVATION_DEG[laser])
    a = math.radians(az_deg)
    return (r * math.cos(e) * math.cos(a), -r * math.cos(e) * math.sin(a),
            r * math.sin(e) + VERTICAL_OFFSET_MM[laser] * 1e-3)
