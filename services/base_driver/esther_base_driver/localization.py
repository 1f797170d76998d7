"""The chair's localization: an EKF over wheel odometry, the IMU and LiDAR odometry, with slip detection.

State: x, y, yaw (world), v (forward speed), omega (yaw rate), gyro bias, accelerometer bias, the
wheels' scale (effective over nominal radius: tyre pressure and load change it by a few percent, a
drift the LiDAR displacements make observable), and a clone of (x, y, yaw) at the last LiDAR scan
(stochastic cloning, so that a scan-to-scan displacement from LiDAR odometry is fused as what it
is: a relative measurement).

- The IMU's forward acceleration drives v between measurements (a control input), its gyro
  measures omega + bias: 400 Hz of both.
- Wheel odometry (encoder counts at 250 Hz) measures v and omega. When the wheels slip (hard
  starts and stops) the wheels' acceleration over the last 100 ms disagrees with the IMU's (the
  tyre spins up faster, or locks, while the chair's body follows the grip): the wheel updates are
  refused and ``slip`` is raised until they agree again; v then rides on the IMU. Comparing
  accelerations, not speeds, keeps the detector independent of the filter's own state, so a slow
  slip cannot drag the filter along and then hide.
- LiDAR odometry (20 Hz) measures the displacement since the previous scan.
- Map-based LiDAR localization (map_loc.py, 20 Hz) measures the pose itself (``pose_fix``): the
  drift of the others stays bounded.

Pure: every method takes the measurement's time; nothing reads a clock.
"""

from __future__ import annotations

import bisect
import math
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

N = 11
IX, IY, IYAW, IV, IW, IBG, IBA, IK, CX, CY, CYAW = range(N)


def wrap(a: float) -> float:
    return (a + math.pi) % (2.0 * math.pi) - math.pi


@dataclass(frozen=True)
class EkfParams:
    # IMU: a MEMS gyro's white noise (~0.005 rad/s per sample at 400 Hz) and accelerometer (~0.05 m/s^2).
    gyro_noise_rps: float = 0.005
    accel_noise_mps2: float = 0.05
    gyro_bias_walk: float = 1e-4  # rad/s per sqrt(s)
    accel_bias_walk: float = 1e-3  # m/s^2 per sqrt(s)
    # Without an IMU sample for this long the speed is a random walk of this strength.
    imu_timeout_s: float = 0.05
    speed_walk_mps2: float = 2.0
    yaw_rate_walk_rps2: float = 4.0
    # Wheel speeds from 8192-CPR counts over 4 ms are good to ~3 mm/s; the rest is tyre deformation.
    wheel_speed_noise_mps: float = 0.01
    # Prior on the effective wheel radius and its drift per sqrt(s). Zero (not estimated) unless an
    # absolute-ish source (LiDAR odometry) is fused: the IMU alone makes it barely observable and
    # a wandering scale costs more than it corrects. With LiDAR: 0.02 and 1e-4.
    wheel_scale_sigma: float = 0.0
    wheel_scale_walk: float = 0.0
    # Slip: the wheels' and the IMU's forward accelerations, each averaged over this window, differ
    # by more than the threshold. Noise over 100 ms: ~0.05 m/s^2 from the counts, ~0.01 from the IMU.
    slip_window_s: float = 0.1
    slip_accel_mps2: float = 0.15
    slip_hold_s: float = 0.1  # keep refusing wheel speeds this long after the last disagreement
    # Without a live IMU to compare with, a wheel speed that changes faster than any chair can (its
    # brakes: 1.6 m/s^2; a tyre spinning up on a wet floor: ~4) is a glitch or a slip all the same.
    glitch_accel_mps2: float = 6.0
    # LiDAR odometry between two scans (kiss-icp on a court hall: millimetres).
    lidar_pos_noise_m: float = 0.005
    lidar_yaw_noise_rad: float = 0.003
    lidar_gate_chi2: float = 16.3  # 3 degrees of freedom, 99.9%
    # Absolute pose fixes (map-based LiDAR localization): 3 degrees of freedom, 99.99%.
    pose_fix_gate_chi2: float = 21.1
    # A relock (the map said the filter drifted while confident) is a slip the acceleration test
    # missed (a wheel spinning steadily): wheel speeds are refused this long after it, so that the
    # speed rides on the IMU and the next fixes; about ten scans.
    relock_slip_hold_s: float = 0.5


class BaseEkf:
    def __init__(self, params: EkfParams | None = None, pose: tuple[float, float, float] = (0.0, 0.0, 0.0),
                 t: float = 0.0, pose_sigma: tuple[float, float, float] = (1e-3, 1e-3, 1e-3)) -> None:
        self.p = params or EkfParams()
        self.x = np.zeros(N)
        self.x[IX], self.x[IY], self.x[IYAW] = pose
        self.x[CX:] = self.x[IX:IYAW + 1]
        self.x[IK] = 1.0
        sx, sy, syaw = pose_sigma
        self.P = np.diag([sx ** 2, sy ** 2, syaw ** 2, 1e-4, 1e-4, 1e-4, 1e-2, self.p.wheel_scale_sigma ** 2,
                          sx ** 2, sy ** 2, syaw ** 2])
        self.t = t
        self.accel_in = 0.0
        self.t_imu = -math.inf
        self.slip_until = -math.inf
        self._wheel_hist: deque[tuple[float, float]] = deque()
        self._imu_hist: deque[tuple[float, float]] = deque()
        self.slip_events = 0
        self.wheel_updates = 0
        self.wheel_rejected = 0
        self.has_clone = False
        self.lidar_updates = 0
        self.lidar_rejected = 0
        self.fix_updates = 0
        self.fix_rejected = 0
        self.relocks = 0
        self.last_fix_chi2 = math.nan

    # --- prediction
    def predict(self, t: float) -> None:
        dt = t - self.t
        if dt <= 0.0:
            return
        p, x = self.p, self.x
        yaw, v = x[IYAW], x[IV]
        imu = t - self.t_imu <= p.imu_timeout_s
        a = (self.accel_in - x[IBA]) if imu else 0.0
        c, s = math.cos(yaw), math.sin(yaw)
        x[IX] += v * c * dt + 0.5 * a * c * dt * dt
        x[IY] += v * s * dt + 0.5 * a * s * dt * dt
        x[IYAW] = wrap(yaw + x[IW] * dt)
        x[IV] = v + a * dt
        F = np.eye(N)
        F[IX, IYAW], F[IX, IV] = -v * s * dt, c * dt
        F[IY, IYAW], F[IY, IV] = v * c * dt, s * dt
        F[IYAW, IW] = dt
        if imu:
            F[IV, IBA] = -dt
        Q = np.zeros(N)
        q_v = (p.accel_noise_mps2 if imu else p.speed_walk_mps2) ** 2 * dt
        Q[IV] = q_v
        Q[IX] = Q[IY] = q_v * dt * dt / 3.0
        Q[IW] = p.yaw_rate_walk_rps2 ** 2 * dt
        Q[IBG] = p.gyro_bias_walk ** 2 * dt
        Q[IBA] = p.accel_bias_walk ** 2 * dt
        Q[IK] = p.wheel_scale_walk ** 2 * dt
        self.P = F @ self.P @ F.T + np.diag(Q)
        self.t = t

    def _update(self, z: np.ndarray, h: np.ndarray, H: np.ndarray, R: np.ndarray, angle_rows: tuple[int, ...] = ()
                ) -> None:
        y = z - h
        for r in angle_rows:
            y[r] = wrap(float(y[r]))
        S = H @ self.P @ H.T + R
        K = np.linalg.solve(S, H @ self.P).T
        self.x = self.x + K @ y
        self.x[IYAW] = wrap(float(self.x[IYAW]))
        I_KH = np.eye(N) - K @ H
        self.P = I_KH @ self.P @ I_KH.T + K @ R @ K.T  # Joseph form: stays symmetric PSD

    # --- measurements
    def imu(self, t: float, gyro_z: float, accel_x: float) -> None:
        self.predict(t)
        self.accel_in = accel_x
        self.t_imu = t
        self._imu_hist.append((t, accel_x))
        H = np.zeros((1, N))
        H[0, IW] = H[0, IBG] = 1.0
        self._update(np.array([gyro_z]), np.array([self.x[IW] + self.x[IBG]]), H,
                     np.array([[self.p.gyro_noise_rps ** 2]]))

    def wheels(self, t: float, v_meas: float, omega_meas: float, track_m: float) -> bool:
        """Fuse wheel odometry; False (and slip raised) while its acceleration disagrees with the IMU's."""
        self.predict(t)
        p = self.p
        self._wheel_hist.append((t, v_meas))
        while len(self._wheel_hist) > 2 and self._wheel_hist[1][0] <= t - p.slip_window_s:
            self._wheel_hist.popleft()
        t_old, v_old = self._wheel_hist[0]
        while self._imu_hist and self._imu_hist[0][0] <= t_old:
            self._imu_hist.popleft()  # the same window as the wheels'
        imu_live = t - self.t_imu <= p.imu_timeout_s and bool(self._imu_hist)
        if t - t_old >= 0.5 * p.slip_window_s:
            a_wheel = (v_meas - v_old) / (t - t_old) / max(0.5, float(self.x[IK]))
            if imu_live:
                a_ref = sum(a for _, a in self._imu_hist) / len(self._imu_hist) - float(self.x[IBA])
                limit = p.slip_accel_mps2
            else:
                a_ref, limit = 0.0, p.glitch_accel_mps2
            if abs(a_wheel - a_ref) > limit:
                if t > self.slip_until:
                    self.slip_events += 1
                self.slip_until = t + p.slip_hold_s
        if t <= self.slip_until:
            self.wheel_rejected += 1
            return False
        k = float(self.x[IK])
        H = np.zeros((2, N))
        H[0, IV], H[0, IK] = k, self.x[IV]
        H[1, IW], H[1, IK] = k, self.x[IW]
        sw = p.wheel_speed_noise_mps
        R = np.diag([sw ** 2 / 2.0, 2.0 * sw ** 2 / track_m ** 2])
        self._update(np.array([v_meas, omega_meas]), np.array([k * self.x[IV], k * self.x[IW]]), H, R)
        self.wheel_updates += 1
        return True

    def slipping(self, t: float) -> bool:
        return t <= self.slip_until

    def clone(self) -> None:
        """Remember the pose now: the next LiDAR displacement is measured from here."""
        self.x[CX:] = self.x[IX:IYAW + 1]
        J = np.eye(N)
        J[CX:, :] = 0.0
        J[CX, IX] = J[CY, IY] = J[CYAW, IYAW] = 1.0
        self.P = J @ self.P @ J.T
        self.has_clone = True

    def lidar_delta(self, t: float, dx: float, dy: float, dyaw: float) -> None:
        """Fuse a displacement (in the clone's body frame) from the last clone to ``t``; then re-clone."""
        self.predict(t)
        if self.has_clone:
            x = self.x
            c, s = math.cos(x[CYAW]), math.sin(x[CYAW])
            ex, ey = x[IX] - x[CX], x[IY] - x[CY]
            h = np.array([c * ex + s * ey, -s * ex + c * ey, wrap(x[IYAW] - x[CYAW])])
            H = np.zeros((3, N))
            H[0, IX], H[0, IY], H[0, CX], H[0, CY] = c, s, -c, -s
            H[0, CYAW] = -s * ex + c * ey
            H[1, IX], H[1, IY], H[1, CX], H[1, CY] = -s, c, s, -c
            H[1, CYAW] = -c * ex - s * ey
            H[2, IYAW], H[2, CYAW] = 1.0, -1.0
            p = self.p
            R = np.diag([p.lidar_pos_noise_m ** 2, p.lidar_pos_noise_m ** 2, p.lidar_yaw_noise_rad ** 2])
            z = np.array([dx, dy, dyaw])
            y = z - h
            y[2] = wrap(float(y[2]))
            S = H @ self.P @ H.T + R
            if float(y @ np.linalg.solve(S, y)) > p.lidar_gate_chi2:
                self.lidar_rejected += 1  # a registration that failed: not a measurement
            else:
                self._update(z, h, H, R, angle_rows=(2,))
                self.lidar_updates += 1
        self.clone()

    def pose_fix(self, t: float, x: float, y: float, yaw: float, R: np.ndarray, *, relock: bool = False,
                 drift_mps: float = 0.0) -> bool:
        """Fuse an absolute pose (map-based LiDAR localization) with its covariance ``R`` (3x3).

        Chi-square gated against the filter's prediction: a fix the filter cannot have produced
        (a registration to the wrong wall, a wrong initial pose) is refused, counted, not fused.
        ``relock``: the caller has seen the map agree with itself against the filter for a while
        (the filter drifted while confident, e.g. through a slip): the filter's pose covariance is
        grown by the innovation so the fix is fused as what it is, not gated; its speed's variance by
        ``drift_mps`` squared (the rate at which the filter was drifting away from the map, along the
        heading), and the wheel speeds are held as slipping for ``relock_slip_hold_s``.
        """
        self.predict(t)
        H = np.zeros((3, N))
        H[0, IX] = H[1, IY] = H[2, IYAW] = 1.0
        z = np.array([x, y, yaw])
        h = self.x[[IX, IY, IYAW]].copy()
        innov = z - h
        innov[2] = wrap(float(innov[2]))
        if relock:
            self.P[:3, :3] += np.outer(innov, innov) + np.diag(np.square(innov))
            self.P[IV, IV] += drift_mps**2
            self.relocks += 1
            if t > self.slip_until:
                self.slip_events += 1
            self.slip_until = max(self.slip_until, t + self.p.relock_slip_hold_s)
        S = H @ self.P @ H.T + R
        self.last_fix_chi2 = float(innov @ np.linalg.solve(S, innov))
        if not relock and self.last_fix_chi2 > self.p.pose_fix_gate_chi2:
            self.fix_rejected += 1
            return False
        self._update(z, h, H, R, angle_rows=(2,))
        self.fix_updates += 1
        return True

    # --- output
    def state_at(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        """(state, covariance of x, y, yaw) extrapolated to ``t`` without changing the filter.

        The motion model's own prediction: the speed follows the last IMU acceleration (when the IMU
        is live at the filter's time), the yaw rate is held, the path is the arc they make.
        """
        x = self.x.copy()
        dt = max(0.0, t - self.t)
        if dt > 0.0:
            a = float(self.accel_in - x[IBA]) if self.t - self.t_imu <= self.p.imu_timeout_s else 0.0
            v0, w, yaw0 = float(x[IV]), float(x[IW]), float(x[IYAW])
            # A few sub-steps of the unicycle: exact enough for the 0-200 ms a lagged filter spans.
            n = 20 if not dt < 0.2 else max(1, math.ceil(dt / 0.01))
            h = dt / n
            px, py, yaw, v = float(x[IX]), float(x[IY]), yaw0, v0
            for _ in range(n):
                v1 = v + a * h
                if v * v1 < 0.0:  # braking ends at a stop, not in reverse
                    v1, a = 0.0, 0.0
                vm, ym = 0.5 * (v + v1), yaw + 0.5 * w * h
                px += vm * math.cos(ym) * h
                py += vm * math.sin(ym) * h
                v = v1
                yaw += w * h
            x[IX], x[IY], x[IYAW], x[IV] = px, py, wrap(yaw), v
        P3 = self.P[:3, :3].copy()
        P3 = 0.5 * (P3 + P3.T)
        return x, P3

    @property
    def pose(self) -> tuple[float, float, float]:
        return float(self.x[IX]), float(self.x[IY]), float(self.x[IYAW])


def extrapolate(x: np.ndarray, t0: float, t1: float, refs: Sequence[tuple[float, float, float]]) -> np.ndarray:
    """The state ``x`` at ``t0`` carried to ``t1`` by the commands issued in between.

    ``refs``: (time, forward speed, yaw rate) the planner asked of the chair, oldest first, each
    holding until the next. The chair follows its commands (the driver's feed-forward cancels the
    wheels' lag), so over a fusion lag its speed changes as they do: v(t) = v(t0) + ref(t) - ref(t0).
    A lagged filter extrapolated at constant speed or acceleration is off by the acceleration times
    the lag wherever the plan switches (0.3 m/s at a 120 ms lag when the chair starts braking).
    """
    x = x.copy()
    if t1 <= t0 or not refs or refs[0][0] > t0:
        return x  # no commands that cover the span: the caller extrapolates otherwise
    i = bisect.bisect_right([r[0] for r in refs], t0) - 1
    _, v_ref0, w_ref0 = refs[i]
    dv, dw = float(x[IV]) - v_ref0, float(x[IW]) - w_ref0
    px, py, yaw = float(x[IX]), float(x[IY]), float(x[IYAW])
    t = t0
    while t < t1:
        t_next = refs[i + 1][0] if i + 1 < len(refs) else t1
        t_next = min(max(t_next, t), t1)
        h = t_next - t
        v, w = refs[i][1] + dv, refs[i][2] + dw
        if h > 0.0:
            ym = yaw + 0.5 * w * h
            px += v * math.cos(ym) * h
            py += v * math.sin(ym) * h
            yaw += w * h
        t = t_next
        i = min(i + 1, len(refs) - 1)
    x[IX], x[IY], x[IYAW] = px, py, wrap(yaw)
    x[IV], x[IW] = refs[i][1] + dv, refs[i][2] + dw
    return x


class WheelOdometry:
    """Encoder counts (motor side) to wheel surface speeds; tolerant of resets and int32 wrap."""

    def __init__(self, cpr: int, gear_ratio: float, wheel_radius_m: float) -> None:
        self.m_per_count = 2.0 * math.pi * wheel_radius_m / (cpr * gear_ratio)
        self.last: tuple[float, int, int] | None = None

    def update(self, t: float, left: int, right: int, max_gap_s: float = 0.1) -> tuple[float, float] | None:
        last, self.last = self.last, (t, left, right)
        if last is None:
            return None
        dt = t - last[0]
        if dt <= 0.0 or dt > max_gap_s:
            return None
        dl = _wrap32(left - last[1])
        dr = _wrap32(right - last[2])
        return dl * self.m_per_count / dt, dr * self.m_per_count / dt


def _wrap32(d: int) -> int:
    d &= 0xFFFFFFFF
    return d - 0x100000000 if d & 0x80000000 else d
