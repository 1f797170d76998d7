"""The estimator's ball model: continuous-time flight with drag and lift, and the bounce.

State ``x`` (9): position p (m), velocity v (m/s), spin w (rad/s), world frame.

    dp/dt = v
    dv/dt = g - k_drag |v| v + k_lift / (1 + 2 S) (w x v),   S = r |w| / |v|
    dw/dt = 0

Drag is ``-k_drag |v| v``: each component opposes the motion. Lift is the Magnus force with
C_L = S / (1 + 2 S) (REFERENCE.md) along w x v, so ``w`` is the spin that explains the observed
curvature. The bounce (ball centre reaching ``radius`` above the
ground while falling) is an instantaneous map with uncertain restitution and friction; the
Jacobians through it carry the saltation term for the state-dependent bounce time.

Propagation is the explicit midpoint rule for the filter's short steps and classical RK4 for longer
ones, each with the Jacobian of its own map, so that the covariance and the mean move together. The
flight's vector field, its Jacobian and the steps are compiled with numba (``cache=True``: once per
machine): in plain Python each costs a microsecond per numpy call, and the filter takes ~150 steps
a second per rig pool, with a rewind for every late fix.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property

import numpy as np
from numba import njit
from numpy.typing import NDArray

F64 = NDArray[np.float64]
N_STATE = 9
MIDPOINT_MAX_S = 0.01  # steps up to this use the explicit midpoint rule, longer ones RK4

# Air density 1.225 kg/m^3 (sea-level standard), ball radius 0.0335 m, mass 0.0575 kg (REFERENCE.md).
_RHO = 1.225
_R = 0.0335
_M = 0.0575
_AREA = np.pi * _R * _R


@dataclass(frozen=True)
class BallModel:
    """Physical parameters of the estimator's model (not the simulator's: they need not agree)."""

    gravity: float = 9.81
    # 0.5 rho A C_d / m with C_d 0.507 (Cross & Lindsey free-flight value), 1/m.
    k_drag: float = 0.5 * _RHO * _AREA * 0.507 / _M
    # 0.5 rho A r / m: the lift is k_lift (C_L/S) (w x v) with C_L = S / (1 + 2 S), S = r|w|/|v|.
    k_lift: float = 0.5 * _RHO * _AREA * _R / _M
    radius: float = _R
    # Bounce (Cross 2002/2005): v_z+ = -e v_z-; friction (coefficient mu, at most mu times the
    # normal impulse) acts against the contact point's slip c = v_t + w x (0, 0, -r); a ball whose
    # slip friction could stop grips, losing ``grip_share`` of c from v_t. e 0.71 and mu 0.18:
    # ESTHER's indoor-court multipliers (vertical 0.71, along 0.49-0.54 at a steep 58 deg landing).
    restitution: float = 0.71
    restitution_std: float = 0.04
    friction: float = 0.18
    friction_std: float = 0.06
    grip_share: float = 0.55  # alpha (1 + e_t) / (1 + alpha): rolling exit 0.35, springy grip 0.5-0.65
    grip_share_std: float = 0.12
    inertia_factor: float = 0.55  # I = alpha m r^2, a thick rubber shell (Cross)
    spin_after_bounce_std: float = 20.0  # rad/s: what the impulse model misses

    @property
    def ground_z(self) -> float:
        return self.radius

    @cached_property
    def params(self) -> F64:
        """(gravity, k_drag, k_lift, radius): the flight's parameters as the compiled steps take them."""
        return np.array([self.gravity, self.k_drag, self.k_lift, self.radius])

    def bounce_param_cov(self) -> F64:
        return np.diag([self.restitution_std**2, self.friction_std**2, self.grip_share_std**2])


@njit(cache=True)
def _lift_factor(s: float, w: float, r: float) -> float:
    """C_L / S = 1 / (1 + 2 S) with S = r |w| / |v|, written as |v| / (|v| + 2 r |w|)."""
    return s / (s + 2.0 * r * w) if s > 1e-9 else 0.0


@njit(cache=True)
def _f(x: F64, p: F64) -> F64:
    """dx/dt; ``p`` is :attr:`BallModel.params` (gravity, k_drag, k_lift, radius)."""
    vx, vy, vz, wx, wy, wz = x[3], x[4], x[5], x[6], x[7], x[8]
    s = math.sqrt(vx * vx + vy * vy + vz * vz)
    kd = p[1] * s
    kl = p[2] * _lift_factor(s, math.sqrt(wx * wx + wy * wy + wz * wz), p[3])
    out = np.zeros(N_STATE)
    out[0], out[1], out[2] = vx, vy, vz
    out[3] = -kd * vx + kl * (wy * vz - wz * vy)
    out[4] = -kd * vy + kl * (wz * vx - wx * vz)
    out[5] = -p[0] - kd * vz + kl * (wx * vy - wy * vx)
    return out


def deriv(x: F64, m: BallModel) -> F64:
    """dx/dt."""
    return _f(np.asarray(x, dtype=np.float64), m.params)


@njit(cache=True)
def _jac(x: F64, p: F64) -> F64:
    vx, vy, vz, wx, wy, wz = x[3], x[4], x[5], x[6], x[7], x[8]
    s = math.sqrt(vx * vx + vy * vy + vz * vz)
    w = math.sqrt(wx * wx + wy * wy + wz * wz)
    r = p[3]
    k, kl = p[1], p[2] * _lift_factor(s, w, r)
    # d(-k |v| v)/dv = -k (|v| I + v v^T / |v|); d(w x v)/dv = [w]x; d(w x v)/dw = -[v]x
    q = k / s if s > 1e-9 else 0.0
    ks = k * s
    # and the lift factor's own dependence: d(k_l f)/dv = gv v, d(k_l f)/dw = gw w, times (w x v)
    cx, cy, cz = wy * vz - wz * vy, wz * vx - wx * vz, wx * vy - wy * vx
    if s > 1e-9 and w > 1e-9:
        d = (s + 2.0 * r * w) ** 2
        gv = p[2] * 2.0 * r * w / (d * s)
        gw = -p[2] * 2.0 * r * s / (d * w)
    else:
        gv = gw = 0.0
    ax, ay, az = gv * cx, gv * cy, gv * cz
    bx, by, bz = gw * cx, gw * cy, gw * cz
    A = np.zeros((N_STATE, N_STATE))
    A[0, 3] = A[1, 4] = A[2, 5] = 1.0
    A[3, 3] = -ks - q * vx * vx + ax * vx
    A[3, 4] = -q * vx * vy - kl * wz + ax * vy
    A[3, 5] = -q * vx * vz + kl * wy + ax * vz
    A[3, 6], A[3, 7], A[3, 8] = bx * wx, kl * vz + bx * wy, -kl * vy + bx * wz
    A[4, 3] = -q * vy * vx + kl * wz + ay * vx
    A[4, 4] = -ks - q * vy * vy + ay * vy
    A[4, 5] = -q * vy * vz - kl * wx + ay * vz
    A[4, 6], A[4, 7], A[4, 8] = -kl * vz + by * wx, by * wy, kl * vx + by * wz
    A[5, 3] = -q * vz * vx - kl * wy + az * vx
    A[5, 4] = -q * vz * vy + kl * wx + az * vy
    A[5, 5] = -ks - q * vz * vz + az * vz
    A[5, 6], A[5, 7], A[5, 8] = kl * vy + bz * wx, -kl * vx + bz * wy, bz * wz
    return A


def jacobian(x: F64, m: BallModel) -> F64:
    """A = d(dx/dt)/dx."""
    return _jac(np.asarray(x, dtype=np.float64), m.params)


@njit(cache=True)
def _midpoint(x: F64, h: float, p: F64, with_jacobian: bool) -> tuple[F64, F64]:
    xm = x + 0.5 * h * _f(x, p)
    x1 = x + h * _f(xm, p)
    if not with_jacobian:
        return x1, np.zeros((0, 0))
    hA = h * _jac(xm, p)
    return x1, np.eye(N_STATE) + hA + 0.5 * (hA @ hA)


@njit(cache=True)
def _rk4(x: F64, h: float, p: F64, with_jacobian: bool) -> tuple[F64, F64]:
    k1 = _f(x, p)
    k2 = _f(x + 0.5 * h * k1, p)
    x3 = x + 0.5 * h * k2
    k3 = _f(x3, p)
    k4 = _f(x + h * k3, p)
    x1 = x + (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
    if not with_jacobian:
        return x1, np.zeros((0, 0))
    hA = h * _jac(x3, p)
    eye = np.eye(N_STATE)
    if h <= 0.01:  # the third-order term is below 1e-9 here: one product instead of two
        return x1, eye + hA + 0.5 * (hA @ hA)
    return x1, eye + hA + (hA @ (0.5 * eye + hA / 6.0)) @ hA


@njit(cache=True)
def _advance(x: F64, h: float, p: F64, with_jacobian: bool) -> tuple[F64, F64]:
    """The explicit midpoint rule for steps up to ``MIDPOINT_MAX_S``, RK4 beyond."""
    if h <= MIDPOINT_MAX_S:
        return _midpoint(x, h, p, with_jacobian)
    return _rk4(x, h, p, with_jacobian)


def midpoint(x: F64, h: float, m: BallModel, with_jacobian: bool = True) -> tuple[F64, F64 | None]:
    """One explicit-midpoint step and its Jacobian, for the filter's short steps (<= 10 ms).

    Its local error, h^3 times the ball's jerk (~2 m/s^3) over 6, is ~1e-7 m at 7 ms: a thousand
    times below any rig's noise, for half the cost of RK4.
    """
    x1, J = _midpoint(np.asarray(x, dtype=np.float64), h, m.params, with_jacobian)
    return x1, (J if with_jacobian else None)


def rk4(x: F64, h: float, m: BallModel, with_jacobian: bool = True) -> tuple[F64, F64 | None]:
    """One RK4 step of length ``h`` (no bounce): the new state and d(new state)/d(x).

    The Jacobian is the Taylor series of exp(h A) with A at the step's midpoint, to third order
    (second for steps of 10 ms or less, where the next term is below 1e-9).
    """
    x1, J = _rk4(np.asarray(x, dtype=np.float64), h, m.params, with_jacobian)
    return x1, (J if with_jacobian else None)


@njit(cache=True)
def _lands(x: F64, x1: F64, ground_z: float) -> bool:
    """Whether a step from ``x`` to ``x1`` bounces (see :func:`step`)."""
    z0 = x[2] - ground_z
    return (z0 < 0.0 and x[5] < 0.0) or (x1[2] - ground_z < 0.0 and x1[5] < 0.0 and z0 >= 0.0)


@njit(cache=True)
def propagate(  # noqa: PLR0917 (numba takes no keyword-only parameters)
        x: F64, P: F64, cross: F64, h: float, n: int, p: F64, accel_psd: float, spin_psd: float,
) -> tuple[F64, F64, F64, int]:
    """Up to ``n`` steps of ``h`` of the mean, its covariance (with white acceleration noise and a
    random walk of the spin, as :func:`process_noise`) and ``cross`` (moved by the Jacobians alone),
    stopping before the first step that bounces: returns the state after the steps done (the
    covariance symmetrised) and their number. The bounce itself is left to :func:`step`, which
    finds its time and its uncertain restitution and friction."""
    qa, qb, qc = accel_psd * h**3 / 3.0, accel_psd * h * h / 2.0, accel_psd * h
    qd = spin_psd * h
    Pf = P.copy()
    done = n
    for k in range(n):
        x1, J = _advance(x, h, p, True)
        if _lands(x, x1, p[3]):  # the ground is at the ball's radius
            done = k
            break
        x = x1
        Pf = J @ Pf @ J.T
        for i in range(3):
            Pf[i, i] += qa
            Pf[i + 3, i + 3] += qc
            Pf[i + 6, i + 6] += qd
            Pf[i, i + 3] += qb
            Pf[i + 3, i] += qb
        if cross.shape[1] > 0:
            cross = J @ cross
    return x, 0.5 * (Pf + Pf.T), cross, done


def _bounce_out(x: list[float], p: tuple[float, float, float], m: BallModel) -> list[float]:
    e, mu, k = p
    r, alpha = m.radius, m.inertia_factor
    _, _, _, vx, vy, vz, wx, wy, wz = x
    vn = -vz if vz < 0.0 else 0.0
    cx, cy = vx - r * wy, vy + r * wx
    c = math.hypot(cx, cy)
    slide = mu * (1.0 + e) * vn
    if c * k <= slide:  # grips: loses a share of the slip
        dvx, dvy = -k * cx, -k * cy
    elif c > 1e-12:  # slides throughout
        dvx, dvy = -slide * cx / c, -slide * cy / c
    else:
        dvx = dvy = 0.0
    # The friction impulse at the contact point (0, 0, -r) spins the ball.
    ar = alpha * r
    return [x[0], x[1], m.ground_z, vx + dvx, vy + dvy, e * vn, wx + dvy / ar, wy - dvx / ar, wz]


def bounce_map(x: F64, m: BallModel, params: F64 | None = None,
               with_jacobian: bool = True) -> tuple[F64, F64, F64]:
    """The state just after a bounce, G = dg/dx and Gp = dg/d(e, mu, grip_share).

    The Jacobians are central differences of the impulse model (two dozen evaluations of a few
    floating-point lines, once per bounce): accurate to ~1e-8 away from the slide/grip switch.
    """
    p0 = (m.restitution, m.friction, m.grip_share) if params is None else (
        float(params[0]), float(params[1]), float(params[2]))
    xl = x.tolist()
    y = np.array(_bounce_out(xl, p0, m))
    G = np.eye(N_STATE)
    Gp = np.zeros((N_STATE, 3))
    if not with_jacobian:
        return y, G, Gp
    for i in range(N_STATE):
        h = 1e-6 * max(1.0, abs(xl[i]))
        xp, xm = list(xl), list(xl)
        xp[i] += h
        xm[i] -= h
        G[:, i] = (np.array(_bounce_out(xp, p0, m)) - np.array(_bounce_out(xm, p0, m))) / (2 * h)
    for j in range(3):
        pp, pm = list(p0), list(p0)
        pp[j] += 1e-6
        pm[j] -= 1e-6
        hi = _bounce_out(xl, (pp[0], pp[1], pp[2]), m)
        lo = _bounce_out(xl, (pm[0], pm[1], pm[2]), m)
        Gp[:, j] = (np.array(hi) - np.array(lo)) / 2e-6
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


def to_ground(x: F64, m: BallModel, max_s: float, h: float = 0.005) -> tuple[float, F64] | None:
    """Time and state (just before the impact) at which the mean flight from ``x`` lands, within ``max_s``."""
    t = 0.0
    gz = m.ground_z
    while t < max_s:
        x1, _ = midpoint(x, h, m, with_jacobian=False)
        if x1[2] - gz < 0.0 and x1[5] < 0.0 and x[2] - gz >= 0.0:
            tau = _hermite_root(x[2] - gz, x[5], x1[2] - gz, x1[5], h)
            xa, _ = midpoint(x, tau, m, with_jacobian=False)
            return t + tau, xa
        x, t = x1, t + h
    return None


@dataclass
class StepResult:
    x: F64
    J: F64 | None  # d x / d x0 (with the saltation term if it bounced)
    bounced: bool
    t_bounce: float  # offset of the bounce in the step (nan if none)
    bounce_noise: F64 | None  # covariance added by the uncertain bounce parameters, at the step's end


def step(x: F64, h: float, m: BallModel, with_jacobian: bool = True) -> StepResult:
    """Advance ``h`` seconds, bouncing if the ball centre reaches ``radius`` while falling."""
    x = np.asarray(x, dtype=np.float64)
    p = m.params
    x1, J = _advance(x, h, p, with_jacobian)
    # Also a bounce: already under the contact height and falling. A fix near the floor pulled the
    # estimate there (its noise is centimetres), so the ball has landed: it bounces now, not never.
    if not _lands(x, x1, m.ground_z):
        return StepResult(x1, J if with_jacobian else None, False, float("nan"), None)
    z0 = x[2] - m.ground_z
    if z0 < 0.0 and x[5] < 0.0:
        tau = 0.0
        xa, Ja = x.copy(), np.eye(N_STATE)
    else:
        tau = _hermite_root(z0, x[5], x1[2] - m.ground_z, x1[5], h)
        xa, Ja = _advance(x, tau, p, with_jacobian)
    if xa[5] < 0.0:  # land exactly on the surface (first order in the residual; back in time if landed)
        dt = -(xa[2] - m.ground_z) / xa[5]
        xa = xa + deriv(xa, m) * dt
        tau += dt
    xb, G, Gp = bounce_map(xa, m, with_jacobian=with_jacobian)
    rest = max(h - tau, 0.0)
    xc, Jb = _advance(xb, rest, p, with_jacobian)
    if not with_jacobian:
        return StepResult(xc, None, True, tau, None)
    S = saltation(xa, xb, G, m) if abs(xa[5]) > 1e-6 else G
    Jp = Jb @ Gp
    noise = Jp @ m.bounce_param_cov() @ Jp.T
    sw = np.zeros((N_STATE, N_STATE))
    sw[6, 6] = sw[7, 7] = sw[8, 8] = m.spin_after_bounce_std**2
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
