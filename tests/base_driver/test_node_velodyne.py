"""The base driver with a real Puck's LiDAR source: UDP packets of a scan of the simulated hall reach
the map localization; silence and a taken port are reported while the driver keeps running."""

from __future__ import annotations

import math
import socket

import numpy as np
from bd_vlp16 import ELEVATION_DEG, PuckStream, Scene
from bd_world import ChairWorld, ChairWorldSettings
from numpy.typing import NDArray

from esther_base_driver.lidar_source import VelodyneSettings, VelodyneSource
from esther_base_driver.node import BaseDriverNode, BaseDriverSettings, LidarSettings
from esther_base_driver.sim_mcu import SimMcuSettings
from esther_shared import schemas as s
from esther_sim.sensors import LidarModel, LidarParams, load_map
from esther_stack.harness import Harness

SENSOR_OFFSET_S = 1234.5  # the Puck's clock (seconds past its hour) runs this far behind the court's


def hall_scene(pose: tuple[float, float, float], rng: np.random.Generator) -> Scene:
    """The simulated hall seen from the chair at ``pose`` (the sim world's LiDAR model's true ranges)."""
    params = LidarParams()
    model = LidarModel(load_map(), params, rng)
    x, y, yaw = pose
    mx, my, mz = params.mount_xyz_m
    origin = (x + math.cos(yaw) * mx - math.sin(yaw) * my, y + math.sin(yaw) * mx + math.cos(yaw) * my, mz)
    ring_of_laser = [(e + 15) // 2 for e in ELEVATION_DEG]  # the model's rings: -15..15 deg by 2

    def scene(az_deg: NDArray[np.float64]) -> NDArray[np.float64]:
        # the Puck's azimuth is clockwise; the model's headings counter-clockwise in the world
        heading = yaw + params.mount_yaw_rad - np.radians(az_deg)
        r = model.ranges(np.tile(origin, (len(az_deg), 1)), heading)
        return r[:, ring_of_laser]

    return scene


class Rig:
    def __init__(self, port: int = 0) -> None:
        self.h = Harness(seed=5)
        self.world = self.h.add(ChairWorld, ChairWorldSettings())
        lidar = LidarSettings(source=VelodyneSettings(host="127.0.0.1", port=port))
        self.node = self.h.add(BaseDriverNode, BaseDriverSettings(link=SimMcuSettings(rc_switch="autonomous"),
                                                                  lidar=lidar))
        self.states: list[s.BaseState] = []
        bus = self.h.bus("test")
        bus.subscribe(self.h.nodes[0].ctx.keys.base_state, lambda m, _k: self.states.append(m))
        self.tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)

    @property
    def source(self) -> VelodyneSource:
        src = self.node.lidar_source
        assert isinstance(src, VelodyneSource)
        return src

    def stream(self, stream: PuckStream, seconds: float) -> None:
        """Send the Puck's packets as the court's clock reaches their times."""
        t_end = self.h.now + seconds
        while self.h.now < t_end:
            t_sensor = stream.sensor_time_s(stream.k)
            self.h.run_for(max(0.0, t_sensor + SENSOR_OFFSET_S - self.h.now))
            _, data = stream.next()
            self.tx.sendto(data, self.source.address)


def test_scans_of_the_hall_reach_the_map_localization() -> None:
    r = Rig()
    try:
        r.h.run_for(1.0)
        # no packets yet: reported, and the driver runs on wheels and IMU
        h = r.node.health()
        assert h.level == s.HealthLevel.DEGRADED and "no scan" in h.summary and "no LiDAR scan" in h.last_error
        assert "lidar_silent" in r.states[-1].faults and len(r.states) >= 95
        assert r.node.ekf.fix_updates == 0
        t0 = r.h.now
        stream = PuckStream(hall_scene((0.0, 0.0, 0.0), np.random.default_rng(1)), az0_deg=90.0,
                            t0_us=round((t0 - SENSOR_OFFSET_S) * 1e6))
        r.stream(stream, 0.6)
        r.h.run_for(0.05)
        src = r.source
        assert src.dropped == {} and src.scans >= 10, src.summary()
        ml = r.node.map_loc
        assert ml is not None and ml.fixes >= 10 and not ml.refused, ml.refused
        assert r.node.ekf.fix_updates >= 10
        x, y, yaw = r.node.ekf.pose
        assert math.hypot(x, y) < 0.01 and abs(yaw) < 0.005  # the chair stands at the origin
        h = r.node.health()
        assert h.level == s.HealthLevel.OK and "lidar velodyne: scans" in h.summary
        assert "lidar_silent" not in r.states[-1].faults
        # the Puck's clock (known modulo its hour) mapped onto the court's, to within a poll period
        off = src.puck_clock.offset
        assert off is not None and abs(math.remainder(off - SENSOR_OFFSET_S, 3600.0)) < 0.006
        # the sensor unplugged: reported again after the timeout
        r.h.run_for(0.6)
        assert "lidar_silent" in r.states[-1].faults and r.node.health().level == s.HealthLevel.DEGRADED
    finally:
        r.tx.close()
        r.node.stop()


def test_port_in_use_is_reported_and_retried() -> None:
    holder = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    holder.bind(("127.0.0.1", 0))
    port = holder.getsockname()[1]
    r = Rig(port=port)
    try:
        r.h.run_for(0.5)
        assert r.node.lidar_source is None
        h = r.node.health()
        assert h.level == s.HealthLevel.DEGRADED and f"127.0.0.1:{port}" in h.last_error
        assert len(r.states) >= 45  # the driver runs without LiDAR
        holder.close()
        r.h.run_for(1.1)  # retried every link_retry_s
        assert r.node.lidar_source is not None and r.source.address == ("127.0.0.1", port)
    finally:
        holder.close()
        r.tx.close()
        r.node.stop()
