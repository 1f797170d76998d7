"""The Fully-Extended Ground stroke (FEG) and the per-joint profiles it is made of.

A stroke is fixed by its contact configuration ``q_c`` and contact time ``t_c``:
- base yaw: a triangle at its acceleration limit peaking at its top speed (3.9 rad/s) at contact,
  +1.115 rad either side (REFERENCE.md);
- elbow: a triangle +A -> 0 -> -A (A = 0.9 rad) at its acceleration limit, peaking at contact
  (sqrt(2 a A) = 6.22 rad/s) with the arm fully extended (elbow 0);
- shoulder pitch: a trapezoid at its acceleration limit, cruising upward at a set speed through a
  short window centred on contact: it sets the contact height and lifts the ball;
- the other joints hold: shoulder yaw so the elbow's swing adds to the base yaw's, wrist yaw and
  pitch fixed, palm yaw chosen per stroke to set the face angle.

Every profile is piecewise-constant acceleration, so the whole trajectory is exact as
``esther_shared.wam.Knots``. Before its swing, each joint moves from wherever it is (position and
velocity) to its swing's start with a time-optimal trapezoid at a fraction of its limits, and
holds there; a joint that cannot make its swing's start that way moves at ``prep_urgent_fraction``
(the driver's limits, which the swing itself uses) rather than lose the ball.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from esther_shared import wam
from esther_shared.geometry import F64
from esther_shared.robot import WAM_LIMITS

BASE_YAW, SHOULDER_PITCH, SHOULDER_YAW, ELBOW, WRIST_YAW, WRIST_PITCH, PALM_YAW = range(7)
SWINGING = (BASE_YAW, SHOULDER_PITCH, ELBOW)
Q_MIN, Q_MAX, V_MAX, A_MAX = WAM_LIMITS.arrays()


@dataclass(frozen=True)
class StrokeShape:
    """Fixed parameters of the FEG (the strategizer's settings fill it)."""

    base_yaw_speed_rps: float = 3.9
    elbow_swing_rad: float = 0.9
    shoulder_pitch_speed_rps: float = 2.0
    shoulder_cruise_s: float = 0.1
    # Shoulder pitch swings at this share of its acceleration limit: the rest lets it be retargeted
    # in the swing, after the bounce, to the height then known (strategizer core: swing corrections).
    shoulder_accel_fraction: float = 0.7
    shoulder_yaw_rad: float = -math.pi / 2
    wrist_yaw_rad: float = -0.9
    wrist_pitch_rad: float = 0.0
    prep_speed_fraction: float = 0.6
    prep_accel_fraction: float = 0.6
    # A preparation that cannot reach its swing's start in time at the fractions above runs at this
    # share of the limits instead (speed and acceleration).
    prep_urgent_fraction: float = 1.0


# A profile: start time, start position, start velocity, then (duration, acceleration) segments.
@dataclass(frozen=True)
class Profile:
    t0: float
    q0: float
    v0: float
    segments: tuple[tuple[float, float], ...]

    def breakpoints(self) -> list[float]:
        out = [self.t0]
        t = self.t0
        for d, _ in self.segments:
            t += d
            out.append(t)
        return out

    def end(self) -> tuple[float, float, float]:
        t, q, v = self.t0, self.q0, self.v0
        for d, a in self.segments:
            q += v * d + 0.5 * a * d * d
            v += a * d
            t += d
        return t, q, v

    def sample(self, ts: F64) -> tuple[F64, F64, F64]:
        """:meth:`state` at increasing times ``ts``, in one pass over the segments."""
        n = len(ts)
        Q, V, A = np.empty(n), np.empty(n), np.empty(n)
        tt, q, v = self.t0, self.q0, self.v0
        segs = self.segments
        k = 0
        for i in range(n):
            t = float(ts[i])
            while k < len(segs) and t >= tt + segs[k][0] - 1e-9:
                d, a = segs[k]
                q += v * d + 0.5 * a * d * d
                v += a * d
                tt += d
                k += 1
            if k < len(segs):
                a = segs[k][1]
                tau = max(t - tt, 0.0)
                Q[i], V[i], A[i] = q + v * tau + 0.5 * a * tau * tau, v + a * tau, a
            else:
                Q[i], V[i], A[i] = q, v, 0.0
        return Q, V, A

    def state(self, t: float) -> tuple[float, float, float]:
        """(q, v, a) at ``t``: a is the acceleration of the segment starting at ``t``; rest after."""
        tt, q, v = self.t0, self.q0, self.v0
        for d, a in self.segments:
            if t < tt + d - 1e-9:  # a time within 1 ns of a breakpoint belongs to the next segment
                tau = max(t - tt, 0.0)
                return q + v * tau + 0.5 * a * tau * tau, v + a * tau, a
            q += v * d + 0.5 * a * d * d
            v += a * d
            tt += d
        return q, v, 0.0


def time_optimal(q0: float, v0: float, q1: float, v_max: float, a_max: float) -> tuple[tuple[float, float], ...]:
    """Segments taking (q0, v0) to rest at q1 fastest within |v| <= v_max, |a| <= a_max."""
    stop = v0 * abs(v0) / (2.0 * a_max)
    s = 1.0 if q1 - q0 - stop >= 0.0 else -1.0
    D, u0 = s * (q1 - q0), s * v0
    vp = math.sqrt(max((2.0 * a_max * D + u0 * u0) / 2.0, 0.0))
    cruise = 0.0
    if vp > v_max:
        vp = v_max
        cruise = (D - (2.0 * vp * vp - u0 * u0) / (2.0 * a_max)) / vp
    t1 = max((vp - u0) / a_max, 0.0)
    t3 = vp / a_max
    segs = [(t1, s * a_max), (max(cruise, 0.0), 0.0), (t3, -s * a_max)]
    return tuple(x for x in segs if x[0] > 1e-12)


@dataclass(frozen=True)
class Swing:
    """One joint's swing around contact (t = 0 at contact): start offset, start q, segments."""

    lead_s: float
    q_start: float
    segments: tuple[tuple[float, float], ...]
    q_end: float
    v_contact: float


def swings(q_c: F64, shape: StrokeShape) -> dict[int, Swing]:
    out: dict[int, Swing] = {}
    # Base yaw: triangle peaking at contact, moving toward +q (racket toward the net).
    a, v = A_MAX[BASE_YAW], min(shape.base_yaw_speed_rps, V_MAX[BASE_YAW])
    T = v / a
    half = 0.5 * v * T
    out[BASE_YAW] = Swing(T, q_c[BASE_YAW] - half, ((T, a), (T, -a)), q_c[BASE_YAW] + half, v)
    # Elbow: +A -> 0 -> -A at its acceleration limit.
    a = A_MAX[ELBOW]
    A = shape.elbow_swing_rad
    ve = math.sqrt(2.0 * a * A)
    T = ve / a
    out[ELBOW] = Swing(T, q_c[ELBOW] + A, ((T, -a), (T, a)), q_c[ELBOW] - A, -ve)
    # Shoulder pitch: trapezoid cruising upward (q decreasing) through contact.
    a = shape.shoulder_accel_fraction * A_MAX[SHOULDER_PITCH]
    w = min(shape.shoulder_pitch_speed_rps, V_MAX[SHOULDER_PITCH])
    Ta, c = w / a, shape.shoulder_cruise_s
    D = 0.5 * w * Ta + 0.5 * w * c
    out[SHOULDER_PITCH] = Swing(Ta + 0.5 * c, q_c[SHOULDER_PITCH] + D, ((Ta, -a), (c, 0.0), (Ta, a)),
                                q_c[SHOULDER_PITCH] - D, -w)
    return out


def lead_time(shape: StrokeShape) -> float:
    """Time from the swing's start (its earliest joint) to contact, s."""
    return max(s.lead_s for s in swings(np.zeros(7), shape).values())


def joint_velocity_at_contact(shape: StrokeShape) -> F64:
    qd = np.zeros(7)
    for j, s in swings(np.zeros(7), shape).items():
        qd[j] = s.v_contact
    return qd


def stroke_knots(q_now: F64, v_now: F64, t_now: float, q_c: F64, t_c: float, *, shape: StrokeShape,
                 ) -> tuple[wam.Knots, F64, F64, str]:
    """The whole trajectory from the arm's state at ``t_now`` through contact at ``t_c``.

    Returns (knots with t from t_now, q_start, q_end, reason); reason is '' unless every joint
    cannot reach its swing's start in time.
    """
    sw = swings(q_c, shape)
    profiles: list[Profile] = []
    q_start = q_c.copy()
    q_end = q_c.copy()
    reason = ""
    for j in range(7):
        if j in sw:
            s = sw[j]
            q_start[j], q_end[j] = s.q_start, s.q_end
            target, t_swing = s.q_start, t_c - s.lead_s
        else:
            target, t_swing = q_c[j], t_c
        prep = time_optimal(float(q_now[j]), float(v_now[j]), float(target),
                            shape.prep_speed_fraction * V_MAX[j], shape.prep_accel_fraction * A_MAX[j])
        t_prep = sum(d for d, _ in prep)
        if t_now + t_prep > t_swing + 1e-9:
            f = shape.prep_urgent_fraction
            prep = time_optimal(float(q_now[j]), float(v_now[j]), float(target), f * V_MAX[j], f * A_MAX[j])
            t_prep = sum(d for d, _ in prep)
        if t_now + t_prep > t_swing + 1e-9 and not reason:
            reason = (f"joint {j + 1} needs {t_prep * 1e3:.0f} ms to reach its swing start, "
                      f"{max(t_swing - t_now, 0.0) * 1e3:.0f} ms left")
        hold = max(t_swing - t_now - t_prep, 0.0)
        segs = [*prep, (hold, 0.0)]
        if j in sw:
            segs.extend(sw[j].segments)
        profiles.append(Profile(t_now, float(q_now[j]), float(v_now[j]), tuple(x for x in segs if x[0] > 1e-12)))
    return _assemble(profiles), q_start, q_end, reason


def tail_profile(knots: wam.Knots, start: float, t: float, j: int) -> Profile:
    """Joint ``j`` of a trajectory (started at ``start``) from time ``t`` on, as a profile."""
    tr = t - start
    q, v, _ = knots.evaluate(tr)
    i = int(np.searchsorted(knots.t, tr, side="right")) - 1
    segs: list[tuple[float, float]] = []
    if 0 <= i < len(knots.t) - 1:
        segs.append((float(knots.t[i + 1] - tr), float(knots.qdd[i, j])))
        segs.extend((float(knots.t[k + 1] - knots.t[k]), float(knots.qdd[k, j]))
                    for k in range(i + 1, len(knots.t) - 1))
    elif i < 0:
        segs.append((float(knots.t[0] - tr), 0.0))
        segs.extend((float(knots.t[k + 1] - knots.t[k]), float(knots.qdd[k, j])) for k in range(len(knots.t) - 1))
    return Profile(t, float(q[j]), float(v[j]), tuple(x for x in segs if x[0] > 1e-12))


def retarget_joint(knots: wam.Knots, start: float, t: float, j: int, *, q_c: float, t_c: float,
                   shape: StrokeShape) -> wam.Knots | None:
    """The trajectory from ``t`` with joint ``j`` (a swinging one) passing ``q_c`` at contact ``t_c``.

    The other joints keep their motion exactly. Joint ``j`` keeps its contact velocity and its swing
    after contact; before contact it takes, from its state at ``t``: its own swing shifted (if it has
    not started it and can reach the new start in time), else two equal spans of constant
    acceleration that meet (q_c, v_c) at t_c (None if that needs more than the joint's limit).
    The shift's preparation may use the joint's full limits: the swing is on, there is no later.
    """
    T = t_c - t
    if T <= 1e-3:
        return None
    sw = swings(_with(np.zeros(7), j, q_c), shape)[j]
    profiles = [tail_profile(knots, start, t, k) for k in range(7)]
    p = profiles[j]
    post = _after_contact(sw)
    t_swing = t_c - sw.lead_s
    segs: list[tuple[float, float]] | None = None
    if t_swing > t:
        prep = time_optimal(p.q0, p.v0, sw.q_start, V_MAX[j], A_MAX[j])
        t_prep = sum(d for d, _ in prep)
        if t + t_prep <= t_swing:
            segs = [*prep, (t_swing - t - t_prep, 0.0), *_until_contact(sw), *post]
    if segs is None:
        two = _two_spans((p.q0, p.v0), (q_c, sw.v_contact), T)
        if two is None or max(abs(two[0][1]), abs(two[1][1])) > A_MAX[j] * (1.0 + 1e-9):
            return None
        segs = [*two, *post]
    profiles[j] = Profile(t, p.q0, p.v0, tuple(x for x in segs if x[0] > 1e-12))
    return _assemble(profiles)


def _two_spans(start: tuple[float, float], end: tuple[float, float], T: float, n: int = 64,
               ) -> tuple[tuple[float, float], tuple[float, float]] | None:
    """Two spans of constant acceleration from ``start`` to ``end`` (q, v) in ``T``, the split chosen
    (on a grid of ``n``) for the smallest peak acceleration: bang-bang-like, within reach of a
    joint's limit where two equal halves are not."""
    (q0, v0), (q1, v1) = start, end
    best: tuple[float, tuple[tuple[float, float], tuple[float, float]]] | None = None
    dv, dq = v1 - v0, q1 - q0 - v0 * T
    for i in range(1, n):
        t1 = T * i / n
        t2 = T - t1
        # a1 t1 + a2 t2 = dv;  a1 (t1^2 / 2 + t1 t2) + a2 t2^2 / 2 = dq
        m11, m12, m21, m22 = t1, t2, 0.5 * t1 * t1 + t1 * t2, 0.5 * t2 * t2
        det = m11 * m22 - m12 * m21
        if abs(det) < 1e-15:
            continue
        a1 = (dv * m22 - m12 * dq) / det
        a2 = (m11 * dq - m21 * dv) / det
        peak = max(abs(a1), abs(a2))
        if best is None or peak < best[0]:
            best = (peak, ((t1, a1), (t2, a2)))
    return None if best is None else best[1]


def _with(q: F64, j: int, v: float) -> F64:
    q = q.copy()
    q[j] = v
    return q


def _until_contact(sw: Swing) -> list[tuple[float, float]]:
    """The swing's segments from its start to contact (``lead_s`` of them)."""
    out, left = [], sw.lead_s
    for d, a in sw.segments:
        if left <= 1e-12:
            break
        out.append((min(d, left), a))
        left -= d
    return out


def _after_contact(sw: Swing) -> list[tuple[float, float]]:
    """The swing's segments from contact to its end."""
    out, skip = [], sw.lead_s
    for d, a in sw.segments:
        if skip >= d - 1e-12:
            skip -= d
            continue
        out.append((d - skip, a))
        skip = 0.0
    return out


def brake_knots(q_now: F64, v_now: F64, fraction: float = 1.0) -> wam.Knots:
    """Each joint decelerates at ``fraction`` of its limit to rest: a safe stop as a trajectory."""
    profiles = []
    for j in range(7):
        a = fraction * A_MAX[j]
        d = abs(float(v_now[j])) / a
        # A joint that stops within a microsecond is at rest: a nanosecond's braking segment was
        # stretched to the knots' 1 ms minimum and broke their continuity (found by hypothesis).
        segs = ((d, -math.copysign(a, float(v_now[j]))),) if d > 1e-6 else ()
        profiles.append(Profile(0.0, float(q_now[j]), float(v_now[j]), segs))
    return _assemble(profiles)


def move_knots(q_now: F64, v_now: F64, q_target: F64, shape: StrokeShape) -> wam.Knots:
    """Each joint to rest at ``q_target`` by its own time-optimal trapezoid at the prep fractions."""
    profiles = [
        Profile(0.0, float(q_now[j]), float(v_now[j]),
                time_optimal(float(q_now[j]), float(v_now[j]), float(q_target[j]),
                             shape.prep_speed_fraction * V_MAX[j], shape.prep_accel_fraction * A_MAX[j]))
        for j in range(7)
    ]
    return _assemble(profiles)


def _assemble(profiles: list[Profile]) -> wam.Knots:
    """Merge per-joint profiles into knots at the union of their breakpoints (vectorised over joints)."""
    n_j = len(profiles)
    m = max(*(len(p.segments) for p in profiles), 1)
    D, Acc = np.zeros((n_j, m)), np.zeros((n_j, m))
    for j, p in enumerate(profiles):
        for k, (d, a) in enumerate(p.segments):
            D[j, k], Acc[j, k] = d, a
    # Breakpoints relative to the earliest start: court times near 1.8e9 s resolve to 2.4e-7 s, and
    # knots computed at that magnitude ended corrected swings at ~2e-6 rad/s instead of at rest
    # (refused by the arm driver in the real-time match; the harness's clock starts at 0).
    t_ref = min(p.t0 for p in profiles)
    tb = np.array([p.t0 - t_ref for p in profiles])[:, None] + np.concatenate([np.zeros((n_j, 1)), np.cumsum(D, 1)], 1)
    qb, vb = np.zeros((n_j, m + 1)), np.zeros((n_j, m + 1))
    qb[:, 0] = [p.q0 for p in profiles]
    vb[:, 0] = [p.v0 for p in profiles]
    for k in range(m):
        qb[:, k + 1] = qb[:, k] + vb[:, k] * D[:, k] + 0.5 * Acc[:, k] * D[:, k] ** 2
        vb[:, k + 1] = vb[:, k] + Acc[:, k] * D[:, k]
    times = np.sort(tb.ravel())
    ts = times[np.concatenate([[True], np.diff(times) > 1e-9])]
    if len(ts) == 1:
        ts = np.array([ts[0], ts[0] + 1e-3])
    # Segments each joint has completed at each knot (a time within 1 ns of a breakpoint is past it).
    done = (ts[None, :, None] >= tb[:, None, 1:] - 1e-9).sum(-1)
    ak = np.take_along_axis(np.concatenate([Acc, np.zeros((n_j, 1))], 1), done, 1)
    tau = np.where(done == m, 0.0, np.maximum(ts[None, :] - np.take_along_axis(tb, done, 1), 0.0))
    vk = np.take_along_axis(vb, done, 1)
    Q = np.take_along_axis(qb, done, 1) + vk * tau + 0.5 * ak * tau * tau
    V = vk + ak * tau
    A = ak.T.copy()
    A[-1] = 0.0
    V = V.T.copy()
    V[-1] = np.where(np.abs(V[-1]) < 1e-9, 0.0, V[-1])
    return wam.Knots(ts - ts[0], Q.T.copy(), V, A)
