"""Map-based LiDAR localization: a scan registered to the hall's map, as an absolute pose.

The hall's static surfaces (walls, fences, the net, its posts, furniture) are vertical, so a
return from any of them projects to the floor plane onto the surface's footprint: a line segment
(panels, the sides of boxes) or a circle (posts). One revolution becomes a 2D point set in the
base frame at the reference time (deskewed with the filter's speed and yaw rate: each point's
firing time follows from its azimuth), and point-to-line ICP from the filter's predicted pose
finds the pose that lays the points on the map:

- association: each point to the nearest footprint whose height range holds the point's height,
  within a gate (wide for the first iteration, narrow after it: a person, a ball machine or a bag
  is far from every footprint and drops out);
- Gauss-Newton on the signed point-to-line (point-to-circle) distances, Huber weights;
- covariance: the inverse of the fit's Hessian scaled by its weighted residual variance, inflated
  for the correlation of neighbouring returns (a wall is one surface, not independent points) and
  floored by what the map itself is worth (a surveyed hall: millimetres);
- refusal: too few points near the map, too small a share of them, a large residual, or a
  direction the points do not constrain. A refused scan is counted with its reason, never fused.

Pure: no clock, no bus; the node passes the filter's pose and the scan's times.
"""

from __future__ import annotations

import math
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from numpy.typing import NDArray
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from esther_shared.config import ConfigError, read_mapping

F64 = NDArray[np.float64]


# ---------------------------------------------------------------------------------------------
# The map


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)


class MapPanel(_Strict):
    name: str
    kind: str
    a: tuple[float, float]
    b: tuple[float, float]
    bottom_m: tuple[float, float] = (0.0, 0.0)
    top_m: tuple[float, float]
    hit_probability: float = Field(default=1.0, ge=0.0, le=1.0)


class MapCylinder(_Strict):
    name: str
    kind: str
    centre: tuple[float, float]
    radius_m: float = Field(gt=0.0)
    bottom_m: float = 0.0
    top_m: float


class MapBox(_Strict):
    name: str
    kind: str
    min: tuple[float, float, float]
    max: tuple[float, float, float]


class HallMapFile(_Strict):
    """A hall map file (``format: esther-hall-map``, version 1: see maps/indoor-court.yaml)."""

    format: str = Field(pattern="^esther-hall-map$")
    version: int = Field(ge=1, le=1)
    name: str
    floor_z_m: float = 0.0
    panels: tuple[MapPanel, ...] = ()
    cylinders: tuple[MapCylinder, ...] = ()
    boxes: tuple[MapBox, ...] = ()


def packaged_map_path(name: str = "indoor-court") -> Path:
    """The base driver's own copy of a measured hall (esther_base_driver/maps/NAME.yaml)."""
    return Path(__file__).with_name("maps") / f"{name}.yaml"


def load_hall_map(path: Path) -> HallMapFile:
    data = read_mapping(path)
    try:
        return HallMapFile.model_validate(data)
    except ValidationError as exc:
        err = exc.errors(include_url=False)[0]
        loc = ".".join(str(p) for p in err.get("loc", ())) or "<map>"
        raise ConfigError(str(path), loc, err.get("msg", "invalid")) from None


@dataclass(frozen=True)
class Footprints:
    """The map in the floor plane: segments a -> b with a height range, circles with one."""

    seg_a: F64  # (S, 2)
    seg_b: F64
    seg_z: F64  # (S, 2): lowest bottom, highest top
    circ_c: F64  # (C, 2)
    circ_r: F64  # (C,)
    circ_z: F64  # (C, 2)
    floor_z_m: float = 0.0

    @classmethod
    def from_map(cls, hall: HallMapFile) -> Footprints:
        a: list[tuple[float, float]] = []
        b: list[tuple[float, float]] = []
        z: list[tuple[float, float]] = []
        for p in hall.panels:
            a.append(p.a)
            b.append(p.b)
            z.append((min(p.bottom_m), max(p.top_m)))
        for bx in hall.boxes:
            (x0, y0, z0), (x1, y1, z1) = bx.min, bx.max
            corners = [(x0, y0), (x1, y0), (x1, y1), (x0, y1)]
            for i in range(4):
                a.append(corners[i])
                b.append(corners[(i + 1) % 4])
                z.append((z0, z1))
        return cls(np.array(a, dtype=float).reshape(-1, 2), np.array(b, dtype=float).reshape(-1, 2),
                   np.array(z, dtype=float).reshape(-1, 2),
                   np.array([c.centre for c in hall.cylinders], dtype=float).reshape(-1, 2),
                   np.array([c.radius_m for c in hall.cylinders], dtype=float),
                   np.array([(c.bottom_m, c.top_m) for c in hall.cylinders], dtype=float).reshape(-1, 2),
                   hall.floor_z_m)


@dataclass(frozen=True)
class NearestGrid:
    """For each cell of the floor (``cell_m``), the footprint nearest its centre; per footprint its
    geometry as the association needs it (an anchor point, a normal and a length for segments, a
    radius for circles, a height range). Built once: association is then a lookup per point."""

    x0: float
    y0: float
    cell_m: float
    nearest: NDArray[np.intp]  # (nx, ny)
    is_segment: NDArray[np.bool_]
    anchor: F64  # (K, 2): a segment's start, a circle's centre
    normal: F64  # (K, 2): a segment's unit normal (the tangent is (-ny, nx))
    length: F64
    radius: F64
    z_lo: F64
    z_hi: F64
    table: F64 = field(init=False)  # (K, 9): anchor x, y, normal x, y, length, radius, z_lo, z_hi, is_segment
    any_circle: bool = field(init=False)

    def __post_init__(self) -> None:
        table = np.column_stack((self.anchor, self.normal, self.length, self.radius, self.z_lo, self.z_hi,
                                 self.is_segment.astype(float)))
        object.__setattr__(self, "table", np.ascontiguousarray(table))
        object.__setattr__(self, "any_circle", bool((~self.is_segment).any()))

    @classmethod
    def build(cls, fp: Footprints, *, cell_m: float = 0.1, margin_m: float = 2.0, height_slack_m: float = 0.1
              ) -> NearestGrid:
        ns, nc = len(fp.seg_a), len(fp.circ_c)
        if ns + nc == 0:
            raise ValueError("the map has no surfaces to localize against")
        e = fp.seg_b - fp.seg_a
        length = np.hypot(e[:, 0], e[:, 1])
        if (length <= 1e-9).any():
            raise ValueError("the map has a segment of zero length")
        tangent = e / length[:, None]
        normal = np.column_stack((tangent[:, 1], -tangent[:, 0]))
        pts = np.concatenate((fp.seg_a, fp.seg_b, fp.circ_c + fp.circ_r[:, None], fp.circ_c - fp.circ_r[:, None]))
        lo, hi = pts.min(axis=0) - margin_m, pts.max(axis=0) + margin_m
        shape = np.ceil((hi - lo) / cell_m).astype(int)
        cx = lo[0] + (np.arange(shape[0]) + 0.5) * cell_m
        cy = lo[1] + (np.arange(shape[1]) + 0.5) * cell_m
        X, Y = np.meshgrid(cx, cy, indexing="ij")
        best = np.full(X.shape, np.inf)
        nearest = np.zeros(X.shape, dtype=np.intp)
        for i in range(ns):
            dx, dy = X - fp.seg_a[i, 0], Y - fp.seg_a[i, 1]
            u = np.clip(dx * tangent[i, 0] + dy * tangent[i, 1], 0.0, length[i])
            d = np.hypot(dx - u * tangent[i, 0], dy - u * tangent[i, 1])
            closer = d < best
            best[closer], nearest[closer] = d[closer], i
        for j in range(nc):
            d = np.abs(np.hypot(X - fp.circ_c[j, 0], Y - fp.circ_c[j, 1]) - fp.circ_r[j])
            closer = d < best
            best[closer], nearest[closer] = d[closer], ns + j
        z = np.concatenate((fp.seg_z, fp.circ_z))
        return cls(float(lo[0]), float(lo[1]), cell_m, nearest,
                   np.concatenate((np.ones(ns, bool), np.zeros(nc, bool))),
                   np.concatenate((fp.seg_a, fp.circ_c)), np.concatenate((normal, np.zeros((nc, 2)))),
                   np.concatenate((length, np.zeros(nc))), np.concatenate((np.zeros(ns), fp.circ_r)),
                   z[:, 0] - height_slack_m, z[:, 1] + height_slack_m)


_GRIDS: dict[bytes, NearestGrid] = {}


def _grid_for(fp: Footprints) -> NearestGrid:
    """One grid per map geometry (a node restart, or a test's tenth node, does not rebuild it)."""
    key = b"".join(np.ascontiguousarray(a).tobytes() for a in
                   (fp.seg_a, fp.seg_b, fp.seg_z, fp.circ_c, fp.circ_r, fp.circ_z))
    grid = _GRIDS.get(key)
    if grid is None:
        if len(_GRIDS) >= 8:
            _GRIDS.clear()
        grid = _GRIDS[key] = NearestGrid.build(fp)
    return grid


# ---------------------------------------------------------------------------------------------
# Registration


@dataclass(frozen=True)
class MapLocParams:
    # Returns used: above the floor's returns (and the court's lines, kerbs, a ball at rest) and
    # outside the chair, the arm and the racket.
    min_height_m: float = 0.3
    min_range_m: float = 0.7
    max_range_m: float = 40.0
    # Points kept per scan (evenly over the revolution): ~6600 returns a scan; 1200 fix the pose to
    # a millimetre and cost a fifth.
    max_points: int = 1200
    iterations: int = 8
    # Association gate: the first iteration's admits the filter's worst plausible error, the later
    # ones' only what range noise and deskewing leave.
    gate_start_m: float = 0.5
    gate_end_m: float = 0.15
    huber_m: float = 0.05  # ~1.5 range-noise sigmas of a Puck (3 cm)
    # Refusal: fewer inliers, a smaller share of the usable points near the map, or a larger RMS.
    min_inliers: int = 150
    min_inlier_fraction: float = 0.5
    max_rms_m: float = 0.06
    # A direction the points constrain to worse than this (one wall seen) is not a fix.
    max_sigma_m: float = 0.05
    max_sigma_rad: float = 0.02
    # The Hessian's covariance (residual variance over the Hessian) is honest for independent range
    # noise: in the simulated hall its NEES averages 3.0 (3 degrees of freedom) over random poses
    # and speeds. Real returns off one surface share its errors (its flatness, the map's survey,
    # the deskew): the covariance is doubled and floored by what a surveyed map is worth.
    covariance_inflation: float = 2.0
    floor_sigma_m: float = 0.002
    floor_sigma_rad: float = 0.0005


@dataclass(frozen=True)
class PoseFix:
    t: float
    x: float
    y: float
    yaw: float
    covariance: F64  # (3, 3): x, y, yaw
    inliers: int
    inlier_fraction: float
    rms_m: float
    iterations: int


@dataclass(frozen=True)
class Refusal:
    reason: str
    detail: str = ""


@dataclass
class MapLocalizer:
    footprints: Footprints
    mount_xyz: tuple[float, float, float]
    mount_yaw: float
    params: MapLocParams = field(default_factory=MapLocParams)
    refused: Counter[str] = field(default_factory=Counter)
    fixes: int = 0
    grid: NearestGrid = field(init=False)

    def __post_init__(self) -> None:
        self.grid = _grid_for(self.footprints)

    def base_points(self, pts: F64, stamp: float, duration_s: float, t_ref: float, v: float,  # noqa: PLR0917
                    omega: float, times_s: F64 | None = None) -> tuple[F64, F64]:
        """Usable returns as (x, y) in the base frame at ``t_ref`` and their heights above the floor.

        A return's firing time is ``stamp + times_s`` when given; otherwise the sensor is taken to
        turn counter-clockwise from its +x axis (the simulated one): ``stamp + duration_s * azimuth /
        2 pi``. The base moved from there to ``t_ref`` at (v, omega).
        """
        p = self.params
        if pts.size == 0:
            return np.zeros((0, 2)), np.zeros(0)
        mx, my, mz = self.mount_xyz
        bz = mz + pts[:, 2] - self.footprints.floor_z_m
        rng2 = pts[:, 0] * pts[:, 0] + pts[:, 1] * pts[:, 1]  # about the sensor's axis
        keep = (bz >= p.min_height_m) & (rng2 >= p.min_range_m ** 2) & (rng2 <= p.max_range_m ** 2)
        idx = np.flatnonzero(keep)
        if len(idx) > p.max_points:
            idx = idx[np.linspace(0, len(idx) - 1, p.max_points).astype(np.intp)]
        sx, sy, bz = pts[idx, 0], pts[idx, 1], bz[idx]
        if times_s is None:
            rel = duration_s * np.mod(np.arctan2(sy, sx), 2.0 * math.pi) / (2.0 * math.pi)
        else:
            rel = times_s[idx]
        c, s = math.cos(self.mount_yaw), math.sin(self.mount_yaw)
        bx, by = mx + c * sx - s * sy, my + s * sx + c * sy
        # the base's pose at each firing time in the base frame at t_ref (unicycle, second order)
        dt = stamp + rel - t_ref
        th = omega * dt
        ox, oy = v * dt * np.cos(0.5 * th), v * dt * np.sin(0.5 * th)
        ct, st = np.cos(th), np.sin(th)
        return np.column_stack((ox + ct * bx - st * by, oy + st * bx + ct * by)), bz

    def _associate(self, wx: F64, wy: F64, z: F64, gate: float) -> tuple[F64, F64, F64, NDArray[np.bool_]]:
        """Signed residual and unit normal (x, y) of each world point to its nearest footprint, and
        which are in the gate (the footprint's height range must hold the point's height too)."""
        g = self.grid
        nxc, nyc = g.nearest.shape
        ix = ((wx - g.x0) * (1.0 / g.cell_m)).astype(np.intp)  # truncation: cells of points inside
        iy = ((wy - g.y0) * (1.0 / g.cell_m)).astype(np.intp)
        inside = (wx >= g.x0) & (ix < nxc) & (wy >= g.y0) & (iy < nyc)
        k = g.nearest.ravel()[np.clip(ix, 0, nxc - 1) * nyc + np.clip(iy, 0, nyc - 1)]
        ax, ay, nx, ny, length, radius, z_lo, z_hi, seg = g.table[k].T
        px, py = wx - ax, wy - ay
        r = nx * px + ny * py  # segments: signed distance to the line
        if g.any_circle:
            is_seg = seg > 0.5
            rho = np.maximum(np.hypot(px, py), 1e-9)
            r = np.where(is_seg, r, rho - radius)  # circles: distance to the rim, along the radius
            nx = np.where(is_seg, nx, px / rho)
            ny = np.where(is_seg, ny, py / rho)
        along = py * nx - px * ny  # along a segment (its tangent is (-ny, nx)); circles: 0
        over = np.maximum(0.0, np.maximum(-along, along - length)) * seg  # beyond a segment's end
        ok = inside & (r * r + over * over <= gate * gate) & (z >= z_lo) & (z <= z_hi)
        return r, nx, ny, ok

    def _normal_equations(self, r: F64, nx: F64, ny: F64, rx: F64, ry: F64) -> tuple[F64, F64, float, float]:
        """Huber-weighted Gauss-Newton terms of point-to-line residuals r(x, y, yaw): the Hessian
        J'WJ, the gradient J'Wr, sum(w r^2) and sum(w). J's rows: (nx, ny, n x (R q))."""
        hub = self.params.huber_m
        a = np.abs(r)
        wt = np.where(a <= hub, 1.0, hub / np.maximum(a, 1e-12))
        J = np.stack((nx, ny, ny * rx - nx * ry))
        Jw = J * wt
        return Jw @ J.T, Jw @ r, float(wt @ (r * r)), float(wt.sum())

    def register(self, pts: F64, stamp: float, duration_s: float, t_ref: float,  # noqa: PLR0917
                 pose: tuple[float, float, float], v: float, omega: float,
                 times_s: F64 | None = None) -> PoseFix | Refusal:
        """The base's pose at ``t_ref`` from one revolution (sensor frame), starting from ``pose``.

        ``times_s``: each point's firing time after ``stamp`` (a real Puck's, from its packets); None:
        from the azimuth (the simulated sensor's rule, see :meth:`base_points`).
        """
        out = self._register(pts, stamp, duration_s, t_ref, pose, v, omega, times_s)
        if isinstance(out, Refusal):
            self.refused[out.reason] += 1
        else:
            self.fixes += 1
        return out

    def _register(self, pts: F64, stamp: float, duration_s: float, t_ref: float,  # noqa: PLR0917
                  pose: tuple[float, float, float], v: float, omega: float,
                  times_s: F64 | None) -> PoseFix | Refusal:
        p = self.params
        q, z = self.base_points(pts, stamp, duration_s, t_ref, v, omega, times_s)
        if len(q) < p.min_inliers:
            return Refusal("too_few_points", f"{len(q)} usable returns")
        x, y, yaw = pose
        qx, qy = np.ascontiguousarray(q[:, 0]), np.ascontiguousarray(q[:, 1])
        its = max(2, p.iterations)
        converged = False
        for it in range(its):
            gate = p.gate_start_m if it == 0 else p.gate_end_m
            c, s = math.cos(yaw), math.sin(yaw)
            rx, ry = c * qx - s * qy, s * qx + c * qy
            r, nx, ny, ok = self._associate(rx + x, ry + y, z, gate)
            if int(ok.sum()) < p.min_inliers:
                return Refusal("no_match", f"{int(ok.sum())} returns within {gate:.2f} m of the map")
            H, g, wrr, wsum = self._normal_equations(r[ok], nx[ok], ny[ok], rx[ok], ry[ok])
            try:
                step = -np.linalg.solve(H + 1e-6 * np.trace(H) * np.eye(3), g)
            except np.linalg.LinAlgError:
                return Refusal("degenerate", "singular normal equations")
            x, y, yaw = x + float(step[0]), y + float(step[1]), yaw + float(step[2])
            if it >= 1 and abs(step[0]) < 3e-4 and abs(step[1]) < 3e-4 and abs(step[2]) < 5e-5:
                # converged: this iteration's fit (at the final gate, a fraction of a millimetre
                # from the solution) is the fit at the solution
                its, converged = it + 1, True
                break
        if not converged:
            c, s = math.cos(yaw), math.sin(yaw)
            rx, ry = c * qx - s * qy, s * qx + c * qy
            r, nx, ny, ok = self._associate(rx + x, ry + y, z, p.gate_end_m)
            H, _, wrr, wsum = self._normal_equations(r[ok], nx[ok], ny[ok], rx[ok], ry[ok])
        inl = int(ok.sum())
        frac = inl / len(q)
        if inl < p.min_inliers or frac < p.min_inlier_fraction:
            return Refusal("no_match", f"{inl} of {len(q)} returns on the map")
        rms = math.sqrt(wrr / wsum)
        if rms > p.max_rms_m:
            return Refusal("residual", f"rms {100 * rms:.1f} cm")
        evals, evecs = np.linalg.eigh(H)
        if evals[0] <= 1e-9 * max(evals[-1], 1e-12):
            return Refusal("degenerate", "the points do not constrain the pose")
        sigma2 = wrr / max(1.0, wsum - 3.0)
        cov = p.covariance_inflation * sigma2 * (evecs / evals) @ evecs.T
        if math.sqrt(max(cov[0, 0], cov[1, 1])) > p.max_sigma_m or math.sqrt(cov[2, 2]) > p.max_sigma_rad:
            return Refusal("degenerate", "a direction the points barely constrain")
        cov = cov + np.diag([p.floor_sigma_m ** 2, p.floor_sigma_m ** 2, p.floor_sigma_rad ** 2])
        yaw = math.remainder(yaw, 2.0 * math.pi)
        return PoseFix(t_ref, x, y, yaw, 0.5 * (cov + cov.T), inl, frac, rms, its)
