"""The extended Kalman filter as pure functions: predict, update, and the rollout to a plane.

Nothing here keeps state: :mod:`esther_fusion.tracker` wraps these functions with the track's
bookkeeping.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numba import njit

from esther_fusion.dynamics import F64, N_STATE, BallModel, deriv, process_noise, propagate, rk4, step

_NO_CROSS = np.zeros((N_STATE, 0))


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
    c = _NO_CROSS if cross is None else np.ascontiguousarray(cross, dtype=np.float64)
    x = np.ascontiguousarray(x, dtype=np.float64)
    P = np.ascontiguousarray(P, dtype=np.float64)
    bounces = done = 0
    while True:
        x, P, c, k = propagate(x, P, c, h, n - done, model.params, noise.accel_psd, noise.spin_psd)
        done += k
        if done >= n:
            return Gaussian(x, P), bounces, (None if cross is None else c)
        r = step(x, h, model)  # the step that bounces: its time, restitution and friction
        assert r.J is not None and r.bounce_noise is not None
        x = r.x
        P = r.J @ P @ r.J.T + process_noise(h, noise.accel_psd, noise.spin_psd) + r.bounce_noise
        P = 0.5 * (P + P.T)
        if cross is not None:
            c = r.J @ c
        bounces += 1
        done += 1


@dataclass(frozen=True)
class UpdateResult:
    g: Gaussian
    nis: float  # normalised innovation squared (chi-square, 3 dof)
    accepted: bool


@njit(cache=True)
def inv3_ok(S: F64) -> tuple[F64, bool]:
    """:func:`inv3` for compiled callers: (the inverse, False if singular)."""
    a, b, c, d, e, f = S[0, 0], S[0, 1], S[0, 2], S[1, 1], S[1, 2], S[2, 2]
    A, B, C = d * f - e * e, c * e - b * f, b * e - c * d
    det = a * A + b * B + c * C
    out = np.empty((3, 3))
    if not det > 1e-300:
        return out, False
    D, E, F = a * f - c * c, b * c - a * e, a * d - b * b
    out[0, 0], out[0, 1], out[0, 2] = A / det, B / det, C / det
    out[1, 0], out[1, 1], out[1, 2] = B / det, D / det, E / det
    out[2, 0], out[2, 1], out[2, 2] = C / det, E / det, F / det
    return out, True


def inv3(S: F64) -> F64 | None:
    """Inverse of a symmetric 3x3 matrix by cofactors (None if singular); numpy's costs 10x more."""
    Si, ok = inv3_ok(np.asarray(S, dtype=np.float64))
    return Si if ok else None


@njit(cache=True)
def _update(x: F64, P: F64, z: F64, R: F64, gate_nis: float) -> tuple[F64, F64, float, bool]:
    y = z - x[:3]
    Si, ok = inv3_ok(P[:3, :3] + R)
    if not ok:
        return x, P, math.inf, False
    nis = float(y @ (Si @ y))
    if not nis <= gate_nis:
        return x, P, nis, False
    PHt = np.ascontiguousarray(P[:, :3])
    K = PHt @ Si
    Pn = P - K @ PHt.T  # (I - K H) P, symmetrised; S is well conditioned (R >= 1e-8 m^2)
    return x + K @ y, 0.5 * (Pn + Pn.T), nis, True


def update(g: Gaussian, z: F64, R: F64, gate_nis: float) -> UpdateResult:
    """Fuse one position fix with covariance R, unless its NIS exceeds ``gate_nis``."""
    x, P, nis, ok = _update(np.ascontiguousarray(g.x, dtype=np.float64), np.ascontiguousarray(g.P, dtype=np.float64),
                            np.ascontiguousarray(z, dtype=np.float64), np.ascontiguousarray(R, dtype=np.float64),
                            gate_nis)
    return UpdateResult(Gaussian(x, P) if ok else g, nis, ok)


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
