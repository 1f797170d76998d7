"""The simulated backend: rendered VGA frames following SimTruth on the bus, through the node."""

from __future__ import annotations

import numpy as np
import pytest

from esther_camera_rig.node import CameraRigNode
from esther_camera_rig.settings import CameraRigSettings, SimCameraSettings
from esther_shared.keys import Keys
from esther_shared.schemas import BallDetection, SimTruth
from esther_stack.harness import Harness

render = pytest.importorskip("esther_sim.render")


def test_node_on_the_simulated_court_follows_the_truth() -> None:
    rig = next(r for r in render.load_rigs("court") if r.id == "rig1")
    start = rig.pose.apply(np.array([-0.6, 0.1, 2.6]))
    vel = rig.pose.R @ np.array([2.5, -0.5, 0.0])  # across the view, ~2.6 m from the rig: ~10 px

    def truth(t: float) -> SimTruth:
        p = start + vel * t
        return SimTruth(stamp=t, ball_in_play=True, ball_position=tuple(p), ball_velocity=tuple(vel),
                        ball_spin=(0.0, 0.0, 0.0), base_x=0.0, base_y=0.0, base_yaw=0.0, base_v=0.0, base_omega=0.0,
                        arm_q=(0.0,) * 7, racket_centre=(0.0, 0.0, 1.0), racket_normal=(1.0, 0.0, 0.0))

    h = Harness(seed=4)
    keys = Keys()
    world = h.bus("world")
    pub = world.publisher(keys.sim_truth)
    h.scheduler.call_every(0.004, lambda: pub.put(truth(h.now)), first_s=0.0)
    dets: list[BallDetection] = []
    world.subscribe(keys.detection("rig1"), lambda m, k: dets.append(m))
    settings = CameraRigSettings(instance="rig1", camera=SimCameraSettings(rig="rig1", resolution="VGA", fps=30.0))
    node = h.add(CameraRigNode, settings)
    h.run_for(0.6)
    h.stop()
    assert node.state == "running" and node.frames >= 17
    assert len(dets) >= 8
    for m in dets:
        p_true = start + vel * m.stamp  # the capture stamp: the middle of the exposure
        assert np.linalg.norm(np.asarray(m.position) - p_true) < 0.08
        assert m.stamp < m.published  # captured before it was sent
