"""Stereo ball detection: the pure core of a rig (no bus, no clock; frames and stamps come in).

Per eye: rectify and shrink in one remap (x0.4), MOG2 background subtraction on the shrunk frame,
orange HSV threshold, a morphological opening, connected components; the largest moving orange
blobs are searched first in a window around the predicted position and in the full frame when
not found there (or when the track is lost). Each candidate is refined at full resolution in a
rectified window around it (looser thresholds grown from the blob) to a sub-pixel centroid. The
two eyes' candidates are paired under the epipolar (row) constraint, triangulated from the
disparity, carried into the world through the rig's extrinsics with a covariance from the noise
model, and rejected outside the court volume or when inconsistent with the previous fix.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import cv2
import numpy as np
from numpy.typing import NDArray

from esther_camera_rig.camera import Image
from esther_camera_rig.config import ConsistencySettings, CourtVolume, DetectionSettings, NoiseModel
from esther_camera_rig.zedcalib import Rectification
from esther_shared.court import BALL_RADIUS_M
from esther_shared.geometry import Pose

Box = tuple[int, int, int, int]


@dataclass(frozen=True)
class Blob:
    x: float  # rectified full-resolution centroid, px
    y: float
    radius: float  # sqrt(area / pi), px
    area: float  # full-resolution px


@dataclass
class Fix:
    """One stereo detection: world position, covariance and what it came from."""

    position: NDArray[np.float64]
    covariance: NDArray[np.float64]
    left: Blob
    right: Blob
    depth: float
    rectify_ms: float
    detect_ms: float
    stereo_ms: float
    total_ms: float


@dataclass
class FrameResult:
    fix: Fix | None
    reason: str  # "ok", "no ball", "no stereo match", "outside court", "inconsistent"
    rectify_ms: float = 0.0
    detect_ms: float = 0.0
    stereo_ms: float = 0.0
    total_ms: float = 0.0
    candidates_left: int = 0
    candidates_right: int = 0


@dataclass
class _Track:
    x: float = 0.0
    y: float = 0.0
    vx: float = 0.0
    vy: float = 0.0
    t: float = -math.inf
    misses: int = 1_000_000

    def predict(self, t: float, lost_after: int) -> tuple[float, float] | None:
        if self.misses >= lost_after:
            return None
        dt = t - self.t
        return self.x + self.vx * dt, self.y + self.vy * dt

    def update(self, x: float, y: float, t: float) -> None:
        dt = t - self.t
        if self.misses == 0 and 0.0 < dt < 0.5:
            self.vx, self.vy = (x - self.x) / dt, (y - self.y) / dt
        else:
            self.vx = self.vy = 0.0
        self.x, self.y, self.t, self.misses = x, y, t, 0


class EyeDetector:
    """Candidate balls in one eye's raw image, in rectified full-resolution pixels."""

    def __init__(self, rect: Rectification, eye: str, s: DetectionSettings) -> None:
        self.rect = rect
        self.eye = eye
        self.s = s
        self.size = rect.calib.size
        self.small_maps = rect.scaled_maps(eye, s.shrink)
        self.small_size = (self.small_maps[0].shape[1], self.small_maps[0].shape[0])
        self.mog2 = cv2.createBackgroundSubtractorMOG2(history=s.mog2_history, varThreshold=s.mog2_var_threshold,
                                                       detectShadows=False)
        self.open_kernel = np.ones((s.open_kernel_px, s.open_kernel_px), np.uint8)
        self.dilate_kernel = np.ones((s.dilate_kernel_px, s.dilate_kernel_px), np.uint8)
        self.grow_kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (5, 5))
        self.lo = np.array(s.hsv_low, np.uint8)
        self.hi = np.array(s.hsv_high, np.uint8)
        self.rlo = np.array(s.refine_hsv_low, np.uint8)
        self.rhi = np.array(s.refine_hsv_high, np.uint8)
        self.track = _Track()
        self.last_rectify_ms = 0.0

    def shrink(self, raw: Image) -> Image:
        return cv2.remap(raw, self.small_maps[0], self.small_maps[1], cv2.INTER_LINEAR)

    def _blobs_in(self, small: Image, fg: Image, win: Box) -> list[tuple[float, float, float, Box]]:
        """(area, cx, cy, bbox) of moving orange blobs in the shrunk window (x0, y0, x1, y1)."""
        x0, y0, x1, y1 = win
        sub = small[y0:y1, x0:x1]
        if sub.size == 0:
            return []
        hsv = cv2.cvtColor(sub, cv2.COLOR_BGR2HSV)
        mask = cv2.inRange(hsv, self.lo, self.hi)
        cv2.bitwise_and(mask, fg[y0:y1, x0:x1], dst=mask)
        n, _labels, stats, cents = cv2.connectedComponentsWithStats(mask, connectivity=8)
        out = []
        for i in range(1, n):
            area = float(stats[i, cv2.CC_STAT_AREA])
            if self.s.min_area_px <= area <= self.s.max_area_px:
                bx, by, bw, bh = (int(stats[i, k]) for k in (cv2.CC_STAT_LEFT, cv2.CC_STAT_TOP,
                                                              cv2.CC_STAT_WIDTH, cv2.CC_STAT_HEIGHT))
                out.append((area, float(cents[i, 0]) + x0, float(cents[i, 1]) + y0, (bx + x0, by + y0, bw, bh)))
        out.sort(key=lambda b: -b[0])
        return out

    def _refine(self, raw: Image, bbox: Box) -> Blob | None:
        """Sub-pixel centroid at full resolution, from the blob's rectified neighbourhood."""
        sc = self.s.shrink
        bx, by, bw, bh = bbox
        W, H = self.size
        margin = 3.0 / sc
        x0 = max(0, math.floor(bx / sc - margin))
        y0 = max(0, math.floor(by / sc - margin))
        x1 = min(W, math.ceil((bx + bw) / sc + margin))
        y1 = min(H, math.ceil((by + bh) / sc + margin))
        if x1 - x0 < 2 or y1 - y0 < 2:
            return None
        roi = self.rect.rectify_roi(self.eye, raw, (x0, y0, x1, y1))
        hsv = cv2.cvtColor(roi, cv2.COLOR_BGR2HSV)
        core = cv2.inRange(hsv, self.lo, self.hi)
        n, labels, stats, _ = cv2.connectedComponentsWithStats(core, connectivity=8)
        if n <= 1:
            return None
        k = 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))
        ball = (labels == k).astype(np.uint8)
        # Grow the core by the looser thresholds, but only within a few pixels of it: the shaded
        # limb counts, an orange-ish background next to the ball does not.
        loose = cv2.inRange(hsv, self.rlo, self.rhi)
        near = cv2.dilate(ball, self.grow_kernel)
        grown = cv2.bitwise_and(loose, loose, mask=near)
        grown = cv2.bitwise_or(grown, ball * 255)
        m = cv2.moments(grown, binaryImage=True)
        if m["m00"] < self.s.min_refined_area_px:
            return None
        cx, cy = m["m10"] / m["m00"] + x0, m["m01"] / m["m00"] + y0
        return Blob(cx, cy, math.sqrt(m["m00"] / math.pi), m["m00"])

    def detect(self, raw: Image, t: float) -> tuple[list[Blob], float, float]:
        """Candidates (largest first), and the ms spent rectifying and detecting."""
        t0 = time.perf_counter()
        small = self.shrink(raw)
        t1 = time.perf_counter()
        fg = self.mog2.apply(small)
        if self.s.open_kernel_px > 1:
            fg = cv2.morphologyEx(fg, cv2.MORPH_OPEN, self.open_kernel)
        if self.s.dilate_kernel_px > 1:
            fg = cv2.dilate(fg, self.dilate_kernel)
        sw, sh = self.small_size
        found = []
        pred = self.track.predict(t, self.s.lost_after_frames)
        if pred is not None:
            r = self.s.search_window_frac * self.size[0] * self.s.shrink
            px, py = pred[0] * self.s.shrink, pred[1] * self.s.shrink
            wx0, wy0 = max(0, int(px - r)), max(0, int(py - r))
            wx1, wy1 = min(sw, int(px + r) + 1), min(sh, int(py + r) + 1)
            found = self._blobs_in(small, fg, (wx0, wy0, wx1, wy1))
        if not found:
            found = self._blobs_in(small, fg, (0, 0, sw, sh))
        blobs = []
        for _, _, _, bbox in found[: self.s.max_candidates]:
            b = self._refine(raw, bbox)
            if b is not None:
                blobs.append(b)
        blobs.sort(key=lambda b: -b.area)
        t2 = time.perf_counter()
        return blobs, (t1 - t0) * 1e3, (t2 - t1) * 1e3


@dataclass
class _LastFix:
    position: NDArray[np.float64]
    covariance: NDArray[np.float64]
    t: float
    rejections: int = 0


@dataclass
class StereoDetector:
    """A rig's whole pipeline. ``process(left_raw, right_raw, stamp)`` -> FrameResult."""

    rect: Rectification
    camera_pose: Pose  # left camera optical frame (unrectified) in the world
    settings: DetectionSettings = field(default_factory=DetectionSettings)
    noise: NoiseModel = field(default_factory=NoiseModel)
    volume: CourtVolume = field(default_factory=CourtVolume)
    consistency: ConsistencySettings = field(default_factory=ConsistencySettings)

    def __post_init__(self) -> None:
        self.left = EyeDetector(self.rect, "left", self.settings)
        self.right = EyeDetector(self.rect, "right", self.settings)
        # Rectified left camera in the world: p_cam = R1^T p_rect.
        self.rect_pose = Pose(self.camera_pose.R @ self.rect.R1.T, self.camera_pose.t)
        self._last: _LastFix | None = None

    def _pair(self, lb: list[Blob], rb: list[Blob]) -> tuple[Blob, Blob] | None:
        s = self.settings
        best: tuple[float, Blob, Blob] | None = None
        for a in lb:
            for b in rb:
                if abs(a.y - b.y) > s.epipolar_tol_px:
                    continue
                d = (a.x - self.rect.cx) - (b.x - self.rect.cx_right)
                if d < s.min_disparity_px:
                    continue
                ratio = max(a.radius, b.radius) / max(1e-6, min(a.radius, b.radius))
                if ratio > s.max_radius_ratio:
                    continue
                # The size a ball would have at this pair's depth: Z = f B / d, radius f r / Z = r d / B.
                expected = BALL_RADIUS_M * d / self.rect.baseline_m
                size = 0.5 * (a.radius + b.radius) / expected
                if not s.size_ratio_range[0] <= size <= s.size_ratio_range[1]:
                    continue
                # Prefer the largest ball; among equals the best row agreement.
                score = a.area + b.area - abs(a.y - b.y)
                if best is None or score > best[0]:
                    best = (score, a, b)
        return None if best is None else (best[1], best[2])

    def _consistent(self, p: NDArray[np.float64], cov: NDArray[np.float64], t: float) -> bool:
        last = self._last
        c = self.consistency
        if last is None or not (0.0 < t - last.t <= c.max_gap_s):
            return True
        if last.rejections >= c.reacquire_after:
            return True
        dist = float(np.linalg.norm(p - last.position))
        sigma = math.sqrt(float(np.trace(cov) + np.trace(last.covariance)))
        return dist <= c.max_speed_mps * (t - last.t) + c.gate_sigma * sigma

    def process(self, left_raw: Image, right_raw: Image, stamp: float) -> FrameResult:
        t0 = time.perf_counter()
        lb, lr_ms, ld_ms = self.left.detect(left_raw, stamp)
        rb, rr_ms, rd_ms = self.right.detect(right_raw, stamp)
        t1 = time.perf_counter()
        rect_ms, det_ms = lr_ms + rr_ms, ld_ms + rd_ms
        res = FrameResult(None, "no ball", rect_ms, det_ms, 0.0, 0.0, len(lb), len(rb))
        for eye, blobs in ((self.left, lb), (self.right, rb)):
            if not blobs:
                eye.track.misses += 1
        if not lb or not rb:
            res.total_ms = (time.perf_counter() - t0) * 1e3
            return res
        pair = self._pair(lb, rb)
        fix = None
        if pair is None:
            res.reason = "no stereo match"
            self.left.track.misses += 1
            self.right.track.misses += 1
        else:
            a, b = pair
            tri = self.rect.triangulate(a.x, a.y, b.x)
            if tri is None:
                res.reason = "no stereo match"
            else:
                p_rect, Z = tri
                p_world = self.rect_pose.apply(p_rect)
                var = self.noise.variances(Z, self.rect.f)
                cov = self.rect_pose.R @ np.diag(var) @ self.rect_pose.R.T
                cov = 0.5 * (cov + cov.T)
                # Both eyes' tracks follow the pair whatever the verdict: a rejected ball is still there.
                self.left.track.update(a.x, a.y, stamp)
                self.right.track.update(b.x, b.y, stamp)
                if not self.volume.contains(p_world):
                    res.reason = "outside court"
                elif not self._consistent(p_world, cov, stamp):
                    res.reason = "inconsistent"
                    if self._last is not None:
                        self._last.rejections += 1
                else:
                    res.reason = "ok"
                    self._last = _LastFix(p_world, cov, stamp)
                    fix = Fix(p_world, cov, a, b, Z, rect_ms, det_ms, 0.0, 0.0)
        t2 = time.perf_counter()
        res.stereo_ms = (t2 - t1) * 1e3
        res.total_ms = (t2 - t0) * 1e3
        if fix is not None:
            fix.stereo_ms, fix.total_ms = res.stereo_ms, res.total_ms
        res.fix = fix
        return res
