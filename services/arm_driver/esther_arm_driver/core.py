"""The arm driver's pure core: which trajectory runs, what the joints are told, when to stop.

No I/O and no clock: every call takes ``now`` (court-clock seconds).

- A command (schemas.ArmCommand) is a piecewise-constant-acceleration trajectory
  (``esther_shared.wam.Knots``). It is accepted only if it keeps every position, velocity and
  acceleration limit, ends at rest, is fresh, and starts where the arm will be at its start time;
  otherwise it is refused with the reason and whatever ran before keeps running. Never clipped.
- An accepted command replaces the running one at its ``start``. Commands wait in a queue by start
  time: a newer one drops the queued ones that start at or after it, never one due before it (a
  planner re-planning every 10 ms for 20 ms ahead would otherwise replace each command before it
  ran, and the arm would never leave its hold while the plans moved on without it).
- Tracking is judged against the reference that was sent for the feedback's sample time (a short
  history of it), not against whichever trajectory runs when the sample arrives.
- Safe hold: an E-stop, a stale command (its trajectory still moving ``max_command_age`` after it
  was issued), stale feedback or a tracking fault make every joint decelerate at its acceleration
  limit from the current reference to rest, then hold. Only a new, valid command leaves it (and
  not while the E-stop is engaged).
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

import numpy as np

from esther_shared import schemas as s
from esther_shared import wam
from esther_shared.geometry import F64
from esther_shared.robot import JOINT_NAMES, WAM_LIMITS, JointLimits


@dataclass(frozen=True)
class DriverConfig:
    limits: JointLimits = WAM_LIMITS
    max_command_delay_s: float = 0.1
    max_command_age_s: float = 5.0
    start_tolerance_s: float = 0.005
    max_start_ahead_s: float = 10.0
    match_q_rad: float = 0.02
    match_qd_rps: float = 0.1
    feedback_timeout_s: float = 0.05
    max_tracking_error_rad: float = 0.25
    # A sample is judged against the references sent over this long before it: the arm follows its
    # setpoints late by the link's delay (the WAM's CAN: ms; a simulated plant over the bus: tens).
    max_tracking_lag_s: float = 0.01
    brake_fraction: float = 1.0


@dataclass
class Running:
    plan_id: int
    start: float
    stamp: float
    knots: wam.Knots

    @property
    def end(self) -> float:
        return self.start + self.knots.duration


def brake(q: F64, qd: F64, limits: JointLimits, fraction: float) -> wam.Knots:
    """Every joint to rest at ``fraction`` of its acceleration limit (knots merged over joints)."""
    a_max = np.asarray(limits.a_max) * fraction
    t_stop = np.abs(qd) / a_max
    a = -np.sign(qd) * a_max
    times = np.unique(np.concatenate([[0.0], t_stop[t_stop > 1e-12]]))
    if len(times) == 1:
        times = np.array([0.0, 1e-3])
    Q, V, A = np.empty((len(times), 7)), np.empty((len(times), 7)), np.zeros((len(times), 7))
    for i, t in enumerate(times):
        tau = np.minimum(t, t_stop)
        Q[i] = q + qd * tau + 0.5 * a * tau * tau
        V[i] = np.where(t >= t_stop - 1e-12, 0.0, qd + a * tau)
        A[i] = np.where(t < t_stop - 1e-12, a, 0.0)
    A[-1] = 0.0
    return wam.Knots(times, Q, V, A)


class ArmDriverCore:
    def __init__(self, cfg: DriverConfig | None = None) -> None:
        self.cfg = cfg or DriverConfig()
        self.q_min, self.q_max, self.v_max, self.a_max = self.cfg.limits.arrays()
        self.running: Running | None = None
        self.queue: list[Running] = []  # accepted, not yet started; by start time
        # (time, reference) for the last feedback_timeout plus the tracking lag: what each sample is
        # judged against.
        self._sent: deque[tuple[float, F64]] = deque()
        self.hold_q: F64 | None = None
        self.safe: Running | None = None  # the brake trajectory while in safe hold
        self.estop = False
        self.fault = ""
        self.reason = ""
        self.plan_id = 0
        self.last_feedback: float | None = None
        self.refusals = 0
        self.last_refusal = ""

    # ---------------------------------------------------------------- inputs
    @property
    def ready(self) -> bool:
        return self.hold_q is not None

    def on_feedback(self, q: F64, stamp_received: float, now: float, sampled: float | None = None) -> None:
        """A measurement; ``sampled``: when the arm took it (tracking is judged against the
        reference then: a sample 30 ms old in a 10 rad/s swing is 0.3 rad behind the reference now)."""
        if self.hold_q is None:
            self.hold_q = np.clip(np.asarray(q, dtype=float), self.q_min, self.q_max)
        self.last_feedback = stamp_received
        if self.fault.startswith("no feedback"):
            self.fault = ""
        t_ref = now if sampled is None else min(max(sampled, now - self.cfg.feedback_timeout_s), now)
        err = self._tracking_error(np.asarray(q, dtype=float), t_ref)
        if err is None:
            ref, _, _ = self.reference(t_ref)
            err = np.abs(np.asarray(q) - ref)
        j = int(np.argmax(err))
        if err[j] > self.cfg.max_tracking_error_rad and self.safe is None:
            self.enter_safe_hold(now, f"tracking error {err[j]:.3f} rad on {JOINT_NAMES[j]}", fault=True)

    def _tracking_error(self, q: F64, t: float) -> F64 | None:
        """Per joint, the distance from ``q`` to the nearest reference sent in the
        ``max_tracking_lag_s`` before ``t`` (None outside the history): a joint late by the link's
        delay follows; one stuck or pushed away is as far from every one of them."""
        end = self._sent_at(t)
        if end is None:
            return None
        lo = t - self.cfg.max_tracking_lag_s
        err = np.abs(q - end)
        for t_i, q_i in reversed(self._sent):
            if t_i > t:
                continue
            if t_i < lo:
                break
            err = np.minimum(err, np.abs(q - q_i))
        start = self._sent_at(lo)
        return err if start is None else np.minimum(err, np.abs(q - start))

    def _sent_at(self, t: float) -> F64 | None:
        """The reference sent for time ``t`` (linear between two setpoints), None outside the history."""
        h = self._sent
        if not h or t < h[0][0] or t > h[-1][0]:
            return None
        i = len(h) - 1
        while i > 0 and h[i - 1][0] > t:
            i -= 1
        if i == 0 or h[i][0] == t:
            return h[i][1]
        (t0, q0), (t1, q1) = h[i - 1], h[i]
        return q0 + (q1 - q0) * ((t - t0) / (t1 - t0))

    def check_feedback(self, now: float) -> None:
        if self.last_feedback is not None and now - self.last_feedback > self.cfg.feedback_timeout_s and \
                not self.fault:
            self.enter_safe_hold(now, f"no feedback for {(now - self.last_feedback) * 1e3:.0f} ms", fault=True)

    def on_estop(self, msg: s.EStop, now: float) -> None:
        if msg.engaged and not self.estop:
            self.estop = True
            self.enter_safe_hold(now, f"E-stop from {msg.source}: {msg.reason}"[:200])
        elif not msg.engaged and self.estop:
            self.estop = False
            self.reason = "E-stop released; holding until a new command"

    def on_command(self, cmd: s.ArmCommand, now: float) -> str:
        """'' if accepted, else the reason for refusing it."""
        why = self._validate(cmd, now)
        if why:
            self.refusals += 1
            self.last_refusal = f"plan {cmd.plan_id}: {why}"[:200]
            return why
        self.queue = [r for r in self.queue if r.start < cmd.start]
        self.queue.append(Running(cmd.plan_id, cmd.start, cmd.stamp, _knots(cmd)))
        return ""

    def _validate(self, cmd: s.ArmCommand, now: float) -> str:
        c = self.cfg
        if self.estop:
            return "E-stop engaged"
        if self.hold_q is None:
            return "no arm feedback yet"
        if self.fault and self.fault.startswith("no feedback"):
            return self.fault
        if now - cmd.stamp > c.max_command_delay_s:
            return f"stale command: issued {(now - cmd.stamp) * 1e3:.0f} ms ago"
        if cmd.start < now - c.start_tolerance_s:
            return f"starts {(now - cmd.start) * 1e3:.1f} ms in the past"
        if cmd.start > now + c.max_start_ahead_s:
            return f"starts {cmd.start - now:.1f} s ahead"
        k = _knots(cmd)
        if cmd.stamp + c.max_command_age_s < cmd.start + k.duration:
            return f"runs {cmd.start + k.duration - cmd.stamp:.1f} s past its issue, more than {c.max_command_age_s} s"
        why = wam.check_knots(k, c.limits)
        if why:
            return why
        if np.any(np.abs(k.qd[-1]) > 1e-6):
            return "does not end at rest"
        q_exp, qd_exp, _ = self.reference(cmd.start)
        dq = np.abs(k.q[0] - q_exp)
        dqd = np.abs(k.qd[0] - qd_exp)
        j = int(np.argmax(dq))
        if dq[j] > c.match_q_rad:
            return f"first point {dq[j]:.3f} rad from where {JOINT_NAMES[j]} will be at its start"
        j = int(np.argmax(dqd))
        if dqd[j] > c.match_qd_rps:
            return f"first point {dqd[j]:.3f} rad/s from {JOINT_NAMES[j]}'s speed at its start"
        return ""

    # ---------------------------------------------------------------- outputs
    def enter_safe_hold(self, now: float, reason: str, *, fault: bool = False) -> None:
        q, qd, _ = self.reference(now)
        self.safe = Running(self.plan_id, now, now, brake(q, qd, self.cfg.limits, self.cfg.brake_fraction))
        self.running = None
        self.queue = []
        self.reason = reason[:200]
        if fault:
            self.fault = reason

    def _due(self, now: float) -> int:
        """How many queued commands have started by ``now`` (the queue is in start order)."""
        return sum(1 for q in self.queue if q.start <= now)

    def reference(self, now: float) -> tuple[F64, F64, F64]:
        """The joint reference at ``now``, counting the queued commands due by then."""
        n = self._due(now)
        r: Running | None = self.queue[n - 1] if n else (self.safe or self.running)
        if r is not None:
            return r.knots.evaluate(now - r.start)
        q = self.hold_q if self.hold_q is not None else np.zeros(7)
        return q.copy(), np.zeros(7), np.zeros(7)

    def reference_limited(self, t: float) -> tuple[F64, F64, F64]:
        """The reference at ``t`` (ahead of the last ``setpoint``), within the limits, changing nothing."""
        q, qd, qdd = self.reference(t)
        return (np.clip(q, self.q_min, self.q_max), np.clip(qd, -self.v_max, self.v_max),
                np.clip(qdd, -self.a_max, self.a_max))

    def setpoint(self, now: float) -> tuple[F64, F64, F64] | None:
        """Advance to ``now`` and return what the joints are told, or None before any feedback."""
        if self.hold_q is None:
            return None
        sp = self._advance(now)
        h = self._sent
        while h and h[-1][0] >= now:  # a clock that went back: the history after it is void
            h.pop()
        h.append((now, sp[0]))
        while len(h) > 1 and h[1][0] < now - self.cfg.feedback_timeout_s - self.cfg.max_tracking_lag_s:
            h.popleft()
        return sp

    def _advance(self, now: float) -> tuple[F64, F64, F64]:
        assert self.hold_q is not None
        self.check_feedback(now)
        n = self._due(now)
        if n:
            self.running = self.queue[n - 1]
            del self.queue[:n]
            self.safe = None
            self.fault = ""
            self.reason = ""
            self.plan_id = self.running.plan_id
        r = self.safe or self.running
        if r is self.running and r is not None and now > r.stamp + self.cfg.max_command_age_s and \
                now < r.end:
            self.enter_safe_hold(now, f"stale command: plan {r.plan_id} still moving "
                                 f"{self.cfg.max_command_age_s:.1f} s after it was issued")
            r = self.safe
        if r is None:
            assert self.hold_q is not None
            return self.hold_q.copy(), np.zeros(7), np.zeros(7)
        q, qd, qdd = r.knots.evaluate(now - r.start)
        if now >= r.end:
            self.hold_q = r.knots.q[-1].copy()
            if r is self.running:
                self.running = None
        # Last line: the reference never leaves the limits, whatever happened above.
        q = np.clip(q, self.q_min, self.q_max)
        qd = np.clip(qd, -self.v_max, self.v_max)
        qdd = np.clip(qdd, -self.a_max, self.a_max)
        return q, qd, qdd

    def status(self, now: float) -> tuple[s.ArmStatus, str]:
        if self.fault:
            return s.ArmStatus.FAULT, self.fault[:200]
        if self.safe is not None or self.estop:
            return s.ArmStatus.SAFE_HOLD, self.reason
        if self.running is not None and now < self.running.end:
            return s.ArmStatus.EXECUTING, ""
        return s.ArmStatus.HOLDING, self.reason


def _knots(cmd: s.ArmCommand) -> wam.Knots:
    pts = cmd.points
    return wam.Knots(np.array([p.t for p in pts]) - pts[0].t, np.array([p.q for p in pts]),
                     np.array([p.qd for p in pts]), np.array([p.qdd for p in pts]))
