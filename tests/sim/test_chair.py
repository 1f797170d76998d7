"""The wheelchair plant: limits whatever it is commanded, motor response, slip, kinematics."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from esther_shared.robot import CHAIR
from esther_shared.schemas import ChairMotorCommand
from esther_sim.chair import ChairPlant, ChairPlantParams, move_toward, surface_mps_to_turns_s

EPS = 1e-9


def turns(v_mps: float) -> float:
    return surface_mps_to_turns_s(v_mps)


def test_defaults_stopped_and_at_rest() -> None:
    plant = ChairPlant()
    plant.advance(2.0)
    s = plant.state
    assert (s.x, s.y, s.yaw, s.v, s.omega) == (0.0, 0.0, 0.0, 0.0, 0.0)
    assert s.t == 2.0


def test_default_traction_is_the_measured_limits() -> None:
    up, down = ChairPlantParams().traction_limits_mps2()
    assert up == pytest.approx(CHAIR.accel_mps2)
    assert down == pytest.approx(CHAIR.decel_mps2)
    assert ChairPlantParams().wheel_speed_cap_mps == pytest.approx(CHAIR.v_max_mps)


def test_gentle_command_follows_first_order_without_slip() -> None:
    params = ChairPlantParams(friction_variation=0.0, watchdog_timeout_s=None)
    plant = ChairPlant(params)
    plant.command(turns(0.05), turns(0.05), 0.0)
    plant.advance(params.motor_time_constant_s)
    assert plant.state.v == pytest.approx(0.05 * (1 - math.exp(-1)), rel=1e-3)
    plant.advance(1.0)
    assert plant.state.v == pytest.approx(0.05, rel=1e-6)
    assert not any(plant.state.slipping)
    assert plant.state.wheel_mps == plant.state.ground_mps


def test_hard_step_slips_and_encoders_overcount() -> None:
    plant = ChairPlant(ChairPlantParams(friction_variation=0.0, watchdog_timeout_s=None))
    plant.command(turns(3.0), turns(3.0), 0.0)
    plant.advance(0.3)
    s = plant.state
    assert all(s.slipping)
    assert s.wheel_mps[0] > s.ground_mps[0] + 0.5
    # ground acceleration is kinetic friction: below the static limit
    assert s.v == pytest.approx(0.3 * CHAIR.accel_mps2 * 0.85, rel=0.05)
    plant.advance(4.0)
    s = plant.state
    assert not any(s.slipping)
    assert s.v == pytest.approx(3.0, rel=1e-6)
    wheel_travel = s.wheel_angle_rad[0] * CHAIR.wheel_radius_m
    assert wheel_travel > s.x + 0.3  # the wheels turned further than the chair went


def test_hard_braking_skids_the_wheels() -> None:
    plant = ChairPlant(ChairPlantParams(friction_variation=0.0, watchdog_timeout_s=None))
    plant.command(turns(2.0), turns(2.0), 0.0)
    plant.advance(5.0)
    plant.command(0.0, 0.0, 5.0)
    plant.advance(5.3)
    s = plant.state
    assert all(s.slipping) and s.wheel_mps[0] < s.ground_mps[0]
    plant.advance(8.0)
    assert plant.state.v == 0.0 and not any(plant.state.slipping)


def test_turn_in_place_and_arc_kinematics() -> None:
    plant = ChairPlant(ChairPlantParams(friction_variation=0.0, watchdog_timeout_s=None))
    plant.command(turns(-0.23), turns(0.23), 0.0)
    plant.advance(3.0)
    s = plant.state
    assert s.omega == pytest.approx(2 * 0.23 / CHAIR.track_m, rel=1e-6)
    assert abs(s.v) < 1e-12 and math.hypot(s.x, s.y) < 1e-9
    # a steady arc: radius v/omega, body lateral acceleration v*omega
    arc = ChairPlant(ChairPlantParams(friction_variation=0.0, watchdog_timeout_s=None))
    arc.command(turns(0.5), turns(1.0), 0.0)
    arc.advance(3.0)
    a = arc.state
    assert a.accel_body[1] == pytest.approx(a.v * a.omega, rel=1e-6)
    x0, y0 = a.x, a.y
    arc.advance(3.0 + 2 * math.pi / a.omega)  # one full circle returns to the start
    assert math.hypot(arc.state.x - x0, arc.state.y - y0) < 1e-4


def test_watchdog_and_non_finite_command() -> None:
    plant = ChairPlant(ChairPlantParams(friction_variation=0.0, watchdog_timeout_s=0.5))
    plant.command(turns(0.3), turns(0.3), 0.0)
    plant.advance(0.4)
    assert plant.state.v > 0.2
    plant.advance(3.0)
    assert plant.state.v == 0.0
    plant.command(float("nan"), turns(0.3), 3.0)
    assert plant.setpoint_turns_s[0] == 0.0 and plant.state.faults == 1
    plant.command_msg(ChairMotorCommand(stamp=3.0, left_turns_s=1.0, right_turns_s=1.0))
    assert plant.setpoint_turns_s == (1.0, 1.0)


def test_deterministic_given_seed() -> None:
    def run(seed: int) -> tuple[float, float]:
        plant = ChairPlant(rng=np.random.default_rng(seed))
        plant.command(turns(1.5), turns(1.2), 0.0)
        plant.advance(3.0)
        return plant.state.x, plant.state.y

    assert run(4) == run(4)
    assert run(4) != run(5)


def test_step_rejects_bad_dt() -> None:
    with pytest.raises(ValueError, match="dt"):
        ChairPlant().step(float("nan"))


@pytest.mark.parametrize(("u", "target", "h", "expect"), [
    (1.0, 3.0, 1.0, 2.0), (1.0, 1.5, 1.0, 1.5), (1.0, -3.0, 1.0, -0.5), (-1.0, 3.0, 0.25, -0.5),
])
def test_move_toward_splits_at_zero(u: float, target: float, h: float, expect: float) -> None:
    assert move_toward(u, target, h, 1.0, 2.0) == pytest.approx(expect)


command = st.one_of(st.floats(min_value=-1e4, max_value=1e4), st.sampled_from([math.nan, math.inf, -math.inf]))


@settings(max_examples=60, deadline=None)
@given(
    seed=st.integers(0, 2**16),
    plan=st.lists(st.tuples(command, command, st.floats(0.0005, 0.4)), min_size=1, max_size=25),
)
def test_never_exceeds_its_limits(seed: int, plan: list[tuple[float, float, float]]) -> None:
    """Whatever it is commanded (any setpoint, NaN, infinite, any timing), the chair keeps its wheel
    speeds under the cap, its ground accelerations under the traction limits, and its twist bounded."""
    params = ChairPlantParams()  # as shipped: friction dips, watchdog, 2.5 ms internal step
    plant = ChairPlant(params, rng=np.random.default_rng(seed))
    cap = params.wheel_speed_cap_mps
    up, down = params.traction_limits_mps2()
    omega_cap = 2 * cap / params.track_m
    t = 0.0
    for left, right, dt in plan:
        plant.command(left, right, t)
        end = t + dt
        while t < end - 1e-12:
            h = min(0.0025, end - t)
            u_before = list(plant.state.ground_mps)
            v_before = plant.state.v
            plant.advance(t + h)
            t = plant.state.t
            s = plant.state
            assert all(abs(w) <= cap + EPS for w in s.wheel_mps)
            assert all(abs(u) <= cap + EPS for u in s.ground_mps)
            assert abs(s.v) <= CHAIR.v_max_mps + EPS and abs(s.omega) <= omega_cap + EPS
            assert abs(s.v - v_before) <= down * h + EPS
            for a, b in zip(u_before, s.ground_mps, strict=True):
                assert abs(b - a) <= down * h + EPS
                if a * b >= 0 and abs(b) > abs(a):
                    assert abs(b) - abs(a) <= up * h + EPS  # speeding up: at most 1.42 m/s^2
            assert all(math.isfinite(q) for q in (s.x, s.y, s.yaw, s.v, s.omega))


def test_bench_chair_runs_and_writes_its_figures(tmp_path: Path) -> None:
    import json

    from typer.testing import CliRunner

    import esther_stack.commands.bench_chair  # noqa: F401  (registers the command)
    from esther_stack.cli import app

    out = tmp_path / "chair.json"
    res = CliRunner().invoke(app, ["bench", "chair", "--seconds", "0.5", "--scans", "2", "--contacts", "3",
                                   "--json", str(out)])
    assert res.exit_code == 0, res.output
    figures = json.loads(out.read_text())
    assert figures["chair_sensor_messages_per_sim_s"] == pytest.approx(650.0)
    assert figures["contact_hits"] == 3.0
    assert figures["lidar_points_per_scan"] > 1000
    assert "lidar_ms_per_scan" in res.output
