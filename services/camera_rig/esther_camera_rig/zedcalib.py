"""The Stereolabs factory calibration file (``SN<serial>.conf``) and the rectification it implies.

The file is INI: per resolution ``[LEFT_CAM_<RES>]`` / ``[RIGHT_CAM_<RES>]`` with fx fy cx cy and the
radial-tangential distortion k1 k2 p1 p2 k3 (pixels of that resolution), and ``[STEREO]`` with
``Baseline`` (mm), ``TY``/``TZ`` (mm) and the stereo rotation per resolution as an axis-angle vector
``(RX_<RES>, CV_<RES>, RZ_<RES>)`` (rad). As in Stereolabs' own OpenCV sample, that vector through
Rodrigues is OpenCV's stereo ``R`` (left-camera coordinates to right-camera coordinates) and
``T = -(Baseline, TY, TZ) / 1000`` m: the right eye sits +Baseline along the left eye's x axis.
"""

from __future__ import annotations

import configparser
import math
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
from numpy.typing import NDArray

from esther_camera_rig.camera import Image
from esther_shared.config import ConfigError

# ZED2 side-by-side modes: per-eye size and the frame rates the camera offers in each.
RESOLUTIONS: dict[str, tuple[int, int]] = {
    "2K": (2208, 1242),
    "FHD": (1920, 1080),
    "HD": (1280, 720),
    "VGA": (672, 376),
}
FPS_MODES: dict[str, tuple[int, ...]] = {
    "2K": (15,),
    "FHD": (30, 15),
    "HD": (60, 30, 15),
    "VGA": (100, 60, 30, 15),
}
_INTRINSIC_KEYS = ("fx", "fy", "cx", "cy")
_DISTORTION_KEYS = ("k1", "k2", "p1", "p2", "k3")


@dataclass(frozen=True)
class EyeIntrinsics:
    K: NDArray[np.float64]
    dist: NDArray[np.float64]  # k1 k2 p1 p2 k3 (OpenCV order)


@dataclass(frozen=True)
class StereoCalibration:
    """One resolution's factory calibration: both eyes and the stereo extrinsics (OpenCV conventions)."""

    resolution: str
    size: tuple[int, int]  # per-eye (width, height)
    left: EyeIntrinsics
    right: EyeIntrinsics
    R: NDArray[np.float64]  # left -> right rotation
    T: NDArray[np.float64]  # left -> right translation, m
    serial: str = ""

    @property
    def baseline_m(self) -> float:
        return float(np.linalg.norm(self.T))


def _float(cp: configparser.ConfigParser, path: Path, section: str, key: str, default: float | None = None) -> float:
    if not cp.has_section(section):
        raise ConfigError(str(path), section, "section missing")
    raw = cp.get(section, key, fallback=None)
    if raw is None:
        if default is not None:
            return default
        raise ConfigError(str(path), f"{section}.{key}", "missing")
    try:
        v = float(raw.strip())
    except ValueError:
        raise ConfigError(str(path), f"{section}.{key}", f"not a number: {raw!r}") from None
    if not math.isfinite(v):
        raise ConfigError(str(path), f"{section}.{key}", f"not finite: {raw!r}")
    return v


def _eye(cp: configparser.ConfigParser, path: Path, section: str, size: tuple[int, int]) -> EyeIntrinsics:
    fx, fy, cx, cy = (_float(cp, path, section, k) for k in _INTRINSIC_KEYS)
    if fx <= 0 or fy <= 0:
        raise ConfigError(str(path), f"{section}.fx", "focal lengths must be positive")
    w, h = size
    if not (0 < cx < w and 0 < cy < h):
        raise ConfigError(str(path), f"{section}.cx", f"principal point ({cx}, {cy}) outside a {w}x{h} image")
    dist = np.array([_float(cp, path, section, k, 0.0) for k in _DISTORTION_KEYS])
    K = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
    return EyeIntrinsics(K, dist)


def read_zed_conf(path: Path | str, resolution: str) -> StereoCalibration:
    """Parse one resolution of a ZED calibration file; ConfigError names the file and the field."""
    path = Path(path)
    res = resolution.upper()
    if res not in RESOLUTIONS:
        raise ConfigError(str(path), "resolution",
                          f"unknown ZED resolution {resolution!r} (one of {list(RESOLUTIONS)})")
    cp = configparser.ConfigParser(interpolation=None)
    cp.optionxform = str.lower  # type: ignore[assignment,method-assign]
    try:
        text = path.read_text()
    except FileNotFoundError:
        raise ConfigError(str(path), "<file>", "no such file") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(str(path), "<file>", str(exc)) from None
    try:
        cp.read_string(text, source=str(path))
    except configparser.Error as exc:
        raise ConfigError(str(path), "<file>", f"not a ZED calibration file: {exc}".splitlines()[0]) from None
    cp_sections = {s.upper(): s for s in cp.sections()}
    # Section names are case-sensitive in configparser; ZED files use upper case but be lenient.
    norm = configparser.ConfigParser(interpolation=None)
    norm.optionxform = str.lower  # type: ignore[assignment,method-assign]
    for up, orig in cp_sections.items():
        norm[up] = dict(cp[orig])
    size = RESOLUTIONS[res]
    left = _eye(norm, path, f"LEFT_CAM_{res}", size)
    right = _eye(norm, path, f"RIGHT_CAM_{res}", size)
    st = "STEREO"
    baseline = _float(norm, path, st, "baseline")
    if not 10.0 < baseline < 1000.0:
        raise ConfigError(str(path), f"{st}.Baseline", f"{baseline} mm is not a stereo baseline")
    ty = _float(norm, path, st, "ty", 0.0)
    tz = _float(norm, path, st, "tz", 0.0)
    rvec = np.array([_float(norm, path, st, f"{k}_{res.lower()}", 0.0) for k in ("rx", "cv", "rz")])
    if np.linalg.norm(rvec) > 0.2:
        raise ConfigError(str(path), f"{st}.RX/CV/RZ_{res}", "stereo rotation above 0.2 rad is not a ZED")
    R, _ = cv2.Rodrigues(rvec.reshape(3, 1))
    T = -np.array([baseline, ty, tz]) / 1000.0
    serial = path.stem[2:] if path.stem.upper().startswith("SN") else path.stem
    return StereoCalibration(res, size, left, right, np.asarray(R, dtype=float), T, serial)


@dataclass
class Rectification:
    """Rectification of one stereo calibration: maps for both eyes and the rectified geometry.

    In rectified images both eyes share focal length ``f`` and principal point; the rows are
    epipolar lines, and a point at depth Z has disparity ``f * baseline / Z``. ``R1`` rotates the
    left camera's coordinates into the rectified left camera's.
    """

    calib: StereoCalibration
    f: float
    cx: float
    cy: float
    cx_right: float
    baseline_m: float
    R1: NDArray[np.float64]
    maps_left: tuple[Image, Image] = field(repr=False)
    maps_right: tuple[Image, Image] = field(repr=False)
    _float_maps: dict[str, tuple[Image, Image]] = field(default_factory=dict, repr=False)
    P1: NDArray[np.float64] = field(default_factory=lambda: np.eye(3, 4))
    P2: NDArray[np.float64] = field(default_factory=lambda: np.eye(3, 4))
    R2: NDArray[np.float64] = field(default_factory=lambda: np.eye(3))  # the right eye's rectifying rotation

    @staticmethod
    def build(calib: StereoCalibration) -> Rectification:
        w, h = calib.size
        R1, R2, P1, P2, _Q, _, _ = cv2.stereoRectify(
            calib.left.K, calib.left.dist, calib.right.K, calib.right.dist, (w, h), calib.R, calib.T.reshape(3, 1),
            flags=cv2.CALIB_ZERO_DISPARITY, alpha=0.0,
        )
        ml = cv2.initUndistortRectifyMap(calib.left.K, calib.left.dist, R1, P1, (w, h), cv2.CV_16SC2)
        mr = cv2.initUndistortRectifyMap(calib.right.K, calib.right.dist, R2, P2, (w, h), cv2.CV_16SC2)
        rect = Rectification(
            calib=calib, f=float(P1[0, 0]), cx=float(P1[0, 2]), cy=float(P1[1, 2]), cx_right=float(P2[0, 2]),
            baseline_m=float(-P2[0, 3] / P2[0, 0]), R1=np.asarray(R1, dtype=float),
            maps_left=(ml[0], ml[1]), maps_right=(mr[0], mr[1]), P1=np.asarray(P1), P2=np.asarray(P2),
            R2=np.asarray(R2, dtype=float),
        )
        fl = cv2.initUndistortRectifyMap(calib.left.K, calib.left.dist, R1, P1, (w, h), cv2.CV_32FC1)
        fr = cv2.initUndistortRectifyMap(calib.right.K, calib.right.dist, R2, P2, (w, h), cv2.CV_32FC1)
        rect._float_maps = {"left": (fl[0], fl[1]), "right": (fr[0], fr[1])}
        return rect

    def float_maps(self, eye: str) -> tuple[Image, Image]:
        """Per-pixel source coordinates (x, y) of the rectified image in the raw image of ``eye``."""
        return self._float_maps[eye]

    def scaled_maps(self, eye: str, scale: float) -> tuple[Image, Image]:
        """Maps that rectify and shrink by ``scale`` in one remap (the background model's input)."""
        mx, my = self._float_maps[eye]
        w, h = self.calib.size
        sw, sh = max(1, round(w * scale)), max(1, round(h * scale))
        # Sample the full-resolution map at the centres of the shrunk image's pixels.
        xs = (np.arange(sw, dtype=np.float32) + 0.5) / scale - 0.5
        ys = (np.arange(sh, dtype=np.float32) + 0.5) / scale - 0.5
        gx, gy = np.meshgrid(xs, ys)
        sx = cv2.remap(mx, gx, gy, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        sy = cv2.remap(my, gx, gy, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        m1, m2 = cv2.convertMaps(sx, sy, cv2.CV_16SC2)
        return m1, m2

    def rectify(self, left: Image, right: Image) -> tuple[Image, Image]:
        """Rectify whole images (calibration, display); detection rectifies only what it needs."""
        lo = cv2.remap(left, *self.maps_left, cv2.INTER_LINEAR)
        ro = cv2.remap(right, *self.maps_right, cv2.INTER_LINEAR)
        return lo, ro

    def rectify_roi(self, eye: str, raw: Image, win: tuple[int, int, int, int]) -> Image:
        """The rectified image's window (x0, y0, x1, y1) of ``eye``, sampled from the raw image."""
        x0, y0, x1, y1 = win
        m1, m2 = self.maps_left if eye == "left" else self.maps_right
        return cv2.remap(raw, m1[y0:y1, x0:x1], m2[y0:y1, x0:x1], cv2.INTER_LINEAR)

    def triangulate(self, xl: float, yl: float, xr: float) -> tuple[NDArray[np.float64], float] | None:
        """Rectified left-camera position of a point seen at (xl, yl) left and xr right, and its depth."""
        d = (xl - self.cx) - (xr - self.cx_right)
        if d <= 0.0:
            return None
        Z = self.f * self.baseline_m / d
        return np.array([(xl - self.cx) * Z / self.f, (yl - self.cy) * Z / self.f, Z]), Z
