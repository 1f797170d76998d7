"""The simulated WAM: seven joints under their own controllers, tracking a streamed reference.

What the real arm does and the driver has to live with:
- the joint controllers (libbarrett's PID plus feed-forward on the WAM's computer) follow a
  reference streamed at the controller rate; between two setpoints the controller extrapolates
  the last one with its velocity and acceleration, as libbarrett's trajectory interpolation does;
- the torque loop does not act at once: the achieved acceleration follows the commanded one with a
  first-order lag (motor current bandwidth, cable stretch), which is where tracking lag comes from;
- the motors saturate: the achieved acceleration and velocity are capped by what the arm can do
  (above the driver's limits: the driver's are the original code's safe values), and the joints
  stop on their hard stops (the DH table's ranges, ENVIRONMENT.md).

``step(dt)`` is pure and deterministic. The racket face comes from the shared forward kinematics.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from esther_shared import wam
from esther_shared.geometry import F64

N = wam.N


@dataclass(frozen=True)
class ArmPlantParams:
    # Joint controller: PD around the reference plus its acceleration as feed-forward. 25 Hz
    # critically damped is a typical position bandwidth for the WAM's cable-driven joints.
    bandwidth_hz: float = 25.0
    damping: float = 1.0
    # Torque loop: achieved acceleration lags the commanded one by this time constant.
    torque_lag_s: float = 0.003
    # What the motors can do at 80 V (ESTHER's supply): 1.5x the driver's limits.
    a_cap: tuple[float, ...] = tuple(1.5 * a for a in wam.WAM_LIMITS.a_max)
    v_cap: tuple[float, ...] = tuple(1.2 * v for v in wam.WAM_LIMITS.v_max)
    # Hard stops: the DH table's ranges (ENVIRONMENT.md), a little wider than the driver's limits.
    q_stop_min: tuple[float, ...] = (-2.6, -2.0, -2.8, -0.9, -4.76, -1.6, -3.0)
    q_stop_max: tuple[float, ...] = (2.6, 2.0, 2.8, 3.1, 1.24, 1.6, 3.0)
    # A reference older than this is not extrapolated further (the controller holds it).
    max_extrapolation_s: float = 0.02


@dataclass
class ArmPlant:
    """State of the simulated arm; time ``t`` is the plant's own clock (s)."""

    params: ArmPlantParams = field(default_factory=ArmPlantParams)
    q: F64 = field(default_factory=lambda: np.zeros(N))
    qd: F64 = field(default_factory=lambda: np.zeros(N))
    t: float = 0.0
    acc: F64 = field(default_factory=lambda: np.zeros(N))
    ref_stamp: float | None = None
    ref_q: F64 = field(default_factory=lambda: np.zeros(N))
    ref_qd: F64 = field(default_factory=lambda: np.zeros(N))
    ref_qdd: F64 = field(default_factory=lambda: np.zeros(N))
    at_stop: NDArray[np.bool_] = field(default_factory=lambda: np.zeros(N, dtype=bool))
    # Setpoints stamped ahead of the plant's clock (a driver streaming ahead of a slow bus), in stamp
    # order: each becomes the reference when the plant's clock reaches its stamp.
    ahead: deque[tuple[float, F64, F64, F64]] = field(default_factory=deque)

    @staticmethod
    def at_rest(q: F64 | list[float] | tuple[float, ...], t: float = 0.0,
                params: ArmPlantParams | None = None) -> ArmPlant:
        qa = np.asarray(q, dtype=float).reshape(N).copy()
        p = ArmPlant(params or ArmPlantParams(), q=qa, t=t)
        p.ref_q = qa.copy()
        return p

    def set_reference(self, stamp: float, q: F64 | tuple[float, ...], qd: F64 | tuple[float, ...],
                      qdd: F64 | tuple[float, ...]) -> None:
        """A setpoint from the driver (schemas.ArmSetpoint), valid from ``stamp``: at once if that is
        not after the plant's clock, else when the clock gets there (a later setpoint for an earlier
        time replaces those queued after it: the driver changed its plan)."""
        ref = (float(stamp), np.asarray(q, dtype=float).reshape(N).copy(),
               np.asarray(qd, dtype=float).reshape(N).copy(), np.asarray(qdd, dtype=float).reshape(N).copy())
        if ref[0] > self.t:
            while self.ahead and self.ahead[-1][0] >= ref[0]:
                self.ahead.pop()
            last = self.ahead[-1] if self.ahead else (self.ref_stamp, self.ref_q, self.ref_qd, self.ref_qdd)
            if not (ref[2].any() or ref[3].any() or last[2].any() or last[3].any()) and \
                    np.array_equal(ref[1], last[1]):
                return  # the same hold again: nothing to queue (and the plant can rest)
            self.ahead.append(ref)
            return
        self.ahead.clear()
        self.ref_stamp, self.ref_q, self.ref_qd, self.ref_qdd = ref

    def _promote(self, t: float) -> None:
        while self.ahead and self.ahead[0][0] <= t:
            self.ref_stamp, self.ref_q, self.ref_qd, self.ref_qdd = self.ahead.popleft()

    def __post_init__(self) -> None:
        p = self.params
        self._a_cap = np.asarray(p.a_cap, dtype=float)
        self._v_cap = np.asarray(p.v_cap, dtype=float)
        self._lo = np.asarray(p.q_stop_min, dtype=float)
        self._hi = np.asarray(p.q_stop_max, dtype=float)
        self._w = 2.0 * np.pi * p.bandwidth_hz
        self._zero = np.zeros(N)

    def reference(self, t: float) -> tuple[F64, F64, F64]:
        if self.ahead:
            self._promote(t)
        if self.ref_stamp is None:
            return self.ref_q, self._zero, self._zero
        tau = min(max(t - self.ref_stamp, 0.0), self.params.max_extrapolation_s)
        return (self.ref_q + (self.ref_qd + (0.5 * tau) * self.ref_qdd) * tau, self.ref_qd + self.ref_qdd * tau,
                self.ref_qdd)

    def step(self, dt: float) -> None:
        """Advance by ``dt`` seconds (semi-implicit Euler; use dt <= 1 ms)."""
        if dt <= 0.0:
            return
        p = self.params
        w, a_cap = self._w, self._a_cap
        q_r, qd_r, qdd_r = self.reference(self.t)
        # Cascaded position -> velocity loop, the same PD in its linear range. The position loop's
        # correction is capped at the speed from which half the acceleration cap still stops on the
        # target, so a large error (a fault, a step) converges without a saturated limit cycle.
        e = q_r - self.q
        ae = np.abs(e)
        v_corr = np.copysign(np.minimum((w / (2.0 * p.damping)) * ae, np.sqrt(a_cap * ae)), e)
        a_cmd = qdd_r + (2.0 * p.damping * w) * (qd_r + v_corr - self.qd)
        a_cmd = np.minimum(np.maximum(a_cmd, -a_cap), a_cap)
        alpha = dt / (p.torque_lag_s + dt) if p.torque_lag_s > 0 else 1.0
        self.acc = self.acc + alpha * (a_cmd - self.acc)
        v_cap = self._v_cap
        self.qd = np.minimum(np.maximum(self.qd + self.acc * dt, -v_cap), v_cap)
        self.q = self.q + self.qd * dt
        below, above = self.q < self._lo, self.q > self._hi
        self.at_stop = below | above
        if self.at_stop.any():
            self.q = np.minimum(np.maximum(self.q, self._lo), self._hi)
            self.qd = np.where(self.at_stop, 0.0, self.qd)
            self.acc = np.where(self.at_stop, 0.0, self.acc)
        self.t += dt

    def advance_to(self, t: float, max_step_s: float = 0.0005) -> None:
        """Step in slices of at most ``max_step_s`` until the plant's clock reaches ``t``."""
        while self.t < t - 1e-12:
            self.step(min(max_step_s, t - self.t))

    def racket_face(self, chair: tuple[float, float, float] | None = None) -> wam.RacketFace:
        """Racket face in the chair frame, or the world given the chair pose (x, y, yaw)."""
        return wam.racket_face(self.q, chair)

    def racket_velocity(self, chair: tuple[float, float, float] | None = None) -> F64:
        """Racket-centre velocity from the joints (add the chair's own motion for the world)."""
        return wam.racket_velocity(self.q, self.qd, chair)
