"""Rigid transforms and rotations in the world frame (x toward the net, y left, z up)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

F64 = NDArray[np.float64]


def rot_x(a: float) -> F64:
    c, s = np.cos(a), np.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def rot_y(a: float) -> F64:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def rot_z(a: float) -> F64:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def rpy_to_matrix(roll: float, pitch: float, yaw: float) -> F64:
    """R = Rz(yaw) Ry(pitch) Rx(roll)."""
    return rot_z(yaw) @ rot_y(pitch) @ rot_x(roll)


def matrix_to_rpy(R: ArrayLike) -> tuple[float, float, float]:
    m = np.asarray(R, dtype=float)
    pitch = float(np.arcsin(-np.clip(m[2, 0], -1.0, 1.0)))
    roll = float(np.arctan2(m[2, 1], m[2, 2]))
    yaw = float(np.arctan2(m[1, 0], m[0, 0]))
    return roll, pitch, yaw


def rodrigues(rvec: ArrayLike) -> F64:
    """Rotation matrix of an axis-angle vector."""
    r = np.asarray(rvec, dtype=float).reshape(3)
    theta = float(np.linalg.norm(r))
    if theta < 1e-12:
        return np.eye(3)
    k = r / theta
    K = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
    return np.eye(3) + np.sin(theta) * K + (1.0 - np.cos(theta)) * (K @ K)


def rotation_angle(R: ArrayLike) -> float:
    """Angle of a rotation matrix, rad."""
    c = (float(np.trace(np.asarray(R, dtype=float))) - 1.0) / 2.0
    return float(np.arccos(np.clip(c, -1.0, 1.0)))


def wrap_angle(a: float) -> float:
    """Angle in [-pi, pi)."""
    return float((a + np.pi) % (2.0 * np.pi) - np.pi)


@dataclass(frozen=True)
class Pose:
    """A rigid transform: p_parent = R @ p_child + t."""

    R: F64
    t: F64

    @staticmethod
    def identity() -> Pose:
        return Pose(np.eye(3), np.zeros(3))

    @staticmethod
    def from_rpy(xyz: ArrayLike, rpy: ArrayLike) -> Pose:
        r = np.asarray(rpy, dtype=float)
        return Pose(rpy_to_matrix(r[0], r[1], r[2]), np.asarray(xyz, dtype=float).reshape(3))

    @staticmethod
    def from_matrix(T: ArrayLike) -> Pose:
        m = np.asarray(T, dtype=float)
        return Pose(m[:3, :3].copy(), m[:3, 3].copy())

    def matrix(self) -> F64:
        T = np.eye(4)
        T[:3, :3] = self.R
        T[:3, 3] = self.t
        return T

    def inverse(self) -> Pose:
        return Pose(self.R.T, -self.R.T @ self.t)

    def __matmul__(self, other: Pose) -> Pose:
        return Pose(self.R @ other.R, self.R @ other.t + self.t)

    def apply(self, p: ArrayLike) -> F64:
        """Transform points (shape (3,) or (n, 3)) from the child frame to the parent frame."""
        a = np.asarray(p, dtype=float)
        return a @ self.R.T + self.t

    def rotate_covariance(self, cov: ArrayLike) -> F64:
        c = np.asarray(cov, dtype=float)
        return self.R @ c @ self.R.T


def look_at(eye: ArrayLike, target: ArrayLike, up: ArrayLike = (0.0, 0.0, 1.0)) -> Pose:
    """Camera pose (OpenCV optical frame: z forward, x right, y down) at ``eye`` looking at ``target``."""
    e = np.asarray(eye, dtype=float)
    z = np.asarray(target, dtype=float) - e
    z /= np.linalg.norm(z)
    x = np.cross(z, np.asarray(up, dtype=float))
    if np.linalg.norm(x) < 1e-9:
        raise ValueError("look_at: view direction parallel to up")
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    return Pose(np.column_stack([x, y, z]), e)
