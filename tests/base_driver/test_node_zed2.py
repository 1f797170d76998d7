"""The base driver with a real ZED2's IMU source: the simulated chair's IMU, encoded into the sensor
module's HID reports and read from a pseudo-terminal standing in for its hidraw node, drives the
filter as the simulated source does; a vanished device is reported while the driver runs on."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import pytest
from bd_world import ChairWorld, ChairWorldSettings
from bd_zed2 import TICK_S, FakeHidraw, report

from esther_base_driver.imu_source import SimImuSettings, SimImuSource, Zed2ImuSource, Zed2Settings, mount_matrix
from esther_base_driver.node import BaseDriverNode, BaseDriverSettings, ImuSettings, LidarSettings
from esther_base_driver.sim_mcu import SimMcuSettings
from esther_shared import schemas as s
from esther_stack.harness import Harness

DEVICE_OFFSET_S = -20.0  # the camera's clock runs this far ahead of the court's
MOUNT = ("+z", "-x", "-y")  # a camera with its z forward, x right, y down (the base's axes from its own)


class Rig:
    def __init__(self, imu: Any, tmp: Path | None = None) -> None:
        self.h = Harness(seed=3)
        self.world = self.h.add(ChairWorld, ChairWorldSettings())
        self.dev = FakeHidraw(tmp / "zed2-imu") if tmp is not None else None
        if isinstance(imu, Zed2Settings) and self.dev is not None:
            imu = imu.model_copy(update={"device_path": self.dev.link})
        settings = BaseDriverSettings(link=SimMcuSettings(rc_switch="autonomous"), imu=ImuSettings(source=imu),
                                      lidar=LidarSettings(enabled=False))
        self.node = self.h.add(BaseDriverNode, settings)
        bus = self.h.bus("test")
        k = self.h.nodes[0].ctx.keys
        self.keys = k
        self.bus = bus
        self.states: list[s.BaseState] = []
        bus.subscribe(k.base_state, lambda m, _k: self.states.append(m))
        self.goal_pub = bus.publisher(k.base_goal)
        self.rot = mount_matrix(MOUNT)
        self.written = 0
        if self.dev is not None:
            bus.subscribe(k.sim_chair_imu, self.encode)

    def encode(self, m: s.ImuSample, key: str) -> None:
        """The simulated IMU's sample as the camera's module reports it: its axes, its clock."""
        if self.dev is None or self.dev.master is None:
            return
        r = self.rot  # base = R imu, so imu = R^T base
        gyro = tuple(sum(r[j][i] * m.gyro[j] for j in range(3)) for i in range(3))
        accel = tuple(sum(r[j][i] * m.accel[j] for j in range(3)) for i in range(3))
        self.dev.write(report(round((m.stamp - DEVICE_OFFSET_S) / TICK_S), gyro, accel))  # type: ignore[arg-type]
        self.written += 1

    def request_autonomy(self) -> None:
        replies = self.bus.query(self.keys.mode_request, s.ModeRequest(stamp=self.h.now, mode=s.RobotMode.AUTONOMOUS,
                                                                       requester="ops"))
        self.h.run_for(0.0)
        assert len(replies) == 1 and replies[0].accepted

    def drive(self, x: float, seconds: float) -> None:
        for _ in range(int(seconds * 100)):
            self.goal_pub.put(s.BaseGoal(stamp=self.h.now, x=x, y=0.0, yaw=0.0, arrive_by=self.h.now + 2.0,
                                         flight_id=1))
            self.h.run_for(0.01)

    def error_m(self) -> float:
        st = self.world.plant.state
        est = self.states[-1]
        return math.hypot(est.x - st.x, est.y - st.y)

    def close(self) -> None:
        self.node.stop()
        if self.dev is not None:
            self.dev.close()


def dash(r: Rig) -> float:
    r.h.run_for(1.0)  # standing still: the filter learns the IMU biases
    r.request_autonomy()
    r.drive(1.5, 3.0)
    return r.error_m()


def test_zed2_reports_drive_the_filter_as_the_sim_imu_does(tmp_path: Path) -> None:
    sim = Rig(SimImuSettings())
    try:
        err_sim = dash(sim)
        assert isinstance(sim.node.imu_source, SimImuSource)
        fused_sim = sim.node.imu_fused
    finally:
        sim.close()
    r = Rig(Zed2Settings(mount_axes=MOUNT), tmp_path)
    try:
        err_zed = dash(r)
        src = r.node.imu_source
        assert isinstance(src, Zed2ImuSource)
        assert src.dropped == {} and r.node.imu_refused == 0
        # every report written became a sample, and the filter fused them (400 Hz over ~4 s)
        assert src.samples >= r.written - 2 and r.written > 1500
        assert r.node.imu_fused >= src.samples - 5 and r.node.imu_fused == pytest.approx(fused_sim, rel=0.02)
        # the camera's clock mapped onto the court's, to within a poll period
        off = src.device_clock.offset
        assert off is not None and abs(off - DEVICE_OFFSET_S) < 0.003
        st = r.world.plant.state
        print(f"1.5 m drive: final position error, sim IMU {err_sim * 100:.2f} cm, ZED2 reports {err_zed * 100:.2f} cm")
        assert st.x > 1.4 and err_zed <= 0.03 and err_zed <= err_sim + 0.01
        est = r.states[-1]
        assert abs(est.yaw - st.yaw) < 0.01
        h = r.node.health()
        assert h.level == s.HealthLevel.OK and "imu zed2:" in h.summary
        assert "imu_silent" not in est.faults
        # the camera unplugged: reported while the driver runs on the wheels
        assert r.dev is not None
        r.dev.unplug()
        n = len(r.states)
        r.h.run_for(0.5)
        assert not src.is_open and src.disconnects == 1
        assert "imu_silent" in r.states[-1].faults and len(r.states) >= n + 45
        h = r.node.health()
        assert h.level == s.HealthLevel.DEGRADED and "no sample" in h.summary
        assert str(r.dev.link) in h.last_error
        # plugged back in: reopened (back-off 0.5, 1 s), the samples flow again
        r.dev.plug()
        r.h.run_for(1.2)
        assert src.is_open and "imu_silent" not in r.states[-1].faults
        assert r.node.health().level == s.HealthLevel.OK
    finally:
        r.close()


def test_missing_device_is_reported_and_retried(tmp_path: Path) -> None:
    r = Rig(Zed2Settings(device_path=tmp_path / "hidraw7"))
    try:
        r.h.run_for(0.5)
        assert r.node.imu_source is None
        h = r.node.health()
        assert h.level == s.HealthLevel.DEGRADED and f"{tmp_path / 'hidraw7'} does not exist" in h.last_error
        assert "imu_silent" in r.states[-1].faults and len(r.states) >= 45  # running without the IMU
        dev = FakeHidraw(tmp_path / "hidraw7")
        try:
            r.h.run_for(1.1)  # retried every link_retry_s
            assert isinstance(r.node.imu_source, Zed2ImuSource) and r.node.imu_source.is_open
        finally:
            dev.close()
    finally:
        r.close()
