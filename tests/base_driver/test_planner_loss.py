"""Autonomy ends when no strategizer is left (its process died, or the driver lost the router: every
remote liveliness token vanishes with the router), and comes back only on a new explicit request."""

from __future__ import annotations

from test_node import Rig

from esther_shared import schemas as s


def test_strategizer_gone_drops_autonomy_until_a_new_request() -> None:
    r = Rig()
    token = r.bus.declare_alive(r.keys.alive("strategizer", "0"))
    r.h.run_for(0.3)
    assert r.request(s.RobotMode.AUTONOMOUS).accepted
    r.drive(1.0, 0.0, 0.0, 0.5)
    assert r.node.mode == s.RobotMode.AUTONOMOUS
    token.undeclare()
    r.h.run_for(0.01)
    assert r.node.mode == s.RobotMode.IDLE
    assert r.modes[-1].mode == s.RobotMode.IDLE and r.modes[-1].source == "bus"
    r.drive(1.0, 0.0, 0.0, 0.5)  # goals still come: the chair stays stopped
    assert r.cmds[-1][1].left == 0.0 and r.cmds[-1][1].right == 0.0
    r.bus.declare_alive(r.keys.alive("strategizer", "0"))  # back: still idle until asked
    r.h.run_for(0.3)
    assert r.node.mode == s.RobotMode.IDLE
    assert r.request(s.RobotMode.AUTONOMOUS).accepted


def test_a_second_strategizer_left_keeps_autonomy() -> None:
    r = Rig()
    a = r.bus.declare_alive(r.keys.alive("strategizer", "0"))
    r.bus.declare_alive(r.keys.alive("strategizer", "1"))
    r.h.run_for(0.3)
    assert r.request(s.RobotMode.AUTONOMOUS).accepted
    a.undeclare()
    r.h.run_for(0.05)
    assert r.node.mode == s.RobotMode.AUTONOMOUS
