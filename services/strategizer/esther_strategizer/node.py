"""The strategizer as a service: bus I/O around :class:`esther_strategizer.core.StrategizerCore`."""

from __future__ import annotations

import math
from typing import ClassVar

from pydantic import BaseModel, ConfigDict, Field

from esther_shared import schemas as s
from esther_shared.logs import event
from esther_shared.node import Node, ServiceSettings
from esther_shared.robot import CHAIR, MIN_CONTACT_HEIGHT_M
from esther_strategizer.core import CoreConfig, Outputs, StrategizerCore
from esther_strategizer.intercept import InterceptConfig
from esther_strategizer.stroke import StrokeShape


class StrokeSettings(BaseModel):
    """The FEG's shape (REFERENCE.md, the original code's forehand)."""

    model_config = ConfigDict(extra="forbid")

    # The base yaw's top speed (its limit): the largest share of the racket speed.
    base_yaw_speed_rps: float = Field(default=3.9, gt=0.0, le=3.9)
    # Elbow +0.9 -> 0 -> -0.9 rad: the original's swing, peaking at 6.22 rad/s at its acceleration limit.
    elbow_swing_rad: float = Field(default=0.9, gt=0.0, le=0.9)
    # Upward shoulder speed through contact: lifts the ball without eating the shoulder's range.
    shoulder_pitch_speed_rps: float = Field(default=2.0, gt=0.0, le=6.3)
    # Cruise window of the shoulder around contact: contact-time errors of +-50 ms keep the same speed.
    shoulder_cruise_ms: float = Field(default=100.0, ge=0.0, le=400.0)
    # The shoulder swings at this share of its acceleration limit; the rest retargets it in the swing
    # to the height the bounce reveals (0.7: corrections of ~10 cm until ~0.15 s before contact).
    shoulder_accel_fraction: float = Field(default=0.7, gt=0.1, le=1.0)
    # -pi/2 turns the elbow's axis so that its swing adds to the base yaw's (computed in the tests).
    shoulder_yaw_rad: float = -math.pi / 2
    # The original's fixed wrist (wrist yaw -0.9, wrist pitch 0); palm yaw sets the face per stroke.
    wrist_yaw_rad: float = -0.9
    wrist_pitch_rad: float = 0.0
    # Moves to the swing's start use this share of each joint's limits: margin for tracking.
    prep_speed_fraction: float = Field(default=0.7, gt=0.0, le=1.0)
    prep_accel_fraction: float = Field(default=0.7, gt=0.0, le=1.0)
    # ... unless that is too slow for the ball: then at this share (the driver's limits, as the swing).
    # A court-8m ball 2 s in the air came at 1.26 m with 246 ms left for base yaw's 260 ms at 0.7.
    prep_urgent_fraction: float = Field(default=1.0, gt=0.0, le=1.0)


class StrategizerSettings(ServiceSettings):
    stroke: StrokeSettings = Field(default_factory=StrokeSettings)
    # Facing +y the differential chair drives straight along the baseline, the way balls spread.
    chair_yaw_rad: float = math.pi / 2
    # Returns go deep down the middle of the far court unless told otherwise.
    aim_point_m: tuple[float, float, float] = (20.0, 0.0, 0.0)
    # Apparent COR at the string centre (REFERENCE.md): the planner's own impact law for the face angle.
    racket_cor: float = Field(default=0.45, ge=0.0, le=1.0)
    # Aiming by contact timing shifts the base-yaw swing; beyond 0.5 rad it runs into the joint's range.
    max_aim_yaw_rad: float = Field(default=0.5, ge=0.0, le=1.4)
    # The original code's floor for contact heights.
    min_contact_height_m: float = Field(default=MIN_CONTACT_HEIGHT_M, ge=0.3)
    # Court-8m balls cross the plane at 1.36 m on average (REFERENCE.md): the ready pose aims there.
    nominal_contact_height_m: float = Field(default=1.36, gt=0.5, lt=2.0)
    # The fusion predicts at 100 Hz: a prediction older than 15 periods means it has stalled.
    prediction_max_age_ms: float = Field(default=150.0, gt=0.0)
    # A new trajectory starts this far ahead of now: it must reach the driver before its start.
    command_lead_ms: float = Field(default=20.0, ge=2.0, le=200.0)
    # Arm replanning stops this long before the trigger; after it the stroke is frozen.
    replan_cutoff_ms: float = Field(default=30.0, ge=0.0)
    # The chair's goal is refined until this long before contact (a chair still moving shakes the swing).
    base_cutoff_ms: float = Field(default=300.0, ge=0.0)
    # Replans that move the contact less than these are not sent (the arm would not notice).
    replan_min_change_mm: float = Field(default=2.0, ge=0.0)
    replan_min_change_ms: float = Field(default=1.0, ge=0.0)
    # The chair's autonomous acceleration/deceleration (paper) and the local planner's speed (code).
    chair_accel_mps2: float = Field(default=CHAIR.accel_mps2, gt=0.0)
    chair_decel_mps2: float = Field(default=CHAIR.decel_mps2, gt=0.0)
    chair_speed_mps: float = Field(default=2.0, gt=0.0)
    # The chair should have settled this long before contact.
    chair_margin_ms: float = Field(default=100.0, ge=0.0)
    # ... or be this close to its goal by then, still braking: the last 40 mm of a stop take ~0.22 s
    # at 1.6 m/s^2, and the racket head is 320 mm long along the arm (lab-human's fast balls far
    # from the chair were refused for their whole flight by a few hundredths of a second).
    chair_tolerance_mm: float = Field(default=40.0, ge=0.0, le=150.0)
    # Plan on predictions this certain even before the fusion calls them confident: the swing starts
    # ~0.6 s before contact, often before the bounce, when a few centimetres cannot be had yet, and
    # the arm and the chair need the first plan early. A plan is revised until the cut-off, so this
    # only keeps out a track's first fixes (metres, seconds); a court-8m ball 0.3 s after its launch
    # already predicts ~0.5 m / 0.2 s (the bounce's uncertainty, mostly) with errors of a few cm.
    plan_max_point_std_m: float = Field(default=0.6, gt=0.0, le=2.0)
    plan_max_time_std_ms: float = Field(default=300.0, gt=0.0, le=1000.0)
    # After a swing the arm returns to the ready pose after this pause (the follow-through settles).
    ready_delay_ms: float = Field(default=300.0, ge=0.0)
    # Frozen/triggered transitions and the hit plane are checked at this rate.
    tick_rate_hz: float = Field(default=100.0, gt=0.0, le=1000.0)

    def core_config(self) -> CoreConfig:
        st = self.stroke
        shape = StrokeShape(
            base_yaw_speed_rps=st.base_yaw_speed_rps, elbow_swing_rad=st.elbow_swing_rad,
            shoulder_pitch_speed_rps=st.shoulder_pitch_speed_rps, shoulder_cruise_s=st.shoulder_cruise_ms / 1e3,
            shoulder_accel_fraction=st.shoulder_accel_fraction,
            shoulder_yaw_rad=st.shoulder_yaw_rad, wrist_yaw_rad=st.wrist_yaw_rad, wrist_pitch_rad=st.wrist_pitch_rad,
            prep_speed_fraction=st.prep_speed_fraction, prep_accel_fraction=st.prep_accel_fraction,
            prep_urgent_fraction=st.prep_urgent_fraction,
        )
        ic = InterceptConfig(chair_yaw_rad=self.chair_yaw_rad, aim_point=self.aim_point_m, racket_cor=self.racket_cor,
                             max_aim_yaw_rad=self.max_aim_yaw_rad, min_height_m=self.min_contact_height_m, shape=shape)
        return CoreConfig(
            intercept=ic, nominal_height_m=self.nominal_contact_height_m,
            prediction_max_age_s=self.prediction_max_age_ms / 1e3, command_lead_s=self.command_lead_ms / 1e3,
            replan_cutoff_s=self.replan_cutoff_ms / 1e3, base_cutoff_s=self.base_cutoff_ms / 1e3,
            replan_min_change_m=self.replan_min_change_mm / 1e3, replan_min_change_s=self.replan_min_change_ms / 1e3,
            chair_accel_mps2=self.chair_accel_mps2, chair_decel_mps2=self.chair_decel_mps2,
            chair_speed_mps=self.chair_speed_mps, chair_margin_s=self.chair_margin_ms / 1e3,
            chair_tolerance_m=self.chair_tolerance_mm / 1e3,
            ready_delay_s=self.ready_delay_ms / 1e3, plan_max_point_std_m=self.plan_max_point_std_m,
            plan_max_time_std_s=self.plan_max_time_std_ms / 1e3,
        )


class StrategizerNode(Node):
    service: ClassVar[str] = "strategizer"
    settings_model: ClassVar[type[ServiceSettings]] = StrategizerSettings

    def start(self) -> None:
        st = self.settings
        assert isinstance(st, StrategizerSettings)
        self.core = StrategizerCore(st.core_config())
        k, bus = self.ctx.keys, self.ctx.bus
        self.pub_plan = bus.publisher(k.stroke_plan)
        self.pub_goal = bus.publisher(k.base_goal)
        self.pub_cmd = bus.publisher(k.arm_command)
        self.pub_plane = bus.publisher(k.hit_plane)
        bus.subscribe(k.mode, lambda m, _k: self._emit(self.core.on_mode(m, self.ctx.clock.now())))
        bus.subscribe(k.base_state, lambda m, _k: self.core.on_base_state(m), latest_only=True)
        bus.subscribe(k.arm_state, lambda m, _k: self._emit(self.core.on_arm_state(m)), latest_only=True)
        bus.subscribe(k.ball_state, lambda m, _k: self._emit(self.core.on_ball_state(m, self.ctx.clock.now())),
                      latest_only=True)
        bus.subscribe(k.ball_prediction, self._on_prediction, latest_only=True)
        self.ctx.scheduler.call_every(1.0 / st.tick_rate_hz, lambda: self._emit(self.core.tick(self.ctx.clock.now())))
        # The mode is the base driver's: its liveliness token gone (the driver died, or this service lost
        # the router) makes the last mode heard stale, so idle until the driver reports one again.
        bus.watch_alive(f"{k.root}/alive/base_driver/*", self._on_driver_alive)

    def _on_driver_alive(self, _key: str, alive: bool) -> None:
        if not alive:
            now = self.ctx.clock.now()
            self._emit(self.core.on_mode(s.ModeState(stamp=now, mode=s.RobotMode.IDLE, source="bus",
                                                     reason="base driver lost (process or router)"), now))

    def _on_prediction(self, msg: s.BallPrediction, _key: str) -> None:
        self._emit(self.core.on_prediction(msg, self.ctx.clock.now()))

    def _emit(self, out: Outputs) -> None:
        # The trajectory first: it is the one with a deadline.
        if out.command is not None:
            self.pub_cmd.put(out.command)
        if out.plan is not None:
            self.pub_plan.put(out.plan)
        if out.goal is not None:
            self.pub_goal.put(out.goal)
        if out.hit_plane is not None:
            self.pub_plane.put(out.hit_plane)
        for msg, fields in out.events:
            event(self.ctx.log, msg, **fields)
