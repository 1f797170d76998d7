"""Where and how to meet the ball: contact point and time, contact configuration, chair pose, aim.

Geometry of the FEG at contact (the chair facing ``chair_yaw``, the WAM mounted backward on it):
- the arm is straight (elbow 0, wrist pitch 0), so the racket centre depends on shoulder pitch
  alone for its height and on base yaw and the chair for its horizontal place;
- base yaw at contact sets the azimuth of the racket's velocity (perpendicular to the arm): it is
  chosen so that the racket moves toward the aim point ("contact timing" within the swing);
- palm yaw turns the face about the racket's shaft: it is chosen so that the string-bed normal
  sends the ball toward the aim point, from the impact law
  ``v_out = v_in + (1 + e) ((V - v_in) . n) n`` (e: the racket's apparent COR at the centre) and a
  ballistic elevation with quadratic drag (the planner's own simple model, not the simulator's);
- the chair keeps its x (it drives along y when facing +y) and goes to the y that puts the racket
  centre on the ball's path.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass, field

import numpy as np

from esther_shared import wam
from esther_shared.court import GRAVITY_MPS2
from esther_shared.geometry import F64, rot_z, wrap_angle
from esther_shared.robot import MIN_CONTACT_HEIGHT_M, WAM_LIMITS
from esther_strategizer.stroke import (
    BASE_YAW,
    ELBOW,
    PALM_YAW,
    SHOULDER_PITCH,
    SHOULDER_YAW,
    WRIST_PITCH,
    WRIST_YAW,
    StrokeShape,
    joint_velocity_at_contact,
    swings,
)

G = np.array([0.0, 0.0, -GRAVITY_MPS2])


@dataclass(frozen=True)
class InterceptConfig:
    chair_yaw_rad: float = math.pi / 2
    aim_point: tuple[float, float, float] = (20.0, 0.0, 0.0)
    racket_cor: float = 0.45
    max_aim_yaw_rad: float = 0.5
    min_height_m: float = MIN_CONTACT_HEIGHT_M
    min_shoulder_pitch_rad: float = 0.45
    shape: StrokeShape = field(default_factory=StrokeShape)


@dataclass(frozen=True)
class Contact:
    ok: bool
    reason: str
    point: F64
    t_contact: float
    q_contact: F64
    chair: tuple[float, float, float]
    racket_velocity: F64
    ball_velocity: F64


def contact_q(shape: StrokeShape, q1: float, q2: float, q7: float = 0.0) -> F64:
    q = np.zeros(7)
    q[BASE_YAW], q[SHOULDER_PITCH], q[SHOULDER_YAW] = q1, q2, shape.shoulder_yaw_rad
    q[ELBOW], q[WRIST_YAW], q[WRIST_PITCH], q[PALM_YAW] = 0.0, shape.wrist_yaw_rad, shape.wrist_pitch_rad, q7
    return q


@functools.lru_cache(maxsize=16)
def shoulder_pitch_range(shape: StrokeShape, cfg: InterceptConfig) -> tuple[float, float]:
    """Contact shoulder pitch for which the whole swing keeps the joint's range."""
    D = swings(np.zeros(7), shape)[SHOULDER_PITCH].q_start  # start offset above the contact value
    lo = max(WAM_LIMITS.q_min[SHOULDER_PITCH] + D, cfg.min_shoulder_pitch_rad)
    return lo, WAM_LIMITS.q_max[SHOULDER_PITCH] - D


@functools.lru_cache(maxsize=16)
def distal_centre(shape: StrokeShape) -> tuple[float, float, float]:
    """The racket centre in WAM frame 2 for the contact's distal joints (fixed for a shape).

    Frames 1 and 2 carry no offsets, so the centre in the base frame is
    Rz(q1) (cx cos q2 + cz sin q2, cy, cz cos q2 - cx sin q2): closed forms for height and place.
    """
    Ts = wam.frames(contact_q(shape, 0.0, 0.0))
    c = np.linalg.inv(Ts[2]) @ np.append(wam.face_from_tool(Ts[-1]).centre, 1.0)
    return float(c[0]), float(c[1]), float(c[2])


def centre_in_chair(shape: StrokeShape, q1: float, q2: float) -> F64:
    cx, cy, cz = distal_centre(shape)
    c2, s2, c1, s1 = math.cos(q2), math.sin(q2), math.cos(q1), math.sin(q1)
    ux, uz = cx * c2 + cz * s2, cz * c2 - cx * s2
    R, t = wam.MOUNT.R, wam.MOUNT.t
    return R @ np.array([c1 * ux - s1 * cy, s1 * ux + c1 * cy, uz]) + t


@functools.lru_cache(maxsize=16)
def height_range(shape: StrokeShape, cfg: InterceptConfig) -> tuple[float, float]:
    """Lowest and highest racket-centre height at contact the stroke allows, m."""
    lo, hi = shoulder_pitch_range(shape, cfg)
    return float(centre_in_chair(shape, 0.0, hi)[2]), float(centre_in_chair(shape, 0.0, lo)[2])


def solve_shoulder_pitch(z: float, shape: StrokeShape, cfg: InterceptConfig) -> tuple[float | None, str]:
    """Shoulder pitch putting the racket centre at height ``z`` (the chair's ground at 0)."""
    lo, hi = shoulder_pitch_range(shape, cfg)
    z_lo, z_hi = height_range(shape, cfg)
    if z > z_hi + 1e-9:
        return None, f"contact height {z:.2f} m above the stroke's reach {z_hi:.2f} m"
    if z < z_lo - 1e-9:
        return None, f"contact height {z:.2f} m below the stroke's reach {z_lo:.2f} m"
    cx, _, cz = distal_centre(shape)
    # z - mount = cz cos q2 - cx sin q2 = r cos(q2 + phi)
    r, phi = math.hypot(cx, cz), math.atan2(cx, cz)
    q2 = math.acos(min(max((z - float(wam.MOUNT.t[2])) / r, -1.0), 1.0)) - phi
    return min(max(q2, lo), hi), ""


def ball_at_x(point: F64, velocity: F64, t_cross: float, x: float) -> tuple[F64, F64, float]:
    """Ball position, velocity and time where it reaches ``x``, extrapolated from the plane crossing."""
    vx = velocity[0]
    dt = (x - point[0]) / vx if abs(vx) > 1e-6 else 0.0
    p = point + velocity * dt + 0.5 * G * dt * dt
    return p, velocity + G * dt, t_cross + dt


# The planner's drag model for the return's elevation (its own, not the simulator's): a new ball
# (m 0.0575 kg, r 0.0335 m, C_d 0.55 as in ESTHER's EKF) in air of 1.21 kg/m^3, no spin.
DRAG_K = 0.5 * 1.21 * 0.55 * math.pi * 0.0335**2 / 0.0575
_PHI = np.linspace(-math.pi / 2, math.pi / 2, 91)


def flight_range(speed: float, elevation: float, height: float, drag_k: float = DRAG_K) -> float:
    """Horizontal distance a ball launched at ``speed`` and ``elevation`` from ``height`` flies before
    it comes down through zero height, under gravity and quadratic drag (midpoint steps of 20 ms).

    ``height`` is the launch above the aim: negative when the aim is above the contact (the lab's,
    the feeder's plane at 1.6 m). Such a ball must rise through zero first; one whose apex stays
    below it falls short (0).
    """
    vx, vz = speed * math.cos(elevation), speed * math.sin(elevation)
    x, z, dt = 0.0, height, 0.02
    for _ in range(300):
        v = math.hypot(vx, vz)
        mx, mz = vx - 0.5 * dt * drag_k * v * vx, vz - 0.5 * dt * (GRAVITY_MPS2 + drag_k * v * vz)
        vm = math.hypot(mx, mz)
        x_new, z_new = x + mx * dt, z + mz * dt
        vx, vz = vx - dt * drag_k * vm * mx, vz - dt * (GRAVITY_MPS2 + drag_k * vm * mz)
        if z_new <= 0.0 and z >= 0.0:
            return x + (x_new - x) * z / max(z - z_new, 1e-9)
        if z < 0.0 and mz <= 0.0:  # the apex below the aim
            return 0.0
        x, z = x_new, z_new
    return x


@functools.lru_cache(maxsize=4096)
def _elevation(speed_dm: int, distance_dm: int, height_cm: int) -> float:
    speed, distance, height = speed_dm / 10.0, distance_dm / 10.0, height_cm / 100.0
    lo, hi = -0.3, 0.7
    if flight_range(speed, hi, height) < distance:
        return hi
    for _ in range(10):
        mid = 0.5 * (lo + hi)
        if flight_range(speed, mid, height) < distance:
            lo = mid
        else:
            hi = mid
    return 0.5 * (lo + hi)


def launch_elevation(speed: float, distance: float, height: float) -> float:
    """The low elevation that lands a return at ``distance`` (bisection on :func:`flight_range`).

    Memoised on 0.1 m/s, 0.1 m and 1 cm: replans of one flight ask nearly the same question.
    """
    return _elevation(round(speed * 10.0), round(distance * 10.0), round(height * 100.0))


def outgoing(v_ball: F64, V: F64, n: F64, e: float) -> F64:
    """The planner's impact law at the string centre: ``v_in + (1 + e) ((V - v_in) . n) n``."""
    return v_ball + (1.0 + e) * ((V - v_ball) @ n) * n


def aim_face(q_c: F64, chair: tuple[float, float, float], v_ball: F64, cfg: InterceptConfig, *,
             elevation: bool = True) -> tuple[F64, F64, F64]:
    """Palm yaw for the face angle that sends the ball toward the aim point.

    The face turns only about the shaft, so its normal is searched on that circle for the outgoing
    velocity (planner's impact law) nearest to the direction that lands at the aim point (drag
    included). Returns (q_c with the palm yaw, racket velocity V, outgoing ball velocity).
    """
    qd_c = joint_velocity_at_contact(cfg.shape)
    Ts = wam.frames(q_c)
    world = wam.chair_pose(*chair) @ wam.MOUNT
    V = world.R @ (wam.jacobian_from_frames(Ts)[:3] @ qd_c)
    face = wam.face_from_tool(Ts[-1]).transformed(world)
    P, L = face.centre, face.long_axis
    aim = np.asarray(cfg.aim_point, dtype=float)
    horiz = aim[:2] - P[:2]
    dist = float(np.linalg.norm(horiz))
    h_dir = horiz / max(dist, 1e-9)
    e = cfg.racket_cor
    a = V - float(V @ L) * L
    a /= max(float(np.linalg.norm(a)), 1e-9)
    b = np.cross(L, a)
    ns = np.outer(np.cos(_PHI), a) + np.outer(np.sin(_PHI), b)  # candidate normals (n ~ -n)
    rel = (V - v_ball) @ ns.T
    outs = v_ball + (1.0 + e) * rel[:, None] * ns
    speeds = np.linalg.norm(outs, axis=1)
    best = outs[int(np.argmax(outs @ np.array([h_dir[0], h_dir[1], 0.0]) / speeds))]
    n = ns[int(np.argmax(outs @ np.array([h_dir[0], h_dir[1], 0.0]) / speeds))]
    for _ in range(2 if elevation else 0):
        s = float(np.linalg.norm(best))
        th = launch_elevation(s, dist, float(P[2] - aim[2]))
        d = np.array([h_dir[0] * math.cos(th), h_dir[1] * math.cos(th), math.sin(th)])
        k = int(np.argmax(outs @ d / speeds))
        n, best = ns[k], outs[k]
    R6 = world.R @ Ts[6][:3, :3]
    q7 = math.atan2(float(n @ R6[:, 1]), float(n @ R6[:, 0]))
    # n and -n hit the same way (the law is even in n): take the one nearer zero palm yaw.
    q7 = wrap_angle(q7 + math.pi) if abs(q7) > math.pi / 2 else q7
    out = q_c.copy()
    out[PALM_YAW] = q7
    return out, V, best


def plan_contact(point: F64, velocity: F64, t_cross: float, chair_x: float, cfg: InterceptConfig, *,
                 height_slack_m: float = 0.0) -> Contact:
    """Contact on the ball's path near the crossing, for a chair kept at x = ``chair_x``.

    ``height_slack_m``: a contact this much below the minimum height is planned at the minimum
    instead of refused (a prediction before the bounce, uncertain by that much: the swing's
    correction meets the height the bounce reveals, and never goes below the minimum either).
    """
    shape = cfg.shape
    yaw = cfg.chair_yaw_rad
    Rz = rot_z(yaw)
    # Aim azimuth -> base yaw at contact: racket velocity azimuth = chair yaw + mount yaw + q1 + pi/2;
    # then corrected once by the azimuth the face actually achieves.
    aim = np.asarray(cfg.aim_point, dtype=float)
    beta = math.atan2(aim[1] - point[1], aim[0] - point[0])
    q1 = wrap_angle(beta - yaw - wam.WAM_MOUNT_YAW - math.pi / 2)
    q_c = np.zeros(7)
    V = v_out = np.zeros(3)
    p, v, t = point.copy(), velocity.copy(), t_cross
    chair = (chair_x, 0.0, yaw)
    for outer in range(2):
        q1 = min(max(q1, -cfg.max_aim_yaw_rad), cfg.max_aim_yaw_rad)
        q2: float | None = None
        p_c = np.zeros(3)
        # Height sets pitch, pitch sets the racket's x, x sets the ball's height there: a fixed
        # point, reached to 0.1 mm (a steep ball needs more than a few rounds).
        for _ in range(12):
            if p[2] < cfg.min_height_m - height_slack_m:
                return _refused(f"contact height {p[2]:.2f} m below the minimum {cfg.min_height_m:.3f} m", p, v, t)
            q2, why = solve_shoulder_pitch(max(float(p[2]), cfg.min_height_m), shape, cfg)
            if q2 is None:
                return _refused(why, p, v, t)
            p_c = Rz @ centre_in_chair(shape, q1, q2)
            z_was = float(p[2])
            p, v, t = ball_at_x(point, velocity, t_cross, chair_x + float(p_c[0]))
            if abs(float(p[2]) - z_was) < 1e-4:
                break
        assert q2 is not None
        if p[2] < cfg.min_height_m:  # within the slack: planned at the minimum
            p = p.copy()
            p[2] = cfg.min_height_m
        chair = (chair_x, float(p[1] - p_c[1]), yaw)
        q_c, V, v_out = aim_face(contact_q(shape, q1, q2), chair, v, cfg)
        if outer == 0:
            q1 -= wrap_angle(math.atan2(v_out[1], v_out[0]) - math.atan2(aim[1] - p[1], aim[0] - p[0]))
    return Contact(True, "", p, t, q_c, chair, V, v)


def _refused(reason: str, p: F64, v: F64, t: float) -> Contact:
    return Contact(False, reason, p, t, np.zeros(7), (0.0, 0.0, 0.0), np.zeros(3), v)
