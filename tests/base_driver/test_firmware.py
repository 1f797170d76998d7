"""The firmware's logic on the host: RC modes, watchdog, manual driving, E-stop latches, ODrive lines."""

from __future__ import annotations

import math

import pytest
from bd_fakes import Rig, fw

from esther_base_driver import protocol as p

K = 20.0 / (2 * math.pi)  # wheel rad/s -> motor rev/s


def cmd(r: Rig, seq: int, left: float, right: float, *, enable: bool = True, estop: bool = False) -> None:
    r.host.inbox += p.WheelCommand(seq, left, right, enable=enable, estop=estop).encode()


@pytest.mark.parametrize(
    ("widths", "mode", "fault"),
    [
        ([1500, 1500, 1000, 1000], fw.MODE_IDLE, 0),
        ([1500, 1500, 1290, 1000], fw.MODE_IDLE, 0),
        ([1500, 1500, 1500, 1000], fw.MODE_MANUAL, 0),
        ([1500, 1500, 1710, 1000], fw.MODE_AUTONOMOUS, 0),
        ([1500, 1500, 2000, 1000], fw.MODE_AUTONOMOUS, 0),
        ([1500, 1500, 2000, 1900], fw.MODE_ESTOP, fw.F_ESTOP_SWITCH),
        ([1500, 1500, 2000, None], fw.MODE_ESTOP, fw.F_RC_LOST),
        ([None, None, None, None], fw.MODE_ESTOP, fw.F_RC_LOST),
        ([1500, 2500, 2000, 1000], fw.MODE_ESTOP, fw.F_RC_RANGE),
        ([1500, 1500, 600, 1000], fw.MODE_ESTOP, fw.F_RC_RANGE),
        ([1500, 1500, 2000], fw.MODE_ESTOP, fw.F_RC_LOST),
    ],
)
def test_rc_bands(widths: list[int | None], mode: int, fault: int) -> None:
    m, f = fw.rc_decode(widths, fw.Config())
    assert m == mode and f == fault


def test_boot_needs_the_switch_through_idle() -> None:
    r = Rig()
    r.rc.w[2] = 2000
    cmd(r, 1, 3.0, 3.0)
    r.step(3)
    assert r.fw.mode == fw.MODE_IDLE and r.fw.faults & fw.F_NEEDS_IDLE
    assert r.odrive.velocity == [0.0, 0.0] and r.odrive.state == [1, 1]  # de-energized in idle
    r.to_autonomous()
    cmd(r, 2, 3.0, -3.0)
    r.step()
    assert r.fw.mode == fw.MODE_AUTONOMOUS and r.odrive.state == [8, 8]
    assert r.odrive.velocity == pytest.approx([3.0 * K, -3.0 * K], abs=1e-3)


def test_autonomous_needs_the_host_enable_flag() -> None:
    r = Rig()
    r.to_autonomous()
    cmd(r, 1, 3.0, 3.0, enable=False)
    r.step()
    assert r.fw.wheel == [0.0, 0.0]


def test_watchdog_zeroes_the_wheels_after_the_timeout() -> None:
    r = Rig(watchdog_timeout_ms=200)
    r.to_autonomous()
    seq = 0
    for _ in range(25):  # commands at 125 Hz
        seq += 1
        cmd(r, seq, 4.0, 4.0)
        r.step(2)
    last_cmd_us = r.fw.last_cmd_us
    assert r.fw.wheel == [4.0, 4.0]
    zero_at = None
    for _ in range(100):
        r.step()
        if r.odrive.velocity == [0.0, 0.0]:
            zero_at = r.t_us - r.fw.cfg.loop_period_us
            break
    assert zero_at is not None
    assert 200_000 < zero_at - last_cmd_us <= 200_000 + r.fw.cfg.loop_period_us
    assert r.fw.faults & fw.F_WATCHDOG and r.fw.mode == fw.MODE_AUTONOMOUS
    # fresh commands resume motion
    cmd(r, seq + 1, 1.0, 1.0)
    r.step()
    assert r.fw.wheel == [1.0, 1.0]


def test_rc_estop_stops_at_once_and_releases_only_through_idle() -> None:
    r = Rig()
    r.to_autonomous()
    cmd(r, 1, 5.0, 5.0)
    r.step()
    r.rc.w[3] = 2000
    cmd(r, 2, 5.0, 5.0)
    r.step()
    assert r.fw.mode == fw.MODE_ESTOP and r.odrive.velocity == [0.0, 0.0]
    assert r.odrive.state == [8, 8]  # E-stop brakes actively (closed loop at zero)
    r.rc.w[3] = 1000
    cmd(r, 3, 5.0, 5.0)
    r.step()
    assert r.fw.mode == fw.MODE_IDLE and r.fw.wheel == [0.0, 0.0]
    r.to_autonomous()
    cmd(r, 4, 5.0, 5.0)
    r.step()
    assert r.fw.mode == fw.MODE_AUTONOMOUS and r.fw.wheel == [5.0, 5.0]


def test_lost_rc_signal_is_an_estop() -> None:
    r = Rig()
    r.to_autonomous()
    cmd(r, 1, 5.0, 5.0)
    r.step()
    r.rc.w = [None, None, None, None]
    cmd(r, 2, 5.0, 5.0)
    r.step()
    assert r.fw.mode == fw.MODE_ESTOP and r.fw.faults & fw.F_RC_LOST and r.fw.wheel == [0.0, 0.0]


def test_host_estop_latches_until_the_host_is_idle() -> None:
    r = Rig()
    r.to_autonomous()
    cmd(r, 1, 5.0, 5.0, estop=True)
    r.step()
    assert r.fw.mode == fw.MODE_ESTOP and r.fw.faults & fw.F_HOST_ESTOP
    cmd(r, 2, 5.0, 5.0, enable=True)  # enable alone does not release it
    r.step()
    assert r.fw.mode == fw.MODE_ESTOP
    cmd(r, 3, 0.0, 0.0, enable=False)
    r.step()
    assert r.fw.mode == fw.MODE_AUTONOMOUS and r.fw.wheel == [0.0, 0.0]
    cmd(r, 4, 2.0, 2.0, enable=True)
    r.step()
    assert r.fw.wheel == [2.0, 2.0]


def test_manual_sticks_drive_with_ramps_and_limits() -> None:
    r = Rig()
    r.rc.w[2] = 1000
    r.step()
    r.rc.w[2] = 1500
    r.rc.w[1] = 2000  # full throttle
    cfg = r.fw.cfg
    r.step()
    dv = cfg.manual_accel_mps2 / cfg.wheel_radius_m * cfg.loop_period_us * 1e-6
    assert r.fw.wheel == pytest.approx([dv, dv])
    r.step(500)
    target = cfg.manual_speed_mps / cfg.wheel_radius_m
    assert r.fw.wheel == pytest.approx([target, target])
    r.rc.w[1] = 1510  # inside the dead band
    r.rc.w[0] = 2000  # full right stick: spin in place to the right (yaw rate < 0: left wheel forward)
    r.step(800)
    w = cfg.manual_yaw_rate_rps * cfg.track_m / 2 / cfg.wheel_radius_m
    assert r.fw.wheel == pytest.approx([w, -w])


def test_speed_clamp_and_odrive_lines() -> None:
    r = Rig(max_wheel_rad_s=10.0, axis_sign=(1, -1))
    r.to_autonomous()
    cmd(r, 1, 50.0, 1.0)
    r.odrive.counts = [100, -200]
    r.step()
    assert r.fw.wheel == [10.0, 1.0] and r.fw.faults & fw.F_LIMITED
    assert r.odrive.velocity == pytest.approx([10.0 * K, -1.0 * K], abs=1e-3)
    assert r.fw.counts == [100, 200]
    assert "v 0 %.4f" % (10.0 * K) in r.odrive.lines


def test_odrive_silence_is_a_fault() -> None:
    r = Rig()
    r.odrive.answer = False
    r.step()
    assert r.fw.faults & fw.F_ODRIVE


def test_unknown_setting_is_refused() -> None:
    with pytest.raises(ValueError, match="bogus"):
        fw.Config(bogus=1)
