"""Ball flight: events at their true times, drag and Magnus against outside facts, the stepping API."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from esther_shared import court
from esther_sim.ball import Air, BallFlight, BallParams, FlightEventKind, FlightSettings
from esther_sim.bounce import Hall, Net, box_walls, court_hall

G = court.GRAVITY_MPS2
NO_AIR = BallParams(drag_coefficient=0.0, lift_scale=0.0)
FLOOR = court_hall()


def test_bounce_and_plane_crossing_at_their_true_times_without_drag() -> None:
    """With no air the flight is a parabola: the events must sit on its analytic roots."""
    r = NO_AIR.radius_m
    z0, vx, vz = 1.3, -6.0, 3.0
    f = BallFlight(0.0, (7.9, 0.2, z0), (vx, 0.0, vz), (0.0, 0.0, 0.0), ball=NO_AIR, hall=FLOOR,
                   settings=FlightSettings(watch_planes_x=(5.0,)))
    events = f.advance(3.0)
    t_bounce = (vz + math.sqrt(vz * vz + 2.0 * G * (z0 - r))) / G
    t_cross = (5.0 - 7.9) / vx
    bounce = next(e for e in events if e.kind == FlightEventKind.BOUNCE)
    cross = next(e for e in events if e.kind == FlightEventKind.CROSS_X)
    assert abs(bounce.t - t_bounce) < 1e-6
    assert abs(cross.t - t_cross) < 1e-6
    assert bounce.position[2] == pytest.approx(r, abs=1e-9)
    assert bounce.velocity_in[2] == pytest.approx(vz - G * t_bounce, abs=1e-6)
    # The dense output is exact for a parabola between events.
    s = f.state(0.37)
    assert s.position[2] == pytest.approx(z0 + vz * 0.37 - 0.5 * G * 0.37**2, abs=1e-9)


def test_drag_decelerates_a_30_mps_ball_at_17_to_22_mps2() -> None:
    """Outside fact: at 30 m/s a tennis ball decelerates by drag at 17-22 m/s^2."""
    for ball in (BallParams(), *(BallParams.sample(np.random.default_rng(i)) for i in range(3))):
        f = BallFlight(0.0, (0.0, 0.0, 1.0), (30.0, 0.0, 0.0), (0.0, 0.0, 0.0), ball=ball)
        dt = 1e-3
        decel = (30.0 - f.state(dt).velocity[0]) / dt
        assert 16.0 < decel < 23.0
    f = BallFlight(0.0, (0.0, 0.0, 1.0), (30.0, 0.0, 0.0), (0.0, 0.0, 0.0))
    assert 17.0 <= (30.0 - f.state(1e-3).velocity[0]) / 1e-3 <= 22.0


def _first_bounce_x(spin: tuple[float, float, float]) -> float:
    f = BallFlight(0.0, (0.0, 0.0, 1.0), (20.0, 0.0, 6.0), spin, hall=FLOOR)
    return next(e for e in f.advance(5.0) if e.kind == FlightEventKind.BOUNCE).position[0]


def test_topspin_lands_shorter_and_backspin_longer_than_no_spin() -> None:
    # Travelling +x, topspin turns about +y (the top moves forward).
    flat = _first_bounce_x((0.0, 0.0, 0.0))
    top = _first_bounce_x((0.0, 300.0, 0.0))
    back = _first_bounce_x((0.0, -300.0, 0.0))
    assert top < flat - 0.5
    assert back > flat + 0.5


def test_flight_matches_an_independent_high_accuracy_integration() -> None:
    """The same equations through scipy's DOP853 at tight tolerance: positions agree to 1e-6 m."""
    ball, air = BallParams(), Air()
    k = air.density_kg_m3 * ball.area_m2 / (2.0 * ball.mass_kg)
    r = ball.radius_m

    def rhs(_: float, y: np.ndarray) -> np.ndarray:
        v, w = y[3:6], y[6:9]
        u = float(np.linalg.norm(v))
        c = np.cross(w, v)
        s = r * float(np.linalg.norm(w)) / u
        a = -k * ball.drag_coefficient * u * v + k * (s / (1 + 2 * s)) * u * u * c / np.linalg.norm(c)
        a[2] -= air.gravity_mps2
        return np.concatenate([v, a, -w / ball.spin_decay_s])

    y0 = np.array([0.0, 0.0, 1.0, 15.0, 1.0, 5.0, 20.0, 150.0, -40.0])
    ref = solve_ivp(rhs, (0.0, 1.0), y0, method="DOP853", rtol=1e-12, atol=1e-12, dense_output=True)
    f = BallFlight(0.0, y0[:3], y0[3:6], y0[6:9])
    for t in np.linspace(0.0, 1.0, 37):
        s = f.state(float(t))
        assert np.allclose(s.position, ref.sol(t)[:3], atol=1e-6)
        assert np.allclose(s.velocity, ref.sol(t)[3:6], atol=1e-5)


def test_events_do_not_depend_on_how_the_world_steps() -> None:
    args = ((7.9, 0.0, 1.3), (-5.0, -0.7, 5.5), (0.0, -60.0, 0.0))
    settings = FlightSettings(watch_planes_x=(0.0,))
    once = BallFlight(0.0, *args, hall=FLOOR, settings=settings).advance(2.5)
    stepped = BallFlight(0.0, *args, hall=FLOOR, settings=settings)
    got = []
    for i in range(1, 2501):
        got.extend(stepped.advance(i * 1e-3))
    assert [(e.kind, e.t) for e in got] == [(e.kind, e.t) for e in once]
    assert len({id(e) for e in got}) == len(got)
    assert [e.t for e in got] == sorted(e.t for e in got)


def test_set_state_interrupts_the_flight_and_forgets_what_came_after() -> None:
    f = BallFlight(0.0, (7.9, 0.0, 1.3), (-5.0, 0.0, 5.0), (0.0, 0.0, 0.0), hall=FLOOR)
    f.state(3.0)  # integrate ahead: the bounce is found but not yet returned
    assert f.advance(0.5) == []
    s = f.state(0.5)
    f.set_state(0.5, s.position, (5.0, 0.0, 8.0), (0.0, 0.0, 0.0))  # a racket sends it up and back
    assert f.state(0.5).velocity == (5.0, 0.0, 8.0)
    assert f.state(0.4).position == pytest.approx(s.position, abs=0.6)  # the past is kept
    ev = f.advance(3.0)
    first = next(e for e in ev if e.kind == FlightEventKind.BOUNCE)
    assert first.position[0] > s.position[0] + 3.0  # the old bounce (toward -x) is gone
    with pytest.raises(ValueError, match="finite"):
        f.set_state(1.0, (0.0, 0.0, float("nan")), (0.0, 0.0, 0.0), (0.0, 0.0, 0.0))
    with pytest.raises(ValueError, match="before"):
        f.state(-1.0)


def test_apply_impulse_adds_to_the_velocity_at_that_time() -> None:
    f = BallFlight(0.0, (0.0, 0.0, 2.0), (1.0, 0.0, 0.0), (0.0, 0.0, 0.0), hall=FLOOR)
    before = f.state(0.2).velocity
    f.apply_impulse(0.2, (0.0, 3.0, 0.0))
    after = f.state(0.2).velocity
    assert after == pytest.approx((before[0], before[1] + 3.0, before[2]))


def test_net_stops_low_balls_deflects_cord_hits_and_lets_high_balls_over() -> None:
    r = court.BALL_RADIUS_M
    net = Net()
    hall = Hall("court", FLOOR.surface, net, ())

    def kinds(z: float) -> list[FlightEventKind]:
        # Horizontal launch just before the net at height z: it meets the net plane ~2 cm lower.
        f = BallFlight(0.0, (court.NET_X_M + 1.0, 0.0, z), (-15.0, 0.0, 0.0), (0.0, 0.0, 0.0),
                       ball=NO_AIR, hall=hall)
        return [e.kind for e in f.advance(0.2)]

    drop = 0.5 * G * (1.0 / 15.0) ** 2
    assert kinds(0.5)[0] == FlightEventKind.NET
    assert kinds(net.centre_height_m + drop + 0.5 * r)[0] == FlightEventKind.TAPE
    assert FlightEventKind.NET not in kinds(net.centre_height_m + drop + 1.5 * r)
    assert FlightEventKind.TAPE not in kinds(net.centre_height_m + drop + 1.5 * r)
    # Beyond the posts there is no net.
    f = BallFlight(0.0, (court.NET_X_M + 1.0, net.post_y_m + 0.5, 0.5), (-15.0, 0.0, 0.0), (0.0, 0.0, 0.0),
                   ball=NO_AIR, hall=hall)
    assert FlightEventKind.NET not in [e.kind for e in f.advance(0.2)]
    # Into the net: the ball is dead there.
    f = BallFlight(0.0, (court.NET_X_M + 1.0, 0.0, 0.5), (-15.0, 0.0, 0.0), (0.0, 0.0, 0.0), ball=NO_AIR, hall=hall)
    ev = f.advance(0.2)
    assert not f.in_play
    assert ev[0].position[0] == pytest.approx(court.NET_X_M + r, abs=1e-6)
    assert f.state(0.19).velocity == (0.0, 0.0, 0.0)


def test_tape_hit_at_the_cord_slows_the_ball() -> None:
    net = Net()
    hall = Hall("court", FLOOR.surface, net, ())
    z = net.centre_height_m + 0.5 * G * (1.0 / 15.0) ** 2 + 0.5 * court.BALL_RADIUS_M
    f = BallFlight(0.0, (court.NET_X_M + 1.0, 0.0, z), (-15.0, 0.0, 0.0), (0.0, 0.0, 0.0), ball=NO_AIR, hall=hall)
    tape = f.advance(0.2)[0]
    assert np.linalg.norm(tape.velocity_out) < np.linalg.norm(tape.velocity_in)


def test_walls_absorb_and_small_bounces_settle() -> None:
    hall = Hall("box", FLOOR.surface, None, box_walls(-2.0, 2.0, -2.0, 2.0, ceiling=3.0))
    f = BallFlight(0.0, (0.0, 0.0, 1.0), (10.0, 0.0, 0.0), (0.0, 0.0, 0.0), hall=hall)
    ev = f.advance(2.0)
    assert ev[-1].kind == FlightEventKind.WALL and ev[-1].detail == "far"
    assert ev[-1].position[0] == pytest.approx(2.0 - f.ball.radius_m, abs=1e-6)
    assert not f.in_play
    f = BallFlight(0.0, (0.0, 0.0, 0.5), (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), hall=hall)
    ev = f.advance(10.0)
    assert ev[-1].kind == FlightEventKind.SETTLE
    assert sum(e.kind == FlightEventKind.BOUNCE for e in ev) >= 3
    assert f.state(9.0).position[2] == pytest.approx(f.ball.radius_m)


def test_sampled_balls_stay_within_the_itf_ranges() -> None:
    rng = np.random.default_rng(3)
    balls = [BallParams.sample(rng) for _ in range(500)]
    assert all(0.056 <= b.mass_kg <= 0.0594 for b in balls)
    assert all(0.06541 <= 2 * b.radius_m <= 0.06858 for b in balls)
    cd = np.array([b.drag_coefficient for b in balls])
    assert abs(cd.mean() - 0.507) < 0.005 and 0.018 < cd.std() < 0.03


def test_flight_is_cheap() -> None:
    """Step count (not time) is the cost that matters: a launch's 2.5 s takes a few dozen steps."""
    f = BallFlight(0.0, (7.9, 0.0, 1.3), (-5.0, -0.7, 5.5), (0.0, -60.0, 0.0), hall=FLOOR)
    f.advance(2.5)
    assert f.steps < 60


def test_a_fast_ball_cannot_pass_through_the_net_between_samples() -> None:
    """Integrator steps span metres at 26 m/s: the sheet (a ball radius thick) must still stop it."""
    f = BallFlight(0.0, (0.0, -1.13, 1.3), (26.0, 0.0, 0.0), (0.0, 0.0, 0.0), hall=FLOOR)
    ev = f.advance(2.0)
    assert ev[0].kind == FlightEventKind.NET
    assert ev[0].position[0] == pytest.approx(court.NET_X_M - court.BALL_RADIUS_M, abs=1e-6)
    # Balls from far away across the cord's height: below it they stop, at it they are deflected,
    # above it they go over untouched; none goes through.
    seen = set()
    for z0 in np.linspace(2.09, 2.17, 41):
        f = BallFlight(0.0, (0.0, 0.0, float(z0)), (26.0, 0.0, 0.0), (0.0, 0.0, 0.0), hall=FLOOR)
        first = f.advance(2.0)[0]
        seen.add(first.kind)
        if first.kind == FlightEventKind.BOUNCE:
            assert first.position[0] > court.NET_X_M
        else:
            assert abs(first.position[0] - court.NET_X_M) <= court.BALL_RADIUS_M + 1e-9
    assert seen == {FlightEventKind.NET, FlightEventKind.TAPE, FlightEventKind.BOUNCE}


def test_a_state_set_inside_the_floor_starts_on_it_and_bounces() -> None:
    f = BallFlight(0.0, (0.0, 0.0, 0.01), (3.0, 0.0, -2.0), (0.0, 0.0, 0.0), hall=FLOOR)
    assert f.state(0.0).position[2] == pytest.approx(court.BALL_RADIUS_M)
    ev = f.advance(0.5)
    assert ev[0].kind == FlightEventKind.BOUNCE and ev[0].t == 0.0
    assert f.state(0.1).position[2] > court.BALL_RADIUS_M


def test_several_plane_crossings_in_one_step_come_in_time_order() -> None:
    planes = tuple(np.linspace(0.0, 5.0, 26))
    f = BallFlight(0.0, (6.0, 0.0, 1.0), (-20.0, 0.0, 3.0), (0.0, 0.0, 0.0), hall=FLOOR,
                   settings=FlightSettings(watch_planes_x=planes))
    ev = [e for e in f.advance(1.0) if e.kind == FlightEventKind.CROSS_X]
    assert len(ev) == len(planes)
    assert [e.t for e in ev] == sorted(e.t for e in ev)
    assert [e.plane_x for e in ev] == sorted(planes, reverse=True)


def test_wind_pushes_the_ball_downwind_and_sidespin_curves_it() -> None:
    calm = BallFlight(0.0, (0.0, 0.0, 1.0), (15.0, 0.0, 4.0), (0.0, 0.0, 0.0))
    windy = BallFlight(0.0, (0.0, 0.0, 1.0), (15.0, 0.0, 4.0), (0.0, 0.0, 0.0), air=Air(wind_mps=(0.0, 5.0, 0.0)))
    assert calm.state(1.0).position[1] == pytest.approx(0.0, abs=1e-12)
    assert windy.state(1.0).position[1] > 0.2
    # Spin about +z on a ball going +x: omega x v points +y.
    curl = BallFlight(0.0, (0.0, 0.0, 1.0), (15.0, 0.0, 4.0), (0.0, 0.0, 200.0))
    assert curl.state(1.0).position[1] > 0.2
    assert curl.state(1.0).spin[2] == pytest.approx(200.0 * math.exp(-1.0 / curl.ball.spin_decay_s), rel=1e-6)


def test_set_state_ahead_of_the_integration_keeps_the_flight_up_to_then() -> None:
    f = BallFlight(0.0, (0.0, 0.0, 2.0), (5.0, 0.0, 0.0), (0.0, 0.0, 0.0), ball=NO_AIR, hall=FLOOR)
    f.set_state(0.3, (1.0, 1.0, 1.0), (0.0, 0.0, 0.0), (0.0, 0.0, 0.0))
    assert f.state(0.2).position == pytest.approx((1.0, 0.0, 2.0 - 0.5 * G * 0.04), abs=1e-9)
    assert f.state(0.3).position == pytest.approx((1.0, 1.0, 1.0))
