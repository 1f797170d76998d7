"""Side-by-side stereo frames of a simulated ZED2 rig looking at the simulated court.

The static hall is ray-traced once per rig, resolution and scene (already distorted by the lens,
antialiased, lit and white-balanced) and cached; each frame then only composites the moving
things (the ball, integrated over the exposure, and the distractors) into small patches and adds
sensor noise. See services/sim/README.md ("Stereo rendering") for the API and conventions.
"""

from __future__ import annotations

import hashlib
import itertools
import math
import os
from collections import OrderedDict
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from functools import cache
from pathlib import Path
from typing import Any, NamedTuple

import cv2
import numpy as np
from numpy.typing import NDArray
from pydantic import BaseModel, ConfigDict, Field

from esther_shared.config import ConfigError, read_mapping, validate
from esther_shared.court import BALL_RADIUS_M
from esther_shared.geometry import Pose, look_at, rodrigues, rot_z
from esther_sim.render_box import RIGS_DIR, CalibrationBox, load_box_layout
from esther_sim.render_scene import AMBIENT, DIFFUSE, LIGHT_DIR, OBJ_BOX, Scene, SceneOptions, ray_zcyl

F64 = NDArray[np.float64]
F32 = NDArray[np.float32]
U8 = NDArray[np.uint8]

# ZED2 side-by-side modes: per-eye size. The 2K and FHD modes are crops of the 2688x1520 sensor at
# full resolution; HD bins a 2560x1440 crop 2x2 and VGA a 2688x1504 crop 4x4 (wider views).
RESOLUTIONS: dict[str, tuple[int, int]] = {
    "2K": (2208, 1242), "FHD": (1920, 1080), "HD": (1280, 720), "VGA": (672, 376),
}
SENSOR_PX = (2688, 1520)
_MODES: dict[str, tuple[int, tuple[int, int]]] = {
    "2K": (1, (2208, 1242)), "FHD": (1, (1920, 1080)), "HD": (2, (2560, 1440)), "VGA": (4, (2688, 1504)),
}
BALL_BGR = (0.12, 0.62, 1.0)  # orange felt: hue ~34 deg (OpenCV H ~17), saturation ~0.88
# Felt scatters light from the hall's many fixtures nearly uniformly: the ball is shaded more
# softly than the hard, flat surfaces (top ~1.02, underside ~0.90 of the court's brightness).
BALL_AMBIENT, BALL_DIFFUSE = 0.90, 0.12
_UNDISTORT = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 30, 1e-10)


def resolution_size(resolution: str) -> tuple[int, int]:
    try:
        return RESOLUTIONS[resolution.upper()]
    except KeyError:
        raise ValueError(f"unknown ZED resolution {resolution!r} (one of {list(RESOLUTIONS)})") from None


@dataclass(frozen=True)
class CameraModel:
    """One eye at one resolution: OpenCV pinhole + radial-tangential distortion (k1 k2 p1 p2 k3)."""

    K: F64
    dist: F64
    size: tuple[int, int]  # (width, height)

    @property
    def fx(self) -> float:
        return float(self.K[0, 0])


@dataclass(frozen=True)
class EyeIntrinsics:
    """An eye's calibration at FHD (1920x1080); the other modes follow from the sensor's crops and binning."""

    fx: float
    fy: float
    cx: float
    cy: float
    dist: tuple[float, float, float, float, float]  # k1 k2 p1 p2 k3

    def at(self, resolution: str) -> CameraModel:
        res = resolution.upper()
        resolution_size(res)
        bin_, (rw, rh) = _MODES[res]
        ox, oy = (SENSOR_PX[0] - rw) / 2, (SENSOR_PX[1] - rh) / 2
        xn = self.cx + (SENSOR_PX[0] - 1920) / 2  # principal point on the full sensor
        yn = self.cy + (SENSOR_PX[1] - 1080) / 2
        # A binned pixel u covers sensor pixels bin*u .. bin*u + bin-1: its centre is at bin*u + (bin-1)/2.
        cx = (xn - ox - (bin_ - 1) / 2) / bin_
        cy = (yn - oy - (bin_ - 1) / 2) / bin_
        K = np.array([[self.fx / bin_, 0.0, cx], [0.0, self.fy / bin_, cy], [0.0, 0.0, 1.0]])
        return CameraModel(K, np.asarray(self.dist, dtype=float), RESOLUTIONS[res])


@dataclass(frozen=True)
class Lighting:
    """The hall's light as this rig sees it: global gain, a linear gradient across the image,
    lens vignetting and the camera's white balance (per-channel BGR gains)."""

    gain: float = 1.0
    gradient: tuple[float, float] = (0.0, 0.0)  # relative change from image centre to right / bottom edge
    vignetting: float = 0.05  # relative fall-off at the image corners
    white_balance: tuple[float, float, float] = (1.0, 1.0, 1.0)


@dataclass(frozen=True)
class SensorNoise:
    """Shot noise (Poisson, from the electrons behind each digital number) plus read noise."""

    read_noise_dn: float = 1.2
    electrons_per_dn: float = 25.0  # at the rig's gain: sigma at 200 DN is sqrt(200/25) ~ 2.8 DN


@dataclass(frozen=True)
class SimRig:
    """A simulated ZED2 rig: the true pose of its LEFT camera's optical frame in the world
    (OpenCV: x right, y down, z forward) and its factory calibration.

    Stereo extrinsics follow the ZED file's conventions: ``R = Rodrigues(stereo_rvec)`` maps
    left-camera coordinates to right-camera ones and ``T = -(baseline, ty, tz)``, so
    ``p_right = R @ p_left + T`` and the right eye sits ``baseline`` to the left eye's right.
    """

    id: str
    serial: int
    pose: Pose
    left: EyeIntrinsics
    right: EyeIntrinsics
    baseline_m: float = 0.12
    ty_m: float = 0.0
    tz_m: float = 0.0
    stereo_rvec: tuple[float, float, float] = (0.0, 0.0, 0.0)  # (RX, CV, RZ), rad
    exposure_ms: float = 5.0
    lighting: Lighting = field(default_factory=Lighting)
    noise: SensorNoise = field(default_factory=SensorNoise)

    def camera(self, resolution: str, eye: str = "left") -> CameraModel:
        if eye not in ("left", "right"):
            raise ValueError(f"eye must be 'left' or 'right', not {eye!r}")
        return (self.left if eye == "left" else self.right).at(resolution)

    def stereo_rt(self) -> tuple[F64, F64]:
        """(R, T) with p_right = R @ p_left + T, metres."""
        return rodrigues(self.stereo_rvec), -np.array([self.baseline_m, self.ty_m, self.tz_m])

    def right_pose(self) -> Pose:
        """The right camera's optical frame in the world."""
        R, T = self.stereo_rt()
        return self.pose @ Pose(R.T, -R.T @ T)

    def eye_pose(self, eye: str) -> Pose:
        return self.pose if eye == "left" else self.right_pose()


# ---------------------------------------------------------------------------------------------
# Rig layout files

class _EyeFile(BaseModel):
    model_config = ConfigDict(extra="forbid")
    fx: float = Field(gt=100, lt=5000)
    fy: float = Field(gt=100, lt=5000)
    cx: float = Field(gt=0, lt=1920)
    cy: float = Field(gt=0, lt=1080)
    k1: float = 0.0
    k2: float = 0.0
    p1: float = 0.0
    p2: float = 0.0
    k3: float = 0.0


class _LightingFile(BaseModel):
    model_config = ConfigDict(extra="forbid")
    gain: float = Field(default=1.0, gt=0.2, lt=5.0)
    gradient: tuple[float, float] = (0.0, 0.0)
    vignetting: float = Field(default=0.05, ge=0.0, lt=0.5)
    white_balance: tuple[float, float, float] = (1.0, 1.0, 1.0)


class _NoiseFile(BaseModel):
    model_config = ConfigDict(extra="forbid")
    read_noise_dn: float = Field(default=1.2, ge=0.0)
    electrons_per_dn: float = Field(default=25.0, gt=0.0)


class _RigFile(BaseModel):
    model_config = ConfigDict(extra="forbid")
    id: str = Field(min_length=1)
    serial: int = Field(gt=0)
    position: tuple[float, float, float]
    look_at: tuple[float, float, float]
    roll_deg: float = 0.0
    left: _EyeFile
    right: _EyeFile
    baseline_mm: float = Field(default=120.0, gt=10, lt=1000)
    ty_mm: float = 0.0
    tz_mm: float = 0.0
    stereo_rotation_rad: tuple[float, float, float] = (0.0, 0.0, 0.0)
    exposure_ms: float = Field(default=5.0, gt=0.0, le=100.0)
    lighting: _LightingFile = Field(default_factory=_LightingFile)
    noise: _NoiseFile = Field(default_factory=_NoiseFile)


class _LayoutFile(BaseModel):
    model_config = ConfigDict(extra="forbid")
    description: str = ""
    calibration_box: str | None = None
    rigs: list[_RigFile] = Field(min_length=1)


def _rig_from_file(r: _RigFile) -> SimRig:
    la = look_at(r.position, r.look_at)
    pose = Pose(la.R @ rot_z(math.radians(r.roll_deg)), la.t)

    def eye(e: _EyeFile) -> EyeIntrinsics:
        return EyeIntrinsics(e.fx, e.fy, e.cx, e.cy, (e.k1, e.k2, e.p1, e.p2, e.k3))

    return SimRig(
        id=r.id, serial=r.serial, pose=pose, left=eye(r.left), right=eye(r.right),
        baseline_m=r.baseline_mm / 1000.0, ty_m=r.ty_mm / 1000.0, tz_m=r.tz_mm / 1000.0,
        stereo_rvec=r.stereo_rotation_rad, exposure_ms=r.exposure_ms,
        lighting=Lighting(**r.lighting.model_dump()), noise=SensorNoise(**r.noise.model_dump()),
    )


def layout_path(name_or_path: str | Path) -> Path:
    """A packaged layout by name (``court``, ``lab``) or a file path."""
    p = Path(name_or_path)
    if p.suffix in (".yaml", ".yml", ".json") or p.exists():
        return p
    return RIGS_DIR / f"{name_or_path}.yaml"


def load_rigs(name_or_path: str | Path = "court") -> list[SimRig]:
    """The rigs of a layout file; ConfigError names the file and the field."""
    p = layout_path(name_or_path)
    layout = validate(_LayoutFile, read_mapping(p), str(p))
    ids = [r.id for r in layout.rigs]
    if len(set(ids)) != len(ids):
        raise ConfigError(str(p), "rigs.id", f"rig ids must be unique: {ids}")
    return [_rig_from_file(r) for r in layout.rigs]


def load_layout_box(name_or_path: str | Path = "court") -> CalibrationBox | None:
    """The calibration box a layout file names (relative to the layout), or None."""
    p = layout_path(name_or_path)
    layout = validate(_LayoutFile, read_mapping(p), str(p))
    if layout.calibration_box is None:
        return None
    return load_box_layout(p.parent / layout.calibration_box)


# ---------------------------------------------------------------------------------------------
# Distractors

@dataclass(frozen=True)
class Person:
    """A person walking about: a body cylinder and a head. ``path(t)`` gives (x, y) on the floor."""

    path: Callable[[float], tuple[float, float]]
    height_m: float = 1.75
    radius_m: float = 0.2
    shirt_bgr: tuple[float, float, float] = (0.45, 0.32, 0.25)
    trousers_bgr: tuple[float, float, float] = (0.12, 0.12, 0.14)
    skin_bgr: tuple[float, float, float] = (0.45, 0.55, 0.70)


@dataclass(frozen=True)
class OrangeObject:
    """A still orange thing of the ball's hue (a cone, a bucket): a cylinder standing on the floor."""

    position: tuple[float, float]
    radius_m: float = 0.12
    height_m: float = 0.35
    bgr: tuple[float, float, float] = (0.10, 0.55, 1.0)


Distractor = Person | OrangeObject
BallAt = Callable[[float], tuple[np.ndarray, bool]]


class BallProjection(NamedTuple):
    """True centroids of the ball's image in each eye (px, distorted images) and its apparent
    radius in the left eye (px, from the silhouette's area)."""

    left_px: F64
    right_px: F64
    radius_px: float


# ---------------------------------------------------------------------------------------------
# The static views, cached

@dataclass
class _EyeView:
    cam: CameraModel
    pose: Pose
    norm: F32  # (H, W, 2) undistorted normalized coordinates of each pixel centre
    lit: F32  # (H, W, 3) the static scene as the sensor sees it, before noise (may exceed 255)
    illum: F32  # (H, W, 3) lighting x white balance at each pixel
    depth: F32  # (H, W) distance to the opaque surface, m
    net_alpha: F32
    net_depth: F32
    net_lit: F32  # (H, W, 3) the net's colour, lit

    @property
    def world_to_cam(self) -> Pose:
        inv = self.__dict__.get("_w2c")
        if inv is None:
            inv = self.__dict__["_w2c"] = self.pose.inverse()
        return inv


_CACHE: OrderedDict[str, tuple[_EyeView, _EyeView]] = OrderedDict()
_CACHE_SIZE = 12
# Frame noise: NOISE_FRAMES pre-scaled noise fields per renderer, each with the variance of the
# sensor's noise at the static scene's pixel values; a frame adds or subtracts one of them (16
# combinations, never the previous one) in one 8-bit pass without overflow: each field is clipped,
# pixel by pixel and symmetrically (zero mean), to the smallest of NOISE_HEADROOM_DN (4.7 sigma for
# the brightest pixels' 3.4 DN) and the pixel's distance from 0 and 255. The static image itself is
# not clipped to make room: clipping it (black tag print at 8 DN raised to 16, edge pixels kept) bent
# the sensor's linear response and moved every tag edge's 50% crossing ~0.025 px toward the white,
# up to 1 cm of bias in a rig's calibration. One pass over the frame is most of a frame's cost at HD.
NOISE_FRAMES = 8
NOISE_HEADROOM_DN = 16


def _noise_limit(values: F32) -> F32:
    """The symmetric noise bound at pixel values ``values`` that keeps value +- noise in 0..255."""
    v = np.clip(values, 0.0, 255.0)
    return np.minimum(np.float32(NOISE_HEADROOM_DN), np.minimum(v, 255.0 - v)).astype(np.float32)


@cache
def _subpixel_offsets(ss: int) -> F64:
    """``ss * ss`` sample offsets in a pixel (-0.5..0.5), one in each of ``ss * ss`` columns and
    each of as many rows (n-rooks), spread widest (the largest smallest distance between two):
    the best permutation for 4 samples (the rotated grid), the best rank-1 lattice for more.
    A regular ss x ss grid sees an edge near a pixel axis (a tag's edges on the box's vertical
    faces) in steps of 1/ss px, the same step all along the edge: up to 1/(2 ss) px of position
    error that no fit along the edge averages out; these patterns' step is 1/ss^2 px."""
    n = ss * ss
    if n == 1:
        return np.zeros((1, 2))
    k = np.arange(n)
    if n <= 4:
        rows = [np.array(q) for q in itertools.permutations(range(n))]
    else:
        rows = [k * g % n for g in range(1, n) if math.gcd(g, n) == 1]

    def spread(r: NDArray[np.int64]) -> float:
        d = np.hypot(k[:, None] - k[None, :], r[:, None] - r[None, :]) + np.eye(n) * 4.0 * n
        return float(d.min())

    best = max(rows, key=spread)
    return np.stack([(k + 0.5) / n, (best + 0.5) / n], axis=1) - 0.5


def _illumination(cam: CameraModel, light: Lighting) -> F32:
    w, h = cam.size
    u = (np.arange(w, dtype=np.float32) + 0.5) / w - 0.5
    v = (np.arange(h, dtype=np.float32) + 0.5) / h - 0.5
    gx, gy = light.gradient
    grad = 1.0 + 2.0 * gx * u[None, :] + 2.0 * gy * v[:, None]
    r2 = (u[None, :] ** 2 + v[:, None] ** 2) / 0.5
    vig = 1.0 - light.vignetting * r2
    base = (light.gain * grad * vig).astype(np.float32)
    return base[:, :, None] * np.asarray(light.white_balance, dtype=np.float32)[None, None, :]


def _newton_undistort(target: F64, start: F64, dist: F64, iterations: int = 4) -> tuple[F64, NDArray[np.bool_]]:
    """Solve distort(x) = target (normalized coordinates) by Newton's method from ``start``; also
    says where it converged."""
    k1, k2, p1, p2, k3 = (float(v) for v in dist)
    x, y = start[:, 0].copy(), start[:, 1].copy()
    for _ in range(iterations):
        r2 = x * x + y * y
        radial = 1 + r2 * (k1 + r2 * (k2 + r2 * k3))
        g = 2 * k1 + r2 * (4 * k2 + 6 * k3 * r2)
        xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
        yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
        a = radial + g * x * x + 2 * p1 * y + 6 * p2 * x
        b = g * x * y + 2 * p1 * x + 2 * p2 * y
        d = radial + g * y * y + 6 * p1 * y + 2 * p2 * x
        det = a * d - b * b
        ex, ey = xd - target[:, 0], yd - target[:, 1]
        with np.errstate(divide="ignore", invalid="ignore"):
            x = x - (d * ex - b * ey) / det
            y = y - (a * ey - b * ex) / det
    r2 = x * x + y * y
    radial = 1 + r2 * (k1 + r2 * (k2 + r2 * k3))
    res = np.hypot(x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x) - target[:, 0],
                   y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y - target[:, 1])
    ok = np.isfinite(res) & (res < 1e-9)
    out = np.stack([x, y], axis=1)
    out[~ok] = start[~ok]
    return out, ok


class _Undistorter:
    """Pixel -> undistorted normalized coordinates by Newton's method on the forward lens model
    (to ~1e-12 px). Beyond the radius where the lens polynomial stays invertible (a few pixels at
    the very corners of the wide binned VGA mode) OpenCV's iteration gives an approximate ray."""

    def __init__(self, cam: CameraModel) -> None:
        self.K, self.dist = cam.K, cam.dist

    def __call__(self, uv: F64) -> F64:
        K = self.K
        target = np.stack([(uv[:, 0] - K[0, 2]) / K[0, 0], (uv[:, 1] - K[1, 2]) / K[1, 1]], axis=1)
        out, ok = _newton_undistort(target, target, self.dist, 6)
        if not ok.all():
            bad = ~ok
            cvn = cv2.undistortPoints(uv[bad].reshape(-1, 1, 2), K, self.dist, criteria=_UNDISTORT)
            out[bad] = np.asarray(cvn, dtype=float).reshape(-1, 2)
        return out


def _rays(und: _Undistorter, pose: Pose, uv: F64) -> tuple[F64, F64]:
    """Undistorted normalized coordinates (N, 2) and unit world directions (N, 3) of pixel points."""
    n = und(uv)
    d = np.concatenate([n, np.ones((len(n), 1))], axis=1)
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    return n, np.asarray(d @ pose.R.T, dtype=float)


def _trace_eye(cam: CameraModel, pose: Pose, light: Lighting, scene: Scene) -> _EyeView:
    w, h = cam.size
    uu, vv = np.meshgrid(np.arange(w, dtype=float), np.arange(h, dtype=float))
    uv = np.stack([uu.ravel(), vv.ravel()], axis=1)
    n_px = len(uv)
    norm = np.empty((n_px, 2), dtype=np.float32)
    color = np.empty((n_px, 3), dtype=np.float32)
    depth = np.empty(n_px, dtype=np.float32)
    obj = np.empty(n_px, dtype=np.int32)
    na = np.empty(n_px, dtype=np.float32)
    nd = np.empty(n_px, dtype=np.float32)
    nc = np.empty((n_px, 3), dtype=np.float32)
    pix_angle = 1.0 / cam.fx
    und = _Undistorter(cam)
    chunk = 1 << 17
    for s in range(0, n_px, chunk):
        e = min(n_px, s + chunk)
        nrm, d = _rays(und, pose, uv[s:e])
        r = scene.trace(pose.t, d, pix_angle)
        norm[s:e], color[s:e], depth[s:e], obj[s:e] = nrm, r.color, r.depth, r.obj
        na[s:e], nd[s:e], nc[s:e] = r.net_alpha, r.net_depth, r.net_color

    # Antialiasing: supersample pixels on an object's edge or a strong colour edge, and the tags.
    img = color.reshape(h, w, 3)
    ob = obj.reshape(h, w)
    mark = np.zeros((h, w), dtype=bool)
    for ax in (0, 1):
        diff_o = np.diff(ob, axis=ax) != 0
        diff_c = np.abs(np.diff(img, axis=ax)).max(axis=2) > 10.0
        dm = diff_o | diff_c
        if ax == 0:
            mark[:-1] |= dm
            mark[1:] |= dm
        else:
            mark[:, :-1] |= dm
            mark[:, 1:] |= dm
    tags = ob == OBJ_BOX
    ss_tags = max(1, scene.options.supersample)
    # Tags get the full n x n (their corners are what calibration measures); other edges one less.
    for sel, ss in ((mark & ~tags, max(1, ss_tags - 1)), (tags, ss_tags)):
        idx = np.flatnonzero(sel.ravel())
        if ss <= 1 or not len(idx):
            continue
        sub = _subpixel_offsets(ss)  # (ss*ss, 2)
        per = max(1, chunk // (ss * ss))
        for s in range(0, len(idx), per):
            ii = idx[s:s + per]
            pts = (uv[ii][:, None, :] + sub[None, :, :]).reshape(-1, 2)
            _, d = _rays(und, pose, pts)
            r = scene.trace(pose.t, d, pix_angle / ss)
            k = ss * ss
            color[ii] = r.color.reshape(-1, k, 3).mean(axis=1)
            a = r.net_alpha.reshape(-1, k)
            na[ii] = a.mean(axis=1)
            wsum = np.maximum(a.sum(axis=1, keepdims=True), 1e-9)
            nc[ii] = (r.net_color.reshape(-1, k, 3) * a[:, :, None]).sum(axis=1) / wsum
            nd[ii] = np.where(na[ii] > 0, r.net_depth.reshape(-1, k).min(axis=1), 1e9)

    illum = _illumination(cam, light)
    a3 = na.reshape(h, w, 1)
    scene_img = color.reshape(h, w, 3) * (1.0 - a3) + nc.reshape(h, w, 3) * a3
    return _EyeView(
        cam=cam, pose=pose, norm=norm.reshape(h, w, 2), lit=(scene_img * illum).astype(np.float32),
        illum=illum, depth=depth.reshape(h, w), net_alpha=na.reshape(h, w), net_depth=nd.reshape(h, w),
        net_lit=(nc.reshape(h, w, 3) * illum).astype(np.float32),
    )


_DISK_FIELDS = ("lit", "depth", "net_alpha", "net_depth", "net_lit", "norm")
CACHE_ENV = "ESTHER_RENDER_CACHE"  # a directory: traced static views are kept there across runs


DISK_CACHE_FILES = 12  # the newest traced views kept in a cache directory (HD: ~80 MB a rig)


def _code_digest() -> str:
    """The tracer's own source: a cached view made by other code is stale."""
    h = hashlib.sha1()
    for name in ("render.py", "render_scene.py", "render_box.py"):
        try:
            h.update((Path(__file__).parent / name).read_bytes())
        except OSError:
            h.update(name.encode())
    return h.hexdigest()


_CODE = _code_digest()


def _disk_path(key: str, cache_dir: str | Path | None = None) -> Path | None:
    root = str(cache_dir) if cache_dir is not None else os.environ.get(CACHE_ENV)
    if not root:
        return None
    digest = hashlib.sha1((key + _CODE).encode()).hexdigest()[:20]
    return Path(root).expanduser() / f"static-{digest}.npz"


def _prune(root: Path) -> None:
    files = sorted(root.glob("static-*.npz"), key=lambda f: f.stat().st_mtime)
    for f in files[:-DISK_CACHE_FILES]:
        f.unlink(missing_ok=True)


def _load_views(path: Path, cams: tuple[CameraModel, CameraModel], poses: tuple[Pose, Pose],
                light: Lighting) -> tuple[_EyeView, _EyeView] | None:
    try:
        with np.load(path) as z:
            out = []
            for e, (cam, pose) in enumerate(zip(cams, poses, strict=True)):
                f = {k: z[f"{k}{e}"] for k in _DISK_FIELDS}
                out.append(_EyeView(cam=cam, pose=pose, illum=_illumination(cam, light), **f))
            return out[0], out[1]
    except (OSError, KeyError, ValueError):
        return None  # missing, partial or stale: trace again


def _static_views(rig: SimRig, resolution: str, options: SceneOptions,
                  cache_dir: str | Path | None = None) -> tuple[_EyeView, _EyeView]:
    key = repr((rig, resolution, options))
    hit = _CACHE.get(key)
    if hit is not None:
        _CACHE.move_to_end(key)
        return hit
    cams = (rig.camera(resolution, "left"), rig.camera(resolution, "right"))
    poses = (rig.pose, rig.right_pose())
    disk = _disk_path(key, cache_dir)
    views = _load_views(disk, cams, poses, rig.lighting) if disk is not None and disk.exists() else None
    if views is None:
        scene = Scene(options)
        views = (_trace_eye(cams[0], poses[0], rig.lighting, scene), _trace_eye(cams[1], poses[1], rig.lighting, scene))
        if disk is not None:
            try:
                disk.parent.mkdir(parents=True, exist_ok=True)
                tmp = disk.with_suffix(f".{os.getpid()}.tmp.npz")
                np.savez(tmp, **{f"{k}{e}": getattr(v, k) for e, v in enumerate(views) for k in _DISK_FIELDS})
                tmp.replace(disk)
                _prune(disk.parent)
            except OSError:
                pass  # a cache that cannot be written only costs time
    _CACHE[key] = views
    while len(_CACHE) > _CACHE_SIZE:
        _CACHE.popitem(last=False)
    return views


def clear_cache() -> None:
    """Forget the traced static views (memory)."""
    _CACHE.clear()


# ---------------------------------------------------------------------------------------------
# The renderer

class StereoRenderer:
    """Renders side-by-side frames (H, 2W, 3) uint8 BGR, left eye on the left, for one rig.

    ``seed`` fixes the noise sequence (frames are reproducible given the same calls);
    ``lighting_jitter`` perturbs the rig's gain and white balance by that relative amount
    (drawn from the seed), for variety between runs. With ``reuse_frames`` a frame is one of the
    renderer's own buffers (the static scene with one of its noise fields, kept once made) and
    is valid only until the next ``render`` call, which first puts back the pixels the last one
    composited: as a camera driver's ring of buffers, it saves a pass over the whole frame.
    ``cache_dir`` (else ``$ESTHER_RENDER_CACHE``, else none) keeps the traced static views on disk
    across runs, keyed by the rig, mode, scene and this tracer's source.
    """

    def __init__(self, rig: SimRig, resolution: str = "HD", seed: int = 0, scene: SceneOptions | None = None,
                 *, noise: bool = True, lighting_jitter: float = 0.0, reuse_frames: bool = False,
                 cache_dir: str | Path | None = None) -> None:
        self.resolution = resolution.upper()
        self.width, self.height = resolution_size(self.resolution)
        self.rng = np.random.default_rng(seed)
        if lighting_jitter > 0:
            j = self.rng.uniform(-lighting_jitter, lighting_jitter, 4)
            light = rig.lighting
            wb = tuple(float(c * (1 + x)) for c, x in zip(light.white_balance, j[1:], strict=True))
            rig = replace(rig, lighting=replace(light, gain=light.gain * (1 + j[0]),
                                                white_balance=(wb[0], wb[1], wb[2])))
        self.rig = rig
        self.scene = scene if scene is not None else SceneOptions()
        self.noise = noise
        self.views = _static_views(rig, self.resolution, self.scene, cache_dir)
        lit = np.concatenate([v.lit for v in self.views], axis=1)
        self._static_u8 = np.clip(np.rint(lit), 0, 255).astype(np.uint8)
        if noise:
            sigma = self._sigma_of(lit)
            lim = _noise_limit(self._static_u8.astype(np.float32))
            nrng = np.random.default_rng([seed, 7919])
            # One field of normal draws, 1/8 larger than the frame; field i is its window at a
            # random offset, so each pixel gets NOISE_FRAMES different draws (drawing them all
            # costs seconds at HD, with six rigs starting at once).
            n_px = sigma.size
            draws = nrng.standard_normal(n_px + n_px // 8 + 1, dtype=np.float32)
            offsets = nrng.choice(n_px // 8, NOISE_FRAMES, replace=False)
            # int8 fields viewed as uint8: adding them wraps modulo 256, which is exact integer
            # addition while the true sum stays in 0..255 (guaranteed by the headroom).
            self._noise = [np.clip(np.rint(draws[o:o + n_px].reshape(sigma.shape) * sigma), -lim, lim)
                           .astype(np.int8).view(np.uint8) for o in offsets]
        else:
            self._noise = []
        self._last_noise: tuple[int, bool] = (-1, False)
        self.reuse_frames = reuse_frames
        self._buffers: dict[tuple[int, bool], U8] = {}
        self._undo: list[tuple[U8, int, int, int, int, U8]] = []
        self._still: dict[tuple[int, tuple[Distractor | None, ...], tuple[int, int, int, int]],
                          tuple[NDArray[np.bool_], F64]] = {}

    # -- geometry --------------------------------------------------------------------------

    def camera(self, eye: str = "left") -> CameraModel:
        return self.views[0 if eye == "left" else 1].cam

    def _silhouette(self, view: _EyeView, c: F64, n: int = 96) -> tuple[F64, float, F64] | None:
        """Centroid, area and outline (px) of the ball's image: the projected tangency circle."""
        pc = view.world_to_cam.apply(c)
        D = float(np.linalg.norm(pc))
        if pc[2] <= BALL_RADIUS_M * 1.5 or D <= BALL_RADIUS_M * 1.01:
            return None
        # Tangent cone: the circle of tangency and its radius.
        u = pc / D
        q = pc * (1.0 - (BALL_RADIUS_M / D) ** 2)
        rho = BALL_RADIUS_M * math.sqrt(1.0 - (BALL_RADIUS_M / D) ** 2)
        a = np.cross(u, [0.0, 1.0, 0.0])
        a /= np.linalg.norm(a)
        b = np.cross(u, a)
        th = np.linspace(0.0, 2 * np.pi, n, endpoint=False)
        ring = q + rho * (np.cos(th)[:, None] * a + np.sin(th)[:, None] * b)
        if np.any(ring[:, 2] <= 1e-3):
            return None
        px, _ = cv2.projectPoints(ring.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), view.cam.K, view.cam.dist)
        p = px.reshape(-1, 2)
        x, y = p[:, 0], p[:, 1]
        x1, y1 = np.roll(x, -1), np.roll(y, -1)
        cross = x * y1 - x1 * y
        area = 0.5 * cross.sum()
        if abs(area) < 1e-12:
            return None
        cx = ((x + x1) * cross).sum() / (6 * area)
        cy = ((y + y1) * cross).sum() / (6 * area)
        return np.array([cx, cy]), abs(float(area)), np.asarray(p, dtype=float)

    def project_ball(self, p_world: Any) -> BallProjection | None:
        """True image centroids of a ball at ``p_world`` in both eyes and its left-eye radius (px);
        None when the ball is behind either camera. Geometric: ignores occlusion and image bounds
        (see ``in_image``)."""
        c = np.asarray(p_world, dtype=float).reshape(3)
        sl = self._silhouette(self.views[0], c)
        sr = self._silhouette(self.views[1], c)
        if sl is None or sr is None:
            return None
        return BallProjection(sl[0], sr[0], math.sqrt(sl[1] / math.pi))

    def in_image(self, px: Any, margin: float = 0.0) -> bool:
        u, v = np.asarray(px, dtype=float).reshape(2)
        return bool(margin <= u < self.width - margin and margin <= v < self.height - margin)

    # -- rendering -------------------------------------------------------------------------

    def _sigma_of(self, values: F32) -> F32:
        nz = self.rig.noise
        v = np.clip(values, 0.0, 255.0)
        return np.sqrt(nz.read_noise_dn**2 + v / nz.electrons_per_dn).astype(np.float32)

    def render(self, t_capture: float, ball_at: BallAt | None = None, exposure_s: float | None = None,
               distractors: Sequence[Distractor] = ()) -> U8:
        """One side-by-side frame. The exposure (default the rig's) is centred on ``t_capture``;
        ``ball_at(t) -> (position (3,), visible)`` is sampled across it for motion blur."""
        exp = self.rig.exposure_ms / 1000.0 if exposure_s is None else float(exposure_s)
        if not math.isfinite(exp) or exp < 0:
            raise ValueError(f"exposure must be a non-negative time, not {exposure_s!r}")
        if self._noise:
            # One field, added or subtracted, never the same as the last frame's.
            while True:
                combo = (int(self.rng.integers(0, len(self._noise))), bool(self.rng.integers(0, 2)))
                if combo != self._last_noise:
                    break
            self._last_noise = combo
            i, add = combo
        else:
            combo, i, add = (-1, False), -1, False
        if self.reuse_frames:
            for buf, y0, y1, x0, x1, saved in reversed(self._undo):
                buf[y0:y1, x0:x1] = saved
            self._undo.clear()
            frame = self._buffers.get(combo)
            if frame is None:
                frame = self._buffers[combo] = self._base_frame(i, add)
        else:
            frame = self._base_frame(i, add)
        noise = bool(self._noise)

        ball_samples: list[F64] = []
        if ball_at is not None:
            n_t = self._time_samples(t_capture, exp, ball_at)
            times = [t_capture] if n_t == 1 else list(t_capture + exp * ((np.arange(n_t) + 0.5) / n_t - 0.5))
            for t in times:
                p, vis = ball_at(float(t))
                p = np.asarray(p, dtype=float).reshape(3)
                if vis and np.all(np.isfinite(p)):
                    ball_samples.append(p)
            n_samples = len(times)
        else:
            n_samples = 1
        for e, view in enumerate(self.views):
            self._composite(frame, e, view, t_capture, ball=ball_samples, n_samples=n_samples,
                            distractors=distractors, noise=noise)
        return frame

    def _base_frame(self, i: int, add: bool) -> U8:
        """The static scene with noise field ``i`` added or subtracted (a new array)."""
        if i < 0:
            return self._static_u8.copy()
        return (np.add if add else np.subtract)(self._static_u8, self._noise[i])

    def _time_samples(self, t: float, exp: float, ball_at: BallAt) -> int:
        """Enough samples across the exposure that the ball moves at most ~0.5 px between two."""
        if exp <= 0:
            return 1
        pts = []
        for tt in (t - 0.5 * exp, t, t + 0.5 * exp):
            p, vis = ball_at(float(tt))
            if vis and np.all(np.isfinite(p)):
                pts.append(np.asarray(p, dtype=float).reshape(3))
        if len(pts) < 2:
            return 8 if pts else 1
        cam = self.views[0].cam
        pc = self.views[0].world_to_cam.apply(np.array(pts))
        z = np.maximum(pc[:, 2], 0.1)
        uv = cam.fx * pc[:, :2] / z[:, None]
        length = float(np.linalg.norm(np.diff(uv, axis=0), axis=1).sum())
        return int(np.clip(math.ceil(length / 0.5) + 1, 1, 96))

    def _bbox(self, view: _EyeView, pts: F64, radius_m: float) -> tuple[int, int, int, int] | None:
        """Pixel box (x0, y0, x1, y1) around the images of spheres at ``pts``, clipped; None if empty."""
        pc = view.world_to_cam.apply(pts.reshape(-1, 3))
        front = pc[:, 2] > 0.05
        if not front.any():
            return None
        pc = pc[front]
        # Sample each sphere's extremes along the camera axes, then project with distortion.
        offs = np.array([[0, 0, 0], [1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0]], dtype=float) * radius_m * 1.2
        cloud = (pc[:, None, :] + offs[None]).reshape(-1, 3)
        cloud = cloud[cloud[:, 2] > 0.02]
        if len(cloud) == 0:
            return None
        px, _ = cv2.projectPoints(cloud.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), view.cam.K, view.cam.dist)
        p = px.reshape(-1, 2)
        w, h = view.cam.size
        x0, y0 = np.floor(p.min(axis=0)) - 3
        x1, y1 = np.ceil(p.max(axis=0)) + 4
        x0, y0 = int(max(0, x0)), int(max(0, y0))
        x1, y1 = int(min(w, x1)), int(min(h, y1))
        if x1 <= x0 or y1 <= y0:
            return None
        return x0, y0, x1, y1

    def _composite(self, frame: U8, e: int, view: _EyeView, t: float, *, ball: list[F64], n_samples: int,
                   distractors: Sequence[Distractor], noise: bool) -> None:
        items: list[tuple[Distractor | None, tuple[int, int, int, int]]] = []
        ball_box = self._bbox(view, np.array(ball), BALL_RADIUS_M) if ball else None
        for dis in distractors:
            bb = self._distractor_bbox(view, dis, t)
            if bb is not None:
                items.append((dis, bb))
        if ball_box is not None:
            items.append((None, ball_box))  # the ball last: it is composited over what is in front
        for group, (x0, y0, x1, y1) in _clusters(items):
            self._composite_patch(frame, e, view, t, ball=ball, n_samples=n_samples, group=group,
                                  box=(x0, y0, x1, y1), noise=noise)

    def _composite_patch(self, frame: U8, e: int, view: _EyeView, t: float, *, ball: list[F64], n_samples: int,
                         group: list[Distractor | None], box: tuple[int, int, int, int], noise: bool) -> None:
        x0, y0, x1, y1 = box
        still = all(isinstance(g, OrangeObject) for g in group)
        key = (e, tuple(group), box)
        hit = self._still.get(key) if still else None
        if hit is not None:  # still things look the same every frame: only their noise changes
            self._write(frame, e, box, hit[0], hit[1], noise=noise)
            return
        sl = (slice(y0, y1), slice(x0, x1))
        lit = view.lit[sl].astype(np.float64)
        depth = view.depth[sl].astype(np.float64)
        net = (view.net_alpha[sl].astype(np.float64), view.net_depth[sl].astype(np.float64),
               view.net_lit[sl].astype(np.float64))
        illum = view.illum[sl].astype(np.float64)
        nrm = view.norm[sl].astype(np.float64)
        dc = np.concatenate([nrm, np.ones((*nrm.shape[:2], 1))], axis=2)
        dc /= np.linalg.norm(dc, axis=2, keepdims=True)
        dirs = dc @ view.pose.R.T  # (h, w, 3) world
        o = view.pose.t
        changed = np.zeros(lit.shape[:2], dtype=bool)
        for dis in group:
            if dis is None:
                cov, col, t_hit = self._ball_coverage(view, o, dirs, ball, n_samples=n_samples, depth=depth,
                                                     origin=(x0, y0))
                changed |= self._blend(lit, depth, net, t_hit=t_hit, cov=cov, col_acc=col * illum, opaque=False)
            else:
                t_hit, col = self._trace_distractor(dis, t, o, dirs)
                changed |= self._blend(lit, depth, net, t_hit=t_hit, cov=np.isfinite(t_hit).astype(float),
                                       col_acc=col * illum, opaque=True)
        if still:
            if len(self._still) > 64:
                self._still.clear()
            self._still[key] = (changed, lit[changed])
        self._write(frame, e, box, changed, lit[changed], noise=noise)

    def _write(self, frame: U8, e: int, box: tuple[int, int, int, int], changed: NDArray[np.bool_], val: F64,
               *, noise: bool) -> None:
        """Only the pixels something covers are rewritten; the rest keep the frame's static noise."""
        if not changed.any():
            return
        x0, y0, x1, _ = box
        if noise:
            # Noise at the composited values, drawn afresh.
            n = self.rng.standard_normal(val.shape, dtype=np.float32)
            v32 = np.clip(val, 0.0, 255.0).astype(np.float32)
            lim = _noise_limit(v32)
            val = v32 + np.clip(n * self._sigma_of(v32), -lim, lim)
        ys, xs = slice(y0, y0 + changed.shape[0]), slice(x0 + e * self.width, x1 + e * self.width)
        region = frame[ys, xs]
        if self.reuse_frames:
            self._undo.append((frame, ys.start, ys.stop, xs.start, xs.stop, region.copy()))
        region[changed] = np.clip(np.rint(val), 0, 255).astype(np.uint8)

    @staticmethod
    def _blend(lit: F64, depth: F64, layer: tuple[F64, F64, F64], *, t_hit: F64, cov: F64,
               col_acc: F64, opaque: bool) -> NDArray[np.bool_]:
        """Composite a layer with coverage ``cov`` and premultiplied colour ``col_acc`` (for the
        ball) or plain colour (``opaque``) at distance ``t_hit`` into the static patch, in place,
        on the pixels it covers (returned). ``layer`` is the net's (alpha, distance, lit colour) on the patch."""
        m = (cov > 0) & (t_hit < depth) if opaque else cov > 0
        if not m.any():
            return m
        alpha, net_depth, net_lit = (a[m] for a in layer)
        c, th, base = cov[m], t_hit[m], lit[m]
        a_eff = np.where((net_depth < th) & (alpha > 0), alpha, 0.0)
        one = np.maximum(1.0 - a_eff, 1e-6)
        bg = np.where(a_eff[:, None] > 0, (base - a_eff[:, None] * net_lit) / one[:, None], base)
        premult = col_acc[m] * c[:, None] if opaque else col_acc[m]
        lit[m] = base + (1.0 - a_eff)[:, None] * (premult - c[:, None] * bg)
        if opaque:
            depth[m] = th
        return m

    def _ball_coverage(self, view: _EyeView, o: F64, dirs: F64, ball: list[F64], *, n_samples: int,
                       depth: F64, origin: tuple[int, int]) -> tuple[F64, F64, F64]:
        """Mean coverage, premultiplied colour and distance of the ball over the exposure, on the
        patch (whose top-left pixel is ``origin``), all time samples at once."""
        del origin
        shp = dirs.shape[:2]
        centres = np.array(ball)
        v = centres - o  # (K, 3)
        D = np.linalg.norm(v, axis=1)
        keep = D > BALL_RADIUS_M * 1.01
        if not keep.any():
            return np.zeros(shp), np.zeros((*shp, 3)), np.full(shp, np.inf)
        v, D, centres = v[keep], D[keep], centres[keep]
        u = v / D[:, None]
        # Pixels per radian near the ball: antialiasing works on the angular distance to the silhouette.
        mid = view.world_to_cam.apply(centres[len(centres) // 2])
        ppr = view.cam.fx / max(1.0 + float(np.sum((mid[:2] / max(mid[2], 1e-3)) ** 2)), 1.0)
        cosang = np.einsum("hwc,kc->khw", dirs, u)  # (K, h, w)
        # sin from 1 - cos^2 in double precision: ~1e-8 rad absolute, 1e-5 of a far ball's radius.
        sinang = np.sqrt(np.maximum(1.0 - cosang * cosang, 0.0))
        ang = np.arctan2(sinang, cosang)
        alpha_ang = np.arcsin(np.minimum(BALL_RADIUS_M / D, 1.0))[:, None, None]
        k = np.clip((alpha_ang - ang) * ppr + 0.5, 0.0, 1.0)
        b = cosang * D[:, None, None]
        disc = b * b - (D * D - BALL_RADIUS_M**2)[:, None, None]
        t_hit = b - np.sqrt(np.maximum(disc, 0.0))
        k = np.where((t_hit < depth[None]) & (cosang > 0), k, 0.0)
        # Shading: the normal at the hit point is (o + t d - c) / r, so n . L needs only d . L.
        # Rays that graze past the ball (disc < 0, antialiased edge) take the nearest point's
        # normal, clipped to unit length.
        n_dot_l = (((o - centres) @ LIGHT_DIR)[:, None, None] + t_hit * (dirs @ LIGHT_DIR)[None]) / BALL_RADIUS_M
        sh = BALL_AMBIENT + BALL_DIFFUSE * np.clip(n_dot_l, 0.0, 1.0)
        albedo = 255.0 * np.asarray(BALL_BGR)
        cov = k.sum(axis=0) / n_samples
        col = (k * sh).sum(axis=0)[..., None] * albedo / n_samples
        t_min = np.where(k > 0, t_hit, np.inf).min(axis=0)
        return cov, col, t_min

    def _distractor_bbox(self, view: _EyeView, dis: Distractor, t: float) -> tuple[int, int, int, int] | None:
        if isinstance(dis, Person):
            x, y = dis.path(t)
            r, hgt = dis.radius_m, dis.height_m
        else:
            (x, y), r, hgt = dis.position, dis.radius_m, dis.height_m
        zs = np.linspace(0.0, hgt, 5)
        pts = np.array([[x, y, z] for z in zs])
        return self._bbox(view, pts, r)  # _bbox pads by 20 % and 3 px

    @staticmethod
    def _trace_distractor(dis: Distractor, t: float, o: F64, dirs: F64) -> tuple[F64, F64]:
        """Distance (inf = miss) and colour (scene units, before lighting) of a distractor; the
        colour is computed only where a ray hits."""
        shp = dirs.shape[:2]
        d = dirs.reshape(-1, 3)
        o2 = np.broadcast_to(o.reshape(1, 3), d.shape)
        col = np.zeros(d.shape)
        if isinstance(dis, Person):
            x, y = dis.path(t)
            hips, head_r = 0.95, 0.11
            body_top = dis.height_m - 2 * head_r - 0.05
            t_b, n_b = ray_zcyl(o2, d, (x, y), dis.radius_m, (0.0, body_top))
            hc = np.array([x, y, dis.height_m - head_r])
            v = hc - o
            bq = d @ v
            disc = bq * bq - (v @ v - head_r**2)
            t_h = np.where(disc > 0, bq - np.sqrt(np.maximum(disc, 0.0)), np.inf)
            t_h = np.where(t_h > 0, t_h, np.inf)
            t_hit = np.minimum(t_h, t_b)
            hb = np.flatnonzero(np.isfinite(t_b) & (t_b <= t_h))
            hh = np.flatnonzero(np.isfinite(t_h) & (t_h < t_b))
            z_b = o[2] + t_b[hb] * d[hb, 2]
            body = np.where((z_b > hips)[:, None], np.array(dis.shirt_bgr), np.array(dis.trousers_bgr))
            col[hb] = body * (AMBIENT + DIFFUSE * np.clip(n_b[hb] @ LIGHT_DIR, 0.0, None))[:, None]
            n_h = (o + t_h[hh, None] * d[hh] - hc) / head_r
            col[hh] = np.array(dis.skin_bgr) * (AMBIENT + DIFFUSE * np.clip(n_h @ LIGHT_DIR, 0.0, None))[:, None]
        else:
            (x, y) = dis.position
            t_hit, n = ray_zcyl(o2, d, (x, y), dis.radius_m, (0.0, dis.height_m))
            h = np.flatnonzero(np.isfinite(t_hit))
            col[h] = np.array(dis.bgr) * (AMBIENT + DIFFUSE * np.clip(n[h] @ LIGHT_DIR, 0.0, None))[:, None]
        return t_hit.reshape(shp), (255.0 * col).reshape((*shp, 3))


def _clusters(items: list[tuple[Distractor | None, tuple[int, int, int, int]]]
              ) -> list[tuple[list[Distractor | None], tuple[int, int, int, int]]]:
    """Group objects whose pixel boxes overlap, so each group is composited in one patch (in order)."""
    groups: list[tuple[list[Distractor | None], tuple[int, int, int, int]]] = [([obj], bb) for obj, bb in items]
    merged = True
    while merged:
        merged = False
        for i in range(len(groups)):
            for j in range(i + 1, len(groups)):
                a, b = groups[i][1], groups[j][1]
                if a[0] < b[2] and b[0] < a[2] and a[1] < b[3] and b[1] < a[3]:
                    box = (min(a[0], b[0]), min(a[1], b[1]), max(a[2], b[2]), max(a[3], b[3]))
                    groups[i] = (groups[i][0] + groups[j][0], box)
                    del groups[j]
                    merged = True
                    break
            if merged:
                break
    return groups


def default_box() -> CalibrationBox:
    """The packaged calibration box placement (``rigs/calibration_box.yaml``)."""
    return load_box_layout()


def scene_with_box(box: CalibrationBox | None = None, **kw: Any) -> SceneOptions:
    """Scene options with the calibration box in place (the packaged placement by default)."""
    return SceneOptions(calibration_box=box or default_box(), **kw)


def rigs_dir() -> Path:
    return RIGS_DIR
