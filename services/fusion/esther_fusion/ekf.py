"""The extended Kalman filter as pure functions: predict, update, and the rollout to a plane.

Nothing here keeps state: :mod:`esther_fusion.tracker` wraps these functions with the track's
bookkeeping.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from esther_fusion.dynamics import F64, N_STATE, BallModel, deriv, process_noise, rk4, step

# Flat indices of Q's non-zeros: the diagonal (p, v, w) and the p-v cross terms, both sides.
_QIDX = np.array([i * 10 for i in range(9)] + [i * 9 + i + 3 for i in range(3)] + [(i + 3) * 9 + i for i in range(3)])
H = np.zeros((3, N_STATE))
H[0, 0] = H[1, 1] = H[2, 2] = 1.0


@dataclass(frozen=True)
class NoiseModel:
    # White acceleration noise: what the model misses (the ball's own drag and lift coefficients,
    # ~5% of 1.3 m/s^2, and the rigs' position-dependent calibration errors), m^2/s^3.
    accel_psd: float = 0.05
    # Random walk of the spin, (rad/s)^2/s: spin decays slowly in flight (time constant seconds).
    spin_psd: float = 50.0
    # Longest RK4 step: the flight's time scale (1 / (k_drag |v|) ~ 5 s) makes 20 ms very accurate.
    max_step_s: float = 0.02


@dataclass
class Gaussian:
    x: F64
    P: F64


def predict(g: Gaussian, dt: float, model: BallModel, noise: NoiseModel) -> tuple[Gaussian, int]:
    """Propagate ``dt`` >= 0 seconds; returns the new Gaussian and the number of bounces."""
    g, bounces, _ = predict_cross(g, None, dt, model, noise)
    return g, bounces


def predict_cross(g: Gaussian, cross: F64 | None, dt: float, model: BallModel,
                  noise: NoiseModel) -> tuple[Gaussian, int, F64 | None]:
    """:func:`predict`, carrying also ``cross``: the state's covariance (9 x k) with variables that
    the flight does not change (the spin at the track's start, see ``tracker.StartSpin``). It
    moves with the steps' Jacobians only: process noise is independent of those variables."""
    x, P = g.x, g.P
    if dt <= 0.0:
        return Gaussian(x.copy(), P.copy()), 0, cross
    n = max(1, math.ceil(dt / noise.max_step_s - 1e-9))
    h = dt / n
    qa, qb, qc = noise.accel_psd * h**3 / 3.0, noise.accel_psd * h * h / 2.0, noise.accel_psd * h
    qd = noise.spin_psd * h
    q = np.array([qa, qa, qa, qc, qc, qc, qd, qd, qd, qb, qb, qb, qb, qb, qb])
    bounces = 0
    for _ in range(n):
        r = step(x, h, model)
        assert r.J is not None
        x = r.x
        P = r.J @ P @ r.J.T
        P.flat[_QIDX] += q  # + process_noise(h, ...) in one indexed add: no 9x9 build
        if cross is not None:
            cross = r.J @ cross
        if r.bounced:
            bounces += 1
            assert r.bounce_noise is not None
            P = P + r.bounce_noise
    return Gaussian(x, 0.5 * (P + P.T)), bounces, cross


@dataclass(frozen=True)
class UpdateResult:
    g: Gaussian
    nis: float  # normalised innovation squared (chi-square, 3 dof)
    accepted: bool


def inv3(S: F64) -> F64 | None:
    """Inverse of a symmetric 3x3 matrix by cofactors (None if singular); numpy's costs 10x more."""
    (a, b, c), (_, d, e), (_, _, f) = S.tolist()
    A, B, C = d * f - e * e, c * e - b * f, b * e - c * d
    det = a * A + b * B + c * C
    if not det > 1e-300:
        return None
    D, E, F = a * f - c * c, b * c - a * e, a * d - b * b
    return np.array([[A, B, C], [B, D, E], [C, E, F]]) / det


def update(g: Gaussian, z: F64, R: F64, gate_nis: float) -> UpdateResult:
    """Fuse one position fix with covariance R, unless its NIS exceeds ``gate_nis``."""
    y = z - g.x[:3]
    S = g.P[:3, :3] + R
    Si = inv3(S)
    if Si is None:
        return UpdateResult(g, math.inf, False)
    nis = float(y @ Si @ y)
    if not nis <= gate_nis:
        return UpdateResult(g, nis, False)
    PHt = g.P[:, :3]
    K = PHt @ Si
    x = g.x + K @ y
    P = g.P - K @ PHt.T  # (I - K H) P, symmetrised below; S is well conditioned (R >= 1e-8 m^2)
    return UpdateResult(Gaussian(x, 0.5 * (P + P.T)), nis, True)


@dataclass(frozen=True)
class Crossing:
    crosses: bool
    t: float  # seconds after the start of the rollout
    point: F64  # (3,)
    velocity: F64  # (3,)
    cov_tyz: F64  # covariance of (t, y, z) at the crossing
    bounces: int
    trajectory: list[tuple[float, float, float, float]]  # (t offset, x, y, z)


def rollout(
    g: Gaussian,
    plane_x: float,
    model: BallModel,
    noise: NoiseModel,
    *,
    horizon_s: float = 4.0,
    step_s: float = 0.1,
    max_bounces: int = 2,
) -> Crossing:
    """Propagate the mean and covariance until the ball crosses x = plane_x (either direction).

    The covariance of the crossing (time, y, z) comes from the state covariance at the crossing
    by the first-order change of the crossing time: dt = -dx / v_x.
    """
    x, P = g.x.copy(), g.P.copy()
    t = 0.0
    traj = [(0.0, float(x[0]), float(x[1]), float(x[2]))]
    if (x[0] - plane_x) * x[3] >= 0.0:  # moving away from the plane (or on it): no crossing ahead
        return Crossing(False, 0.0, x[:3].copy(), x[3:6].copy(), np.zeros((3, 3)), 0, traj)
    side = math.copysign(1.0, x[0] - plane_x)
    bounces = 0
    Q = process_noise(step_s, noise.accel_psd, noise.spin_psd)
    while t < horizon_s:
        r = step(x, step_s, model)
        assert r.J is not None
        xn = r.x
        if math.copysign(1.0, xn[0] - plane_x) != side:
            # Crossed inside this step: locate it by the secant on x, then step there exactly.
            tau = step_s * (x[0] - plane_x) / (x[0] - xn[0])
            for _ in range(3):
                rc = step(x, tau, model, with_jacobian=False)
                f = deriv(rc.x, model)
                if abs(f[0]) < 1e-9:
                    break
                tau = min(max(tau - (rc.x[0] - plane_x) / f[0], 0.0), step_s)
            rc = step(x, tau, model)
            assert rc.J is not None
            Pc = rc.J @ P @ rc.J.T + process_noise(tau, noise.accel_psd, noise.spin_psd)
            if rc.bounced:
                bounces += 1
                assert rc.bounce_noise is not None
                Pc = Pc + rc.bounce_noise
            xc = rc.x
            vx = xc[3]
            # d(t, y, z) / d(state at nominal time): t shifts by -dx/vx, y and z follow.
            Jc = np.zeros((3, N_STATE))
            Jc[0, 0] = -1.0 / vx
            Jc[1, 1] = 1.0
            Jc[1, 0] = -xc[4] / vx
            Jc[2, 2] = 1.0
            Jc[2, 0] = -xc[5] / vx
            cov = Jc @ Pc @ Jc.T
            traj.append((t + tau, plane_x, float(xc[1]), float(xc[2])))
            point = np.array([plane_x, xc[1], xc[2]])
            return Crossing(True, t + tau, point, xc[3:6].copy(), 0.5 * (cov + cov.T), bounces, traj)
        x = xn
        P = r.J @ P @ r.J.T + Q
        t += step_s
        if r.bounced:
            bounces += 1
            assert r.bounce_noise is not None
            P = P + r.bounce_noise
            if bounces > max_bounces or x[5] < 0.5:
                break  # dead ball: it rolls or will bounce again long before any stroke
        traj.append((t, float(x[0]), float(x[1]), float(x[2])))
    return Crossing(False, t, x[:3].copy(), x[3:6].copy(), np.zeros((3, 3)), bounces, traj)


def flow(x: F64, dt: float, model: BallModel, max_step_s: float = 0.02) -> F64:
    """The mean alone over ``dt`` (for sigma-point filters and tests)."""
    if dt <= 0.0:
        return x.copy()
    n = max(1, math.ceil(dt / max_step_s - 1e-9))
    h = dt / n
    for _ in range(n):
        x = step(x, h, model, with_jacobian=False).x
    return x


def rk4_only(x: F64, h: float, model: BallModel) -> F64:
    return rk4(x, h, model, with_jacobian=False)[0]
