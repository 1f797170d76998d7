"""Rig calibration cores: the pose from an AprilTag box, and the noise model from a rail.

Pose: in each frame every tag36h11 tag is found by cv2.aruco (CORNER_REFINE_APRILTAG) and its pose
solved alone (SOLVEPNP_IPPE_SQUARE); each tag's pose and the box layout (the world corners of
every tag) give one estimate of the camera's pose. Estimates far from the median (a flipped IPPE
solution, a misread tag) are rejected, and one PnP over all inlier corners of all frames, started
from the robust estimate, gives the pose and its reprojection error.

Noise: detections of a ball moved along a known line at known times; the errors, in the
rectified camera's axes, binned by depth; a, b, c of sigma^2 = a D^2 + b D + c fitted per axis.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from esther_camera_rig.camera import Image
from esther_shared.config import ConfigError, read_mapping
from esther_shared.geometry import Pose, rotation_angle

F64 = NDArray[np.float64]


@dataclass(frozen=True)
class BoxLayout:
    tag_size_m: float
    corners_world: dict[int, F64]  # id -> (4, 3), cv2.aruco order: TL, TR, BR, BL facing the tag


def load_box_layout(path: Path | str) -> BoxLayout:
    """The box's tag corners in the world (YAML: ``tag_size_m``, ``corners_world: {id: 4 x [x, y, z]}``)."""
    p = Path(path)
    data = read_mapping(p)
    try:
        size = float(data["tag_size_m"])
    except KeyError:
        raise ConfigError(str(p), "tag_size_m", "missing") from None
    except (TypeError, ValueError):
        raise ConfigError(str(p), "tag_size_m", "not a number") from None
    if not (0.01 < size < 2.0):
        raise ConfigError(str(p), "tag_size_m", f"{size} m is not a tag size")
    raw = data.get("corners_world")
    if not isinstance(raw, dict) or not raw:
        raise ConfigError(str(p), "corners_world", "missing or empty")
    corners: dict[int, F64] = {}
    for k, v in raw.items():
        try:
            arr = np.asarray(v, dtype=float)
            tag = int(k)
        except (TypeError, ValueError):
            raise ConfigError(str(p), f"corners_world.{k}", "expected 4 corners of 3 numbers") from None
        if arr.shape != (4, 3) or not np.all(np.isfinite(arr)):
            raise ConfigError(str(p), f"corners_world.{k}", "expected 4 corners of 3 finite numbers")
        side = np.linalg.norm(arr[1] - arr[0])
        if abs(side - size) > 0.01 * size + 1e-4:
            raise ConfigError(str(p), f"corners_world.{k}", f"side {side:.4f} m does not match tag_size_m {size}")
        corners[tag] = arr
    return BoxLayout(size, corners)


def make_tag_detector() -> Any:
    params = cv2.aruco.DetectorParameters()
    params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_APRILTAG
    return cv2.aruco.ArucoDetector(cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_APRILTAG_36h11), params)


def detect_tags(detector: Any, image: Image) -> dict[int, F64]:
    gray = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY) if image.ndim == 3 else image
    corners, ids, _ = detector.detectMarkers(gray)
    out: dict[int, F64] = {}
    if ids is None:
        return out
    for c, i in zip(corners, ids.reshape(-1), strict=True):
        pts = np.asarray(c, dtype=float).reshape(4, 2)
        refined = refine_tag_corners(gray, pts)
        out[int(i)] = pts if refined is None else refined
    return out


def refine_tag_corners(gray: Image, corners: F64, step_px: float = 0.5, passes: int = 2) -> F64 | None:
    """Corners as intersections of the four outer edges, each a line through sub-pixel edge points.

    CORNER_REFINE_APRILTAG leaves corners ~0.5 px off OpenCV's pixel-centre convention (measured
    on rendered tags against their true projection), and corner detectors are biased on the
    blurred L-shaped corners of a tag. Each edge is sampled across at many points along it; the
    edge's position on a profile is where the step would have to be to hold the profile's area:
    ``t = b - integral_a^b (I - dark) / (light - dark)`` over a window ``[a, b]`` whose ends lie on
    the black border and on the white margin. A pixel integrates the light over its area, so this
    is exact for an antialiased step whatever its sub-pixel phase; the 50% crossing of the
    interpolated profile is not (up to ~0.08 px off, the same all along an edge that runs nearly
    along a pixel axis, as the tags' edges on the box's vertical faces do: no line fit averages it
    out, and it tilted the fitted edges by up to 0.2 px end to end). The first pass is centred on
    the detector's corners, the next on the previous pass's, so that the window's inner half lies
    on the one-cell black border and not on the data bits inside it.
    """
    g = np.asarray(gray, dtype=np.float32)
    start = np.asarray(corners, dtype=float).reshape(4, 2)
    sides = [float(np.linalg.norm(start[(k + 1) % 4] - start[k])) for k in range(4)]
    current = start
    for _ in range(max(1, passes)):
        nxt = _refine_pass(g, current, step_px)
        if nxt is None:
            return None
        current = nxt
    if np.max(np.linalg.norm(current - start, axis=1)) > max(2.0, np.mean(sides) / 16.0):
        return None  # the fit wandered: keep the detector's corners
    return current


def _refine_pass(g: NDArray[np.float32], corners: F64, step_px: float) -> F64 | None:
    sides = [float(np.linalg.norm(corners[(k + 1) % 4] - corners[k])) for k in range(4)]
    dt = 0.125  # px between samples across an edge
    lines = []
    for k in range(4):
        # The cell size across edge k (tag36h11: 6x6 data bits inside a one-cell black border) is
        # set by the two edges beside it: a tag seen obliquely has narrower cells one way.
        cell = (sides[(k + 1) % 4] + sides[(k + 3) % 4]) / 16.0
        if cell < 1.5:
            return None
        half = 0.6 * cell  # the area window: past the blurred step (~1 px) on either side
        offs = np.arange(-0.75 * cell, 0.75 * cell + 1e-9, dt, dtype=np.float32)
        c0, c1 = corners[k], corners[(k + 1) % 4]
        L = float(np.linalg.norm(c1 - c0))
        d = (c1 - c0) / L
        n = np.array([d[1], -d[0]])  # outward for cv2.aruco's clockwise corner order
        s = np.arange(0.15 * L, 0.85 * L, step_px)
        base = c0[None, :] + s[:, None] * d[None, :]
        pts = base[:, None, :] + offs[None, :, None] * n[None, None, :]
        prof = cv2.remap(g, pts[..., 0].astype(np.float32), pts[..., 1].astype(np.float32), cv2.INTER_LINEAR)
        inner = offs < -0.4 * cell
        outer = offs > 0.4 * cell
        # The edge's two levels, as medians over its whole length: robust to a sample that
        # reaches a white data bit or an occluder, and noise-free enough to normalise each profile.
        dark = float(np.median(prof[:, inner]))
        light = float(np.median(prof[:, outer]))
        if light - dark < 20.0:
            return None
        mid = (dark + light) / 2.0
        win = np.abs(offs) <= half + 1e-6
        w = offs[win]
        f = np.clip((prof[:, win] - dark) / (light - dark), -0.5, 1.5)
        area = (f[:, 1:] + f[:, :-1]).sum(axis=1) * (dt / 2.0)  # trapezoids
        t = float(w[-1]) - area
        # A row shows this edge if it is dark inside and light outside and its step lies well
        # inside the window (else the window does not cover the whole blurred step).
        ok = ((prof[:, inner].mean(axis=1) < mid) & (prof[:, outer].mean(axis=1) > mid)
              & (np.abs(t) < half - 0.5))
        if ok.sum() < 4:
            return None
        found = base[ok] + t[ok, None] * n[None, :]
        line = cv2.fitLine(found.astype(np.float32), cv2.DIST_L2, 0, 0.01, 0.01).reshape(4)
        lines.append(line)
    out = np.zeros((4, 2))
    for k in range(4):
        # Corner k lies on edge k-1 (ending at it) and edge k (starting from it).
        (vx1, vy1, x1, y1), (vx2, vy2, x2, y2) = lines[k - 1], lines[k]
        A = np.array([[vx1, -vx2], [vy1, -vy2]], dtype=float)
        if abs(np.linalg.det(A)) < 1e-6:
            return None
        u = np.linalg.solve(A, np.array([x2 - x1, y2 - y1], dtype=float))
        out[k] = (x1 + u[0] * vx1, y1 + u[0] * vy1)
    return out


def _kabsch(src: F64, dst: F64) -> Pose:
    """The rigid transform taking points ``src`` (n, 3) onto ``dst``: dst = R src + t."""
    cs, cd = src.mean(axis=0), dst.mean(axis=0)
    H = (src - cs).T @ (dst - cd)
    U, _, Vt = np.linalg.svd(H)
    d = np.sign(np.linalg.det(Vt.T @ U.T))
    R = Vt.T @ np.diag([1.0, 1.0, d]) @ U.T
    return Pose(R, cd - R @ cs)


def _pose_from_pnp(rvec: Any, tvec: Any) -> Pose:
    """Camera pose in the frame of the PnP's object points (PnP gives object -> camera)."""
    R, _ = cv2.Rodrigues(np.asarray(rvec, dtype=float))
    return Pose(np.asarray(R, dtype=float), np.asarray(tvec, dtype=float).reshape(3)).inverse()


def _mean_rotation(Rs: list[F64]) -> F64:
    M = np.sum(Rs, axis=0)
    U, _, Vt = np.linalg.svd(M)
    d = np.sign(np.linalg.det(U @ Vt))
    return U @ np.diag([1.0, 1.0, d]) @ Vt


@dataclass
class RigPoseResult:
    pose: Pose  # left camera optical frame in the world
    reprojection_error_px: float  # rms over every inlier corner
    tags_used: int  # distinct tag ids among the inliers
    observations: int  # (frame, tag) pairs used
    rejected: int  # (frame, tag) pairs rejected as outliers
    frames_used: int


def solve_rig_pose(frames: list[dict[int, F64]], box: BoxLayout, K: F64, dist: F64, *,
                   max_position_dev_m: float = 0.05, max_angle_dev_deg: float = 1.0) -> RigPoseResult:
    """The camera's pose from tag detections over several frames of a static camera."""
    s = box.tag_size_m / 2.0
    model = np.array([[-s, s, 0.0], [s, s, 0.0], [s, -s, 0.0], [-s, -s, 0.0]])  # IPPE_SQUARE order
    world_from_tag = {i: _kabsch(model, c) for i, c in box.corners_world.items()}
    estimates: list[tuple[int, int, Pose]] = []
    for f, tags in enumerate(frames):
        for i, px in tags.items():
            if i not in world_from_tag:
                continue
            ok, rvec, tvec = cv2.solvePnP(model, px.reshape(4, 1, 2), K, dist, flags=cv2.SOLVEPNP_IPPE_SQUARE)
            if not ok:
                continue
            estimates.append((f, i, world_from_tag[i] @ _pose_from_pnp(rvec, tvec)))
    if len(estimates) < 2:
        raise ValueError(f"only {len(estimates)} tag observations of the box: is it in view?")
    pos = np.array([e[2].t for e in estimates])
    med = np.median(pos, axis=0)
    dev = np.linalg.norm(pos - med, axis=1)
    # Position gate: the larger of the fixed tolerance and 3 MADs (far rigs see noisier tags).
    gate = max(max_position_dev_m, 3.0 * 1.4826 * float(np.median(dev)))
    keep = [e for e, d in zip(estimates, dev, strict=True) if d <= gate]
    if not keep:
        raise ValueError("every tag observation disagrees with the others")
    R0 = _mean_rotation([e[2].R for e in keep])
    keep = [e for e in keep if math.degrees(rotation_angle(e[2].R.T @ R0)) <= max(max_angle_dev_deg, 3.0)]
    if not keep:
        raise ValueError("tag orientations disagree")
    R0 = _mean_rotation([e[2].R for e in keep])
    t0 = np.mean([e[2].t for e in keep], axis=0)
    obj = np.concatenate([box.corners_world[i] for _, i, _ in keep])
    img = np.concatenate([frames[f][i] for f, i, _ in keep])
    init = Pose(R0, t0).inverse()  # world -> camera
    rvec0, _ = cv2.Rodrigues(init.R)
    ok, rvec, tvec = cv2.solvePnP(obj.reshape(-1, 1, 3), img.reshape(-1, 1, 2), K, dist, rvec0.copy(),
                                  init.t.reshape(3, 1).copy(), useExtrinsicGuess=True, flags=cv2.SOLVEPNP_ITERATIVE)
    if not ok:
        raise ValueError("the joint PnP over every tag failed")
    rvec, tvec = cv2.solvePnPRefineLM(obj.reshape(-1, 1, 3), img.reshape(-1, 1, 2), K, dist, rvec, tvec)
    proj, _ = cv2.projectPoints(obj.reshape(-1, 1, 3), rvec, tvec, K, dist)
    rms = float(np.sqrt(np.mean(np.sum((proj.reshape(-1, 2) - img) ** 2, axis=1))))
    return RigPoseResult(_pose_from_pnp(rvec, tvec), rms, len({i for _, i, _ in keep}), len(keep),
                         len(estimates) - len(keep), len({f for f, _, _ in keep}))


# ---------------------------------------------------------------------------------------------
# Noise model from a rail


@dataclass(frozen=True)
class RailLine:
    """A ball moved along the line a -> b; ``schedule`` rows (t s, distance from a m), interpolated."""

    a: F64
    b: F64
    schedule: F64  # (n, 2)

    def position(self, t: float) -> F64 | None:
        ts, ss = self.schedule[:, 0], self.schedule[:, 1]
        if t < ts[0] or t > ts[-1]:
            return None
        s = float(np.interp(t, ts, ss))
        u = (self.b - self.a) / np.linalg.norm(self.b - self.a)
        return self.a + s * u


def load_rail(path: Path | str) -> RailLine:
    """YAML: ``a: [x, y, z]``, ``b: [x, y, z]`` (m, world) and ``schedule: [[t, s], ...]``."""
    p = Path(path)
    data = read_mapping(p)
    out = {}
    for k, shape in (("a", (3,)), ("b", (3,)), ("schedule", None)):
        try:
            arr = np.asarray(data[k], dtype=float)
        except KeyError:
            raise ConfigError(str(p), k, "missing") from None
        except (TypeError, ValueError):
            raise ConfigError(str(p), k, "not numbers") from None
        if (shape is not None and arr.shape != shape) or not np.all(np.isfinite(arr)):
            raise ConfigError(str(p), k, f"expected {shape or 'rows'} of finite numbers")
        out[k] = arr
    sch = out["schedule"]
    if sch.ndim != 2 or sch.shape[1] != 2 or len(sch) < 2 or np.any(np.diff(sch[:, 0]) <= 0):
        raise ConfigError(str(p), "schedule", "expected >= 2 rows [t, s] with increasing t")
    if np.linalg.norm(out["b"] - out["a"]) < 0.1:
        raise ConfigError(str(p), "b", "the line is shorter than 0.1 m")
    return RailLine(out["a"], out["b"], sch)


@dataclass
class NoiseFit:
    lateral: tuple[float, float, float]
    depth: tuple[float, float, float]
    bins: list[dict[str, float]]  # per depth bin: depth_m, n, lateral_var, depth_var, depth_bias_m
    samples: int


def _fit_quadratic(D: F64, var: F64, w: F64) -> tuple[float, float, float]:
    """Weighted least squares of var ~ a D^2 + b D + c with a, b, c >= 0 (a variance cannot shrink
    with distance): the best of the 7 non-empty active sets whose solution is non-negative."""
    A = np.stack([D * D, D, np.ones_like(D)], axis=1) * np.sqrt(w)[:, None]
    y = var * np.sqrt(w)
    best: tuple[float, F64] | None = None
    for mask in itertools.product((True, False), repeat=3):
        cols = [i for i in range(3) if mask[i]]
        if not cols:
            continue
        sol, *_ = np.linalg.lstsq(A[:, cols], y, rcond=None)
        if np.any(sol < 0):
            continue
        coef = np.zeros(3)
        coef[cols] = sol
        r = float(np.sum((A @ coef - y) ** 2))
        if best is None or r < best[0]:
            best = (r, coef)
    coef = best[1] if best is not None else np.zeros(3)
    return float(coef[0]), float(coef[1]), float(coef[2])


def fit_noise(depth: F64, err_cam: F64, bin_m: float = 0.5, min_per_bin: int = 5) -> NoiseFit:
    """Fit sigma^2 = a D^2 + b D + c per axis from errors in the rectified camera's axes (n, 3).

    Variances are mean squared errors per bin (bias included: the filter must cover it too).
    """
    D = np.asarray(depth, dtype=float)
    E = np.asarray(err_cam, dtype=float)
    if len(D) < 3 * min_per_bin:
        raise ValueError(f"only {len(D)} detections on the rail: too few to fit a noise model")
    edges = np.arange(math.floor(D.min() / bin_m) * bin_m, D.max() + bin_m, bin_m)
    rows = []
    for lo, hi in itertools.pairwise(edges):
        m = (lo <= D) & (hi > D)
        if m.sum() < min_per_bin:
            continue
        e = E[m]
        rows.append({"depth_m": float(D[m].mean()), "n": float(m.sum()),
                     "lateral_var": float(np.mean(e[:, :2] ** 2)), "depth_var": float(np.mean(e[:, 2] ** 2)),
                     "depth_bias_m": float(np.mean(e[:, 2]))})
    if len(rows) < 3:
        raise ValueError("the rail covers fewer than 3 depth bins: move the ball over a longer range")
    Db = np.array([r["depth_m"] for r in rows])
    n = np.array([r["n"] for r in rows])
    lat = np.array([r["lateral_var"] for r in rows])
    dep = np.array([r["depth_var"] for r in rows])
    # Each bin counts by its sample size: the far bins, where the errors are large, dominate, so the
    # model errs on the side of covering them (a filter fed too small a variance trusts wrong fixes).
    return NoiseFit(_fit_quadratic(Db, lat, n), _fit_quadratic(Db, dep, n), rows, len(D))


def solve_stereo_rig_pose(left: list[dict[int, F64]], right: list[dict[int, F64]], box: BoxLayout,
                          calib: Any) -> tuple[RigPoseResult, float]:
    """Both eyes solved alone, the right eye's pose carried to the left camera through the factory
    stereo extrinsics, the two averaged (their errors are independent); also their disagreement, m."""
    rl = solve_rig_pose(left, box, calib.left.K, calib.left.dist)
    try:
        rr = solve_rig_pose(right, box, calib.right.K, calib.right.dist)
    except ValueError:
        return rl, float("nan")
    # p_right = R p_left + T  =>  world_from_left = world_from_right @ right_from_left.
    from_right = rr.pose @ Pose(np.asarray(calib.R, dtype=float), np.asarray(calib.T, dtype=float).reshape(3))
    gap = float(np.linalg.norm(from_right.t - rl.pose.t))
    R = _mean_rotation([rl.pose.R, from_right.R])
    pose = Pose(R, (rl.pose.t + from_right.t) / 2.0)
    n_l, n_r = rl.observations * 4, rr.observations * 4
    rms = math.sqrt((rl.reprojection_error_px**2 * n_l + rr.reprojection_error_px**2 * n_r) / (n_l + n_r))
    return RigPoseResult(pose, rms, max(rl.tags_used, rr.tags_used), rl.observations + rr.observations,
                         rl.rejected + rr.rejected, max(rl.frames_used, rr.frames_used)), gap
