"""The bounce against outside facts (ITF drop test, topspin kick), its energy, and the net's shape."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from esther_shared import court
from esther_sim.ball import BallFlight, BallParams, FlightEventKind
from esther_sim.bounce import CONCRETE, INDOOR_HARD, LAB_FLOOR, SURFACES, Hall, Net, Surface, bounce, surface

R = court.BALL_RADIUS_M
ALPHA = BallParams().inertia_factor


def test_itf_drop_test_254_cm_onto_concrete_rebounds_135_to_147_cm() -> None:
    """ITF rule: dropped from 254 cm (bottom of the ball) onto concrete it rebounds 135-147 cm."""
    for ball in (BallParams(), BallParams(mass_kg=0.056, radius_m=0.0343), BallParams(mass_kg=0.0594)):
        r = ball.radius_m
        f = BallFlight(0.0, (0.0, 0.0, 2.54 + r), (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), ball=ball,
                       hall=Hall("lab", CONCRETE, None, ()))
        b1, b2 = [e for e in f.advance(3.0) if e.kind == FlightEventKind.BOUNCE][:2]
        apex = max(f.state(float(t)).position[2] for t in np.linspace(b1.t, b2.t, 4001)) - r
        assert 1.35 <= apex <= 1.47, apex


def test_a_heavily_topspun_ball_leaves_the_bounce_faster_than_a_flat_one() -> None:
    v_in = (-15.0, 0.0, -6.0)  # travelling toward -x: topspin turns about -y
    for surf in (INDOOR_HARD, LAB_FLOOR, CONCRETE):
        flat = bounce(v_in, (0.0, 0.0, 0.0), surf, R, ALPHA)
        top = bounce(v_in, (0.0, -2 * math.pi * 60.0, 0.0), surf, R, ALPHA)
        assert abs(top.velocity[0]) > abs(flat.velocity[0])
        assert abs(flat.velocity[0]) < abs(v_in[0])  # friction slows a flat ball


def test_friction_spins_a_flat_ball_forward_and_a_gripping_ball_rolls() -> None:
    rolling = Surface("grippy", cor_vertical=0.75, friction=2.0, tangential_cor=0.0)
    out = bounce((-5.0, 1.0, -6.0), (0.0, 0.0, 0.0), rolling, R, ALPHA)
    assert out.gripped
    # Rolling: the contact point v_t + w x (0, 0, -r) is at rest.
    assert out.velocity[0] - R * out.spin[1] == pytest.approx(0.0, abs=1e-9)
    assert out.velocity[1] + R * out.spin[0] == pytest.approx(0.0, abs=1e-9)
    assert out.velocity[0] == pytest.approx(-5.0 / (1.0 + ALPHA))
    slippery = Surface("ice", cor_vertical=0.75, friction=0.05)
    out = bounce((-5.0, 0.0, -6.0), (0.0, 0.0, 0.0), slippery, R, ALPHA)
    assert not out.gripped
    assert out.velocity[0] == pytest.approx(-5.0 + 0.05 * 1.75 * 6.0)
    assert out.spin[1] < 0.0  # topspin for a ball going toward -x


def _energy(v: tuple[float, float, float], w: tuple[float, float, float]) -> float:
    return 0.5 * float(np.dot(v, v)) + 0.5 * ALPHA * R * R * float(np.dot(w, w))


@settings(max_examples=400, deadline=None)
@given(
    v=st.tuples(st.floats(-30, 30), st.floats(-10, 10), st.floats(-25, -0.1)),
    w=st.tuples(st.floats(-600, 600), st.floats(-600, 600), st.floats(-300, 300)),
    name=st.sampled_from(sorted(SURFACES)), mu=st.floats(0.0, 1.5), et=st.floats(0.0, 1.0),
)
def test_energy_never_increases_at_a_bounce(v: tuple[float, float, float], w: tuple[float, float, float],
                                            name: str, mu: float, et: float) -> None:
    for surf in (surface(name), Surface("any", 0.7, mu, et)):
        out = bounce(v, w, surf, R, ALPHA)
        assert _energy(out.velocity, out.spin) <= _energy(v, w) * (1 + 1e-12) + 1e-12
        assert out.velocity[2] > 0.0


def test_net_height_profile() -> None:
    net = Net()
    assert net.height(0.0) == pytest.approx(0.914)
    assert net.height(net.post_y_m) == pytest.approx(1.07)
    assert net.height(-net.post_y_m) == pytest.approx(1.07)
    assert 0.914 < net.height(3.0) < 1.07
    assert net.clearance(net.x_m, 0.0, 0.5) == 0.0
    assert net.clearance(net.x_m, 0.0, 1.0) == pytest.approx(1.0 - 0.914)
    assert net.clearance(net.x_m, net.post_y_m + 0.1, 0.5) == math.inf


def test_bad_surfaces_are_refused() -> None:
    with pytest.raises(ValueError, match="cor_vertical"):
        Surface("x", 1.2, 0.5)
    with pytest.raises(ValueError, match="friction"):
        Surface("x", 0.7, -0.1)
    with pytest.raises(ValueError, match="known"):
        surface("grass")
