"""The fusion's settings (one model, extending ServiceSettings) and their translation to the core."""

from __future__ import annotations

from pydantic import BaseModel, ConfigDict, Field

from esther_fusion.bounce_learn import BounceLearnConfig
from esther_fusion.dynamics import BallModel
from esther_fusion.ekf import NoiseModel
from esther_fusion.rigwatch import RigWatchConfig
from esther_fusion.tracker import CHI2_3_999, Limits, TrackerConfig
from esther_shared.node import ServiceSettings

_D = BallModel()
_N = NoiseModel()
_T = TrackerConfig()
_B = BounceLearnConfig()
_W = RigWatchConfig()


class ModelSettings(BaseModel):
    model_config = ConfigDict(extra="forbid")

    # Defaults: REFERENCE.md values (C_d 0.507 free flight, ITF ball, C_L ~ S/(1+2S)); see dynamics.py.
    k_drag_per_m: float = Field(default=_D.k_drag, gt=0.0, lt=0.1)
    k_lift: float = Field(default=_D.k_lift, ge=0.0, lt=0.01)
    radius_m: float = Field(default=_D.radius, gt=0.02, lt=0.05)
    restitution: float = Field(default=_D.restitution, gt=0.0, le=1.0)
    restitution_std: float = Field(default=_D.restitution_std, ge=0.0, le=0.5)
    friction: float = Field(default=_D.friction, ge=0.0, le=2.0)
    friction_std: float = Field(default=_D.friction_std, ge=0.0, le=1.0)
    grip_share: float = Field(default=_D.grip_share, ge=0.0, le=1.0)
    grip_share_std: float = Field(default=_D.grip_share_std, ge=0.0, le=0.5)
    inertia_factor: float = Field(default=_D.inertia_factor, gt=0.0, le=1.0)
    spin_after_bounce_std_radps: float = Field(default=_D.spin_after_bounce_std, ge=0.0, le=500.0)
    # White acceleration noise: covers the drag and lift laws' error (~5% of 1.3 m/s^2 over 1 s).
    accel_psd_m2_s3: float = Field(default=_N.accel_psd, gt=0.0, le=100.0)
    spin_psd_rad2_s3: float = Field(default=_N.spin_psd, ge=0.0, le=1e5)
    max_step_s: float = Field(default=_N.max_step_s, gt=0.0, le=0.1)

    def ball_model(self) -> BallModel:
        return BallModel(
            k_drag=self.k_drag_per_m, k_lift=self.k_lift, radius=self.radius_m,
            restitution=self.restitution, restitution_std=self.restitution_std,
            friction=self.friction, friction_std=self.friction_std, grip_share=self.grip_share,
            grip_share_std=self.grip_share_std, inertia_factor=self.inertia_factor,
            spin_after_bounce_std=self.spin_after_bounce_std_radps,
        )

    def noise_model(self) -> NoiseModel:
        return NoiseModel(accel_psd=self.accel_psd_m2_s3, spin_psd=self.spin_psd_rad2_s3, max_step_s=self.max_step_s)


class TrackSettings(BaseModel):
    model_config = ConfigDict(extra="forbid")

    gate_nis: float = Field(default=CHI2_3_999, gt=0.0, description="chi-square 3 dof at 0.999")
    init_count: int = Field(default=_T.init_count, ge=3, le=20)
    init_window_s: float = Field(default=_T.init_window_s, gt=0.0, le=1.0)
    init_chi2_per_dof: float = Field(default=_T.init_chi2_per_dof, gt=0.0)
    init_spin_std_radps: float = Field(default=_T.init_spin_std_radps, ge=0.0)
    init_side_spin_std_radps: float = Field(default=_T.init_side_spin_std_radps, ge=0.0)
    init_rifle_spin_std_radps: float = Field(default=_T.init_rifle_spin_std_radps, ge=0.0)
    # A ball unseen for gap_s is lost once its predicted place is vaguer than lost_std_m (a lob above
    # the rigs' views comes back predicted to cm), and after max_coast_s whatever (tracker.py).
    gap_s: float = Field(default=_T.gap_s, gt=0.0, le=5.0)
    lost_std_m: float = Field(default=_T.lost_std_m, gt=0.0, le=5.0)
    max_coast_s: float = Field(default=_T.max_coast_s, gt=0.0, le=5.0)
    # Rigs on Wi-Fi arrive 40-100 ms late; 0.6 s leaves room for a stalled link.
    history_s: float = Field(default=_T.history_s, ge=0.5, le=5.0)
    min_detections_confident: int = Field(default=_T.min_detections_confident, ge=1)
    confident_point_std_m: float = Field(default=_T.confident_point_std_m, gt=0.0)
    confident_time_std_s: float = Field(default=_T.confident_time_std_s, gt=0.0)
    # Rig errors no rig covariance contains (calibration ~1 cm / 0.2 deg, clock ~2 ms): per axis.
    rig_position_std_m: float = Field(default=_T.rig_position_std_m, ge=0.0, le=1.0)
    rig_rotation_std_rad: float = Field(default=_T.rig_rotation_std_rad, ge=0.0, le=0.1)
    rig_clock_std_s: float = Field(default=_T.rig_clock_std_s, ge=0.0, le=0.1)
    # Learn each rig's bias from its innovations (its calibration error is fixed for a session).
    self_calibrate: bool = _T.self_calibrate
    self_calibrate_rotation: bool = _T.self_calibrate_rotation
    rig_bias_residual: float = Field(default=_T.rig_bias_residual, ge=0.0, le=1.0)
    # A learned spin is put on the heading's axes once the heading is known to 0.03 rad (a launcher's
    # azimuth spreads 1.6 deg), or after 40 fixes (~0.3 s of six rigs) whatever the heading.
    spin_anchor_heading_std_rad: float = Field(default=_T.spin_anchor_heading_std_rad, gt=0.0, le=0.5)
    spin_anchor_max_fixes: int = Field(default=_T.spin_anchor_max_fixes, ge=4)
    # Put on a heading not yet known to that, the prior is put again each time the heading's std has
    # fallen to this share of what it was (tracker.TrackerConfig says why).
    spin_reanchor_ratio: float = Field(default=_T.spin_reanchor_ratio, gt=0.0, lt=1.0)

    def tracker_config(self) -> TrackerConfig:
        return TrackerConfig(
            gate_nis=self.gate_nis, init_count=self.init_count, init_window_s=self.init_window_s,
            init_chi2_per_dof=self.init_chi2_per_dof, init_spin_std_radps=self.init_spin_std_radps,
            init_side_spin_std_radps=self.init_side_spin_std_radps,
            init_rifle_spin_std_radps=self.init_rifle_spin_std_radps, gap_s=self.gap_s,
            lost_std_m=self.lost_std_m, max_coast_s=self.max_coast_s,
            history_s=self.history_s, min_detections_confident=self.min_detections_confident,
            confident_point_std_m=self.confident_point_std_m, confident_time_std_s=self.confident_time_std_s,
            rig_position_std_m=self.rig_position_std_m, rig_rotation_std_rad=self.rig_rotation_std_rad,
            rig_clock_std_s=self.rig_clock_std_s, self_calibrate=self.self_calibrate,
            self_calibrate_rotation=self.self_calibrate_rotation, rig_bias_residual=self.rig_bias_residual,
            spin_anchor_heading_std_rad=self.spin_anchor_heading_std_rad,
            spin_anchor_max_fixes=self.spin_anchor_max_fixes, spin_reanchor_ratio=self.spin_reanchor_ratio,
        )


class BounceLearnSettings(BaseModel):
    """The court's bounce learned from tracked bounces (bounce_learn.py says why and how)."""

    model_config = ConfigDict(extra="forbid")

    enabled: bool = _B.enabled
    # ~0.2 s of six rigs after the bounce: the outgoing velocity from the fixes, not the model (bounce_learn.py).
    after_detections: int = Field(default=_B.after_detections, ge=3, le=200)
    # The configured model.* bounce values count as this many bounces in a weighted median with the measured ones.
    prior_weight: float = Field(default=_B.prior_weight, gt=0.0, le=1000.0)
    # Spread a court never goes below (ball to ball, patch to patch): restitution, friction, grip share.
    min_std: tuple[float, float, float] = _B.min_std
    velocity_std_mps: float = Field(default=_B.velocity_std_mps, gt=0.0, le=5.0)
    outlier_sigma: float = Field(default=_B.outlier_sigma, gt=0.0)
    # The spin across the path, measured at gripping bounces and learned as the session's population
    # (a launcher's or a feeder's spin repeats; before the bounce the lift barely shows it).
    spin_learning: bool = _B.spin_learning
    spin_min_flights: int = Field(default=_B.spin_min_flights, ge=1, le=100)
    # A launcher's own spread is ~2 rev/s (12.6 rad/s): the population is never narrower than this.
    spin_min_std_radps: float = Field(default=_B.spin_min_std_radps, gt=0.0, le=500.0)

    def config(self) -> BounceLearnConfig:
        return BounceLearnConfig(enabled=self.enabled, after_detections=self.after_detections,
                                 prior_weight=self.prior_weight, min_std=self.min_std,
                                 velocity_std_mps=self.velocity_std_mps, outlier_sigma=self.outlier_sigma,
                                 spin_learning=self.spin_learning, spin_min_flights=self.spin_min_flights,
                                 spin_min_std_radps=self.spin_min_std_radps)


class RigWatchSettings(BaseModel):
    """Missing, unhealthy and clock-offset rigs (rigwatch.py says how)."""

    model_config = ConfigDict(extra="forbid")

    # Rigs report health once a second: three missed reports (5% loss: one in 8000) is a lost rig.
    silent_s: float = Field(default=_W.silent_s, gt=0.0, le=60.0)
    # Offsets show along the velocity: a slow ball says little (20 ms at 3 m/s is 6 cm).
    min_speed_mps: float = Field(default=_W.min_speed_mps, ge=0.0)
    max_dt_s: float = Field(default=_W.max_dt_s, gt=0.0, le=1.0)
    max_residual_m: float = Field(default=_W.max_residual_m, gt=0.0)
    # ~1-2 flights of one rig; the median of 40 is good to ~1.5 ms.
    offset_min_samples: int = Field(default=_W.offset_min_samples, ge=5)
    offset_window: int = Field(default=_W.offset_window, ge=5)
    # chrony keeps rigs within a few ms, and a rig's calibration error (~3 cm along the flight at 15 m/s)
    # looks like 2-4 ms more: a clean court-8m match showed one rig at -8 ms. 12 ms is a broken sync.
    offset_threshold_s: float = Field(default=_W.offset_threshold_s, gt=0.0, le=1.0)
    # A compensated rig's estimate is refined past this (the median of 40 is good to ~1.5 ms).
    refine_threshold_s: float = Field(default=_W.refine_threshold_s, gt=0.0, le=1.0)
    compensate: bool = _W.compensate

    def config(self) -> RigWatchConfig:
        return RigWatchConfig(silent_s=self.silent_s, min_speed_mps=self.min_speed_mps, max_dt_s=self.max_dt_s,
                              max_residual_m=self.max_residual_m, offset_min_samples=self.offset_min_samples,
                              offset_window=max(self.offset_window, self.offset_min_samples),
                              offset_threshold_s=self.offset_threshold_s,
                              refine_threshold_s=self.refine_threshold_s, compensate=self.compensate)


class FusionSettings(ServiceSettings):
    # The paper's 100 Hz: the strategizer replans at this rate until a few ms before contact.
    output_rate_hz: float = Field(default=100.0, gt=0.0, le=1000.0)
    # Until the strategizer sets one: the plane through a chair at the baseline, arm reaching 0.5 m.
    plane_x_m: float = Field(default=0.5, ge=-10.0, le=25.0)
    # A detection stamped this far after the node's clock comes from a broken rig clock.
    max_future_s: float = Field(default=0.5, gt=0.0, le=10.0)
    # The rollout's RK4 step, hence the spacing of the predicted path's samples (schema: <= 400):
    # 0.1 s keeps the integration error below a micrometre and a rollout within its 2 ms budget.
    trajectory_step_s: float = Field(default=0.1, gt=0.0, le=0.2)
    horizon_s: float = Field(default=4.0, gt=0.0, le=20.0)
    model: ModelSettings = Field(default_factory=ModelSettings)
    track: TrackSettings = Field(default_factory=TrackSettings)
    bounce_learning: BounceLearnSettings = Field(default_factory=BounceLearnSettings)
    rig_watch: RigWatchSettings = Field(default_factory=RigWatchSettings)
    limits_x_m: tuple[float, float] = Limits().x_range_m
    limits_y_m: tuple[float, float] = Limits().y_range_m
    limits_z_m: tuple[float, float] = Limits().z_range_m

    def limits(self) -> Limits:
        return Limits(x_range_m=self.limits_x_m, y_range_m=self.limits_y_m, z_range_m=self.limits_z_m)
