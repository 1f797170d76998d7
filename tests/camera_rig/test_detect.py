"""The detection pipeline on frames drawn in conftest.py (a pinhole stereo pair, an orange disc)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest

from esther_camera_rig.config import NoiseModel
from esther_camera_rig.detect import StereoDetector
from esther_camera_rig.zedcalib import Rectification, read_zed_conf


def make(conf: Path, drawer: Any, res: str = "VGA", **kw: Any) -> StereoDetector:
    rect = Rectification.build(read_zed_conf(conf, res))
    return StereoDetector(rect, drawer.pose, **kw)


def step(det: StereoDetector, drawer: Any, balls: list[np.ndarray], t: float) -> Any:
    left, right = drawer.pair(balls)
    return det.process(left, right, t)


def path(t: float) -> np.ndarray:
    return np.array([3.5 - 2.0 * t, 0.3 * np.sin(2 * t), 1.2 + 0.4 * t])  # 3.5 m -> 1.5 m: 7-17 px


def test_moving_ball_found_with_subpixel_centroid_and_3d_position(conf_path: Path, drawer: Any) -> None:
    det = make(conf_path, drawer)
    px_err, pos_err = [], []
    for i in range(30):
        t = i / 30.0
        ball = path(t)
        left, right = drawer.pair([ball] if i >= 5 else [])
        res = det.process(left, right, t)
        if i < 5:
            assert res.fix is None and res.reason == "no ball"
            continue
        assert res.fix is not None, (i, res.reason)
        pl, pr = drawer.project(ball, "left"), drawer.project(ball, "right")
        px_err += [res.fix.left.x - pl[0], res.fix.left.y - pl[1], res.fix.right.x - pr[0]]
        pos_err.append(res.fix.position - ball)
        assert res.fix.depth == pytest.approx(ball[0], rel=0.05)
        assert res.fix.left.radius == pytest.approx(pl[2], rel=0.15)
        assert res.total_ms >= res.rectify_ms > 0.0
    assert np.sqrt(np.mean(np.square(px_err))) < 0.3
    err = np.array(pos_err)
    assert np.abs(err[:, 1:]).max() < 0.02  # lateral/vertical: a few mm
    assert np.abs(err[:, 0]).max() < 0.25  # along the view: the depth error


def test_static_orange_object_is_background(conf_path: Path, drawer: Any) -> None:
    det = make(conf_path, drawer)
    still = np.array([4.0, -0.5, 1.0])
    for i in range(15):
        res = step(det, drawer, [still], i / 30.0)
        if i > 3:
            assert res.fix is None


def test_covariance_is_rotated_from_the_camera_and_depth_dominates(conf_path: Path, drawer: Any) -> None:
    det = make(conf_path, drawer, noise=NoiseModel(lateral=(1e-6, 0.0, 1e-6), depth=(1e-3, 0.0, 1e-4),
                                                   reference_focal_px=None))
    fix = None
    for i in range(12):
        res = step(det, drawer, [path(i / 30.0)] if i > 2 else [], i / 30.0)
        fix = res.fix or fix
    assert fix is not None
    w, v = np.linalg.eigh(fix.covariance)
    # The camera looks along +x: the largest axis of the covariance is the line of sight, ~the world x axis.
    sight = (fix.position - det.rect_pose.t) / np.linalg.norm(fix.position - det.rect_pose.t)
    assert abs(float(v[:, 2] @ sight)) > 0.999 and abs(v[:, 2][0]) > 0.98
    assert w[2] > 50 * w[1]
    D = fix.depth
    # Along the line of sight: the depth variance times |p / Z|^2 (the ray is ~on the optical axis here).
    p_rect = det.rect_pose.inverse().apply(fix.position)
    ray = p_rect / np.linalg.norm(p_rect)
    assert float(ray @ det.rect_pose.R.T @ fix.covariance @ det.rect_pose.R @ ray) == pytest.approx(
        (1e-3 * D * D + 1e-4) * float(np.sum((p_rect / D) ** 2)) + (1e-6 * D * D + 1e-6) * (1 - ray[2] ** 2), rel=1e-6)
    # Off the optical axis the long axis follows the ray, not the camera's z axis.
    off = np.array([0.8 * D, 0.1 * D, D])  # ~39 deg off axis
    c = det.camera_covariance(off)
    _, v2 = np.linalg.eigh(c)
    assert abs(float(v2[:, 2] @ (off / np.linalg.norm(off)))) > 0.999
    # Coefficients fitted at twice this focal length: errors in pixels are the same, so 4x the variance.
    scaled = NoiseModel(lateral=(1e-6, 0.0, 1e-6), depth=(1e-3, 0.0, 1e-4), reference_focal_px=2 * det.rect.f)
    assert scaled.variances(D, det.rect.f)[2] == pytest.approx(4 * (1e-3 * D * D + 1e-4))


def test_epipolar_check_rejects_mismatched_rows(conf_path: Path, drawer: Any) -> None:
    det = make(conf_path, drawer)
    for i in range(10):
        t = i / 30.0
        ball = path(t)
        left = drawer.eye("left", [ball] if i > 2 else [])
        right = drawer.eye("right", [ball + np.array([0.0, 0.0, 0.3])] if i > 2 else [])  # 20+ px off the row
        res = det.process(left, right, t)
        assert res.fix is None
        if i > 4:
            assert res.reason == "no stereo match"


def test_fix_outside_court_and_jump_are_rejected(conf_path: Path, drawer: Any) -> None:
    from esther_camera_rig.config import CourtVolume

    det = make(conf_path, drawer, volume=CourtVolume(x_m=(-6, 30), y_m=(-10, 10), z_m=(1.5, 8.0)))
    reasons = [step(det, drawer, [path(i / 30.0)] if i > 1 else [], i / 30.0).reason for i in range(8)]
    assert "outside court" in reasons and "ok" not in reasons
    det = make(conf_path, drawer)
    for i in range(8):
        t = i / 30.0
        step(det, drawer, [path(t)] if i > 1 else [], t)
    # Two balls: the left eye sees one far away, the right the other: a large jump in 1/30 s.
    t = 8 / 30.0
    far = np.array([9.0, 0.3, 1.5])
    res = det.process(drawer.eye("left", [far]), drawer.eye("right", [far + np.array([-5.0, 0.0, 0.0])]), t)
    assert res.fix is None


def test_window_search_picks_the_tracked_ball_over_a_larger_moving_distractor(conf_path: Path, drawer: Any) -> None:
    det = make(conf_path, drawer)
    for i in range(12):
        t = i / 30.0
        step(det, drawer, [path(t)] if i > 1 else [], t)
    t = 12 / 30.0
    big = np.array([2.0, -0.8, 0.9])  # much nearer: larger, far outside the search window
    res = step(det, drawer, [path(t), big], t)
    assert res.fix is not None and np.linalg.norm(res.fix.position - path(t)) < 0.3


def test_no_ball_on_an_empty_noisy_scene_with_a_moving_person(conf_path: Path, drawer: Any) -> None:
    det = make(conf_path, drawer)
    for i in range(20):
        x = 100 + 12 * i

        def person(img: np.ndarray, x: int = x) -> None:
            cv2.rectangle(img, (x, 120), (x + 40, 300), (60, 70, 200), -1)  # red-brown shirt, not orange
            cv2.circle(img, (x + 20, 100), 18, (120, 150, 200), -1)  # skin tone: low saturation

        res = det.process(drawer.eye("left", [], extra=person), drawer.eye("right", [], extra=person), i / 30.0)
        assert res.fix is None


def test_an_isolated_fix_is_not_published(conf_path: Path, drawer: Any) -> None:
    """With confirm_after 2, a moving orange thing seen for one frame at a time (a still cone a
    passer-by uncovers) never starts a track."""
    from esther_camera_rig.config import ConsistencySettings

    det = make(conf_path, drawer, consistency=ConsistencySettings(confirm_after=2))
    reasons = []
    for i in range(60):
        t = i / 30.0
        ball = [path(0.3)] if i % 20 == 5 else []  # one frame at a time, 0.67 s apart (max_gap_s 0.5)
        reasons.append(step(det, drawer, ball, t).reason)
    assert "ok" not in reasons and reasons.count("unconfirmed") >= 2
    det = make(conf_path, drawer)  # the default publishes a new track's first fix
    reasons = [step(det, drawer, [path(0.3)] if i % 20 == 5 else [], i / 30.0).reason for i in range(60)]
    assert "ok" in reasons
