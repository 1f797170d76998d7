"""The surfaces' parameters are the fit of ESTHER's multipliers (REFERENCE.md) at stated conditions."""

from __future__ import annotations

import math

import numpy as np
import pytest

from esther_sim import bounce as b
from esther_sim.ball import FlightEventKind
from esther_sim.feeder import Feeder, flight_for, load_scenario


@pytest.mark.parametrize("name", sorted(b.FIT_CONDITIONS))
def test_checked_in_surface_is_the_fit(name: str) -> None:
    fitted = b.fit_surface(name)
    have = b.SURFACES[name]
    assert have.cor_vertical == pytest.approx(fitted.cor_vertical, abs=2e-3)
    assert have.friction == pytest.approx(fitted.friction, abs=2e-3)
    assert have.tangential_cor == pytest.approx(fitted.tangential_cor, abs=2e-3)
    if fitted.tangential_cor_lateral is None:
        assert have.tangential_cor_lateral is None
    else:
        assert have.tangential_cor_lateral == pytest.approx(fitted.tangential_cor_lateral, abs=2e-3)


def test_hard_court_reproduces_esthers_multipliers() -> None:
    res = b.fit_residuals(b.INDOOR_HARD, b.FIT_CONDITIONS["indoor_hard"])
    assert np.all(np.abs(res[:, 0]) <= 0.04), res  # along
    assert np.all(np.abs(res[:, 1]) <= 0.06), res  # lateral
    assert np.all(np.abs(res[:, 2]) <= 0.021), res  # vertical


def test_lab_floor_reproduces_esthers_multipliers() -> None:
    """ESTHER's lab floor (0.37 along, 0.60 lateral) is out of reach of an isotropic bounce, which
    scales a flat ball's vx and vy alike; the orthotropic floor meets all three."""
    (res,) = b.fit_residuals(b.LAB_FLOOR, b.FIT_CONDITIONS["lab_floor"])
    assert np.all(np.abs(res) <= 0.01), res
    iso = b.Surface("iso", b.LAB_FLOOR.cor_vertical, b.LAB_FLOOR.friction, b.LAB_FLOOR.tangential_cor)
    along, lateral, _ = b.multipliers((-4.0, -0.6, -6.0), (0.0, 0.0, 0.0), iso, b.FIT_RADIUS_M,
                                      b.FIT_INERTIA_FACTOR)
    assert lateral == pytest.approx(along)


def test_orthotropic_bounce_keeps_each_axis_within_its_grip_and_the_friction_limit() -> None:
    """Sliding on one axis while the other grips: the friction impulse stays within mu times the
    normal one, and on each axis the contact point's slip ends between its own -e_t times the
    incoming slip and the incoming slip (never reversed past the grip, never grown)."""
    surf = b.Surface("ortho", 0.7, 0.2, tangential_cor=0.9, tangential_cor_lateral=0.0)
    r, a = b.FIT_RADIUS_M, b.FIT_INERTIA_FACTOR
    rng = np.random.default_rng(0)
    for _ in range(500):
        v = np.array([rng.uniform(-8, 8), rng.uniform(-8, 8), -rng.uniform(0.5, 9)])
        w = rng.uniform(-300, 300, 3)
        out = b.bounce(v, w, surf, r, a)
        dv = np.array(out.velocity[:2]) - v[:2]
        assert np.hypot(*dv) <= surf.friction * (1 + surf.cor_vertical) * -v[2] + 1e-9
        c_in = np.array([v[0] - r * w[1], v[1] + r * w[0]])
        c_out = np.array([out.velocity[0] - r * out.spin[1], out.velocity[1] + r * out.spin[0]])
        for axis, et in enumerate(surf.tangential_cors):
            assert -et * abs(c_in[axis]) - 1e-9 <= c_out[axis] * np.sign(c_in[axis]) <= abs(c_in[axis]) + 1e-9


def _nominal_first_bounce(scenario: str, topspin_rps: float) -> tuple[np.ndarray, np.ndarray]:
    sc = load_scenario(scenario)
    fd = sc.feeder
    quiet = fd.model_copy(update={
        "speed_mps": fd.speed_mps.model_copy(update={"std": 0.0}),
        "elevation_deg": fd.elevation_deg.model_copy(update={"std": 0.0}),
        "azimuth_deg": fd.azimuth_deg.model_copy(update={"std": 0.0}),
        "sidespin_rps": fd.sidespin_rps.model_copy(update={"mean": 0.0, "std": 0.0}),
        "topspin_rps": fd.topspin_rps.model_copy(update={"mean": topspin_rps, "std": 0.0, "min": None}),
        "position_m": fd.position_m.model_copy(update={k: getattr(fd.position_m, k).model_copy(update={"std": 0.0})
                                                       for k in ("x", "y", "z")}),
    })
    sc = sc.model_copy(update={"feeder": quiet, "ball_variation": False})
    launch = Feeder(sc, np.random.default_rng(0)).launch(0.0)
    ev = next(e for e in flight_for(launch, sc).advance(4.0) if e.kind == FlightEventKind.BOUNCE)
    return np.array(ev.velocity_in), np.array(ev.spin_in)


@pytest.mark.parametrize(("surface", "label", "scenario", "topspin_rps"), [
    ("indoor_hard", "flat", "court-8m", 0.0),
    ("indoor_hard", "topspin", "court-8m", 10.0),
    ("indoor_hard", "backspin", "court-8m", -10.0),
])
def test_fit_conditions_are_the_scenarios_real_bounces(surface: str, label: str, scenario: str,
                                                       topspin_rps: float) -> None:
    case = next(c for c in b.FIT_CONDITIONS[surface] if c.label == label)
    v, w = _nominal_first_bounce(scenario, topspin_rps)
    assert np.allclose(v, case.velocity, atol=0.03)
    assert np.allclose(w, case.spin, atol=0.3)


def test_lab_fit_condition_is_a_flat_lab_launch() -> None:
    """lab-launcher feeds with topspin; the floor's multipliers are defined for no spin: the same
    launch, flat, at 45 deg (where a flat ball's bounce is steepest before it rolls out)."""
    sc = load_scenario("lab-launcher")
    from esther_sim.ball import BallFlight
    from esther_sim.reach import nominal_contact_y

    h = math.atan2(nominal_contact_y(1.36), -7.5)
    el = math.radians(45.0)
    v0 = 6.79 * np.array([math.cos(el) * math.cos(h), math.cos(el) * math.sin(h), math.sin(el)])
    f = BallFlight(0.0, (7.5, 0.0, 1.3), v0, (0.0, 0.0, 0.0), hall=sc.hall())
    ev = next(e for e in f.advance(4.0) if e.kind == FlightEventKind.BOUNCE)
    assert np.allclose(ev.velocity_in, b.FIT_CONDITIONS["lab_floor"][0].velocity, atol=0.03)
