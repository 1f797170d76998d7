"""The static hall, ray by ray: court colours and lines, the net layer, the lab floor, lighting, and
that nothing in the hall passes the orange-ball threshold."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from esther_shared.court import NET_X_M
from esther_sim.render import CameraModel, Lighting, _illumination
from esther_sim.render_box import CalibrationBox
from esther_sim.render_scene import OBJ_BOX, OBJ_GROUND, OBJ_POST, Scene, SceneOptions, net_height

EYE = np.array([-3.0, -4.0, 4.0])


def trace_to(scene: Scene, targets: np.ndarray, eye: np.ndarray = EYE, pix: float = 1e-3):
    d = np.asarray(targets, dtype=float) - eye
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    return scene.trace(eye, d, pix)


def test_court_surface_lines_and_posts() -> None:
    r = trace_to(Scene(), np.array([[5.0, 1.0, 0.0], [5.51, 1.0, 0.0], [3.0, 7.5, 0.0], [0.05, 2.0, 0.0]]))
    blue, line, green, baseline = r.color
    assert (r.obj[:3] == OBJ_GROUND).all()
    assert blue[0] > blue[2] + 40  # blue court: B well above R
    assert green[1] > green[0] and green[1] > green[2]  # green run-off
    assert line.min() > 200 and baseline.min() > 200  # service line and baseline: white
    post = trace_to(Scene(), np.array([[NET_X_M, -6.399, 0.5]]))
    assert post.obj[0] == OBJ_POST
    lab = trace_to(Scene(SceneOptions(surface="lab")), np.array([[5.0, 1.0, 0.0], [5.51, 1.0, 0.0]]))
    assert np.ptp(lab.color[0]) < 20 and np.allclose(lab.color[0], lab.color[1], atol=20)  # grey, no lines


def test_net_is_a_see_through_layer_with_a_solid_tape() -> None:
    y = 2.0
    top = float(net_height(np.array([y]))[0])
    assert 0.914 < top < 1.07
    r = trace_to(Scene(), np.array([[NET_X_M, y, 0.5], [NET_X_M, y, top - 0.02], [NET_X_M, y, top + 0.05]]))
    mesh, tape, above = r.net_alpha
    assert 0.05 < mesh < 0.3  # 3 mm cords every 45 mm, averaged over a 1 mrad pixel at ~15 m
    assert tape == pytest.approx(1.0)
    assert above == 0.0
    assert r.net_depth[0] < r.depth[0]  # the surface behind is seen through it


def test_box_faces_carry_black_and_white_tags() -> None:
    box = CalibrationBox()
    sc = Scene(SceneOptions(calibration_box=box))
    corners = box.corners_world()[0]  # tag 0: a black border corner region and the white card
    centre = corners.mean(axis=0)
    inner = corners[0] + 0.1 * (centre - corners[0])  # inside the black border
    outside = corners[0] + 0.15 * (corners[0] - centre)  # white card beyond the tag
    eye = box.pose.apply([3.0, 0.5, 0.8])  # in front of face 0
    r = trace_to(sc, np.array([inner, outside]), eye=eye)
    assert (r.obj == OBJ_BOX).all()
    assert r.color[0].max() < 30 and r.color[1].min() > 180


def test_nothing_in_the_hall_passes_the_orange_threshold() -> None:
    rng = np.random.default_rng(5)
    sc = Scene(SceneOptions(calibration_box=CalibrationBox()))
    for eye in ([-5.0, -6.5, 4.0], [12.5, 8.5, 4.0], [4.0, 0.0, 1.5]):
        d = rng.normal(size=(60000, 3))
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        r = sc.trace(np.array(eye), d, 1e-3)
        for wb in ((1.0, 1.0, 1.0), (0.93, 1.0, 1.07), (1.07, 1.0, 0.93)):
            for gain in (0.85, 1.0, 1.2):
                bgr = np.clip(r.color * np.array(wb) * gain, 0, 255).astype(np.uint8).reshape(-1, 1, 3)
                hsv = cv2.cvtColor(bgr, cv2.COLOR_BGR2HSV)
                mask = cv2.inRange(hsv, (10, 170, 170), (25, 255, 255))
                assert not mask.any(), (eye, wb, gain, bgr[mask.ravel() > 0][:3])


def test_lighting_gain_gradient_vignetting_white_balance() -> None:
    cam = CameraModel(np.array([[500.0, 0, 320], [0, 500.0, 180], [0, 0, 1]]), np.zeros(5), (640, 360))
    flat = _illumination(cam, Lighting(gain=1.0, vignetting=0.0))
    assert np.allclose(flat, 1.0)
    lit = _illumination(cam, Lighting(gain=1.2, gradient=(0.1, -0.05), vignetting=0.08,
                                      white_balance=(0.95, 1.0, 1.05)))
    c = lit[180, 320]
    assert c[1] == pytest.approx(1.2, rel=0.01)
    assert c[0] / c[1] == pytest.approx(0.95) and c[2] / c[1] == pytest.approx(1.05)
    assert lit[180, -1, 1] > lit[180, 0, 1]  # brighter to the right
    assert lit[-1, 320, 1] < lit[0, 320, 1]  # darker toward the bottom
    no_vig = _illumination(cam, Lighting(gain=1.2, gradient=(0.1, -0.05), vignetting=0.0))
    assert lit[0, 0, 1] < no_vig[0, 0, 1] * 0.95  # vignetting darkens the corners
