"""The planner: time to reach straight goals vs the bang-bang minimum; limits under moving goals."""

from __future__ import annotations

import math

import pytest
from bd_limits import violations
from hypothesis import given, settings
from hypothesis import strategies as st

from esther_base_driver.planner import Goal, Limits, Planner, bang_bang_time, limit_wheels, ramp, wrap
from esther_shared.robot import CHAIR

LIM = Limits(CHAIR.accel_mps2, CHAIR.decel_mps2, CHAIR.v_max_mps, CHAIR.omega_max_rps, CHAIR.track_m,
             CHAIR.wheel_radius_m)
DT = 0.01


def simulate(goal: Goal, t_max: float = 10.0, start: tuple[float, float, float] = (0.0, 0.0, 0.0)
             ) -> tuple[float | None, list[tuple[float, float]], tuple[float, float, float]]:
    """Perfect tracking: the chair does what the planner commands. Returns (settle time, wheels, pose)."""
    p = Planner(LIM)
    x, y, th = start
    arrive = None
    wheels = []
    for k in range(int(t_max / DT)):
        wl, wr = p.step((x, y, th), goal, DT)
        wheels.append((wl, wr))
        v, w = (wl + wr) / 2, (wr - wl) / LIM.track_m
        x, y, th = x + v * math.cos(th) * DT, y + v * math.sin(th) * DT, th + w * DT
        ok = math.hypot(goal.x - x, goal.y - y) < 0.02 and abs(wrap(goal.yaw - th)) < 0.03 and abs(v) < 0.05
        if ok and arrive is None:
            arrive = (k + 1) * DT
        elif not ok:
            arrive = None
    return arrive, wheels, (x, y, th)


def test_bang_bang_time_formula() -> None:
    # triangle: 1 m at 1.42 / 1.60: peak sqrt(2*1*a*b/(a+b)) = 1.2267 m/s
    assert bang_bang_time(1.0, 1.42, 1.60, 5.0) == pytest.approx(1.2267 / 1.42 + 1.2267 / 1.60, rel=1e-3)
    # trapezoid: cap at 1 m/s over 10 m
    assert bang_bang_time(10.0, 1.0, 1.0, 1.0) == pytest.approx(11.0)


@pytest.mark.parametrize("d", [0.5, 1.0, 2.0, -1.0])
def test_straight_goals_within_ten_percent_of_bang_bang(d: float) -> None:
    t, wheels, _ = simulate(Goal(d, 0.0, 0.0))
    t_min = bang_bang_time(d, LIM.accel_mps2, LIM.decel_mps2, LIM.speed_mps)
    assert t is not None
    assert t <= 1.1 * t_min
    assert not violations(wheels, LIM, DT)


def test_lateral_goal_turns_drives_and_aligns() -> None:
    t, wheels, (x, y, _) = simulate(Goal(0.0, 1.0, math.pi / 2))
    assert math.hypot(x, y - 1.0) < 0.02
    assert t is not None and t < 7.0  # two quarter turns (~1.4 s each) and a 1 m drive
    assert not violations(wheels, LIM, DT)


def test_no_goal_brakes_at_the_deceleration_limit() -> None:
    p = Planner(LIM)
    p.reset((2.0, 2.0))
    out = [p.step((0.0, 0.0, 0.0), None, DT) for _ in range(200)]
    assert out[-1] == (0.0, 0.0)
    assert not violations(out, LIM, DT, start=(2.0, 2.0))
    assert out[0][0] == pytest.approx(2.0 - LIM.decel_mps2 * DT)


def test_ramp_crossing_zero() -> None:
    assert ramp(0.01, -1.0, 0.1, 0.05) == pytest.approx(-0.1 * (1 - 0.01 / 0.05))
    assert ramp(1.0, -1.0, 0.1, 0.05) == pytest.approx(0.95)


def test_limiter_scales_both_wheels_alike() -> None:
    wl, wr = limit_wheels((0.0, 0.0), (2.0, 1.0), LIM, DT)
    assert wl == pytest.approx(LIM.accel_mps2 * DT) and wr == pytest.approx(wl / 2)


def test_travel_limit_stops_short() -> None:
    p = Planner(LIM)
    x = 0.0
    for _ in range(600):
        wl, wr = p.step((x, 0.0, 0.0), Goal(2.0, 0.0, 0.0), DT, travel_limit_m=max(0.0, 1.0 - x))
        x += (wl + wr) / 2 * DT
    assert x == pytest.approx(1.0, abs=0.01)


goal_st = st.tuples(st.floats(-3, 3), st.floats(-3, 3), st.floats(-math.pi, math.pi))


@settings(max_examples=40, deadline=None)
@given(
    st.lists(goal_st, min_size=1, max_size=8),
    st.integers(5, 60),
    st.floats(0.0, 0.05),
    st.integers(0, 2**31 - 1),
)
def test_goals_moving_at_100_hz_never_break_the_limits(goals: list[tuple[float, float, float]], hold: int,
                                                       jitter: float, seed: int) -> None:
    """Goals jump between random poses and jitter every 10 ms; the pose estimate is noisy."""
    import random

    rnd = random.Random(seed)
    p = Planner(LIM)
    x = y = th = 0.0
    wheels = []
    for gx, gy, gyaw in goals:
        for _ in range(hold):
            g = Goal(gx + rnd.uniform(-jitter, jitter), gy + rnd.uniform(-jitter, jitter), gyaw)
            noisy = (x + rnd.gauss(0, 0.005), y + rnd.gauss(0, 0.005), th + rnd.gauss(0, 0.005))
            if rnd.random() < 0.05:
                g = None  # a stale goal now and then
            wl, wr = p.step(noisy, g, DT)
            wheels.append((wl, wr))
            v, w = (wl + wr) / 2, (wr - wl) / LIM.track_m
            x, y, th = x + v * math.cos(th) * DT, y + v * math.sin(th) * DT, th + w * DT
    assert not violations(wheels, LIM, DT)
