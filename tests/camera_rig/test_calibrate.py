"""Calibration cores: tag corners, the rig pose from the box, the noise fit, the files they use."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml

from esther_camera_rig.calibrate import (
    BoxLayout,
    detect_tags,
    fit_noise,
    load_box_layout,
    load_rail,
    make_tag_detector,
    solve_rig_pose,
)
from esther_camera_rig.config import Extrinsics, load_extrinsics, write_extrinsics
from esther_shared.config import ConfigError
from esther_shared.geometry import Pose, look_at, rot_z, rotation_angle

K = np.array([[1060.0, 0.0, 959.5], [0.0, 1060.0, 539.5], [0.0, 0.0, 1.0]])
DIST = np.array([-0.04, 0.008, 0.0, 0.0, -0.005])


def box_layout() -> BoxLayout:
    """Four 2x2 bundles of 0.25 m tags on the vertical faces of a 0.73 m box at (4, 0, 0)."""
    corners = {}
    tid = 0
    for f in range(4):
        a = f * np.pi / 2 + np.pi / 4
        n = np.array([np.cos(a), np.sin(a), 0.0])
        right = np.cross(-n, [0.0, 0.0, 1.0])
        centre = np.array([4.0, 0.0, 0.365]) + 0.365 * n
        for du, dv in ((-0.155, 0.155), (0.155, 0.155), (-0.155, -0.155), (0.155, -0.155)):
            c = centre + du * right + dv * np.array([0.0, 0.0, 1.0])
            s = 0.125
            up = np.array([0.0, 0.0, 1.0])
            corners[tid] = np.array([c - s * right + s * up, c + s * right + s * up, c + s * right - s * up,
                                     c - s * right - s * up])
            tid += 1
    return BoxLayout(0.25, corners)


def project(box: BoxLayout, cam: Pose, noise_px: float, rng: np.random.Generator) -> dict[int, np.ndarray]:
    inv = cam.inverse()
    out = {}
    for i, c in box.corners_world.items():
        pc = inv.apply(c)
        n = (box.corners_world[i][1] - box.corners_world[i][0]) / 0.25
        normal = np.cross(n, box.corners_world[i][0] - box.corners_world[i][3])
        if np.dot(normal, cam.t - c.mean(axis=0)) <= 0:
            continue  # the face looks away
        px, _ = cv2.projectPoints(pc.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), K, DIST)
        out[i] = px.reshape(4, 2) + rng.normal(0.0, noise_px, (4, 2))
    return out


def test_rig_pose_from_noisy_tags_with_an_outlier() -> None:
    box = box_layout()
    truth = look_at((-1.0, -3.0, 2.5), (4.0, 0.0, 0.4))
    rng = np.random.default_rng(0)
    frames = [project(box, truth, 0.1, rng) for _ in range(10)]
    assert len(frames[0]) == 8  # an edge toward the camera: two faces
    frames[3][next(iter(frames[3]))] += np.array([[6.0, -4.0], [1.0, 9.0], [-5.0, 2.0], [3.0, 3.0]])  # misread
    res = solve_rig_pose(frames, box, K, DIST)
    assert res.rejected >= 1 and res.tags_used == 8
    assert np.linalg.norm(res.pose.t - truth.t) < 0.01
    assert np.degrees(rotation_angle(res.pose.R.T @ truth.R)) < 0.1
    assert res.reprojection_error_px < 0.2


def test_no_tags_is_an_error_not_a_crash() -> None:
    with pytest.raises(ValueError, match="in view"):
        solve_rig_pose([{}, {}], box_layout(), K, DIST)


def test_tag_corners_are_found_subpixel_on_an_image() -> None:
    dictionary = cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_APRILTAG_36h11)
    tag = cv2.aruco.generateImageMarker(dictionary, 7, 80)  # 10 cells of 8 px, white-bordered below
    tag = cv2.copyMakeBorder(tag, 40, 40, 40, 40, cv2.BORDER_CONSTANT, value=255)
    src = np.array([[40, 40], [120, 40], [120, 120], [40, 120]], np.float64) - 0.5  # black square's outer edge
    dst = np.array([[310.3, 205.7], [371.9, 214.2], [366.1, 273.8], [303.6, 268.4]])
    H = cv2.getPerspectiveTransform(src.astype(np.float32), dst.astype(np.float32))
    # Render by supersampling: warp at x4 and average 4x4 blocks (an antialiased, unbiased edge).
    T4 = np.diag([4.0, 4.0, 1.0])
    T4[:2, 2] = 1.5
    hi = cv2.warpPerspective(tag, T4 @ H, (640 * 4, 480 * 4), flags=cv2.INTER_NEAREST, borderValue=255)
    img = hi.reshape(480, 4, 640, 4).mean(axis=(1, 3)).astype(np.uint8)
    found = detect_tags(make_tag_detector(), cv2.cvtColor(img, cv2.COLOR_GRAY2BGR))
    assert list(found) == [7]
    assert np.abs(found[7] - dst).max() < 0.25


def area_sampled_tag(angle_deg: float, shift: tuple[float, float],
                     side_px: float = 36.0) -> tuple[np.ndarray, np.ndarray]:
    """Tag 7 drawn as a sensor sees it (each pixel the mean over its area: warped at x16 and
    averaged 16x16), nearly upright (the tags on the box's vertical faces), foreshortened across,
    with the print's black and the card's white (10, 230 DN); also its true corners."""
    dictionary = cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_APRILTAG_36h11)
    tag = cv2.copyMakeBorder(cv2.aruco.generateImageMarker(dictionary, 7, 80), 40, 40, 40, 40,
                             cv2.BORDER_CONSTANT, value=255)
    src = np.array([[40, 40], [120, 40], [120, 120], [40, 120]], np.float64) - 0.5
    a = np.radians(angle_deg)
    rot = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
    square = np.array([[-0.75, -1.0], [0.75, -1.0], [0.75, 1.0], [-0.75, 1.0]]) * side_px / 2
    dst = square @ rot.T + np.array([80.0, 60.0]) + np.asarray(shift)
    H = cv2.getPerspectiveTransform(src.astype(np.float32), dst.astype(np.float32))
    S = 16
    T = np.diag([float(S), float(S), 1.0])
    T[:2, 2] = (S - 1) / 2
    hi = cv2.warpPerspective(tag, T @ H, (160 * S, 120 * S), flags=cv2.INTER_NEAREST, borderValue=255)
    img = 10.0 + hi.reshape(120, S, 160, S).mean(axis=(1, 3)) * (220.0 / 255.0)
    return np.clip(np.rint(img), 0, 255).astype(np.uint8), dst


def test_tag_corners_do_not_depend_on_the_edges_subpixel_phase() -> None:
    # An edge running nearly along a pixel axis crosses the pixels at the same phase all along it;
    # the 50% crossing of an interpolated profile is off by up to ~0.08 px at some phases, and that
    # error, the same all along the edge, tilted the fitted edges (corners up to 0.22 px off here).
    det = make_tag_detector()
    worst = 0.0
    for angle in (0.3, 0.8, 1.5):
        for sh in (0.0, 0.25, 0.5, 0.75):
            img, truth = area_sampled_tag(angle, (sh, 0.37 * sh))
            found = detect_tags(det, img)
            assert list(found) == [7]
            worst = max(worst, float(np.abs(found[7] - truth).max()))
    assert worst < 0.04


def test_noise_fit_recovers_a_quadratic() -> None:
    rng = np.random.default_rng(1)
    D = rng.uniform(3.0, 11.0, 4000)
    lat = np.sqrt(2e-7 * D**2 + 1e-6)
    dep = np.sqrt(1e-4 * D**2 + 2e-4 * D)
    err = np.stack([rng.normal(0, lat), rng.normal(0, lat), rng.normal(0, dep)], axis=1)
    fit = fit_noise(D, err)
    for d in (4.0, 8.0, 10.0):
        assert np.polyval(fit.depth, d) == pytest.approx(1e-4 * d * d + 2e-4 * d, rel=0.15)
        assert np.polyval(fit.lateral, d) == pytest.approx(2e-7 * d * d + 1e-6, rel=0.15)
    assert min(fit.depth) >= 0 and min(fit.lateral) >= 0
    with pytest.raises(ValueError, match="too few"):
        fit_noise(D[:5], err[:5])


def test_files_name_their_bad_field(tmp_path: Path) -> None:
    p = tmp_path / "rig1.extrinsics.yaml"
    write_extrinsics(p, Extrinsics.from_pose("rig1", Pose(rot_z(0.3), np.array([1.0, 2.0, 4.0])),
                                             reprojection_error_px=0.2))
    e = load_extrinsics(p)
    assert e.pose().t.tolist() == [1.0, 2.0, 4.0] and e.created and e.reprojection_error_px == 0.2
    data = yaml.safe_load(p.read_text())
    data["rotation"][0][0] = 3.0
    p.write_text(yaml.safe_dump(data))
    with pytest.raises(ConfigError) as ei:
        load_extrinsics(p)
    assert ei.value.field == "rotation" and str(p) in str(ei.value)
    b = tmp_path / "box.yaml"
    b.write_text("tag_size_m: 0.25\ncorners_world: {3: [[0, 0, 0], [0.25, 0, 0], [0.25, 0, -0.25]]}\n")
    with pytest.raises(ConfigError, match=r"corners_world\.3"):
        load_box_layout(b)
    r = tmp_path / "rail.yaml"
    r.write_text("a: [0, 0, 1]\nb: [8, 0, 1]\nschedule: [[0, 0], [0, 4]]\n")
    with pytest.raises(ConfigError, match="schedule"):
        load_rail(r)
    r.write_text("a: [0, 0, 1]\nb: [8, 0, 1]\nschedule: [[0, 0], [4, 8]]\n")
    rail = load_rail(r)
    assert rail.position(2.0) == pytest.approx([4.0, 0.0, 1.0]) and rail.position(5.0) is None
