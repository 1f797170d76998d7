"""The arm driver as a service: the core's reference streamed to the backend at the controller rate."""

from __future__ import annotations

import contextlib
from typing import ClassVar

import numpy as np
from pydantic import Field

from esther_arm_driver.backend import (
    ArmBackend,
    ArmBackendError,
    BackendSettings,
    Feedback,
    SimArmSettings,
    WamBridgeSettings,
)
from esther_arm_driver.core import ArmDriverCore, DriverConfig
from esther_shared import schemas as s
from esther_shared.logs import event
from esther_shared.node import Node, ServiceSettings


class ArmDriverSettings(ServiceSettings):
    backend: BackendSettings = Field(default_factory=SimArmSettings, discriminator="type")
    # libbarrett's joint control loop runs at 500 Hz: one setpoint per control period.
    rate_hz: float = Field(default=500.0, ge=10.0, le=2000.0)
    # A command that took longer than this to arrive is refused as stale (the bus takes < 1 ms).
    max_command_delay_ms: float = Field(default=100.0, gt=0.0)
    # A trajectory still moving this long after it was issued is stale: the arm brakes and holds.
    # Strokes take ~2.5 s from their plan to their follow-through.
    max_command_age_s: float = Field(default=5.0, gt=0.0)
    # A command may start this much in the past (scheduling jitter), never more.
    start_tolerance_ms: float = Field(default=5.0, ge=0.0)
    # The first point must be where the arm will be at the command's start, to within these.
    match_q_rad: float = Field(default=0.02, gt=0.0)
    match_qd_rps: float = Field(default=0.1, gt=0.0)
    # 25 control periods without feedback: the arm's link is gone, brake and hold.
    feedback_timeout_ms: float = Field(default=50.0, gt=0.0)
    # Beyond this the arm is not following (a collision, a dead motor): brake and hold.
    max_tracking_error_rad: float = Field(default=0.25, gt=0.0)
    # The arm follows its setpoints late by the link's delay: a sample is judged against the
    # references of this long before it (the WAM's CAN and libbarrett's servo: a few ms).
    max_tracking_lag_ms: float = Field(default=10.0, ge=0.0, le=500.0)
    # Safe holds decelerate at this share of each joint's acceleration limit.
    brake_fraction: float = Field(default=1.0, gt=0.0, le=1.0)

    def driver_config(self) -> DriverConfig:
        return DriverConfig(
            max_command_delay_s=self.max_command_delay_ms / 1e3, max_command_age_s=self.max_command_age_s,
            start_tolerance_s=self.start_tolerance_ms / 1e3, match_q_rad=self.match_q_rad,
            match_qd_rps=self.match_qd_rps, feedback_timeout_s=self.feedback_timeout_ms / 1e3,
            max_tracking_error_rad=self.max_tracking_error_rad, max_tracking_lag_s=self.max_tracking_lag_ms / 1e3,
            brake_fraction=self.brake_fraction,
        )


def _j(v: np.ndarray) -> tuple[float, float, float, float, float, float, float]:
    return (float(v[0]), float(v[1]), float(v[2]), float(v[3]), float(v[4]), float(v[5]), float(v[6]))


class ArmDriverNode(Node):
    service: ClassVar[str] = "arm_driver"
    settings_model: ClassVar[type[ServiceSettings]] = ArmDriverSettings

    def start(self) -> None:
        st = self.settings
        assert isinstance(st, ArmDriverSettings)
        self.core = ArmDriverCore(st.driver_config())
        k, bus = self.ctx.keys, self.ctx.bus
        self.pub_state = bus.publisher(k.arm_state)
        self.backend = self._make_backend(st)
        self.connected = False
        self._connect()
        self._last_fb: Feedback | None = None
        self._last_status: tuple[s.ArmStatus, str] | None = None
        bus.subscribe(k.arm_command, self._on_command)
        bus.subscribe(k.estop, self._on_estop)
        bus.subscribe(k.estop_release, self._on_estop_release)
        self.ctx.scheduler.call_every(1.0 / st.rate_hz, self._tick)
        self.ctx.scheduler.call_every(1.0, self._reconnect)

    def _make_backend(self, st: ArmDriverSettings) -> ArmBackend:
        if isinstance(st.backend, WamBridgeSettings):
            from esther_arm_driver.wam_bridge import WamBridgeBackend

            return WamBridgeBackend(st.backend, st.rate_hz, self.ctx.clock.now)
        from esther_arm_driver.sim_arm import SimArmBackend

        return SimArmBackend(self.ctx.bus, self.ctx.keys, self.ctx.clock, st.backend)

    def _connect(self) -> None:
        try:
            self.backend.connect()
            self.connected = True
            event(self.ctx.log, "arm connected", backend=type(self.backend).__name__)
        except ArmBackendError as exc:
            self.core.fault = f"not connected: {exc}"[:200]
            event(self.ctx.log, "arm not connected", error=str(exc))

    def _reconnect(self) -> None:
        if not self.connected:
            self._connect()
            if self.connected:
                self.core.fault = ""

    def _on_command(self, cmd: s.ArmCommand, _key: str) -> None:
        now = self.ctx.clock.now()
        why = self.core.on_command(cmd, now)
        if why:
            q, qd = self._measured()
            self.pub_state.put(s.ArmState(stamp=now, q=q, qd=qd, status=s.ArmStatus.REFUSED, plan_id=cmd.plan_id,
                                          reason=why[:200]))
            event(self.ctx.log, "trajectory refused", plan_id=cmd.plan_id, reason=why)
        else:
            event(self.ctx.log, "trajectory accepted", plan_id=cmd.plan_id, start=cmd.start,
                  duration_s=round(cmd.points[-1].t - cmd.points[0].t, 4), points=len(cmd.points))

    def _on_estop(self, msg: s.EStop, key: str) -> None:
        if not msg.engaged:  # anyone may publish here: releases count only on keys.estop_release
            event(self.ctx.log, "E-stop release ignored", source=msg.source, key=key)
            return
        self.core.on_estop(msg, self.ctx.clock.now())
        event(self.ctx.log, "E-stop", engaged=msg.engaged, source=msg.source, reason=msg.reason)

    def _on_estop_release(self, msg: s.EStop, _key: str) -> None:
        """Releases (and engages) on the key the router lets only the operations identity publish."""
        self.core.on_estop(msg, self.ctx.clock.now())
        event(self.ctx.log, "E-stop", engaged=msg.engaged, source=msg.source, reason=msg.reason)

    def _measured(self) -> tuple[tuple[float, ...], tuple[float, ...]]:
        fb = self._last_fb
        if fb is not None:
            return _j(fb.q), _j(fb.qd)
        return (0.0,) * 7, (0.0,) * 7

    def _tick(self) -> None:
        now = self.ctx.clock.now()
        if not self.connected:
            return
        fb = self.backend.feedback()
        if fb is not None and fb is not self._last_fb:
            self._last_fb = fb
            self.core.on_feedback(fb.q, fb.received, now, sampled=fb.sampled)
            if fb.remote_status and not self.core.fault:
                self.core.enter_safe_hold(now, f"arm controller reports {fb.remote_status}", fault=True)
        sp = self.core.setpoint(now)
        stamp = now
        lead = self.backend.setpoint_lead_s
        if sp is not None and lead > 0.0:
            stamp = now + lead
            sp = self.core.reference_limited(stamp)
        if sp is not None:
            try:
                self.backend.send(stamp, *sp)
            except ArmBackendError as exc:
                self.core.enter_safe_hold(now, str(exc), fault=True)
                self.connected = False
        status, reason = self.core.status(now)
        if self._last_fb is None:
            return
        q, qd = self._measured()
        self.pub_state.put(s.ArmState(stamp=now, q=q, qd=qd, status=status, plan_id=self.core.plan_id,
                                      reason=reason[:200]))
        if (status, reason) != self._last_status:
            self._last_status = (status, reason)
            event(self.ctx.log, "arm status", status=str(status), reason=reason, plan_id=self.core.plan_id)

    def stop(self) -> None:
        with contextlib.suppress(ArmBackendError):
            self.backend.hold()
        self.backend.close()
