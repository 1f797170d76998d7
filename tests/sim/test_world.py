"""The world as a core and as a node: trials run, events in order, sensors and truth at their rates."""

from __future__ import annotations

import math

import numpy as np

from esther_shared import schemas as s
from esther_sim.feeder import load_scenario
from esther_sim.node import WorldNode, WorldSettings
from esther_sim.world import Phase, World, WorldConfig
from esther_stack.harness import Harness


def run_world(trials: int, seed: int = 3, until_s: float = 60.0, stop_when_done: bool = True
              ) -> tuple[World, list[s.Message]]:
    w = World(load_scenario("court-8m"), np.random.default_rng(seed),
              WorldConfig(trials=trials, first_launch_s=0.5, gap_s=0.5, with_lidar=False))
    out: list[s.Message] = []
    t = 0.0
    while (w.phase != Phase.DONE or not stop_when_done) and t < until_s - 1e-9:
        t = round(t + 0.002, 9)
        out.extend(m for _, m in w.advance(t).messages)
    return w, out


def test_trials_run_and_events_are_in_order() -> None:
    w, msgs = run_world(3)
    assert w.phase == Phase.DONE and len(w.records) == 3
    events = [m for m in msgs if isinstance(m, s.TrialEvent)]
    for trial in (1, 2, 3):
        kinds = [e.kind for e in events if e.trial == trial]
        assert kinds[0] == s.TrialEventKind.LAUNCH and kinds[-1] == s.TrialEventKind.OUTCOME
        assert s.TrialEventKind.CROSS_PLANE in kinds
        stamps = [e.stamp for e in events if e.trial == trial]
        assert stamps == sorted(stamps)
    # A parked arm at its ready pose rarely meets the ball: most trials are misses.
    outcomes = [e.outcome for e in events if e.kind == s.TrialEventKind.OUTCOME]
    assert all(o is not None for o in outcomes)
    # The untouched ball crosses the plane where the feeder aims: about 1.1 m to the chair's -y side.
    cross = [e for e in events if e.kind == s.TrialEventKind.CROSS_PLANE]
    assert all(abs(e.position[0]) < 1e-6 and -1.8 < e.position[1] < -0.4 for e in cross)


def test_sensor_and_truth_rates() -> None:
    _, msgs = run_world(1, until_s=4.0, stop_when_done=False)
    span = 4.0
    enc = [m for m in msgs if isinstance(m, s.EncoderSample)]
    imu = [m for m in msgs if isinstance(m, s.ImuSample)]
    truth = [m for m in msgs if isinstance(m, s.SimTruth)]
    fb = [m for m in msgs if isinstance(m, s.ArmFeedback)]
    assert abs(len(enc) / span - 250) < 5 and abs(len(imu) / span - 400) < 5
    assert abs(len(truth) / span - 250) < 5 and abs(len(fb) / span - 500) < 5
    at_rest = [m for m in imu if m.stamp < 0.4]
    assert abs(np.mean([m.accel[2] for m in at_rest]) - 9.81) < 0.3  # g plus the IMU bias


def test_chair_follows_motor_commands() -> None:
    w = World(load_scenario("court-8m"), np.random.default_rng(1), WorldConfig(trials=1, first_launch_s=100.0,
                                                                                with_lidar=False))
    w.on_chair_motor(s.ChairMotorCommand(stamp=0.0, left_turns_s=5.0, right_turns_s=5.0))
    w.advance(2.0)
    st = w.chair.state
    # Facing +y at home: forward motion is along +y; one command only, so the ODrive's own
    # watchdog (1 s) has stopped the wheels again.
    assert st.y > 0.3 and abs(st.x) < 0.05 and math.isclose(st.yaw, math.pi / 2, abs_tol=0.05)
    assert abs(st.v) < 1e-3


def test_feeding_waits_for_autonomous_mode() -> None:
    w = World(load_scenario("court-8m"), np.random.default_rng(1),
              WorldConfig(trials=1, first_launch_s=1.0, with_lidar=False, wait_for_autonomous=True))
    w.advance(5.0)
    assert w.launch is None
    w.on_mode(s.ModeState(stamp=5.0, mode=s.RobotMode.AUTONOMOUS, source="ops"), 5.0)
    w.advance(5.9)
    assert w.launch is None
    w.advance(6.1)
    assert w.launch is not None and abs(w.launch.t - 6.0) < 1e-9


def test_world_node_in_the_harness_is_deterministic() -> None:
    def run(seed: int) -> tuple[bytes, list[s.TrialEvent]]:
        h = Harness(seed)
        events: list[s.TrialEvent] = []
        obs = h.bus("observer")
        obs.subscribe(obs_keys(h).trial_events, lambda m, k: events.append(m))
        h.add(WorldNode, WorldSettings(trials=2, first_launch_s=0.5, gap_s=0.5, with_lidar=False,
                                       wait_for_autonomous=False))
        h.run_until(12.0)
        log = h.event_log()
        h.stop()
        return log, events

    def obs_keys(h: Harness):  # type: ignore[no-untyped-def]
        from esther_shared.keys import Keys

        return Keys()

    a, ev_a = run(5)
    b, _ = run(5)
    assert a == b
    assert [e.kind for e in ev_a].count(s.TrialEventKind.OUTCOME) == 2


def test_a_racket_in_the_balls_path_returns_it() -> None:
    from esther_sim.contact import RacketFace
    from esther_sim.feeder import plane_truth

    class Wall(World):
        """A racket held still where the fed ball will cross the hitting plane."""

        def racket_face(self) -> RacketFace:
            if self.launch is None:
                return RacketFace.make((0.0, 5.0, 1.0), (1.0, 0.0, 0.0), (0.0, 0.0, 1.0))
            pt = plane_truth(self.launch, self.scenario)
            assert pt is not None
            return RacketFace.make((0.0, pt.y, pt.z), (1.0, 0.0, 0.0), (0.0, 0.0, 1.0))

    w = Wall(load_scenario("court-8m"), np.random.default_rng(2),
             WorldConfig(trials=1, first_launch_s=0.2, with_lidar=False))
    msgs: list[s.Message] = []
    t = 0.0
    while w.phase != Phase.DONE and t < 15.0:
        t = round(t + 0.005, 9)
        msgs.extend(m for _, m in w.advance(t).messages)
    events = [m for m in msgs if isinstance(m, s.TrialEvent)]
    contact = [e for e in events if e.kind == s.TrialEventKind.CONTACT]
    assert len(contact) == 1 and abs(contact[0].position[0]) < 0.05
    assert contact[0].velocity[0] > 1.0  # sent back toward the net
    outcome = events[-1]
    assert outcome.kind == s.TrialEventKind.OUTCOME and outcome.outcome != s.TrialOutcome.MISS


def test_model_rigs_on_the_court_clock() -> None:
    """Noise-model rigs start at the world's own time (a wall clock is ~1.8e9 s, not 0)."""
    from esther_sim.world import ModelRigsConfig

    t0 = 1.797e9
    w = World(load_scenario("court-8m"), np.random.default_rng(4),
              WorldConfig(trials=1, first_launch_s=0.2, with_lidar=False, model_rigs=ModelRigsConfig()), t0=t0)
    dets: list[s.BallDetection] = []
    t = t0
    while w.phase != Phase.DONE and t < t0 + 10.0:
        t += 0.005
        dets.extend(m for _, m in w.advance(t).messages if isinstance(m, s.BallDetection))
    assert len({d.rig_id for d in dets}) >= 4 and len(dets) > 100
    assert all(abs(d.stamp - t0) < 20.0 for d in dets)
