"""Barrett WAM 7-DoF kinematics, the racket on its tool plate, the mount on the chair, and the
semantics of a joint trajectory (what an ArmCommand means), shared by the planner and the driver.

Frames:
- WAM base: libbarrett's frame 0 (z up along base yaw). Standard DH, ``T_i = Rz(q_i) Tz(d_i)
  Tx(a_i) Rx(alpha_i)`` with ``robot.WAM_DH``. Joint 7 uses alpha 0: libbarrett's -pi/2 followed by
  its +pi/2 tool plate (ENVIRONMENT.md), so frame 7 *is* the tool plate.
- Racket: the shaft continues the tool z axis; the centre of the strings sits RACKET_CENTRE_M along
  it. The string-bed normal is the tool x axis, the head's width axis the tool y axis.
- Chair: x forward, y left, z up, origin on the ground under the base link. The WAM base sits at
  ``robot.WAM_MOUNT_XYZ`` with yaw ``robot.WAM_MOUNT_YAW``.
- World: the court frame; the chair's pose there is (x, y, yaw).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from esther_shared.geometry import F64, Pose, rot_z
from esther_shared.robot import (
    RACKET_CENTRE_M,
    RACKET_HEAD_LENGTH_M,
    RACKET_HEAD_WIDTH_M,
    WAM_DH,
    WAM_LIMITS,
    WAM_MOUNT_XYZ,
    WAM_MOUNT_YAW,
    JointLimits,
)

N = 7
_DH = np.array(WAM_DH, dtype=float)  # rows (alpha, a, d)
_CA = np.cos(_DH[:, 0])
_SA = np.sin(_DH[:, 0])

MOUNT = Pose(rot_z(WAM_MOUNT_YAW), np.array(WAM_MOUNT_XYZ, dtype=float))
"""Chair <- WAM base."""

RACKET_OFFSET = np.array([0.0, 0.0, RACKET_CENTRE_M])
"""Racket centre in the tool frame, m."""


def dh(alpha_cos: float, alpha_sin: float, a: float, d: float, theta: float) -> F64:
    ct, st = math.cos(theta), math.sin(theta)
    return np.array(
        [
            [ct, -st * alpha_cos, st * alpha_sin, a * ct],
            [st, ct * alpha_cos, -ct * alpha_sin, a * st],
            [0.0, alpha_sin, alpha_cos, d],
            [0.0, 0.0, 0.0, 1.0],
        ]
    )


def frames(q: Sequence[float] | F64) -> list[F64]:
    """4x4 transforms base <- frame i for i = 0..7 (frame 0 is the identity, frame 7 the tool plate)."""
    qa = np.asarray(q, dtype=float).reshape(N)
    out = [np.eye(4)]
    T = out[0]
    for i in range(N):
        T = T @ dh(_CA[i], _SA[i], _DH[i, 1], _DH[i, 2], float(qa[i]))
        out.append(T)
    return out


def tool_pose(q: Sequence[float] | F64) -> Pose:
    """The tool plate in the WAM base frame."""
    return Pose.from_matrix(frames(q)[-1])


def jacobian(q: Sequence[float] | F64, point_in_tool: Sequence[float] | F64 = RACKET_OFFSET) -> F64:
    """Geometric Jacobian (6x7) of a point fixed in the tool frame, in the WAM base frame.

    Rows 0-2: linear velocity of the point; rows 3-5: angular velocity of the tool.
    """
    return jacobian_from_frames(frames(q), point_in_tool)


def jacobian_from_frames(Ts: list[F64], point_in_tool: Sequence[float] | F64 = RACKET_OFFSET) -> F64:
    """:func:`jacobian` from already computed :func:`frames` (saves a forward pass)."""
    Tn = Ts[-1]
    p = Tn[:3, :3] @ np.asarray(point_in_tool, dtype=float) + Tn[:3, 3]
    Z = np.array([T[:3, 2] for T in Ts[:N]])
    D = p - np.array([T[:3, 3] for T in Ts[:N]])
    J = np.empty((6, N))
    # z x (p - o), written out: np.cross costs more than the whole forward pass here.
    J[0] = Z[:, 1] * D[:, 2] - Z[:, 2] * D[:, 1]
    J[1] = Z[:, 2] * D[:, 0] - Z[:, 0] * D[:, 2]
    J[2] = Z[:, 0] * D[:, 1] - Z[:, 1] * D[:, 0]
    J[3:] = Z.T
    return J


def chair_pose(x: float, y: float, yaw: float) -> Pose:
    """World <- chair."""
    return Pose(rot_z(yaw), np.array([x, y, 0.0]))


@dataclass(frozen=True)
class RacketFace:
    """The racket's string bed in one frame: centre, unit normal, head long axis and width axis."""

    centre: F64
    normal: F64
    long_axis: F64
    width_axis: F64

    def outline(self, n: int = 32) -> F64:
        """(n, 3) points on the head's rim: an ellipse of the head's length and width."""
        th = np.linspace(0.0, 2.0 * np.pi, n, endpoint=False)
        a, b = RACKET_HEAD_LENGTH_M / 2.0, RACKET_HEAD_WIDTH_M / 2.0
        return (self.centre + np.outer(a * np.cos(th), self.long_axis) + np.outer(b * np.sin(th), self.width_axis))

    def transformed(self, pose: Pose) -> RacketFace:
        return RacketFace(pose.apply(self.centre), pose.R @ self.normal, pose.R @ self.long_axis,
                          pose.R @ self.width_axis)

    def local(self, p: Sequence[float] | F64) -> F64:
        """A point in face coordinates (along long axis, along width axis, along normal)."""
        d = np.asarray(p, dtype=float) - self.centre
        return np.array([d @ self.long_axis, d @ self.width_axis, d @ self.normal])


def racket_face_base(q: Sequence[float] | F64) -> RacketFace:
    """The racket face in the WAM base frame."""
    return face_from_tool(frames(q)[-1])


def face_from_tool(T: F64) -> RacketFace:
    """The racket face (WAM base frame) from the tool plate's 4x4 transform."""
    R = T[:3, :3]
    return RacketFace(R @ RACKET_OFFSET + T[:3, 3], R[:, 0].copy(), R[:, 2].copy(), R[:, 1].copy())


def racket_face(q: Sequence[float] | F64, chair: tuple[float, float, float] | None = None) -> RacketFace:
    """The racket face in the chair frame, or in the world if ``chair`` = (x, y, yaw) is given."""
    face = racket_face_base(q).transformed(MOUNT)
    return face if chair is None else face.transformed(chair_pose(*chair))


def racket_velocity(q: Sequence[float] | F64, qd: Sequence[float] | F64,
                    chair: tuple[float, float, float] | None = None) -> F64:
    """Velocity of the racket centre from the joints alone (a parked chair), chair or world frame."""
    v = MOUNT.R @ (jacobian(q)[:3] @ np.asarray(qd, dtype=float))
    return v if chair is None else rot_z(chair[2]) @ v


# ---------------------------------------------------------------------------------------------
# Joint trajectories: an ArmCommand's points are knots of a piecewise-constant-acceleration
# profile. Between point i and point i+1 every joint moves with the acceleration qdd_i from
# (q_i, qd_i); the next point's q and qd must be where that leaves it. Trapezoidal and triangular
# velocity profiles are exact in this form, and a dense sampling of any smooth profile is too,
# to within its jerk times the step cubed.


@dataclass(frozen=True)
class Knots:
    """A trajectory as arrays: t (n,), q, qd, qdd (n, 7); t from the trajectory's start."""

    t: F64
    q: F64
    qd: F64
    qdd: F64

    @property
    def duration(self) -> float:
        return float(self.t[-1])

    def evaluate(self, t: float) -> tuple[F64, F64, F64]:
        """(q, qd, qdd) at time ``t`` from the start; held at the last point after the end."""
        if t <= self.t[0]:
            return self.q[0].copy(), self.qd[0].copy(), self.qdd[0].copy() if t == self.t[0] else np.zeros(N)
        if t >= self.t[-1]:
            return self.q[-1].copy(), self.qd[-1].copy(), np.zeros(N)
        i = int(np.searchsorted(self.t, t, side="right")) - 1
        tau = t - self.t[i]
        a = self.qdd[i]
        return self.q[i] + self.qd[i] * tau + 0.5 * a * tau * tau, self.qd[i] + a * tau, a.copy()


@dataclass(frozen=True)
class TrajectoryTolerance:
    """How exactly a trajectory must keep to the limits and to its own knots."""

    # Rounding in the planner leaves ~1e-12; anything beyond 1e-6 is a real violation.
    limit: float = 1e-6
    # A knot's q/qd must follow from the previous segment to within these (rad, rad/s).
    continuity_q: float = 1e-4
    continuity_qd: float = 1e-3


def check_knots(k: Knots, limits: JointLimits = WAM_LIMITS, tol: TrajectoryTolerance | None = None) -> str:
    """'' if the trajectory keeps every position, velocity and acceleration limit, else the reason.

    Positions are checked at every knot and at the turning point inside each segment.
    """
    tol = tol or TrajectoryTolerance()
    q_min, q_max, v_max, a_max = limits.arrays()
    names = ("base_yaw", "shoulder_pitch", "shoulder_yaw", "elbow", "wrist_yaw", "wrist_pitch", "palm_yaw")
    if k.q.shape != (len(k.t), N):
        return "malformed trajectory"
    dt = np.diff(k.t)
    if np.any(dt <= 0.0):
        return "point times must increase"
    seg_a = k.qdd[:-1]
    bad_a = np.abs(seg_a) > a_max + tol.limit
    if bad_a.any():
        i, j = np.argwhere(bad_a)[0]
        return f"{names[j]} acceleration {seg_a[i, j]:.3f} rad/s^2 beyond {a_max[j]} at t={k.t[i]:.4f}"
    bad_v = np.abs(k.qd) > v_max + tol.limit
    if bad_v.any():
        i, j = np.argwhere(bad_v)[0]
        return f"{names[j]} velocity {k.qd[i, j]:.3f} rad/s beyond {v_max[j]} at t={k.t[i]:.4f}"
    # End of each segment from its start must match the next knot.
    q_end = k.q[:-1] + k.qd[:-1] * dt[:, None] + 0.5 * seg_a * dt[:, None] ** 2
    qd_end = k.qd[:-1] + seg_a * dt[:, None]
    dq = np.abs(q_end - k.q[1:])
    dqd = np.abs(qd_end - k.qd[1:])
    if (dq > tol.continuity_q).any() or (dqd > tol.continuity_qd).any():
        i, j = np.argwhere((dq > tol.continuity_q) | (dqd > tol.continuity_qd))[0]
        return f"{names[j]} discontinuous between t={k.t[i]:.4f} and t={k.t[i + 1]:.4f}"
    # Positions: knots, and the extremum inside a segment where the velocity crosses zero.
    lo = k.q.min(axis=0)
    hi = k.q.max(axis=0)
    with np.errstate(divide="ignore", invalid="ignore"):
        tz = np.where(seg_a != 0.0, -k.qd[:-1] / seg_a, -1.0)
    inside = (tz > 0.0) & (tz < dt[:, None])
    if inside.any():
        q_turn = np.where(inside, k.q[:-1] + k.qd[:-1] * tz + 0.5 * seg_a * tz * tz, k.q[:-1])
        lo = np.minimum(lo, q_turn.min(axis=0))
        hi = np.maximum(hi, q_turn.max(axis=0))
    for j in range(N):
        if lo[j] < q_min[j] - tol.limit or hi[j] > q_max[j] + tol.limit:
            return f"{names[j]} position range [{lo[j]:.3f}, {hi[j]:.3f}] rad outside [{q_min[j]}, {q_max[j]}]"
    if not (np.isfinite(k.q).all() and np.isfinite(k.qd).all() and np.isfinite(k.qdd).all()):
        return "non-finite values"
    return ""
