"""The base driver in the harness: firmware in-process (sim MCU), the sim chair plant, modes and safety."""

from __future__ import annotations

import math
from typing import Any

import pytest
from bd_world import ChairWorld, ChairWorldSettings

from esther_base_driver.node import BaseDriverNode, BaseDriverSettings
from esther_base_driver.planner import bang_bang_time
from esther_base_driver.sim_mcu import SimMcuSettings
from esther_shared import schemas as s
from esther_shared.robot import CHAIR
from esther_stack.harness import Harness


class Rig:
    def __init__(self, *, rc_switch: str = "autonomous", link: Any = None, **fields: Any) -> None:
        self.h = Harness(seed=3)
        self.world = self.h.add(ChairWorld, ChairWorldSettings())
        settings = BaseDriverSettings(link=link or SimMcuSettings(rc_switch=rc_switch), **fields)
        self.node = self.h.add(BaseDriverNode, settings)
        self.bus = self.h.bus("test")
        k = self.h.nodes[0].ctx.keys
        self.keys = k
        self.goal_pub = self.bus.publisher(k.base_goal)
        self.estop_pub = self.bus.publisher(k.estop)
        self.release_pub = self.bus.publisher(k.estop_release)
        self.cmds: list[tuple[float, s.BaseCommand]] = []
        self.states: list[s.BaseState] = []
        self.modes: list[s.ModeState] = []
        self.bus.subscribe(k.base_command, lambda m, _k: self.cmds.append((self.h.now, m)))
        self.bus.subscribe(k.base_state, lambda m, _k: self.states.append(m))
        self.bus.subscribe(k.mode, lambda m, _k: self.modes.append(m))

    def request(self, mode: s.RobotMode, requester: str = "ops") -> s.ModeReply:
        replies = self.bus.query(self.keys.mode_request, s.ModeRequest(stamp=self.h.now, mode=mode,
                                                                       requester=requester))
        self.h.run_for(0.0)
        assert len(replies) == 1
        return replies[0]

    def goal(self, x: float, y: float, yaw: float = 0.0) -> None:
        self.goal_pub.put(s.BaseGoal(stamp=self.h.now, x=x, y=y, yaw=yaw, arrive_by=self.h.now + 2.0, flight_id=1))

    def drive(self, x: float, y: float, yaw: float, seconds: float, rate_hz: float = 100.0) -> None:
        n = int(seconds * rate_hz)
        for _ in range(n):
            self.goal(x, y, yaw)
            self.h.run_for(1.0 / rate_hz)


def test_autonomous_only_on_request_and_reach_time() -> None:
    r = Rig()
    r.h.run_for(0.2)
    assert r.node.mode == s.RobotMode.IDLE
    r.drive(1.0, 0.0, 0.0, 0.5)
    assert abs(r.world.plant.state.x) < 1e-6, "moved without an autonomous request"
    rep = r.request(s.RobotMode.AUTONOMOUS)
    assert rep.accepted and rep.mode == s.RobotMode.AUTONOMOUS
    t0 = r.h.now
    r.drive(1.0, 0.0, 0.0, 3.0)
    arrive = None
    for t, x, y, _yaw, v, _ in r.world.trace:
        if t < t0:
            continue
        ok = math.hypot(x - 1.0, y) < 0.02 and abs(v) < 0.05
        if ok and arrive is None:
            arrive = t - t0
        elif not ok:
            arrive = None
    t_min = bang_bang_time(1.0, CHAIR.accel_mps2, CHAIR.decel_mps2, CHAIR.v_max_mps)
    # Against the full measured limits (the plan uses 90% of them, see BaseDriverSettings).
    assert arrive is not None and arrive <= 1.1 * t_min
    assert r.modes[-1].mode == s.RobotMode.AUTONOMOUS
    assert len(r.states) >= 100 * 3.5  # >= 100 Hz
    assert r.node.link is not None and r.node.link.counters.rejected() == 0


def test_autonomous_refused_unless_the_rc_switch_allows() -> None:
    r = Rig(rc_switch="idle")
    r.h.run_for(0.2)
    rep = r.request(s.RobotMode.AUTONOMOUS)
    assert not rep.accepted and "RC switch at idle" in rep.reason
    rep = r.request(s.RobotMode.MANUAL)
    assert not rep.accepted


def test_estop_zeroes_at_once_and_releases_only_to_idle() -> None:
    r = Rig()
    r.h.run_for(0.2)
    assert r.request(s.RobotMode.AUTONOMOUS).accepted
    r.drive(2.0, 0.0, 0.0, 0.8)
    assert r.cmds[-1][1].left > 1.0
    t_e = r.h.now
    r.estop_pub.put(s.EStop(stamp=t_e, engaged=True, source="ops", reason="test"))
    r.h.run_for(0.0)
    first_zero = next(t for t, c in r.cmds if t >= t_e and c.left == 0.0 and c.right == 0.0)
    assert first_zero - t_e == 0.0
    assert r.node.mode == s.RobotMode.ESTOP and r.modes[-1].mode == s.RobotMode.ESTOP
    r.drive(2.0, 0.0, 0.0, 0.5)
    i0 = next(i for i, (t, c) in enumerate(r.cmds) if t >= t_e and c.left == 0.0)
    assert all(c.left == 0.0 and c.right == 0.0 for _, c in r.cmds[i0:])
    rep = r.request(s.RobotMode.AUTONOMOUS)
    assert not rep.accepted and rep.mode == s.RobotMode.ESTOP
    r.estop_pub.put(s.EStop(stamp=r.h.now, engaged=False, source="ops"))  # not the release key
    r.release_pub.put(s.EStop(stamp=r.h.now, engaged=False, source="intruder"))
    r.h.run_for(0.05)
    assert r.node.mode == s.RobotMode.ESTOP
    r.release_pub.put(s.EStop(stamp=r.h.now, engaged=False, source="ops"))
    r.h.run_for(0.05)
    assert r.node.mode == s.RobotMode.IDLE
    assert r.request(s.RobotMode.AUTONOMOUS).accepted


def test_stale_goal_stops_the_chair() -> None:
    r = Rig()
    r.h.run_for(0.2)
    assert r.request(s.RobotMode.AUTONOMOUS).accepted
    r.drive(5.0, 0.0, 0.0, 1.0)
    assert r.world.plant.state.v > 1.0
    r.h.run_for(2.5)  # no more goals
    assert abs(r.world.plant.state.v) < 0.01
    assert r.world.plant.state.x < 5.0 - 0.5


def test_geofence_clamps_goals() -> None:
    r = Rig()
    r.h.run_for(0.2)
    assert r.request(s.RobotMode.AUTONOMOUS).accepted
    r.drive(-20.0, 0.0, 0.0, 8.0)
    fence_x = r.node.cmap.fence.x_min + r.node.st.footprint_radius_m
    assert r.world.plant.state.x == pytest.approx(fence_x, abs=0.05)


def test_missing_serial_device_is_a_safe_idle_with_a_clear_error() -> None:
    from esther_base_driver.link import SerialLinkSettings

    r = Rig(link=SerialLinkSettings(port="/dev/no-such-esther-mcu"))
    r.h.run_for(1.5)
    rep = r.request(s.RobotMode.AUTONOMOUS)
    assert not rep.accepted and "no-such-esther-mcu" in rep.reason
    assert r.node.health().level == s.HealthLevel.ERROR
    assert all(c.left == 0.0 for _, c in r.cmds)
    assert "link_down" in r.states[-1].faults


def test_malformed_inputs_are_counted_not_fatal() -> None:
    r = Rig()
    r.h.run_for(0.1)
    for key in (r.keys.base_goal.key, r.keys.estop.key, r.keys.sim_chair_imu.key):
        r.bus.publish_raw(key, b'{"stamp": NaN}')
    r.h.run_for(0.1)
    assert r.h.nodes[1].ctx.bus.stats.rejected_count() == 3
    assert r.h.scheduler.errors == 0


def test_localization_after_a_2m_dash_with_wheel_slip() -> None:
    """Planned at the measured full acceleration and braking: the simulated tyres slip."""
    r = Rig(accel_mps2=CHAIR.accel_mps2, decel_mps2=CHAIR.decel_mps2)
    r.h.run_for(1.0)  # standing still: the filter learns the IMU biases
    assert r.request(s.RobotMode.AUTONOMOUS).accepted
    r.drive(2.0, 0.0, 0.0, 3.5)
    slips = sum(1 for *_, sl in r.world.trace if sl)
    assert slips > 20, "the dash did not make the wheels slip"
    assert r.node.ekf.slip_events >= 1
    st = r.world.plant.state
    est = r.states[-1]
    err = math.hypot(est.x - st.x, est.y - st.y)
    print(f"2 m dash: {slips} slipping plant samples, final position error {err * 100:.2f} cm")
    assert st.x > 1.8
    assert err <= 0.03


@pytest.mark.slow
def test_goals_at_100_hz_through_the_whole_chain_respect_the_limits() -> None:
    """Random goals jumping every 0.2-0.6 s and jittering every 10 ms; firmware, ODrive and plant in the loop.

    The planner's wheel speeds (what the chair is asked to do) never break the driver's limits, and
    the simulated chair never moves faster than the top speed.
    """
    import random

    from bd_limits import violations

    r = Rig()
    refs: list[tuple[float, float]] = []
    r.h.run_for(0.3)
    assert r.request(s.RobotMode.AUTONOMOUS).accepted
    orig = r.node.planner.step

    def step(*a: Any, **k: Any) -> tuple[float, float]:
        out = orig(*a, **k)
        refs.append(out)
        return out

    r.node.planner.step = step  # type: ignore[method-assign]
    rnd = random.Random(5)
    for _ in range(12):
        gx, gy, gyaw = rnd.uniform(-2, 2), rnd.uniform(-2, 2), rnd.uniform(-math.pi, math.pi)
        for _ in range(rnd.randint(20, 60)):
            r.goal(gx + rnd.uniform(-0.03, 0.03), gy + rnd.uniform(-0.03, 0.03), gyaw)
            r.h.run_for(0.01)
    lim = r.node.limits
    assert len(refs) > 1000
    assert not violations(refs, lim, 1.0 / r.node.st.control_rate_hz)
    assert max(abs(row[4]) for row in r.world.trace) <= lim.speed_mps + 1e-6
    assert r.node.link is not None and r.node.link.counters.rejected() == 0


def test_a_host_stall_is_not_a_lost_link() -> None:
    """The link is judged at the control loop's last read: a host descheduled for 300 ms (between
    its read and its mode update, or before its next read) has not lost the board; a board silent
    for 300 ms at a read has been lost, and so has a link no loop has read for a second."""
    r = Rig()
    r.h.run_for(0.2)
    assert r.request(s.RobotMode.AUTONOMOUS).accepted
    n = r.node
    t = n.last_poll
    assert t > 0 and n._link_alive(t + 0.3)  # stalled after a read that found the board
    n.status_rx = t - 0.3
    assert not n._link_alive(t)  # read, and the board had been silent for 300 ms
    n.status_rx = t
    assert not n._link_alive(t + 1.5)  # nobody has read the link for 1.5 s
    r.h.run_for(0.1)
    assert n.mode == s.RobotMode.AUTONOMOUS
