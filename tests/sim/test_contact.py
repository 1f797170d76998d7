"""Racket-ball contact: the paper's impact formula, location-dependent COR, friction, and the
contact's true time found inside a coarse step."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
from scipy.optimize import brentq

from esther_shared.court import BALL_RADIUS_M
from esther_sim.contact import (
    ContactParams,
    RacketFace,
    apparent_cor,
    ballistic,
    collide,
    impulse,
    interpolate_faces,
)

NO_G = (0.0, 0.0, 0.0)


def flat_face(x: float = 0.0, speed: float = 10.0) -> RacketFace:
    """Face in the plane x = const, normal +x, long axis +z, moving toward +x."""
    return RacketFace.make((x, 0.0, 1.0), (1.0, 0.0, 0.0), (0.0, 0.0, 1.0), velocity=(speed, 0.0, 0.0))


def test_paper_formula_at_the_string_centre() -> None:
    """8 m/s onto a racket moving at 10 m/s leaves at 0.45*8 + 1.45*10 = 18.1 m/s."""
    face = flat_face()
    ball_p = (0.3, 0.0, 1.0)
    ball_v = (-8.0, 0.0, 0.0)
    t1 = 0.03
    f1 = RacketFace.make((10.0 * t1, 0.0, 1.0), (1, 0, 0), (0, 0, 1), velocity=(10.0, 0, 0))
    c = collide(ball_p, ball_v, (0, 0, 0), 0.0, t1, face=(face, f1), ball_at=ballistic(ball_p, ball_v, 0.0, NO_G))
    assert c is not None
    assert c.acor == pytest.approx(0.45)
    assert c.velocity_out[0] == pytest.approx(0.45 * 8 + 1.45 * 10, rel=1e-6)
    assert np.allclose(c.velocity_out[1:], 0.0) and np.allclose(c.spin_out, 0.0)
    # closing speed 18 m/s over 0.3 m less a radius
    assert c.t == pytest.approx((0.3 - BALL_RADIUS_M) / 18.0, abs=1e-7)


@pytest.mark.parametrize(("offset", "expect_max"), [((0.0, 0.0, 0.08), 0.40), ((0.0, 0.0, 0.155), 0.13),
                                                     ((0.0, 0.1, 0.0), 0.36), ((0.0, 0.0, -0.12), 0.40)])
def test_off_centre_impacts_return_slower(offset: tuple[float, float, float], expect_max: float) -> None:
    t1 = 0.03
    f0 = flat_face()
    f1 = RacketFace.make((10.0 * t1, 0.0, 1.0), (1, 0, 0), (0, 0, 1), velocity=(10.0, 0, 0))
    ball_p = np.array([0.3, 0.0, 1.0]) + offset
    path = ballistic(ball_p, (-8, 0, 0), 0.0, NO_G)
    c = collide(ball_p, (-8.0, 0.0, 0.0), (0, 0, 0), 0.0, t1, face=(f0, f1), ball_at=path)
    assert c is not None
    assert c.acor < expect_max
    assert c.velocity_out[0] == pytest.approx(c.acor * 8 + (1 + c.acor) * 10)
    assert c.velocity_out[0] < 0.45 * 8 + 1.45 * 10 - (0.45 - expect_max) * 18 * 0.99


def test_cor_map_values() -> None:
    a, b = 0.16, 0.125
    assert apparent_cor(0.0, 0.0, a, b) == pytest.approx(0.45)
    assert apparent_cor(a, 0.0, a, b) == pytest.approx(0.10)
    assert apparent_cor(-a, 0.0, a, b) == pytest.approx(0.35)
    assert apparent_cor(0.0, b, a, b) == pytest.approx(0.30)
    values = [apparent_cor(u, 0.0, a, b) for u in np.linspace(0, a, 9)]
    assert all(x > y for x, y in itertools.pairwise(values))


def test_miss_beside_the_head_and_no_contact_when_separating() -> None:
    t1 = 0.03
    f0 = flat_face()
    f1 = RacketFace.make((10.0 * t1, 0.0, 1.0), (1, 0, 0), (0, 0, 1), velocity=(10.0, 0, 0))
    assert collide((0.3, 0.2, 1.0), (-8.0, 0, 0), (0, 0, 0), 0.0, t1, face=(f0, f1)) is None  # beyond the width
    assert collide((0.3, 0.0, 1.0), (20.0, 0, 0), (0, 0, 0), 0.0, t1, face=(f0, f1)) is None  # running away
    assert collide((5.0, 0.0, 1.0), (-8.0, 0, 0), (0, 0, 0), 0.0, t1, face=(f0, f1)) is None  # too far this step
    # just after a contact the ball overlaps the plane but separates: no second impulse
    c = collide((0.3, 0.0, 1.0), (-8.0, 0, 0), (0, 0, 0), 0.0, t1, face=(f0, f1))
    assert c is not None
    def moving(t: float) -> RacketFace:
        return RacketFace.make(c.face.centre + c.face.velocity * (t - c.t), (1, 0, 0), (0, 0, 1), velocity=(10.0, 0, 0))

    after = collide(c.ball_position, c.velocity_out, c.spin_out, c.t, c.t + 0.002, face=moving)
    assert after is None


def test_friction_spins_an_oblique_ball_toward_rolling() -> None:
    face = RacketFace.make((0, 0, 1.0), (1, 0, 0), (0, 0, 1))  # still racket
    v_in = np.array([-10.0, 0.0, -4.0])  # oblique, sliding down the strings
    v_out, w_out = impulse(v_in, (0, 0, 0), face.normal, (0, 0, 0), 0.45)
    assert v_out[0] == pytest.approx(4.5)
    assert -4.0 < v_out[2] < 0.0  # friction slows the tangential speed
    # contact at -R x; sliding down (-z) spins about -y: omega x r gives the slip back
    r = -BALL_RADIUS_M * face.normal
    slip_after = np.array([0.0, 0.0, v_out[2]]) + np.cross(w_out, r)
    assert abs(slip_after[2]) < 4.0 * 0.2  # close to rolling (small snap-back reversal)
    # Coulomb limit: a grazing ball cannot gain more tangential impulse than mu * normal
    v_out2, _ = impulse((-1.0, 0.0, -20.0), (0, 0, 0), (1, 0, 0), (0, 0, 0), 0.45)
    assert abs(v_out2[2] + 20.0) == pytest.approx(ContactParams().string_friction * 1.45, rel=1e-9)


def swinging_face(t: float, pivot: np.ndarray, radius: float, omega: float) -> RacketFace:
    """A face on an arm of ``radius`` turning about z at ``omega``: the face's normal is its motion."""
    th = omega * (t - 0.2) - math.pi / 2  # at t = 0.2 the arm points to -y and the face moves along +x
    radial = np.array([math.cos(th), math.sin(th), 0.0])
    tangent = np.array([-math.sin(th), math.cos(th), 0.0])
    return RacketFace.make(pivot + radius * radial, tangent, radial, velocity=omega * radius * tangent,
                           angular_velocity=(0.0, 0.0, omega))


@pytest.mark.parametrize("along", [0.0, 0.1, -0.1])
def test_true_contact_time_within_0p1_ms_with_2ms_steps(along: float) -> None:
    """A 10 m/s swing (1.42 m arm at 7.04 rad/s) meets an 8 m/s ball; the world's steps are 2 ms and it
    gives the face only at their ends: contact is still found at its true time."""
    pivot = np.array([0.0, 0.0, 1.0])
    radius, omega = 1.42, 10.0 / 1.42
    t_true_guess = 0.2
    hit_point = pivot + np.array([BALL_RADIUS_M, -(radius + along), 0.0])
    ball_v = np.array([-8.0, 0.5, 2.0])
    g = np.array([0.0, 0.0, -9.81])
    ball_p0 = hit_point - ball_v * t_true_guess - 0.5 * g * t_true_guess**2
    ball_at = ballistic(ball_p0, ball_v, 0.0)

    def gap(t: float) -> float:
        f = swinging_face(t, pivot, radius, omega)
        return float((ball_at(t)[0] - f.centre) @ f.normal) - BALL_RADIUS_M  # the ball comes from ahead

    t_true = brentq(gap, 0.1, 0.25, xtol=1e-12)
    found = None
    dt = 0.002
    t = 0.0
    while t < 0.3 and found is None:
        f0 = swinging_face(t, pivot, radius, omega)
        f1 = swinging_face(t + dt, pivot, radius, omega)
        p, v = ball_at(t)
        found = collide(p, v, (0, 0, 0), t, t + dt, face=(f0, f1))
        t += dt
    assert found is not None
    assert abs(found.t - t_true) < 1e-4
    assert abs(found.along_m - along) < 0.01
    # the exact face function gives the same event, to the root finder's tolerance
    k = math.floor(t_true / dt)
    p, v = ball_at(k * dt)
    exact = collide(p, v, (0, 0, 0), k * dt, (k + 1) * dt, face=lambda s: swinging_face(s, pivot, radius, omega))
    assert exact is not None and abs(exact.t - t_true) < 1e-6
    # it leaves along the swing, faster than it came
    assert found.velocity_out[0] > 10.0


def test_interpolation_reproduces_end_poses_and_rejects_bad_input() -> None:
    pivot = np.zeros(3)
    f0 = swinging_face(0.0, pivot, 1.42, 7.0)
    f1 = swinging_face(0.002, pivot, 1.42, 7.0)
    fa = interpolate_faces(f0, f1, 0.0, 0.002)
    assert np.allclose(fa(0.0).centre, f0.centre) and np.allclose(fa(0.002).normal, f1.normal)
    mid = fa(0.001)
    ref = swinging_face(0.001, pivot, 1.42, 7.0)
    assert np.linalg.norm(mid.centre - ref.centre) < 1e-7
    with pytest.raises(ValueError):
        interpolate_faces(f0, f1, 0.0, 0.0)
    with pytest.raises(ValueError):
        RacketFace.make((0, 0, 0), (1, 0, 0), (2, 0, 0))
    with pytest.raises(ValueError):
        RacketFace.make((0, 0, 0), (math.nan, 0, 0), (0, 0, 1))
