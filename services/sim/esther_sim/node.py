"""The simulated world as a service: physics on a fine step, truth on simulation-only keys, and the
drivers' hardware links (ODrive motor setpoints, WAM joint setpoints) consumed as on a court."""

from __future__ import annotations

from typing import ClassVar, Literal

from pydantic import Field

from esther_shared import schemas as s
from esther_shared.bus.core import Publisher
from esther_shared.node import Node, ServiceSettings
from esther_sim.feeder import load_scenario
from esther_sim.world import ModelRigsConfig, Phase, World, WorldConfig


class WorldSettings(ServiceSettings):
    scenario: str = Field(default="court-8m", description="scenario name (court-8m, ...) or a YAML file path")
    trials: int = Field(default=15, ge=0, description="balls to feed (0: for ever); the paper ran 15")
    # Every output keeps its own rate and true time inside a tick (ball events, sensor samples, arm
    # feedback at 500 Hz), so 200 Hz is enough; the racket's path is interpolated across a tick for contact.
    tick_rate_hz: float = Field(default=200.0, gt=10.0, le=5000.0)
    first_launch_s: float = Field(default=5.0, ge=0.0, description="time for every service to come up")
    gap_s: float = Field(default=4.0, ge=0.5, description="from an outcome to the next launch")
    truth_rate_hz: float = Field(default=250.0, gt=0.0, le=2000.0, description="rigs interpolate the ball from it")
    # The WAM's controller runs at 500 Hz; the real-time match on two cores halves it (match.real_time).
    arm_feedback_rate_hz: float = Field(default=500.0, gt=0.0, le=2000.0)
    with_lidar: bool = Field(default=True, description="LiDAR scans cost ~ms each; off for fast benchmarks")
    # Detections from a noise model instead of camera rigs rendering images: none, stereo (the rigs'
    # own anisotropic model) or original (ESTHER's documented quadratic model).
    model_detections: Literal["none", "stereo", "original"] = "none"
    model_resolution: Literal["2K", "FHD", "HD", "VGA"] = "FHD"
    rig_layout: str = Field(default="court", description="rig layout name or YAML path")
    # The feeder waits for the robot: launches start first_launch_s after autonomous mode is on.
    wait_for_autonomous: bool = True
    # Set: trial n's ball is drawn from (launch_seed, n) alone, the same ball in a run of any length
    # or in a block of trials run apart (the benchmark's parallel blocks). Unset: one stream from the seed.
    launch_seed: int | None = Field(default=None, ge=0)
    first_trial: int = Field(default=1, ge=1, description="number of the first launch")


class WorldNode(Node):
    service: ClassVar[str] = "sim"
    settings_model = WorldSettings

    def start(self) -> None:
        st: WorldSettings = self.settings  # type: ignore[assignment]
        k = self.ctx.keys
        scenario = load_scenario(st.scenario)
        model = (ModelRigsConfig(noise=st.model_detections, layout=st.rig_layout, resolution=st.model_resolution)
                 if st.model_detections != "none" else None)
        cfg = WorldConfig(trials=st.trials, first_launch_s=st.first_launch_s, gap_s=st.gap_s,
                          truth_rate_hz=st.truth_rate_hz, arm_feedback_rate_hz=st.arm_feedback_rate_hz,
                          with_lidar=st.with_lidar, model_rigs=model,
                          wait_for_autonomous=st.wait_for_autonomous, launch_seed=st.launch_seed,
                          first_trial=st.first_trial)
        self.world = World(scenario, self.ctx.rng, cfg, t0=self.ctx.clock.now())
        self.pubs: dict[str, Publisher[s.Message]] = {
            name: self.ctx.bus.publisher(getattr(k, name))
            for name in ("sim_chair_encoders", "sim_chair_imu", "sim_lidar", "sim_arm_feedback", "sim_truth",
                         "trial_events")
        }
        if self.world.model_rigs is not None:
            for rig in self.world.model_rigs.ids:
                self.pubs[f"detection/{rig}"] = self.ctx.bus.publisher(k.detection(rig))  # type: ignore[arg-type]
        self.ctx.bus.subscribe(k.sim_chair_motor, lambda m, key: self.world.on_chair_motor(m))
        self.ctx.bus.subscribe(k.sim_arm_setpoint, lambda m, key: self.world.on_arm_setpoint(m, self.ctx.clock.now()))
        self.ctx.bus.subscribe(k.mode, lambda m, key: self.world.on_mode(m, self.ctx.clock.now()))
        self._motors_stale = False
        self._rest_logged = True
        self.ctx.scheduler.call_every(1.0 / st.tick_rate_hz, self.tick)

    def tick(self) -> None:
        now = self.ctx.clock.now()
        for name, msg in self.world.advance(now).messages:
            self.pubs[name].put(msg)
        self._watch_motors(now)

    def _watch_motors(self, now: float) -> None:
        """Log the chair's ODrive watchdog and the chair at rest after it: when the motor setpoints stop
        (the base driver or the bus lost) the bus cannot tell, so the log is the record."""
        chair = self.world.chair
        stale = chair.setpoint_stale(now)
        if stale != self._motors_stale:
            self._motors_stale = stale
            self._rest_logged = not stale
            if stale:
                self.ctx.log.warning("chair motors: no setpoint for the ODrive watchdog's time, motors to zero "
                                     "(chair at %.2f m/s)", chair.state.v)
            else:
                self.ctx.log.info("chair motors: setpoints again")
        if stale and not self._rest_logged and abs(chair.state.v) < 0.01 and abs(chair.state.omega) < 0.01:
            self._rest_logged = True
            self.ctx.log.warning("chair at rest after the ODrive watchdog")

    @property
    def done(self) -> bool:
        return self.world.phase == Phase.DONE

    def health(self) -> s.Health:
        h = super().health()
        w = self.world
        return h.model_copy(update={"summary": f"{w.phase.value}: {w.trials_done} trials done, {w.contacts} contacts"})
