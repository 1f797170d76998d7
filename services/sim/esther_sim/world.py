"""The simulated world, as a pure core: time is passed in, messages come out.

It owns everything that is hardware or physics on a court: the fed balls and their flights, the
wheelchair with its encoders, IMU and LiDAR, the WAM under its joint controllers, the racket's
contact with the ball, and the referee. It consumes exactly what the real drivers send to their
hardware (motor setpoints for the ODrive, joint setpoints for the WAM) and produces what real
sensors would, plus ground truth and trial events on simulation-only keys.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass, field

import numpy as np

from esther_shared import schemas as s
from esther_shared import wam
from esther_sim.arm import ArmPlant
from esther_sim.ball import BallFlight, FlightEvent, FlightEventKind
from esther_sim.chair import ChairPlant
from esther_sim.contact import RacketFace, collide
from esther_sim.feeder import Feeder, Launch, Scenario, flight_for, plane_truth
from esther_sim.referee import Referee, TrialRecord, trial_event
from esther_sim.sensors import ChairWithSensors, load_map

# The arm's posture before the first stroke: where the strategizer's ready pose is (the FEG's start
# for a contact at the nominal 1.36 m; shoulder yaw -pi/2 so that the elbow's swing adds to the base
# yaw's). Starting there spares a 1.4 s move when autonomous mode begins.
Q_READY = (-1.244313, 1.247835, -math.pi / 2, 0.9, -0.9, 0.0, 1.241948)


class Phase(enum.StrEnum):
    WAITING = "waiting"  # before the next launch
    FLIGHT = "flight"  # a fed ball is in the air (or its return is)
    DONE = "done"  # every trial ran


@dataclass
class WorldConfig:
    trials: int = 15  # 0: for ever
    first_launch_s: float = 3.0  # after start: the services come up, the chair settles
    gap_s: float = 4.0  # from a trial's outcome to the next launch (the arm goes back, the chair home)
    truth_rate_hz: float = 250.0
    arm_feedback_rate_hz: float = 500.0  # the WAM's controller rate
    with_lidar: bool = True
    # The chair faces +y at the baseline's centre mark: it drives along the baseline, the way balls
    # spread, and its forehand contact at 1.36 m is then ~1.1 m to its -y side, where the feeder aims.
    chair_home: tuple[float, float, float] = (0.0, 0.0, math.pi / 2)
    q_ready: tuple[float, ...] = Q_READY
    # The trial ends at the latest this long after launch (a ball rolling about).
    trial_timeout_s: float = 8.0
    model_rigs: ModelRigsConfig | None = None
    # Feed only while the robot is in autonomous mode (the operator's go), first_launch_s after it.
    wait_for_autonomous: bool = False
    # Launches drawn per trial from (launch_seed, trial number) when set (see Feeder); numbering from first_trial.
    launch_seed: int | None = None
    first_trial: int = 1


@dataclass
class ModelRigsConfig:
    """Detections drawn from a noise model instead of rendered images (``esther bench table1 --vision model``)."""

    noise: str = "stereo"  # "stereo": the rigs' own anisotropic model; "original": ESTHER's documented one
    layout: str = "court"  # the rig layout (esther_sim/rigs/*.yaml)
    resolution: str = "FHD"  # the ZED mode whose focal length and image size the rigs use
    rate_hz: float = 25.0  # per rig, as ESTHER's Jetsons
    centroid_px: float = 0.5  # per eye: no smaller than the detector's sub-pixel limit


class ModelRigs:
    """Six simulated rigs measuring the true ball at their own frame times (random phases)."""

    def __init__(self, cfg: ModelRigsConfig, rng: np.random.Generator, t0: float = 0.0) -> None:
        from esther_sim.measure import NoiseSettings, RigGeometry, RigMeasurer
        from esther_sim.render import load_rigs

        noise = NoiseSettings(model="original" if cfg.noise == "original" else "stereo", centroid_px=cfg.centroid_px)
        self.period_s = 1.0 / cfg.rate_hz
        self.rigs: list[RigMeasurer] = []
        self.next_t: list[float] = []
        for r in load_rigs(cfg.layout):
            cam = r.camera(cfg.resolution)
            geo = RigGeometry(r.id, r.pose, focal_px=cam.fx, baseline_m=r.baseline_m, width_px=cam.size[0],
                              height_px=cam.size[1])
            self.rigs.append(RigMeasurer(geo, np.random.default_rng(rng.integers(2**63)), noise))
            self.next_t.append(t0 + float(rng.uniform(0.0, self.period_s)))  # each rig's own frame phase

    @property
    def ids(self) -> list[str]:
        return [m.geo.rig_id for m in self.rigs]

    def advance(self, t: float, flight: BallFlight | None) -> list[s.BallDetection]:
        out = []
        for i, m in enumerate(self.rigs):
            while self.next_t[i] <= t:
                tc = self.next_t[i]
                self.next_t[i] += self.period_s
                if flight is None or tc < flight.t_start:
                    continue
                b = flight.state(tc)
                if b.in_play:
                    d = m.measure(tc, b.position)
                    if d is not None:
                        out.append(d)
        out.sort(key=lambda d: d.stamp)
        return out


@dataclass
class Outputs:
    messages: list[tuple[str, s.Message]] = field(default_factory=list)  # (topic name, message)

    def add(self, topic: str, msg: s.Message) -> None:
        self.messages.append((topic, msg))


def _v3(a: object) -> tuple[float, float, float]:
    x0, x1, x2 = (a.tolist() if isinstance(a, np.ndarray) else a)  # type: ignore[misc]
    return (float(x0), float(x1), float(x2))


class World:
    def __init__(self, scenario: Scenario, rng: np.random.Generator, config: WorldConfig | None = None,
                 t0: float = 0.0) -> None:
        self.scenario = scenario
        self.config = cfg = config or WorldConfig()
        self.t = t0
        hx, hy, hyaw = cfg.chair_home
        self.chair = ChairPlant(rng=np.random.default_rng(rng.integers(2**63)), x=hx, y=hy, yaw=hyaw, t=t0)
        hall_map = load_map("indoor-court")  # the hall around the court; the lab scenarios use it too
        self.sensors = ChairWithSensors(self.chair, np.random.default_rng(rng.integers(2**63)), hall=hall_map,
                                        with_lidar=cfg.with_lidar)
        self.arm = ArmPlant.at_rest(cfg.q_ready, t0)
        self.feeder = Feeder(scenario, np.random.default_rng(rng.integers(2**63)), seed=cfg.launch_seed,
                             first_trial=cfg.first_trial)
        self.referee = Referee(scenario)
        self.phase = Phase.WAITING
        self.next_launch_t = t0 + cfg.first_launch_s
        # With a robot that must be ready first, feeding waits for autonomous mode (see on_mode).
        self.feeding = not cfg.wait_for_autonomous
        self.flight: BallFlight | None = None
        self.launch: Launch | None = None
        self.trials_done = 0
        self._truth_next = t0
        self._arm_next = t0
        self._face_prev: RacketFace | None = None
        self._face: RacketFace | None = None
        self._face_key: tuple[object, ...] = ()
        self._chair_at_launch = (hx, hy)
        self._contacted = False
        self._moved_frozen: float | None = None
        self.contacts = 0
        self.records: list[TrialRecord] = []
        self.model_rigs = (ModelRigs(cfg.model_rigs, np.random.default_rng(rng.integers(2**63)), t0)
                           if cfg.model_rigs is not None else None)

    # ------------------------------------------------------------------ inputs
    def on_chair_motor(self, msg: s.ChairMotorCommand) -> None:
        self.chair.command_msg(msg)

    def on_mode(self, msg: s.ModeState, now: float) -> None:
        """The feeder feeds while the robot is autonomous; the ball in the air finishes its trial."""
        if not self.config.wait_for_autonomous:
            return
        autonomous = msg.mode == s.RobotMode.AUTONOMOUS
        if autonomous and not self.feeding and self.phase == Phase.WAITING:
            self.next_launch_t = max(self.next_launch_t, now + self.config.first_launch_s)
        self.feeding = autonomous

    def on_arm_setpoint(self, msg: s.ArmSetpoint, now: float | None = None) -> None:
        """A new reference for the joint controllers; the arm first moves on the old one until ``now``."""
        if now is not None and now > self.arm.t:
            self._arm_to(now)
        self.arm.set_reference(msg.stamp, msg.q, msg.qd, msg.qdd)

    # ------------------------------------------------------------------ the racket
    def racket_face(self) -> RacketFace:
        """The racket face in the world now, with its velocity (arm and chair) and angular velocity.

        Cached on the joint and chair state: between strokes neither moves and the forward
        kinematics would dominate the world's cost.
        """
        st = self.chair.state
        key = (self.arm.q.tobytes(), self.arm.qd.tobytes(), st.x, st.y, st.yaw, st.v, st.omega)
        if key == self._face_key and self._face is not None:
            return self._face
        Ts = wam.frames(self.arm.q)
        world = wam.chair_pose(st.x, st.y, st.yaw) @ wam.MOUNT
        f = wam.face_from_tool(Ts[-1]).transformed(world)
        J = wam.jacobian_from_frames(Ts)
        v_arm = world.R @ (J[:3] @ self.arm.qd)
        w_arm = world.R @ (J[3:] @ self.arm.qd)
        r = f.centre - np.array([st.x, st.y, 0.0])
        # chair twist: v along its heading, omega about z; omega x r written out
        velocity = v_arm + np.array([st.v * math.cos(st.yaw) - st.omega * r[1],
                                     st.v * math.sin(st.yaw) + st.omega * r[0], 0.0])
        face = RacketFace(f.centre, f.normal, f.long_axis, velocity, w_arm + np.array([0.0, 0.0, st.omega]))
        self._face, self._face_key = face, key
        return face

    def _arm_settled(self) -> bool:
        """At rest on a still reference: nothing to integrate (the PD's tail is below 1 um)."""
        a = self.arm
        if a.ahead or (a.ref_stamp is not None and (a.ref_qd.any() or a.ref_qdd.any())):
            return False
        return bool(np.abs(a.qd).max() < 1e-7 and np.abs(a.q - a.ref_q).max() < 1e-6 and np.abs(a.acc).max() < 1e-6)

    def _arm_to(self, t: float) -> None:
        if self._arm_settled():
            self.arm.t = max(self.arm.t, t)
        else:
            self.arm.advance_to(t)

    # ------------------------------------------------------------------ time
    def advance(self, t: float) -> Outputs:
        """Move the world to ``t``; return what its sensors and referee published meanwhile.

        Every output has its own true time inside (previous t, t]: sensors, arm feedback (the arm is
        stepped to each sample) and ball truth (dense output) do not depend on the tick rate; the
        chair and arm pose in a truth sample are those of the tick.
        """
        out = Outputs()
        if t <= self.t:
            return out
        t_prev = self.t
        # Sensors sample the chair at their own rates; the chair plant is stepped to each sample.
        for m in self.sensors.advance(t):
            name = {"EncoderSample": "sim_chair_encoders", "ImuSample": "sim_chair_imu",
                    "LidarScan": "sim_lidar"}[type(m).__name__]
            out.add(name, m)
        period = 1.0 / self.config.arm_feedback_rate_hz
        while self._arm_next <= t:
            tf = self._arm_next
            self._arm_to(tf)
            out.add("sim_arm_feedback", s.ArmFeedback.model_construct(
                stamp=tf, q=_joints(self.arm.q), qd=_joints(self.arm.qd)))
            self._arm_next = tf + period
        self._arm_to(t)
        face = self.racket_face()
        if self.phase == Phase.WAITING and self.feeding and t >= self.next_launch_t:
            self._launch(self.next_launch_t, out)
        if self.model_rigs is not None:
            for d in self.model_rigs.advance(t, self.flight):
                out.add(f"detection/{d.rig_id}", d)
        if self.flight is not None:
            self._ball(t_prev, t, face, out)
        self._face_prev = face
        self.t = t
        while self._truth_next <= t:
            out.add("sim_truth", self.truth(self._truth_next, face))
            self._truth_next += 1.0 / self.config.truth_rate_hz
        return out

    def _launch(self, t: float, out: Outputs) -> None:
        self.launch = self.feeder.launch(t)
        self.flight = flight_for(self.launch, self.scenario, watch=self.referee.watch_planes())
        self.referee.start(self.launch, plane_truth(self.launch, self.scenario))
        st = self.chair.state
        self._chair_at_launch = (st.x, st.y)
        self._moved_frozen = None
        self._contacted = False
        self.phase = Phase.FLIGHT
        out.add("trial_events", s.TrialEvent(stamp=t, trial=self.launch.trial, kind=s.TrialEventKind.LAUNCH,
                                             position=self.launch.position, velocity=self.launch.velocity,
                                             spin=self.launch.spin))

    def _ball(self, t_prev: float, t: float, face: RacketFace, out: Outputs) -> None:
        flight, launch = self.flight, self.launch
        assert flight is not None and launch is not None
        t_from = max(t_prev, flight.t_start)
        # Racket contact inside the step, by continuous collision detection against the moving face.
        if (not self._contacted and self._face_prev is not None and flight.in_play and t > t_from):
            b0 = flight.state(t_from)
            c0 = self._face_prev.centre
            gap = math.dist(b0.position, (float(c0[0]), float(c0[1]), float(c0[2])))
            # Broad phase: a ball metres from the racket cannot reach it in one tick (< 0.3 m at 30 m/s).
            reach = 0.5 + (abs(b0.velocity[0]) + abs(b0.velocity[1]) + abs(b0.velocity[2]) + 15.0) * (t - t_from)
            if gap > reach:
                self._events(flight.advance(t), out)
                self._judge(t, out)
                return

            def ball_at(tau: float) -> tuple[np.ndarray, np.ndarray]:
                b = flight.state(tau)
                return np.asarray(b.position), np.asarray(b.velocity)

            c = collide(b0.position, b0.velocity, b0.spin, t_from, t, face=(self._face_prev, face), ball_at=ball_at)
            if c is not None:
                self._events(flight.advance(c.t), out)
                flight.set_state(c.t, c.ball_position, c.velocity_out, c.spin_out)
                self._contacted = True
                self.contacts += 1
                self.referee.on_contact(c.t, _v3(c.ball_position), _v3(c.velocity_out))
                out.add("trial_events", s.TrialEvent(
                    stamp=c.t, trial=launch.trial, kind=s.TrialEventKind.CONTACT, position=_v3(c.ball_position),
                    velocity=_v3(c.velocity_out), spin=_v3(c.spin_out), chair_moved_m=self._freeze_moved(),
                    detail=f"acor {c.acor:.2f} at ({c.along_m:+.3f}, {c.across_m:+.3f}) m"))
        self._events(flight.advance(t), out)
        self._judge(t, out)

    def _judge(self, t: float, out: Outputs) -> None:
        launch = self.launch
        assert launch is not None
        if not self.referee.decided and t - launch.t > self.config.trial_timeout_s:
            self.referee.record(t, self._moved())  # closes the trial: a miss, or a short return
        if self.referee.decided:
            rec = self.referee.record(t, self._moved())
            ev = rec.outcome_event()
            out.add("trial_events", ev.model_copy(update={"chair_moved_m": rec.chair_moved_m}))
            self.records.append(rec)
            self.flight = None
            self.trials_done += 1
            if self.config.trials and self.trials_done >= self.config.trials:
                self.phase = Phase.DONE
            else:
                self.phase = Phase.WAITING
                self.next_launch_t = t + self.config.gap_s

    def _moved(self) -> float:
        """How far the chair had to move: from its pose at launch to its pose at contact (or, for a
        ball it never touched, where the ball crossed the hitting plane)."""
        if self._moved_frozen is not None:
            return self._moved_frozen
        st = self.chair.state
        return float(math.hypot(st.x - self._chair_at_launch[0], st.y - self._chair_at_launch[1]))

    def _freeze_moved(self) -> float:
        moved = self._moved()
        self._moved_frozen = moved
        return moved

    def _events(self, events: list[FlightEvent], out: Outputs) -> None:
        launch = self.launch
        assert launch is not None
        for e in events:
            self.referee.on_event(e)
            if e.kind == FlightEventKind.CROSS_X and not (
                    e.plane_x == self.scenario.plane_x_m and e.velocity_in[0] < 0.0 and not self._contacted):
                continue  # only the incoming ball's crossing of the hitting plane is a trial event
            if e.kind == FlightEventKind.CROSS_X:
                self._freeze_moved()
            msg = trial_event(e, launch.trial)
            if msg is not None:
                out.add("trial_events", msg)

    def truth(self, t: float, face: RacketFace) -> s.SimTruth:
        """Ground truth at ``t`` (the ball exact; chair and arm as at the current tick). Built without
        re-validation: every value comes from the plants, which keep their state finite."""
        st = self.chair.state
        if self.flight is not None and t >= self.flight.t_start:
            b = self.flight.state(t)
            in_play, pos, vel, spin = b.in_play, b.position, b.velocity, b.spin
        else:
            in_play, pos, vel, spin = False, (0.0, 0.0, -1.0), (0.0, 0.0, 0.0), (0.0, 0.0, 0.0)
        return s.SimTruth.model_construct(
            stamp=t, ball_in_play=in_play, ball_position=_v3(pos), ball_velocity=_v3(vel), ball_spin=_v3(spin),
            base_x=st.x, base_y=st.y, base_yaw=st.yaw, base_v=st.v, base_omega=st.omega,
            arm_q=_joints(self.arm.q), racket_centre=_v3(face.centre), racket_normal=_v3(face.normal))


def _joints(q: np.ndarray) -> tuple[float, float, float, float, float, float, float]:
    a = q.tolist()
    return (a[0], a[1], a[2], a[3], a[4], a[5], a[6])
