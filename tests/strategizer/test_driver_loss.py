"""The strategizer's mode is the base driver's: with the driver's liveliness token gone (the driver
died, or the strategizer lost the router) it is idle and sends nothing to the arm until told again."""

from __future__ import annotations

from esther_shared import schemas as s
from esther_stack.harness import Harness
from esther_strategizer.node import StrategizerNode, StrategizerSettings


def test_driver_gone_means_idle_until_a_mode_arrives() -> None:
    h = Harness(seed=1)
    node = h.add(StrategizerNode, StrategizerSettings())
    bus = h.bus("test")
    k = h.nodes[0].ctx.keys
    token = bus.declare_alive(k.alive("base_driver", "0"))
    mode = bus.publisher(k.mode)
    h.run_for(0.1)
    mode.put(s.ModeState(stamp=h.now, mode=s.RobotMode.AUTONOMOUS, source="ops"))
    h.run_for(0.1)
    assert node.core.mode == s.RobotMode.AUTONOMOUS
    token.undeclare()
    h.run_for(0.05)
    assert node.core.mode == s.RobotMode.IDLE
    bus.declare_alive(k.alive("base_driver", "0"))  # back: still idle until the driver says otherwise
    h.run_for(0.5)
    assert node.core.mode == s.RobotMode.IDLE
