"""Learning the court's bounce from the bounces the fusion itself tracks.

A court's bounce (restitution, friction, grip) is not known in advance to the precision the
stroke needs: a friction off by 0.06 moves the ball's speed after the bounce by ~0.6 m/s, i.e.
~60 ms at the hitting plane, and the stroke must start ~0.6 s before contact, usually before the
bounce. So the fusion measures every bounce it tracks and refines its bounce model from them.

Measuring one bounce: the flight's last estimate before the bounce is carried forward (the
estimator's own flight model) to the ground, the estimate after ``after_detections`` fixes past
the bounce is carried back to the same instant, and the parameters ``(e, mu, k)`` that best map
the first onto the second (velocities) are found by Gauss-Newton on the impulse model of
:mod:`esther_fusion.dynamics`, with the current belief as a weak prior. Only a parameter the
bounce is sensitive to is counted (a gripping bounce says nothing of the sliding friction).

Belief: per parameter, the configured value and standard deviation count as ``prior_weight``
bounces; each measurement adds one. The mean is the weighted mean; the standard deviation is the
weighted spread (measurement noise included, so it stays honest) times the uncertainty of the mean,
never below ``min_std``. A measurement more than ``outlier_sigma`` from the belief is counted and
ignored (a racket touch or a net cord near the bounce).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np

from esther_fusion.dynamics import F64, BallModel, bounce_map, midpoint, to_ground

PARAMS = ("restitution", "friction", "grip_share")
_BOUNDS = ((0.3, 0.98), (0.0, 1.5), (0.0, 1.0))


@dataclass(frozen=True)
class BounceLearnConfig:
    enabled: bool = True
    # Fixes after the bounce before it is measured: 30 (~0.2 s of six rigs; the plane is ~0.45 s after
    # the bounce). After 12 the estimate still leans on the model's own bounce: measured through it,
    # e drifted from 0.71 to 0.81 over five balls of one court-8m block and the next balls were
    # predicted 0.3 m high; after 30 the same balls measure 0.72.
    after_detections: int = 30
    # The configured model counts as this many bounces in a weighted median of it and the measured
    # ones: one odd bounce (a ball unlike the others, a fit gone wrong) does not move the model, three
    # that agree do. With a mean and weight 1, one bounce measured at e 0.90 moved e from 0.71 to
    # 0.81, and nine balls in a row were then predicted 0.3 m high.
    prior_weight: float = 2.0
    # Floors: the ball-to-ball spread a court never goes below (new vs worn balls, the court's patches).
    min_std: tuple[float, float, float] = (0.008, 0.015, 0.02)
    # Velocity noise of a measured bounce, m/s: the weight of the data against the prior in one fit.
    velocity_std_mps: float = 0.08
    # A parameter counts when it moves the outgoing velocity by at least this much per unit, m/s.
    min_sensitivity_mps: float = 0.5
    outlier_sigma: float = 4.0
    max_gap_s: float = 0.5  # from the last fix before the bounce to the bounce
    # The spin across the path, measured at each gripping bounce (the floor turns it into speed) and
    # learned as this session's population: a launcher's or a feeder's spin repeats ball to ball,
    # and before the bounce the lift barely tells it (C_L = S / (1 + 2 S) flattens out past S ~ 0.5).
    spin_learning: bool = True
    # Flights measured before the population is used: one. Its std is then the floor's times sqrt 2
    # (21 rad/s, against the start prior's 100), and the next flights are judged against it. Three
    # lost the lab launcher's second and third balls of every session (Table I, 100 trials: 94% ->
    # 98%; court-8m 97/90 -> 96/91 and lab-human 61/51 -> 63/53, i.e. unchanged).
    spin_min_flights: int = 1
    # The spread a population never goes below, rad/s: a launcher's own is ~2 rev/s (12.6 rad/s).
    spin_min_std_radps: float = 15.0


@dataclass
class ParamBelief:
    prior: float
    prior_std: float
    n: int = 0
    total: float = 0.0
    total_sq: float = 0.0

    values: list[float] = field(default_factory=list)

    def mean(self, w0: float) -> float:
        """The weighted median of the prior (weight ``w0``) and the measurements (one each)."""
        if not self.values:
            return self.prior
        pts = sorted([(self.prior, w0)] + [(v, 1.0) for v in self.values])
        half = 0.5 * (w0 + len(self.values))
        cum = 0.0
        for i, (v, w) in enumerate(pts):
            cum += w
            if cum > half + 1e-9:
                return v
            if abs(cum - half) <= 1e-9:
                return 0.5 * (v + pts[i + 1][0])
        return pts[-1][0]

    def std(self, w0: float, floor: float) -> float:
        m = self.mean(w0)
        # the prior's spread plus the measurements' own about the median (a prior the data outvote
        # no longer widens it; one odd measurement does, until others outvote it)
        ss = w0 * self.prior_std**2 + self.total_sq - 2.0 * m * self.total + self.n * m * m
        var = max(ss, 0.0) / (w0 + self.n)
        return max(math.sqrt(var * (1.0 + 1.0 / (w0 + self.n))), floor)

    def add(self, v: float) -> None:
        self.n += 1
        self.total += v
        self.total_sq += v * v
        self.values.append(v)


@dataclass
class BounceLearner:
    """The belief over the court's bounce parameters, and the model that carries it."""

    cfg: BounceLearnConfig
    base: BallModel
    beliefs: list[ParamBelief] = field(default_factory=list)
    measured: int = 0
    rejected: int = 0
    last: tuple[float, float, float] | None = None

    def __post_init__(self) -> None:
        if not self.beliefs:
            b = self.base
            self.beliefs = [ParamBelief(b.restitution, b.restitution_std), ParamBelief(b.friction, b.friction_std),
                            ParamBelief(b.grip_share, b.grip_share_std)]

    def means(self) -> F64:
        return np.array([p.mean(self.cfg.prior_weight) for p in self.beliefs])

    def stds(self) -> F64:
        return np.array([p.std(self.cfg.prior_weight, f) for p, f in zip(self.beliefs, self.cfg.min_std, strict=True)])

    def model(self) -> BallModel:
        """The estimator's model with the current belief."""
        (e, mu, k), (se, smu, sk) = self.means(), self.stds()
        return replace(self.base, restitution=float(e), restitution_std=float(se), friction=float(mu),
                       friction_std=float(smu), grip_share=float(k), grip_share_std=float(sk))

    def observe(self, t_pre: float, x_pre: F64, t_post: float, x_post: F64) -> bool:
        """One bounce, from the estimate before it and the estimate after it. True if it was counted."""
        b = self.base
        got = measure_bounce((t_pre, x_pre), (t_post, x_post), self.model(), self.cfg,
                             prior_std=(b.restitution_std, b.friction_std, b.grip_share_std))
        if got is None:
            self.rejected += 1
            return False
        p, informative = got
        mean, std = self.means(), self.stds()
        z = np.abs(p - mean) / std
        if np.any(informative & (z > self.cfg.outlier_sigma)) and self.measured >= 3:
            self.rejected += 1
            return False
        for i in np.nonzero(informative)[0]:
            self.beliefs[i].add(float(p[i]))
        self.measured += 1
        self.last = (float(p[0]), float(p[1]), float(p[2]))
        return True

    def short(self) -> str:
        """For the health summary (200 characters in all)."""
        (e, mu, k), (se, smu, sk) = self.means(), self.stds()
        return f"bounce e{e:.3f}/{se:.3f} mu{mu:.3f}/{smu:.3f} k{k:.2f}/{sk:.2f} n{self.measured}-{self.rejected}"

    def summary(self) -> str:
        (e, mu, k), (se, smu, sk) = self.means(), self.stds()
        return (f"bounce e {e:.3f}+-{se:.3f} mu {mu:.3f}+-{smu:.3f} grip {k:.3f}+-{sk:.3f} "
                f"from {self.measured} bounces ({self.rejected} rejected)")


@dataclass
class SpinBelief:
    """This session's spin across the path, from the bounces measured so far (rad/s, + topspin)."""

    prior_std: float
    min_flights: int
    min_std: float
    outlier_sigma: float
    values: list[float] = field(default_factory=list)
    rejected: int = 0

    def mean(self) -> float:
        return float(np.median(self.values)) if self.values else 0.0

    def std(self) -> float:
        if not self.values:
            return self.prior_std
        m = self.mean()
        mad = 1.4826 * float(np.median(np.abs(np.array(self.values) - m)))
        return max(mad, self.min_std) * math.sqrt(1.0 + 1.0 / len(self.values))

    def prior(self) -> tuple[float, float] | None:
        """(mean, std) once enough flights agree and the population is narrower than the start prior."""
        if len(self.values) < self.min_flights:
            return None
        sd = self.std()
        return (self.mean(), sd) if sd < self.prior_std else None

    def add(self, v: float) -> bool:
        if len(self.values) >= self.min_flights and abs(v - self.mean()) > self.outlier_sigma * self.std():
            self.rejected += 1
            return False
        self.values.append(v)
        return True

    def short(self) -> str:
        return f"spin {self.mean():.0f}/{self.std():.0f} n{len(self.values)}-{self.rejected}"


def across_axis(v: F64) -> F64:
    """The horizontal axis across the path (z x heading): positive spin about it is topspin."""
    n = math.hypot(float(v[0]), float(v[1]))
    if n < 1e-6:
        return np.array([0.0, 1.0, 0.0])
    return np.array([-float(v[1]) / n, float(v[0]) / n, 0.0])


def _bounce_ends(pre: tuple[float, F64], post: tuple[float, F64], model: BallModel,
                 cfg: BounceLearnConfig) -> tuple[F64, F64] | None:
    """The state just before the bounce (``pre`` carried forward) and the velocity just after it
    (``post`` carried back to the same instant), by the estimator's own flight model."""
    (t_pre, x_pre), (t_post, x_post) = pre, post
    got = to_ground(x_pre, model, max_s=cfg.max_gap_s)
    if got is None:
        return None
    tau, x_minus = got
    back = t_post - (t_pre + tau)
    if back <= 0.0:
        return None
    n = max(1, math.ceil(back / 0.005))
    x = np.asarray(x_post, dtype=float)
    for _ in range(n):
        x, _ = midpoint(x, -back / n, model, with_jacobian=False)
    return x_minus, x[3:6]


def measure_spin(pre: tuple[float, F64], post: tuple[float, F64], model: BallModel,
                 cfg: BounceLearnConfig, *, spin_std: float = 100.0, max_radps: float = 600.0) -> float | None:
    """The spin across the path at the bounce, from the flight before it and the flight after it.

    A gripping bounce removes a share of the contact point's slip, which the spin and the grip share
    set together: one bounce cannot tell them apart. So both are fitted, each held to its prior (the
    estimate's spin, ``spin_std`` its std along the axis; the model's grip share and its std), and
    share the difference by their uncertainties: a launcher's topspin the lift could not show (std
    ~90 rad/s) takes nearly all of it, a flat ball's spin on a court whose grip differs from the
    model's (std ~20 rad/s) little. A grid on the spin first (the impulse model switches between
    sliding and gripping along it), then Gauss-Newton on both. None if the bounce does not see the
    spin (it slid throughout: its fit leaves the spin's prior std nearly as it was) or the ends
    cannot be found.
    """
    ends = _bounce_ends(pre, post, model, cfg)
    if ends is None:
        return None
    x_minus, v_plus = ends
    a = across_axis(x_minus[3:6])
    # The rifle spin (about the heading) is set to zero, its prior: launchers and strokes barely make
    # it, and what an estimate holds of it comes from its start prior's axes (four noisy fixes, tens
    # of degrees off). Left in, its lateral slip read as a floor with little grip: the lab launcher's
    # 175 rad/s measured 240-300 with the grip share down to 0.25.
    h = np.array([a[1], -a[0], 0.0])
    x_minus = x_minus.copy()
    x_minus[6:9] -= float(h @ x_minus[6:9]) * h
    s0 = float(a @ x_minus[6:9])
    k0, sk = model.grip_share, max(model.grip_share_std, 1e-3)
    sv = cfg.velocity_std_mps
    base = np.array([model.restitution, model.friction, k0])

    def resid(sp: float, k: float) -> F64:
        x = x_minus.copy()
        x[6:9] += (sp - s0) * a
        p = base.copy()
        p[2] = min(max(k, 0.0), 1.0)
        y, _, _ = bounce_map(x, model, p, with_jacobian=False)
        return np.concatenate([(v_plus - y[3:6]) / sv, [(sp - s0) / spin_std, (k - k0) / sk]])

    def cost(sp: float, k: float) -> float:
        r = resid(sp, k)
        return float(r @ r)

    grid = np.linspace(-max_radps, max_radps, 121)
    sp = float(grid[int(np.argmin([cost(float(g), k0) for g in grid]))])
    k = k0
    H = np.eye(2)
    for _ in range(8):
        r = resid(sp, k)
        J = np.column_stack([(resid(sp + 1.0, k) - resid(sp - 1.0, k)) / 2.0,
                             (resid(sp, k + 1e-3) - resid(sp, k - 1e-3)) / 2e-3])
        H = J.T @ J
        try:
            d = -np.linalg.solve(H, J.T @ r)
        except np.linalg.LinAlgError:
            return None
        step = 1.0
        while step > 1e-3 and cost(sp + step * d[0], k + step * d[1]) > cost(sp, k):
            step *= 0.5
        sp, k = sp + step * float(d[0]), k + step * float(d[1])
        if abs(d[0]) < 0.01 and abs(d[1]) < 1e-5:
            break
    if not (math.isfinite(sp) and abs(sp) <= max_radps):
        return None
    try:
        post_std = math.sqrt(float(np.linalg.inv(H)[0, 0]))
    except (np.linalg.LinAlgError, ValueError):
        return None
    if post_std > 0.7 * spin_std:  # the bounce barely saw it
        return None
    return sp


def measure_bounce(pre: tuple[float, F64], post: tuple[float, F64], model: BallModel,
                   cfg: BounceLearnConfig, *, prior_std: tuple[float, float, float] | None = None,
                   ) -> tuple[F64, np.ndarray] | None:
    """The bounce parameters that map the flight before onto the flight after, and which are informative.

    ``model`` gives the starting point (its bounce parameters) and the flight model; ``prior_std`` (the
    configured, broad one: not the learned belief, which would pull every measurement toward itself)
    regularises, weakly, the parameters the bounce barely sees. ``pre`` and ``post``: (time, mean).
    """
    ends = _bounce_ends(pre, post, model, cfg)
    if ends is None:
        return None
    x_minus, v_plus = ends
    p0 = np.array([model.restitution, model.friction, model.grip_share])
    s0 = np.array(prior_std if prior_std is not None else
                  (model.restitution_std, model.friction_std, model.grip_share_std))
    # Ten times the configured spread: enough to pin a parameter the bounce does not see (its column
    # of Gp is zero), too weak to pull a measured one toward the prior (~1% of the difference).
    L = 1.0 / np.maximum(10.0 * s0, 1e-3) ** 2
    W = 1.0 / cfg.velocity_std_mps**2
    p = p0.copy()
    Gp = np.zeros((3, 3))
    for _ in range(4):
        y, _, Gfull = bounce_map(x_minus, model, p)
        Gp = Gfull[3:6]
        r = v_plus - y[3:6]
        dp = np.linalg.solve(W * (Gp.T @ Gp) + np.diag(L), W * (Gp.T @ r) - L * (p - p0))
        p = np.array([min(max(float(v), lo), hi) for v, (lo, hi) in zip(p + dp, _BOUNDS, strict=True)])
        if float(np.max(np.abs(dp))) < 1e-5:
            break
    if not np.all(np.isfinite(p)):
        return None
    informative = np.linalg.norm(Gp, axis=0) >= cfg.min_sensitivity_mps
    return p, informative
