"""A reference ball flight for the fusion's tests, written independently of the estimator.

Its physics differs on purpose (drag coefficient, lift law C_L = S / (1 + 2 S), a sliding /
gripping bounce): the filter must cope with a model that is not its own.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

R_BALL = 0.0335
MASS = 0.0575
RHO = 1.21
AREA = math.pi * R_BALL**2


@dataclass(frozen=True)
class Truth:
    t: np.ndarray  # (n,)
    p: np.ndarray  # (n, 3)
    v: np.ndarray  # (n, 3)
    bounce_t: list[float]


def _acc(v: list[float], w: list[float], cd: float) -> list[float]:
    vx, vy, vz = v
    wx, wy, wz = w
    s = math.sqrt(vx * vx + vy * vy + vz * vz)
    kd = 0.5 * RHO * AREA * cd * s / MASS
    a = [-kd * vx, -kd * vy, -9.81 - kd * vz]
    wn = math.sqrt(wx * wx + wy * wy + wz * wz)
    if wn > 1e-9 and s > 1e-9:
        S = R_BALL * wn / s
        # F = 0.5 rho A C_L |v|^2 (w_hat x v_hat), C_L = S / (1 + 2 S)
        k = 0.5 * RHO * AREA * (S / (1.0 + 2.0 * S)) * s / (wn * MASS)
        a[0] += k * (wy * vz - wz * vy)
        a[1] += k * (wz * vx - wx * vz)
        a[2] += k * (wx * vy - wy * vx)
    return a


def fly(p0, v0, w0, *, t0: float = 0.0, duration: float = 2.5, dt: float = 2e-4, cd: float = 0.53,
        e: float = 0.75, mu: float = 0.6) -> Truth:
    """Semi-implicit Euler at 0.2 ms; a bounce with Coulomb friction that stops at rolling."""
    p = [float(a) for a in p0]
    v = [float(a) for a in v0]
    w = [float(a) for a in w0]
    n = round(duration / dt)
    ts, ps, vs, bounces = [t0], [list(p)], [list(v)], []
    for k in range(n):
        a = _acc(v, w, cd)
        v = [v[i] + a[i] * dt for i in range(3)]
        p = [p[i] + v[i] * dt for i in range(3)]
        if p[2] < R_BALL and v[2] < 0.0:
            bounces.append(t0 + (k + 1) * dt)
            p[2] = R_BALL
            vz = -e * v[2]
            # contact-point slip (v - r (w x z)) and friction impulse, capped where rolling starts
            slip = [v[0] - R_BALL * w[1], v[1] + R_BALL * w[0]]
            sn = math.hypot(slip[0], slip[1])
            j = min(mu * (1.0 + e) * abs(v[2]), sn / (1.0 + 1.0 / (2.0 / 3.0)))
            if sn > 1e-9:
                d = (slip[0] / sn, slip[1] / sn)
                v[0] -= j * d[0]
                v[1] -= j * d[1]
                dw = j / ((2.0 / 3.0) * R_BALL)
                w[0] -= dw * d[1]
                w[1] += dw * d[0]
            v[2] = vz
        ts.append(t0 + (k + 1) * dt)
        ps.append(list(p))
        vs.append(list(v))
    return Truth(np.array(ts), np.array(ps), np.array(vs), bounces)


def sample(tr: Truth, t: float) -> np.ndarray:
    return np.array([np.interp(t, tr.t, tr.p[:, i]) for i in range(3)])


def crossing(tr: Truth, plane_x: float) -> tuple[float, np.ndarray]:
    """First time the truth crosses x = plane_x moving toward -x."""
    idx = np.nonzero((tr.p[:-1, 0] >= plane_x) & (tr.p[1:, 0] < plane_x))[0]
    if len(idx) == 0:
        raise ValueError("no crossing")
    i = int(idx[0])
    f = (tr.p[i, 0] - plane_x) / (tr.p[i, 0] - tr.p[i + 1, 0])
    return float(tr.t[i] + f * (tr.t[i + 1] - tr.t[i])), tr.p[i] + f * (tr.p[i + 1] - tr.p[i])
