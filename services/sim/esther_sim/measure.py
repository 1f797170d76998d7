"""The simulated rigs' measurement model: detections drawn from a noise model, not rendered images.

Two models:

- ``stereo`` (the rigs' own): the ball centre is projected into both eyes of a rectified stereo
  pair (left optical frame: OpenCV, z forward, x right, y down; the right eye ``baseline_m`` along
  +x), each centroid is perturbed by ``centroid_px`` (no less than 0.5 px per eye), and the point is
  triangulated back from the noisy centroids. Depth error therefore grows as Z^2 sigma_d / (f B)
  while the lateral error grows as Z sigma / f: tens of times smaller at court distances. The
  reported covariance is the honest one, J diag(sigma^2) J^T of the triangulation at the measured
  pixels, rotated into the world by the rig's *believed* pose.
- ``original``: ESTHER's documented model (REFERENCE.md): independent per world axis, variance
  a D^2 + b D + c with D the distance along the optical axis, nearly isotropic; the noise is drawn
  from that covariance, which is also the one reported.

Both see the world through the rig's calibration error (a fixed pose error drawn once per rig:
about 1 cm and 0.2 deg) and stamp with the rig's clock (a fixed offset, about 2 ms): neither is in
the reported covariance, as on a real court. A ball outside either eye's image (or behind, or too
far for a disparity) is not detected.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from esther_shared import schemas as s
from esther_shared.court import BALL_RADIUS_M
from esther_shared.geometry import Pose, look_at, rodrigues

F64 = NDArray[np.float64]
MIN_CENTROID_PX = 0.5


@dataclass(frozen=True)
class RigGeometry:
    """One stereo rig: the world pose of its left optical frame and its rectified intrinsics."""

    rig_id: str
    pose: Pose  # world <- left optical frame (believed: what calibration found)
    # ZED2 at 1920x1080 per eye: ~1060 px focal length (110 deg diagonal field of view).
    focal_px: float = 1060.0
    baseline_m: float = 0.12
    width_px: int = 1920
    height_px: int = 1080

    @staticmethod
    def aimed(rig_id: str, eye: ArrayLike, target: ArrayLike, focal_px: float = 1060.0) -> RigGeometry:
        return RigGeometry(rig_id, look_at(eye, target), focal_px=focal_px)


@dataclass(frozen=True)
class NoiseSettings:
    model: Literal["stereo", "original"] = "stereo"
    centroid_px: float = 0.5  # per eye, per axis: sub-pixel blob centroid of a ~6 px ball
    calib_position_m: float = 0.01  # the norm of the rig's position error, on average
    calib_rotation_deg: float = 0.2  # the angle of its rotation error, on average
    clock_offset_s: float = 0.002  # std of the rig clock's offset to the court clock
    # ESTHER's documented defaults (settings.yaml): variance = a D^2 + b D + c, m^2.
    original_xy: tuple[float, float, float] = (0.000296, 0.00156, 0.01)
    original_z: tuple[float, float, float] = (0.00104, 0.000444, 0.01)
    margin_px: float = 2.0  # the whole blob must be inside the image, not only its centre
    max_depth_m: float = 40.0

    def __post_init__(self) -> None:
        if not self.centroid_px >= MIN_CENTROID_PX:
            raise ValueError(f"centroid_px must be at least {MIN_CENTROID_PX} px (got {self.centroid_px})")


def original_covariance(depth_m: float, ns: NoiseSettings) -> F64:
    """ESTHER's documented per-axis variance (world axes), m^2."""
    ax, bx, cx = ns.original_xy
    az, bz, cz = ns.original_z
    d = depth_m
    vxy = ax * d * d + bx * d + cx
    vz = az * d * d + bz * d + cz
    return np.diag([vxy, vxy, vz])


def stereo_covariance(u_l: float, v: float, disparity: float, geo: RigGeometry, sigma_px: float) -> F64:
    """Covariance in the optical frame of the point triangulated from (u_l, v, u_r), m^2.

    ``v`` is the mean of both eyes' row coordinates (rectified: the same row), so its variance is
    sigma^2 / 2; u_l and u_r each carry sigma^2.
    """
    f, B = geo.focal_px, geo.baseline_m
    cx, cy = geo.width_px / 2.0, geo.height_px / 2.0
    d = disparity
    Z = f * B / d
    x, y = u_l - cx, v - cy
    # X = x B / d, Y = y B / d, Z = f B / d with d = u_l - u_r; columns: u_l, v, u_r.
    J = np.array([
        [B / d - x * B / d**2, 0.0, x * B / d**2],
        [-y * B / d**2, B / d, y * B / d**2],
        [-Z / d, 0.0, Z / d],
    ])
    S = np.diag([sigma_px**2, sigma_px**2 / 2.0, sigma_px**2])
    return J @ S @ J.T


@dataclass
class RigMeasurer:
    """One rig's measurement process: its fixed calibration error and clock offset, its noise."""

    geo: RigGeometry
    rng: np.random.Generator
    noise: NoiseSettings = field(default_factory=NoiseSettings)
    seq: int = 0

    def __post_init__(self) -> None:
        ns = self.noise
        # Per-axis std value/sqrt(3): the expected norm of the error is about the stated value.
        dt = self.rng.normal(0.0, ns.calib_position_m / math.sqrt(3.0), 3)
        dr = self.rng.normal(0.0, math.radians(ns.calib_rotation_deg) / math.sqrt(3.0), 3)
        self.calib_error = Pose(rodrigues(dr), dt)
        self.true_pose = self.geo.pose @ self.calib_error  # where the camera really is
        self._world_to_cam = self.true_pose.inverse()
        self.clock_offset_s = float(self.rng.normal(0.0, ns.clock_offset_s))

    def project(self, p_world: ArrayLike) -> tuple[float, float, float, float] | None:
        """(u_left, v, u_right, depth) of a world point, or None if either eye cannot see it."""
        X, Y, Z = self._world_to_cam.apply(np.asarray(p_world, dtype=float))
        g, ns = self.geo, self.noise
        if not 0.3 < Z < ns.max_depth_m:
            return None
        cx, cy = g.width_px / 2.0, g.height_px / 2.0
        u_l = g.focal_px * X / Z + cx
        v = g.focal_px * Y / Z + cy
        u_r = g.focal_px * (X - g.baseline_m) / Z + cx
        m = ns.margin_px + g.focal_px * BALL_RADIUS_M / Z
        if not (m <= v <= g.height_px - m and m <= u_l <= g.width_px - m and m <= u_r <= g.width_px - m):
            return None
        return float(u_l), float(v), float(u_r), float(Z)

    def measure(self, t_capture: float, p_world: ArrayLike) -> s.BallDetection | None:
        """The rig's detection of a ball at ``p_world`` at true time ``t_capture``, or None if unseen."""
        pr = self.project(p_world)
        if pr is None:
            return None
        u_l, v, u_r, Z = pr
        g, ns = self.geo, self.noise
        cx, cy = g.width_px / 2.0, g.height_px / 2.0
        if ns.model == "stereo":
            sig = ns.centroid_px
            nu_l, nv_l, nu_r, nv_r = self.rng.normal(0.0, sig, 4)
            ul, ur = u_l + nu_l, u_r + nu_r
            vl = v + nv_l
            vr = v + nv_r
            d = ul - ur
            if d <= 0.5:
                return None
            # Rectified pair: v is measured in both eyes; the detector averages them.
            vm = 0.5 * (vl + vr)
            Zm = g.focal_px * g.baseline_m / d
            p_cam = np.array([(ul - cx) * Zm / g.focal_px, (vm - cy) * Zm / g.focal_px, Zm])
            cov_cam = stereo_covariance(ul, vm, d, g, sig)
            p_world_m = self.geo.pose.apply(p_cam)  # back into the world through the believed pose
            cov_w = self.geo.pose.rotate_covariance(cov_cam)
            pix_l, pix_r = (float(ul), float(vl)), (float(ur), float(vr))
            depth = float(Zm)
        else:
            p_cam_true = self._world_to_cam.apply(np.asarray(p_world, dtype=float))
            seen = self.geo.pose.apply(p_cam_true)  # the truth as the believed pose places it
            cov_w = original_covariance(Z, ns)
            p_world_m = seen + self.rng.multivariate_normal(np.zeros(3), cov_w)
            pix_l, pix_r, depth = (float(u_l), float(v)), (float(u_r), float(v)), float(Z)
        cov_w = 0.5 * (cov_w + cov_w.T)
        self.seq += 1
        return s.BallDetection(
            rig_id=g.rig_id, seq=self.seq, stamp=float(t_capture + self.clock_offset_s),
            position=(float(p_world_m[0]), float(p_world_m[1]), float(p_world_m[2])),
            covariance=tuple(tuple(float(c) for c in row) for row in cov_w),
            pixel_left=pix_l, pixel_right=pix_r, radius_px=float(g.focal_px * BALL_RADIUS_M / depth),
            depth=depth,
        )


def court_layout(height_m: float = 4.0) -> list[RigGeometry]:
    """Six 4 m tripods around the robot's half, aimed at the flight (used until a layout file exists).

    Three on each side line's outside, from behind the robot to the net, each aimed at a point of
    the usual flight (1 m high), so that rigs at different angles triangulate one another.
    """
    spots = [(-3.0, 6.0), (4.0, 6.5), (10.0, 6.5), (-3.0, -6.0), (4.0, -6.5), (10.0, -6.5)]
    aims = [(3.0, 0.0, 1.0), (4.0, 0.0, 1.0), (6.0, 0.0, 1.0)] * 2
    return [RigGeometry.aimed(f"rig{i + 1}", (x, y, height_m), aim)
            for i, ((x, y), aim) in enumerate(zip(spots, aims, strict=True))]
