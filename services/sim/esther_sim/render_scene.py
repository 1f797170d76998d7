"""The static indoor tennis hall, ray-cast: court surface and ITF lines, net and posts, hall walls,
ceiling lights, clutter and the AprilTag calibration box.

Everything here is the part of a frame that does not move, so it is traced once per rig and
resolution (see ``render.StereoRenderer``). Values are display-referred BGR in 0..255 before the
rig's lighting and white balance. The net is a semi-transparent layer kept apart (alpha and
colour) so a ball behind it can be composited correctly.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

import numpy as np
from numpy.typing import NDArray

from esther_shared.court import (
    COURT_LENGTH_M,
    DOUBLES_HALF_WIDTH_M,
    NET_HEIGHT_CENTRE_M,
    NET_HEIGHT_POST_M,
    NET_POST_Y_M,
    NET_X_M,
    SERVICE_LINE_FROM_NET_M,
    SINGLES_HALF_WIDTH_M,
)
from esther_sim.render_box import CalibrationBox, box_albedo

F64 = NDArray[np.float64]
F32 = NDArray[np.float32]

# Hall lighting: many overhead fixtures, so mostly diffuse light with a weak downward key.
LIGHT_DIR = np.array([0.25, 0.15, 1.0]) / np.linalg.norm([0.25, 0.15, 1.0])
AMBIENT = 0.78
DIFFUSE = 0.25

LINE_M = 0.05  # ITF: lines 2.5-5 cm; baselines up to 10 cm
BASELINE_M = 0.10
POST_RADIUS_M = 0.05  # ITF: posts at most 15 cm across
NET_MESH_M = 0.045  # mesh small enough that a ball cannot pass
NET_CORD_M = 0.003
NET_TAPE_M = 0.06  # ITF: band 5-6.35 cm deep each side
NET_STRAP_M = 0.05  # ITF: centre strap up to 5 cm wide

OBJ_NONE, OBJ_GROUND, OBJ_WALL_BACK, OBJ_WALL_FRONT, OBJ_WALL_RIGHT, OBJ_WALL_LEFT, OBJ_CEILING = range(7)
OBJ_POST, OBJ_BOX = 7, 8
OBJ_CLUTTER = 16  # clutter item k has id OBJ_CLUTTER + k

# Reflectances, BGR 0..1. No scene colour may pass the orange-ball threshold (H 10-25, S, V >= 170).
COURT_BLUE = (0.55, 0.36, 0.18)
COURT_GREEN = (0.27, 0.45, 0.24)
LAB_FLOOR = (0.50, 0.53, 0.55)
LINE_WHITE = (0.90, 0.90, 0.90)


@dataclass(frozen=True)
class Clutter:
    """An axis-aligned box standing in the hall (bench, umpire's chair, basket, cooler...)."""

    lo: tuple[float, float, float]
    hi: tuple[float, float, float]
    bgr: tuple[float, float, float]  # reflectance 0..1


# The furniture of maps/indoor-court.yaml (the LiDAR's hall), plus smaller things a camera sees.
DEFAULT_CLUTTER: tuple[Clutter, ...] = (
    Clutter((11.4, 7.0, 0.0), (12.4, 7.8, 2.0), (0.18, 0.28, 0.18)),  # umpire's chair (dark green)
    Clutter((9.5, 7.6, 0.0), (11.0, 8.1, 0.5), (0.35, 0.40, 0.45)),  # players' bench (grey)
    Clutter((-4.52, -6.0, 0.0), (-4.48, 6.0, 1.0), (0.30, 0.22, 0.16)),  # spectator barrier (navy board)
    Clutter((20.5, 6.5, 0.0), (21.0, 7.0, 0.9), (0.55, 0.55, 0.55)),  # ball basket (grey mesh)
    Clutter((-5.9, 7.6, 0.0), (-5.5, 8.0, 1.1), (0.80, 0.70, 0.65)),  # water cooler (pale blue)
    Clutter((-6.2, -4.0, 0.0), (-5.6, 0.0, 0.9), (0.20, 0.20, 0.22)),  # folded chairs (black)
    Clutter((14.0, 8.4, 0.0), (14.8, 8.8, 0.35), (0.25, 0.18, 0.40)),  # kit bag (dark purple-red)
    Clutter((29.9, -2.0, 2.5), (30.17, 2.0, 4.0), (0.08, 0.08, 0.08)),  # scoreboard on the far wall
)


@dataclass(frozen=True)
class SceneOptions:
    """What the static scene contains; the defaults are ESTHER's indoor court."""

    surface: Literal["hard_court", "lab"] = "hard_court"
    lines: bool = True
    net: bool = True
    clutter: tuple[Clutter, ...] = DEFAULT_CLUTTER
    calibration_box: CalibrationBox | None = None
    # The hall of maps/indoor-court.yaml: 6.40 m behind each baseline, 3.66 m beside the doubles
    # lines (on the right the divider curtain, drawn as the wall), 8 m high.
    hall_lo: tuple[float, float, float] = (-6.4, -9.145, 0.0)
    hall_hi: tuple[float, float, float] = (COURT_LENGTH_M + 6.4, 9.145, 8.0)
    supersample: int = 4  # n x n samples on edges and on the calibration box (antialiasing)
    texture: float = 0.03  # amplitude of the court surface's fine grain


def _lines() -> list[tuple[float, float, float, float]]:
    """ITF court lines as (x0, x1, y0, y1) rectangles; a court's dimensions run to the lines' outer edges."""
    L, D, S = COURT_LENGTH_M, DOUBLES_HALF_WIDTH_M, SINGLES_HALF_WIDTH_M
    s_near, s_far = NET_X_M - SERVICE_LINE_FROM_NET_M, NET_X_M + SERVICE_LINE_FROM_NET_M
    h = LINE_M / 2
    return [
        (0.0, BASELINE_M, -D, D), (L - BASELINE_M, L, -D, D),  # baselines
        (0.0, L, D - LINE_M, D), (0.0, L, -D, -D + LINE_M),  # doubles sidelines
        (0.0, L, S - LINE_M, S), (0.0, L, -S, -S + LINE_M),  # singles sidelines
        (s_near, s_near + LINE_M, -S, S), (s_far - LINE_M, s_far, -S, S),  # service lines
        (s_near, s_far, -h, h),  # centre service line
        (BASELINE_M, BASELINE_M + 0.10, -h, h), (L - BASELINE_M - 0.10, L - BASELINE_M, -h, h),  # centre marks
    ]


COURT_LINES = _lines()


def net_height(y: F64) -> F64:
    """Top of the net across the court: 1.07 m at the posts, 0.914 m at the centre."""
    f = np.clip(np.abs(y) / NET_POST_Y_M, 0.0, 1.0)
    return NET_HEIGHT_CENTRE_M + (NET_HEIGHT_POST_M - NET_HEIGHT_CENTRE_M) * f


_GRAIN_TEX = np.random.default_rng(1234).uniform(-1.0, 1.0, (256, 256))


def _grain(x: F64, y: F64, cell: float) -> F64:
    """Deterministic value noise in [-1, 1] on a square grid of ``cell`` metres (bilinear; the
    pattern repeats every 256 cells)."""
    gx, gy = x / cell, y / cell
    ix, iy = np.floor(gx), np.floor(gy)
    fx, fy = gx - ix, gy - iy
    i0 = ix.astype(np.int64) & 255
    j0 = iy.astype(np.int64) & 255
    i1, j1 = (i0 + 1) & 255, (j0 + 1) & 255
    t = _GRAIN_TEX
    a = t[j0, i0] * (1 - fx) + t[j0, i1] * fx
    b = t[j1, i0] * (1 - fx) + t[j1, i1] * fx
    return np.asarray(a * (1 - fy) + b * fy)


def shade(n: F64) -> F64:
    return AMBIENT + DIFFUSE * np.clip(n @ LIGHT_DIR, 0.0, None)


def _near_sphere(o: F64, d: F64, centre: F64, radius: float) -> NDArray[np.bool_]:
    """Rays (unit ``d``, all from the one origin ``o[0]``) that pass within ``radius`` of ``centre``:
    a cheap pre-test before an exact intersection."""
    v = centre - o[0]
    b = d @ v
    return (float(v @ v) - b * b < radius * radius) & (b > -radius)


def _ray_aabb(o: F64, d: F64, lo: F64, hi: F64) -> tuple[F64, NDArray[np.int64]]:
    """Entry distance (inf when missed or inside) and the entry axis (0..2) of rays into a box."""
    t_all = np.full(len(d), np.inf)
    ax_all = np.zeros(len(d), dtype=np.int64)
    near = np.flatnonzero(_near_sphere(o, d, (lo + hi) / 2, float(np.linalg.norm(hi - lo)) / 2 + 1e-6))
    if len(near) == 0:
        return t_all, ax_all
    t_all[near], ax_all[near] = _slab(o[near], d[near], lo, hi)
    return t_all, ax_all


def _slab(o: F64, d: F64, lo: F64, hi: F64) -> tuple[F64, NDArray[np.int64]]:
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / d
        t0 = (lo - o) * inv
        t1 = (hi - o) * inv
    tn = np.minimum(t0, t1)
    tf = np.maximum(t0, t1)
    tn = np.where(np.isnan(tn), -np.inf, tn)
    tf = np.where(np.isnan(tf), np.inf, tf)
    axis = np.argmax(tn, axis=1)
    t_near = np.take_along_axis(tn, axis[:, None], axis=1)[:, 0]
    t_far = tf.min(axis=1)
    hit = (t_near <= t_far) & (t_near > 1e-6)
    return np.where(hit, t_near, np.inf), axis


def ray_zcyl(o: F64, d: F64, axis_xy: tuple[float, float], r: float, z_range: tuple[float, float]) -> tuple[F64, F64]:
    """Entry distance into a vertical cylinder's side (axis at ``axis_xy``, z0..z1), and the outward normal."""
    cx, cy = axis_xy
    z0, z1 = z_range
    t_all = np.full(len(d), np.inf)
    n_all = np.zeros((len(d), 3))
    centre = np.array([cx, cy, (z0 + z1) / 2])
    near = np.flatnonzero(_near_sphere(o, d, centre, float(np.hypot(r, (z1 - z0) / 2)) + 1e-6))
    if len(near):
        t_all[near], n_all[near] = _zcyl(o[near], d[near], axis_xy, r, z_range)
    return t_all, n_all


def _zcyl(o: F64, d: F64, axis_xy: tuple[float, float], r: float, z_range: tuple[float, float]) -> tuple[F64, F64]:
    cx, cy = axis_xy
    z0, z1 = z_range
    ox, oy = o[:, 0] - cx, o[:, 1] - cy
    a = d[:, 0] ** 2 + d[:, 1] ** 2
    b = 2 * (ox * d[:, 0] + oy * d[:, 1])
    c = ox**2 + oy**2 - r * r
    disc = b * b - 4 * a * c
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (-b - np.sqrt(np.maximum(disc, 0.0))) / (2 * a)
    z = o[:, 2] + t * d[:, 2]
    ok = (disc > 0) & (a > 1e-12) & (t > 1e-6) & (z >= z0) & (z <= z1)
    t = np.where(ok, t, np.inf)
    p = o + np.where(ok, t, 0.0)[:, None] * d
    n = np.stack([(p[:, 0] - cx) / r, (p[:, 1] - cy) / r, np.zeros(len(t))], axis=1)
    return t, n


@dataclass
class TraceResult:
    color: F32  # (N, 3) BGR 0..255, opaque surface (without the net layer)
    depth: F32  # (N,) distance along the ray to the opaque surface, m
    obj: NDArray[np.int32]  # (N,) object id
    net_alpha: F32  # (N,) coverage of the net layer in front of the surface (0 = none)
    net_depth: F32  # (N,)
    net_color: F32  # (N, 3)


@dataclass
class Scene:
    """Traces rays through the static hall. ``pixel_angle_rad`` sizes filtering of the net's mesh."""

    options: SceneOptions = field(default_factory=SceneOptions)

    def trace(self, o: F64, d: F64, pixel_angle_rad: float) -> TraceResult:
        opt = self.options
        n_rays = len(d)
        o2 = np.broadcast_to(np.asarray(o, dtype=float).reshape(1, 3), (n_rays, 3))
        t_best = np.full(n_rays, np.inf)
        obj = np.zeros(n_rays, dtype=np.int32)
        normal = np.zeros((n_rays, 3))
        aux = np.zeros(n_rays, dtype=np.int64)  # box face

        # Ground.
        with np.errstate(divide="ignore", invalid="ignore"):
            tg = np.where(d[:, 2] < -1e-9, -o2[:, 2] / d[:, 2], np.inf)
        sel = tg < t_best
        t_best[sel], obj[sel] = tg[sel], OBJ_GROUND
        normal[sel] = (0.0, 0.0, 1.0)

        # Hall walls and ceiling: where each ray leaves the hall's box.
        lo, hi = np.asarray(opt.hall_lo), np.asarray(opt.hall_hi)
        with np.errstate(divide="ignore", invalid="ignore"):
            tx = np.where(d[:, 0] > 0, (hi[0] - o2[:, 0]) / d[:, 0], (lo[0] - o2[:, 0]) / d[:, 0])
            ty = np.where(d[:, 1] > 0, (hi[1] - o2[:, 1]) / d[:, 1], (lo[1] - o2[:, 1]) / d[:, 1])
            tz = np.where(d[:, 2] > 0, (hi[2] - o2[:, 2]) / d[:, 2], np.inf)
        tx = np.where(np.isfinite(tx) & (tx > 0), tx, np.inf)
        ty = np.where(np.isfinite(ty) & (ty > 0), ty, np.inf)
        for tw, ids, nrm in (
            (tx, np.where(d[:, 0] > 0, OBJ_WALL_FRONT, OBJ_WALL_BACK), None),
            (ty, np.where(d[:, 1] > 0, OBJ_WALL_LEFT, OBJ_WALL_RIGHT), None),
            (tz, np.full(n_rays, OBJ_CEILING), (0.0, 0.0, -1.0)),
        ):
            sel = tw < t_best
            t_best[sel], obj[sel] = tw[sel], ids[sel]
            if nrm is not None:
                normal[sel] = nrm
        for wid, nrm in ((OBJ_WALL_FRONT, (-1.0, 0, 0)), (OBJ_WALL_BACK, (1.0, 0, 0)),
                         (OBJ_WALL_LEFT, (0, -1.0, 0)), (OBJ_WALL_RIGHT, (0, 1.0, 0))):
            normal[obj == wid] = nrm

        # Net posts.
        if opt.net:
            for py in (-NET_POST_Y_M, NET_POST_Y_M):
                tp, npost = ray_zcyl(o2, d, (NET_X_M, py), POST_RADIUS_M, (0.0, NET_HEIGHT_POST_M + 0.03))
                sel = tp < t_best
                t_best[sel], obj[sel], normal[sel] = tp[sel], OBJ_POST, npost[sel]

        # Clutter.
        for k, c in enumerate(opt.clutter):
            tc, axis = _ray_aabb(o2, d, np.asarray(c.lo), np.asarray(c.hi))
            sel = tc < t_best
            if sel.any():
                t_best[sel], obj[sel] = tc[sel], OBJ_CLUTTER + k
                nn = np.zeros((int(sel.sum()), 3))
                ax = axis[sel]
                nn[np.arange(len(ax)), ax] = -np.sign(d[sel, ax])
                normal[sel] = nn

        # The calibration box, traced in its own frame.
        box = opt.calibration_box
        if box is not None:
            R, t0 = box.pose.R, box.pose.t
            ob = (o2 - t0) @ R
            db = d @ R
            h = box.box_size_m / 2
            tb, axis = _ray_aabb(ob, db, np.array([-h, -h, 0.0]), np.array([h, h, 2 * h]))
            sel = tb < t_best
            if sel.any():
                t_best[sel], obj[sel] = tb[sel], OBJ_BOX
                ax = axis[sel]
                sgn = -np.sign(db[sel, ax])
                nb = np.zeros((int(sel.sum()), 3))
                nb[np.arange(len(ax)), ax] = sgn
                normal[sel] = nb @ R.T
                # face index: +x 0, +y 1, -x 2, -y 3, top 4
                face = np.where(ax == 2, 4, np.where(ax == 0, np.where(sgn > 0, 0, 2), np.where(sgn > 0, 1, 3)))
                aux[sel] = face

        hit = np.isfinite(t_best)
        t_safe = np.where(hit, t_best, 0.0)
        p = o2 + t_safe[:, None] * d
        refl = np.full((n_rays, 3), 0.5)
        lum = shade(normal)

        # Ground colour: court, lines, grain, pools of light under the fixtures.
        g = obj == OBJ_GROUND
        if g.any():
            x, y = p[g, 0], p[g, 1]
            if opt.surface == "hard_court":
                inside = (x >= 0) & (x <= COURT_LENGTH_M) & (np.abs(y) <= DOUBLES_HALF_WIDTH_M)
                col = np.where(inside[:, None], np.array(COURT_BLUE), np.array(COURT_GREEN))
                if opt.lines:
                    # Box-filtered over the pixel's footprint on the floor, so thin far lines stay whole.
                    dg = d[g]
                    dz = np.maximum(np.abs(dg[:, 2]), 1e-3)
                    fx = np.maximum(t_best[g] * pixel_angle_rad * np.sqrt(1 + (dg[:, 0] / dz) ** 2), 1e-5)
                    fy = np.maximum(t_best[g] * pixel_angle_rad * np.sqrt(1 + (dg[:, 1] / dz) ** 2), 1e-5)
                    cov = np.zeros(len(x))
                    for x0, x1, y0, y1 in COURT_LINES:
                        ox = np.clip(np.minimum(x + fx / 2, x1) - np.maximum(x - fx / 2, x0), 0, None) / fx
                        oy = np.clip(np.minimum(y + fy / 2, y1) - np.maximum(y - fy / 2, y0), 0, None) / fy
                        cov = np.maximum(cov, np.minimum(ox, 1.0) * np.minimum(oy, 1.0))
                    col = col * (1 - cov[:, None]) + np.array(LINE_WHITE) * cov[:, None]
            else:
                col = np.broadcast_to(np.array(LAB_FLOOR), (len(x), 3)).copy()
            grain = 1.0 + opt.texture * _grain(x, y, 0.02) + 0.5 * opt.texture * _grain(x, y, 0.37)
            pools = 1.0 + 0.05 * np.cos(2 * np.pi * x / 6.0) * np.cos(2 * np.pi * y / 6.0)
            refl[g] = col * (grain * pools)[:, None]

        # Walls: curtains at the ends, padded boards and painted walls at the sides; ceiling lights.
        for wid in (OBJ_WALL_BACK, OBJ_WALL_FRONT):
            m = obj == wid
            if m.any():
                folds = 0.85 + 0.15 * np.cos(2 * np.pi * p[m, 1] / 0.3)
                refl[m] = np.array([0.22, 0.32, 0.20]) * folds[:, None]
        for wid in (OBJ_WALL_LEFT, OBJ_WALL_RIGHT):
            m = obj == wid
            if m.any():
                z, x = p[m, 2], p[m, 0]
                panel = (np.floor(x / 4.0) % 2 == 0)[:, None]
                low = np.where(panel, np.array([0.42, 0.24, 0.14]), np.array([0.35, 0.22, 0.15]))
                refl[m] = np.where((z < 2.5)[:, None], low, np.array([0.68, 0.68, 0.66]))
        m = obj == OBJ_CEILING
        if m.any():
            x, y = p[m, 0], p[m, 1]
            lamp = (np.abs((x % 6.0) - 3.0) < 0.6) & (np.abs((y % 4.0) - 2.0) < 0.3)
            refl[m] = np.where(lamp[:, None], 1.25, 0.45)
            lum[m] = np.where(lamp, 0.8, lum[m])
        refl[obj == OBJ_POST] = (0.15, 0.28, 0.14)
        for k, item in enumerate(opt.clutter):
            refl[obj == OBJ_CLUTTER + k] = item.bgr
        if box is not None:
            m = obj == OBJ_BOX
            if m.any():
                pb = (p[m] - box.pose.t) @ box.pose.R
                face = aux[m]
                frames = box.face_frames()
                a = np.zeros(len(face))
                b = np.zeros(len(face))
                for f in range(4):
                    fm = face == f
                    centre, _, right = frames[f]
                    a[fm] = (pb[fm] - centre) @ right
                    b[fm] = pb[fm, 2] - centre[2]
                rv = box_albedo(box, np.where(face == 4, -1, face), a, b).astype(float)
                rv[face == 4] = 0.85
                refl[m] = rv[:, None]
        refl[~hit] = 0.0

        color = (255.0 * refl * lum[:, None]).astype(np.float32)
        depth = np.where(hit, t_best, 1e9).astype(np.float32)

        # The net: a semi-transparent layer in front of whatever lies behind it.
        net_alpha = np.zeros(n_rays, dtype=np.float32)
        net_depth = np.full(n_rays, 1e9, dtype=np.float32)
        net_color = np.zeros((n_rays, 3), dtype=np.float32)
        if opt.net:
            with np.errstate(divide="ignore", invalid="ignore"):
                tn = (NET_X_M - o2[:, 0]) / d[:, 0]
            yn = o2[:, 1] + tn * d[:, 1]
            zn = o2[:, 2] + tn * d[:, 2]
            top = net_height(yn)
            m = np.isfinite(tn) & (tn > 1e-6) & (tn < t_best) & (np.abs(yn) <= NET_POST_Y_M) & (zn >= 0) & (zn <= top)
            if m.any():
                tt, yy, zz, tp = tn[m], yn[m], zn[m], top[m]
                # The pixel's footprint on the net's plane, along y and z.
                dx = np.maximum(np.abs(d[m, 0]), 1e-3)
                fp_y = tt * pixel_angle_rad * np.sqrt(1 + (d[m, 1] / dx) ** 2)
                fp_z = tt * pixel_angle_rad * np.sqrt(1 + (d[m, 2] / dx) ** 2)
                cov = 1.0 - (1.0 - _cord_coverage(yy, fp_y)) * (1.0 - _cord_coverage(zz, fp_z))
                solid = (zz >= tp - NET_TAPE_M) | (np.abs(yy) <= NET_STRAP_M / 2)
                alpha = np.where(solid, 1.0, cov)
                col = np.where(solid[:, None], np.array(LINE_WHITE), np.array([0.08, 0.08, 0.08]))
                sh = shade(np.tile(np.array([-1.0, 0.0, 0.0]), (len(tt), 1)))
                net_alpha[m] = alpha
                net_depth[m] = tt
                net_color[m] = 255.0 * col * sh[:, None]
        return TraceResult(color, depth, obj, net_alpha, net_depth, net_color)


def _cord_coverage(s: F64, footprint: F64) -> F64:
    """Share of a box filter of width ``footprint`` centred at ``s`` covered by the net's cords
    (width NET_CORD_M every NET_MESH_M): exact box-filtered antialiasing of the mesh."""

    def integral(x: F64) -> F64:
        k = np.floor(x / NET_MESH_M)
        return k * NET_CORD_M + np.minimum(x - k * NET_MESH_M, NET_CORD_M)

    w = np.maximum(footprint, 1e-6)
    return np.clip((integral(s + w / 2) - integral(s - w / 2)) / w, 0.0, 1.0)
