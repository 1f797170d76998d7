"""The filter's forms checked against one another: analytic vs numerical Jacobians, the EKF's
covariance vs Monte Carlo through the flow, and the EKF against filterpy's UKF."""

from __future__ import annotations

import math

import numpy as np
import pytest
from filterpy.kalman import MerweScaledSigmaPoints, UnscentedKalmanFilter

from esther_fusion.dynamics import BallModel, bounce_map, deriv, jacobian, step
from esther_fusion.ekf import Gaussian, NoiseModel, flow, predict, rollout, update

M = BallModel()
FLYING = np.array([8.0, 0.3, 1.0, -7.5, 0.4, 3.0, 20.0, -120.0, 15.0])
LANDING = np.array([3.0, 0.3, 0.045, -7.0, 0.2, -3.0, 10.0, -100.0, 5.0])


def numjac(fn, x: np.ndarray, eps: float = 1e-6) -> np.ndarray:
    cols = []
    for i in range(len(x)):
        e = np.zeros(len(x))
        e[i] = eps
        cols.append((fn(x + e) - fn(x - e)) / (2 * eps))
    return np.stack(cols, axis=1)


def test_drag_opposes_every_component_of_the_motion() -> None:
    m = BallModel(k_lift=0.0)
    for v in ([-8.0, 2.0, 3.0], [5.0, -1.0, -4.0]):
        x = np.array([0.0, 0.0, 1.0, *v, 0.0, 0.0, 0.0])
        a = deriv(x, m)[3:6] - np.array([0.0, 0.0, -m.gravity])
        assert np.all(np.sign(a) == -np.sign(v))


def test_topspin_pulls_down_and_slice_holds_up() -> None:
    v = [-8.0, 0.0, 0.0]
    top = deriv(np.array([5.0, 0.0, 1.0, *v, 0.0, -120.0, 0.0]), M)[5]
    slice_ = deriv(np.array([5.0, 0.0, 1.0, *v, 0.0, 120.0, 0.0]), M)[5]
    assert top < -M.gravity < slice_


def test_jacobian_of_the_vector_field_matches_numerical() -> None:
    assert np.allclose(jacobian(FLYING, M), numjac(lambda x: deriv(x, M), FLYING), atol=1e-7)


@pytest.mark.parametrize("x0", [FLYING, LANDING])
@pytest.mark.parametrize("h", [0.007, 0.05])
def test_step_jacobian_matches_numerical_including_across_a_bounce(x0: np.ndarray, h: float) -> None:
    r = step(x0, h, M)
    assert r.bounced == (x0 is LANDING)
    Jn = numjac(lambda x: step(x, h, M, with_jacobian=False).x, x0)
    assert r.J is not None
    assert np.allclose(r.J, Jn, atol=2e-5 if h > 0.01 else 1e-6)


def test_bounce_reproduces_esthers_court_multipliers_and_spin_physics() -> None:
    x = np.array([0.0, 0.0, M.radius, -4.5, -0.6, -7.4, 0.0, 0.0, 0.0])  # a court-8m landing
    y, _, _ = bounce_map(x, M)
    assert y[3] / x[3] == pytest.approx(0.51, abs=0.04)  # along: ESTHER 0.49
    assert y[4] / x[4] == pytest.approx(0.51, abs=0.04)  # lateral: 0.54
    assert y[5] / -x[5] == pytest.approx(0.71)
    assert y[7] < 0.0  # friction leaves it with topspin
    flat = np.array([0.0, 0.0, M.radius, -8.0, 0.0, -3.0, 0.0, 0.0, 0.0])
    top, back = flat.copy(), flat.copy()
    top[7], back[7] = -150.0, 150.0
    v_top, v_flat, v_back = (bounce_map(s, M)[0][3] for s in (top, flat, back))
    assert v_top <= v_flat <= v_back  # topspin keeps its pace, slice checks up
    for s in (top, flat, back):  # energy never increases (translation + spin, per unit mass)
        out = bounce_map(s, M)[0]
        def energy(q: np.ndarray) -> float:
            return float(q[3:6] @ q[3:6] + M.inertia_factor * M.radius**2 * q[6:9] @ q[6:9])
        assert energy(out) <= energy(s)


def test_bounce_timing_and_rebound_are_exact_without_air() -> None:
    """Dropped from 1 m in vacuum: lands at sqrt(2 (1 - r) / g), rises at e times its speed."""
    m = BallModel(k_drag=0.0, k_lift=0.0)
    x0 = np.array([2.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0])
    tb = math.sqrt(2 * (1.0 - m.radius) / m.gravity)
    h = 0.5
    r = step(x0, h, m)
    assert r.bounced
    assert r.t_bounce == pytest.approx(tb, abs=1e-9)
    up = m.restitution * m.gravity * tb
    dt = h - tb
    assert r.x[2] == pytest.approx(m.radius + up * dt - 0.5 * m.gravity * dt * dt, abs=1e-9)
    assert r.x[5] == pytest.approx(up - m.gravity * dt, abs=1e-9)


def test_an_estimate_left_under_the_floor_and_falling_bounces_at_once() -> None:
    """A fix near the floor can pull the estimate a centimetre under the contact height while it
    falls: it has landed. It bounced never before (and sank on, every later fix gated out); now it
    bounces as the ball that landed 2 mm ago (vacuum: exact)."""
    m = BallModel(k_drag=0.0, k_lift=0.0)
    x0 = np.array([2.0, 0.0, m.radius - 0.01, -5.0, 0.0, -5.0, 0.0, 0.0, 0.0])
    h = 0.01
    r = step(x0, h, m)
    assert r.bounced
    assert r.t_bounce == pytest.approx(-0.002, abs=1e-9)  # 1 cm at 5 m/s, before the step
    dt = h + 0.002
    # it struck at 5 m/s less the 2 ms of gravity since
    assert r.x[5] == pytest.approx(m.restitution * (5.0 - m.gravity * 0.002) - m.gravity * dt, rel=1e-6)
    assert r.x[2] > m.radius
    # rising under the floor (just after a bounce): no second bounce
    x1 = x0.copy()
    x1[5] = 2.0
    assert not step(x1, h, m).bounced
    g, bounces = predict(Gaussian(x0, np.eye(9) * 1e-4), 0.05, m, NoiseModel())
    assert bounces == 1 and g.x[5] > 0.0 and np.all(np.isfinite(g.P))


def test_bounce_time_with_air_matches_a_fine_integration() -> None:
    """The bounce found inside a long step agrees with 0.1 ms steps to well under a millisecond."""
    x = LANDING.copy()
    x[2] = 0.3
    t, xs = 0.0, x.copy()
    while True:
        rs = step(xs, 1e-4, M, with_jacobian=False)
        if rs.bounced:
            t += rs.t_bounce
            break
        xs = rs.x
        t += 1e-4
    r = step(x, 0.1, M)
    assert r.bounced
    assert abs(r.t_bounce - t) < 1e-6


def test_ekf_covariance_matches_monte_carlo_through_a_bounce() -> None:
    rng = np.random.default_rng(3)
    P0 = np.diag([0.01**2] * 3 + [0.05**2] * 3 + [10.0**2] * 3)
    x0 = np.array([4.0, 0.2, 0.6, -7.0, 0.3, -1.0, 0.0, -80.0, 0.0])
    m = BallModel(restitution_std=0.0, friction_std=0.0, grip_share_std=0.0, spin_after_bounce_std=0.0)
    noise = NoiseModel(accel_psd=1e-12, spin_psd=0.0)
    g, bounces = predict(Gaussian(x0, P0), 0.3, m, noise)
    assert bounces == 1
    L = np.linalg.cholesky(P0)
    samples = np.array([flow(x0 + L @ rng.standard_normal(9), 0.3, m) for _ in range(1500)])
    mc = np.cov(samples[:, :6].T)
    sd_ekf, sd_mc = np.sqrt(np.diag(g.P[:6, :6])), np.sqrt(np.diag(mc))
    assert np.allclose(sd_ekf, sd_mc, rtol=0.12)
    assert np.allclose(g.x[:6], samples[:, :6].mean(axis=0), atol=3 * sd_mc / math.sqrt(1500) + 1e-3)


def test_ekf_agrees_with_filterpy_ukf_on_the_same_fixes() -> None:
    """Same model, same noise, same fixes: the two filters' estimates agree within their spread."""
    rng = np.random.default_rng(7)
    noise = NoiseModel()
    truth = np.array([9.0, -0.5, 1.1, -8.0, 0.5, 3.0, 0.0, -100.0, 0.0])
    R = np.diag([0.01**2, 0.01**2, 0.05**2])
    P0 = np.diag([0.05**2] * 3 + [0.5**2] * 3 + [60.0**2] * 3)
    x0 = truth + np.sqrt(np.diag(P0)) * rng.standard_normal(9) * 0.5
    dt = 1 / 100
    ukf = UnscentedKalmanFilter(
        dim_x=9, dim_z=3, dt=dt, hx=lambda x: x[:3], fx=lambda x, dt: flow(x, dt, M),
        points=MerweScaledSigmaPoints(9, alpha=0.3, beta=2.0, kappa=-6.0),
    )
    ukf.x, ukf.P, ukf.R = x0.copy(), P0.copy(), R
    from esther_fusion.dynamics import process_noise

    ukf.Q = process_noise(dt, noise.accel_psd, noise.spin_psd)
    g = Gaussian(x0.copy(), P0.copy())
    xt = truth.copy()
    for _ in range(60):  # through the bounce at ~0.45 s
        xt = flow(xt, dt, M)
        z = xt[:3] + rng.multivariate_normal(np.zeros(3), R)
        g, _ = predict(g, dt, M, noise)
        g = update(g, z, R, gate_nis=1e9).g
        ukf.predict()
        ukf.update(z)
    sd = np.sqrt(np.diag(g.P))
    assert np.all(np.abs(g.x - ukf.x)[:6] < 0.5 * sd[:6])
    assert np.allclose(np.sqrt(np.diag(ukf.P))[:6], sd[:6], rtol=0.25)


def test_rollout_crossing_covariance_matches_monte_carlo() -> None:
    rng = np.random.default_rng(5)
    P0 = np.diag([0.02**2] * 3 + [0.1**2] * 3 + [5.0**2] * 3)
    x0 = np.array([8.5, 0.2, 1.0, -7.5, 0.2, 4.0, 0.0, -60.0, 0.0])
    m = BallModel(restitution_std=0.0, friction_std=0.0, grip_share_std=0.0, spin_after_bounce_std=0.0)
    noise = NoiseModel(accel_psd=1e-12, spin_psd=0.0)
    c = rollout(Gaussian(x0, P0), 0.5, m, noise)
    assert c.crosses and c.bounces == 1
    L = np.linalg.cholesky(P0)
    out = []
    for _ in range(400):
        ci = rollout(Gaussian(x0 + L @ rng.standard_normal(9), np.zeros((9, 9))), 0.5, m, noise)
        out.append([ci.t, ci.point[1], ci.point[2]])
    mc = np.cov(np.array(out).T)
    assert np.allclose(np.sqrt(np.diag(c.cov_tyz)), np.sqrt(np.diag(mc)), rtol=0.15)
    assert c.point[0] == 0.5


def test_the_compiled_prediction_is_the_step_by_step_one_through_a_bounce() -> None:
    """predict_cross runs its steps in one compiled loop that stops before a bounce: against the
    plain loop of step() with its process noise, the mean, covariance and carried cross-covariance
    agree, before, across and after the bounce, and for steps of either integrator."""
    from esther_fusion.dynamics import process_noise
    from esther_fusion.ekf import predict_cross

    rng = np.random.default_rng(11)
    noise = NoiseModel()
    A = rng.standard_normal((9, 9))
    P0 = 1e-3 * (A @ A.T) + np.diag([1e-4] * 3 + [1e-2] * 3 + [100.0] * 3)
    cross0 = rng.standard_normal((9, 3))
    x0 = np.array([3.0, 0.3, 0.6, -7.0, 0.2, -1.0, 10.0, -100.0, 5.0])  # lands after ~0.2 s
    for dt in (0.007, 0.05, 0.15, 0.3, 0.45):
        g, bounces, cross = predict_cross(Gaussian(x0, P0), cross0, dt, M, noise)
        n = max(1, math.ceil(dt / noise.max_step_s - 1e-9))
        h = dt / n
        x, P, C, nb = x0.copy(), P0.copy(), cross0.copy(), 0
        for _ in range(n):
            r = step(x, h, M)
            assert r.J is not None
            x, P, C = r.x, r.J @ P @ r.J.T + process_noise(h, noise.accel_psd, noise.spin_psd), r.J @ C
            if r.bounced:
                assert r.bounce_noise is not None
                P, nb = P + r.bounce_noise, nb + 1
        assert bounces == nb == (1 if dt > 0.2 else 0)
        assert cross is not None
        assert np.allclose(g.x, x, rtol=1e-12, atol=1e-12)
        assert np.allclose(g.P, 0.5 * (P + P.T), rtol=1e-9, atol=1e-12)
        assert np.allclose(cross, C, rtol=1e-9, atol=1e-12)


def test_the_update_is_filterpys_kalman_update() -> None:
    from filterpy.kalman import KalmanFilter

    rng = np.random.default_rng(12)
    for _ in range(20):
        A = rng.standard_normal((9, 9))
        P = A @ A.T + np.eye(9)
        x = rng.standard_normal(9)
        B = rng.standard_normal((3, 3))
        R = 0.1 * (B @ B.T) + 0.01 * np.eye(3)
        z = x[:3] + rng.standard_normal(3)
        kf = KalmanFilter(dim_x=9, dim_z=3)
        kf.x, kf.P, kf.R = x.copy(), P.copy(), R
        kf.H = np.hstack([np.eye(3), np.zeros((3, 6))])
        kf.update(z)
        res = update(Gaussian(x, P), z, R, gate_nis=1e9)
        assert res.accepted
        assert np.allclose(res.g.x, kf.x, rtol=1e-9, atol=1e-9)
        assert np.allclose(res.g.P, kf.P, rtol=1e-7, atol=1e-9)
        assert res.nis == pytest.approx(float(kf.y @ kf.SI @ kf.y), rel=1e-9)
        gated = update(Gaussian(x, P), z, R, gate_nis=0.5 * res.nis)
        assert not gated.accepted and gated.g.x is x
