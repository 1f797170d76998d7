"""The arm driver: limits enforced by refusal (never clipping), safe holds, state at the controller rate."""

from __future__ import annotations

import numpy as np
import pytest

from esther_arm_driver.core import ArmDriverCore, DriverConfig, brake
from esther_arm_driver.node import ArmDriverNode
from esther_shared import schemas as s
from esther_shared import wam
from esther_shared.robot import WAM_LIMITS
from esther_sim.arm import ArmPlant
from esther_stack.harness import Harness

Q0 = np.array([-1.1, 1.2, -1.57, 0.9, -0.9, 0.0, 0.0])
A_MAX = np.array(WAM_LIMITS.a_max)


def swing(q0: np.ndarray = Q0, a: float = 6.82, v: float = 3.9, joint: int = 0) -> wam.Knots:
    """A triangle on one joint: accelerate at ``a`` to ``v`` then back to rest."""
    T = v / a
    z = np.zeros(7)
    q1, q2 = q0.copy(), q0.copy()
    q1[joint] += 0.5 * v * T
    q2[joint] += v * T
    v1, a0 = z.copy(), z.copy()
    v1[joint], a0[joint] = v, a
    return wam.Knots(np.array([0.0, T, 2 * T]), np.stack([q0, q1, q2]), np.stack([z, v1, z]), np.stack([a0, -a0, z]))


def command(k: wam.Knots, start: float, stamp: float, plan_id: int = 1) -> s.ArmCommand:
    pts = tuple(s.JointTrajectoryPoint(t=float(k.t[i]), q=tuple(k.q[i]), qd=tuple(k.qd[i]), qdd=tuple(k.qdd[i]))
                for i in range(len(k.t)))
    return s.ArmCommand(stamp=stamp, plan_id=plan_id, start=start, points=pts)


def ready_core(now: float = 0.0, feedback_timeout_s: float = 1e9) -> ArmDriverCore:
    """A core that has seen the arm once; by default it does not expect feedback again (unit tests)."""
    c = ArmDriverCore(DriverConfig(feedback_timeout_s=feedback_timeout_s))
    assert c.setpoint(now) is None  # nothing is streamed before the arm's position is known
    c.on_feedback(Q0, now, now)
    return c


def test_executes_a_valid_trajectory_exactly_then_holds() -> None:
    c = ready_core()
    k = swing()
    assert c.on_command(command(k, 0.1, 0.0), 0.0) == ""
    q, qd, _ = c.setpoint(0.05)
    assert np.array_equal(q, Q0) and not qd.any()
    q, qd, _qdd = c.setpoint(0.1 + 0.3)
    q_ref, qd_ref, _ = k.evaluate(0.3)
    np.testing.assert_allclose(q, q_ref)
    np.testing.assert_allclose(qd, qd_ref)
    assert c.status(0.4)[0] == s.ArmStatus.EXECUTING
    q, qd, _ = c.setpoint(0.1 + k.duration + 0.5)
    np.testing.assert_allclose(q, k.q[-1])
    assert c.status(2.0)[0] == s.ArmStatus.HOLDING


@pytest.mark.parametrize(("k", "what"), [
    (swing(a=8.0), "acceleration"),
    (swing(a=6.82, v=4.2), "velocity"),
    (swing(q0=np.array([-1.1, 1.2, -1.57, 0.9, -0.9, 0.0, 0.0]), a=21.5, v=7.0, joint=3), "elbow position"),
])
def test_a_trajectory_breaking_a_limit_is_refused_with_the_reason(k: wam.Knots, what: str) -> None:
    c = ready_core()
    if what == "elbow position":  # swing the elbow downward past -0.9
        k = wam.Knots(k.t, 2 * k.q[0] - k.q, -k.qd, -k.qdd)
    why = c.on_command(command(k, 0.1, 0.0), 0.0)
    assert what in why
    # Nothing changed: the arm keeps holding where it was (never a clipped version of the command).
    q, qd, _ = c.setpoint(0.5)
    np.testing.assert_array_equal(q, Q0)
    assert not qd.any()


def test_refuses_stale_past_mismatched_and_non_resting_commands() -> None:
    c = ready_core(1.0)
    assert "stale" in c.on_command(command(swing(), 1.2, 0.5), 1.0)
    assert "past" in c.on_command(command(swing(), 0.9, 1.0), 1.0)
    assert "from where" in c.on_command(command(swing(Q0 + 0.1), 1.1, 1.0), 1.0)
    k = swing()
    half = wam.Knots(k.t[:2], k.q[:2], k.qd[:2], np.stack([k.qdd[0], np.zeros(7)]))
    assert "rest" in c.on_command(command(half, 1.1, 1.0), 1.0)
    assert c.refusals == 4


def test_a_new_command_must_start_on_the_running_one() -> None:
    c = ready_core()
    k = swing()
    assert c.on_command(command(k, 0.1, 0.0), 0.0) == ""
    c.setpoint(0.2)
    # Splice at t = 0.4 from the running trajectory's state there: brake base yaw to rest.
    q, qd, _ = c.reference(0.4)
    b = brake(q, qd, WAM_LIMITS, 1.0)
    assert c.on_command(command(b, 0.4, 0.3, plan_id=2), 0.3) == ""
    c.setpoint(0.45)
    assert c.plan_id == 2
    assert "from where" in c.on_command(command(swing(), 0.5, 0.45, plan_id=3), 0.45)


def _brakes_within_limits(c: ArmDriverCore, t0: float) -> np.ndarray:
    dt = 0.002
    prev = c.setpoint(t0)
    for i in range(1, 400):
        cur = c.setpoint(t0 + i * dt)
        assert np.all(np.abs(cur[1] - prev[1]) <= A_MAX * dt + 1e-9)
        prev = cur
    assert not prev[1].any()
    return prev[0]


def test_estop_brakes_within_limits_and_blocks_commands_until_released() -> None:
    c = ready_core()
    assert c.on_command(command(swing(), 0.1, 0.0), 0.0) == ""
    c.setpoint(0.5)
    c.on_estop(s.EStop(stamp=0.5, engaged=True, source="ops", reason="test"), 0.5)
    assert c.status(0.5)[0] == s.ArmStatus.SAFE_HOLD
    q_stop = _brakes_within_limits(c, 0.5)
    assert q_stop[0] < swing().q[-1][0]  # stopped short of the swing's end
    here = wam.Knots(np.array([0.0, 0.01]), np.stack([q_stop, q_stop]), np.zeros((2, 7)), np.zeros((2, 7)))
    assert "E-stop" in c.on_command(command(here, 1.4, 1.3), 1.3)
    c.on_estop(s.EStop(stamp=1.3, engaged=False, source="ops"), 1.3)
    assert c.status(1.3)[0] == s.ArmStatus.SAFE_HOLD
    assert c.on_command(command(here, 1.4, 1.3), 1.3) == ""
    c.setpoint(1.5)
    assert c.status(1.5)[0] == s.ArmStatus.HOLDING


def test_stale_feedback_and_tracking_errors_fault_into_a_safe_hold() -> None:
    c = ready_core(feedback_timeout_s=0.05)
    assert c.on_command(command(swing(), 0.1, 0.0), 0.0) == ""
    c.setpoint(0.03)
    assert c.status(0.03)[0] == s.ArmStatus.HOLDING
    c.setpoint(0.36)  # no feedback since t = 0
    assert c.status(0.36)[0] == s.ArmStatus.FAULT
    _brakes_within_limits(c, 0.36)
    c2 = ready_core()
    c2.on_feedback(Q0 + 0.5, 0.01, 0.01)
    assert c2.status(0.01)[0] == s.ArmStatus.FAULT
    assert "tracking error" in c2.status(0.01)[1]


def test_tracking_is_judged_against_the_reference_when_the_sample_was_taken() -> None:
    """At the swing's top speed (3.9 rad/s) a sample that took 80 ms to arrive (a loaded bus) is 0.3
    rad behind the reference now, but on the reference of its own time: no fault. Judged at arrival
    it would be one."""
    k = swing()
    for sampled, faults in ((True, False), (False, True)):
        c = ready_core()
        assert c.on_command(command(k, 0.1, 0.0), 0.0) == ""
        t_s = 0.1 + 3.9 / 6.82  # the triangle's top speed
        c.setpoint(t_s)
        q, _, _ = k.evaluate(t_s - 0.1)
        now = t_s + 0.08
        c.setpoint(now)
        c.on_feedback(q, now, now, sampled=t_s if sampled else None)
        assert (c.status(now)[0] == s.ArmStatus.FAULT) == faults


def _rest_of(k: wam.Knots, tau: float) -> wam.Knots:
    """``k`` from ``tau`` on, as a trajectory of its own."""
    q, qd, qdd = k.evaluate(tau)
    later = k.t > tau
    return wam.Knots(np.concatenate([[0.0], k.t[later] - tau]), np.vstack([q, k.q[later]]),
                     np.vstack([qd, k.qd[later]]), np.vstack([qdd, k.qdd[later]]))


def test_a_planner_re_planning_faster_than_its_lead_still_moves_the_arm() -> None:
    """The strategizer sends a new plan every 10 ms, each starting 20 ms ahead on the previous one. Each
    replaces the queued plans that start after it, not the one due before it: the arm follows the
    chain from the first plan's start (a command replacing its predecessor before it started left the
    arm holding while the plans moved on, and the next accepted one began 0.16 rad from the arm)."""
    c = ready_core()
    k = swing()
    c.setpoint(0.0)
    t, plan, sent = 0.0, 1, []
    while t < 0.3:
        start = round(t + 0.02, 6)
        replan = k if plan == 1 else _rest_of(k, start - 0.02)
        np.testing.assert_allclose(replan.q[0], c.reference(start)[0], atol=1e-9)
        assert c.on_command(command(replan, start, t, plan_id=plan), t) == ""
        for i in range(5):
            sent.append(c.setpoint(t + 0.002 * (i + 1))[0])
        t, plan = round(t + 0.01, 6), plan + 1
    moved = np.array(sent)[:, 0] - Q0[0]
    assert moved[-1] > 0.05  # the swing ran: 0.3 s into it, base yaw has moved
    np.testing.assert_allclose(sent[-1], k.evaluate(0.3 - 0.02)[0], atol=1e-6)
    assert c.status(0.3)[0] == s.ArmStatus.EXECUTING


def test_a_sample_from_before_a_new_plan_is_judged_on_the_reference_sent_then() -> None:
    """palm_yaw at 20 rad/s; a sample taken 15 ms before a new plan took over arrives after it did. On the
    reference sent at its time it is on track; on the new plan's first point (what the core used to
    evaluate for an earlier time) it would be 0.3 rad off and fault the arm."""
    q0 = Q0.copy()
    q0[6] = -2.9
    k = swing(q0=q0, a=100.0, v=20.0, joint=6)
    c = ArmDriverCore(DriverConfig(feedback_timeout_s=1e9))
    c.on_feedback(q0, 0.0, 0.0)
    assert c.on_command(command(k, 0.1, 0.0), 0.0) == ""
    t_top = 0.1 + 0.2
    for i in range(round(t_top / 0.002) + 1):
        c.setpoint(0.002 * i)
    q, qd, _ = c.reference(t_top)
    b = brake(q, qd, WAM_LIMITS, 1.0)
    assert c.on_command(command(b, t_top, t_top - 0.01, plan_id=2), t_top - 0.01) == ""
    c.setpoint(t_top + 0.002)
    assert c.plan_id == 2
    t_sample = t_top - 0.015
    c.on_feedback(k.evaluate(t_sample - 0.1)[0], t_top + 0.002, t_top + 0.002, sampled=t_sample)
    assert c.status(t_top + 0.002)[0] == s.ArmStatus.EXECUTING
    # A sample that is truly off (the joint stuck where it was 30 ms earlier, judged now: 20 ms more
    # than the default tracking lag allows, 0.4 rad at this speed) still faults.
    c.on_feedback(k.evaluate(t_sample - 0.115)[0], t_top + 0.004, t_top + 0.004, sampled=t_top + 0.002)
    assert "tracking error" in c.status(t_top + 0.004)[1]


@pytest.mark.parametrize("lag_allowed_s", [0.01, 0.1])
def test_an_arm_late_by_its_link_follows_and_a_stuck_one_faults(lag_allowed_s: float) -> None:
    """palm_yaw at 20 rad/s, the plant 60 ms behind its setpoints (a saturated bus): on track for a
    driver allowing 100 ms of lag, a fault for one allowing 10. A joint that then sticks faults
    either way, within the allowed lag and 0.25 rad of swing after it stuck."""
    q0 = Q0.copy()
    q0[6] = -2.9
    k = swing(q0=q0, a=100.0, v=20.0, joint=6)
    c = ArmDriverCore(DriverConfig(feedback_timeout_s=1e9, max_tracking_lag_s=lag_allowed_s))
    c.on_feedback(q0, 0.0, 0.0)
    assert c.on_command(command(k, 0.1, 0.0), 0.0) == ""
    t_stuck = 0.35
    faulted = None
    for i in range(1, 300):
        t = 0.002 * i
        c.setpoint(t)
        q = c.reference(max(min(t, t_stuck) - 0.06, 0.0))[0]  # late by 60 ms, stuck from t_stuck on
        c.on_feedback(q, t, t, sampled=t)
        if "tracking error" in c.status(t)[1]:
            faulted = t
            break
    assert faulted is not None
    if lag_allowed_s < 0.06:
        assert faulted < 0.2  # as soon as the 50 ms the allowance misses are 0.25 rad of swing
    else:
        assert t_stuck < faulted < t_stuck + lag_allowed_s + 0.25 / 20.0 + 0.01


def test_a_trajectory_still_moving_long_after_its_issue_is_stale() -> None:
    c = ArmDriverCore(DriverConfig(max_command_age_s=0.5))
    c.on_feedback(Q0, 0.0, 0.0)
    assert "past its issue" in c.on_command(command(swing(), 0.1, 0.0), 0.0)


class _Plant:
    """A tiny world for the node: the arm plant answering setpoints with feedback at 500 Hz."""

    def __init__(self, h: Harness) -> None:
        self.bus = h.bus("world")
        self.plant = ArmPlant.at_rest(Q0)
        self.clock = h.clock
        self.pub = self.bus.publisher(self.bus_keys().sim_arm_feedback)
        self.bus.subscribe(self.bus_keys().sim_arm_setpoint, self._sp)
        h.scheduler.call_every(0.002, self._tick)

    @staticmethod
    def bus_keys():
        from esther_shared.keys import Keys

        return Keys()

    def _sp(self, m: s.ArmSetpoint, _k: str) -> None:
        self.plant.set_reference(m.stamp, m.q, m.qd, m.qdd)

    def _tick(self) -> None:
        self.plant.advance_to(self.clock.now())
        self.pub.put(s.ArmFeedback(stamp=self.clock.now(), q=tuple(self.plant.q), qd=tuple(self.plant.qd)))


def test_node_executes_refuses_and_publishes_state_at_the_controller_rate() -> None:
    from esther_shared.keys import Keys

    h = Harness(3)
    world = _Plant(h)
    h.add(ArmDriverNode)
    ops = h.bus("ops")
    keys = Keys()
    states: list[s.ArmState] = []
    ops.subscribe(keys.arm_state, lambda m, _k: states.append(m))
    cmd_pub = ops.publisher(keys.arm_command)
    h.run_for(0.1)
    cmd_pub.put(command(swing(), h.now + 0.02, h.now, plan_id=5))
    h.run_for(0.01)
    bad = swing(a=9.0)
    cmd_pub.put(command(bad, h.now + 0.02, h.now, plan_id=6))
    h.run_for(1.3)
    refused = [m for m in states if m.status == s.ArmStatus.REFUSED]
    assert len(refused) == 1 and refused[0].plan_id == 6 and "acceleration" in refused[0].reason
    assert any(m.status == s.ArmStatus.EXECUTING and m.plan_id == 5 for m in states)
    window = [m for m in states if h.now - 1.0 <= m.stamp < h.now]
    assert len(window) == pytest.approx(500, abs=3)
    # The arm went where the trajectory ends.
    np.testing.assert_allclose(world.plant.q, swing().q[-1], atol=2e-3)
    ops.publisher(keys.estop).put(s.EStop(stamp=h.now, engaged=True, source="ops", reason="test"))
    h.run_for(0.05)
    assert states[-1].status == s.ArmStatus.SAFE_HOLD
    h.stop()
