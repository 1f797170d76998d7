"""A minimal simulated court for the base driver's tests: the sim chair plant and its sensors on the bus."""

from __future__ import annotations

from typing import Any, ClassVar

from esther_shared import schemas as s
from esther_shared.node import Node, ServiceSettings
from esther_sim.chair import ChairPlant, ChairPlantParams
from esther_sim.sensors import ChairWithSensors


class ChairWorldSettings(ServiceSettings):
    step_s: float = 0.0025
    with_lidar: bool = False
    friction_variation: float = 0.05
    x: float = 0.0
    y: float = 0.0
    yaw: float = 0.0


class ChairWorld(Node):
    service: ClassVar[str] = "bd_world"
    settings_model = ChairWorldSettings

    def start(self) -> None:
        st: Any = self.settings
        k = self.ctx.keys
        params = ChairPlantParams(friction_variation=st.friction_variation)
        self.plant = ChairPlant(params, self.ctx.rng, x=st.x, y=st.y, yaw=st.yaw, t=self.ctx.clock.now())
        self.sensors = ChairWithSensors(self.plant, self.ctx.rng, with_lidar=st.with_lidar)
        self.pubs = {
            s.EncoderSample: self.ctx.bus.publisher(k.sim_chair_encoders),
            s.ImuSample: self.ctx.bus.publisher(k.sim_chair_imu),
            s.LidarScan: self.ctx.bus.publisher(k.sim_lidar),
        }
        self.motor_msgs = 0
        self.ctx.bus.subscribe(k.sim_chair_motor, self.on_motor)
        self.ctx.scheduler.call_every(st.step_s, self.tick)
        self.trace: list[tuple[float, float, float, float, float, bool]] = []

    def on_motor(self, msg: s.ChairMotorCommand, key: str) -> None:
        self.motor_msgs += 1
        self.plant.command_msg(msg)

    def tick(self) -> None:
        for m in self.sensors.advance(self.ctx.clock.now()):
            self.pubs[type(m)].put(m)  # type: ignore[index]
        st = self.plant.state
        self.trace.append((st.t, st.x, st.y, st.yaw, st.v, any(st.slipping)))
