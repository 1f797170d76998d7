"""The wheelchair plant: a differential drive whose ODrive velocity loops drive the wheels through a
gearbox, and whose tyres grip the court up to a traction limit and slip beyond it.

Model, per side (left, right), everything in wheel-surface units (m/s, m/s^2):

- The setpoint is the motor velocity the microcontroller sends the ODrive (rev/s at the motor, the
  sign making the chair go forward), clamped to the motor velocity cap (the ODrive's vel_limit).
- The ODrive's velocity loop is a first-order response of time constant ``motor_time_constant_s``
  toward the setpoint, its acceleration capped by the motor torque (``motor_accel_limit_mps2`` for a
  wheel that carries its share of the chair, ``spin_accel_limit_mps2`` for a wheel spinning free).
- The tyre transmits at most mu*N: the ground speed of that side may change by at most
  mu * g * drive_load_share, the share larger when braking (load moves onto the drive wheels). With
  the default mu this reproduces the measured 1.42 m/s^2 speeding up and 1.60 m/s^2 braking.
  When the motor asks for more, the tyre slides: kinetic friction (a fraction of the static one)
  drags the ground speed toward the wheel speed until they meet, and the tyre grips again. That is
  the paper's slip "when starting from rest or braking hard": encoders then over- or under-count.
- mu varies slowly along the path (dust, the lines' paint): up to ``friction_variation`` below its
  nominal value, a seeded random process, so a plan at the full measured acceleration sometimes
  slips a little. It is never above nominal, so the limits hold whatever the chair is commanded.
- Each side carries half the chair as a point mass at the wheel (yaw inertia m*(track/2)^2).

``step``/``advance`` are pure (no I/O, time passed in) and deterministic given the Generator.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from esther_shared.court import GRAVITY_MPS2
from esther_shared.robot import CHAIR
from esther_shared.schemas import ChairMotorCommand

_TWO_PI = 2.0 * math.pi
# Nominal tyre-court friction coefficient: rubber on an acrylic hard court is 0.6-0.8; the low end
# because the chair's tyres are hard, narrow sports tyres.
_MU_NOMINAL = 0.6


def turns_s_to_surface_mps(turns_s: float, radius_m: float = CHAIR.wheel_radius_m,
                           gear_ratio: float = CHAIR.gear_ratio) -> float:
    """Motor rev/s to the wheel's surface speed, m/s."""
    return turns_s / gear_ratio * _TWO_PI * radius_m


def surface_mps_to_turns_s(speed_mps: float, radius_m: float = CHAIR.wheel_radius_m,
                           gear_ratio: float = CHAIR.gear_ratio) -> float:
    """Wheel surface speed, m/s, to motor rev/s."""
    return speed_mps / (_TWO_PI * radius_m) * gear_ratio


@dataclass(frozen=True)
class ChairPlantParams:
    wheel_radius_m: float = CHAIR.wheel_radius_m
    track_m: float = CHAIR.track_m
    gear_ratio: float = CHAIR.gear_ratio
    mass_kg: float = CHAIR.mass_kg  # the paper's 86 kg mobile manipulator
    # ODrive vel_limit: the fastest the chair was driven (manual mode, 4.34 m/s), ~42.8 rev/s.
    motor_velocity_cap_turns_s: float = surface_mps_to_turns_s(CHAIR.v_max_mps)
    # Velocity-loop bandwidth of an ODrive with default gains on a loaded D6374: ~3 Hz.
    motor_time_constant_s: float = 0.05
    # Torque limit (current limit) as the surface acceleration of a wheel carrying its half of the
    # chair: above the traction, so that hard commands spin the wheels as on the real chair.
    motor_accel_limit_mps2: float = 3.0
    # The same torque on a sliding wheel: only the wheel, gearbox and rotor inertia resist it.
    spin_accel_limit_mps2: float = 12.0
    friction_coefficient: float = _MU_NOMINAL
    # Weight share on the drive wheels: mu*g*share gives the measured 1.42 / 1.60 m/s^2 (paper).
    drive_load_share_accel: float = CHAIR.accel_mps2 / (_MU_NOMINAL * GRAVITY_MPS2)
    drive_load_share_brake: float = CHAIR.decel_mps2 / (_MU_NOMINAL * GRAVITY_MPS2)
    # Sliding rubber transmits less than gripping rubber (typical kinetic/static ratio).
    kinetic_friction_ratio: float = 0.85
    # Traction dips up to this share below nominal along the path; 0 makes the court uniform.
    friction_variation: float = 0.05
    friction_correlation_s: float = 0.5
    # Internal step: 2.5 ms (the IMU's period) resolves the 50 ms motor response (integrated
    # exactly) and slip onsets.
    max_substep_s: float = 0.0025
    # ODrive axis watchdog: a motor whose setpoint is older than this is commanded to zero. Longer
    # than the microcontroller's own watchdog (the base driver's, 200 ms), a last line of defence.
    watchdog_timeout_s: float | None = 1.0

    @property
    def wheel_speed_cap_mps(self) -> float:
        return turns_s_to_surface_mps(self.motor_velocity_cap_turns_s, self.wheel_radius_m, self.gear_ratio)

    def traction_limits_mps2(self, factor: float = 1.0) -> tuple[float, float]:
        """Static traction as (speeding-up, braking) ground accelerations of one side."""
        mu_g = self.friction_coefficient * factor * GRAVITY_MPS2
        return mu_g * self.drive_load_share_accel, mu_g * self.drive_load_share_brake


@dataclass
class ChairState:
    """Pose and twist of the chair's base link (world frame), and each side's wheel and ground."""

    t: float = 0.0
    x: float = 0.0
    y: float = 0.0
    yaw: float = 0.0
    v: float = 0.0  # forward ground speed, m/s
    omega: float = 0.0  # yaw rate, rad/s
    wheel_mps: list[float] = field(default_factory=lambda: [0.0, 0.0])  # wheel surface speed (l, r)
    ground_mps: list[float] = field(default_factory=lambda: [0.0, 0.0])  # ground speed at each wheel
    wheel_angle_rad: list[float] = field(default_factory=lambda: [0.0, 0.0])  # cumulative, wheel side
    slipping: list[bool] = field(default_factory=lambda: [False, False])
    accel_body: tuple[float, float] = (0.0, 0.0)  # (forward, left) acceleration, m/s^2
    faults: int = 0  # non-finite setpoints received (treated as zero)

    def copy(self) -> ChairState:
        return ChairState(self.t, self.x, self.y, self.yaw, self.v, self.omega, list(self.wheel_mps),
                          list(self.ground_mps), list(self.wheel_angle_rad), list(self.slipping),
                          self.accel_body, self.faults)


def move_toward(u: float, target: float, h: float, a_up: float, a_down: float) -> float:
    """``u`` moved toward ``target`` over ``h`` seconds without overshooting it, at most ``a_up`` while
    ``|u|`` grows and ``a_down`` while it shrinks (the zero crossing is split exactly)."""
    if target == u or h <= 0.0:
        return u
    direction = 1.0 if target > u else -1.0
    if u == 0.0 or (u > 0.0) == (direction > 0.0):  # speeding up all the way
        return min(target, u + a_up * h) if direction > 0 else max(target, u - a_up * h)
    # braking first: reach zero after t0, then speed up the other way for the rest
    t0 = abs(u) / a_down
    new = u + direction * a_down * h if t0 >= h else direction * a_up * (h - t0)
    return min(target, new) if direction > 0 else max(target, new)


class ChairPlant:
    """The wheelchair: motor setpoints in, pose/twist and wheel angles out (see the module doc)."""

    def __init__(self, params: ChairPlantParams | None = None, rng: np.random.Generator | None = None,
                 *, x: float = 0.0, y: float = 0.0, yaw: float = 0.0, t: float = 0.0) -> None:
        self.params = p = params or ChairPlantParams()
        self._rng = rng if rng is not None else np.random.default_rng(0)
        self.state = ChairState(t=t, x=x, y=y, yaw=yaw)
        self._setpoint_turns_s = [0.0, 0.0]  # defaults to stopped
        self._setpoint_mps = [0.0, 0.0]  # the same, clamped to the cap, at the wheel surface
        self._command_t: float | None = None
        self._normals: list[float] = []  # drawn from the Generator in blocks (cheap, still deterministic)
        self._friction_z = [self._normal(), self._normal()]  # latent of the friction process, per side
        self._friction_dt = 0.0  # time since the friction process last moved
        self._cap = p.wheel_speed_cap_mps
        self._to_surface = _TWO_PI * p.wheel_radius_m / p.gear_ratio
        self._traction = p.traction_limits_mps2()
        self._kinetic = p.kinetic_friction_ratio

    # ---------------------------------------------------------------- input
    def command(self, left_turns_s: float, right_turns_s: float, t: float | None = None) -> None:
        """Set the motor velocity setpoints (rev/s, motor side); a non-finite value means zero."""
        sp = []
        for value in (left_turns_s, right_turns_s):
            if math.isfinite(value):
                sp.append(float(value))
            else:
                self.state.faults += 1
                sp.append(0.0)
        self._setpoint_turns_s = sp
        self._setpoint_mps = [min(self._cap, max(-self._cap, v * self._to_surface)) for v in sp]
        self._command_t = self.state.t if t is None else t

    def command_msg(self, msg: ChairMotorCommand) -> None:
        self.command(msg.left_turns_s, msg.right_turns_s, msg.stamp)

    @property
    def setpoint_turns_s(self) -> tuple[float, float]:
        return self._setpoint_turns_s[0], self._setpoint_turns_s[1]

    # ---------------------------------------------------------------- derived
    def motor_turns(self) -> tuple[float, float]:
        """Cumulative motor revolutions per side (what the encoders count)."""
        k = self.params.gear_ratio / _TWO_PI
        return self.state.wheel_angle_rad[0] * k, self.state.wheel_angle_rad[1] * k

    def friction_factors(self) -> tuple[float, float]:
        """Current traction factor per side, in [1 - friction_variation, 1]."""
        z = self._friction_z
        var = self.params.friction_variation
        return (1.0 - var / (1.0 + math.exp(-2.0 * z[0])), 1.0 - var / (1.0 + math.exp(-2.0 * z[1])))

    def _normal(self) -> float:
        if not self._normals:
            self._normals = self._rng.standard_normal(1024).tolist()
        return self._normals.pop()

    # ---------------------------------------------------------------- dynamics
    def advance(self, t: float) -> ChairState:
        """Step the plant to time ``t`` (no-op if ``t`` is not ahead)."""
        dt = t - self.state.t
        if dt > 0.0:
            self.step(dt)
            self.state.t = t  # exact, no accumulated rounding
        return self.state

    def setpoint_stale(self, t: float) -> bool:
        """True while the ODrive watchdog holds the motors at zero (no setpoint for its timeout)."""
        return self._stale_by(t)

    def _stale_by(self, t: float) -> bool:
        timeout = self.params.watchdog_timeout_s
        return timeout is not None and self._command_t is not None and t - self._command_t > timeout

    def step(self, dt: float) -> ChairState:
        if not math.isfinite(dt) or dt < 0.0:
            raise ValueError(f"step needs a finite, non-negative dt, got {dt}")
        s = self.state
        sp = self._setpoint_mps
        settled = (not s.slipping[0] and not s.slipping[1] and s.wheel_mps[0] == s.ground_mps[0]
                   and s.wheel_mps[1] == s.ground_mps[1])
        if settled and not any(s.wheel_mps) and not any(sp):
            s.t += dt  # at rest and commanded to rest: nothing moves (the common case, made cheap)
            s.accel_body = (0.0, 0.0)
        elif settled and s.wheel_mps == sp and not self._stale_by(s.t + dt):
            self._cruise(dt)  # wheels at their setpoints, gripping: an exact constant-twist arc
        else:
            n = max(1, math.ceil(dt / self.params.max_substep_s - 1e-9))
            h = dt / n
            factors = self.friction_factors() if self.params.friction_variation > 0.0 else (1.0, 1.0)
            for _ in range(n):
                self._substep(h, factors)
        self._friction_dt += dt
        if self._friction_dt >= 0.01:  # the traction varies over ~0.5 s: 10 ms updates are plenty
            self._advance_friction(self._friction_dt)
            self._friction_dt = 0.0
        return self.state

    def _cruise(self, dt: float) -> None:
        s, r = self.state, self.params.wheel_radius_m
        v, omega = s.v, s.omega
        yaw_mid = s.yaw + 0.5 * omega * dt
        # chord of the arc: length v dt sinc(omega dt / 2), along the mid-yaw
        half = 0.5 * omega * dt
        chord = v * dt * (math.sin(half) / half if abs(half) > 1e-9 else 1.0)
        s.x += chord * math.cos(yaw_mid)
        s.y += chord * math.sin(yaw_mid)
        s.yaw = math.remainder(s.yaw + omega * dt, _TWO_PI)
        s.wheel_angle_rad[0] += s.wheel_mps[0] * dt / r
        s.wheel_angle_rad[1] += s.wheel_mps[1] * dt / r
        s.accel_body = (0.0, v * omega)
        s.t += dt

    def _substep(self, h: float, factors: tuple[float, float]) -> None:
        p, s = self.params, self.state
        stale = self._stale_by(s.t)
        decay = math.exp(-h / p.motor_time_constant_s)
        up0, down0 = self._traction
        kin = self._kinetic
        a_motor, a_spin = p.motor_accel_limit_mps2, p.spin_accel_limit_mps2
        v_old = s.v
        for i in range(2):
            sp = 0.0 if stale else self._setpoint_mps[i]
            w, u = s.wheel_mps[i], s.ground_mps[i]
            w_first_order = sp + (w - sp) * decay  # the velocity loop's wish for the wheel
            if abs(w_first_order - sp) < 1e-9:
                w_first_order = sp  # settled: lets the chair come exactly to rest or to cruise
            a_up, a_down = up0 * factors[i], down0 * factors[i]
            if not s.slipping[i] and abs(w_first_order - w) <= min(a_up, a_down, a_motor) * h:
                w_new = u_new = w_first_order  # gripping, and well inside every limit (the usual case)
            elif not s.slipping[i]:
                w_motor = move_toward(w, w_first_order, h, a_motor, a_motor)
                u_grip = move_toward(u, w_motor, h, a_up, a_down)
                if abs(u_grip - w_motor) <= 1e-12:
                    w_new = u_new = w_motor
                else:  # the motor asks more than the tyre holds: it breaks loose
                    w_new = move_toward(w, w_first_order, h, a_spin, a_spin)
                    u_new = move_toward(u, w_new, h, a_up * kin, a_down * kin)
                    s.slipping[i] = abs(u_new - w_new) > 1e-12
            else:
                w_new = move_toward(w, w_first_order, h, a_spin, a_spin)
                u_new = move_toward(u, w_new, h, a_up * kin, a_down * kin)
                if abs(u_new - w_new) <= 1e-12:
                    s.slipping[i] = False
                    u_new = w_new
            s.wheel_angle_rad[i] += 0.5 * (w + w_new) * h / p.wheel_radius_m
            s.wheel_mps[i], s.ground_mps[i] = w_new, u_new
        u_l, u_r = s.ground_mps
        v_new = 0.5 * (u_l + u_r)
        omega_new = (u_r - u_l) / p.track_m
        v_mid, omega_mid = 0.5 * (v_old + v_new), 0.5 * (s.omega + omega_new)
        yaw_mid = s.yaw + 0.5 * omega_mid * h
        s.x += v_mid * math.cos(yaw_mid) * h
        s.y += v_mid * math.sin(yaw_mid) * h
        s.yaw = math.remainder(s.yaw + omega_mid * h, _TWO_PI)
        s.accel_body = ((v_new - v_old) / h, v_mid * omega_mid)
        s.v, s.omega = v_new, omega_new
        s.t += h

    def _advance_friction(self, h: float) -> None:
        """Ornstein-Uhlenbeck latent, unit variance, correlation time friction_correlation_s."""
        if self.params.friction_variation <= 0.0:
            return
        a = math.exp(-h / self.params.friction_correlation_s)
        b = math.sqrt(1.0 - a * a)
        z = self._friction_z
        self._friction_z = [a * z[0] + b * self._normal(), a * z[1] + b * self._normal()]
