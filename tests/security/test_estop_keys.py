"""E-stop releases count only on keys.estop_release (the key the router's ACL reserves for ops)."""

from __future__ import annotations

import numpy as np

from esther_arm_driver.node import ArmDriverNode
from esther_shared import schemas as s
from esther_shared.keys import Keys
from esther_sim.arm import ArmPlant
from esther_stack.harness import Harness

K = Keys()


def test_the_arm_driver_ignores_releases_on_the_engage_key() -> None:
    h = Harness(5)
    world = h.bus("world")
    plant = ArmPlant.at_rest(np.zeros(7))
    fb = world.publisher(K.sim_arm_feedback)
    world.subscribe(K.sim_arm_setpoint, lambda m, _k: plant.set_reference(m.stamp, m.q, m.qd, m.qdd))

    def tick() -> None:
        plant.advance_to(h.now)
        fb.put(s.ArmFeedback(stamp=h.now, q=tuple(plant.q), qd=tuple(plant.qd)))

    h.scheduler.call_every(0.002, tick)
    node = h.add(ArmDriverNode)
    intruder, ops = h.bus("intruder"), h.bus("ops")
    h.run_for(0.1)
    intruder.publisher(K.estop).put(s.EStop(stamp=h.now, engaged=True, source="rig1", reason="anyone may stop"))
    h.run_for(0.05)
    assert node.core.estop
    intruder.publisher(K.estop).put(s.EStop(stamp=h.now, engaged=False, source="ops"))
    h.run_for(0.05)
    assert node.core.estop, "a release on the engage key must not count"
    ops.publisher(K.estop_release).put(s.EStop(stamp=h.now, engaged=False, source="ops"))
    h.run_for(0.05)
    assert not node.core.estop
    h.stop()
