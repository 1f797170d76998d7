"""A court-8m ball flight rendered at the simulated match's resolution is detected on most frames.

The rig's own path: truth at the world's 250 Hz into the simulated camera, frames at 25 Hz
(rendered with noise and blur), the detection pipeline; recall is counted over the frames in
which the ball lies inside both eyes' images.
"""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from esther_camera_rig.node import build_detector
from esther_camera_rig.settings import CameraRigSettings, SimCameraSettings
from esther_camera_rig.sim_camera import SimCamera
from esther_shared.schemas import SimTruth

render = pytest.importorskip("esther_sim.render")
feeder = pytest.importorskip("esther_sim.feeder")

RESOLUTION = "HD"  # stack/esther_stack/match.py MatchConfig.resolution
LAUNCH_S = 2.0  # the background model sees 50 ball-free frames first (the match waits 5 s)


def _truth(t: float, flight: object, launch: object) -> SimTruth:
    if t < launch.t:  # type: ignore[attr-defined]
        p, v, spin, play = launch.position, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), False  # type: ignore[attr-defined]
    else:
        s = flight.state(t)  # type: ignore[attr-defined]
        p, v, spin, play = s.position, s.velocity, s.spin, s.in_play
    return SimTruth(stamp=t, ball_in_play=play, ball_position=p, ball_velocity=v, ball_spin=spin, base_x=0.0,
                    base_y=0.0, base_yaw=0.0, base_v=0.0, base_omega=0.0, arm_q=(0.0,) * 7,
                    racket_centre=(0.0, 0.0, 1.0), racket_normal=(1.0, 0.0, 0.0))


def _in_both_eyes(renderer: object, p: np.ndarray) -> bool:
    """Inside both images with a margin, and not a lens fold-over far outside the field of view."""
    proj = renderer.project_ball(p)  # type: ignore[attr-defined]
    if proj is None:
        return False
    for view, px in zip(renderer.views, (proj.left_px, proj.right_px), strict=True):  # type: ignore[attr-defined]
        pc = view.world_to_cam.apply(p)
        back = cv2.undistortPoints(np.asarray(px, float).reshape(1, 1, 2), view.cam.K, view.cam.dist).reshape(2)
        if pc[2] <= 0.1 or np.abs(back - pc[:2] / pc[2]).max() > 1e-3:
            return False
        if not renderer.in_image(px, 3.0 + proj.radius_px):  # type: ignore[attr-defined]
            return False
    return True


# rig6 beside the net sees the ball 10-17 m away (2.5-3.5 px across); rig1 behind the robot 7-15 m.
@pytest.mark.parametrize("rig_id", ["rig6", pytest.param("rig1", marks=pytest.mark.slow)])
def test_court_8m_flight_is_detected_on_most_frames(rig_id: str) -> None:
    scenario = feeder.load_scenario("court-8m")
    launch = feeder.Feeder(scenario, np.random.default_rng(1)).launch(LAUNCH_S)
    flight = feeder.flight_for(launch, scenario)
    cam_settings = SimCameraSettings(rig=rig_id, resolution=RESOLUTION, fps=25.0)
    settings = CameraRigSettings(instance=rig_id, camera=cam_settings)
    cam = SimCamera(cam_settings, rig_id)
    cam.connect()
    det = build_detector(settings, cam)
    assert cam.renderer is not None
    seen = found = 0
    nees, err = [], []
    t_truth = 0.0
    for k in range(round((LAUNCH_S + 1.9) * 25)):  # to the hitting plane
        t = k / 25.0
        while t_truth <= t + 1e-9:
            cam.feed(_truth(t_truth, flight, launch))
            t_truth += 0.004
        frame = cam.grab(t)
        res = det.process(frame.left, frame.right, frame.stamp)
        p, in_play = cam.ball_at(frame.stamp)
        if not in_play:
            assert res.fix is None, (t, res.reason)  # nothing before the launch
            continue
        if not _in_both_eyes(cam.renderer, p):
            continue
        seen += 1
        if res.fix is not None:
            found += 1
            e = res.fix.position - p
            err.append(float(np.linalg.norm(e)))
            nees.append(float(e @ np.linalg.solve(res.fix.covariance, e)))
    assert seen >= 40
    assert found >= 0.9 * seen, (found, seen)
    assert np.median(err) < 0.35  # at 7-17 m with a 12 cm baseline at HD (f ~530 px)
    # Honest covariances: normalised squared errors of a 3-D Gaussian average 3; well above
    # that would be an overconfident rig, far below a useless one.
    assert 0.2 < float(np.mean(nees)) < 6.0, np.mean(nees)
