"""What the fuzzing found, each fixed in its service; these keep it fixed."""

from __future__ import annotations

import math

import numpy as np

from esther_base_driver.node import BaseDriverNode, BaseDriverSettings
from esther_base_driver.sim_mcu import SimMcuSettings
from esther_shared import schemas as s
from esther_stack.harness import Harness


def _base() -> tuple[Harness, BaseDriverNode]:
    h = Harness(seed=1)
    node = h.add(BaseDriverNode, BaseDriverSettings(link=SimMcuSettings(rc_switch="autonomous"),
                                                    lidar={"enabled": False}))
    h.run_for(0.1)
    return h, node


def test_base_driver_refuses_imu_samples_no_sensor_can_give() -> None:
    # An accelerometer reading of 1e308 (or one stamped far in the future) blew the filter up:
    # the next control tick planned from a non-finite pose and raised in free_distance.
    h, node = _base()
    imu = h.bus("imu").publisher(h.nodes[0].ctx.keys.sim_chair_imu)
    t_filter = node.ekf.t
    for sample in (s.ImuSample(stamp=h.now, gyro=(0.0, 0.0, 0.0), accel=(1e308, 0.0, 9.81)),
                   s.ImuSample(stamp=h.now, gyro=(0.0, 0.0, -1e6), accel=(0.0, 0.0, 9.81)),
                   s.ImuSample(stamp=h.now + 1e9, gyro=(0.0, 0.0, 0.0), accel=(0.0, 0.0, 9.81))):
        imu.put(sample)
        h.run_for(0.0)
    assert node.imu_refused == 3
    assert node.ekf.t <= h.now and node.ekf.t >= t_filter
    t_real = h.now
    imu.put(s.ImuSample(stamp=t_real, gyro=(0.0, 0.0, 0.1), accel=(0.2, 0.0, 9.81)))  # a real one is fused
    h.run_for(0.02)  # past the filter's fusion lag
    assert node.imu_refused == 3 and node.ekf.t_imu >= t_real
    h.run_for(0.5)
    assert h.scheduler.errors == 0 and all(math.isfinite(v) for v in node.ekf.pose)


def test_base_driver_never_plans_from_a_diverged_filter() -> None:
    h, node = _base()
    k = h.nodes[0].ctx.keys
    ops = h.bus("ops")
    req = s.ModeRequest(stamp=h.now, mode=s.RobotMode.AUTONOMOUS, requester="ops")
    assert ops.query(k.mode_request, req)[0].accepted
    ops.publisher(k.base_goal).put(s.BaseGoal(stamp=h.now, x=1.0, y=0.0, yaw=0.0, arrive_by=h.now + 2, flight_id=1))
    cmds: list[s.BaseCommand] = []
    ops.subscribe(k.base_command, lambda m, _k: cmds.append(m))
    node.ekf.x[0] = np.inf  # what a corrupt input did before the IMU check
    h.run_for(0.1)
    assert h.scheduler.errors == 0
    assert all(math.isfinite(v) for v in node.ekf.pose)
    assert cmds and all(math.isfinite(c.left) and math.isfinite(c.right) for c in cmds)


def test_wam_bridge_drops_feedback_it_cannot_parse_and_replays() -> None:
    # A FEEDBACK frame with a valid CRC and an unknown status byte raised ValueError in the reader
    # thread (which then died: no feedback ever again); a replayed frame was taken as new.
    from esther_arm_driver import protocol as ap
    from esther_arm_driver.backend import WamBridgeSettings
    from esther_arm_driver.wam_bridge import WamBridgeBackend

    be = WamBridgeBackend(WamBridgeSettings(), 500.0, lambda: 0.0)
    q = np.full(7, 0.1)
    good = ap.feedback(0.0, q, q, ap.WamStatus.TRACKING)
    be._receive(ap.encode(ap.FrameType.FEEDBACK, 1, good[:-1] + bytes([7])))
    be._receive(ap.encode(ap.FrameType.FEEDBACK, 2, ap.feedback(0.0, np.full(7, np.nan), q, ap.WamStatus.TRACKING)))
    assert be.bad_payloads == 2 and be.feedback() is None
    be._receive(ap.encode(ap.FrameType.FEEDBACK, 3, good))
    fb = be.feedback()
    assert fb is not None and np.allclose(fb.q, 0.1)
    be._receive(ap.encode(ap.FrameType.FEEDBACK, 3, ap.feedback(0.0, -q, q, ap.WamStatus.TRACKING)))
    assert be.out_of_order == 1 and be.feedback() is fb
