"""The strategizer's pure core: decisions from predictions, the chair's and the arm's state.

No I/O and no clock: every handler takes ``now`` and returns what to publish and what to log.

Per flight:
1. the first ball states move the chair early toward the ball's lateral position at the plane (the
   running mean of the fusion's estimates carried along their lateral velocity, until the first
   confident prediction), as the paper did with the detected position;
2. every fresh, confident prediction that crosses the plane is planned: contact point and time,
   contact joints, chair pose, palm yaw for the aim, the whole joint trajectory from the arm's
   state; a plan that moved by less than a threshold is not re-sent;
3. the arm's trajectory is replanned until ``replan_cutoff_ms`` before the trigger (the earliest
   joint's swing start): then the stroke is FROZEN, at the trigger TRIGGERED; the chair's goal is
   refined until ``base_cutoff_ms`` before contact;
4. after the swing, the arm goes back to the ready pose (the nominal stroke's start).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from esther_shared import schemas as s
from esther_shared import wam
from esther_shared.geometry import F64, rot_z
from esther_strategizer.intercept import (
    Contact,
    InterceptConfig,
    centre_in_chair,
    plan_contact,
    shoulder_pitch_range,
    solve_shoulder_pitch,
)
from esther_strategizer.stroke import (
    SHOULDER_PITCH,
    brake_knots,
    joint_velocity_at_contact,
    lead_time,
    move_knots,
    retarget_joint,
    stroke_knots,
)


@dataclass(frozen=True)
class CoreConfig:
    intercept: InterceptConfig = field(default_factory=InterceptConfig)
    nominal_height_m: float = 1.36
    prediction_max_age_s: float = 0.15
    command_lead_s: float = 0.02
    replan_cutoff_s: float = 0.03
    base_cutoff_s: float = 0.3
    replan_min_change_m: float = 0.002
    replan_min_change_s: float = 0.001
    early_goal_min_change_m: float = 0.05
    # The early move waits until the ball's lateral place at the plane is known to this (1 sigma).
    early_max_std_m: float = 0.5
    chair_accel_mps2: float = 1.42
    chair_decel_mps2: float = 1.60
    chair_speed_mps: float = 2.0
    chair_margin_s: float = 0.1
    chair_tolerance_m: float = 0.04
    ready_delay_s: float = 0.3
    ready_tolerance_rad: float = 0.02
    # The base driver stops the chair when its goal is older than its timeout (300 ms): the current goal
    # is re-sent this often until well after its arrival time, so that an unchanged goal is not stale.
    goal_refresh_s: float = 0.1
    goal_hold_s: float = 1.0
    # The stroke must start ~0.6 s before contact, often before the bounce, when the fusion's own
    # `confident` (a few cm) cannot hold yet: plan on predictions within these, refine as they improve.
    plan_max_point_std_m: float = 0.6
    plan_max_time_std_s: float = 0.3
    # After the trigger the swing's timing is committed, but the bounce comes ~0.1 s later and with
    # it the height to a few cm: shoulder pitch (which sets the height) is retargeted until this
    # long before contact, when it changes by more than height_min_change_rad (~0.6 cm of racket).
    swing_cutoff_s: float = 0.08
    height_min_change_rad: float = 0.004
    # ... on predictions whose height is known to this (1 sigma): the first ones after the bounce
    # are ~10-20 cm off and would make the shoulder chase them.
    swing_max_height_std_m: float = 0.05
    # A held or faulted arm counts as at rest (the driver's hold point) below this joint speed.
    arm_at_rest_rps: float = 0.05
    # The driver runs an accepted command from its start and refuses one arriving 5 ms after it: an
    # arm state stamped this long after our command's start that names another plan says it was
    # never taken (the driver's one REFUSED state for it can be lost, see on_arm_state).
    arm_take_s: float = 0.1


Event = tuple[str, dict[str, Any]]


@dataclass
class Outputs:
    plan: s.StrokePlan | None = None
    goal: s.BaseGoal | None = None
    command: s.ArmCommand | None = None
    hit_plane: s.HitPlane | None = None
    events: list[Event] = field(default_factory=list)

    def log(self, msg: str, **fields: Any) -> None:
        self.events.append((msg, fields))


@dataclass
class Active:
    """The trajectory last sent to the arm: the stroke of a flight, or a move to the ready pose."""

    plan_id: int
    flight_id: int
    start: float
    knots: wam.Knots
    contact: Contact | None
    t_trigger: float
    t_end: float
    q_start: F64
    q_end: F64
    frozen: bool = False
    triggered: bool = False


def chair_travel_time(d: float, accel: float, decel: float, v_max: float, v0: float = 0.0) -> float:
    """Time to move ``d`` metres and stop, starting at speed ``v0`` along the same axis (trapezoid)."""
    return sum(dt for dt, *_ in chair_profile(d, accel, decel, v_max, v0))


def chair_profile(d: float, accel: float, decel: float, v_max: float,
                  v0: float = 0.0) -> list[tuple[float, float, float, float]]:
    """The time-optimal move of :func:`chair_travel_time` as spans of constant acceleration:
    (duration, start position, start speed, acceleration), along the chair's axis, from 0."""
    spans: list[tuple[float, float, float, float]] = []
    x, u = 0.0, v0

    def span(t: float, a: float) -> None:
        nonlocal x, u
        if t > 0.0:
            spans.append((t, x, u, a))
            x, u = x + u * t + 0.5 * a * t * t, u + a * t

    for _ in range(3):  # brake (moving away, or too fast to stop), then at most one more try
        s = 1.0 if d - x >= 0.0 else -1.0
        D, w = abs(d - x), s * u
        if w < 0.0 or w * w / (2.0 * decel) > D + 1e-12:
            span(abs(u) / decel, -math.copysign(decel, u))
            continue
        vp = math.sqrt((2.0 * D * accel * decel + w * w * decel) / (accel + decel))
        if vp <= v_max:
            span((vp - w) / accel, s * accel)
            span(vp / decel, -s * decel)
        else:
            d_ramps = (v_max * v_max - w * w) / (2.0 * accel) + v_max * v_max / (2.0 * decel)
            span((v_max - w) / accel, s * accel)
            span((D - d_ramps) / v_max, 0.0)
            span(v_max / decel, -s * decel)
        break
    return spans


def chair_shortfall(d: float, accel: float, decel: float, v_max: float, v0: float, *, after_s: float) -> float:
    """How far from ``d`` the chair still is ``after_s`` into its time-optimal move there (m)."""
    x, t = 0.0, max(after_s, 0.0)
    for dt, x0, u0, a in chair_profile(d, accel, decel, v_max, v0):
        if t <= dt:
            return abs(d - (x0 + u0 * t + 0.5 * a * t * t))
        t -= dt
        x = x0 + u0 * dt + 0.5 * a * dt * dt
    return abs(d - x)


class StrategizerCore:
    def __init__(self, cfg: CoreConfig | None = None) -> None:
        self.cfg = cfg or CoreConfig()
        ic = self.cfg.intercept
        self.shape = ic.shape
        self.mode = s.RobotMode.IDLE
        self.base: s.BaseState | None = None
        self.arm: s.ArmState | None = None
        self.flight_id: int | None = None
        self.flight_chair_x = 0.0
        self.early_goal_y: float | None = None
        self.confident_seen = False
        self.active: Active | None = None
        self.last_sent_plan: s.StrokePlan | None = None
        self.last_goal: s.BaseGoal | None = None
        self.plan_counter = 0
        self.plane_x: float | None = None
        self.lead_s = lead_time(self.shape)
        # The nominal stroke: a court-8m ball at the nominal height on the nominal forehand, aimed.
        q2, _ = solve_shoulder_pitch(self.cfg.nominal_height_m, self.shape, ic)
        offset = rot_z(ic.chair_yaw_rad) @ centre_in_chair(self.shape, 0.0, q2 if q2 is not None else 1.0)
        nominal = plan_contact(np.array([0.0, float(offset[1]), self.cfg.nominal_height_m]),
                               np.array([-7.0, 0.0, -1.0]), 10.0, 0.0, ic)
        if nominal.ok:
            self.nominal_offset = nominal.point - np.array([nominal.chair[0], nominal.chair[1], 0.0])
            _, self.ready_q, _, _ = stroke_knots(nominal.q_contact, np.zeros(7), 0.0, nominal.q_contact, 10.0,
                                                 shape=self.shape)
        else:  # a configuration whose nominal height is out of reach: ready with the arm straight out
            self.nominal_offset = offset
            self.ready_q = np.array([-1.1, 1.0, self.shape.shoulder_yaw_rad, 0.9, self.shape.wrist_yaw_rad,
                                     self.shape.wrist_pitch_rad, 0.0])
        self.ready_requested_at: float | None = None

    # ---------------------------------------------------------------- inputs
    def on_mode(self, msg: s.ModeState, now: float) -> Outputs:
        out = Outputs()
        if msg.mode == self.mode:
            return out
        out.log("mode changed", old=str(self.mode), new=str(msg.mode), source=msg.source)
        self.mode = msg.mode
        if msg.mode != s.RobotMode.AUTONOMOUS and self.active is not None and not self.active.triggered:
            # Not autonomous: drop the stroke before its swing (the driver holds at the move's end).
            out.log("stroke cancelled: not autonomous", plan_id=self.active.plan_id)
            self._stop_arm(now, out)
        return out

    def on_base_state(self, msg: s.BaseState) -> None:
        self.base = msg

    def on_arm_state(self, msg: s.ArmState) -> Outputs:
        out = Outputs()
        self.arm = msg
        a = self.active
        # Our trajectory is gone if the driver refused it, or if it holds or faulted whatever it ran
        # (its plan id is then the one it stopped, not ours): plan again from where it says it is.
        if a is not None and ((msg.plan_id == a.plan_id and msg.status == s.ArmStatus.REFUSED)
                              or msg.status in (s.ArmStatus.SAFE_HOLD, s.ArmStatus.FAULT)):
            out.log("arm dropped our trajectory", plan_id=a.plan_id, status=str(msg.status), reason=msg.reason)
            self.active = None
        # The driver says REFUSED in one state only, and arm states come latest-only at 250 Hz: a node
        # that stalls gets a burst and keeps the last (a 13-minute soak stretch had every ball refused,
        # planned from the end of a stroke the arm never ran). A state well after our start that
        # still names another plan means ours was not taken: plan again from where the arm is.
        elif a is not None and msg.plan_id != a.plan_id and msg.stamp > a.start + self.cfg.arm_take_s:
            out.log("arm dropped our trajectory", plan_id=a.plan_id, status=str(msg.status),
                    reason=f"not taken: the arm runs plan {msg.plan_id} {msg.stamp - a.start:.3f} s after our start")
            self.active = None
        return out

    def on_ball_state(self, msg: s.BallState, now: float) -> Outputs:
        """Early move: toward the ball's lateral position before the predictions are confident."""
        out = Outputs()
        if not self._usable(msg.stamp, now, out, "ball state"):
            return out
        self._new_flight(msg.flight_id, out)
        if self.confident_seen or self.base is None:
            return out
        # The ball's lateral position carried to the plane along its lateral velocity (a fed ball
        # comes at the forehand diagonally: its y at the feeder is not its y at the plane), once its
        # variance says it is worth moving for: a track's first states are metres off. A ball moving
        # away from the robot (a return) or already past the plane is not followed.
        x, y = msg.position[0], msg.position[1]
        vx, vy = msg.velocity[0], msg.velocity[1]
        plane = self.flight_chair_x
        if not (vx < -0.5 and x > plane):
            return out
        dt = (plane - x) / vx
        var = msg.position_covariance[1][1] + dt * dt * msg.velocity_covariance[1][1]
        if math.sqrt(max(var, 0.0)) > self.cfg.early_max_std_m:
            return out
        y_ball = y + vy * dt
        y = y_ball - float(self.nominal_offset[1])
        if self.early_goal_y is None or abs(y - self.early_goal_y) > self.cfg.early_goal_min_change_m:
            self.early_goal_y = y
            out.goal = self._goal(now, self.flight_chair_x, y, now + 1.5, msg.flight_id)
            out.log("early move toward the ball's lateral position", flight_id=msg.flight_id, ball_y=round(y_ball, 3),
                    chair_y=round(y, 3), detections=msg.detections)
        return out

    def on_prediction(self, msg: s.BallPrediction, now: float) -> Outputs:
        out = Outputs()
        if not self._usable(msg.stamp, now, out, "prediction"):
            return out
        if not msg.crosses or not self.plannable(msg):
            return out
        self._new_flight(msg.flight_id, out)
        if self.base is None:
            out.log("no plan: no base state yet", flight_id=msg.flight_id)
            return out
        self.confident_seen = True
        if msg.t_cross <= now:
            return out
        a = self.active
        frozen = a is not None and a.flight_id == msg.flight_id and a.contact is not None and a.frozen
        ic = self.cfg.intercept
        # Before the swing a low prediction within two of its sigmas of the minimum is planned at the
        # minimum (the chair and arm get ready; the swing's correction meets the true height later).
        slack = 0.0 if frozen else 2.0 * math.sqrt(max(msg.covariance[2][2], 0.0))
        c = plan_contact(np.asarray(msg.point), np.asarray(msg.velocity), msg.t_cross, self.flight_chair_x, ic,
                         height_slack_m=slack)
        if not c.ok:
            if not frozen:
                self._refuse(now, msg, c.reason, out)
            return out
        goal_ok = c.t_contact - now > self.cfg.base_cutoff_s
        if frozen:
            if goal_ok:
                self._maybe_goal(now, c, msg.flight_id, out)
            if a is not None and a.contact is not None and a.triggered and \
                    now < a.contact.t_contact - self.cfg.swing_cutoff_s:
                self._correct_height(now, msg, a, out)
            return out
        # Can the chair be there in time?
        d = c.chair[1] - self.base.y
        v_y = self.base.v * math.sin(self.base.yaw)  # the chair drives along y when facing +-y
        need = chair_travel_time(d, self.cfg.chair_accel_mps2, self.cfg.chair_decel_mps2, self.cfg.chair_speed_mps,
                                 v_y)
        if goal_ok:
            self._maybe_goal(now, c, msg.flight_id, out)
        left = c.t_contact - now - self.cfg.chair_margin_s
        if need > left and chair_shortfall(d, self.cfg.chair_accel_mps2, self.cfg.chair_decel_mps2,
                                           self.cfg.chair_speed_mps, v_y, after_s=left) > self.cfg.chair_tolerance_m:
            self._refuse(now, msg, f"chair needs {need:.2f} s to move {d:+.2f} m, ball arrives in "
                         f"{c.t_contact - now:.2f} s", out, c)
            return out
        if a is not None and a.contact is not None and a.flight_id == msg.flight_id:
            moved = float(np.linalg.norm(c.point - a.contact.point))
            if moved < self.cfg.replan_min_change_m and abs(c.t_contact - a.contact.t_contact) < \
                    self.cfg.replan_min_change_s:
                return out
        self._plan_stroke(now, msg, c, out)
        return out

    def plannable(self, msg: s.BallPrediction) -> bool:
        """Confident, or certain enough for the stroke's deadline (see plan_max_*)."""
        if msg.confident:
            return True
        std = math.sqrt(max(msg.covariance[1][1], msg.covariance[2][2]))
        return std <= self.cfg.plan_max_point_std_m and msg.t_cross_std <= self.cfg.plan_max_time_std_s

    def tick(self, now: float) -> Outputs:
        """Periodic: hit plane, FROZEN/TRIGGERED transitions, return to the ready pose."""
        out = Outputs()
        if self.base is not None:
            x = self.base.x if self.flight_id is None else self.flight_chair_x
            plane = x  # the hitting plane through the robot (the paper); contacts are extrapolated from it
            if self.plane_x is None or abs(plane - self.plane_x) > 0.05 or self._period_due(now):
                self.plane_x = plane
                out.hit_plane = s.HitPlane(stamp=now, plane_x=plane)
        a = self.active
        if a is not None and a.contact is not None:
            if not a.frozen and now >= a.t_trigger - self.cfg.replan_cutoff_s - self.cfg.command_lead_s:
                a.frozen = True
                out.plan = self._plan_msg(now, a, s.PlanStatus.FROZEN, "replanning cut-off reached")
                out.log("stroke frozen", plan_id=a.plan_id, t_trigger=round(a.t_trigger, 4))
            if not a.triggered and now >= a.t_trigger:
                a.triggered = True
                out.plan = self._plan_msg(now, a, s.PlanStatus.TRIGGERED, "swing started")
                out.log("stroke triggered", plan_id=a.plan_id, t_contact=round(a.contact.t_contact, 4))
        g = self.last_goal
        if (out.goal is None and g is not None and now - g.stamp >= self.cfg.goal_refresh_s
                and now <= g.arrive_by + self.cfg.goal_hold_s):
            out.goal = self.last_goal = g.model_copy(update={"stamp": now})
        self._maybe_ready(now, out)
        return out

    # ---------------------------------------------------------------- internals
    _last_plane_s: float = -1e9

    def _period_due(self, now: float) -> bool:
        if now - self._last_plane_s >= 1.0:
            self._last_plane_s = now
            return True
        return False

    def _usable(self, stamp: float, now: float, out: Outputs, what: str) -> bool:
        if self.mode != s.RobotMode.AUTONOMOUS:
            return False
        if now - stamp > self.cfg.prediction_max_age_s:
            out.log(f"stale {what} ignored", age_ms=round((now - stamp) * 1e3, 1))
            return False
        return True

    def _new_flight(self, flight_id: int, out: Outputs) -> None:
        if flight_id == self.flight_id:
            return
        self.flight_id = flight_id
        self.flight_chair_x = self.base.x if self.base is not None else 0.0
        self.early_goal_y = None
        self.confident_seen = False
        self.last_sent_plan = None
        out.log("new flight", flight_id=flight_id, chair_x=round(self.flight_chair_x, 3))

    def _arm_state_at(self, t: float) -> tuple[F64, F64] | None:
        """Where the arm will be at ``t``: on our last trajectory, else where the driver says it is."""
        a = self.active
        if a is not None:
            if t <= a.start + a.knots.duration:
                q, qd, _ = a.knots.evaluate(t - a.start)
                return q, qd
            return a.knots.q[-1].copy(), np.zeros(7)
        if self.arm is None:
            return None
        if self.arm.status in (s.ArmStatus.SAFE_HOLD, s.ArmStatus.FAULT):
            # The driver brakes on its own reference and then holds it: a new trajectory must start
            # there, at rest. Until the measured speed says the brake is over there is no such point.
            if float(np.max(np.abs(self.arm.qd))) > self.cfg.arm_at_rest_rps:
                return None
            return np.asarray(self.arm.q, dtype=float), np.zeros(7)
        return np.asarray(self.arm.q, dtype=float), np.asarray(self.arm.qd, dtype=float)

    def _plan_stroke(self, now: float, msg: s.BallPrediction, c: Contact, out: Outputs) -> None:
        t_s = now + self.cfg.command_lead_s
        state = self._arm_state_at(t_s)
        if state is None:
            self._refuse(now, msg, "no arm state yet, or the arm is braking to a hold", out, c)
            return
        q0, v0 = state
        knots, q_start, q_end, why = stroke_knots(q0, v0, t_s, c.q_contact, c.t_contact, shape=self.shape)
        if not why:
            why = wam.check_knots(knots)
        if why:
            if self.active is not None and self.active.flight_id == msg.flight_id and self.active.contact is not None:
                out.log("replan not feasible, keeping the current stroke", plan_id=self.active.plan_id, reason=why)
            else:
                self._refuse(now, msg, why, out, c)
            return
        self.plan_counter += 1
        prev = self.active
        self.active = Active(self.plan_counter, msg.flight_id, t_s, knots, c, c.t_contact - self.lead_s,
                             t_s + knots.duration, q_start, q_end)
        self.ready_requested_at = None
        out.command = _command(now, self.plan_counter, t_s, knots)
        reason = "first plan" if prev is None or prev.flight_id != msg.flight_id or prev.contact is None else (
            f"prediction moved {np.linalg.norm(c.point - prev.contact.point) * 100:.1f} cm, "
            f"{(c.t_contact - prev.contact.t_contact) * 1e3:+.1f} ms")
        out.plan = self._plan_msg(now, self.active, s.PlanStatus.PLANNED, reason)
        out.log("stroke planned", plan_id=self.plan_counter, flight_id=msg.flight_id, why=reason,
                contact=[round(float(x), 4) for x in c.point], t_contact=round(c.t_contact, 4),
                t_trigger=round(self.active.t_trigger, 4), racket_speed=round(out.plan.racket_speed, 2),
                chair=[round(float(x), 3) for x in c.chair], palm_yaw=round(float(c.q_contact[6]), 3))

    def _correct_height(self, now: float, msg: s.BallPrediction, a: Active, out: Outputs) -> None:
        """Retarget shoulder pitch in the swing so the racket meets the ball where their paths cross.

        The swing's timing is committed, the ball's is not: a ball early by 30 ms meets a racket that
        is still ~10 cm lower (shoulder rising at ~2.8 m/s, ball falling). So the meeting is found on
        the committed racket path (forward kinematics of the running trajectory, from the planned
        chair pose) and the ball's predicted path: the time the ball reaches the face's
        plane. The racket centre's miss there is then removed with shoulder pitch (least squares on
        its column of the Jacobian), which moves the racket at that time by the same angle as at
        contact while the shoulder cruises.
        """
        c = a.contact
        assert c is not None
        if math.sqrt(max(msg.covariance[2][2], 0.0)) > self.cfg.swing_max_height_std_m:
            return
        # The chair as planned: from the base's live estimate instead, 30 court-8m trials gave 57% hits
        # against 80% (its yaw and position wander by more than the chair's own error at contact).
        world = wam.chair_pose(*c.chair) @ wam.MOUNT
        P0, V0, tc0 = np.asarray(msg.point), np.asarray(msg.velocity), msg.t_cross
        G = np.array([0.0, 0.0, -9.81])

        def ball(t: float) -> F64:
            d = t - tc0
            return P0 + V0 * d + 0.5 * G * d * d

        q2c = float(c.q_contact[SHOULDER_PITCH])
        v_c = float(joint_velocity_at_contact(self.shape)[SHOULDER_PITCH])
        knots, start = a.knots, a.start

        def face(t: float, dq2: float) -> wam.RacketFace:
            q = knots.evaluate(t - start)[0]
            q[SHOULDER_PITCH] = q2c + dq2 + v_c * (t - c.t_contact)  # the retargeted cruise
            return wam.face_from_tool(wam.frames(q)[-1]).transformed(world)

        dq2, t_m = 0.0, c.t_contact
        for _ in range(3):
            # meeting time: the ball's centre in the face's plane (secant on the signed distance)
            ta, tb = t_m - 0.01, t_m + 0.01
            fa, fb = (float((ball(x) - face(x, dq2).centre) @ face(x, dq2).normal) for x in (ta, tb))
            if abs(fb - fa) < 1e-9:
                break
            t_m = min(max(ta - fa * (tb - ta) / (fb - fa), c.t_contact - 0.05), c.t_contact + 0.05)
            f0 = face(t_m, dq2)
            miss = ball(t_m) - f0.centre
            J2 = (face(t_m, dq2 + 1e-4).centre - f0.centre) / 1e-4
            dq2 += float(J2 @ miss) / float(J2 @ J2)
        lo, hi = shoulder_pitch_range(self.shape, self.cfg.intercept)
        q2_floor, _ = solve_shoulder_pitch(self.cfg.intercept.min_height_m, self.shape, self.cfg.intercept)
        if q2_floor is not None:  # never below the minimum contact height (pitch grows downward)
            hi = min(hi, q2_floor - v_c * (t_m - c.t_contact))
        q2 = min(max(q2c + dq2, lo), hi)
        if abs(q2 - q2c) < self.cfg.height_min_change_rad:
            return
        t_s = now + self.cfg.command_lead_s
        new = retarget_joint(knots, start, t_s, SHOULDER_PITCH, q_c=q2, t_c=c.t_contact, shape=self.shape)
        why = "no feasible retarget" if new is None else wam.check_knots(new)
        if new is None or why:
            out.log("swing not corrected", plan_id=a.plan_id, reason=why, q2=round(q2, 4))
            return
        q_c = c.q_contact.copy()
        q_c[SHOULDER_PITCH] = q2
        meet = ball(t_m)
        self.plan_counter += 1
        old = c
        a.plan_id, a.start, a.knots = self.plan_counter, t_s, new
        a.contact = Contact(True, "", meet, c.t_contact, q_c, c.chair, c.racket_velocity, c.ball_velocity)
        a.t_end = t_s + new.duration
        out.command = _command(now, self.plan_counter, t_s, new)
        reason = (f"swing corrected: meets the ball {(t_m - c.t_contact) * 1e3:+.0f} ms from the planned contact, "
                  f"{(meet[2] - old.point[2]) * 100:+.1f} cm in height")
        out.plan = self._plan_msg(now, a, s.PlanStatus.TRIGGERED, reason)
        out.log("swing corrected", plan_id=a.plan_id, q2=round(q2, 4), meet=[round(float(x), 3) for x in meet],
                meet_dt_ms=round((t_m - c.t_contact) * 1e3, 1))

    def _plan_msg(self, now: float, a: Active, status: s.PlanStatus, reason: str) -> s.StrokePlan:
        c = a.contact
        assert c is not None
        speed = float(np.linalg.norm(c.racket_velocity))
        return s.StrokePlan(
            stamp=now, flight_id=a.flight_id, plan_id=a.plan_id, status=status, reason=reason[:200],
            contact_point=_v3(c.point), t_contact=c.t_contact, t_trigger=a.t_trigger,
            q_start=_j(a.q_start), q_contact=_j(c.q_contact), q_end=_j(a.q_end), racket_speed=speed,
            aim_point=self.cfg.intercept.aim_point,
        )

    def _refuse(self, now: float, msg: s.BallPrediction, reason: str, out: Outputs, c: Contact | None = None) -> None:
        last = self.last_sent_plan
        if last is not None and last.status == s.PlanStatus.REFUSED and last.reason == reason[:200] and \
                last.flight_id == msg.flight_id:
            return
        q = _j(self.arm.q) if self.arm is not None else (0.0,) * 7
        point = _v3(c.point) if c is not None else _v3(msg.point)
        t_c = c.t_contact if c is not None else msg.t_cross
        plan = s.StrokePlan(
            stamp=now, flight_id=msg.flight_id, plan_id=self.plan_counter, status=s.PlanStatus.REFUSED,
            reason=reason[:200], contact_point=point, t_contact=t_c, t_trigger=t_c - self.lead_s, q_start=q,
            q_contact=q, q_end=q, racket_speed=0.0, aim_point=self.cfg.intercept.aim_point,
        )
        self.last_sent_plan = plan
        out.plan = plan
        out.log("stroke refused", flight_id=msg.flight_id, reason=reason, point=list(point))

    def _maybe_goal(self, now: float, c: Contact, flight_id: int, out: Outputs) -> None:
        g = self.last_goal
        if g is not None and g.flight_id == flight_id and math.hypot(g.x - c.chair[0], g.y - c.chair[1]) < 0.005:
            return
        out.goal = self._goal(now, c.chair[0], c.chair[1], c.t_contact - self.cfg.chair_margin_s, flight_id)
        out.log("chair goal from the contact geometry", x=round(c.chair[0], 3), y=round(c.chair[1], 3),
                arrive_by=round(c.t_contact - self.cfg.chair_margin_s, 3))

    def _goal(self, now: float, x: float, y: float, arrive_by: float, flight_id: int) -> s.BaseGoal:
        g = s.BaseGoal(stamp=now, x=x, y=y, yaw=self.cfg.intercept.chair_yaw_rad, arrive_by=arrive_by,
                       flight_id=flight_id)
        self.last_goal = g
        return g

    def _stop_arm(self, now: float, out: Outputs) -> None:
        t_s = now + self.cfg.command_lead_s
        state = self._arm_state_at(t_s)
        self.active = None
        if state is None:
            return
        knots = brake_knots(state[0], state[1], 0.8)
        self.plan_counter += 1
        out.command = _command(now, self.plan_counter, t_s, knots)

    def _maybe_ready(self, now: float, out: Outputs) -> None:
        if self.mode != s.RobotMode.AUTONOMOUS or self.arm is None:
            return
        a = self.active
        if a is not None and now < a.t_end + (self.cfg.ready_delay_s if a.contact is not None else 0.0):
            return
        if self.arm.status not in (s.ArmStatus.HOLDING, s.ArmStatus.SAFE_HOLD, s.ArmStatus.FAULT):
            return
        if float(np.max(np.abs(self.arm.qd))) > self.cfg.arm_at_rest_rps:
            return
        if float(np.max(np.abs(np.asarray(self.arm.q) - self.ready_q))) < self.cfg.ready_tolerance_rad:
            return
        if self.ready_requested_at is not None and now - self.ready_requested_at < 1.0:
            return
        t_s = now + self.cfg.command_lead_s
        knots = move_knots(np.asarray(self.arm.q, dtype=float), np.zeros(7), self.ready_q, self.shape)
        if wam.check_knots(knots):
            return
        self.plan_counter += 1
        self.active = Active(self.plan_counter, self.flight_id or 0, t_s, knots, None, t_s, t_s + knots.duration,
                             self.ready_q.copy(), self.ready_q.copy())
        self.ready_requested_at = now
        out.command = _command(now, self.plan_counter, t_s, knots)
        out.log("arm to the ready pose", plan_id=self.plan_counter, duration_s=round(knots.duration, 3))


def _v3(v: Any) -> tuple[float, float, float]:
    return (float(v[0]), float(v[1]), float(v[2]))


def _j(q: Any) -> tuple[float, float, float, float, float, float, float]:
    return (float(q[0]), float(q[1]), float(q[2]), float(q[3]), float(q[4]), float(q[5]), float(q[6]))


def _command(now: float, plan_id: int, start: float, k: wam.Knots) -> s.ArmCommand:
    cons = s.JointTrajectoryPoint.model_construct
    pts = tuple(cons(t=t, q=tuple(q), qd=tuple(qd), qdd=tuple(a))
                for t, q, qd, a in zip(k.t.tolist(), k.q.tolist(), k.qd.tolist(), k.qdd.tolist(), strict=True))
    return s.ArmCommand(stamp=now, plan_id=plan_id, start=start, points=pts)
