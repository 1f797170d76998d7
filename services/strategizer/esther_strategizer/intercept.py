"""Where and how to meet the ball: contact point and time, contact configuration, chair pose, aim.

Geometry of the FEG at contact (the chair facing ``chair_yaw``, the WAM mounted backward on it):
- the arm is straight (elbow 0, wrist pitch 0), so the racket centre depends on shoulder pitch
  alone for its height and on base yaw and the chair for its horizontal place;
- base yaw at contact sets the azimuth of the racket's velocity (perpendicular to the arm): it is
  chosen so that the racket moves toward the aim point ("contact timing" within the swing);
- palm yaw turns the face about the racket's shaft: it is chosen so that the string-bed normal
  sends the ball toward the aim point, from the impact law
  ``v_out = v_in + (1 + e) ((V - v_in) . n) n`` (e: the racket's apparent COR at the centre) and a
  drag-free ballistic elevation (the planner's own simple model, not the simulator's);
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


def aim_face(q_c: F64, chair: tuple[float, float, float], v_ball: F64, cfg: InterceptConfig) -> tuple[F64, F64]:
    """Palm yaw for the face angle that sends the ball toward the aim point; (q_c with it, V racket)."""
    qd_c = joint_velocity_at_contact(cfg.shape)
    Ts = wam.frames(q_c)
    world = wam.chair_pose(*chair) @ wam.MOUNT
    V = world.R @ (wam.jacobian_from_frames(Ts)[:3] @ qd_c)
    face = wam.face_from_tool(Ts[-1]).transformed(world)
    P = face.centre
    aim = np.asarray(cfg.aim_point, dtype=float)
    horiz = aim[:2] - P[:2]
    R = float(np.linalg.norm(horiz))
    h_dir = horiz / max(R, 1e-9)
    e = cfg.racket_cor
    n = V / max(float(np.linalg.norm(V)), 1e-9)
    for _ in range(4):
        v_out = v_ball + (1.0 + e) * float((V - v_ball) @ n) * n
        s = max(float(np.linalg.norm(v_out)), 1.0)
        k = GRAVITY_MPS2 * R * R / (2.0 * s * s)
        disc = R * R - 4.0 * k * (k - (P[2] - aim[2]))
        tan_th = (R - math.sqrt(disc)) / (2.0 * k) if disc >= 0.0 and k > 1e-9 else 1.0
        d = np.array([h_dir[0], h_dir[1], tan_th])
        d /= np.linalg.norm(d)
        m = s * d - v_ball
        n = m / max(float(np.linalg.norm(m)), 1e-9)
    # The face can only turn about the shaft: use the part of n perpendicular to it.
    n = n - float(n @ face.long_axis) * face.long_axis
    n /= max(float(np.linalg.norm(n)), 1e-9)
    R6 = world.R @ Ts[6][:3, :3]
    q7 = math.atan2(float(n @ R6[:, 1]), float(n @ R6[:, 0]))
    # n and -n hit the same way (the law is even in n): take the one nearer zero palm yaw.
    q7 = wrap_angle(q7 + math.pi) if abs(q7) > math.pi / 2 else q7
    out = q_c.copy()
    out[PALM_YAW] = q7
    return out, V


def plan_contact(point: F64, velocity: F64, t_cross: float, chair_x: float, cfg: InterceptConfig) -> Contact:
    """Contact on the ball's path near the crossing, for a chair kept at x = ``chair_x``."""
    shape = cfg.shape
    yaw = cfg.chair_yaw_rad
    Rz = rot_z(yaw)
    # Aim azimuth -> base yaw at contact: racket velocity azimuth = chair yaw + mount yaw + q1 + pi/2.
    aim = np.asarray(cfg.aim_point, dtype=float)
    beta = math.atan2(aim[1] - point[1], aim[0] - point[0])
    q1 = wrap_angle(beta - yaw - wam.WAM_MOUNT_YAW - math.pi / 2)
    q1 = min(max(q1, -cfg.max_aim_yaw_rad), cfg.max_aim_yaw_rad)
    p, v, t = point.copy(), velocity.copy(), t_cross
    q2: float | None = None
    p_c = np.zeros(3)
    for _ in range(3):
        if p[2] < cfg.min_height_m:
            return _refused(f"contact height {p[2]:.2f} m below the minimum {cfg.min_height_m:.3f} m", p, v, t)
        q2, why = solve_shoulder_pitch(float(p[2]), shape, cfg)
        if q2 is None:
            return _refused(why, p, v, t)
        p_c = Rz @ centre_in_chair(shape, q1, q2)
        p, v, t = ball_at_x(point, velocity, t_cross, chair_x + float(p_c[0]))
    assert q2 is not None
    chair = (chair_x, float(p[1] - p_c[1]), yaw)
    q_c, V = aim_face(contact_q(shape, q1, q2), chair, v, cfg)
    return Contact(True, "", p, t, q_c, chair, V, v)


def _refused(reason: str, p: F64, v: F64, t: float) -> Contact:
    return Contact(False, reason, p, t, np.zeros(7), (0.0, 0.0, 0.0), np.zeros(3), v)
