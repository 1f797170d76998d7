"""Racket-ball contact by continuous collision detection.

The racket head moves ~2 cm per millisecond, as far as a ball radius in a 2 ms step, so contact is
found as an event: the first time inside the step at which the ball's centre is one radius from
the moving string plane, by bracketing and root finding, and only if the centre then projects inside
the elliptical strung face. The face's motion over the step is a function of time: given directly
(``face_at(t)``), or interpolated from the two poses at the ends of the step (centre by cubic
Hermite from its velocities, orientation by constant-rate rotation between the two frames).

The impulse (Cross, "The physics of tennis"): along the string-bed normal the ball leaves with the
apparent coefficient of restitution of the handheld racket, which already folds in the racket's
recoil, ``v_out_n = -e v_in_n + (1 + e) V_n`` (REFERENCE.md), with e ~0.45 at the string centre and
lower off centre: ~0.1 at the tip, less so toward the throat and the sides. Across the strings
Coulomb friction acts on the slip of the ball's contact point: it drives the slip toward
``-tangential_restitution`` times itself (strings snapping back), limited by mu times the normal
impulse, and spins the ball (a hollow shell, I = 0.55 m R^2).

This module knows nothing of the arm: the world gives it the face (centre, normal, the head's long
axis, its velocity and angular velocity), whatever moves it.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.optimize import brentq

from esther_shared.court import BALL_MASS_KG, BALL_RADIUS_M, GRAVITY_MPS2
from esther_shared.robot import RACKET_HEAD_LENGTH_M, RACKET_HEAD_WIDTH_M

F64 = NDArray[np.float64]


def _vec(a: ArrayLike) -> F64:
    return np.asarray(a, dtype=float).reshape(3)


def _cross(a: F64, b: F64) -> F64:
    """Cross product of two 3-vectors (numpy's general one costs ~20 us a call)."""
    return np.array([a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]])


def _rotvec(R: F64) -> F64:
    """Axis-angle vector of a rotation matrix (angles below pi)."""
    c = (float(np.trace(R)) - 1.0) / 2.0
    theta = math.acos(max(-1.0, min(1.0, c)))
    w = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    if theta < 1e-9:
        return 0.5 * w
    return w * (theta / (2.0 * math.sin(theta)))


@dataclass(frozen=True)
class RacketFace:
    """The strung face at one instant, world frame.

    ``long_axis`` points from the throat toward the tip (re-orthogonalised against ``normal``);
    ``velocity`` is that of ``centre``; a point p of the head moves at velocity + omega x (p - centre).
    """

    centre: F64
    normal: F64
    long_axis: F64
    velocity: F64
    angular_velocity: F64
    half_length_m: float = RACKET_HEAD_LENGTH_M / 2.0
    half_width_m: float = RACKET_HEAD_WIDTH_M / 2.0

    @staticmethod
    def make(centre: ArrayLike, normal: ArrayLike, long_axis: ArrayLike, *, velocity: ArrayLike = (0, 0, 0),
             angular_velocity: ArrayLike = (0, 0, 0), half_length_m: float = RACKET_HEAD_LENGTH_M / 2.0,
             half_width_m: float = RACKET_HEAD_WIDTH_M / 2.0) -> RacketFace:
        n = _vec(normal)
        nn = float(np.linalg.norm(n))
        if not math.isfinite(nn) or nn < 1e-9:
            raise ValueError("racket normal must be a finite non-zero vector")
        n = n / nn
        a = _vec(long_axis)
        a = a - float(a @ n) * n
        na = float(np.linalg.norm(a))
        if not math.isfinite(na) or na < 1e-9:
            raise ValueError("racket long axis must not be parallel to the normal")
        return RacketFace(_vec(centre), n, a / na, _vec(velocity), _vec(angular_velocity),
                          float(half_length_m), float(half_width_m))

    @property
    def side_axis(self) -> F64:
        return _cross(self.normal, self.long_axis)

    def frame(self) -> F64:
        """Columns: long axis, side axis, normal."""
        return np.column_stack((self.long_axis, self.side_axis, self.normal))

    def point_velocity(self, p: ArrayLike) -> F64:
        return self.velocity + _cross(self.angular_velocity, _vec(p) - self.centre)

    def face_coords(self, p: ArrayLike) -> tuple[float, float, float]:
        """(along the long axis, along the side axis, along the normal) of p from the centre, m."""
        d = _vec(p) - self.centre
        return float(d @ self.long_axis), float(d @ self.side_axis), float(d @ self.normal)


FaceAt = Callable[[float], RacketFace]
BallAt = Callable[[float], tuple[F64, F64]]


class InterpolatedFace:
    """The face's motion between two poses at t0 and t1: Hermite centre, constant-rate rotation.
    Call it for the face at t; ``plane(t)`` gives only (centre, normal), the cheap part."""

    def __init__(self, face0: RacketFace, face1: RacketFace, t0: float, t1: float) -> None:
        T = t1 - t0
        if not T > 0.0:
            raise ValueError("interpolation needs t1 > t0")
        self.face0, self.face1, self.t0, self.T = face0, face1, t0, T
        self._R0 = face0.frame()
        rv = _rotvec(face1.frame() @ self._R0.T)
        self._angle = float(np.linalg.norm(rv))
        self._axis = rv / self._angle if self._angle > 1e-12 else np.array([0.0, 0.0, 1.0])
        self._c0, self._c1 = face0.centre, face1.centre
        self._v0, self._v1 = face0.velocity * T, face1.velocity * T

    def _rotate(self, v: F64, s: float) -> F64:
        """v rotated by the fraction s of the step's rotation (Rodrigues on one vector)."""
        th = self._angle * s
        if th == 0.0:
            return v
        k = self._axis
        c, sn = math.cos(th), math.sin(th)
        return v * c + _cross(k, v) * sn + k * (float(k @ v) * (1.0 - c))

    def _centre(self, s: float) -> F64:
        s2, s3 = s * s, s * s * s
        return ((2 * s3 - 3 * s2 + 1) * self._c0 + (s3 - 2 * s2 + s) * self._v0 + (-2 * s3 + 3 * s2) * self._c1
                + (s3 - s2) * self._v1)

    def plane(self, t: float) -> tuple[F64, F64]:
        s = (t - self.t0) / self.T
        return self._centre(s), self._rotate(self.face0.normal, s)

    def __call__(self, t: float) -> RacketFace:
        s = (t - self.t0) / self.T
        s2 = s * s
        dc = ((6 * s2 - 6 * s) * self._c0 + (3 * s2 - 4 * s + 1) * self._v0 + (-6 * s2 + 6 * s) * self._c1
              + (3 * s2 - 2 * s) * self._v1) / self.T
        omega = (1 - s) * self.face0.angular_velocity + s * self.face1.angular_velocity
        return RacketFace(self._centre(s), self._rotate(self.face0.normal, s), self._rotate(self.face0.long_axis, s),
                          dc, omega, self.face0.half_length_m, self.face0.half_width_m)


def interpolate_faces(face0: RacketFace, face1: RacketFace, t0: float, t1: float) -> InterpolatedFace:
    """The face's motion between two poses at t0 and t1 (see :class:`InterpolatedFace`)."""
    return InterpolatedFace(face0, face1, t0, t1)


def ballistic(position: ArrayLike, velocity: ArrayLike, t0: float,
              gravity: ArrayLike = (0.0, 0.0, -GRAVITY_MPS2)) -> BallAt:
    """The ball's path over a step: gravity only (drag changes 30 m/s by ~2 cm/s in a millisecond)."""
    p0, v0, g = _vec(position), _vec(velocity), _vec(gravity)

    def ball_at(t: float) -> tuple[F64, F64]:
        tau = t - t0
        return p0 + v0 * tau + 0.5 * g * tau * tau, v0 + g * tau

    return ball_at


@dataclass(frozen=True)
class ContactParams:
    # Apparent COR of a handheld racket (REFERENCE.md / Cross): 0.45 at the string centre, ~0.1
    # at the tip; toward the throat and the sides the drop is smaller (closer to the node, stiffer).
    acor_centre: float = 0.45
    acor_tip: float = 0.10
    acor_throat: float = 0.35
    acor_side: float = 0.30
    # Ball on strings: mu ~0.4 (Cross's oblique impacts on a string bed).
    string_friction: float = 0.4
    # Strings snapping back reverse a little of the slip (Cross: spin slightly above rolling).
    tangential_restitution: float = 0.1
    ball_radius_m: float = BALL_RADIUS_M
    ball_mass_kg: float = BALL_MASS_KG
    ball_inertia_factor: float = 0.55  # I = k m R^2 for a tennis ball's rubber shell and felt
    bracket_samples: int = 8  # sub-intervals searched for the first crossing in a step
    time_tolerance_s: float = 1e-8


@dataclass(frozen=True)
class Contact:
    t: float  # the true contact time, s
    ball_position: F64  # ball centre at contact
    contact_point: F64  # on the string plane
    velocity_in: F64
    spin_in: F64
    velocity_out: F64
    spin_out: F64
    normal: F64  # string-bed normal on the ball's side
    along_m: float  # impact location along the long axis from the centre (+ toward the tip)
    across_m: float  # along the side axis
    acor: float
    face: RacketFace  # the face at contact


def apparent_cor(along_m: float, across_m: float, half_length_m: float, half_width_m: float,
                 params: ContactParams | None = None) -> float:
    """Apparent COR at an impact location: quadratic fall from the centre to the rim values."""
    p = params or ContactParams()
    u = along_m / half_length_m
    w = across_m / half_width_m
    drop_u = (p.acor_centre - (p.acor_tip if u >= 0.0 else p.acor_throat)) * u * u
    drop_w = (p.acor_centre - p.acor_side) * w * w
    return max(0.05, min(p.acor_centre, p.acor_centre - drop_u - drop_w))


def impulse(velocity: ArrayLike, spin: ArrayLike, normal: ArrayLike, racket_point_velocity: ArrayLike,
            acor: float, *, params: ContactParams | None = None) -> tuple[F64, F64]:
    """Outgoing (velocity, spin) of a ball striking a surface of ``normal`` (pointing toward the ball)
    that moves at ``racket_point_velocity`` where they touch."""
    p = params or ContactParams()
    v, w, n, vr = _vec(velocity), _vec(spin), _vec(normal), _vec(racket_point_velocity)
    m, R, k = p.ball_mass_kg, p.ball_radius_m, p.ball_inertia_factor
    rel = v - vr
    rel_n = float(rel @ n)
    if rel_n >= 0.0:  # separating: no impulse
        return v.copy(), w.copy()
    jn = -m * (1.0 + acor) * rel_n
    r = -R * n  # from the ball's centre to the contact point
    slip = rel - rel_n * n + _cross(w, r)
    jt = -(1.0 + p.tangential_restitution) * m * k / (1.0 + k) * slip
    jt_norm = float(np.linalg.norm(jt))
    if jt_norm > p.string_friction * jn:
        jt *= p.string_friction * jn / jt_norm
    v_out = v + (jn * n + jt) / m
    w_out = w + _cross(r, jt) / (k * m * R * R)
    return v_out, w_out


def find_contact_time(ball_at: BallAt, face_at: FaceAt, t0: float, t1: float,
                      params: ContactParams | None = None) -> tuple[float, float] | None:
    """First time in [t0, t1] at which the ball centre comes within one radius of the string plane,
    approaching it, and the side (+1/-1 of the normal) it comes from; None if it does not."""
    p = params or ContactParams()
    R = p.ball_radius_m

    plane = getattr(face_at, "plane", None)

    def signed(t: float) -> float:
        if plane is not None:
            c, n = plane(t)
        else:
            f = face_at(t)
            c, n = f.centre, f.normal
        return float((ball_at(t)[0] - c) @ n)

    d0 = signed(t0)
    if d0 == 0.0:
        f = face_at(t0)
        d0 = -float((ball_at(t0)[1] - f.velocity) @ f.normal)
    side = 1.0 if d0 > 0.0 else -1.0

    def gap(t: float) -> float:
        return side * signed(t) - R

    g_prev = gap(t0)
    if g_prev <= 0.0:
        return (t0, side)  # already touching at the step's start (the previous step missed it)
    n = max(1, p.bracket_samples)
    t_prev = t0
    for i in range(1, n + 1):
        t = t0 + (t1 - t0) * i / n
        g = gap(t)
        if g <= 0.0:
            root = t if g == 0.0 else brentq(gap, t_prev, t, xtol=p.time_tolerance_s)
            return (float(root), side)
        t_prev, g_prev = t, g
    return None


def collide(ball_position: ArrayLike, ball_velocity: ArrayLike, ball_spin: ArrayLike, t0: float, t1: float, *,
            face: FaceAt | tuple[RacketFace, RacketFace], params: ContactParams | None = None,
            ball_at: BallAt | None = None) -> Contact | None:
    """The ball's contact with the racket inside [t0, t1], or None (a miss, or it passes the frame).

    ``ball_position``/``ball_velocity`` are at t0 (the ball flies ballistically over the step unless
    ``ball_at`` gives its path); ``face`` is ``face_at(t)`` or the faces at (t0, t1).
    """
    p = params or ContactParams()
    # Broad phase (plain floats: it runs every step): too far for any part of the head to reach.
    f0 = face[0] if isinstance(face, tuple) else face(t0)
    if ball_at is not None:
        bp, bv = ball_at(t0)
    else:
        bp, bv = ball_position, ball_velocity  # type: ignore[assignment]
    px, py, pz = (float(c) for c in bp)
    vx, vy, vz = (float(c) for c in bv)
    c, fv, fw = f0.centre, f0.velocity, f0.angular_velocity
    reach = max(f0.half_length_m, f0.half_width_m)
    speed = (math.sqrt((vx - fv[0]) ** 2 + (vy - fv[1]) ** 2 + (vz - fv[2]) ** 2)
             + math.sqrt(fw[0] ** 2 + fw[1] ** 2 + fw[2] ** 2) * reach)
    gap = math.sqrt((px - c[0]) ** 2 + (py - c[1]) ** 2 + (pz - c[2]) ** 2)
    if not gap <= reach + p.ball_radius_m + 2.0 * speed * (t1 - t0) + 0.05:
        return None
    path = ball_at or ballistic(ball_position, ball_velocity, t0)
    face_at = interpolate_faces(face[0], face[1], t0, t1) if isinstance(face, tuple) else face
    found = find_contact_time(path, face_at, t0, t1, p)
    if found is None:
        return None
    tc, side = found
    f = face_at(tc)
    pos, vel = path(tc)
    along, across, _ = f.face_coords(pos)
    if (along / f.half_length_m) ** 2 + (across / f.half_width_m) ** 2 > 1.0:
        return None  # beside the head: passes the frame
    n = side * f.normal
    point = pos - p.ball_radius_m * n
    racket_v = f.point_velocity(point)
    if float((vel - racket_v) @ n) >= 0.0:
        return None  # touching but separating (just after a contact)
    e = apparent_cor(along, across, f.half_length_m, f.half_width_m, p)
    spin = _vec(ball_spin)
    v_out, w_out = impulse(vel, spin, n, racket_v, e, params=p)
    return Contact(tc, pos, point, vel, spin, v_out, w_out, n, along, across, e, f)
