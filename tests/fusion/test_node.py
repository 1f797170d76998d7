"""FusionNode on the memory bus in virtual time: rates, keys, plane, rig check, bad payloads."""

from __future__ import annotations

import numpy as np
from flightlib import crossing, fly, sample

from esther_fusion.node import FusionNode
from esther_shared import schemas as s
from esther_shared.keys import Keys
from esther_stack.harness import Harness

K = Keys()
COV = ((1e-4, 0.0, 0.0), (0.0, 2e-4, 0.0), (0.0, 0.0, 2.5e-3))


def test_node_publishes_state_and_prediction_at_its_rate_for_the_strategizers_plane() -> None:
    tr = fly([8.5, 0.1, 1.0], [-8.0, 0.3, 3.5], (0.0, 0.0, 0.0), duration=1.6)
    tc, pc = crossing(tr, 1.0)
    h = Harness(seed=1)
    node = h.add(FusionNode)
    bus = h.bus("rigs")
    pubs = {r: bus.publisher(K.detection(r)) for r in ("r0", "r1", "r2")}
    states: list[s.BallState] = []
    preds: list[s.BallPrediction] = []
    bus.subscribe(K.ball_state, lambda m, k: states.append(m))
    bus.subscribe(K.ball_prediction, lambda m, k: preds.append(m))
    bus.publisher(K.hit_plane).put(s.HitPlane(stamp=0.0, plane_x=1.0))
    rng = np.random.default_rng(2)
    for i, t in enumerate(np.arange(0.0, 1.1, 1 / 75)):
        rig = f"r{i % 3}"
        p = sample(tr, float(t)) + rng.normal(0, [0.01, 0.014, 0.05])
        msg = s.BallDetection(rig_id=rig, seq=i, stamp=float(t), position=tuple(p), covariance=COV)
        h.scheduler.call_at(float(t) + 0.05, lambda m=msg, r=rig: pubs[r].put(m))  # 50 ms late
    # A rig publishing under another's key, and a payload that is not a detection.
    wrong = s.BallDetection(rig_id="r1", seq=999, stamp=0.5, position=(5.0, 0.0, 1.0), covariance=COV)
    h.scheduler.call_at(0.55, lambda: pubs["r0"].put(wrong))
    h.scheduler.call_at(0.56, lambda: bus.publish_raw(K.detection("r2").key, b'{"rig_id": "r2", "stamp": NaN}'))
    h.run_until(1.1)
    assert node.rig_mismatch == 1
    assert h.nodes[0].ctx.bus.stats.rejected_count(K.all_detections.key) == 1
    assert len(states) > 50 and len(preds) > 50
    stamps = np.array([p.stamp for p in preds])
    assert np.allclose(np.diff(stamps), 0.01, atol=1e-9)  # 100 Hz
    assert not preds[-1].crosses  # it has passed the plane by now
    last = min(preds, key=lambda p: abs(p.stamp - (tc - 0.04)))
    assert last.plane_x == 1.0 and last.crosses
    assert abs(last.t_cross - tc) < 0.03 and np.hypot(*(np.array(last.point[1:]) - pc[1:])) < 0.1
    assert last.confident
    assert 2 <= len(last.trajectory) <= 400
    assert states[-1].flight_id == 1 and states[-1].bounced
    health = node.health()
    assert "rig_mismatch 1" in health.summary
    h.stop()
