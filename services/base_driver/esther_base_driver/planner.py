"""Motion to a goal pose for a differential drive: time-optimal online profiles, wheel limits.

Pure: time and poses are passed in. Each control tick re-plans from the present (the commanded
velocities and the estimated pose), so a goal that moves every few milliseconds simply changes the
next tick's plan; the velocity never jumps because every change passes the wheel limiter.

The plan is rotate-drive-rotate: turn toward the goal (forward or backward, whichever turn is
smaller), drive the straight segment, turn to the goal's yaw. Each 1D move follows the online
time-optimal (bang-bang) law under asymmetric limits: speed up at ``accel`` until the speed that
still allows stopping at the target with ``decel`` (sqrt(2*decel*distance)), capped at the top speed,
then brake along that parabola. The distance comes from the estimated pose: the law is also the
position feedback that tracks the plan (a nonlinear proportional law near the target). The heading
is held by the rotation law while driving, so the chair stays on the line to the goal.
"""

from __future__ import annotations

import math
from dataclasses import dataclass


@dataclass(frozen=True)
class Limits:
    """Chair limits at the wheel surface (m/s, m/s^2) and of the body (rad/s)."""

    accel_mps2: float
    decel_mps2: float
    speed_mps: float
    yaw_rate_rps: float
    track_m: float
    wheel_radius_m: float

    @property
    def yaw_accel_rps2(self) -> float:
        return 2.0 * self.accel_mps2 / self.track_m

    @property
    def yaw_decel_rps2(self) -> float:
        return 2.0 * self.decel_mps2 / self.track_m

    @property
    def max_yaw_rate_rps(self) -> float:
        return min(self.yaw_rate_rps, 2.0 * self.speed_mps / self.track_m)


def bang_bang_time(distance: float, accel: float, decel: float, vmax: float) -> float:
    """Minimum time from rest to rest over ``distance`` under the limits (trapezoid or triangle)."""
    d = abs(distance)
    if d == 0.0:
        return 0.0
    v_peak = math.sqrt(2.0 * d * accel * decel / (accel + decel))
    if v_peak <= vmax:
        return v_peak / accel + v_peak / decel
    d_ramps = vmax * vmax / (2.0 * accel) + vmax * vmax / (2.0 * decel)
    return vmax / accel + vmax / decel + (d - d_ramps) / vmax


def wrap(a: float) -> float:
    return (a + math.pi) % (2.0 * math.pi) - math.pi


def ramp(current: float, target: float, up: float, down: float) -> float:
    """One step toward ``target``: the magnitude grows by at most ``up`` and shrinks by at most ``down``."""
    if current == target:
        return target
    if current * target < 0.0:  # crossing zero: brake to zero, then speed up the other way
        if abs(current) >= down:
            return current - math.copysign(down, current)
        rest = 1.0 - abs(current) / down
        return math.copysign(min(abs(target), rest * up), target)
    step = up if abs(target) > abs(current) else down
    if abs(target - current) <= step:
        return target
    return current + math.copysign(step, target - current)


def online_speed(remaining: float, v: float, accel: float, decel: float, vmax: float, dt: float  # noqa: PLR0917
                 ) -> float:
    """Next speed command of the online time-optimal 1D law toward ``remaining`` (signed) distance."""
    d = abs(remaining)
    # Speed from which the chair still stops within d, one tick of travel allowed for.
    v_stop = max(0.0, -decel * dt / 2.0 + math.sqrt((decel * dt / 2.0) ** 2 + 2.0 * decel * d))
    want = math.copysign(min(vmax, v_stop), remaining) if d > 0.0 else 0.0
    return ramp(v, want, accel * dt, decel * dt)


def max_step(prev: float, new: float, up: float, down: float) -> float:
    """Largest change of a wheel's speed from ``prev`` toward ``new`` allowed in one tick."""
    if prev == 0.0 or prev * new > 0.0:
        return up if abs(new) > abs(prev) else down
    if abs(prev) >= down:
        return down
    return abs(prev) + (1.0 - abs(prev) / down) * up


def _clip_speed(wl: float, wr: float, lim: Limits) -> tuple[float, float]:
    """Enforce the top speed and the yaw rate by scaling toward zero (keeps the curvature)."""
    top = max(abs(wl), abs(wr))
    if top > lim.speed_mps:
        wl, wr = wl * lim.speed_mps / top, wr * lim.speed_mps / top
    yaw_rate = abs(wr - wl) / lim.track_m
    if yaw_rate > lim.max_yaw_rate_rps:
        mid = 0.5 * (wl + wr)
        half = 0.5 * (wr - wl) * lim.max_yaw_rate_rps / yaw_rate
        wl, wr = mid - half, mid + half
    return wl, wr


def _accel_scale(prev: tuple[float, float], want: tuple[float, float], up: float, down: float) -> float:
    """Largest fraction of the change prev -> want that keeps both wheels within their accelerations."""
    scale = 1.0
    for p, w in zip(prev, want, strict=True):
        delta = abs(w - p)
        if delta > 1e-12:
            scale = min(scale, max_step(p, w, up, down) / delta)
    return scale


def limit_wheels(prev: tuple[float, float], want: tuple[float, float], lim: Limits, dt: float,
                 keep_speed: bool = False) -> tuple[float, float]:
    """Wheel surface speeds (m/s) nearest ``want`` that respect every limit, starting from ``prev``.

    By default both wheels' changes are scaled by one factor, so the limiter slows a manoeuvre
    without bending it. With ``keep_speed`` (driving a line) the change of forward speed is kept
    whole if it fits and the change of yaw rate gets what is left: the braking that the plan counts
    on is never shared away to a heading correction.
    """
    wl, wr = _clip_speed(*want, lim)
    up, down = lim.accel_mps2 * dt, lim.decel_mps2 * dt
    scale = _accel_scale(prev, (wl, wr), up, down)
    if scale < 1.0 and keep_speed:
        v_new = 0.5 * (wl + wr)
        w_old, w_new = 0.5 * (prev[1] - prev[0]), 0.5 * (wr - wl)
        if _accel_scale(prev, (v_new - w_old, v_new + w_old), up, down) >= 1.0 - 1e-9:
            lo, hi = 0.0, 1.0  # fraction of the yaw-rate change that still fits
            for _ in range(20):
                mid = 0.5 * (lo + hi)
                h = w_old + mid * (w_new - w_old)
                if _accel_scale(prev, (v_new - h, v_new + h), up, down) >= 1.0 - 1e-9:
                    lo = mid
                else:
                    hi = mid
            h = w_old + lo * (w_new - w_old)
            return v_new - h, v_new + h
    return prev[0] + scale * (wl - prev[0]), prev[1] + scale * (wr - prev[1])


@dataclass(frozen=True)
class Goal:
    x: float
    y: float
    yaw: float


@dataclass
class PlannerState:
    v: float = 0.0  # commanded body speed, m/s
    omega: float = 0.0  # commanded yaw rate, rad/s
    phase: str = "hold"  # hold, turn, drive, align


@dataclass(frozen=True)
class Tolerances:
    position_m: float = 0.02  # "arrived": within 2 cm (the racket is 25 cm wide)
    yaw_rad: float = 0.02
    # Drive only when the heading error is below this; the rotation law removes the rest on the way.
    drive_heading_rad: float = 0.1
    drive_yaw_rate_rps: float = 0.3  # ... and the turn has all but stopped
    steer_reserve: float = 0.2  # share of the wheels' acceleration kept for steering on a line
    steer_reserve_above_rad: float = 0.01
    steer_gain: float = 3.0  # rad/s of yaw rate per rad of heading error while driving
    steer_rate_rps: float = 0.6
    # Goals closer than this are reached by driving along the present heading (no turn first).
    straight_lateral_m: float = 0.05
    lookahead_m: float = 0.5
    near_m: float = 0.25  # within this of the goal: drive along the heading only, then align


class Planner:
    """Wheel speeds toward a goal, one control tick at a time."""

    def __init__(self, limits: Limits, tol: Tolerances | None = None) -> None:
        self.lim = limits
        self.tol = tol or Tolerances()
        self.state = PlannerState()
        self.wheels = (0.0, 0.0)  # surface speeds commanded last, m/s

    def reset(self, wheels: tuple[float, float] = (0.0, 0.0)) -> None:
        self.wheels = wheels
        self.state = PlannerState(v=0.5 * (wheels[0] + wheels[1]), omega=(wheels[1] - wheels[0]) / self.lim.track_m)

    def _turn(self, angle: float, dt: float) -> float:
        lim = self.lim
        return online_speed(angle, self.state.omega, lim.yaw_accel_rps2, lim.yaw_decel_rps2, lim.max_yaw_rate_rps, dt)

    def step(self, pose: tuple[float, float, float], goal: Goal | None, dt: float,
             travel_limit_m: float | None = None) -> tuple[float, float]:
        """Wheel surface speeds (left, right) in m/s for the next ``dt``.

        ``goal`` None brakes to a stop. ``travel_limit_m`` caps the distance the chair may still
        travel along the line to the goal (collision checking, the geofence).
        """
        lim, tol, st = self.lim, self.tol, self.state
        x, y, yaw = pose
        v_next, w_next = 0.0, 0.0
        if goal is None:
            st.phase = "hold"
            v_next = ramp(st.v, 0.0, lim.accel_mps2 * dt, lim.decel_mps2 * dt)
            w_next = ramp(st.omega, 0.0, lim.yaw_accel_rps2 * dt, lim.yaw_decel_rps2 * dt)
        else:
            dx, dy = goal.x - x, goal.y - y
            dist = math.hypot(dx, dy)
            c, s_ = math.cos(yaw), math.sin(yaw)
            along, lateral = c * dx + s_ * dy, -s_ * dx + c * dy
            # Close to the goal only the error along the heading is driven out: turning in place to fix
            # a few centimetres sideways would cost two turns and seconds.
            near = dist <= tol.near_m
            err = abs(along) if near else dist
            arrived = err <= tol.position_m or (st.phase == "align" and err <= 2.0 * tol.position_m)
            if arrived:
                st.phase = "align"
                v_next = online_speed(along, st.v, lim.accel_mps2, lim.decel_mps2, lim.speed_mps, dt)
                w_next = self._turn(wrap(goal.yaw - yaw), dt)
            else:
                lookahead = max(abs(along), tol.lookahead_m)
                on_line = abs(lateral) <= tol.straight_lateral_m or (
                    st.phase == "drive" and abs(lateral) <= 0.5 * lookahead)
                if near:  # steer out what is left sideways while driving, never turn in place for it
                    heading_err = math.atan2(lateral, tol.lookahead_m) * math.copysign(1.0, along)
                    heading_err *= min(1.0, abs(st.v) / 0.2)
                    signed = along
                elif on_line and abs(along) > 2.0 * abs(lateral):
                    # Near the line to the goal: drive along the heading, steering toward the line with
                    # a minimum look-ahead so that the correction stays gentle close to the goal.
                    heading_err = math.atan2(lateral, lookahead) * math.copysign(1.0, along)
                    signed = along
                else:
                    bearing = math.atan2(dy, dx)
                    fwd = wrap(bearing - yaw)
                    back = wrap(bearing - yaw - math.pi)
                    heading_err, direction = (fwd, 1.0) if abs(fwd) <= abs(back) else (back, -1.0)
                    signed = direction * dist * max(0.0, math.cos(heading_err))
                if travel_limit_m is not None:
                    signed = math.copysign(min(abs(signed), max(0.0, travel_limit_m)), signed)
                if near:
                    driving = True
                elif st.phase == "drive":
                    driving = abs(heading_err) <= 3.0 * tol.drive_heading_rad  # hysteresis
                else:
                    driving = abs(heading_err) <= tol.drive_heading_rad and abs(st.omega) <= tol.drive_yaw_rate_rps
                if driving:
                    st.phase = "drive"
                    # Steer onto the line to the goal: the heading error's rotation plus a lateral term.
                    steer = heading_err
                    # While steering hard, speeding up leaves a share of the wheels' acceleration to
                    # the steering; braking always gets all of it (the stop the plan counts on).
                    share = 1.0 - tol.steer_reserve if abs(steer) > tol.steer_reserve_above_rad else 1.0
                    v_next = online_speed(signed, st.v, lim.accel_mps2 * share, lim.decel_mps2, lim.speed_mps, dt)
                    # Proportional steering (a turn law would be bang-bang on a tiny angle).
                    w_want = max(-tol.steer_rate_rps, min(tol.steer_rate_rps, tol.steer_gain * steer))
                    w_next = ramp(st.omega, w_want, lim.yaw_accel_rps2 * dt, lim.yaw_decel_rps2 * dt)
                else:
                    st.phase = "turn"
                    v_next = online_speed(0.0, st.v, lim.accel_mps2, lim.decel_mps2, lim.speed_mps, dt)
                    w_next = self._turn(heading_err, dt)
        half = 0.5 * lim.track_m
        want = (v_next - w_next * half, v_next + w_next * half)
        self.wheels = limit_wheels(self.wheels, want, lim, dt, keep_speed=st.phase in ("drive", "align"))
        st.v = 0.5 * (self.wheels[0] + self.wheels[1])
        st.omega = (self.wheels[1] - self.wheels[0]) / lim.track_m
        return self.wheels

    def stop_now(self) -> tuple[float, float]:
        """E-stop and idle: zero at once (the firmware and the ODrive brake); the plan restarts from rest."""
        self.reset((0.0, 0.0))
        return self.wheels
