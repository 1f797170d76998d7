"""Where the chair may go: the geofence, the court map (net, posts, fences) and live LiDAR obstacles.

Pure geometry on the chair's footprint as a circle. The planner drives straight lines; a line is
free up to the first point where the footprint would touch the map or an obstacle, and the chair
is only allowed to travel that far (it stops short; it does not plan around obstacles).
"""

from __future__ import annotations

import base64
import itertools
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from esther_shared import court
from esther_shared.config import ConfigError, read_mapping, validate


class Fence(BaseModel):
    """Allowed area for the chair's centre, world frame, m."""

    model_config = ConfigDict(extra="forbid")

    # Default: the robot's half of a doubles court plus the run-off (ITF recommends >= 6.4 m behind the
    # baseline and 3.66 m beside the doubles line), and never closer than 1 m to the net.
    x_min: float = -6.0
    x_max: float = court.NET_X_M - 1.0
    y_min: float = -(court.DOUBLES_HALF_WIDTH_M + 3.0)
    y_max: float = court.DOUBLES_HALF_WIDTH_M + 3.0


class CircleObstacle(BaseModel):
    model_config = ConfigDict(extra="forbid")
    x: float
    y: float
    r: float = Field(ge=0.0)


class SegmentObstacle(BaseModel):
    model_config = ConfigDict(extra="forbid")
    x1: float
    y1: float
    x2: float
    y2: float


def default_circles() -> list[CircleObstacle]:
    # Net posts: 0.914 m outside the doubles lines, ~0.1 m thick.
    return [CircleObstacle(x=court.NET_X_M, y=s * court.NET_POST_Y_M, r=0.1) for s in (-1.0, 1.0)]


def default_segments() -> list[SegmentObstacle]:
    return [SegmentObstacle(x1=court.NET_X_M, y1=-court.NET_POST_Y_M, x2=court.NET_X_M, y2=court.NET_POST_Y_M)]


class CourtMap(BaseModel):
    """The static map: a fence, circles and segments (a YAML file of this shape, or the defaults)."""

    model_config = ConfigDict(extra="forbid")

    fence: Fence = Field(default_factory=Fence)
    circles: list[CircleObstacle] = Field(default_factory=default_circles)
    segments: list[SegmentObstacle] = Field(default_factory=default_segments)


def load_court_map(path: Path) -> CourtMap:
    """A CourtMap file, or a hall map (``format: esther-hall-map``, the simulator's maps/*.yaml).

    Hall maps in the plane: every panel is a segment, every cylinder a disc, every box its
    rectangle's four sides; the fence stays the default (the hall's walls are obstacles anyway).
    """
    data = read_mapping(path)
    if data.get("format") != "esther-hall-map":
        return validate(CourtMap, data, str(path))
    try:
        segs = [SegmentObstacle(x1=float(p["a"][0]), y1=float(p["a"][1]), x2=float(p["b"][0]), y2=float(p["b"][1]))
                for p in data.get("panels") or ()]
        circles = [CircleObstacle(x=float(c["centre"][0]), y=float(c["centre"][1]), r=float(c["radius_m"]))
                   for c in data.get("cylinders") or ()]
        for b in data.get("boxes") or ():
            (x0, y0), (x1, y1) = b["min"][:2], b["max"][:2]
            corners = [(x0, y0), (x1, y0), (x1, y1), (x0, y1), (x0, y0)]
            segs += [SegmentObstacle(x1=a[0], y1=a[1], x2=c[0], y2=c[1]) for a, c in itertools.pairwise(corners)]
    except (KeyError, IndexError, TypeError, ValueError) as exc:
        raise ConfigError(str(path), "<hall map>", f"malformed entry: {exc!r}") from None
    return CourtMap(circles=circles, segments=segs)


def clamp_to_fence(x: float, y: float, fence: Fence, margin: float) -> tuple[float, float]:
    return (min(max(x, fence.x_min + margin), fence.x_max - margin),
            min(max(y, fence.y_min + margin), fence.y_max - margin))


def inside_fence(x: float, y: float, fence: Fence, margin: float = 0.0) -> bool:
    return (fence.x_min + margin <= x <= fence.x_max - margin) and (fence.y_min + margin <= y <= fence.y_max - margin)


def _clearance(px: np.ndarray, py: np.ndarray, cmap: CourtMap, points: np.ndarray) -> np.ndarray:
    """Distance from each sample point to the nearest map element or obstacle point."""
    d = np.full(px.shape, np.inf)
    for c in cmap.circles:
        d = np.minimum(d, np.hypot(px - c.x, py - c.y) - c.r)
    for s in cmap.segments:
        ax, ay, bx, by = s.x1, s.y1, s.x2, s.y2
        vx, vy = bx - ax, by - ay
        L2 = vx * vx + vy * vy
        tt = np.clip(((px - ax) * vx + (py - ay) * vy) / L2, 0.0, 1.0) if L2 > 0 else np.zeros_like(px)
        d = np.minimum(d, np.hypot(px - (ax + tt * vx), py - (ay + tt * vy)))
    if points.size:
        diff = np.hypot(px[:, None] - points[None, :, 0], py[:, None] - points[None, :, 1])
        d = np.minimum(d, diff.min(axis=1))
    return d


def free_distance(start: tuple[float, float], goal: tuple[float, float], radius: float, cmap: CourtMap,
                  points: np.ndarray, *, step_m: float = 0.05) -> float:
    """How far the footprint can travel from ``start`` toward ``goal`` before touching anything.

    A footprint that already touches something may still move away from it: only samples whose
    clearance is smaller than both ``radius`` and the clearance at the start block the way.
    """
    sx, sy = start
    dx, dy = goal[0] - sx, goal[1] - sy
    length = math.hypot(dx, dy)
    if length < 1e-9:
        return 0.0
    n = max(2, math.ceil(length / step_m) + 1)
    s = np.linspace(0.0, length, n)
    px, py = sx + s * dx / length, sy + s * dy / length
    d = _clearance(px, py, cmap, points)
    blocked = (d < radius) & (d < d[0] - 1e-6)
    if not blocked.any():
        return length
    first = int(np.argmax(blocked))
    return float(max(0.0, s[first] - step_m))


@dataclass
class ObstacleFilter:
    """LiDAR scans (sensor frame) to obstacle points on the court (world frame, x-y)."""

    mount_xyz: tuple[float, float, float]
    mount_yaw: float
    min_height_m: float
    max_height_m: float
    min_range_m: float
    max_range_m: float
    cell_m: float
    min_points_per_cell: int
    points: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))

    def update(self, pts_sensor: np.ndarray, pose: tuple[float, float, float]) -> np.ndarray:
        if pts_sensor.size == 0:
            self.points = np.zeros((0, 2))
            return self.points
        c, s = math.cos(self.mount_yaw), math.sin(self.mount_yaw)
        bx = self.mount_xyz[0] + c * pts_sensor[:, 0] - s * pts_sensor[:, 1]
        by = self.mount_xyz[1] + s * pts_sensor[:, 0] + c * pts_sensor[:, 1]
        bz = self.mount_xyz[2] + pts_sensor[:, 2]
        rng = np.hypot(bx, by)
        keep = (bz >= self.min_height_m) & (bz <= self.max_height_m) & (rng >= self.min_range_m) & (
            rng <= self.max_range_m)
        bx, by = bx[keep], by[keep]
        x, y, yaw = pose
        c, s = math.cos(yaw), math.sin(yaw)
        wx, wy = x + c * bx - s * by, y + s * bx + c * by
        if wx.size == 0:
            self.points = np.zeros((0, 2))
            return self.points
        # cells as one int64 key each (a 1D unique is ~10x cheaper than np.unique(axis=0) on rows)
        cx = np.floor(wx / self.cell_m).astype(np.int64)
        cy = np.floor(wy / self.cell_m).astype(np.int64)
        uniq, counts = np.unique((cx << 32) + (cy + (1 << 31)), return_counts=True)
        dense = uniq[counts >= self.min_points_per_cell]
        ux, uy = dense >> 32, (dense & 0xFFFFFFFF) - (1 << 31)
        self.points = (np.column_stack((ux, uy)).astype(float) + 0.5) * self.cell_m
        return self.points


def decode_scan(points_b64: str, count: int) -> np.ndarray:
    """LidarScan payload to an (n, 3) float array; ValueError if it does not hold ``count`` points."""
    raw = base64.b64decode(points_b64, validate=True)
    arr = np.frombuffer(raw, dtype="<f4")
    if arr.size != 3 * count:
        raise ValueError(f"scan holds {arr.size / 3:.1f} points, header says {count}")
    pts = arr.reshape(-1, 3)
    finite = np.isfinite(arr).reshape(-1, 3).all(axis=1)  # checked in float32: no copy when all are
    return (pts if finite.all() else pts[finite]).astype(float)
