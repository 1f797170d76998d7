"""The simulated rigs' measurement model: stereo geometry, honest covariance, calibration, clocks."""

from __future__ import annotations

import math

import numpy as np
import pytest

from esther_shared.geometry import rotation_angle
from esther_sim.measure import NoiseSettings, RigGeometry, RigMeasurer, court_layout, original_covariance

EXACT = NoiseSettings(calib_position_m=0.0, calib_rotation_deg=0.0, clock_offset_s=0.0)
RIG = RigGeometry.aimed("rigA", (2.0, 6.5, 4.0), (5.0, 0.0, 1.0))
BALL = np.array([5.5, 0.3, 1.2])


def draws(m: RigMeasurer, p: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
    dets = [m.measure(0.0, p) for _ in range(n)]
    assert all(d is not None for d in dets)
    pos = np.array([d.position for d in dets if d is not None])
    return pos, np.array(dets[0].covariance if dets[0] else 0)


def test_reported_covariance_is_honest_and_depth_dominated() -> None:
    m = RigMeasurer(RIG, np.random.default_rng(1), EXACT)
    pos, cov = draws(m, BALL, 4000)
    emp = np.cov(pos.T)
    ev, evec = np.linalg.eigh(cov)
    # along each principal axis of the reported covariance, the spread matches it
    for i in range(3):
        u = evec[:, i]
        assert u @ emp @ u == pytest.approx(ev[i], rel=0.12)
    assert ev[2] / ev[0] > 20**2  # depth std tens of times the lateral one
    Z = float(np.linalg.norm(BALL - RIG.pose.t))
    sigma_d = math.sqrt(2) * 0.5
    assert math.sqrt(ev[2]) == pytest.approx(Z**2 * sigma_d / (RIG.focal_px * RIG.baseline_m), rel=0.3)
    assert np.linalg.norm(pos.mean(axis=0) - BALL) < 0.03  # the 1/d bias is small at 7 m


def test_depth_axis_points_at_the_camera() -> None:
    m = RigMeasurer(RIG, np.random.default_rng(2), EXACT)
    d = m.measure(0.0, BALL)
    assert d is not None
    _, evec = np.linalg.eigh(np.array(d.covariance))
    ray = (BALL - RIG.pose.t) / np.linalg.norm(BALL - RIG.pose.t)
    assert abs(evec[:, 2] @ ray) > 0.99


def test_unseen_balls_give_no_detection() -> None:
    m = RigMeasurer(RIG, np.random.default_rng(3), EXACT)
    assert m.measure(0.0, RIG.pose.t - 3.0 * RIG.pose.R[:, 2]) is None  # behind the camera
    assert m.measure(0.0, RIG.pose.t + 5.0 * RIG.pose.R[:, 2] + 20.0 * RIG.pose.R[:, 0]) is None  # off the side
    # 4 px inside the left eye's left edge: the right eye (shifted by the disparity) cannot see it
    edge = RIG.pose.apply(np.array([-(RIG.width_px / 2 - 4) * 5.0 / RIG.focal_px, 0.0, 5.0]))
    assert m.project(edge) is None


def test_centroid_noise_has_a_floor() -> None:
    with pytest.raises(ValueError, match=r"0\.5"):
        NoiseSettings(centroid_px=0.2)


def test_calibration_error_and_clock_offset_are_fixed_per_rig_and_of_the_stated_size() -> None:
    rng = np.random.default_rng(4)
    ms = [RigMeasurer(RIG, rng) for _ in range(600)]
    pos_err = np.array([np.linalg.norm(m.calib_error.t) for m in ms])
    ang_err = np.degrees([rotation_angle(m.calib_error.R) for m in ms])
    offs = np.array([m.clock_offset_s for m in ms])
    assert math.sqrt(np.mean(pos_err**2)) == pytest.approx(0.01, rel=0.1)
    assert math.sqrt(np.mean(ang_err**2)) == pytest.approx(0.2, rel=0.1)
    assert np.std(offs) == pytest.approx(0.002, rel=0.1)
    m = ms[0]
    a, b = m.measure(1.0, BALL), m.measure(2.0, BALL)
    assert a is not None and b is not None
    assert a.stamp - 1.0 == pytest.approx(m.clock_offset_s) and b.stamp - 2.0 == pytest.approx(m.clock_offset_s)
    assert b.seq == a.seq + 1


def test_calibration_error_biases_the_fix_consistently() -> None:
    m = RigMeasurer(RIG, np.random.default_rng(5), NoiseSettings(calib_position_m=0.05, clock_offset_s=0.0))
    pos, _ = draws(m, BALL, 3000)
    # the mean error is (nearly) the calibration error's effect, not zero
    assert np.linalg.norm(pos.mean(axis=0) - BALL) > 0.01


def test_original_model_is_the_documented_quadratic() -> None:
    ns = NoiseSettings(model="original", calib_position_m=0.0, calib_rotation_deg=0.0, clock_offset_s=0.0)
    cov8 = original_covariance(8.0, ns)
    assert math.sqrt(cov8[0, 0]) == pytest.approx(0.2035, abs=1e-3)  # ~0.2 m at 8 m
    m = RigMeasurer(RIG, np.random.default_rng(6), ns)
    pos, cov = draws(m, BALL, 3000)
    Z = float((RIG.pose.inverse().apply(BALL))[2])
    assert np.allclose(cov, original_covariance(Z, ns))
    assert np.allclose(np.sqrt(np.diag(np.cov(pos.T))), np.sqrt(np.diag(cov)), rtol=0.08)


def test_same_seed_same_detections() -> None:
    def run(seed: int) -> list[tuple[float, float, float]]:
        ms = [RigMeasurer(g, np.random.default_rng(seed + i)) for i, g in enumerate(court_layout())]
        return [d.position for m in ms for d in [m.measure(0.1, BALL)] if d is not None]

    assert run(7) == run(7) != run(8)
    assert len(run(7)) == 6  # every tripod of the default layout sees the middle of the flight
