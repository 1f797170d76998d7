"""The rig's settings: detection thresholds, noise model, court volume, extrinsics file."""

from __future__ import annotations

import datetime as dt
import math
from pathlib import Path
from typing import Any, Literal

import numpy as np
import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator

from esther_shared.config import ConfigError, read_mapping
from esther_shared.geometry import Pose, matrix_to_rpy

Coeffs = tuple[float, float, float]


class DetectionSettings(BaseModel):
    model_config = ConfigDict(extra="forbid")

    # REFERENCE.md (ESTHER's code): H 10-25, S 170-255, V 170-255 for an orange ball, OpenCV units.
    hsv_low: tuple[int, int, int] = (10, 170, 170)
    hsv_high: tuple[int, int, int] = (25, 255, 255)
    # Looser bounds used only to grow a found blob at full resolution, so that the shaded limb of
    # the ball counts and the centroid is not pulled toward the lit side.
    refine_hsv_low: tuple[int, int, int] = (5, 90, 60)
    refine_hsv_high: tuple[int, int, int] = (30, 255, 255)
    # ESTHER's code: MOG2 history 100, varThreshold 50 (it ran on the FHD frame shrunk x0.4).
    mog2_history: int = Field(default=100, ge=1)
    mog2_var_threshold: float = Field(default=50.0, gt=0.0)
    # The background model's scale. None: the power of 1/2 that brings the eye's width nearest
    # background_width_px (HD x1/8, VGA x1/4, FHD and 2K x1/16): MOG2 costs ~20 ns a pixel, and
    # six rigs on two cores leave each ~1 ms for it. Shrinking averages pixels (as binning), so a
    # far ball 2.5 px across is still 7 % of one small pixel's colour, a change MOG2 sees.
    shrink: float | None = Field(default=None, gt=0.01, le=1.0)
    background_width_px: int = Field(default=160, ge=16)
    # OpenCV's floor on the model's variance is 4 DN^2 (a change of 14 DN is needed at
    # varThreshold 50); an average of 64 pixels has 1/64 of the sensor's noise variance (2.8 DN
    # -> 0.35 DN), so a floor of 1 DN^2 (7 DN, still 20 sigma) lets a far ball's diluted colour through.
    mog2_var_min: float = Field(default=1.0, gt=0.0)
    # A new mixture component's variance (OpenCV: 15 DN^2). The small frame's own noise is ~0.1 DN^2:
    # starting lower lets the model settle to its floor within a few seconds of frames, not tens.
    mog2_var_init: float = Field(default=4.0, gt=0.0)
    # Morphology on the motion mask: a 3x3 dilation joins the small pixels a ball straddles and
    # covers its full-resolution pixels. No opening by default: at the background model's scale a
    # far ball is one pixel, which an opening would erase; speckle is removed instead by the
    # orange test at full resolution (min_core_area_px).
    open_kernel_px: int = Field(default=1, ge=1, le=7)
    dilate_kernel_px: int = Field(default=3, ge=1, le=9)
    max_area_px: int = Field(default=4000, ge=1, description="moving blob area at the small scale, px")
    max_moving_blobs: int = Field(default=8, ge=1, le=64, description="moving blobs per eye tested for orange")
    refine_margin_px: float = Field(default=3.0, ge=0.0, description="around a moving blob's window, full-res px")
    min_core_area_px: int = Field(default=2, ge=1, description="strictly orange moving pixels, full resolution")
    # A blob must have raised R - B of a small pixel under it above the background this much: a far
    # ball 7 % of a small pixel over the blue court raises it ~20 DN; a still cone a person walks
    # past does not (its pixels get less orange). The small frame's noise in R - B is ~0.5 DN.
    min_orange_gain_dn: float = Field(default=3.0, ge=0.0)
    max_candidates: int = Field(default=4, ge=1, le=16, description="blobs per eye tried for a stereo match")
    # How the right eye is searched. "epipolar": along the rectified rows of the left eye's moving
    # orange candidates (the disparities of depths from min_depth_m out), at full resolution; the
    # left's background model has already said they move, and the right's whole-frame pass (its
    # shrink and MOG2, ~40 % of a pair's detection) is saved. "both": each eye's own pipeline.
    stereo_search: Literal["epipolar", "both"] = "epipolar"
    min_depth_m: float = Field(default=1.0, gt=0.1, description="nearest ball searched for in the right eye")
    # Half-size of the search window around the predicted position, as a fraction of the image
    # width: a ball at 30 m/s and 5 m moves ~190 px (0.1 of the width) between frames at 30 fps.
    search_window_frac: float = Field(default=0.125, gt=0.0, le=1.0)
    lost_after_frames: int = Field(default=3, ge=1)
    # Rectified rows of the two eyes' centroids must agree this well (blur and noise ~0.5 px).
    epipolar_tol_px: float = Field(default=2.0, gt=0.0)
    min_disparity_px: float = Field(default=1.0, gt=0.0)
    max_radius_ratio: float = Field(default=1.8, gt=1.0, description="left/right apparent size mismatch allowed")
    min_refined_area_px: int = Field(default=6, ge=1, description="full-resolution blob area, px")
    # A ball at stereo depth Z looks f * 0.0335 / Z px in radius. Motion blur stretches it (a
    # 30 m/s ball over a 4 ms exposure: ~1.8x the area-equivalent radius), pixelisation inflates a
    # 1 px ball by ~1.5x; an orange cone or shirt at the same depth is several times larger.
    size_ratio_range: tuple[float, float] = (0.5, 2.5)


class NoiseModel(BaseModel):
    """Variance per rectified-camera axis: sigma^2 = a D^2 + b D + c (m^2), D the depth in m.

    Defaults: fitted by ``esther calibrate noise --sim`` (rig1 of the simulated court, FHD, the
    true pose, rail 2.8-11.4 m; non-negative fit): sigma_lateral ~ 0.46 mm per metre of depth,
    sigma_depth ~ 1.0 cm per metre (10 cm at 10 m). A stereo rig's depth error grows as
    D^2 / (f B), its lateral error as D / f: the depth variance is ~500 times the lateral one.
    A rig's own fit also carries its extrinsics' error (a few cm laterally).
    """

    model_config = ConfigDict(extra="forbid")

    lateral: Coeffs = (2.1e-7, 0.0, 0.0)
    depth: Coeffs = (1.0e-4, 0.0, 0.0)
    # Floors keep a fitted quadratic from going to zero or negative inside its range.
    min_sigma_lateral_m: float = Field(default=0.002, gt=0.0)
    min_sigma_depth_m: float = Field(default=0.01, gt=0.0)
    # The rectified focal length (px) the coefficients were fitted at (FHD: 1058). Errors are a
    # matter of pixels: at another resolution the variances scale by (this / f)^2, so the FHD fit
    # serves a VGA rig (f ~370) with ~8x the variance.
    reference_focal_px: float | None = Field(default=1058.0, gt=0.0)

    @staticmethod
    def _eval(c: Coeffs, D: float, floor: float) -> float:
        return max(c[0] * D * D + c[1] * D + c[2], floor * floor)

    def variances(self, D: float, focal_px: float | None = None) -> tuple[float, float, float]:
        k = 1.0
        if focal_px is not None and self.reference_focal_px is not None:
            k = (self.reference_focal_px / focal_px) ** 2
        lat = self._eval(self.lateral, D, self.min_sigma_lateral_m) * k
        return lat, lat, self._eval(self.depth, D, self.min_sigma_depth_m) * k


class CourtVolume(BaseModel):
    """Fixes outside this box (world frame, m) are rejected: a whole court plus run-off."""

    model_config = ConfigDict(extra="forbid")

    x_m: tuple[float, float] = (-6.0, 30.0)
    y_m: tuple[float, float] = (-10.0, 10.0)
    z_m: tuple[float, float] = (-0.1, 8.0)

    def contains(self, p: np.ndarray) -> bool:
        return bool(self.x_m[0] <= p[0] <= self.x_m[1] and self.y_m[0] <= p[1] <= self.y_m[1]
                    and self.z_m[0] <= p[2] <= self.z_m[1])


class ConsistencySettings(BaseModel):
    model_config = ConfigDict(extra="forbid")

    # A served ball tops out near 60 m/s; anything that moved faster since the last fix is a mismatch.
    max_speed_mps: float = Field(default=60.0, gt=0.0)
    gate_sigma: float = Field(default=4.0, gt=0.0, description="allowance for noise, in combined sigmas")
    # After this long without a fix the previous one says nothing about the next.
    max_gap_s: float = Field(default=0.5, gt=0.0)
    reacquire_after: int = Field(default=3, ge=1, description="consecutive rejections that start a new track")
    # A new track's fixes are published from the confirm_after-th consistent one on. 2 drops the
    # single-frame fixes of a still orange cone a passer-by keeps uncovering (its pixels new to a
    # background model the person has been part of: ~1 every 3 s with the sim camera's person
    # and cone seen from rig1 at HD), at the cost of every flight's first frame (40 ms at 25 Hz,
    # and the recall goal for balls >= 10 px); the fusion gates isolated fixes anyway, so 1.
    confirm_after: int = Field(default=1, ge=1)


# ---------------------------------------------------------------------------------------------
# Extrinsics file


class Extrinsics(BaseModel):
    """Pose of the rig's LEFT camera optical frame (OpenCV: x right, y down, z forward) in the world."""

    model_config = ConfigDict(extra="forbid")

    rig_id: str
    position_m: tuple[float, float, float]
    rotation: tuple[tuple[float, float, float], tuple[float, float, float], tuple[float, float, float]]
    reprojection_error_px: float | None = None
    tags_used: int | None = None
    frames_used: int | None = None
    created: str | None = None
    method: str = ""

    @field_validator("rotation")
    @classmethod
    def _orthonormal(cls, v: Any) -> Any:
        R = np.asarray(v, dtype=float)
        if not np.all(np.isfinite(R)) or np.abs(R @ R.T - np.eye(3)).max() > 1e-4 or np.linalg.det(R) < 0.99:
            raise ValueError("must be a rotation matrix (orthonormal, det +1)")
        return v

    @field_validator("position_m")
    @classmethod
    def _finite(cls, v: Any) -> Any:
        if not all(math.isfinite(x) for x in v):
            raise ValueError("must be finite")
        return v

    def pose(self) -> Pose:
        return Pose(np.asarray(self.rotation, dtype=float), np.asarray(self.position_m, dtype=float))

    @staticmethod
    def from_pose(rig_id: str, pose: Pose, **fields: Any) -> Extrinsics:
        R = pose.R
        return Extrinsics(rig_id=rig_id, position_m=tuple(float(x) for x in pose.t),
                          rotation=tuple(tuple(float(x) for x in row) for row in R),
                          created=dt.datetime.now(dt.UTC).isoformat(timespec="seconds"), **fields)


def load_extrinsics(path: Path | str) -> Extrinsics:
    p = Path(path)
    data = read_mapping(p)
    try:
        return Extrinsics.model_validate(data)
    except ValidationError as exc:
        err = exc.errors(include_url=False)[0]
        loc = ".".join(str(x) for x in err.get("loc", ())) or "<file>"
        raise ConfigError(str(p), loc, err.get("msg", "invalid")) from None


def write_extrinsics(path: Path | str, ext: Extrinsics) -> None:
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    data = ext.model_dump()
    data["position_m"] = list(data["position_m"])
    data["rotation"] = [list(r) for r in data["rotation"]]
    roll, pitch, yaw = matrix_to_rpy(np.asarray(ext.rotation))
    header = (f"# Rig {ext.rig_id}: left camera optical frame in the world (p_world = rotation @ p_cam + position_m)\n"
              f"# world rpy of the optical frame (rad): {roll:.5f} {pitch:.5f} {yaw:.5f}\n")
    p.write_text(header + yaml.safe_dump(data, sort_keys=False))
