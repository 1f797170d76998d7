"""LiDAR odometry: kiss-icp on each scan, turned into the base's displacement between two scans.

kiss-icp tracks the sensor; the base's displacement follows through the mount (T_b = M T_s M^-1).
Each point's time within the revolution is the source's (a real Puck's firing times) or comes from
its azimuth (the simulated sensor turns counter-clockwise from +x), so kiss-icp can deskew the scan;
the registered pose is then the scan's middle time.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


def _planar(x: float, y: float, z: float, yaw: float) -> np.ndarray:
    c, s = math.cos(yaw), math.sin(yaw)
    T = np.eye(4)
    T[:2, :2] = ((c, -s), (s, c))
    T[:3, 3] = (x, y, z)
    return T


@dataclass(frozen=True)
class Delta:
    t: float  # the scan's middle time, s
    dx: float  # base displacement in the previous scan's base frame, m
    dy: float
    dyaw: float


class LidarOdometry:
    def __init__(self, mount_xyz: tuple[float, float, float], mount_yaw: float, *, min_range_m: float = 0.7,
                 max_range_m: float = 40.0, voxel_m: float = 0.5) -> None:
        from kiss_icp.config import KISSConfig
        from kiss_icp.kiss_icp import KissICP

        cfg = KISSConfig()
        cfg.data.min_range = min_range_m
        cfg.data.max_range = max_range_m
        cfg.data.deskew = True
        cfg.mapping.voxel_size = voxel_m
        cfg.registration.max_num_threads = 1  # the node has its thread; the machine has two cores
        self._icp = KissICP(cfg)
        self._mount = _planar(*mount_xyz, mount_yaw)
        self._mount_inv = np.linalg.inv(self._mount)
        self._last_pose: np.ndarray | None = None
        self.scans = 0

    def register(self, points: np.ndarray, stamp: float, duration_s: float,
                 times_s: np.ndarray | None = None) -> Delta | None:
        """Register one revolution (sensor frame, firing order); the base's motion since the last one.

        ``times_s``: each point's firing time after ``stamp`` (a real Puck's); None: from its azimuth.
        """
        if points.shape[0] < 100:
            return None  # too few returns to register (a blinded or broken sensor)
        if times_s is None:
            frac = np.mod(np.arctan2(points[:, 1], points[:, 0]), 2.0 * math.pi) / (2.0 * math.pi)
        else:
            frac = np.asarray(times_s, dtype=np.float64) / max(duration_s, 1e-6)
        self._icp.register_frame(np.ascontiguousarray(points, dtype=np.float64), frac.astype(np.float64))
        pose = np.asarray(self._icp.last_pose)
        self.scans += 1
        prev, self._last_pose = self._last_pose, pose
        if prev is None:
            return None
        d_sensor = np.linalg.inv(prev) @ pose
        d_base = self._mount @ d_sensor @ self._mount_inv
        dyaw = math.atan2(d_base[1, 0], d_base[0, 0])
        return Delta(stamp + 0.5 * duration_s, float(d_base[0, 3]), float(d_base[1, 3]), dyaw)
