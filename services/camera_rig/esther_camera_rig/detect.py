"""Stereo ball detection: the pure core of a rig (no bus, no clock; frames and stamps come in).

Per eye: the raw frame shrunk by area averaging (to ~160 px wide by default), MOG2 background
subtraction on it, the motion mask dilated, connected components: the moving blobs, searched first
in a window around the predicted position and in the full frame when not found there (or when
the track is lost). In a rectified full-resolution window around each, the orange HSV threshold
on the moving pixels, connected components, the largest grown by looser thresholds to a
sub-pixel centroid. The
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
    reason: str  # "ok", "no ball", "no stereo match", "outside court", "inconsistent", "unconfirmed"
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


def background_scale(width: int, s: DetectionSettings) -> float:
    """The background model's scale for an eye ``width`` px wide: ``s.shrink`` if set, else the power
    of 1/2 that brings the width nearest ``s.background_width_px``."""
    if s.shrink is not None:
        return s.shrink
    k = max(0, round(math.log2(max(width, 1) / s.background_width_px)))
    return 0.5**k


class EyeDetector:
    """Candidate balls in one eye's raw image, in rectified full-resolution pixels.

    The background model runs on the raw frame shrunk by area averaging (successive 2x2 means, as
    a sensor bins): a far ball a few pixels across survives as a fraction of one small pixel's
    colour, which MOG2 sees change, where point sampling would miss it. The orange test is made
    at full resolution, in rectified windows around the moving blobs, on the pixels the motion
    mask covers.
    """

    def __init__(self, rect: Rectification, eye: str, s: DetectionSettings) -> None:
        self.rect = rect
        self.eye = eye
        self.s = s
        self.size = rect.calib.size
        W, H = self.size
        self.scale = background_scale(W, s)
        k = math.log2(1.0 / self.scale)
        self._halvings = round(k) if abs(k - round(k)) < 1e-9 else None
        if self._halvings is not None:
            sw, sh = W, H
            for _ in range(self._halvings):
                sw, sh = max(1, sw // 2), max(1, sh // 2)
        else:
            sw, sh = max(1, round(W * self.scale)), max(1, round(H * self.scale))
        self.small_size = (sw, sh)
        self.sx, self.sy = sw / W, sh / H
        self.mog2 = cv2.createBackgroundSubtractorMOG2(history=s.mog2_history, varThreshold=s.mog2_var_threshold,
                                                       detectShadows=False)
        self.mog2.setVarMin(s.mog2_var_min)
        self.mog2.setVarInit(max(s.mog2_var_init, s.mog2_var_min))
        self.open_kernel = np.ones((s.open_kernel_px, s.open_kernel_px), np.uint8)
        self.dilate_kernel = np.ones((s.dilate_kernel_px, s.dilate_kernel_px), np.uint8)
        self.grow_kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (5, 5))
        self.lo = np.array(s.hsv_low, np.uint8)
        self.hi = np.array(s.hsv_high, np.uint8)
        self.rlo = np.array(s.refine_hsv_low, np.uint8)
        self.rhi = np.array(s.refine_hsv_high, np.uint8)
        e = rect.calib.left if eye == "left" else rect.calib.right
        self._K, self._dist = e.K, e.dist
        self._R = rect.R1 if eye == "left" else rect.R2
        self._P = rect.P1 if eye == "left" else rect.P2
        self._fmaps = rect.float_maps(eye)
        self.track = _Track()
        self.last_rectify_ms = 0.0
        self._small_rb = np.zeros((self.small_size[1], self.small_size[0]), np.float32)

    def shrink(self, raw: Image) -> Image:
        """The raw frame at the background model's scale (area averaging)."""
        if self._halvings is None:
            return cv2.resize(raw, self.small_size, interpolation=cv2.INTER_AREA)
        img = raw
        for _ in range(self._halvings):
            img = cv2.resize(img, (max(1, img.shape[1] // 2), max(1, img.shape[0] // 2)),
                             interpolation=cv2.INTER_AREA)
        return img

    def _raw_of(self, x: float, y: float) -> tuple[float, float]:
        """Raw-image position of a rectified full-resolution pixel (nearest map entry)."""
        W, H = self.size
        xi, yi = min(max(round(x), 0), W - 1), min(max(round(y), 0), H - 1)
        return float(self._fmaps[0][yi, xi]), float(self._fmaps[1][yi, xi])

    def _blobs_in(self, fg: Image, win: Box) -> list[tuple[float, Box]]:
        """(area, bbox) of moving blobs in the small window (x0, y0, x1, y1), largest first."""
        x0, y0, x1, y1 = win
        sub = fg[y0:y1, x0:x1]
        if sub.size == 0 or not sub.any():
            return []
        n, _labels, stats, _ = cv2.connectedComponentsWithStats(sub, connectivity=8)
        out = []
        for i in range(1, n):
            area = float(stats[i, cv2.CC_STAT_AREA])
            if area <= self.s.max_area_px:
                bx, by, bw, bh = (int(stats[i, k]) for k in (cv2.CC_STAT_LEFT, cv2.CC_STAT_TOP,
                                                              cv2.CC_STAT_WIDTH, cv2.CC_STAT_HEIGHT))
                out.append((area, (bx + x0, by + y0, bw, bh)))
        out.sort(key=lambda b: -b[0])
        return out

    def _rect_window(self, bbox: Box) -> tuple[int, int, int, int] | None:
        """The rectified full-resolution window covering a small-scale raw bbox, with a margin."""
        bx, by, bw, bh = bbox
        m = self.s.refine_margin_px
        xs = np.array([bx, bx + bw, bx, bx + bw, bx + bw / 2, bx + bw / 2, bx, bx + bw], float) / self.sx
        ys = np.array([by, by, by + bh, by + bh, by, by + bh, by + bh / 2, by + bh / 2], float) / self.sy
        pts = np.stack([xs - 0.5, ys - 0.5], axis=1).reshape(-1, 1, 2)
        r = cv2.undistortPoints(pts, self._K, self._dist, R=self._R, P=self._P).reshape(-1, 2)
        W, H = self.size
        x0 = max(0, math.floor(r[:, 0].min() - m))
        y0 = max(0, math.floor(r[:, 1].min() - m))
        x1 = min(W, math.ceil(r[:, 0].max() + m + 1))
        y1 = min(H, math.ceil(r[:, 1].max() + m + 1))
        if x1 - x0 < 2 or y1 - y0 < 2:
            return None
        return x0, y0, x1, y1

    def _refine(self, raw: Image, fg: Image, gain: Image, win: tuple[int, int, int, int]) -> Blob | None:
        """The moving orange blob of a rectified full-resolution window, to a sub-pixel centroid.

        The motion mask is coarse (a small pixel is 8x8 at HD, dilated): orange pixels next to
        something moving, such as a still orange cone a person walks past, fall inside it. So the
        blob must also account for a rise of R - B over MOG2's background image (``gain``) in a
        small pixel under it: at least half of what its orange pixels would add there if they
        were new, as a ball arriving does and a still cone (already in the background) does not."""
        x0, y0, x1, y1 = win
        # The small pixel under each rectified pixel (the maps give its raw position; small pixel i
        # spans raw pixels i/s - 0.5 .. (i+1)/s - 0.5 in pixel-centre coordinates).
        mx = (self._fmaps[0][y0:y1, x0:x1] + 0.5) * self.sx - 0.5
        my = (self._fmaps[1][y0:y1, x0:x1] + 0.5) * self.sy - 0.5
        moving = cv2.remap(fg, mx, my, cv2.INTER_NEAREST)
        jx = np.clip(np.rint(mx), 0, self.small_size[0] - 1).astype(np.int32)
        jy = np.clip(np.rint(my), 0, self.small_size[1] - 1).astype(np.int32)
        found = self.orange_blobs(raw, win, moving, 1, (gain, jy * self.small_size[0] + jx))
        return found[0] if found else None

    def _explains_gain(self, roi: Image, ball: Image, gain: tuple[Image, Image]) -> bool:
        """Whether a small pixel under the blob got at least half as much more orange as its
        orange pixels, if new, would make it (and at least ``min_orange_gain_dn``)."""
        rise_rb, index = gain
        sel = ball > 0
        j = index[sel]
        rb = roi[:, :, 2][sel].astype(np.float64) - roi[:, :, 0][sel]
        uj, inv = np.unique(j, return_inverse=True)
        n = np.bincount(inv).astype(np.float64)
        mean_rb = np.bincount(inv, weights=rb) / n
        now_rb, rise = self._small_rb.ravel()[uj], rise_rb.ravel()[uj]
        bg_rb = now_rb - rise
        expected = n * self.sx * self.sy * (mean_rb - bg_rb)
        return bool(np.any(rise >= np.maximum(self.s.min_orange_gain_dn, 0.5 * expected)))

    def orange_gain(self, small: Image) -> Image:
        """Per small pixel, how much more orange (R - B, DN) the frame is than the background model."""
        now = small[:, :, 2].astype(np.float32) - small[:, :, 0]
        self._small_rb = now
        bg = self.mog2.getBackgroundImage()
        if bg is None or bg.shape != small.shape:
            return np.full(small.shape[:2], 255.0, np.float32)
        return now - (bg[:, :, 2].astype(np.float32) - bg[:, :, 0])

    def orange_blobs(self, raw: Image, win: tuple[int, int, int, int], moving: Image | None,
                     limit: int, gain: tuple[Image, Image] | None = None) -> list[Blob]:
        """Up to ``limit`` orange blobs (largest first) of a rectified full-resolution window, each
        to a sub-pixel centroid; only pixels of ``moving`` count when it is given, and only blobs
        that explain the rise of orange under them (``gain``: per-pixel rise and small-pixel index)."""
        x0, y0, _, _ = win
        roi = self.rect.rectify_roi(self.eye, raw, win)
        hsv = cv2.cvtColor(roi, cv2.COLOR_BGR2HSV)
        core = cv2.inRange(hsv, self.lo, self.hi)
        if moving is not None:
            cv2.bitwise_and(core, moving, dst=core)
        n, labels, stats, _ = cv2.connectedComponentsWithStats(core, connectivity=8)
        if n <= 1:
            return []
        loose: Image | None = None
        out: list[Blob] = []
        for k in 1 + np.argsort(-stats[1:, cv2.CC_STAT_AREA])[:limit + 2]:
            if stats[k, cv2.CC_STAT_AREA] < self.s.min_core_area_px or len(out) >= limit:
                break
            ball = (labels == k).astype(np.uint8)
            if gain is not None and not self._explains_gain(roi, ball, gain):
                continue
            # Grow the core by the looser thresholds, but only within a few pixels of it: the shaded
            # limb counts, an orange-ish background next to the ball does not.
            if loose is None:
                loose = cv2.inRange(hsv, self.rlo, self.rhi)
            near = cv2.dilate(ball, self.grow_kernel)
            grown = cv2.bitwise_and(loose, loose, mask=near)
            grown = cv2.bitwise_or(grown, ball * 255)
            m = cv2.moments(grown, binaryImage=True)
            if m["m00"] < self.s.min_refined_area_px:
                continue
            cx, cy = m["m10"] / m["m00"] + x0, m["m01"] / m["m00"] + y0
            out.append(Blob(cx, cy, math.sqrt(m["m00"] / math.pi), m["m00"]))
        return out

    def search_band(self, raw: Image, other: Blob, max_disparity_px: float) -> list[Blob]:
        """Orange blobs of this (right) eye along the epipolar band of the other eye's candidate:
        its rows (within the epipolar tolerance and the blob's size), at disparities from
        ``min_disparity_px`` to ``max_disparity_px``."""
        s, (W, H) = self.s, self.size
        pad = 1.5 * other.radius + s.refine_margin_px
        y0 = max(0, math.floor(other.y - s.epipolar_tol_px - pad))
        y1 = min(H, math.ceil(other.y + s.epipolar_tol_px + pad) + 1)
        x_zero = other.x - (self.rect.cx - self.rect.cx_right)  # where a point at infinity would be
        x0 = max(0, math.floor(x_zero - max_disparity_px - pad))
        x1 = min(W, math.ceil(x_zero - s.min_disparity_px + pad) + 1)
        if x1 - x0 < 2 or y1 - y0 < 2:
            return []
        return self.orange_blobs(raw, (x0, y0, x1, y1), None, s.max_candidates)

    def detect(self, raw: Image, t: float) -> tuple[list[Blob], float, float]:
        """Candidates (largest first), and the ms spent preparing frames (the background model's
        shrink and the rectified windows) and detecting."""
        t0 = time.perf_counter()
        small = self.shrink(raw)
        t1 = time.perf_counter()
        fg = self.mog2.apply(small)
        if self.s.open_kernel_px > 1:
            fg = cv2.morphologyEx(fg, cv2.MORPH_OPEN, self.open_kernel)
        if self.s.dilate_kernel_px > 1:
            fg = cv2.dilate(fg, self.dilate_kernel)
        sw, sh = self.small_size
        found: list[tuple[float, Box]] = []
        pred = self.track.predict(t, self.s.lost_after_frames)
        if pred is not None:
            rx, ry = self._raw_of(*pred)
            r = self.s.search_window_frac * self.size[0] * self.sx
            px, py = (rx + 0.5) * self.sx - 0.5, (ry + 0.5) * self.sy - 0.5
            wx0, wy0 = max(0, int(px - r)), max(0, int(py - r))
            wx1, wy1 = min(sw, int(px + r) + 1), min(sh, int(py + r) + 1)
            found = self._blobs_in(fg, (wx0, wy0, wx1, wy1))
        if not found:
            found = self._blobs_in(fg, (0, 0, sw, sh))
        blobs: list[Blob] = []
        roi_s = 0.0
        gain = self.orange_gain(small) if found else None
        for _, bbox in found[: self.s.max_moving_blobs]:
            win = self._rect_window(bbox)
            if win is None or gain is None:
                continue
            r0 = time.perf_counter()
            b = self._refine(raw, fg, gain, win)
            roi_s += time.perf_counter() - r0
            if b is not None:
                blobs.append(b)
                if len(blobs) >= self.s.max_candidates:
                    break
        blobs.sort(key=lambda b: -b.area)
        t2 = time.perf_counter()
        # The rectified windows' share of the refinement is counted as preparation (rectify).
        prep_ms = (t1 - t0) * 1e3 + 0.5 * roi_s * 1e3
        return blobs, prep_ms, (t2 - t1) * 1e3 - 0.5 * roi_s * 1e3


@dataclass
class _LastFix:
    position: NDArray[np.float64]
    covariance: NDArray[np.float64]
    t: float
    rejections: int = 0
    run: int = 1  # consistent fixes in a row, this one included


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
        self._max_disparity_px = self.rect.f * self.rect.baseline_m / self.settings.min_depth_m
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

    def camera_covariance(self, p_rect: NDArray[np.float64]) -> NDArray[np.float64]:
        """Covariance of a triangulated point in the rectified left camera: the lateral variance
        across both image axes, and the depth variance along the line of sight. A disparity error
        moves the point along its ray, p = Z (x/f, y/f, 1), so off the optical axis the depth
        error also moves it sideways by (x/f) dZ; a camera-axis-aligned matrix would miss that
        (at 40 deg off axis, 0.8 of the depth error)."""
        Z = float(p_rect[2])
        lat, _, dep = self.noise.variances(Z, self.rect.f)
        J = p_rect / Z
        return np.diag([lat, lat, 0.0]) + dep * np.outer(J, J)

    def process(self, left_raw: Image, right_raw: Image, stamp: float) -> FrameResult:
        t0 = time.perf_counter()
        lb, lr_ms, ld_ms = self.left.detect(left_raw, stamp)
        if self.settings.stereo_search == "epipolar":
            tr = time.perf_counter()
            rb: list[Blob] = []
            for a in lb:
                for b in self.right.search_band(right_raw, a, self._max_disparity_px):
                    if all(abs(b.x - c.x) > 0.5 or abs(b.y - c.y) > 0.5 for c in rb):  # bands overlap
                        rb.append(b)
            rr_ms, rd_ms = 0.0, (time.perf_counter() - tr) * 1e3
        else:
            rb, rr_ms, rd_ms = self.right.detect(right_raw, stamp)
        t1 = time.perf_counter()
        rect_ms, det_ms = lr_ms + rr_ms, ld_ms + rd_ms
        res = FrameResult(None, "no ball", rect_ms, det_ms, 0.0, 0.0, len(lb), len(rb))
        for eye, blobs in ((self.left, lb), (self.right, rb)):
            if not blobs:
                eye.track.misses += 1
        if not lb or not rb:
            if lb and self.settings.stereo_search == "epipolar":
                res.reason = "no stereo match"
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
                cov = self.rect_pose.R @ self.camera_covariance(p_rect) @ self.rect_pose.R.T
                cov = 0.5 * (cov + cov.T)
                # Both eyes' tracks follow the pair whatever the verdict: a rejected ball is still there.
                self.left.track.update(a.x, a.y, stamp)
                self.right.track.update(b.x, b.y, stamp)
                if not self.volume.contains(p_world):
                    res.reason = "outside court"
                else:
                    last, c = self._last, self.consistency
                    fresh = (last is None or not (0.0 < stamp - last.t <= c.max_gap_s)
                             or last.rejections >= c.reacquire_after)
                    if not fresh and last is not None and not self._consistent(p_world, cov, stamp):
                        if last.run < c.confirm_after:  # an unconfirmed start: begin again from this one
                            fresh = True
                        else:
                            res.reason = "inconsistent"
                            last.rejections += 1
                    if fresh or res.reason != "inconsistent":
                        run = 1 if fresh or last is None else last.run + 1
                        self._last = _LastFix(p_world, cov, stamp, run=run)
                        if run >= c.confirm_after:
                            res.reason = "ok"
                            fix = Fix(p_world, cov, a, b, Z, rect_ms, det_ms, 0.0, 0.0)
                        else:
                            res.reason = "unconfirmed"
        t2 = time.perf_counter()
        res.stereo_ms = (t2 - t1) * 1e3
        res.total_ms = (t2 - t0) * 1e3
        if fix is not None:
            fix.stereo_ms, fix.total_ms = res.stereo_ms, res.total_ms
        res.fix = fix
        return res
