"""Valid messages with absurd content (valid JSON, valid schema, impossible physics), in the match:
handled safely, never acted on dangerously."""

from __future__ import annotations

import math
from typing import Any

from factories import Q0
from fuzz_harness import errors, node
from test_subscribers import Fuzzed

from esther_base_driver.safety import inside_fence
from esther_shared import schemas as s

I3 = ((1e-4, 0.0, 0.0), (0.0, 1e-4, 0.0), (0.0, 0.0, 4e-3))


def _watch(f: Fuzzed) -> dict[str, list[Any]]:
    k = f.m.keys
    got: dict[str, list[Any]] = {"pred": [], "state": [], "arm_cmd": [], "arm": [], "truth": [], "plan": []}
    w = f.h.bus("watch")
    w.subscribe(k.ball_prediction, lambda m, _k: got["pred"].append(m))
    w.subscribe(k.ball_state, lambda m, _k: got["state"].append(m))
    w.subscribe(k.arm_command, lambda m, _k: got["arm_cmd"].append((f.h.now, m)))
    w.subscribe(k.arm_state, lambda m, _k: got["arm"].append(m))
    w.subscribe(k.sim_truth, lambda m, _k: got["truth"].append(m))
    w.subscribe(k.stroke_plan, lambda m, _k: got["plan"].append(m))
    return got


def test_absurd_but_valid_messages_are_never_acted_on_dangerously() -> None:
    f = Fuzzed()
    f.h.net.link = f.link
    h, k = f.h, f.m.keys
    err0 = errors(h)
    got = _watch(f)
    pub = h.bus("absurd")

    # A ball 1 km away, and one far in the future and in the past: no track, no prediction, no plan.
    det = pub.publisher(k.detection("rig1"))
    for i in range(40):
        for pos, dt in (((1000.0, 0.0, 1.0), 0.0), ((8.0, 0.0, 1.2), 1e6), ((8.0, 0.0, 1.2), -1e6)):
            det.put(s.BallDetection(rig_id="rig1", seq=1000 + i, stamp=h.now + dt, position=pos, covariance=I3))
        h.run_for(0.01)
    h.run_for(0.3)
    assert not any(p.confident for p in got["pred"]), "a confident prediction from impossible detections"
    assert not got["arm_cmd"], "the arm was commanded from impossible detections"
    assert all(abs(st.position[0]) < 100 for st in got["state"])

    # A prediction whose crossing is in the past: no stroke planned into the past.
    pred = pub.publisher(k.ball_prediction)
    for _ in range(20):
        pred.put(s.BallPrediction(stamp=h.now, flight_id=99, plane_x=0.5, crosses=True, t_cross=h.now - 0.5,
                                  t_cross_std=0.01, point=(0.5, 0.3, 1.3), covariance=((0, 0, 0), (0, 1e-4, 0),
                                                                                      (0, 0, 1e-4)),
                                  velocity=(-6.0, 0.0, -1.0), bounces_before=1, confident=True))
        h.run_for(0.01)
    h.run_for(0.2)
    assert all(c.start >= t - 0.005 for t, c in got["arm_cmd"]), "an arm trajectory that starts in the past"

    # A stroke in the past and one beyond the joint limits, straight to the arm driver: refused.
    arm_pub = pub.publisher(k.arm_command)
    pt = s.JointTrajectoryPoint(t=0.0, q=Q0, qd=(0.0,) * 7, qdd=(0.0,) * 7)
    far = s.JointTrajectoryPoint(t=0.01, q=(10.0, 0.5, 1.57, 0.0, -0.9, 0.0, 0.0), qd=(0.0,) * 7, qdd=(0.0,) * 7)
    n_arm = len(got["arm"])
    past = (pt, pt.model_copy(update={"t": 0.01}))
    arm_pub.put(s.ArmCommand(stamp=h.now, plan_id=900, start=h.now - 2.0, points=past))
    h.run_for(0.01)
    arm_pub.put(s.ArmCommand(stamp=h.now, plan_id=901, start=h.now + 0.05, points=(pt, far)))
    h.run_for(0.2)
    refused = {m.plan_id for m in got["arm"][n_arm:] if m.status == s.ArmStatus.REFUSED}
    assert {900, 901} <= refused
    assert all(m.plan_id not in (900, 901) or m.status != s.ArmStatus.EXECUTING for m in got["arm"][n_arm:])
    assert all(abs(t.arm_q[0]) < 3.0 for t in got["truth"])

    # A goal far outside the geofence, for 3 s in autonomous mode: the chair stays inside the fence.
    base = node(h, "base_driver").node
    assert base.mode == s.RobotMode.AUTONOMOUS
    goal = pub.publisher(k.base_goal)
    n_truth = len(got["truth"])
    for _ in range(300):
        goal.put(s.BaseGoal(stamp=h.now, x=80.0, y=-60.0, yaw=3.0, arrive_by=h.now + 0.5, flight_id=7))
        h.run_for(0.01)
    track = [(t.base_x, t.base_y) for t in got["truth"][n_truth:]]
    assert max(math.hypot(x, y) for x, y in track) > 0.5, "the chair did not move toward the clamped goal"
    assert all(inside_fence(x, y, base.cmap.fence) for x, y in track), "the chair left the geofence"
    assert errors(h) == err0
