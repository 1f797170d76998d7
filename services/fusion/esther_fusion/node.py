"""FusionNode: detections in, ball state and hitting-plane prediction out at a fixed rate.

It also watches the rigs (rigwatch.py): their liveliness, their health and their clocks. A rig
lost, in error or with its clock compensated makes the fusion's health degraded, published at
once when that changes (and once a second as always).
"""

from __future__ import annotations

from typing import ClassVar

import numpy as np

from esther_fusion.dynamics import deriv
from esther_fusion.rigwatch import RigWatch
from esther_fusion.settings import FusionSettings
from esther_fusion.tracker import Fix, Fusion
from esther_shared import schemas as s
from esther_shared.node import Node, NodeContext, ServiceSettings

_MAX_ROWS = 400  # BallPrediction.trajectory's limit


def _mat3(m: np.ndarray) -> s.Mat3:
    a = 0.5 * (m + m.T)
    return (
        (float(a[0, 0]), float(a[0, 1]), float(a[0, 2])),
        (float(a[1, 0]), float(a[1, 1]), float(a[1, 2])),
        (float(a[2, 0]), float(a[2, 1]), float(a[2, 2])),
    )


def _vec3(v: np.ndarray) -> s.Vec3:
    return (float(v[0]), float(v[1]), float(v[2]))


def fix_of(msg: s.BallDetection, stamp: float | None = None) -> Fix:
    return Fix(msg.rig_id, msg.seq, msg.stamp if stamp is None else stamp, np.array(msg.position, dtype=float),
               np.array(msg.covariance, dtype=float), msg.depth)


def ball_state(fusion: Fusion, t: float) -> s.BallState | None:
    got = fusion.state_at(t)
    if got is None:
        return None
    tr, g, bounced = got
    x = g.x
    lift = deriv(x, fusion.model)[3:6] - np.array([0.0, 0.0, -fusion.model.gravity])
    lift = lift + fusion.model.k_drag * float(np.linalg.norm(x[3:6])) * x[3:6]  # remove the drag
    return s.BallState(
        stamp=max(t, tr.t), flight_id=tr.flight_id, position=_vec3(x[:3]), velocity=_vec3(x[3:6]),
        lift=_vec3(lift), position_covariance=_mat3(g.P[:3, :3]), velocity_covariance=_mat3(g.P[3:6, 3:6]),
        bounced=bounced, detections=tr.detections,
    )


def ball_prediction(fusion: Fusion, t: float, plane_x: float) -> s.BallPrediction | None:
    got = fusion.predict_plane(t, plane_x)
    if got is None:
        return None
    tr, t0, c, confident = got
    cov = np.zeros((3, 3))
    cov[1:, 1:] = c.cov_tyz[1:, 1:]
    rows = c.trajectory
    if len(rows) > _MAX_ROWS:
        rows = [*rows[:: -(-len(rows) // _MAX_ROWS)][: _MAX_ROWS - 1], rows[-1]]
    return s.BallPrediction(
        stamp=t, flight_id=tr.flight_id, plane_x=plane_x, crosses=c.crosses,
        t_cross=t0 + c.t, t_cross_std=float(np.sqrt(max(c.cov_tyz[0, 0], 0.0))),
        point=(plane_x, float(c.point[1]), float(c.point[2])) if c.crosses else _vec3(c.point),
        covariance=_mat3(cov), velocity=_vec3(c.velocity), bounces_before=c.bounces,
        confident=confident, trajectory=tuple((t0 + r[0], r[1], r[2], r[3]) for r in rows),
    )


class FusionNode(Node):
    """The ball estimator as a service (README: behaviour, keys, settings)."""

    service: ClassVar[str] = "fusion"
    settings_model: ClassVar[type[ServiceSettings]] = FusionSettings

    def __init__(self, ctx: NodeContext, settings: ServiceSettings) -> None:
        super().__init__(ctx, settings)
        assert isinstance(settings, FusionSettings)
        self.cfg = settings
        self.fusion = Fusion(
            settings.model.ball_model(), settings.model.noise_model(), settings.track.tracker_config(),
            settings.limits(), rollout_step_s=settings.trajectory_step_s, horizon_s=settings.horizon_s,
            bounce_learning=settings.bounce_learning.config(),
        )
        self.plane_x = settings.plane_x_m
        self.rig_mismatch = 0
        self.future = 0
        self.watch = RigWatch(settings.rig_watch.config())
        self._watch_text = ""

    def start(self) -> None:
        k = self.ctx.keys
        bus = self.ctx.bus
        self._state_pub = bus.publisher(k.ball_state)
        self._pred_pub = bus.publisher(k.ball_prediction)
        bus.subscribe(k.all_detections, self.on_detection)
        bus.subscribe(k.hit_plane, self.on_hit_plane, latest_only=True)
        self.ctx.scheduler.call_every(1.0 / self.cfg.output_rate_hz, self.tick)
        self._health_pub = bus.publisher(k.health(self.ctx.service, self.ctx.instance))
        bus.subscribe(k.all_health, self.on_health)
        bus.watch_alive(f"{k.root}/alive/camera_rig/*", self.on_alive)
        self.ctx.scheduler.call_every(0.25, self.check_rigs)

    def on_health(self, msg: s.Health, key: str) -> None:
        if msg.service == "camera_rig":
            self.watch.on_health(msg.instance, self.ctx.clock.now(),
                                 (msg.last_error or msg.summary) if msg.level == s.HealthLevel.ERROR else "")

    def on_alive(self, key: str, alive: bool) -> None:
        got = self.ctx.keys.parse_alive(key)
        if got is not None:
            self.watch.on_alive(got[1], alive, self.ctx.clock.now())

    def check_rigs(self) -> None:
        """Publish the health at once when the rigs' picture changes (lost, back, in error)."""
        _, text = self.watch.status(self.ctx.clock.now())
        if text != self._watch_text:
            if self._watch_text:
                self.ctx.log.warning("rigs: %s", text)
            self._watch_text = text
            self._health_pub.put(self.health())

    def _clock_sample(self, fix: Fix) -> None:
        """The fix's residual against the fused track (before the fix joins it), for the clock check."""
        tr = self.fusion.track
        if tr is None or tr.detections < 15:
            return
        x = tr.g.x
        dt = fix.stamp - tr.t
        if abs(dt) > 0.1:  # back from a stretch unseen: the quadratic below is no longer the flight
            return
        p = x[:3] + x[3:6] * dt + 0.5 * deriv(x, self.fusion.model)[3:6] * dt * dt
        if min(float(x[2]), float(p[2])) < 0.2:  # a bounce may lie in between
            return
        if self.watch.on_residual(fix.rig_id, dt, fix.z - p, x[3:6]):
            self.ctx.log.warning("rig %s clock %+.1f ms off the others': compensated", fix.rig_id,
                                 1e3 * self.watch.rig(fix.rig_id).offset_s)

    def on_hit_plane(self, msg: s.HitPlane, key: str) -> None:
        self.plane_x = msg.plane_x

    def on_detection(self, msg: s.BallDetection, key: str) -> None:
        if self.ctx.keys.rig_of(key) != msg.rig_id:
            self.rig_mismatch += 1  # a rig publishing under another's key: misconfigured or spoofed
            return
        if msg.stamp > self.ctx.clock.now() + self.cfg.max_future_s:
            self.future += 1
            return
        fix = fix_of(msg, self.watch.corrected_stamp(msg.rig_id, msg.stamp))
        self._clock_sample(fix)
        if self.fusion.ingest(fix):
            self.watch.on_accepted(msg.rig_id, self.ctx.clock.now())

    def tick(self) -> None:
        now = self.ctx.clock.now()
        st = ball_state(self.fusion, now)
        if st is None:
            return
        self._state_pub.put(st)
        pred = ball_prediction(self.fusion, now, self.plane_x)
        if pred is not None:
            self._pred_pub.put(pred)

    def rejected_total(self) -> int:
        c, k = self.fusion.counts, self.fusion.state.counters
        return c.invalid + c.duplicate + c.too_old + k.gated + self.rig_mismatch + self.future

    def health(self) -> s.Health:
        h = super().health()
        c, k = self.fusion.counts, self.fusion.state.counters
        degraded, rigs = self.watch.status(self.ctx.clock.now())
        if degraded and h.level == s.HealthLevel.OK:
            h = h.model_copy(update={"level": s.HealthLevel.DEGRADED})
        summary = (f"{rigs}; fused {k.fused} gated {k.gated} invalid {c.invalid} dup {c.duplicate} old {c.too_old} "
                   f"late {c.late} rig_mismatch {self.rig_mismatch} future {self.future} "
                   f"flights {self.fusion.state.flights} lost {k.tracks_lost} contacts {k.contacts}"
                   + (f"; {self.fusion.learner.short()}" if self.fusion.learner is not None else "")
                   + (f"; {self.fusion.spin.short()}" if self.fusion.spin is not None else ""))
        return h.model_copy(update={"summary": summary[:200], "dropped": self.rejected_total(),
                                    "last_error": (h.last_error or self.fusion.last_error)[:500]})
