"""Frames drawn here, independent of the simulator: a textured background and an orange ball
projected through a pinhole stereo pair, and a ZED calibration file written by hand."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import cv2
import numpy as np
import pytest

from esther_shared.geometry import Pose, look_at

F_FHD = 1060.0
BASELINE_M = 0.12
BALL_R = 0.0335
SIZES = {"FHD": (1920, 1080), "HD": (1280, 720), "VGA": (672, 376), "2K": (2208, 1242)}
SCALE = {"FHD": 1.0, "HD": 2.0 / 3.0, "VGA": 0.35, "2K": 1.15}

CONF_TEMPLATE = """[LEFT_CAM_{res}]
fx={fx}
fy={fy}
cx={cx}
cy={cy}
k1={k1}
k2=0.0
p1=0.0
p2=0.0
k3=0.0

[RIGHT_CAM_{res}]
fx={fx}
fy={fy}
cx={cx}
cy={cy}
k1={k1}
k2=0.0
p1=0.0
p2=0.0
k3=0.0
"""


def write_conf(path: Path, k1: float = 0.0, baseline_mm: float = 120.0) -> Path:
    parts = []
    for res, (w, h) in SIZES.items():
        s = SCALE[res]
        parts.append(CONF_TEMPLATE.format(res=res, fx=F_FHD * s, fy=F_FHD * s, cx=w / 2 - 0.5, cy=h / 2 - 0.5, k1=k1))
    stereo = [f"[STEREO]\nBaseline={baseline_mm}\nTY=0.0\nTZ=0.0"]
    for res in SIZES:
        stereo.append(f"CV_{res}=0.0\nRX_{res}=0.0\nRZ_{res}=0.0")
    path.write_text("\n".join(parts) + "\n" + "\n".join(stereo) + "\n\n[MISC]\nSensor_ID=1\n")
    return path


class Drawer:
    """Pinhole stereo pair (no distortion, parallel eyes) looking from ``pose``."""

    def __init__(self, res: str = "VGA", pose: Pose | None = None, seed: int = 0) -> None:
        self.w, self.h = SIZES[res]
        self.f = F_FHD * SCALE[res]
        self.cx, self.cy = self.w / 2 - 0.5, self.h / 2 - 0.5
        self.pose = pose or look_at((0.0, 0.0, 1.0), (10.0, 0.0, 1.0))
        rng = np.random.default_rng(seed)
        tex = rng.integers(40, 140, size=(self.h // 8 + 1, self.w // 8 + 1, 3), dtype=np.uint8)
        tex[..., 0] = np.clip(tex[..., 0].astype(int) + 60, 0, 255)  # bluish court, never orange
        self.background = cv2.resize(tex, (self.w, self.h), interpolation=cv2.INTER_LINEAR)
        self.rng = rng

    def project(self, p_world: np.ndarray, eye: str) -> tuple[float, float, float] | None:
        pc = self.pose.inverse().apply(np.asarray(p_world, dtype=float))
        if eye == "right":
            pc = pc - np.array([BASELINE_M, 0.0, 0.0])
        if pc[2] <= 0.1:
            return None
        return (self.f * pc[0] / pc[2] + self.cx, self.f * pc[1] / pc[2] + self.cy, self.f * BALL_R / pc[2])

    def eye(self, eye: str, balls: list[np.ndarray], noise: float = 2.0,
            extra: Callable[[np.ndarray], None] | None = None) -> np.ndarray:
        img = self.background.copy()
        for p in balls:
            pr = self.project(p, eye)
            if pr is None:
                continue
            u, v, r = pr
            ss = 8  # supersampled disc: an antialiased edge, exact centroid
            x0, y0 = int(u - r - 2), int(v - r - 2)
            x1, y1 = int(u + r + 3), int(v + r + 3)
            x0c, y0c, x1c, y1c = max(x0, 0), max(y0, 0), min(x1, self.w), min(y1, self.h)
            if x1c <= x0c or y1c <= y0c:
                continue
            ys, xs = np.mgrid[y0c * ss:y1c * ss, x0c * ss:x1c * ss]
            inside = ((xs + 0.5) / ss - 0.5 - u) ** 2 + ((ys + 0.5) / ss - 0.5 - v) ** 2 <= r * r
            cov = inside.reshape(y1c - y0c, ss, x1c - x0c, ss).mean(axis=(1, 3))[..., None]
            orange = np.array([20, 120, 245], np.float32)  # BGR, H ~ 15, S ~ 235, V ~ 245
            patch = img[y0c:y1c, x0c:x1c].astype(np.float32)
            img[y0c:y1c, x0c:x1c] = np.clip(patch * (1 - cov) + orange * cov, 0, 255).astype(np.uint8)
        if extra is not None:
            extra(img)
        if noise > 0:
            img = np.clip(img.astype(np.float32) + self.rng.normal(0, noise, img.shape), 0, 255).astype(np.uint8)
        return img

    def pair(self, balls: list[np.ndarray], **kw: object) -> tuple[np.ndarray, np.ndarray]:
        return self.eye("left", balls, **kw), self.eye("right", balls, **kw)  # type: ignore[arg-type]


@pytest.fixture
def conf_path(tmp_path: Path) -> Path:
    return write_conf(tmp_path / "SN12345.conf")


@pytest.fixture
def drawer() -> Drawer:
    return Drawer("VGA")


def write_recording(folder: Path, drawer: Drawer, balls_at: Callable[[float], list[np.ndarray]], n: int, *,
                    fps: float = 30.0, t0: float = 100.0) -> list[float]:
    """Side-by-side PNGs named by their capture stamp (s), as `esther record` would leave them."""
    folder.mkdir(parents=True, exist_ok=True)
    stamps = []
    for k in range(n):
        t = round(t0 + k / fps, 6)
        left, right = drawer.pair(balls_at(t))
        cv2.imwrite(str(folder / f"{t:.6f}.png"), np.hstack([left, right]))
        stamps.append(t)
    return stamps


def write_rig_config(folder: Path, drawer: Drawer, source: Path, conf: Path, res: str = "VGA") -> Path:
    """A rig config for a recording: replay camera, the ZED file, extrinsics = the drawer's pose."""
    import yaml

    from esther_camera_rig.config import Extrinsics, write_extrinsics

    ext = folder / "rig1.extrinsics.yaml"
    write_extrinsics(ext, Extrinsics.from_pose("rig1", drawer.pose))
    cfg = folder / "rig1.yaml"
    cfg.write_text(yaml.safe_dump({
        "instance": "rig1",
        "camera": {"type": "replay", "source": str(source), "resolution": res, "fps": 30.0},
        "calibration_file": str(conf), "extrinsics_file": str(ext)}))
    return cfg


def ball_path(t: float) -> list[np.ndarray]:
    """A ball crossing the drawer's default view 2-3 m away (6-9 px radius at VGA), after 100.3 s."""
    if t < 100.3:
        return []
    u = t - 100.3
    return [np.array([3.0 - 1.5 * u, -0.6 + 1.2 * u, 1.0 + 0.5 * u])]


@pytest.fixture
def tools() -> dict[str, object]:
    """Helpers for tests (conftest modules cannot be imported under --import-mode=importlib)."""
    return {"Drawer": Drawer, "write_conf": write_conf, "write_recording": write_recording,
            "write_rig_config": write_rig_config, "ball_path": ball_path}
