"""Stereo rendering for simulated rigs: geometry of the ball's image, blur, the HSV threshold, and
the AprilTag box seen and solved by cv2.aruco on a rendered frame."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from esther_shared.config import ConfigError
from esther_shared.court import BALL_RADIUS_M
from esther_shared.geometry import Pose, look_at, rot_z, rotation_angle
from esther_sim.render import (
    RESOLUTIONS,
    EyeIntrinsics,
    OrangeObject,
    Person,
    SimRig,
    StereoRenderer,
    load_layout_box,
    load_rigs,
)
from esther_sim.render_box import CalibrationBox
from esther_sim.render_scene import SceneOptions

HSV_LO, HSV_HI = (10, 170, 170), (25, 255, 255)  # REFERENCE.md: ESTHER's orange-ball threshold
AXIS = (0.0, 0.0, 1.5)  # seen from the test rig: ~1 deg off its optical axis, above the box
BOX = CalibrationBox(pose=Pose(rot_z(np.pi / 4 + 0.1), np.array([0.0, 0.0, 0.0])))


def make_rig() -> SimRig:
    left = EyeIntrinsics(1061.2, 1060.7, 958.3, 543.1, (-0.041, 0.0092, 0.00018, -0.00021, -0.0046))
    right = EyeIntrinsics(1058.9, 1059.3, 963.0, 537.6, (-0.038, 0.0081, -0.00011, 0.00016, -0.0041))
    return SimRig(id="t", serial=28999001, pose=look_at([0.3, -6.0, 1.6], [0.0, 0.0, 0.4]), left=left,
                  right=right, baseline_m=0.1199, ty_m=0.00003, tz_m=-0.0002,
                  stereo_rvec=(0.0011, 0.0062, -0.0007), exposure_ms=5.0)


@pytest.fixture(scope="module")
def rig() -> SimRig:
    return make_rig()


@pytest.fixture(scope="module")
def scene() -> SceneOptions:
    return SceneOptions(calibration_box=BOX)


@pytest.fixture(scope="module")
def clean(rig: SimRig, scene: SceneOptions) -> StereoRenderer:
    """Noise-free HD renderer (for measuring the ball's coverage)."""
    return StereoRenderer(rig, "HD", seed=1, scene=scene, noise=False)


@pytest.fixture(scope="module")
def noisy(rig: SimRig, scene: SceneOptions) -> StereoRenderer:
    return StereoRenderer(rig, "HD", seed=2, scene=scene)


def at_distance(rig: SimRig, dist: float, toward: tuple[float, float, float] = (2.5, 0.0, 1.3)) -> np.ndarray:
    o = rig.pose.t
    d = np.asarray(toward) - o
    return o + dist * d / np.linalg.norm(d)


def still(p: np.ndarray):
    return lambda t: (p, True)


def orange_mask(frame: np.ndarray) -> np.ndarray:
    return cv2.inRange(cv2.cvtColor(frame, cv2.COLOR_BGR2HSV), HSV_LO, HSV_HI)


def coverage(r: StereoRenderer, frame: np.ndarray, empty: np.ndarray) -> np.ndarray:
    """Per-pixel ball coverage from a noise-free frame and the same frame without the ball, on the
    orange axis (R - B): colour = background * (1 - c) + ball * c."""
    f = frame.astype(float)
    e = empty.astype(float)
    s_f = f[..., 2] - f[..., 0]
    s_e = e[..., 2] - e[..., 0]
    diff = s_f - s_e
    inner = diff > 0.8 * diff.max()  # pixels the ball covers fully: its own R - B there
    full = float(np.median(diff[inner]))
    return np.clip(diff / max(full, 1e-6), 0.0, 1.0) * (np.abs(diff) > 0.5)


def test_modes_follow_the_sensor(rig: SimRig) -> None:
    fhd, k2 = rig.camera("FHD"), rig.camera("2K")
    hd, vga = rig.camera("HD"), rig.camera("VGA")
    assert fhd.K[0, 0] == pytest.approx(1061.2) and fhd.K[0, 2] == pytest.approx(958.3)
    assert k2.K[0, 2] - fhd.K[0, 2] == pytest.approx((2208 - 1920) / 2)
    assert hd.K[0, 0] == pytest.approx(fhd.K[0, 0] / 2) and vga.K[0, 0] == pytest.approx(fhd.K[0, 0] / 4)
    # HD bins 2x2 the wider 2560x1440 crop: the principal point stays near the image centre.
    assert abs(hd.K[0, 2] - 640) < 10 and abs(vga.K[1, 2] - 188) < 5
    for res, (w, h) in RESOLUTIONS.items():
        assert rig.camera(res).size == (w, h)


def test_right_eye_sits_one_baseline_to_the_right(rig: SimRig) -> None:
    right = rig.right_pose()
    offset = rig.pose.inverse().apply(right.t)
    assert offset[0] == pytest.approx(0.1199, abs=1e-4) and abs(offset[1]) < 1e-3
    R, T = rig.stereo_rt()
    p_left = np.array([0.3, -0.2, 5.0])
    p_world = rig.pose.apply(p_left)
    np.testing.assert_allclose(right.inverse().apply(p_world), R @ p_left + T, atol=1e-12)


def test_frame_shape_and_side_by_side(noisy: StereoRenderer) -> None:
    f = noisy.render(0.0)
    assert f.shape == (720, 2560, 3) and f.dtype == np.uint8
    # Noise: consecutive frames always differ, but only by a few levels.
    g = noisy.render(0.04)
    d = f.astype(int) - g.astype(int)
    assert 1.5 < d.std() < 6.0


def test_static_ball_centroid_matches_projection(noisy: StereoRenderer, rig: SimRig) -> None:
    # At 3 m the ball is ~6.5 px in radius at HD: enough pixels that a binary mask's moments are
    # not dominated by its quantization. Different image positions and backgrounds.
    for dist, toward in ((3.0, (2.5, 0.0, 1.3)), (3.0, (-3.0, 1.0, 0.8)), (3.0, (-1.0, 0.5, 2.5))):
        p = at_distance(rig, dist, toward)
        proj = noisy.project_ball(p)
        assert proj is not None
        frame = noisy.render(1.0, still(p), exposure_s=0.005)
        w = noisy.width
        for eye, px in ((0, proj.left_px), (1, proj.right_px)):
            assert noisy.in_image(px, margin=20)
            mask = orange_mask(frame[:, eye * w:(eye + 1) * w])
            m = cv2.moments(mask, binaryImage=True)
            c = np.array([m["m10"] / m["m00"], m["m01"] / m["m00"]])
            assert np.linalg.norm(c - px) < 0.2, (dist, eye, c, px)


@pytest.mark.parametrize("dist", [3.0, 10.0])
def test_apparent_radius(clean: StereoRenderer, rig: SimRig, dist: float) -> None:
    p = at_distance(rig, dist, AXIS)  # near the optical axis, above the box
    proj = clean.project_ball(p)
    assert proj is not None
    # Pinhole truth (distortion changes it by well under 1% near the centre of the image).
    fx = clean.camera().fx
    pc = rig.pose.inverse().apply(p)
    expect = fx * BALL_RADIUS_M / math.sqrt(pc[2] ** 2 - BALL_RADIUS_M**2)
    assert proj.radius_px == pytest.approx(expect, rel=0.03)
    empty = clean.render(0.0)
    frame = clean.render(0.0, still(p), exposure_s=0.0)
    w = clean.width
    cov = coverage(clean, frame[:, :w], empty[:, :w])
    measured = math.sqrt(cov.sum() / math.pi)
    assert measured == pytest.approx(proj.radius_px, rel=0.06)


def test_motion_blur_length_is_speed_times_exposure(clean: StereoRenderer, rig: SimRig) -> None:
    p0 = at_distance(rig, 3.0, AXIS)
    cam_x = rig.pose.R[:, 0]  # across the image
    speed, exposure = 10.0, 0.005  # 10 m/s for 5 ms: 5 cm
    frame = clean.render(0.0, lambda t: (p0 + speed * t * cam_x, True), exposure_s=exposure)
    empty = clean.render(0.0)
    w = clean.width
    cov = coverage(clean, frame[:, :w], empty[:, :w])
    ys, xs = np.nonzero(cov)
    wts = cov[ys, xs]
    mx, my = np.average(xs, weights=wts), np.average(ys, weights=wts)
    var_x = np.average((xs - mx) ** 2, weights=wts)
    var_y = np.average((ys - my) ** 2, weights=wts)
    # A disc swept uniformly over L px: variance along the motion = r^2/4 + L^2/12, across = r^2/4.
    blur_px = math.sqrt(12.0 * max(var_x - var_y, 0.0))
    a = clean.project_ball(p0 - 0.5 * speed * exposure * cam_x)
    b = clean.project_ball(p0 + 0.5 * speed * exposure * cam_x)
    assert a is not None and b is not None
    expect = float(np.linalg.norm(b.left_px - a.left_px))
    assert expect == pytest.approx(0.05 * clean.camera().fx / 3.0, rel=0.05)
    assert blur_px == pytest.approx(expect, rel=0.1)


def test_hsv_threshold_finds_the_ball_and_nothing_else(noisy: StereoRenderer, rig: SimRig) -> None:
    p = at_distance(rig, 5.0, (-2.0, 2.0, 1.5))
    proj = noisy.project_ball(p)
    assert proj is not None
    for k in range(3):
        frame = noisy.render(0.5 + 0.04 * k, still(p))
        w = noisy.width
        for eye, px in ((0, proj.left_px), (1, proj.right_px)):
            mask = orange_mask(frame[:, eye * w:(eye + 1) * w])
            n, _labels, _stats, cents = cv2.connectedComponentsWithStats(mask)
            assert n == 2, f"expected only the ball, found {n - 1} orange blobs"
            assert np.linalg.norm(cents[1] - px) < 1.0
    empty = noisy.render(2.0)
    assert not orange_mask(empty).any()


def test_distractors_appear_and_the_orange_object_is_orange(noisy: StereoRenderer) -> None:
    base = noisy.render(0.0)
    person = Person(lambda t: (-1.5 + 0.5 * t, 1.0))
    cone = OrangeObject((2.0, -1.5))
    f = noisy.render(0.0, distractors=[person, cone])
    changed = np.abs(f.astype(int) - base.astype(int)).max(axis=2) > 25
    assert changed.sum() > 2000  # a person at ~7 m covers thousands of HD pixels
    assert orange_mask(f).sum() > 0 and not orange_mask(base).any()
    g = noisy.render(1.0, distractors=[person])
    assert not np.array_equal(f, g)


def test_ball_hidden_behind_the_box(clean: StereoRenderer, rig: SimRig) -> None:
    behind = np.array([0.0, 1.5, 0.3])  # the box stands between the rig and this point
    frame = clean.render(0.0, still(behind), exposure_s=0.0)
    assert not orange_mask(frame).any()


@pytest.mark.slow
def test_apriltags_found_and_box_pose_recovered(rig: SimRig, scene: SceneOptions) -> None:
    fhd = StereoRenderer(rig, "FHD", seed=4, scene=scene)  # 0.25 m tags at 6 m: ~40 px at FHD
    frame = fhd.render(0.0)
    left = frame[:, :fhd.width]
    gray = cv2.cvtColor(left, cv2.COLOR_BGR2GRAY)
    params = cv2.aruco.DetectorParameters()
    params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_APRILTAG
    det = cv2.aruco.ArucoDetector(cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_APRILTAG_36h11), params)
    corners, ids, _ = det.detectMarkers(gray)
    assert ids is not None
    found = sorted(int(i) for i in ids.ravel())
    assert len(found) >= 6, found
    assert set(found) <= set(range(16))
    obj = BOX.corners_box()
    op = np.concatenate([obj[int(i)] for i in ids.ravel()])
    ip = np.concatenate([c.reshape(4, 2) for c in corners])
    cam = fhd.camera()
    ok, rvec, tvec = cv2.solvePnP(op, ip, cam.K, cam.dist, flags=cv2.SOLVEPNP_ITERATIVE)
    assert ok
    R, _ = cv2.Rodrigues(rvec)
    truth = rig.pose.inverse() @ BOX.pose  # the box in the left camera's frame
    assert float(np.linalg.norm(truth.t)) == pytest.approx(6.0, abs=0.3)
    assert np.linalg.norm(tvec.ravel() - truth.t) < 0.01
    assert math.degrees(rotation_angle(R.T @ truth.R)) < 0.2


def test_packaged_layout_has_six_tripods_covering_the_court() -> None:
    rigs = load_rigs("court")
    assert len(rigs) == 6 and len({r.serial for r in rigs}) == 6
    for r in rigs:
        assert r.pose.t[2] == pytest.approx(4.0)
        assert r.baseline_m == pytest.approx(0.12, abs=0.001)
        assert np.linalg.norm(r.stereo_rvec) < 0.01
    box = load_layout_box("court")
    assert box is not None
    # Every point of the ball's usual path (robot's half up to the far service line) is seen
    # by at least two rigs at FHD (needs a stereo fix from each, fused from several).
    for x in np.arange(0.0, 18.5, 2.0):
        for y in (-3.0, 0.0, 3.0):
            for z in (0.3, 1.3, 2.5):
                seen = 0
                for r in rigs:
                    pc = r.pose.inverse().apply([x, y, z])
                    cam = r.camera("FHD")
                    if pc[2] <= 0.5:
                        continue
                    uv, _ = cv2.projectPoints(pc.reshape(1, 1, 3), np.zeros(3), np.zeros(3), cam.K, cam.dist)
                    u, v = uv.ravel()
                    seen += int(0 <= u < 1920 and 0 <= v < 1080)
                assert seen >= 2, (x, y, z, seen)


def test_bad_layout_files_name_the_field(tmp_path) -> None:
    p = tmp_path / "rigs.yaml"
    p.write_text("rigs:\n  - id: a\n    serial: 5\n    position: [0, 0, 4]\n    look_at: [1, 0, 0]\n"
                 "    left: {fx: 1000, fy: 1000, cx: 960, cy: 540}\n    right: {fx: -3, fy: 1000, cx: 960, cy: 540}\n")
    with pytest.raises(ConfigError, match=r"rigs\.0\.right\.fx"):
        load_rigs(p)
    with pytest.raises(ConfigError, match="no such file"):
        load_rigs(tmp_path / "missing.yaml")


def test_bad_input_is_refused(noisy: StereoRenderer) -> None:
    with pytest.raises(ValueError, match="exposure"):
        noisy.render(0.0, exposure_s=float("nan"))
    with pytest.raises(ValueError, match="resolution"):
        StereoRenderer(make_rig(), "4K")
    # A ball whose position is not finite is simply not drawn.
    f = noisy.render(0.0, lambda t: (np.array([np.nan, 0.0, 1.0]), True))
    assert not orange_mask(f).any()
    assert noisy.project_ball(noisy.rig.pose.apply([0.0, 0.0, -2.0])) is None


def test_noise_is_zero_mean_and_the_response_linear(clean: StereoRenderer, noisy: StereoRenderer) -> None:
    # A frame adds or subtracts a noise field: the two average to the noise-free image exactly,
    # down to the tags' black print (~8 DN), which clipping to make room for the noise once raised
    # to 16 DN while the edge pixels kept their values (every tag edge moved toward the white).
    base = clean.render(0.0).astype(np.int32)
    assert (base < 12).sum() > 100  # the black print is in view
    up = noisy._base_frame(0, True).astype(np.int32)
    down = noisy._base_frame(0, False).astype(np.int32)
    np.testing.assert_array_equal(up + down, 2 * base)
    assert np.abs(up - base).mean() > 1.0  # and there is noise


@pytest.mark.parametrize("ss", [2, 3, 4])
def test_supersamples_take_every_column_and_row_of_the_pixel(ss: int) -> None:
    # n-rooks: an edge along a pixel axis is seen in steps of 1/ss^2 px (a regular grid: 1/ss px,
    # the same step all along a tag's upright edge, which no line fit averages out).
    from esther_sim.render import _subpixel_offsets

    offs = _subpixel_offsets(ss)
    n = ss * ss
    assert offs.shape == (n, 2) and np.abs(offs).max() < 0.5
    for axis in (0, 1):
        assert sorted(np.rint((offs[:, axis] + 0.5) * n - 0.5).astype(int)) == list(range(n))
    np.testing.assert_allclose(offs.mean(axis=0), 0.0, atol=1e-12)  # centred on the pixel centre
    gaps = np.linalg.norm(offs[:, None] - offs[None], axis=2) + np.eye(n)
    assert gaps.min() > 1.5 / n  # spread over the pixel, not along its diagonal (1.41 / n)


def test_static_views_kept_on_disk(tmp_path, monkeypatch) -> None:
    from esther_sim import render

    monkeypatch.setenv(render.CACHE_ENV, str(tmp_path))
    scene = SceneOptions(clutter=(), net=False)
    a = StereoRenderer(make_rig(), "VGA", scene=scene, noise=False).render(0.0)
    files = list(tmp_path.glob("static-*.npz"))
    assert len(files) == 1
    render.clear_cache()
    b = StereoRenderer(make_rig(), "VGA", scene=scene, noise=False).render(0.0)
    np.testing.assert_array_equal(a, b)
    files[0].write_bytes(b"not an npz")  # a broken cache file is traced again, not trusted
    render.clear_cache()
    c = StereoRenderer(make_rig(), "VGA", scene=scene, noise=False).render(0.0)
    np.testing.assert_array_equal(a, c)


def test_still_objects_are_reused_but_look_the_same(clean: StereoRenderer) -> None:
    cone = OrangeObject((2.0, -1.5))
    first = clean.render(0.0, distractors=[cone])
    again = clean.render(0.5, distractors=[cone])  # from the renderer's cache of still things
    np.testing.assert_array_equal(first, again)
    assert orange_mask(first).sum() > 0
    moved = clean.render(0.5, distractors=[OrangeObject((2.2, -1.5))])
    assert not np.array_equal(first, moved)
