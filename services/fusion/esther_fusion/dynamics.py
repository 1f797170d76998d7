"""The estimator's ball model: continuous-time flight with drag and lift, and the bounce.

State ``x`` (9): position p (m), velocity v (m/s), spin w (rad/s), world frame.

    dp/dt = v
    dv/dt = g - k_drag |v| v + k_lift (w x v)
    dw/dt = 0

Drag is ``-k_drag |v| v``: each component opposes the motion. Lift is the Magnus force with a
constant lift slope (C_L proportional to the spin parameter), so ``w`` is an *effective* spin: the
one that explains the observed curvature. The bounce (ball centre reaching ``radius`` above the
ground while falling) is an instantaneous map with uncertain restitution and friction; the
Jacobians through it carry the saltation term for the state-dependent bounce time.

Propagation is classical RK4 with its exact discrete Jacobian (the chain rule through the four
stages), so that the covariance and the mean move with the same map.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

F64 = NDArray[np.float64]
N_STATE = 9
I9 = np.eye(N_STATE)

# Air density 1.21 kg/m^3, ball radius 0.0335 m, mass 0.0575 kg (REFERENCE.md).
_RHO = 1.21
_R = 0.0335
_M = 0.0575
_AREA = np.pi * _R * _R


@dataclass(frozen=True)
class BallModel:
    """Physical parameters of the estimator's model (not the simulator's: they need not agree)."""

    gravity: float = 9.81
    # 0.5 rho A C_d / m with C_d 0.507 (Cross & Lindsey free-flight value), 1/m.
    k_drag: float = 0.5 * _RHO * _AREA * 0.507 / _M
    # 0.5 rho A r (C_L/S) / m with C_L/S ~ 1/(1+2S) ~ 0.6 at S ~ 0.3, dimensionless per rad.
    k_lift: float = 0.5 * _RHO * _AREA * _R * 0.6 / _M
    radius: float = _R
    # Bounce: v_z+ = -e v_z-; v_t+ = a v_t- + b r (w x n)_t; spin leaves rolling with v_t+.
    # e: ITF drop test 0.73-0.76, lower at court speeds; a, b: the rolling-exit values of a
    # hollow sphere (1/(1+2/3), (2/3)/(1+2/3)); the stds cover ESTHER's fitted multipliers.
    restitution: float = 0.72
    restitution_std: float = 0.05
    friction_a: float = 0.60
    friction_a_std: float = 0.08
    friction_b: float = 0.40
    friction_b_std: float = 0.15
    spin_after_bounce_std: float = 40.0  # rad/s: the exit spin is rolling only approximately

    @property
    def ground_z(self) -> float:
        return self.radius

    def bounce_param_cov(self) -> F64:
        return np.diag([self.restitution_std**2, self.friction_a_std**2, self.friction_b_std**2])


def _f(x: list[float], m: BallModel) -> list[float]:
    """dx/dt on plain floats (numpy's per-call overhead would dominate a 9-vector)."""
    _, _, _, vx, vy, vz, wx, wy, wz = x
    kd = m.k_drag * math.sqrt(vx * vx + vy * vy + vz * vz)
    kl = m.k_lift
    return [
        vx, vy, vz,
        -kd * vx + kl * (wy * vz - wz * vy),
        -kd * vy + kl * (wz * vx - wx * vz),
        -m.gravity - kd * vz + kl * (wx * vy - wy * vx),
        0.0, 0.0, 0.0,
    ]


def deriv(x: F64, m: BallModel) -> F64:
    """dx/dt."""
    return np.array(_f(x.tolist(), m))


_A0 = np.zeros((N_STATE, N_STATE))
_A0[0, 3] = _A0[1, 4] = _A0[2, 5] = 1.0


def _jac(x: list[float], m: BallModel) -> F64:
    _, _, _, vx, vy, vz, wx, wy, wz = x
    s = math.sqrt(vx * vx + vy * vy + vz * vz)
    k, kl = m.k_drag, m.k_lift
    # d(-k |v| v)/dv = -k (|v| I + v v^T / |v|); d(w x v)/dv = [w]x; d(w x v)/dw = -[v]x
    q = k / s if s > 1e-9 else 0.0
    ks = k * s
    A = _A0.copy()
    A[3:6, 3:9] = [
        [-ks - q * vx * vx, -q * vx * vy - kl * wz, -q * vx * vz + kl * wy, 0.0, kl * vz, -kl * vy],
        [-q * vy * vx + kl * wz, -ks - q * vy * vy, -q * vy * vz - kl * wx, -kl * vz, 0.0, kl * vx],
        [-q * vz * vx - kl * wy, -q * vz * vy + kl * wx, -ks - q * vz * vz, kl * vy, -kl * vx, 0.0],
    ]
    return A


def jacobian(x: F64, m: BallModel) -> F64:
    """A = d(dx/dt)/dx."""
    return _jac(x.tolist(), m)


def _axpy(a: float, d: list[float], x: list[float]) -> list[float]:
    return [xi + a * di for xi, di in zip(x, d, strict=True)]


def rk4(x: F64, h: float, m: BallModel, with_jacobian: bool = True) -> tuple[F64, F64 | None]:
    """One RK4 step of length ``h`` (no bounce): the new state and d(new state)/d(x).

    The Jacobian is the Taylor series of exp(h A) to third order with A at the step's midpoint
    (the flow's own Jacobian to O(h^4); ``h |A|`` is below 0.01 for every step the filter takes).
    """
    xl = x.tolist()
    k1 = _f(xl, m)
    k2 = _f(_axpy(0.5 * h, k1, xl), m)
    x3l = _axpy(0.5 * h, k2, xl)
    k3 = _f(x3l, m)
    k4 = _f(_axpy(h, k3, xl), m)
    c = h / 6.0
    x1 = np.array([xi + c * (a + 2.0 * b + 2.0 * cc + d) for xi, a, b, cc, d in zip(xl, k1, k2, k3, k4, strict=True)])
    if not with_jacobian:
        return x1, None
    hA = h * _jac(x3l, m)
    return x1, I9 + hA + (hA @ (0.5 * I9 + hA / 6.0)) @ hA


def bounce_map(x: F64, m: BallModel, params: F64 | None = None) -> tuple[F64, F64, F64]:
    """The state just after a bounce, its Jacobian G = dg/dx and Gp = dg/d(e, a, b)."""
    e, a, b = (m.restitution, m.friction_a, m.friction_b) if params is None else params
    r = m.radius
    vx, vy, vz = x[3], x[4], x[5]
    wx, wy, _ = x[6], x[7], x[8]
    # (w x n) with n = +z: (wy, -wx, 0); rolling without slip: v_t = r (w x n)_t.
    ux, uy = r * wy, -r * wx
    y = x.copy()
    y[2] = m.ground_z
    y[3] = a * vx + b * ux
    y[4] = a * vy + b * uy
    y[5] = -e * vz
    y[6] = -y[4] / r
    y[7] = y[3] / r
    G = np.eye(N_STATE)
    G[3, 3] = a
    G[3, 7] = b * r
    G[4, 4] = a
    G[4, 6] = -b * r
    G[5, 5] = -e
    G[6, :] = -G[4, :] / r
    G[7, :] = G[3, :] / r
    Gp = np.zeros((N_STATE, 3))
    Gp[5, 0] = -vz
    Gp[3, 1], Gp[3, 2] = vx, ux
    Gp[4, 1], Gp[4, 2] = vy, uy
    Gp[6, :] = -Gp[4, :] / r
    Gp[7, :] = Gp[3, :] / r
    return y, G, Gp


def saltation(x_minus: F64, x_plus: F64, G: F64, m: BallModel) -> F64:
    """Jacobian across the bounce including the shift of its time: G + (f+ - G f-) c^T / (c f-)."""
    f_minus = deriv(x_minus, m)
    f_plus = deriv(x_plus, m)
    S = G.copy()
    S[:, 2] += (f_plus - G @ f_minus) / f_minus[2]  # c = e_z: the event is z - radius = 0
    return S


def _hermite_root(y0: float, d0: float, y1: float, d1: float, h: float) -> float:
    """First root in (0, h] of the cubic Hermite through (0, y0, d0) and (h, y1, d1); y0 > 0 >= y1."""
    lo, hi = 0.0, h

    def val(t: float) -> float:
        s = t / h
        h00 = 2 * s**3 - 3 * s**2 + 1
        h10 = s**3 - 2 * s**2 + s
        h01 = -2 * s**3 + 3 * s**2
        h11 = s**3 - s**2
        return h00 * y0 + h10 * h * d0 + h01 * y1 + h11 * h * d1

    for _ in range(40):
        mid = 0.5 * (lo + hi)
        if val(mid) > 0.0:
            lo = mid
        else:
            hi = mid
    return 0.5 * (lo + hi)


@dataclass
class StepResult:
    x: F64
    J: F64 | None  # d x / d x0 (with the saltation term if it bounced)
    bounced: bool
    t_bounce: float  # offset of the bounce in the step (nan if none)
    bounce_noise: F64 | None  # covariance added by the uncertain bounce parameters, at the step's end


def step(x: F64, h: float, m: BallModel, with_jacobian: bool = True) -> StepResult:
    """Advance ``h`` seconds, bouncing if the ball centre reaches ``radius`` while falling."""
    x1, J = rk4(x, h, m, with_jacobian)
    z0 = x[2] - m.ground_z
    z1 = x1[2] - m.ground_z
    if not (z1 < 0.0 and x1[5] < 0.0 and z0 >= 0.0):
        return StepResult(x1, J, False, float("nan"), None)
    tau = _hermite_root(z0, x[5], z1, x1[5], h)
    xa, Ja = rk4(x, tau, m, with_jacobian)
    if xa[5] < 0.0:  # land exactly on the surface (first order in the tiny residual)
        dt = -(xa[2] - m.ground_z) / xa[5]
        xa = xa + deriv(xa, m) * dt
        tau += dt
    xb, G, Gp = bounce_map(xa, m)
    xc, Jb = rk4(xb, max(h - tau, 0.0), m, with_jacobian)
    if not with_jacobian:
        return StepResult(xc, None, True, tau, None)
    assert Ja is not None and Jb is not None
    S = saltation(xa, xb, G, m) if abs(xa[5]) > 1e-6 else G
    Jp = Jb @ Gp
    noise = Jp @ m.bounce_param_cov() @ Jp.T
    sw = np.zeros((N_STATE, N_STATE))
    sw[6, 6] = sw[7, 7] = m.spin_after_bounce_std**2
    noise += Jb @ sw @ Jb.T
    return StepResult(xc, Jb @ S @ Ja, True, tau, noise)


def process_noise(h: float, accel_psd: float, spin_psd: float) -> F64:
    """Q of white acceleration noise (m^2/s^3) on v and random-walk spin ((rad/s)^2/s) over ``h``."""
    a, b, c, d = accel_psd * h**3 / 3.0, accel_psd * h * h / 2.0, accel_psd * h, spin_psd * h
    return np.array([
        [a, 0, 0, b, 0, 0, 0, 0, 0],
        [0, a, 0, 0, b, 0, 0, 0, 0],
        [0, 0, a, 0, 0, b, 0, 0, 0],
        [b, 0, 0, c, 0, 0, 0, 0, 0],
        [0, b, 0, 0, c, 0, 0, 0, 0],
        [0, 0, b, 0, 0, c, 0, 0, 0],
        [0, 0, 0, 0, 0, 0, d, 0, 0],
        [0, 0, 0, 0, 0, 0, 0, d, 0],
        [0, 0, 0, 0, 0, 0, 0, 0, d],
    ], dtype=float)
