"""The FEG stroke: limits, shape, reach refusals, and timing/accuracy in the arm plant (hypothesis)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import HealthCheck, assume, example, given, settings
from hypothesis import strategies as st

from esther_shared import wam
from esther_shared.robot import MIN_CONTACT_HEIGHT_M, WAM_LIMITS
from esther_sim.arm import ArmPlant
from esther_strategizer.core import StrategizerCore
from esther_strategizer.intercept import InterceptConfig, plan_contact
from esther_strategizer.stroke import (
    BASE_YAW,
    ELBOW,
    SHOULDER_PITCH,
    StrokeShape,
    brake_knots,
    joint_velocity_at_contact,
    lead_time,
    move_knots,
    stroke_knots,
)

Q_MIN, Q_MAX, V_MAX, A_MAX = WAM_LIMITS.arrays()
CORE = StrategizerCore()
IC = CORE.cfg.intercept

heights = st.floats(1.0, 1.7)  # the court-8m range, and more
ball_v = st.tuples(st.floats(-12.0, -4.0), st.floats(-1.0, 1.0), st.floats(-4.0, 2.0))
aims = st.tuples(st.floats(14.0, 23.0), st.floats(-4.0, 4.0))
arm_q = st.tuples(*(st.floats(lo + 0.05, hi - 0.05) for lo, hi in zip(Q_MIN, Q_MAX, strict=True)))
arm_v = st.tuples(*(st.floats(-0.5 * v, 0.5 * v) for v in V_MAX))


def dense_violation(k: wam.Knots, dt: float = 5e-4) -> str:
    """Limits checked by sampling (independent of wam.check_knots' segment arithmetic)."""
    ts = np.arange(0.0, k.duration, dt)
    i = np.searchsorted(k.t, ts, side="right") - 1
    tau = (ts - k.t[i])[:, None]
    q = k.q[i] + k.qd[i] * tau + 0.5 * k.qdd[i] * tau * tau
    qd = k.qd[i] + k.qdd[i] * tau
    if np.any(q < Q_MIN - 1e-6) or np.any(q > Q_MAX + 1e-6):
        return "position"
    if np.any(np.abs(qd) > V_MAX + 1e-6):
        return "velocity"
    if np.any(np.abs(np.diff(qd, axis=0)) > A_MAX * dt + 1e-6):
        return "acceleration"
    return ""


def stoppable(q0: tuple[float, ...], v0: tuple[float, ...], fraction: float) -> bool:
    """The arm can stop inside its range at ``fraction`` of its deceleration limits (as every state
    a replan starts from can: before the trigger the arm only moves at the preparation limits)."""
    q, v = np.array(q0), np.array(v0)
    stop = q + v * np.abs(v) / (2.0 * fraction * A_MAX)
    return bool(np.all(stop >= Q_MIN) and np.all(stop <= Q_MAX))


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow, HealthCheck.filter_too_much])
@given(z=heights, y=st.floats(-3.0, 3.0), v=ball_v, aim=aims, q0=arm_q, v0=arm_v, lead=st.floats(2.5, 4.0))
@example(z=1.0, y=0.0, v=(-4.0, 0.0, 0.0), aim=(14.0, 0.0), q0=(0.0,) * 7,  # an arm all but at rest:
         v0=(8.1e-09, 0.0, 0.0, 8.1e-09, 0.0, 0.0, 0.0), lead=3.0)  # its brake was discontinuous
def test_every_generated_trajectory_stays_inside_every_joint_limit(*, z, y, v, aim, q0, v0, lead) -> None:
    assume(stoppable(q0, v0, IC.shape.prep_accel_fraction))
    ic = InterceptConfig(aim_point=(aim[0], aim[1], 0.0), shape=IC.shape)
    c = plan_contact(np.array([0.0, y, z]), np.array(v), lead, 0.0, ic)
    if not c.ok:  # a steep ball can drop below the floor between the plane and the contact
        assert "height" in c.reason
        return
    k, _, _, why = stroke_knots(np.array(q0), np.array(v0), 0.0, c.q_contact, c.t_contact, shape=ic.shape)
    if why:  # the arm cannot get to the swing's start in time: refused, not squeezed
        assert "needs" in why
        return
    assert wam.check_knots(k) == ""
    assert dense_violation(k) == ""
    assert not k.qd[-1].any()
    for other in (move_knots(np.array(q0), np.array(v0), CORE.ready_q, ic.shape),
                  brake_knots(np.array(q0), np.array(v0))):
        assert wam.check_knots(other) == ""
        assert dense_violation(other) == ""


def test_the_feg_is_fully_extended_with_every_swinging_joint_at_top_speed_at_contact() -> None:
    c = plan_contact(np.array([0.0, -1.14, 1.36]), np.array([-7.0, 0.0, -1.0]), 2.0, 0.0, IC)
    k, q_start, q_end, why = stroke_knots(CORE.ready_q, np.zeros(7), 0.0, c.q_contact, c.t_contact, shape=IC.shape)
    assert why == ""
    q, qd, _ = k.evaluate(c.t_contact)
    np.testing.assert_allclose(q, c.q_contact, atol=1e-9)
    assert q[ELBOW] == pytest.approx(0.0, abs=1e-9) and q[5] == 0.0  # elbow and wrist pitch straight
    assert qd[BASE_YAW] == pytest.approx(3.9)  # its velocity limit
    assert qd[ELBOW] == pytest.approx(-math.sqrt(2 * 21.5 * 0.9))  # 6.22 rad/s, the original's peak
    assert qd[SHOULDER_PITCH] == pytest.approx(-2.0)  # upward, at its cruise speed
    # Peaks: nowhere in the swing is a swinging joint faster than at contact.
    for j in (BASE_YAW, ELBOW, SHOULDER_PITCH):
        assert np.max(np.abs(k.qd[:, j])) <= abs(qd[j]) + 1e-9
    # REFERENCE.md: base yaw -1.115 -> +1.115 about contact, elbow +0.9 -> -0.9, 0.572 s to contact.
    assert q_end[BASE_YAW] - q_start[BASE_YAW] == pytest.approx(2 * 1.115, abs=2e-3)
    assert (q_start[ELBOW], q_end[ELBOW]) == (pytest.approx(0.9), pytest.approx(-0.9))
    assert lead_time(IC.shape) == pytest.approx(0.572, abs=1e-3)
    # The elbow's swing adds to the base yaw's at the racket: the reason for shoulder yaw -pi/2.
    J = wam.jacobian(c.q_contact)[:3]
    vb, ve = J[:, BASE_YAW] * qd[BASE_YAW], J[:, ELBOW] * qd[ELBOW]
    assert vb @ ve / (np.linalg.norm(vb) * np.linalg.norm(ve)) > 0.95
    speed = np.linalg.norm(wam.racket_velocity(c.q_contact, joint_velocity_at_contact(IC.shape)))
    assert speed >= 10.0


def test_contact_heights_outside_the_stroke_are_refused_with_the_reason() -> None:
    v = np.array([-7.0, 0.0, -1.0])
    low = plan_contact(np.array([0.0, -1.1, MIN_CONTACT_HEIGHT_M - 0.05]), v, 2.0, 0.0, IC)
    assert not low.ok and "below the minimum" in low.reason
    high = plan_contact(np.array([0.0, -1.1, 1.95]), v, 2.0, 0.0, IC)
    assert not high.ok and "above the stroke's reach" in high.reason
    shape = StrokeShape(shoulder_pitch_speed_rps=3.0, shoulder_cruise_s=0.2)  # the shoulder's range runs out (1.14 m)
    low_reach = plan_contact(np.array([0.0, -1.1, 0.9]), v, 2.0, 0.0, InterceptConfig(shape=shape))
    assert not low_reach.ok and "below the stroke's reach" in low_reach.reason


@settings(max_examples=12, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(z=heights, y=st.floats(-2.0, 2.0), v=ball_v, aim=aims)
def test_the_racket_reaches_the_contact_point_on_time_in_the_arm_plant(z, y, v, aim) -> None:
    ic = InterceptConfig(aim_point=(aim[0], aim[1], 0.0), shape=IC.shape)
    c = plan_contact(np.array([0.0, y, z]), np.array(v), 2.0, 0.0, ic)
    assume(c.ok)
    k, _, _, why = stroke_knots(CORE.ready_q, np.zeros(7), 0.0, c.q_contact, c.t_contact, shape=ic.shape)
    assert why == ""
    # Start the plant at rest where the arm holds before its swing (the preparation is over by then).
    t = c.t_contact - lead_time(ic.shape) - 0.1
    q_hold, qd_hold, _ = k.evaluate(t)
    assert not qd_hold.any()
    plant = ArmPlant.at_rest(q_hold, t=t)
    best = (math.inf, 0.0)
    period = 1.0 / 500.0  # the driver streams setpoints at 500 Hz
    while t < c.t_contact + 0.05:
        plant.set_reference(t, *k.evaluate(t))
        near = abs(t - c.t_contact) < 0.03
        n = 8 if near else 2
        for _ in range(n):
            plant.step(period / n)
            if near:
                d = float(np.linalg.norm(plant.racket_face(c.chair).centre - c.point))
                best = min(best, (d, plant.t))
        t += period
    dist, t_at = best
    assert dist <= 0.01
    assert abs(t_at - c.t_contact) <= 0.005


@pytest.mark.parametrize("t0", [0.0, 1.8e9])
def test_a_corrected_swing_ends_at_rest_on_the_court_clock(t0: float) -> None:
    """Court time is seconds since 1970 (1.8e9, resolved to 2.4e-7 s): knots assembled at that
    magnitude ended corrected swings at ~2e-6 rad/s, which the arm driver refuses ("does not end at
    rest"); the harness's clock starts at 0 and never saw it."""
    import random

    from esther_strategizer.stroke import retarget_joint

    rng = random.Random(1)
    done = 0
    for _ in range(60):
        start = t0 + rng.uniform(0.0, 100.0)
        c = plan_contact(np.array([0.0, rng.uniform(-0.3, 0.3), rng.uniform(1.2, 1.5)]), np.array([-8.0, 0.0, -1.0]),
                         start + 1.5, 0.0, IC)
        k, _, _, why = stroke_knots(np.array(CORE.ready_q), np.zeros(7), start, c.q_contact, c.t_contact,
                                    shape=IC.shape)
        assert c.ok and not why
        t = start + rng.uniform(0.3, c.t_contact - start - 0.05)
        new = retarget_joint(k, start, t, SHOULDER_PITCH, q_c=c.q_contact[SHOULDER_PITCH] + rng.uniform(-0.05, 0.05),
                             t_c=c.t_contact, shape=IC.shape)
        if new is None:
            continue
        done += 1
        assert not new.qd[-1].any() and wam.check_knots(new) == ""
    assert done >= 30


def test_a_preparation_too_slow_at_its_fractions_runs_at_the_limits_rather_than_lose_the_ball() -> None:
    """Base yaw (the slowest joint) far from its swing start, with time for the move at the driver's
    limits but not at the preparation fractions: the stroke goes at the limits, inside them; with
    less time than even that, it is refused with the reason."""
    from esther_strategizer.stroke import swings, time_optimal

    c = plan_contact(np.array([0.0, -1.14, 1.36]), np.array([-7.0, 0.0, -1.0]), 2.0, 0.0, IC)
    q0 = CORE.ready_q.copy()
    q0[BASE_YAW] -= 0.8
    target = swings(c.q_contact, IC.shape)[BASE_YAW].q_start
    shape = IC.shape

    def t_prep(f_v: float, f_a: float) -> float:
        return sum(d for d, _ in time_optimal(q0[BASE_YAW], 0.0, target, f_v * V_MAX[0], f_a * A_MAX[0]))

    gentle = t_prep(shape.prep_speed_fraction, shape.prep_accel_fraction)
    urgent = t_prep(shape.prep_urgent_fraction, shape.prep_urgent_fraction)
    assert urgent < gentle - 0.02
    lead = lead_time(shape)
    t_now = c.t_contact - lead - 0.5 * (gentle + urgent)
    k, _, _, why = stroke_knots(q0, np.zeros(7), t_now, c.q_contact, c.t_contact, shape=shape)
    assert why == ""
    assert wam.check_knots(k) == "" and dense_violation(k) == ""
    np.testing.assert_allclose(k.evaluate(c.t_contact - t_now)[0], c.q_contact, atol=1e-9)
    assert np.max(np.abs(k.qd[:, BASE_YAW])) > shape.prep_speed_fraction * V_MAX[0] or \
        np.max(np.abs(k.qdd[:, BASE_YAW])) > shape.prep_accel_fraction * A_MAX[0] + 1e-9
    _, _, _, why = stroke_knots(q0, np.zeros(7), c.t_contact - lead - 0.9 * urgent, c.q_contact, c.t_contact,
                                shape=shape)
    assert "joint 1 needs" in why
