"""The localization EKF on synthetic measurements: slip detection, LiDAR displacements, odometry."""

from __future__ import annotations

import math

import numpy as np
import pytest

from esther_base_driver.localization import BaseEkf, EkfParams, WheelOdometry
from esther_shared.robot import CHAIR

T = CHAIR.track_m


def run(accel_profile, wheel_bias, lidar: bool, seconds: float = 3.0, seed: int = 0):  # type: ignore[no-untyped-def]
    """Straight motion with an acceleration profile; the wheels read ``wheel_bias(t, v)`` too fast."""
    rng = np.random.default_rng(seed)
    ekf = BaseEkf(EkfParams(wheel_scale_sigma=0.02, wheel_scale_walk=1e-4) if lidar else None, t=0.0)
    x = v = 0.0
    t = 0.0
    dt = 0.0025  # IMU rate
    last_scan_x, next_scan = 0.0, 0.05
    k = 0
    a = 0.0
    while t < seconds:
        a += (accel_profile(t) - a) * (1.0 - math.exp(-dt / 0.05))  # the wheels' 50 ms response
        t += dt
        x += v * dt + 0.5 * a * dt * dt
        v += a * dt
        ekf.imu(t, rng.normal(0, 0.005), a + rng.normal(0, 0.03))
        k += 1
        if k % 3 == 0:  # ~133 Hz of wheel speeds, enough here
            vw = v + wheel_bias(t, v) + rng.normal(0, 0.002)  # 8192-CPR counts over 4 ms: ~2 mm/s
            ekf.wheels(t, vw, 0.0, T)
        if lidar and t >= next_scan:
            ekf.lidar_delta(t, x - last_scan_x + rng.normal(0, 0.003), rng.normal(0, 0.003), 0.0)
            last_scan_x, next_scan = x, next_scan + 0.05
    return ekf, x


def dash(t: float) -> float:
    """Half a second at rest (the filter learns the IMU's bias), then a 1 s push and a hard stop."""
    t -= 0.5
    return 0.0 if t < 0.0 else 1.42 if t < 1.0 else (-1.6 if t < 1.0 + 1.42 / 1.6 else 0.0)


def test_wheels_alone_track_a_dash_without_slip() -> None:
    ekf, x = run(dash, lambda t, v: 0.0, lidar=False)
    assert ekf.pose[0] == pytest.approx(x, abs=0.01)
    assert ekf.slip_events == 0


def test_spinning_wheels_are_detected_and_refused() -> None:
    def spin(t: float, v: float) -> float:
        """The tyres spin up 0.3 m/s^2 faster than the chair during the push, then grip within 0.2 s."""
        if 0.5 < t <= 1.5:
            return 0.3 * (t - 0.5)
        return max(0.0, 0.3 * (1.0 - (t - 1.5) / 0.2)) if t > 1.5 else 0.0

    ekf, x = run(dash, spin, lidar=False)
    assert ekf.slip_events >= 1 and ekf.wheel_rejected > 0
    assert ekf.pose[0] == pytest.approx(x, abs=0.03)


def test_lidar_displacements_correct_a_biased_odometry() -> None:
    def bias(t: float, v: float) -> float:
        return 0.03 * v  # a 3% wrong wheel radius: no slip to detect, just drift

    no_lidar, x = run(dash, bias, lidar=False)
    with_lidar, x2 = run(dash, bias, lidar=True)
    assert x == pytest.approx(x2)
    err_wheels = abs(no_lidar.pose[0] - x)
    err_fused = abs(with_lidar.pose[0] - x)
    assert err_wheels > 0.03
    assert err_fused < 0.5 * err_wheels
    assert with_lidar.lidar_updates > 40


def test_a_failed_registration_is_gated_out() -> None:
    ekf = BaseEkf(t=0.0)
    ekf.clone()
    for i in range(1, 41):
        t = i * 0.0025
        ekf.imu(t, 0.0, 0.0)
        ekf.wheels(t, 0.0, 0.0, T)
    ekf.lidar_delta(0.1, 1.5, 0.0, 0.0)  # "moved 1.5 m in 0.1 s" while standing still
    assert ekf.lidar_rejected == 1 and abs(ekf.pose[0]) < 1e-3


def test_wheel_odometry_handles_int32_wrap_and_gaps() -> None:
    odo = WheelOdometry(8192, 20.0, 0.3225)
    assert odo.update(0.0, 2**31 - 10, 0) is None
    vl, vr = odo.update(0.004, -(2**31) + 10, 0)  # type: ignore[misc]
    assert vl == pytest.approx(20 * odo.m_per_count / 0.004) and vr == 0.0
    assert odo.update(1.0, 0, 0) is None  # a gap: no speed from it
    assert math.isfinite(odo.m_per_count)


def test_a_wheel_speed_spike_without_the_imu_is_refused() -> None:
    """The IMU's samples are late (a loaded host) when the wheels report a jump no chair can make:
    the filter keeps its speed rather than take the spike."""
    ekf = BaseEkf(t=0.0)
    t = 0.0
    for _ in range(100):  # 0.4 s at 0.5 m/s, wheels only
        t += 0.004
        ekf.wheels(t, 0.5, 0.0, T)
    assert ekf.x[3] == pytest.approx(0.5, abs=0.01)
    ekf.wheels(t + 0.004, 9.0, 0.0, T)  # counts held through a gap, then all at once
    assert ekf.wheel_rejected == 1 and ekf.slip_events == 1
    assert ekf.x[3] == pytest.approx(0.5, abs=0.05)


def test_extrapolation_follows_the_commands_sent_over_the_lag() -> None:
    """A lagged filter carried forward by the planner's commands: exact for a chair that follows them."""
    from esther_base_driver.localization import IV, IW, IX, IY, N, extrapolate

    x = np.zeros(N)
    x[IV] = 1.0
    # accelerating at 1.3 m/s^2 until t=0.05, then braking at 1.4 m/s^2 (ticks of 4 ms)
    refs = []
    v = 1.0
    for i in range(31):
        t = i * 0.004
        refs.append((t, v, 0.0))
        v += (1.3 if t < 0.05 else -1.4) * 0.004
    out = extrapolate(x, 0.0, 0.12, refs)
    exact_x = sum(r[1] * 0.004 for r in refs[:30])
    assert abs(out[IX] - exact_x) < 1e-9 and out[IY] == 0.0
    assert abs(out[IV] - refs[30][1]) < 1e-12 and out[IW] == 0.0
    # an offset between the filter and the plan (the chair 0.1 m/s behind it) is carried along
    x[IV] = 0.9
    out2 = extrapolate(x, 0.0, 0.12, refs)
    assert abs(out2[IV] - (refs[30][1] - 0.1)) < 1e-12
    # no commands covering the start: unchanged
    assert (extrapolate(x, -1.0, 0.12, refs) == x).all()
