"""Track management around the EKF, and the history that absorbs late and out-of-order fixes.

:class:`TrackState` is everything that fusing a fix can change (the track, the fixes waiting to
start one, the counters of what was fused or gated). It is copied before every fix, so a late fix
rewinds to the copy taken before the first fix it precedes and replays from there: the result is
the one in-order arrival would have given, by construction.

:class:`Fusion` is the stateful wrapper a node (or ``esther replay``, or a benchmark) drives:
``ingest(fix)`` for each detection as it arrives, ``state_at(t)`` and ``predict_plane(t, x)`` to
read it.
"""

from __future__ import annotations

import bisect
import math
from dataclasses import dataclass, field, replace

import numpy as np
from numba import njit

from esther_fusion.bounce_learn import BounceLearnConfig, BounceLearner, SpinBelief, across_axis, measure_spin
from esther_fusion.dynamics import F64, N_STATE, BallModel
from esther_fusion.ekf import (
    Crossing,
    Gaussian,
    NoiseModel,
    flow,
    inv3,
    inv3_ok,
    predict,
    predict_cross,
    rollout,
    update,
)

# chi-square 3 dof, 0.999: a true fix is gated out once in a thousand.
CHI2_3_999 = 16.27


@dataclass(frozen=True)
class Fix:
    """One rig's detection as the core sees it (world frame)."""

    rig_id: str
    seq: int
    stamp: float
    z: F64  # (3,) position, m
    R: F64  # (3, 3) covariance, m^2
    depth: float | None = None  # distance along the rig's optical axis, m (scales its aim error)
    floor: float = 0.0  # isotropic variance added to R for the rig's calibration (set by Fusion), m^2
    ray: F64 | None = None  # rig to ball (m), from R's depth axis and ``depth`` (set by Fusion)


@dataclass(frozen=True)
class TrackerConfig:
    gate_nis: float = CHI2_3_999
    init_count: int = 4  # fixes that start a track: 4 fixes give 12 numbers for 6 unknowns
    init_window_s: float = 0.2  # they must span at most this (5 frames of one 25 Hz rig)
    init_chi2_per_dof: float = 4.0  # mean squared normalised residual of the start-up fit
    init_min_speed_mps: float = 1.0  # a ball at rest or rolling is not a flight
    init_max_speed_mps: float = 70.0  # faster than any serve: an association of unrelated blobs
    init_spin_std_radps: float = 100.0  # about the horizontal across the path: flat to 25 rev/s top/slice
    init_side_spin_std_radps: float = 20.0  # about the vertical (sidespin): ~3 rev/s, ground strokes add little
    init_rifle_spin_std_radps: float = 10.0  # about the heading: strokes and launchers barely make it
    init_pos_inflate: float = 2.0  # the fit ignores the change of drag in its window
    # No fused fix for gap_s: the ball is lost, unless its predicted place is still known to
    # lost_std_m (largest axis); never after max_coast_s. A court-12m lob goes unseen for ~0.8 s
    # above the rigs' views and comes back predicted to a few cm; lost at 0.3 s, the track restarted
    # from four fixes metres off, three times a flight.
    gap_s: float = 0.3
    lost_std_m: float = 0.3
    max_coast_s: float = 1.5
    history_s: float = 0.6  # late fixes up to this much older than the newest are replayed
    min_detections_confident: int = 8
    confident_point_std_m: float = 0.05  # 4 sigma of the worst direction inside the 0.20 m head
    confident_time_std_s: float = 0.05
    # What a rig's own covariance cannot know: its calibration (AprilTag pose: ~1 cm and 0.2 deg,
    # per axis / sqrt 3) and its clock offset (~2 ms, i.e. 1.6 cm along an 8 m/s flight).
    rig_position_std_m: float = 0.006
    rig_rotation_std_rad: float = 0.002
    rig_clock_std_s: float = 0.002
    default_depth_m: float = 8.0  # for a fix that does not say how far its rig is
    # Self-calibration: each rig's pose error (a translation and, where its fixes say where the rig
    # is, a small rotation about it) is learned from its innovations, weighted by its own
    # covariance, and removed from its fixes; what remains unmodelled keeps this share of the floor.
    self_calibrate: bool = True
    # The rotation about the rig needs its line of sight (from the fix's covariance and depth);
    # on the simulated court a constant bias (the rotation's effect at a typical distance) did
    # better within one flight, so it is off by default.
    self_calibrate_rotation: bool = False
    rig_bias_residual: float = 0.25
    # This session's spin across the path (mean, std, rad/s), learned from its bounces by the Fusion
    # (bounce_learn.SpinBelief); None: the start prior alone. The spin prior is put on the heading's
    # axes (anchor_spin) once the heading is known to this (a launcher's azimuth spreads 1.6 deg), or
    # after this many fixes.
    # A prior put on a heading still uncertain (after the fixes, not the std) widens its rifle
    # spin by the across spin that heading error turns onto it, and is put again on the better
    # heading each time its std has fallen to this share (the original noise model's lab launcher
    # anchored 170 rad/s of topspin at 0.12 rad, 10 deg off: 30 rad/s of rifle spin, which the
    # bounce threw 0.6 m/s sideways).
    spin_prior: tuple[float, float] | None = None
    spin_anchor_heading_std_rad: float = 0.03
    spin_anchor_max_fixes: int = 40
    spin_reanchor_ratio: float = 0.7


@dataclass
class Counters:
    fused: int = 0
    gated: int = 0  # inconsistent with the track (outliers): rejected
    tracks_started: int = 0
    tracks_lost: int = 0  # ended by a gap
    contacts: int = 0  # a consistent new flight replaced the track (racket contact, new ball)


def astuple_counters(c: Counters) -> tuple[int, int, int, int, int]:
    return (c.fused, c.gated, c.tracks_started, c.tracks_lost, c.contacts)


@dataclass(frozen=True)
class StartSpin:
    """The spin at the track's start, estimated beside the state until the spin prior moves onto
    the heading's axes (:func:`anchor_spin`): the prior it was given, its estimate now, and the
    estimate's covariance with the state. The flight does not change it (only the state's own spin
    walks), so it holds what the start prior put in, ready to be divided out. Arrays are replaced,
    never mutated: copies of a track share them."""

    prior_mean: F64  # (3,)
    prior_cov: F64  # (3, 3)
    mean: F64  # (3,)
    P: F64  # (3, 3)
    cross: F64  # (9, 3): covariance of the state now with the start spin

    @staticmethod
    def of(g: Gaussian) -> StartSpin:
        w, Pw = g.x[6:9].copy(), g.P[6:9, 6:9].copy()
        return StartSpin(w, Pw, w, Pw, g.P[:, 6:9].copy())

    def updated(self, g: Gaussian, z: F64, R: F64) -> StartSpin:
        """After the fix ``z`` (covariance R) was fused into ``g`` (the Gaussian before it)."""
        mean, P, cross, ok = _start_spin_update(self.mean, self.P, self.cross, g.x, g.P, z, R)
        return StartSpin(self.prior_mean, self.prior_cov, mean, P, cross) if ok else self

    def carried(self, cross: F64) -> StartSpin:
        """With the state's covariance with it carried along the flight to ``cross``."""
        return StartSpin(self.prior_mean, self.prior_cov, self.mean, self.P, cross)


@njit(cache=True)
def _start_spin_update(  # noqa: PLR0917 (numba takes no keyword-only parameters)
        mean: F64, P: F64, cross: F64, x: F64, Px: F64, z: F64, R: F64,
) -> tuple[F64, F64, F64, bool]:
    Si, ok = inv3_ok(Px[:3, :3] + R)
    if not ok:
        return mean, P, cross, False
    cz = np.ascontiguousarray(cross[:3, :])  # covariance of the position with the start spin
    gain_t = Si @ cz  # the start spin's gain, transposed
    return (mean + gain_t.T @ (z - x[:3]), P - cz.T @ gain_t,
            cross - np.ascontiguousarray(Px[:, :3]) @ gain_t, True)


@dataclass
class Track:
    g: Gaussian
    t: float
    flight_id: int
    detections: int
    bounced: bool
    last_fused: float
    rejects_in_row: int = 0
    # The last estimate before the flight's first bounce (time, mean) and the fixes fused after it:
    # what the bounce learner measures the bounce from.
    pre_bounce: tuple[float, F64] | None = None
    after_bounce: int = 0
    spin_anchored: bool = False  # the spin prior is on the known heading's axes (anchor_spin)
    anchor_heading_std: float = math.inf  # the heading's std when the spin prior was last put on it, rad
    pre_bounce_spin_var: float = 0.0  # that estimate's variance of the spin across the path, (rad/s)^2
    start_spin: StartSpin | None = None  # until anchored (or bounced)

    def copy(self) -> Track:
        return Track(Gaussian(self.g.x.copy(), self.g.P.copy()), self.t, self.flight_id, self.detections,
                     self.bounced, self.last_fused, self.rejects_in_row, self.pre_bounce, self.after_bounce,
                     self.spin_anchored, self.anchor_heading_std, self.pre_bounce_spin_var, self.start_spin)


@dataclass
class TrackState:
    track: Track | None = None
    pending: list[Fix] = field(default_factory=list)
    flights: int = 0  # flight ids handed out
    counters: Counters = field(default_factory=Counters)
    # rig id -> information matrix and vector of its pose error (translation, rotation), world
    # frame; the arrays are replaced, never mutated, so copies can share them
    rig_bias: dict[str, tuple[F64, F64]] = field(default_factory=dict)
    # rig id -> its constant bias estimate (the 3-vector of rig_bias solved), for their common mean
    rig_bias_est: dict[str, F64] = field(default_factory=dict)

    def copy(self) -> TrackState:
        return TrackState(
            None if self.track is None else self.track.copy(),
            list(self.pending),
            self.flights,
            Counters(*astuple_counters(self.counters)),
            dict(self.rig_bias),
            dict(self.rig_bias_est),
        )


def fit_start(fixes: list[Fix], model: BallModel, cfg: TrackerConfig) -> tuple[Gaussian, float] | None:
    """Position and velocity at the last fix from a weighted least-squares fit of a short arc.

    The arc has constant acceleration: gravity plus the drag at the fitted velocity (two passes).
    Returns the 9-state Gaussian (spin from its prior) and the fit's chi-square per degree of
    freedom, or None if the fixes are not one ballistic arc.
    """
    n = len(fixes)
    if n < 2:
        return None
    t_ref = fixes[-1].stamp
    taus = [f.stamp - t_ref for f in fixes]
    if taus[0] >= 0.0:  # all at one instant: no velocity
        return None
    Ws = []
    for f in fixes:
        try:
            Ws.append(np.linalg.inv(f.R))
        except np.linalg.LinAlgError:
            return None
    acc = np.array([0.0, 0.0, -model.gravity])
    sol = cov = None
    chi2 = math.inf
    for _ in range(2):
        N = np.zeros((6, 6))
        b = np.zeros(6)
        for tau, f, W in zip(taus, fixes, Ws, strict=True):
            Hm = np.hstack([np.eye(3), tau * np.eye(3)])
            zc = f.z - 0.5 * tau * tau * acc
            N += Hm.T @ W @ Hm
            b += Hm.T @ W @ zc
        try:
            cov = np.linalg.inv(N)
        except np.linalg.LinAlgError:
            return None
        sol = cov @ b
        v = sol[3:]
        acc = np.array([0.0, 0.0, -model.gravity]) - model.k_drag * float(np.linalg.norm(v)) * v
    assert sol is not None and cov is not None
    chi2 = 0.0
    for tau, f, W in zip(taus, fixes, Ws, strict=True):
        r = f.z - (sol[:3] + tau * sol[3:] + 0.5 * tau * tau * acc)
        chi2 += float(r @ W @ r)
    dof = max(3 * n - 6, 1)
    speed = float(np.linalg.norm(sol[3:]))
    if not (chi2 / dof <= cfg.init_chi2_per_dof and cfg.init_min_speed_mps <= speed <= cfg.init_max_speed_mps):
        return None
    x = np.zeros(N_STATE)
    x[:6] = sol
    P = np.zeros((N_STATE, N_STATE))
    P[:6, :6] = cov * cfg.init_pos_inflate
    # Spin prior in the flight's horizontal frame: heading h, across = z x h, vertical z. The heading
    # comes from a short noisy arc: an across spin w on an axis off by d_theta is w d_theta of rifle
    # spin, so with a learned population (mean m, std s) the rifle variance takes (m^2 + s^2) times
    # the heading's variance: the data can then turn the lab launcher's 170 rad/s onto the true axis
    # before anchor_spin puts it there. Without one it stays the rifle's own prior: widened by
    # 100 rad/s (the start prior) times the heading's error it cost court-8m 6 points of success.
    vh = np.array([sol[3], sol[4], 0.0])
    speed_h = float(np.linalg.norm(vh))
    h = vh / speed_h if speed_h > 1e-6 else np.array([1.0, 0.0, 0.0])
    up = np.array([0.0, 0.0, 1.0])
    across = np.cross(up, h)
    rifle_var = cfg.init_rifle_spin_std_radps**2
    if cfg.spin_prior is not None:
        m, sd = cfg.spin_prior
        var_heading = float(across[:2] @ cov[3:5, 3:5] @ across[:2]) * cfg.init_pos_inflate / max(speed_h, 1.0) ** 2
        rifle_var += (m * m + sd * sd) * min(var_heading, 1.0)
    P[6:, 6:] = (cfg.init_spin_std_radps**2 * np.outer(across, across)
                 + cfg.init_side_spin_std_radps**2 * np.outer(up, up)
                 + rifle_var * np.outer(h, h))
    return Gaussian(x, P), chi2 / dof


def _try_start(pending: list[Fix], model: BallModel, cfg: TrackerConfig) -> Gaussian | None:
    """Start a track from the pending fixes, tolerating one outlier among them."""
    if len(pending) < cfg.init_count:
        return None
    got = fit_start(pending, model, cfg)
    if got is not None:
        return got[0]
    if len(pending) > cfg.init_count:
        best: tuple[Gaussian, float] | None = None
        for i in range(len(pending)):
            sub = pending[:i] + pending[i + 1 :]
            r = fit_start(sub, model, cfg)
            if r is not None and (best is None or r[1] < best[1]):
                best = r
        if best is not None:
            return best[0]
    return None


def _bias_jacobian(fix: Fix) -> F64:
    """d(bias)/d(pose error): translation, and rotation about the rig (-[ray]x) when known."""
    A = np.zeros((3, 6))
    A[0, 0] = A[1, 1] = A[2, 2] = 1.0
    if fix.ray is not None:
        qx, qy, qz = fix.ray
        A[:, 3:] = [[0.0, qz, -qy], [-qz, 0.0, qx], [qy, -qx, 0.0]]
    return A


def _bias_prior(cfg: TrackerConfig, fix: Fix) -> F64:
    """Information of the pose-error prior; without the rotation, the translation takes the floor."""
    t_var = cfg.rig_position_std_m**2 if fix.ray is not None else fix.floor
    return np.diag([1.0 / t_var] * 3 + [1.0 / cfg.rig_rotation_std_rad**2] * 3)


def _learn_bias(state: TrackState, fix: Fix, prior: Gaussian, clock: F64, cfg: TrackerConfig) -> None:
    """Add one innovation (fix minus the prediction before it) to its rig's pose-error estimate."""
    old = state.rig_bias.get(fix.rig_id)
    if fix.ray is None:  # a constant bias (3): the floor is its prior
        N3, s3 = old if old is not None and len(old[1]) == 3 else (np.eye(3) / fix.floor, np.zeros(3))
        N3, s3, est, learned, solved = _learn3(N3, s3, fix.z, fix.R, fix.floor, prior.x, prior.P, clock)
        if learned:
            state.rig_bias[fix.rig_id] = (N3, s3)
        if solved:
            state.rig_bias_est[fix.rig_id] = est
        return
    W = inv3(fix.R - fix.floor * np.eye(3) + prior.P[:3, :3] + clock)
    if W is None:
        return
    y = fix.z - prior.x[:3]
    A = _bias_jacobian(fix)
    N0, s0 = old if old is not None and len(old[1]) == 6 else (_bias_prior(cfg, fix), np.zeros(6))
    AtW = A.T @ W
    state.rig_bias[fix.rig_id] = (N0 + AtW @ A, s0 + AtW @ y)


@njit(cache=True)
def _debias3(  # noqa: PLR0917 (numba takes no keyword-only parameters)
        z: F64, R: F64, floor: float, N3: F64, s3: F64, common: F64, x: F64, clock_var: float, residual: float,
) -> tuple[F64, F64, F64]:
    """The fix less its rig's learned constant bias (information ``N3``, ``s3``; their mean
    ``common`` kept), its covariance with the bias's and the clock's (``clock_var`` along the
    velocity) in place of the floor's share; and that clock covariance."""
    v = x[3:6]
    clock = clock_var * np.outer(v, v)
    Cb, ok = inv3_ok(N3)
    if not ok:
        return z, R + clock, clock
    return z - (Cb @ s3 - common), R + Cb + ((residual - 1.0) * floor) * np.eye(3) + clock, clock


@njit(cache=True)
def _learn3(  # noqa: PLR0917 (numba takes no keyword-only parameters)
        N3: F64, s3: F64, z: F64, R: F64, floor: float, x: F64, P: F64, clock: F64,
) -> tuple[F64, F64, F64, bool, bool]:
    """One innovation into a constant bias's information: (N3, s3, the bias solved, whether the
    innovation's covariance inverted, whether the information did)."""
    W, ok = inv3_ok(R - floor * np.eye(3) + P[:3, :3] + clock)
    if not ok:
        return N3, s3, s3, False, False
    N3 = N3 + W
    s3 = s3 + W @ (z - x[:3])
    Cb, solved = inv3_ok(N3)
    return N3, s3, Cb @ s3, True, solved


def _common_bias(state: TrackState) -> F64:
    """The mean of the rigs' learned constant biases: what they share is not theirs to learn.

    A shift of every rig at once is a shift of the track, which the innovations cannot see; what
    they do see of it is the track's own lag or lead, and each flight learned more of it (court-8m:
    every rig's bias ran 1-3 cm along -x, and the track lagged the ball by 6 ms). The court's
    AprilTags fix the frame, and the rigs' errors are independent, so their mean is kept at zero.
    """
    est = state.rig_bias_est
    if not est:
        return np.zeros(3)
    return sum(est.values(), np.zeros(3)) / len(est)


def spin_prior_on(v: F64, cfg: TrackerConfig, heading_var: float = 0.0) -> tuple[F64, F64]:
    """The spin prior (mean, covariance) on the axes of the heading of ``v``: across the path the
    session's population (``cfg.spin_prior``) or the start prior's N(0, 100^2), sidespin and rifle
    spin their own. With a population, a heading uncertain by ``heading_var`` (rad^2) widens the
    rifle spin by what that error turns of the across spin onto it, as in the start prior."""
    a = across_axis(v)
    h = np.array([a[1], -a[0], 0.0])
    up = np.array([0.0, 0.0, 1.0])
    mean, std = cfg.spin_prior if cfg.spin_prior is not None else (0.0, cfg.init_spin_std_radps)
    rifle_var = cfg.init_rifle_spin_std_radps**2
    if cfg.spin_prior is not None:
        rifle_var += (mean * mean + std * std) * min(heading_var, 1.0)
    P = (std**2 * np.outer(a, a) + cfg.init_side_spin_std_radps**2 * np.outer(up, up)
         + rifle_var * np.outer(h, h))
    return mean * a, P


def anchor_spin(g: Gaussian, ss: StartSpin, cfg: TrackerConfig,
                heading_var: float = 0.0) -> tuple[Gaussian, StartSpin]:
    """Replace the start's spin prior by the same prior on the axes of the heading as now known.

    The start prior's axes come from the first few fixes, whose heading can be tens of degrees
    off. Its rifle spin (about the heading, which the lift never sees) then holds part of its
    across spin: as the lift measures the across spin, the rifle spin's estimate follows (court-8m's
    slice: 30-50 rad/s of rifle spin, +-60, which the bounce turned into 0.25 m sideways at the
    plane). Here the old prior is divided out of the estimate and the new one multiplied in, on the
    start spin ``ss`` that the track carried beside its state (information form, exact for a linear
    flight): with L = P1^-1 - P0^-1 and e = P1^-1 m1 - P0^-1 m0, the state moves by
    C (I + L Pw)^-1 (e - L w) and its covariance by -C (I + L Pw)^-1 L C^T (C: the state's
    covariance with the start spin w, Pw its covariance). The new prior takes the session's spin
    population when there is one (``cfg.spin_prior``), its rifle spin widened by ``heading_var``
    (:func:`spin_prior_on`). Returns the state and the start spin under the new prior, ready for
    the next swap; if the result is not a covariance (a linearisation gone far), both unchanged.
    """
    m1, P1 = spin_prior_on(g.x[3:6], cfg, heading_var)
    I0, I1 = np.linalg.inv(ss.prior_cov), np.linalg.inv(P1)
    L = I1 - I0
    e = I1 @ m1 - I0 @ ss.prior_mean
    A = np.eye(3) + L @ ss.P
    try:
        shift = np.linalg.solve(A, e - L @ ss.mean)
        M = np.linalg.solve(A, L)
    except np.linalg.LinAlgError:
        return g, ss
    P = g.P - ss.cross @ M @ ss.cross.T
    P = 0.5 * (P + P.T)
    Pw = ss.P - ss.P @ M @ ss.P
    Pw = 0.5 * (Pw + Pw.T)
    if not (np.all(np.linalg.eigvalsh(Pw) > 0.0) and np.all(np.linalg.eigvalsh(P[6:9, 6:9]) > 0.0)
            and np.all(np.diag(P) > 0.0)):
        return g, ss
    return (Gaussian(g.x + ss.cross @ shift, P),
            StartSpin(m1, P1, ss.mean + ss.P @ shift, Pw, ss.cross - ss.cross @ M @ ss.P))


def _anchor(tr: Track, ss: StartSpin | None, cfg: TrackerConfig) -> None:
    """Put the spin prior on the heading once it is known (or after enough fixes), and again on the
    better heading until it is known (``spin_reanchor_ratio``); then the start spin is dropped."""
    hs = _heading_std(tr.g)
    known = hs <= cfg.spin_anchor_heading_std_rad
    if not (known or (not tr.spin_anchored and tr.detections >= cfg.spin_anchor_max_fixes)
            or (tr.spin_anchored and hs <= cfg.spin_reanchor_ratio * tr.anchor_heading_std)):
        return
    if ss is not None:
        tr.g, ss = anchor_spin(tr.g, ss, cfg, 0.0 if known else hs * hs)
    tr.spin_anchored = True
    tr.anchor_heading_std = hs
    tr.start_spin = None if known else ss


def _heading_std(g: Gaussian) -> float:
    vx, vy = float(g.x[3]), float(g.x[4])
    n = math.hypot(vx, vy)
    if n < 1e-6:
        return math.inf
    ax, ay = -vy / n, vx / n  # across the heading
    var = ax * ax * float(g.P[3, 3]) + 2.0 * ax * ay * float(g.P[3, 4]) + ay * ay * float(g.P[4, 4])
    return math.sqrt(max(var, 0.0)) / n


def lost(tr: Track, t: float, g: Gaussian, cfg: TrackerConfig) -> bool:
    """Whether the track, predicted to ``t`` as ``g`` (within ``max_coast_s`` of its last fix: the
    callers end it past that before predicting), has lost its ball (``gap_s``, ``lost_std_m``)."""
    return t - tr.last_fused > cfg.gap_s and float(np.max(np.diag(g.P)[:3])) > cfg.lost_std_m**2


def process(state: TrackState, fix: Fix, model: BallModel, noise: NoiseModel, cfg: TrackerConfig) -> None:
    """Fuse one valid fix into ``state`` (in place). Fixes must come in stamp order."""
    c = state.counters
    tr = state.track
    if tr is not None and fix.stamp - tr.last_fused > cfg.max_coast_s:  # lost: not worth predicting
        state.track = tr = None
        c.tracks_lost += 1
        state.pending.clear()
    if tr is not None:
        ss = tr.start_spin
        g, bounces, cross = predict_cross(tr.g, None if ss is None else ss.cross, fix.stamp - tr.t, model, noise)
        if lost(tr, fix.stamp, g, cfg):
            state.track = tr = None
            c.tracks_lost += 1
            state.pending.clear()
    if tr is not None:
        before = (tr.t, tr.g.x)
        g_before = tr.g
        tr.g, tr.t = g, max(tr.t, fix.stamp)
        if ss is not None and cross is not None:
            ss = tr.start_spin = None if bounces > 0 else ss.carried(cross)
        if bounces > 0 and not tr.bounced:
            tr.pre_bounce = before
            a = across_axis(g_before.x[3:6])
            tr.pre_bounce_spin_var = float(a @ g_before.P[6:9, 6:9] @ a)
        tr.bounced = tr.bounced or bounces > 0
        info = state.rig_bias.get(fix.rig_id) if cfg.self_calibrate and fix.floor > 0.0 else None
        if info is not None and len(info[1]) == 3:  # a constant bias: its own 3x3 information
            z, R, clock = _debias3(fix.z, fix.R, fix.floor, info[0], info[1], _common_bias(state), g.x,
                                   cfg.rig_clock_std_s**2, cfg.rig_bias_residual)
        else:
            v = g.x[3:6]
            clock = (cfg.rig_clock_std_s**2) * np.outer(v, v)
            z, R = fix.z, fix.R + clock
        if info is not None and len(info[1]) == 6:
            C = np.linalg.inv(info[0])
            A = _bias_jacobian(fix)
            R_raw = fix.R - fix.floor * np.eye(3)
            z = fix.z - A @ (C @ info[1])
            R = R_raw + A @ C @ A.T + (cfg.rig_bias_residual * fix.floor) * np.eye(3) + clock
        res = update(g, z, R, cfg.gate_nis)
        if res.accepted:
            if cfg.self_calibrate and fix.floor > 0.0:
                _learn_bias(state, fix, g, clock, cfg)
            tr.g = res.g
            tr.detections += 1
            if ss is not None:
                ss = tr.start_spin = ss.updated(g, z, R)
            if not tr.bounced and (ss is not None or not tr.spin_anchored):
                _anchor(tr, ss, cfg)
            tr.after_bounce += 1 if tr.bounced else 0
            tr.last_fused = fix.stamp
            tr.rejects_in_row = 0
            c.fused += 1
            state.pending.clear()
            return
        c.gated += 1
        tr.rejects_in_row += 1
    # Unassociated: it may start a track, or (with a track) a new flight after a contact.
    pending = [f for f in state.pending if fix.stamp - f.stamp <= cfg.init_window_s]
    pending.append(fix)
    state.pending = pending
    if tr is not None and tr.rejects_in_row < cfg.init_count:
        return
    g0 = _try_start(pending, model, cfg)
    if g0 is None:
        return
    if tr is not None:
        c.contacts += 1
    state.flights += 1
    state.track = Track(g0, fix.stamp, state.flights, len(pending), False, fix.stamp,
                        start_spin=StartSpin.of(g0))
    state.pending = []
    c.tracks_started += 1
    c.fused += len(pending)


@dataclass
class IngestCounters:
    invalid: int = 0  # NaN, inf, absurd position or covariance: rejected
    duplicate: int = 0  # the same rig's frame twice
    too_old: int = 0  # older than the history: dropped
    late: int = 0  # older than the newest fused: rewound and replayed
    replayed: int = 0  # fixes fused again by those rewinds


@dataclass(frozen=True)
class Limits:
    """What a fix can physically be (world frame): anything else is rejected as absurd."""

    x_range_m: tuple[float, float] = (-15.0, 40.0)
    y_range_m: tuple[float, float] = (-15.0, 15.0)
    z_range_m: tuple[float, float] = (-0.5, 15.0)
    min_var_m2: float = 1e-8  # (0.1 mm)^2: a singular covariance would make the gain blow up
    max_var_m2: float = 25.0  # (5 m)^2: a fix that vague carries no information


def validate(fix: Fix, lim: Limits) -> str | None:
    """Why the fix is unusable, or None."""
    if fix.z.shape != (3,) or fix.R.shape != (3, 3):
        return "shape"
    z = fix.z.tolist()
    (a, b, c), (b2, d, e), (c2, e2, f) = rows = fix.R.tolist()
    if not (math.isfinite(fix.stamp) and all(math.isfinite(v) for v in z)
            and all(math.isfinite(v) for row in rows for v in row)):
        return "not finite"
    if not (lim.x_range_m[0] <= z[0] <= lim.x_range_m[1] and lim.y_range_m[0] <= z[1] <= lim.y_range_m[1]
            and lim.z_range_m[0] <= z[2] <= lim.z_range_m[1]):
        return "position outside the court volume"
    if max(abs(b - b2), abs(c - c2), abs(e - e2)) > 1e-9 * max(1.0, a, d, f):
        return "covariance not symmetric"
    if max(a, d, f) > lim.max_var_m2:
        return "covariance too large"
    # Cholesky pivots: each at least the smallest variance (positive definite and not degenerate).
    lo = lim.min_var_m2
    if not a >= lo:
        return "covariance degenerate"
    l21, l31 = b / math.sqrt(a), c / math.sqrt(a)
    p2 = d - l21 * l21
    if not p2 >= lo:
        return "covariance degenerate"
    l32 = (e - l21 * l31) / math.sqrt(p2)
    if not f - l31 * l31 - l32 * l32 >= lo:
        return "covariance degenerate"
    return None


@dataclass
class _Entry:
    fix: Fix
    before: TrackState  # the state before this fix was fused


_warm = False


def warm_up() -> None:
    """Compile every numba kernel the filter runs (or load it from numba's cache), once per process,
    by a short bouncing flight through a throwaway :class:`Fusion` with a late fix in it: a node's
    first detection must not wait for the compiler (~10 s cold, ~0.5 s from the cache)."""
    global _warm  # noqa: PLW0603 (once per process)
    if _warm:
        return
    _warm = True
    fu = Fusion()
    x = np.array([4.0, 0.0, 0.6, -8.0, 0.0, -1.0, 0.0, 0.0, 0.0])
    R = np.diag([1e-4, 1e-4, 4e-3])
    fixes = []
    for k in range(40):
        x = flow(x, 0.01, fu.model)
        fixes.append(Fix(f"warm{k % 2}", k, 0.01 * (k + 1), x[:3].copy(), R, depth=5.0))
    fixes[20], fixes[21] = fixes[21], fixes[20]  # one late fix: a rewind
    for f in fixes:
        fu.ingest(f)
    fu.predict_plane(0.41, 0.0)


class Fusion:
    """The stateful estimator: history, rewinds, and the readout of the state and the crossing."""

    def __init__(self, model: BallModel | None = None, noise: NoiseModel | None = None,
                 cfg: TrackerConfig | None = None, limits: Limits | None = None, *,
                 rollout_step_s: float = 0.1, horizon_s: float = 4.0,
                 bounce_learning: BounceLearnConfig | None = None) -> None:
        warm_up()
        self.rollout_step_s = rollout_step_s
        self.horizon_s = horizon_s
        self.model = model or BallModel()
        learn = bounce_learning or BounceLearnConfig()
        self.learner = BounceLearner(learn, self.model) if learn.enabled else None
        self.cfg = cfg or TrackerConfig()
        self.spin = (SpinBelief(self.cfg.init_spin_std_radps, learn.spin_min_flights, learn.spin_min_std_radps,
                                learn.outlier_sigma) if learn.enabled and learn.spin_learning else None)
        self._learned: set[int] = set()
        self.noise = noise or NoiseModel()
        self.limits = limits or Limits()
        self.state = TrackState()
        self.counts = IngestCounters()
        self._hist: list[_Entry] = []
        self._stamps: list[float] = []
        self._seen: set[tuple[str, int]] = set()
        self._rays: dict[str, F64] = {}
        self.last_error = ""

    @property
    def newest(self) -> float:
        return self._stamps[-1] if self._stamps else -math.inf

    def ingest(self, fix: Fix) -> bool:
        """Take one detection in arrival order. False if it was rejected or dropped (and counted)."""
        why = validate(fix, self.limits)
        if why is not None:
            self.counts.invalid += 1
            self.last_error = f"{fix.rig_id}#{fix.seq}: {why}"
            return False
        key = (fix.rig_id, fix.seq)
        if key in self._seen:
            self.counts.duplicate += 1
            return False
        if fix.stamp < self.newest - self.cfg.history_s:
            self.counts.too_old += 1
            return False
        self._seen.add(key)
        fix = self._with_rig_floor(fix)
        if fix.stamp >= self.newest:
            self._hist.append(_Entry(fix, self.state.copy()))
            self._stamps.append(fix.stamp)
            process(self.state, fix, self.model, self.noise, self.cfg)
        else:
            i = bisect.bisect_right(self._stamps, fix.stamp)
            self.counts.late += 1
            self.state = self._hist[i].before.copy()
            self._hist.insert(i, _Entry(fix, self.state.copy()))
            self._stamps.insert(i, fix.stamp)
            process(self.state, fix, self.model, self.noise, self.cfg)
            for e in self._hist[i + 1 :]:
                e.before = self.state.copy()
                process(self.state, e.fix, self.model, self.noise, self.cfg)
                self.counts.replayed += 1
        self._prune()
        self._learn_bounce()
        return True

    def _learn_bounce(self) -> None:
        """Measure the current flight's first bounce once enough fixes followed it (bounce_learn.py)."""
        tr = self.state.track
        lr = self.learner
        if (lr is None or tr is None or tr.pre_bounce is None or tr.flight_id in self._learned
                or tr.after_bounce < lr.cfg.after_detections):
            return
        self._learned.add(tr.flight_id)
        t_pre, x_pre = tr.pre_bounce
        sb = self.spin
        if sb is not None:
            # A gripping bounce cannot tell the spin from the grip (both set the slip it removes):
            # the two share the difference by their uncertainties (measure_spin), and the bounce
            # learner sees the flight with the spin so found, so that a spin the lift hid is not
            # learned as a floor without grip.
            w = measure_spin((t_pre, x_pre), (tr.t, tr.g.x), self.model, lr.cfg,
                             spin_std=math.sqrt(max(tr.pre_bounce_spin_var, 1.0)))
            if w is not None and sb.add(w):
                self.cfg = replace(self.cfg, spin_prior=sb.prior())
                a = across_axis(x_pre[3:6])
                x_pre = x_pre + (w - float(a @ x_pre[6:9])) * np.concatenate([np.zeros(6), a])
        if lr.observe(t_pre, x_pre, tr.t, tr.g.x):
            self.model = lr.model()

    def _with_rig_floor(self, fix: Fix) -> Fix:
        """The fix's covariance plus its rig's calibration uncertainty (isotropic: aim unknown)."""
        c = self.cfg
        d = fix.depth if fix.depth is not None else c.default_depth_m
        floor = c.rig_position_std_m**2 + 2.0 * (d * c.rig_rotation_std_rad) ** 2
        ray = None
        if c.self_calibrate_rotation and fix.depth is not None:
            ev, vec = np.linalg.eigh(fix.R)
            if ev[2] > 10.0 * ev[1]:  # a stereo fix: its long axis is the rig's line of sight
                u = vec[:, 2]
                prev = self._rays.get(fix.rig_id)
                # The sign: as this rig's last ray, or (first) looking down from its tripod.
                if (prev is not None and float(u @ prev) < 0.0) or (prev is None and u[2] > 0.0):
                    u = -u
                self._rays[fix.rig_id] = u
                ray = fix.depth * u
        R = fix.R.copy()
        R[0, 0] += floor
        R[1, 1] += floor
        R[2, 2] += floor
        return Fix(fix.rig_id, fix.seq, fix.stamp, fix.z, R, fix.depth, floor, ray)

    def _prune(self) -> None:
        cut = self.newest - self.cfg.history_s
        k = bisect.bisect_left(self._stamps, cut)
        if k > 0:
            for e in self._hist[:k]:
                self._seen.discard((e.fix.rig_id, e.fix.seq))
            del self._hist[:k]
            del self._stamps[:k]

    # --- readout
    @property
    def track(self) -> Track | None:
        """The track, unless no fix has joined it for longer than it may coast (``max_coast_s``)."""
        tr = self.state.track
        if tr is not None and self.newest - tr.last_fused > self.cfg.max_coast_s:
            return None
        return tr

    def state_at(self, t: float) -> tuple[Track, Gaussian, bool] | None:
        """The track and its Gaussian predicted to ``t`` (never earlier than its last fix); None once
        the ball is lost (:func:`lost`)."""
        tr = self.track
        if tr is None or t - tr.last_fused > self.cfg.max_coast_s:
            return None
        g, bounces = predict(tr.g, t - tr.t, self.model, self.noise)
        if lost(tr, t, g, self.cfg):
            return None
        return tr, g, tr.bounced or bounces > 0

    def predict_plane(self, t: float, plane_x: float) -> tuple[Track, float, Crossing, bool] | None:
        """Crossing of x = plane_x from the estimate at ``t``: (track, start time, crossing, confident)."""
        got = self.state_at(t)
        if got is None:
            return None
        tr, g, _ = got
        t0 = max(t, tr.t)
        c = rollout(g, plane_x, self.model, self.noise, horizon_s=self.horizon_s, step_s=self.rollout_step_s)
        return tr, t0, c, self.confident(tr, c)

    def confident(self, tr: Track, c: Crossing) -> bool:
        """The stated criterion (README): enough fixes, a crossing, and a tight enough spread."""
        if not c.crosses or tr.detections < self.cfg.min_detections_confident:
            return False
        ev = np.linalg.eigvalsh(c.cov_tyz[1:, 1:])
        return bool(math.sqrt(max(float(ev[-1]), 0.0)) <= self.cfg.confident_point_std_m
                    and math.sqrt(max(float(c.cov_tyz[0, 0]), 0.0)) <= self.cfg.confident_time_std_s)
