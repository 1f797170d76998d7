"""The simulated match: which services run, with which settings, in the harness or as processes.

One description serves both ``esther sim`` (every service its own process over zenoh, real time)
and ``esther bench table1`` (the same nodes in the deterministic harness, virtual time).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np

from esther_shared import schemas as s
from esther_shared.keys import Keys
from esther_shared.node import Node, ServiceSettings
from esther_stack.harness import Harness
from esther_stack.report import TrialLog

# The chair's pose at the start, as the world puts it (esther_sim.world.WorldConfig.chair_home).
CHAIR_HOME = (0.0, 0.0, math.pi / 2)
RIG_IDS = tuple(f"rig{i}" for i in range(1, 7))


@dataclass
class MatchConfig:
    scenario: str = "court-8m"
    trials: int = 15
    seed: int = 0
    vision: Literal["images", "model"] = "images"
    noise: Literal["rig", "original"] = "rig"
    # HD: a court-8m ball is 2.4-6 px across at HD (1.2-3 px at VGA, too few for the orange threshold);
    # a rig renders and detects an HD pair in ~4 ms (camera_rig README), six fit two cores at 25 Hz.
    resolution: Literal["2K", "FHD", "HD", "VGA"] = "HD"
    rig_rate_hz: float = 25.0
    # Rigs on Wi-Fi: 40-100 ms from capture to arrival (paper: < 100 ms).
    latency_min_ms: float = 40.0
    latency_max_ms: float = 100.0
    # Rig clocks are synchronised by chrony to a few ms.
    clock_offset_std_ms: float = 2.0
    with_lidar: bool = True
    robot: str = "esther"
    first_launch_s: float = 5.0
    gap_s: float = 4.0
    # Trial n's ball is drawn from (seed, n) alone (the sim's launch_seed): a block of trials from
    # first_trial on feeds the same balls as the same trials of one long run.
    first_trial: int = 1
    overrides: dict[str, dict[str, Any]] = field(default_factory=dict)

    def conditions(self) -> str:
        vision = (f"rendered {self.resolution} stereo frames detected by the camera-rig pipeline"
                  if self.vision == "images" else
                  f"detections from the {'rigs own stereo (0.5 px per eye)' if self.noise == 'rig' else 'original'} "
                  "noise model")
        return (f"six rigs at {self.rig_rate_hz:g} Hz, {vision}; {self.latency_min_ms:g}-{self.latency_max_ms:g} ms "
                f"from capture to arrival; rig calibration errors ~1 cm / 0.2 deg; rig clock offsets "
                f"~{self.clock_offset_std_ms:g} ms; measured chair limits (1.42 / 1.60 m/s^2) and WAM limits; the "
                "world's physics (drag, Magnus lift, Cross bounce, racket ACOR) distinct from the fusion's model"
                + ("" if self.with_lidar else "; LiDAR off (odometry and IMU localization)"))


def compile_kernels(plan: list[tuple[str, str, dict[str, Any]]]) -> float:
    """Compile the fusion's numba kernels into numba's cache here, before the services of ``plan``
    start; returns the seconds it took. On a fresh clone that takes ~10 s with the machine to
    itself, and more than a minute inside a fusion process that shares two cores with six rigs
    (``esther sim`` gave up on it after 60 s); from the cache, ~0.5 s."""
    if not any(service == "fusion" for _, service, _ in plan):
        return 0.0
    from esther_fusion.tracker import warm_up

    t0 = time.monotonic()
    warm_up()
    return time.monotonic() - t0


def service_plan(cfg: MatchConfig) -> list[tuple[str, str, dict[str, Any]]]:
    """(name, service, settings) for every service of the match, rigs included."""
    bus = {"robot": cfg.robot}
    model = {"rig": "stereo", "original": "original"}[cfg.noise] if cfg.vision == "model" else "none"
    plan: list[tuple[str, str, dict[str, Any]]] = [
        ("sim", "sim", {"bus": bus, "scenario": cfg.scenario, "trials": cfg.trials, "with_lidar": cfg.with_lidar,
                        "model_detections": model, "first_launch_s": cfg.first_launch_s, "gap_s": cfg.gap_s,
                        "seed": cfg.seed, "launch_seed": cfg.seed, "first_trial": cfg.first_trial}),
    ]
    if cfg.vision == "images":
        for rig in RIG_IDS:
            plan.append((rig, "camera_rig", {"bus": bus, "instance": rig, "seed": cfg.seed,
                                             "camera": {"type": "sim", "layout": "court", "resolution": cfg.resolution,
                                                        "fps": cfg.rig_rate_hz}}))
    x, y, yaw = CHAIR_HOME
    strategizer: dict[str, Any] = {"bus": bus, "chair_yaw_rad": yaw}
    target = _scenario(cfg.scenario).return_target_m
    if target is not None:
        strategizer["aim_point_m"] = list(target)
    plan += [
        ("fusion", "fusion", {"bus": bus}),
        ("strategizer", "strategizer", strategizer),
        ("base_driver", "base_driver", {"bus": bus, "link": {"type": "sim", "rc_switch": "autonomous"},
                                        "initial_x": x, "initial_y": y, "initial_yaw": yaw,
                                        "lidar": {"enabled": cfg.with_lidar}}),
        # Eleven processes on two cores stall the world's 500 Hz arm feedback now and then: the simulated
        # match gives the driver 250 ms before it calls the link lost (a court's WAM keeps 50 ms).
        # Its setpoints reach the world's plant over the bus, tens of ms late when the machine is
        # saturated: a fast swing's samples are judged against the references of 100 ms before them.
        ("arm_driver", "arm_driver", {"bus": bus, "backend": {"type": "sim"}, "feedback_timeout_ms": 250.0,
                                      "max_tracking_lag_ms": 100.0}),
    ]
    for name, _service, settings in plan:
        for k, v in cfg.overrides.get(name, {}).items():
            settings[k] = v
    return plan


def real_time(cfg: MatchConfig) -> MatchConfig:
    """Settings for the match as processes in real time (esther sim, the simulated compose).

    Twelve processes on two cores deliver a message in 5-100 ms (a court's onboard computer: ~1 ms).
    The arm's commands start 120 ms after they are issued, so that they reach the driver before
    their start less its lead; the driver streams the simulated arm's setpoints 40 ms ahead, each
    stamped with the time it is for and applied then, so that the arm follows its trajectory and
    not the bus's delay.
    """
    cfg.overrides.setdefault("strategizer", {})["command_lead_ms"] = 120.0
    # The arm's loop and the world's arm feedback at 125 Hz instead of the WAM's 500: at 250 Hz the
    # driver's thread, sharing two cores with eleven other processes, took 140-190 of the 250
    # feedback messages a second and fell further behind whenever the machine slowed (a stroke's
    # setpoints are interpolated between the driver's ticks by the plant either way).
    cfg.overrides.setdefault("sim", {})["arm_feedback_rate_hz"] = 125.0
    arm = cfg.overrides.setdefault("arm_driver", {})
    arm["rate_hz"] = 125.0
    arm["backend"] = {"type": "sim", "setpoint_lead_ms": 40.0}
    # A command may arrive as late as its lead allows (the driver's default, 100 ms, refused strokes
    # that were still in time for their start).
    arm["max_command_delay_ms"] = 120.0
    # The chair's sensors (the world's encoder, IMU and LiDAR samples) cross the same bus: the
    # simulated board reads its encoders 100 ms in the past, between samples that have arrived, and
    # the driver fuses every measurement at its stamp, 120 ms behind, predicting the rest. Its
    # process stalls for 100-200 ms now and then: 250 ms without a status before the link is called
    # lost (the board's own watchdog still stops the wheels after 200 ms without a command).
    base = cfg.overrides.setdefault("base_driver", {})
    base["fusion_lag_ms"] = 120.0
    base["link"] = {"type": "sim", "rc_switch": "autonomous", "board_lag_ms": 100.0}
    base["link_timeout_ms"] = 250.0
    return cfg


def node_classes() -> dict[str, type[Node]]:
    from esther_arm_driver.node import ArmDriverNode
    from esther_base_driver.node import BaseDriverNode
    from esther_camera_rig.node import CameraRigNode
    from esther_fusion.node import FusionNode
    from esther_sim.node import WorldNode
    from esther_strategizer.node import StrategizerNode

    return {"sim": WorldNode, "camera_rig": CameraRigNode, "fusion": FusionNode, "strategizer": StrategizerNode,
            "base_driver": BaseDriverNode, "arm_driver": ArmDriverNode}


@dataclass
class HarnessMatch:
    harness: Harness
    log: TrialLog
    world: Any
    keys: Keys
    mode_replies: list[s.ModeReply]
    wall_s: float = 0.0


def _scenario(name: str) -> Any:
    from esther_sim.feeder import load_scenario

    return load_scenario(name)


def plane_x(scenario: str) -> float:
    return float(_scenario(scenario).plane_x_m)


def build_harness(cfg: MatchConfig) -> HarnessMatch:
    """Every node of the match on one memory network, in virtual time."""
    # The block's own noise (detections, clocks, plants): seeded by the seed and the block's first trial.
    h = Harness(int(np.random.SeedSequence((cfg.seed, cfg.first_trial)).generate_state(1)[0]), record=False)
    h.net.serialize = False  # same messages, handed over as objects: the benchmark's cost is the cores'
    link_rng = h.rng()
    lo, hi = cfg.latency_min_ms / 1e3, cfg.latency_max_ms / 1e3
    keys = Keys(cfg.robot)
    det_prefix = f"{keys.root}/rig/"

    def link(sender: str, key: str) -> float:
        return float(link_rng.uniform(lo, hi)) if key.startswith(det_prefix) else 0.0

    h.net.link = link
    classes = node_classes()
    offsets = h.rng()
    world = None
    log = TrialLog(plane_x(cfg.scenario))
    obs = h.bus("observer")
    obs.subscribe(keys.trial_events, lambda m, k: log.on_event(m))
    obs.subscribe(keys.ball_prediction, lambda m, k: log.on_prediction(m))
    for name, service, settings in service_plan(cfg):
        cls = classes[service]
        st: ServiceSettings = cls.settings_model.model_validate(settings)
        offset = float(offsets.normal(0.0, cfg.clock_offset_std_ms / 1e3)) if service == "camera_rig" else 0.0
        node = h.add(cls, st, clock_offset_s=offset)
        if name == "sim":
            world = node
    replies: list[s.ModeReply] = []

    def request_autonomous() -> None:
        replies.extend(obs.query(keys.mode_request, s.ModeRequest(stamp=h.now, mode=s.RobotMode.AUTONOMOUS,
                                                                  requester="ops")))

    h.scheduler.call_at(1.0, request_autonomous)
    return HarnessMatch(h, log, world, keys, replies)


def run_harness(cfg: MatchConfig, progress: Callable[[int, int], None] | None = None,
                max_virtual_s: float | None = None) -> HarnessMatch:
    m = build_harness(cfg)
    limit = max_virtual_s if max_virtual_s is not None else cfg.first_launch_s + cfg.trials * 30.0
    t0 = time.perf_counter()
    done = 0
    while m.harness.now < limit and not m.world.done:
        m.harness.run_for(1.0)
        n = len(m.log.done())
        if progress is not None and n != done:
            progress(n, cfg.trials)
        done = n
    m.wall_s = time.perf_counter() - t0
    m.harness.stop()
    return m


# The benchmark runs its trials in blocks of this many, each a harness of its own (its own noise), side
# by side on the machine's cores: the figures depend on the seed and the trial count, not on the cores.
# Each block is a session: the fusion learns the floor's bounce and a launcher's spin from its first
# balls (about three), so a block is as long as a court session's 50 balls. At 10 the bench measured
# ten sessions' learning: lab-launcher 65% success, against 83% in blocks of 50 (100 trials, seed 0).
BLOCK_TRIALS = 50


@dataclass
class ShardedResult:
    log: TrialLog
    wall_s: float
    virtual_s: float
    blocks: int
    jobs: int


def _run_block(cfg: MatchConfig) -> tuple[dict[int, Any], float, float]:
    import logging

    # The services' warnings (a relock, a rig's clock) belong in a match's logs, not in the benchmark's table.
    log = logging.getLogger("esther")
    level = log.level
    log.setLevel(logging.ERROR)
    try:
        m = run_harness(cfg)
    finally:
        log.setLevel(level)
    return m.log.trials, m.wall_s, m.harness.now


def _die_with(parent: int) -> None:
    """Pool initializer: the worker ends once ``parent`` has (a killed ``bench table1`` would leave
    its workers running their blocks, at full speed, for minutes)."""
    import os
    import threading

    def watch() -> None:
        while os.getppid() == parent:
            time.sleep(0.5)
        os._exit(1)

    threading.Thread(target=watch, name="die-with-parent", daemon=True).start()


def run_blocks(cfg: MatchConfig, jobs: int, progress: Callable[[int, int], None] | None = None) -> ShardedResult:
    """The trials of ``cfg`` in blocks of BLOCK_TRIALS, ``jobs`` blocks at a time in worker processes."""
    import concurrent.futures as cf
    import dataclasses
    import multiprocessing
    import os

    blocks = [dataclasses.replace(cfg, first_trial=cfg.first_trial + i,
                                  trials=min(BLOCK_TRIALS, cfg.trials - i))
              for i in range(0, cfg.trials, BLOCK_TRIALS)]
    log = TrialLog(plane_x(cfg.scenario))
    t0 = time.perf_counter()
    virtual = 0.0
    jobs = max(1, min(jobs, len(blocks)))
    results: Iterator[tuple[dict[int, Any], float, float]]
    if jobs == 1:
        results = map(_run_block, blocks)
        pool = None
    else:
        pool = cf.ProcessPoolExecutor(jobs, mp_context=multiprocessing.get_context("spawn"),
                                      initializer=_die_with, initargs=(os.getpid(),))
        results = pool.map(_run_block, blocks)
    try:
        for trials, _wall, v in results:
            log.trials.update(trials)
            virtual += v
            if progress is not None:
                progress(len(log.done()), cfg.trials)
    finally:
        if pool is not None:
            pool.shutdown(cancel_futures=True)
    return ShardedResult(log, time.perf_counter() - t0, virtual, len(blocks), jobs)


def latency_summary(stats: dict[str, s.ServiceStats], keys: Keys) -> dict[str, Any]:
    """Achieved rates and latencies, from the services' statistics topics."""
    out: dict[str, Any] = {}
    for name, st in sorted(stats.items()):
        topics = {}
        for t in st.topics:
            topics[t.key] = {"direction": t.direction, "rate_hz": round(t.rate_hz, 2), "count": t.count,
                             "rejected": t.rejected, "latency_p50_ms": t.latency_p50_ms,
                             "latency_p99_ms": t.latency_p99_ms}
        out[name] = {"uptime_s": st.uptime_s, "topics": topics}
    return out


def rng_for(seed: int) -> np.random.Generator:
    return np.random.default_rng(seed)
