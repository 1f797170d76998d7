"""``esther bench stroke``: the FEG's racket-head speed, its timing, the planning cost, and how
close the racket centre passes to the ball on simulated launches with perfect predictions.

The trials run in the deterministic harness: the strategizer and the arm driver (simulated
backend) as they are, and :class:`StrokeRig`, a harness-only stand-in for the rest of the world:
the arm plant (esther_sim.arm), the fed ball's true flight (esther_sim.feeder) published as perfect
predictions and ball states, and a chair that drives along y toward its goal at its measured
limits. The ball flies on untouched: the figure of merit is the racket centre's closest approach.
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Annotated, Any, ClassVar

import numpy as np
import typer

from esther_shared import schemas as s
from esther_shared import wam
from esther_shared.node import Node, ServiceSettings
from esther_stack.cli import bench_app

I3 = ((1e-6, 0.0, 0.0), (0.0, 1e-6, 0.0), (0.0, 0.0, 1e-6))
Z3 = ((0.0, 0.0, 0.0), (0.0, 1e-6, 0.0), (0.0, 0.0, 1e-6))


@dataclass
class TrialResult:
    trial: int
    plane_y: float
    plane_z: float
    t_cross: float
    planned: bool
    reason: str
    t_contact_planned: float
    min_distance_m: float
    t_min: float
    racket_speed_mps: float
    planned_speed_mps: float
    chair_move_m: float


class StrokeRigSettings(ServiceSettings):
    # Around contact the plant integrates at 0.25 ms (the head moves ~2.5 mm per step at 10 m/s),
    # elsewhere at 1 ms.
    plant_step_ms: float = 0.25
    # The world's feedback rate (the WAM's controller runs at 500 Hz).
    feedback_rate_hz: float = 500.0
    base_rate_hz: float = 100.0
    # The fusion's rate; perfect predictions are published from this long after the launch.
    prediction_rate_hz: float = 100.0
    first_detection_s: float = 0.1
    confident_after_s: float = 0.3
    chair_accel_mps2: float = 1.42
    chair_decel_mps2: float = 1.60
    chair_speed_mps: float = 2.0


class StrokeRig(Node):
    """Harness-only world for stroke trials (see the module docstring)."""

    service: ClassVar[str] = "stroke_rig"
    settings_model: ClassVar[type[ServiceSettings]] = StrokeRigSettings

    def start(self) -> None:
        from esther_sim.arm import ArmPlant

        st = self.settings
        assert isinstance(st, StrokeRigSettings)
        self.st = st
        k, bus = self.ctx.keys, self.ctx.bus
        self.plant = ArmPlant.at_rest(np.zeros(7), t=self.ctx.clock.now())
        self.chair = [0.0, 0.0, math.pi / 2]
        self.chair_v = 0.0
        self.goal_y: float | None = None
        self.trial: Any = None
        self.results: list[TrialResult] = []
        self.last_plan: s.StrokePlan | None = None
        self.pub_fb = bus.publisher(k.sim_arm_feedback)
        self.pub_base = bus.publisher(k.base_state)
        self.pub_pred = bus.publisher(k.ball_prediction)
        self.pub_ball = bus.publisher(k.ball_state)
        self.pub_mode = bus.publisher(k.mode)
        bus.subscribe(k.sim_arm_setpoint, self._on_setpoint)
        bus.subscribe(k.base_goal, self._on_goal)
        bus.subscribe(k.stroke_plan, self._on_plan)
        sch = self.ctx.scheduler
        sch.call_every(1e-3, self._step)
        sch.call_every(1.0 / st.feedback_rate_hz, self._feedback)
        sch.call_every(1.0 / st.base_rate_hz, self._base)
        sch.call_every(1.0 / st.prediction_rate_hz, self._ball)

    # --- set-up
    def place(self, q: np.ndarray, chair: tuple[float, float, float]) -> None:
        from esther_sim.arm import ArmPlant

        self.plant = ArmPlant.at_rest(q, t=self.ctx.clock.now())
        self.chair = list(chair)

    def autonomous(self) -> None:
        self.pub_mode.put(s.ModeState(stamp=self.ctx.clock.now(), mode=s.RobotMode.AUTONOMOUS, source="bench"))

    def launch(self, flight: Any, truth: Any, trial: int, t_launch: float) -> None:
        self.trial = {"flight": flight, "truth": truth, "id": trial, "t0": t_launch, "best": (math.inf, 0.0, 0.0),
                      "prev": None, "chair_y0": self.chair[1]}
        self.last_plan = None

    # --- inputs
    def _on_setpoint(self, m: s.ArmSetpoint, _k: str) -> None:
        self.plant.set_reference(m.stamp, m.q, m.qd, m.qdd)

    def _on_goal(self, m: s.BaseGoal, _k: str) -> None:
        self.goal_y = m.y

    def _on_plan(self, m: s.StrokePlan, _k: str) -> None:
        if self.trial is not None and m.flight_id == self.trial["id"]:
            self.last_plan = m

    # --- the world
    def _step(self) -> None:
        now = self.ctx.clock.now()
        tr = self.trial
        near = tr is not None and abs(now - tr["truth"].t) < 0.36
        # Fine steps only around contact, where the closest approach is measured.
        dt = self.st.plant_step_ms / 1e3 if near else 1e-3
        while self.plant.t < now - 1e-12:
            self.plant.step(min(dt, now - self.plant.t))
            self._chair(min(dt, 1e-3))
            self._measure(self.plant.t)

    def _chair(self, dt: float) -> None:
        if self.goal_y is None:
            return
        st = self.st
        e = self.goal_y - self.chair[1]
        v = self.chair_v
        # Time-optimal approach: brake when the stopping distance reaches the remaining distance.
        stop = v * v / (2.0 * st.chair_decel_mps2)
        if abs(e) < 1e-4 and abs(v) < 1e-3:
            self.chair[1], self.chair_v = self.goal_y, 0.0
            return
        if e * v > 0 and stop >= abs(e):
            a = -math.copysign(st.chair_decel_mps2, v)
        else:
            a = math.copysign(st.chair_accel_mps2, e)
        v_new = max(-st.chair_speed_mps, min(st.chair_speed_mps, v + a * dt))
        if v != 0.0 and v_new * v < 0.0:
            v_new = 0.0
        self.chair[1] += 0.5 * (v + v_new) * dt
        self.chair_v = v_new
        if abs(self.goal_y - self.chair[1]) < abs(v_new) * dt and abs(v_new) < st.chair_decel_mps2 * dt * 2:
            self.chair[1], self.chair_v = self.goal_y, 0.0

    def _measure(self, t: float) -> None:
        tr = self.trial
        # Slow balls (2 m/s after the bounce) meet the racket up to ~0.2 s from the plane.
        if tr is None or abs(t - tr["truth"].t) > 0.35:
            return
        ball = np.asarray(tr["flight"].state(t).position)
        chair = (self.chair[0], self.chair[1], self.chair[2])
        racket = wam.racket_face(self.plant.q, chair).centre
        rel = racket - ball
        prev = tr["prev"]
        tr["prev"] = (t, rel)
        if prev is not None:
            # Closest approach between the two samples, both moving straight over 0.5 ms.
            t0, r0 = prev
            d = rel - r0
            u = float(np.clip(-(r0 @ d) / max(float(d @ d), 1e-18), 0.0, 1.0))
            dist = float(np.linalg.norm(r0 + u * d))
            if dist < tr["best"][0]:
                v = wam.racket_velocity(self.plant.q, self.plant.qd, chair)
                v[1] += self.chair_v
                tr["best"] = (dist, t0 + u * (t - t0), float(np.linalg.norm(v)))

    def _feedback(self) -> None:
        p = self.plant
        self.pub_fb.put(s.ArmFeedback(stamp=self.ctx.clock.now(), q=_j(p.q), qd=_j(p.qd)))

    def _base(self) -> None:
        x, y, yaw = self.chair
        self.pub_base.put(s.BaseState(stamp=self.ctx.clock.now(), x=x, y=y, yaw=yaw, v=self.chair_v, omega=0.0,
                                      pose_covariance=I3, mode=s.RobotMode.AUTONOMOUS))

    def _ball(self) -> None:
        tr = self.trial
        now = self.ctx.clock.now()
        if tr is None:
            return
        truth = tr["truth"]
        if now > truth.t + 0.3:
            self._finish()
            return
        since = now - tr["t0"]
        if since < self.st.first_detection_s or now > truth.t:
            return
        b = tr["flight"].state(now)
        self.pub_ball.put(s.BallState(stamp=now, flight_id=tr["id"], position=b.position, velocity=b.velocity,
                                      lift=(0.0, 0.0, 0.0), position_covariance=I3, velocity_covariance=I3,
                                      bounced=False, detections=int(since * 150)))
        if since >= self.st.confident_after_s:
            self.pub_pred.put(s.BallPrediction(
                stamp=now, flight_id=tr["id"], plane_x=self.chair[0], crosses=True, t_cross=truth.t, t_cross_std=0.0,
                point=(self.chair[0], truth.y, truth.z), covariance=Z3, velocity=truth.velocity,
                bounces_before=truth.bounces_before, confident=True))

    def _finish(self) -> None:
        tr, self.trial = self.trial, None
        plan = self.last_plan
        planned = plan is not None and plan.status != s.PlanStatus.REFUSED
        dist, t_min, speed = tr["best"]
        truth = tr["truth"]
        self.results.append(TrialResult(
            trial=tr["id"], plane_y=truth.y, plane_z=truth.z, t_cross=truth.t, planned=planned,
            reason=plan.reason if plan is not None else "no plan", t_contact_planned=plan.t_contact if plan else 0.0,
            min_distance_m=dist, t_min=t_min, racket_speed_mps=speed,
            planned_speed_mps=plan.racket_speed if plan else 0.0, chair_move_m=abs(self.chair[1] - tr["chair_y0"])))


def _j(v: np.ndarray) -> tuple[float, float, float, float, float, float, float]:
    return (float(v[0]), float(v[1]), float(v[2]), float(v[3]), float(v[4]), float(v[5]), float(v[6]))


def run_trials(launches: int, seed: int = 0, scenario: str = "court-8m", interval_s: float = 4.0) -> list[TrialResult]:
    """Launch ``launches`` balls at the robot in the harness; one result per launch that crosses the plane."""
    from esther_arm_driver.node import ArmDriverNode
    from esther_sim.feeder import Feeder, flight_for, load_scenario, plane_truth
    from esther_stack.harness import Harness
    from esther_strategizer.node import StrategizerNode

    sc = load_scenario(scenario)
    h = Harness(seed, record=False)
    rig = h.add(StrokeRig)
    strat = h.add(StrategizerNode)
    rig.place(strat.core.ready_q, (sc.plane_x_m, 0.0, strat.core.cfg.intercept.chair_yaw_rad))
    h.add(ArmDriverNode)
    h.run_for(0.05)
    rig.autonomous()
    h.run_for(0.3)
    feeder = Feeder(sc, np.random.default_rng(seed))
    for _ in range(launches):
        t0 = h.now + 0.01
        launch = feeder.launch(t0)
        truth = plane_truth(launch, sc)
        if truth is None:
            continue
        rig.launch(flight_for(launch, sc), truth, launch.trial, t0)
        h.run_until(max(truth.t + 0.4, t0 + interval_s))
    h.stop()
    return rig.results


def summarize(results: list[TrialResult], tol_m: float = 0.02) -> dict[str, Any]:
    planned = [r for r in results if r.planned]
    d = np.array([r.min_distance_m for r in planned]) if planned else np.array([math.inf])
    sp = np.array([r.racket_speed_mps for r in planned]) if planned else np.array([0.0])
    refused: dict[str, int] = {}
    for r in results:
        if not r.planned:
            key = r.reason.split(" ")[0:3]
            refused[" ".join(key)] = refused.get(" ".join(key), 0) + 1
    return {
        "launches_crossing": len(results),
        "reachable": len(planned),
        "within_2cm": int(np.sum(d <= tol_m)),
        "within_2cm_share": float(np.mean(d <= tol_m)) if planned else 0.0,
        "distance_p50_mm": float(np.median(d) * 1e3),
        "distance_max_mm": float(np.max(d) * 1e3),
        "racket_speed_at_contact_mean_mps": float(np.mean(sp)),
        "racket_speed_at_contact_min_mps": float(np.min(sp)),
        "timing_error_max_ms": float(max((abs(r.t_min - r.t_contact_planned) for r in planned), default=0.0) * 1e3),
        "refusals": refused,
    }


# ---------------------------------------------------------------------------------------------
# The swing itself and the planning cost


def swing_profile(height_m: float = 1.36) -> dict[str, Any]:
    """Plan the nominal stroke and play it through the plant: planned and achieved racket speeds."""
    from esther_sim.arm import ArmPlant
    from esther_strategizer.core import StrategizerCore
    from esther_strategizer.intercept import plan_contact
    from esther_strategizer.stroke import lead_time, stroke_knots

    core = StrategizerCore()
    ic = core.cfg.intercept
    c = plan_contact(np.array([0.0, -1.14, height_m]), np.array([-7.0, 0.0, -1.0]), 2.0, 0.0, ic)
    k, _, _, why = stroke_knots(core.ready_q, np.zeros(7), 0.0, c.q_contact, c.t_contact, shape=core.shape)
    if why:
        raise RuntimeError(why)
    t_trigger = c.t_contact - lead_time(core.shape)
    plant = ArmPlant.at_rest(core.ready_q)
    ts, planned, achieved, joints = [], [], [], []
    rate = 500.0
    t = 0.0
    while t < k.duration + 0.05:
        q, qd, qdd = k.evaluate(t)
        plant.set_reference(t, q, qd, qdd)
        for _ in range(4):
            plant.step(0.0005)
            tt = plant.t
            if tt >= t_trigger - 0.05:
                qp, qdp, _ = k.evaluate(tt)
                ts.append(tt - t_trigger)
                planned.append(float(np.linalg.norm(wam.racket_velocity(qp, qdp, c.chair))))
                achieved.append(float(np.linalg.norm(plant.racket_velocity(c.chair))))
                joints.append(qdp[[0, 1, 3]].tolist())
        t += 1.0 / rate
    i_c = int(np.argmin(np.abs(np.array(ts) - (c.t_contact - t_trigger))))
    return {
        "t_s": ts, "planned_mps": planned, "achieved_mps": achieved, "joint_velocities": joints,
        "trigger_to_contact_s": c.t_contact - t_trigger,
        "swing_duration_s": k.duration - (t_trigger - 0.0),
        "speed_at_contact_planned_mps": planned[i_c], "speed_at_contact_achieved_mps": achieved[i_c],
        "peak_speed_achieved_mps": max(achieved),
    }


def planning_cost(n: int = 300) -> dict[str, float]:
    """Cost of one replan (a fresh prediction that moved enough to be replanned): the whole
    ``on_prediction``, from the message to the ArmCommand, StrokePlan and BaseGoal, ms."""
    from esther_strategizer.core import StrategizerCore

    core = StrategizerCore()
    core.on_mode(s.ModeState(stamp=0.0, mode=s.RobotMode.AUTONOMOUS, source="bench"), 0.0)
    core.on_base_state(s.BaseState(stamp=0.0, x=0.0, y=0.0, yaw=math.pi / 2, v=0.0, omega=0.0, pose_covariance=I3,
                                   mode=s.RobotMode.AUTONOMOUS))
    core.on_arm_state(s.ArmState(stamp=0.0, q=_j(core.ready_q), qd=(0.0,) * 7, status=s.ArmStatus.HOLDING, plan_id=0))
    rng = np.random.default_rng(1)
    costs = []
    for i in range(n):
        now = 1.0 + i * 1e-3
        pred = s.BallPrediction(
            stamp=now, flight_id=1, plane_x=0.0, crosses=True, t_cross=2.9, t_cross_std=0.01,
            point=(0.0, -1.14 + 0.01 * (i % 7 - 3) + rng.normal(0, 1e-3), 1.36 + 0.01 * (i % 5 - 2)), covariance=Z3,
            velocity=(-7.0, 0.1, -1.0), bounces_before=1, confident=True)
        t0, c0 = time.perf_counter(), time.thread_time()
        out = core.on_prediction(pred, now)
        costs.append(((time.perf_counter() - t0) * 1e3, (time.thread_time() - c0) * 1e3))
        if out.command is None:
            raise RuntimeError(f"no replan: {out.events}")
    a = np.array(costs[20:])
    wall, cpu = a[:, 0], a[:, 1]
    # CPU time of the planning thread is what the planner costs; wall time adds whatever else
    # runs on this shared machine.
    return {"replans": len(a), "replan_cpu_mean_ms": float(cpu.mean()), "replan_cpu_p50_ms": float(np.median(cpu)),
            "replan_cpu_p99_ms": float(np.percentile(cpu, 99)), "replan_wall_p50_ms": float(np.median(wall)),
            "replan_wall_p99_ms": float(np.percentile(wall, 99))}


def _numpy_op_cost_us() -> float:
    """What one tiny numpy operation costs here (a + a on 7 floats), to scale the planning cost:
    the planner is a few hundred such operations."""
    a = np.zeros(7)
    best = math.inf
    for _ in range(5):
        t0 = time.perf_counter()
        for _ in range(20000):
            a + a
        best = min(best, (time.perf_counter() - t0) / 20000 * 1e6)
    return best


def plot(profile: dict[str, Any], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax1, ax2) = plt.subplots(2, 1, figsize=(7, 6), sharex=True)
    t = np.array(profile["t_s"])
    ax1.plot(t, profile["planned_mps"], label="planned (kinematics)", lw=2)
    ax1.plot(t, profile["achieved_mps"], "--", label="arm plant", lw=1.5)
    ax1.axvline(profile["trigger_to_contact_s"], color="crimson", ls=":", label="planned impact")
    ax1.set_ylabel("racket-head speed (m/s)")
    ax1.legend(loc="upper left")
    ax1.grid(alpha=0.3)
    jv = np.array(profile["joint_velocities"])
    for i, name in enumerate(("base yaw", "shoulder pitch", "elbow")):
        ax2.plot(t, np.abs(jv[:, i]), label=name)
    ax2.axvline(profile["trigger_to_contact_s"], color="crimson", ls=":")
    ax2.set_xlabel("time from trigger (s)")
    ax2.set_ylabel("|joint velocity| (rad/s)")
    ax2.legend(loc="upper left")
    ax2.grid(alpha=0.3)
    fig.suptitle("FEG stroke: racket-head speed and joint velocities")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


@bench_app.command("stroke")
def bench_stroke(
    json_out: Annotated[Path | None, typer.Option("--json", help="write the figures here")] = None,
    png: Annotated[Path | None, typer.Option("--png", help="speed profile plot (default: next to --json)")] = None,
    launches: Annotated[int, typer.Option(min=0, help="court launches in the harness (0: skip)")] = 60,
    seed: Annotated[int, typer.Option(help="feeder and harness seed")] = 0,
    scenario: Annotated[str, typer.Option(help="feeder scenario")] = "court-8m",
) -> None:
    """Racket-head speed over the swing, trigger-to-contact time, planning cost, hits on launches."""
    prof = swing_profile()
    cost = planning_cost()
    cost["machine_numpy_add7_us"] = _numpy_op_cost_us()
    png_path = png or (json_out.with_suffix(".png") if json_out else Path("stroke_speed.png"))
    plot(prof, png_path)
    figures: dict[str, Any] = {
        "trigger_to_contact_s": prof["trigger_to_contact_s"],
        "speed_at_contact_planned_mps": prof["speed_at_contact_planned_mps"],
        "speed_at_contact_achieved_mps": prof["speed_at_contact_achieved_mps"],
        "peak_speed_achieved_mps": prof["peak_speed_achieved_mps"],
        **cost,
        "replan_goal_ms": 1.0,
        "png": str(png_path),
    }
    if launches:
        t0 = time.perf_counter()
        results = run_trials(launches, seed, scenario)
        figures["trials"] = summarize(results)
        figures["trials"]["scenario"] = scenario
        figures["trials"]["wall_s"] = time.perf_counter() - t0
        figures["trial_records"] = [asdict(r) for r in results]
    for key, v in figures.items():
        if key in ("trial_records",):
            continue
        typer.echo(f"{key}: {json.dumps(v) if isinstance(v, dict) else v}")
    if json_out:
        json_out.write_text(json.dumps(figures, indent=2))
