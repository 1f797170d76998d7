"""The strategizer's decisions: when it acts, what it publishes, why it refuses, when it freezes."""

from __future__ import annotations

import math

import numpy as np
import pytest

from esther_shared import schemas as s
from esther_shared import wam
from esther_strategizer.core import StrategizerCore, chair_profile, chair_shortfall, chair_travel_time

I3 = ((1e-4, 0.0, 0.0), (0.0, 1e-4, 0.0), (0.0, 0.0, 1e-4))
Z3 = ((0.0, 0.0, 0.0), (0.0, 1e-4, 0.0), (0.0, 0.0, 1e-4))


def core(mode: s.RobotMode = s.RobotMode.AUTONOMOUS, chair_y: float = 0.0) -> StrategizerCore:
    c = StrategizerCore()
    c.on_mode(s.ModeState(stamp=0.0, mode=mode, source="test"), 0.0)
    c.on_base_state(s.BaseState(stamp=0.0, x=0.0, y=chair_y, yaw=math.pi / 2, v=0.0, omega=0.0, pose_covariance=I3,
                                mode=mode))
    c.on_arm_state(s.ArmState(stamp=0.0, q=tuple(c.ready_q), qd=(0.0,) * 7, status=s.ArmStatus.HOLDING, plan_id=0))
    return c


def pred(now: float, *, y: float = -1.1, z: float = 1.35, t_cross: float = 2.0, confident: bool = True,
         flight: int = 1) -> s.BallPrediction:
    return s.BallPrediction(stamp=now, flight_id=flight, plane_x=0.0, crosses=True, t_cross=t_cross, t_cross_std=0.01,
                            point=(0.0, y, z), covariance=Z3, velocity=(-7.0, 0.1, -1.0), bounces_before=1,
                            confident=confident)


def test_acts_only_in_autonomous_mode_on_fresh_confident_predictions() -> None:
    idle = core(s.RobotMode.MANUAL)
    assert idle.on_prediction(pred(1.0), 1.0).command is None
    c = core()
    # neither confident nor certain enough for the swing (see the plannable test below)
    assert c.on_prediction(pred(1.0, confident=False).model_copy(update={"t_cross_std": 0.5}), 1.0).command is None
    stale = c.on_prediction(pred(0.5), 1.0)
    assert stale.command is None and any("stale" in m for m, _ in stale.events)
    out = c.on_prediction(pred(1.0), 1.0)
    assert out.command is not None and out.plan is not None and out.goal is not None
    assert out.plan.status == s.PlanStatus.PLANNED and out.plan.racket_speed >= 10.0
    # The trajectory it sends keeps every limit and meets the ball at the planned point and time.
    k = wam.Knots(np.array([p.t for p in out.command.points]), np.array([p.q for p in out.command.points]),
                  np.array([p.qd for p in out.command.points]), np.array([p.qdd for p in out.command.points]))
    assert wam.check_knots(k) == ""
    q, _, _ = k.evaluate(out.plan.t_contact - out.command.start)
    chair = (out.goal.x, out.goal.y, out.goal.yaw)
    np.testing.assert_allclose(wam.racket_face(q, chair).centre, out.plan.contact_point, atol=1e-4)
    assert out.plan.t_trigger == out.plan.t_contact - 0.5718475073313782
    assert any(m == "stroke planned" and f["why"] == "first plan" for m, f in out.events)


def test_replans_only_when_the_prediction_moves_and_freezes_before_the_trigger() -> None:
    c = core()
    first = c.on_prediction(pred(1.0), 1.0)
    assert c.on_prediction(pred(1.01, y=-1.1005), 1.01).command is None  # 0.5 mm: not worth a replan
    moved = c.on_prediction(pred(1.02, y=-1.13), 1.02)
    assert moved.command is not None and moved.plan.plan_id == first.plan.plan_id + 1
    assert "moved 3.0 cm" in moved.plan.reason
    assert moved.command.start == 1.02 + c.cfg.command_lead_s
    t_trig = moved.plan.t_trigger
    frozen = c.tick(t_trig - c.cfg.replan_cutoff_s - c.cfg.command_lead_s + 1e-6)
    assert frozen.plan is not None and frozen.plan.status == s.PlanStatus.FROZEN
    assert c.on_prediction(pred(t_trig - 0.01, y=-1.2), t_trig - 0.01).command is None
    trig = c.tick(t_trig + 1e-6)
    assert trig.plan is not None and trig.plan.status == s.PlanStatus.TRIGGERED


def test_refusals_carry_their_reason() -> None:
    c = core()
    low = c.on_prediction(pred(1.0, z=0.7), 1.0)
    assert low.plan.status == s.PlanStatus.REFUSED and "below the minimum" in low.plan.reason
    assert low.command is None
    far = core(chair_y=3.0).on_prediction(pred(1.0, y=-1.1, t_cross=2.0), 1.0)
    assert far.plan.status == s.PlanStatus.REFUSED and "chair needs" in far.plan.reason
    assert far.goal is not None  # it still drives toward the ball: later predictions may make it


def test_moves_early_toward_the_balls_lateral_position() -> None:
    c = core()
    ball = s.BallState(stamp=0.2, flight_id=4, position=(7.5, -0.8, 1.4), velocity=(-5.0, -0.4, 3.0), lift=(0, 0, 0),
                       position_covariance=I3, velocity_covariance=I3, bounced=False, detections=2)
    out = c.on_ball_state(ball, 0.2)
    assert out.goal is not None and out.goal.flight_id == 4
    # The chair goes where the racket's nominal contact meets the ball's lateral position carried to
    # the plane: 7.5 m at 5 m/s along x, 0.4 m/s along y -> 0.6 m further right.
    assert out.goal.y == pytest.approx(-0.8 - 0.6 - c.nominal_offset[1])
    assert any("early move" in m for m, _ in out.events)
    assert c.on_ball_state(ball.model_copy(update={"stamp": 0.21}), 0.21).goal is None  # unchanged


def test_the_early_move_ignores_returns_and_vague_first_states() -> None:
    c = core()
    ret = s.BallState(stamp=0.2, flight_id=5, position=(2.0, -1.0, 1.4), velocity=(12.0, 0.5, 3.0), lift=(0, 0, 0),
                      position_covariance=I3, velocity_covariance=I3, bounced=False, detections=20)
    assert c.on_ball_state(ret, 0.2).goal is None  # the robot's own return, flying away
    vague = s.BallState(stamp=0.3, flight_id=6, position=(7.5, -0.8, 1.4), velocity=(-5.0, -0.4, 3.0),
                        lift=(0, 0, 0), position_covariance=I3,
                        velocity_covariance=((1.0, 0, 0), (0, 1.0, 0), (0, 0, 1.0)), bounced=False, detections=4)
    assert c.on_ball_state(vague, 0.3).goal is None  # 1 m/s lateral over 1.5 s: not worth a move yet


def test_arm_refusal_drops_the_plan_and_leaving_autonomous_brakes() -> None:
    c = core()
    out = c.on_prediction(pred(1.0), 1.0)
    pid = out.plan.plan_id
    c.on_arm_state(s.ArmState(stamp=1.03, q=tuple(c.ready_q), qd=(0.0,) * 7, status=s.ArmStatus.REFUSED,
                              plan_id=pid, reason="x"))
    assert c.active is None
    c.on_prediction(pred(1.1), 1.1)
    stop = c.on_mode(s.ModeState(stamp=1.2, mode=s.RobotMode.MANUAL, source="rc"), 1.2)
    assert stop.command is not None and c.active is None
    assert not np.any(stop.command.points[-1].qd)


def test_a_lost_refusal_still_drops_the_plan() -> None:
    """Issue 10's soak: the driver's one REFUSED state lost (latest-only, in a burst after a stall), the
    arm holding its last plan at the ready pose. The plan it never ran must not stay ours: planned from
    that stroke's follow-through, every later ball was refused ("joint 1 needs 1400 ms to reach its
    swing start") for 13 minutes."""
    c = core()
    out = c.on_prediction(pred(1.0), 1.0)
    assert out.command is not None and out.plan is not None and c.active is not None
    pid, start = out.plan.plan_id, out.command.start
    held = s.ArmState(stamp=start + 0.05, q=tuple(c.ready_q), qd=(0.0,) * 7, status=s.ArmStatus.HOLDING,
                      plan_id=pid - 1)
    assert not c.on_arm_state(held).events  # on its way (the bus, the driver's tick): still ours
    assert c.active is not None and c.active.plan_id == pid
    dropped = c.on_arm_state(held.model_copy(update={"stamp": start + 0.15}))
    assert c.active is None
    assert any(m == "arm dropped our trajectory" and "not taken" in f["reason"] and f["plan_id"] == pid
               for m, f in dropped.events)
    # The next ball is planned from where the arm is, and sent.
    c.tick(3.0)
    again = c.on_prediction(pred(3.0, t_cross=4.0, flight=2), 3.0)
    assert again.command is not None and again.plan is not None and again.plan.status == s.PlanStatus.PLANNED
    # A plan the arm took stays ours while it runs and after (the arm's state names it).
    c.on_arm_state(held.model_copy(update={"stamp": again.command.start + 0.01, "plan_id": again.plan.plan_id,
                                           "status": s.ArmStatus.EXECUTING}))
    c.on_arm_state(held.model_copy(update={"stamp": again.command.start + 2.0, "plan_id": again.plan.plan_id}))
    assert c.active is not None and c.active.plan_id == again.plan.plan_id


def test_returns_to_the_ready_pose_after_the_swing() -> None:
    c = core()
    q_away = c.ready_q + 0.3
    c.on_arm_state(s.ArmState(stamp=0.0, q=tuple(q_away), qd=(0.0,) * 7, status=s.ArmStatus.HOLDING, plan_id=0))
    out = c.tick(0.5)
    assert out.command is not None
    np.testing.assert_allclose(out.command.points[-1].q, c.ready_q, atol=1e-9)
    assert c.tick(0.6).command is None  # not re-sent while it is on its way


def test_chair_travel_time() -> None:
    # 0.71 m from rest to rest at 1.42 / 1.60 m/s^2 (the paper's "0.71 m" is from a standing start, 1 s).
    assert chair_travel_time(0.71, 1.42, 1.60, 2.0) < 1.5
    assert chair_travel_time(4.0, 1.42, 1.60, 2.0) > 4.0 / 2.0
    # Already moving toward the goal at 1 m/s with 0.5 m to go: 0.8 s, not the 1.15 s from rest.
    assert chair_travel_time(0.5, 1.42, 1.60, 2.0, 1.0) < 0.85 < chair_travel_time(0.5, 1.42, 1.60, 2.0)
    # Moving away, or too fast to stop: longer than from rest.
    assert chair_travel_time(0.5, 1.42, 1.60, 2.0, -1.0) > chair_travel_time(0.5, 1.42, 1.60, 2.0)
    assert chair_travel_time(0.2, 1.42, 1.60, 2.0, 2.0) > 2.0 / 1.60


@pytest.mark.parametrize(("d", "v0"), [(0.71, 0.0), (4.0, 0.0), (0.5, 1.0), (0.5, -1.0), (0.2, 2.0), (-0.8, 0.6),
                                       (0.0, 0.0)])
def test_the_chair_profile_is_the_travel_time_s_move(d: float, v0: float) -> None:
    """The spans of the move (whose durations are the travel time, checked with figures above)
    start at the chair's speed, keep its limits, join without jumps and end at rest on the goal; the
    shortfall falls to zero there."""
    a, b, vmax = 1.42, 1.60, 2.0
    spans = chair_profile(d, a, b, vmax, v0)
    assert sum(t for t, *_ in spans) == pytest.approx(chair_travel_time(d, a, b, vmax, v0), abs=1e-9)
    x, u = 0.0, v0
    for t, x0, u0, acc in spans:
        assert (x0, u0) == pytest.approx((x, u), abs=1e-9) and abs(acc) in (0.0, a, b) and t > 0.0
        assert abs(u0 + acc * t) <= vmax + 1e-9 or abs(u0) > vmax
        x, u = x0 + u0 * t + 0.5 * acc * t * t, u0 + acc * t
    assert (x, u) == pytest.approx((d, 0.0), abs=1e-9)
    need = chair_travel_time(d, a, b, vmax, v0)
    assert chair_shortfall(d, a, b, vmax, v0, after_s=need) == pytest.approx(0.0, abs=1e-9)
    assert chair_shortfall(d, a, b, vmax, v0, after_s=need + 1.0) == pytest.approx(0.0, abs=1e-9)
    assert chair_shortfall(d, a, b, vmax, v0, after_s=-1.0) == pytest.approx(abs(d), abs=1e-9)
    if abs(d) > 0.1 and v0 >= 0.0:  # the last 0.1 s of its stop: 0.5 * 1.6 * 0.1^2 = 8 mm short
        assert chair_shortfall(d, a, b, vmax, v0, after_s=need - 0.1) == pytest.approx(0.008, abs=1e-9)


def test_a_chair_braking_onto_its_goal_as_the_ball_arrives_is_planned_for() -> None:
    """A stroke is planned when the chair will be within chair_tolerance_m of its goal at contact
    (less the margin), still braking; farther than that it is refused."""
    y_ball = -1.1 + 0.7
    first = core().on_prediction(pred(0.0, y=y_ball, t_cross=5.0), 0.0)
    assert first.goal is not None
    c = core()
    need = chair_travel_time(first.goal.y, c.cfg.chair_accel_mps2, c.cfg.chair_decel_mps2, c.cfg.chair_speed_mps)
    assert need > 0.9
    # late by 0.15 s: 0.5 * 1.6 * 0.15^2 = 18 mm short; by 0.3 s: 72 mm
    for late_s, planned in ((0.15, True), (0.30, False)):
        c = core()
        out = c.on_prediction(pred(0.0, y=y_ball, t_cross=need + c.cfg.chair_margin_s - late_s), 0.0)
        assert out.plan is not None and out.goal is not None
        assert (out.plan.status == s.PlanStatus.PLANNED) is planned, out.plan.reason
        if not planned:
            assert "chair needs" in out.plan.reason


def test_an_unchanged_goal_is_resent_so_it_never_goes_stale() -> None:
    """The base driver stops on a goal older than 300 ms: the strategizer keeps its goal fresh until
    goal_hold_s after the goal's arrival time, then lets it lapse."""
    c = core()
    ball = s.BallState(stamp=0.2, flight_id=4, position=(7.5, -0.8, 1.4), velocity=(-5.0, -0.4, 3.0), lift=(0, 0, 0),
                       position_covariance=I3, velocity_covariance=I3, bounced=False, detections=2)
    first = c.on_ball_state(ball, 0.2).goal
    assert first is not None
    sent = []
    t = 0.2
    while t < first.arrive_by + 2.0:
        t = round(t + 0.01, 6)
        g = c.tick(t).goal
        if g is not None:
            sent.append(g)
    stamps = [g.stamp for g in sent]
    assert all((g.x, g.y, g.arrive_by) == (first.x, first.y, first.arrive_by) for g in sent)
    gaps = np.diff([first.stamp, *stamps])
    assert max(gaps) <= c.cfg.goal_refresh_s + 0.011  # never stale at the base driver's 300 ms
    assert stamps[-1] <= first.arrive_by + c.cfg.goal_hold_s + 1e-9  # then it lapses: the chair stops


def test_plans_on_predictions_certain_enough_for_the_swing_before_they_are_confident() -> None:
    """The swing starts ~0.6 s before contact, often before the bounce: a prediction within
    plan_max_point_std_m / plan_max_time_std_s is planned on, a vaguer one is not."""
    c = core()
    good = pred(0.0, t_cross=2.0, confident=False).model_copy(
        update={"covariance": ((0.0, 0.0, 0.0), (0.0, 0.1**2, 0.0), (0.0, 0.0, 0.1**2)), "t_cross_std": 0.03})
    vague_t = good.model_copy(update={"t_cross_std": 0.4})
    vague_p = good.model_copy(update={"covariance": ((0.0, 0.0, 0.0), (0.0, 0.8**2, 0.0), (0.0, 0.0, 0.1**2))})
    assert c.plannable(good) and not c.plannable(vague_t) and not c.plannable(vague_p)
    assert c.on_prediction(vague_t, 0.0).plan is None
    out = c.on_prediction(good, 0.0)
    assert out.plan is not None and out.plan.status == s.PlanStatus.PLANNED


def test_in_the_swing_only_shoulder_pitch_is_retargeted_to_the_newly_known_height() -> None:
    """After the trigger the bounce reveals the height: the shoulder meets it, nothing else moves."""
    from esther_strategizer.stroke import SHOULDER_PITCH

    c = core()
    first = c.on_prediction(pred(1.0), 1.0)
    assert first.plan is not None
    t_trig, t_c = first.plan.t_trigger, first.plan.t_contact
    c.tick(t_trig - c.cfg.replan_cutoff_s - c.cfg.command_lead_s + 1e-6)
    assert c.tick(t_trig + 1e-6).plan.status == s.PlanStatus.TRIGGERED
    old = c.active
    assert old is not None and old.contact is not None
    old_knots, old_start, old_q2 = old.knots, old.start, float(old.contact.q_contact[SHOULDER_PITCH])
    now = t_trig + 0.2  # after the bounce; the chair has arrived where the plan put it
    cx, cy, cyaw = old.contact.chair
    c.on_base_state(s.BaseState(stamp=now, x=cx, y=cy, yaw=cyaw, v=0.0, omega=0.0, pose_covariance=I3,
                                mode=s.RobotMode.AUTONOMOUS))
    vague = pred(now, z=1.25, t_cross=2.0).model_copy(
        update={"covariance": ((0.0, 0.0, 0.0), (0.0, 0.01, 0.0), (0.0, 0.0, 0.1**2))})
    assert c.on_prediction(vague, now).command is None  # 10 cm sigma: not chased
    out = c.on_prediction(pred(now, z=1.25, t_cross=1.97), now)  # lower, and 30 ms early
    assert out.command is not None and out.plan is not None
    assert out.plan.status == s.PlanStatus.TRIGGERED and "swing corrected" in out.plan.reason
    k = wam.Knots(np.array([p.t for p in out.command.points]), np.array([p.q for p in out.command.points]),
                  np.array([p.qd for p in out.command.points]), np.array([p.qdd for p in out.command.points]))
    assert wam.check_knots(k) == ""
    start = out.command.start
    q_new, qd_new, _ = k.evaluate(t_c - start)
    _, qd_old, _ = old_knots.evaluate(t_c - old_start)
    # the racket meets the lower ball: shoulder pitch lower at contact (q larger), same speed
    assert q_new[SHOULDER_PITCH] > old_q2 + 0.03
    assert qd_new[SHOULDER_PITCH] == pytest.approx(qd_old[SHOULDER_PITCH], abs=1e-6)
    others = [j for j in range(7) if j != SHOULDER_PITCH]
    for t in np.linspace(start, t_c + 0.2, 30):
        a, b = k.evaluate(t - start)[0], old_knots.evaluate(t - old_start)[0]
        assert np.allclose(a[others], b[others], atol=1e-9)
    # it starts where the running trajectory is at its start (the driver's continuity check)
    assert np.allclose(k.q[0], old_knots.evaluate(start - old_start)[0], atol=1e-9)
    # the racket's centre now passes through the predicted ball (at their meeting, not at t_c)
    world = wam.chair_pose(c.base.x, c.base.y, c.base.yaw) @ wam.MOUNT
    P, V = np.array([0.0, -1.1, 1.25]), np.array([-7.0, 0.1, -1.0])

    def miss(kn: wam.Knots, t0: float, t: float) -> tuple[float, float]:
        """(distance of the ball from the face plane, its offset across the face), m."""
        f = wam.face_from_tool(wam.frames(kn.evaluate(t - t0)[0])[-1]).transformed(world)
        d = P + V * (t - 1.97) + 0.5 * np.array([0.0, 0.0, -9.81]) * (t - 1.97) ** 2 - f.centre
        return float(d @ f.normal), float(d @ f.width_axis)

    ts = np.linspace(t_c - 0.06, t_c + 0.02, 1601)
    for kn, t0, most in ((k, start, 0.01), (old_knots, old_start, None)):
        t_meet = min(ts, key=lambda t: abs(miss(kn, t0, t)[0]))
        across = abs(miss(kn, t0, t_meet)[1])
        if most is not None:  # corrected: the ball meets the face on its centre line
            assert t_meet < t_c - 0.01 and across < most
        else:  # uncorrected: a ball early by 30 ms would have met the racket's edge
            assert across > 0.05


def test_a_low_prediction_within_its_uncertainty_is_planned_at_the_minimum_height() -> None:
    """Before the bounce the height is uncertain by 10-15 cm: a ball predicted a little below the
    minimum gets the chair and arm ready at the minimum; a certain one is refused."""
    from esther_shared.robot import MIN_CONTACT_HEIGHT_M

    vague = pred(1.0, z=MIN_CONTACT_HEIGHT_M - 0.05, confident=False).model_copy(
        update={"covariance": ((0.0, 0.0, 0.0), (0.0, 0.01, 0.0), (0.0, 0.0, 0.1**2)), "t_cross_std": 0.05})
    out = core().on_prediction(vague, 1.0)
    assert out.plan is not None and out.plan.status == s.PlanStatus.PLANNED
    assert out.plan.contact_point[2] == pytest.approx(MIN_CONTACT_HEIGHT_M)
    sure = pred(1.0, z=MIN_CONTACT_HEIGHT_M - 0.05)
    refused = core().on_prediction(sure, 1.0)
    assert refused.plan is not None and refused.plan.status == s.PlanStatus.REFUSED
    assert "below the minimum" in refused.plan.reason
