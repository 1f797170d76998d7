"""Every subscriber of every service node, fed malformed payloads in the running match (harness).

The match is built as `esther bench table1` builds it; every key each node subscribes to is
discovered as the node declares it; each node gets at least N_INPUTS malformed payloads, shared
among its keys (fixed cases, then the seeded mutation fuzzer on valid encodings seen on the bus
and the factories' examples), published raw from another endpoint. Each must be rejected and
counted on the node's own bus, nothing may raise, and afterwards every node must still do its job:
the match plays its ball (the fusion tracks it, the strategizer plans, the drivers move), the base
driver obeys an E-stop at once and the arm driver holds.
"""

from __future__ import annotations

import itertools
import math
from typing import Any

import numpy as np
import pytest
from factories import examples
from fuzz_harness import N_INPUTS, Declared, concrete_keys, discover, errors, feed, node
from fuzz_inputs import Mutator, Tally, fixed_cases
from pydantic import BaseModel

from esther_shared import schemas as s
from esther_shared.schemas import encode
from esther_stack.harness import Harness
from esther_stack.match import HarnessMatch, MatchConfig, build_harness

EXAMPLES: dict[type[BaseModel], BaseModel] = {type(e): e for e in examples()}
MAX_SEED_BYTES = 4096  # a LiDAR scan is ~100 kB: mutate the factories' small one, not a real one
MATCH_SERVICES = ("sim", "fusion", "strategizer", "base_driver", "arm_driver")


def match_config() -> MatchConfig:
    # One ball, launched soon after autonomous mode (requested at 1 s): the proof that the robot
    # still plays after the fuzz. LiDAR on, as in the match (the base driver subscribes to scans).
    return MatchConfig(vision="model", trials=1, first_launch_s=1.5, seed=0)


class Fuzzed:
    """The match, warmed up (every service up, autonomous mode granted, no ball yet), with every
    endpoint's declared subscriptions and the first valid payloads seen on every key."""

    def __init__(self) -> None:
        self.seen: dict[str, list[bytes]] = {}

        def on(_t: float, _sender: str, key: str, payload: bytes) -> None:
            lst = self.seen.setdefault(key, [])
            if len(lst) < 8 and len(payload) <= MAX_SEED_BYTES:
                lst.append(payload)

        with discover() as found:
            self.m: HarnessMatch = build_harness(match_config())
            self.h.listen(on)
            self.h.run_for(1.5)
        self.h._listeners.clear()
        self.h.net.on_publish = None
        self.found: dict[str, Declared] = found
        self.link = self.h.net.link
        self.h.net.link = None  # no delay on delivery: each payload is drained at once, time stands still

    @property
    def h(self) -> Harness:
        return self.m.harness

    def fuzz(self, service: str, tally: Tally, n: int = N_INPUTS) -> list[str]:
        """Feed each of the node's keys its share of ``n`` malformed payloads; returns the keys."""
        a = node(self.h, service)
        decl = self.found[a.ctx.bus.name]
        assert decl.topics, f"{service} declared no subscription"
        keys = [(k, model) for expr, model in decl.topics for k in concrete_keys(expr)]
        share = math.ceil(n / len(keys))
        for i, (key, model) in enumerate(keys):
            seeds = [encode(EXAMPLES[model]), *self.seen.get(key, [])]
            mut = Mutator(np.random.default_rng([len(key), i, *key.encode()]), seeds)
            feed(self.h, a, key, itertools.chain(fixed_cases(EXAMPLES[model]), mut), n_malformed=share, tally=tally)
        return [k for k, _ in keys]

    def resume(self) -> None:
        """Back to the match's link model, with an operator's recovery if a valid mutant engaged the
        E-stop (releases come only from ops) or left the robot out of autonomous mode."""
        h, k = self.h, self.m.keys
        h.net.link = self.link
        ops = h.bus("ops")
        ops.publisher(k.estop_release).put(s.EStop(stamp=h.now, engaged=False, source="ops"))
        h.run_for(0.05)
        ops.query(k.mode_request, s.ModeRequest(stamp=h.now, mode=s.RobotMode.AUTONOMOUS, requester="ops"))
        h.run_for(0.05)
        ops.close()

    def play(self, limit_s: float = 20.0) -> list[Any]:
        """Run the match until its ball has an outcome; the completed trials."""
        h = self.h
        while h.now < limit_s and not self.m.world.done:
            h.run_for(0.5)
        return self.m.log.done()


@pytest.mark.slow
def test_every_subscriber_rejects_counts_and_still_works(record_tally: Any) -> None:
    f = Fuzzed()
    assert {a.node.service for a in f.h.nodes} == set(MATCH_SERVICES)
    err0 = errors(f.h)
    for service in MATCH_SERVICES:
        tally = Tally(f"subscriber {service}")
        keys = f.fuzz(service, tally)
        tally.notes = f"{len(keys)} keys"
        record_tally(tally)
        assert tally.rejected >= N_INPUTS
    k = f.m.keys
    watch = f.h.bus("watch")
    cmds: list[tuple[float, s.BaseCommand]] = []
    arm: list[s.ArmState] = []
    states: list[s.BallState] = []
    watch.subscribe(k.base_command, lambda m, _k: cmds.append((f.h.now, m)))
    watch.subscribe(k.arm_state, lambda m, _k: arm.append(m))
    watch.subscribe(k.ball_state, lambda m, _k: states.append(m))

    f.resume()
    assert node(f.h, "base_driver").node.mode == s.RobotMode.AUTONOMOUS
    trials = f.play()
    assert errors(f.h) == err0, f"a node raised after the fuzz: {f.h.scheduler.last_error}"
    assert len(trials) == 1 and trials[0].outcome, "the match did not play its ball after the fuzz"
    assert trials[0].predictions, "the fusion predicted nothing for the ball"
    assert states, "the fusion published no ball state"
    assert max(abs(c.left) for _, c in cmds) > 0.1, "the chair never moved for the ball"

    # The base driver still obeys an E-stop at once; the arm driver holds.
    t_e = f.h.now
    watch.publisher(k.estop).put(s.EStop(stamp=t_e, engaged=True, source="ops", reason="after the fuzz"))
    f.h.run_for(0.2)
    after = [c for t, c in cmds if t >= t_e]
    assert after and all(c.left == 0.0 and c.right == 0.0 for c in after)
    assert node(f.h, "base_driver").node.mode == s.RobotMode.ESTOP
    assert arm[-1].status == s.ArmStatus.SAFE_HOLD
    assert errors(f.h) == err0


@pytest.mark.slow
def test_camera_rig_subscriber(record_tally: Any) -> None:
    """The rig (not in the model-detection match) beside the world: its truth feed fuzzed, then it
    must still detect the ball in its rendered frames."""
    from esther_camera_rig.node import CameraRigNode
    from esther_sim.node import WorldNode, WorldSettings

    with discover() as found:
        h = Harness(seed=2)
        h.add(WorldNode, WorldSettings(trials=1, first_launch_s=0.5, wait_for_autonomous=False, with_lidar=False))
        rig = h.add(CameraRigNode, CameraRigNode.settings_model.model_validate(
            {"instance": "rig1", "camera": {"type": "sim", "layout": "court", "resolution": "HD", "fps": 25.0}}))
        h.run_for(0.2)
    a = node(h, "camera_rig")
    decl = found[a.ctx.bus.name]
    assert decl.topics
    err0 = errors(h)
    tally = Tally("subscriber camera_rig")
    keys = [(k, model) for expr, model in decl.topics for k in concrete_keys(expr)]
    for i, (key, model) in enumerate(keys):
        mut = Mutator(np.random.default_rng([3, i]), [encode(EXAMPLES[model])])
        feed(h, a, key, itertools.chain(fixed_cases(EXAMPLES[model]), mut),
             n_malformed=math.ceil(N_INPUTS / len(keys)), tally=tally)
    tally.notes = f"{len(keys)} keys"
    record_tally(tally)
    assert tally.rejected >= N_INPUTS
    dets: list[s.BallDetection] = []
    h.bus("watch").subscribe(h.nodes[0].ctx.keys.detection("rig1"), lambda m, _k: dets.append(m))
    h.run_for(2.5)  # the ball is launched at 0.5 s and flies past the rigs
    assert errors(h) == err0
    assert dets and rig.published > 0, "the rig detected nothing after the fuzz"
