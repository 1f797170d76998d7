"""Faults on the live distributed stack: every service its own process over zenoh, in real time.

:class:`LiveStack` runs the simulated match as ``esther sim`` does, except that the router is its own
process too (so that it can be killed) and that every service can be killed and started again. The
scenarios (each returns a :class:`~esther_stack.faults.FaultResult`):

- :func:`router_restart`: the router SIGKILLed mid-move and started again;
- :func:`rig_restart`: one rig process SIGKILLed at a third of the match, started again at two thirds;
- :func:`wifi`: the rigs reach the router through a user-space UDP relay (30 +- 20 ms, reordering, 5% loss);
- :func:`serial_cut`: the base driver's serial link (a pseudo-terminal to the firmware) closed mid-move.

Times are wall-clock seconds (one machine: the logs' ``ts`` and this process's ``time.time()`` agree).
Where the bus is what failed, the stop is read from the services' JSON logs (the world logs its
chair's ODrive watchdog, the base driver its exit from autonomy).
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import random
import signal
import socket
import sys
import tempfile
import threading
import time
import tty
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from esther_shared import schemas as s
from esther_shared.keys import Keys
from esther_stack.faults import WITHIN_POINTS, FaultResult
from esther_stack.match import RIG_IDS, MatchConfig, compile_kernels, plane_x, real_time, service_plan
from esther_stack.report import TrialLog
from esther_stack.supervisor import Managed, Supervisor

ESTHER = [sys.executable, "-m", "esther_stack"]


def free_port(kind: int = socket.SOCK_STREAM) -> int:
    with socket.socket(socket.AF_INET, kind) as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


def log_records(path: Path) -> list[dict[str, Any]]:
    """The JSON lines of a service's log (anything else in it is skipped)."""
    out = []
    try:
        text = path.read_text(errors="replace")
    except OSError:
        return []
    for line in text.splitlines():
        if line.startswith("{"):
            with contextlib.suppress(ValueError):
                rec = json.loads(line)
                if isinstance(rec, dict) and isinstance(rec.get("ts"), float | int):
                    out.append(rec)
    return out


def motors_at_zero(world_log: Path, t_kill: float, within_s: float) -> tuple[float | None, float | None]:
    """(ODrive watchdog trip, chair at rest after it) in force ``within_s`` after ``t_kill``, from the
    world's log: the last trip at or before that moment with no setpoint since. A trip may precede the
    kill (a loaded machine stalls the driver's simulated MCU link now and then)."""
    deadline = t_kill + within_s
    trip = rest = None
    for r in log_records(world_log):
        if r["ts"] > deadline:
            break
        msg = str(r.get("msg", ""))
        if msg.startswith("chair motors: no setpoint"):
            trip, rest = float(r["ts"]), None
        elif msg.startswith("chair motors: setpoints again"):
            trip = rest = None
        elif msg.startswith("chair at rest after the ODrive watchdog") and trip is not None:
            rest = float(r["ts"])
    return trip, rest


def first_log(path: Path, after: float, needle: str) -> float | None:
    """Wall time of the first log line at or after ``after`` whose message contains ``needle``."""
    return next((float(r["ts"]) for r in log_records(path) if r["ts"] >= after and needle in str(r.get("msg", ""))),
                None)


# ------------------------------------------------------------------------------------------------
# The live match


@dataclass
class Observed:
    """What the observer saw on the bus (wall times)."""

    alive: set[str] = field(default_factory=set)
    alive_log: list[tuple[float, str, bool]] = field(default_factory=list)
    modes: list[tuple[float, s.ModeState]] = field(default_factory=list)  # on change
    fusion_health: list[tuple[float, s.Health]] = field(default_factory=list)
    arm: list[tuple[float, s.ArmStatus, int]] = field(default_factory=list)  # on change of (status, plan)
    base: tuple[float, s.BaseState] | None = None
    last_rx: dict[str, float] = field(default_factory=dict)  # topic family -> last arrival
    detections: dict[str, int] = field(default_factory=dict)
    last_detection: dict[str, float] = field(default_factory=dict)
    health: dict[str, tuple[float, s.Health]] = field(default_factory=dict)
    stats: dict[str, tuple[float, s.ServiceStats]] = field(default_factory=dict)


class LiveStack:
    """The simulated match over zenoh with the router as its own process; every process stopped by
    :meth:`close` (also on errors: use it as a context manager)."""

    def __init__(self, cfg: MatchConfig, folder: Path, *, rig_connect: str | None = None,
                 router_listen: list[str] | None = None) -> None:
        self.cfg = cfg
        self.folder = folder
        self.endpoint = f"tcp/127.0.0.1:{free_port()}"
        self.router_listen = [self.endpoint, *(router_listen or [])]
        self.rig_connect = rig_connect  # the rigs' endpoint (e.g. a relay's), default the router's
        self.keys = Keys(cfg.robot)
        self.sup = Supervisor(folder / "logs")
        self.log = TrialLog(plane_x(cfg.scenario))
        self.obs_data = Observed()
        self.lock = threading.Lock()
        self.operator = True  # ask for autonomy whenever the robot is idle (never after an E-stop)
        self.procs: dict[str, Managed] = {}
        self.settings: dict[str, tuple[str, dict[str, Any]]] = {}
        self.restarts: dict[str, int] = {}
        self.problems: list[str] = []
        self.mode_requests: list[tuple[float, bool, str]] = []
        self.outcome_times: list[float] = []
        self._obs: Any = None
        self._sched: Any = None
        self._stop = threading.Event()
        self._op_thread: threading.Thread | None = None

    # ---------------------------------------------------------------- lifecycle
    def __enter__(self) -> LiveStack:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def start(self, timeout_s: float = 120.0) -> None:
        from esther_shared.bus.settings import BusSettings
        from esther_shared.bus.zenoh_bus import ZenohBus
        from esther_shared.scheduler import ThreadScheduler

        self.start_router()
        self._sched = ThreadScheduler(name="observer")
        self._sched.start()
        self._obs = ZenohBus(BusSettings(connect=[self.endpoint], robot=self.cfg.robot), self._sched)
        self._subscribe()
        compile_kernels(service_plan(self.cfg))
        for name, service, settings in service_plan(self.cfg):
            connect = self.rig_connect if (service == "camera_rig" and self.rig_connect) else self.endpoint
            settings = dict(settings, bus={"robot": self.cfg.robot, "connect": [connect]})
            self.settings[name] = (service, settings)
            self.procs[name] = self.sup.start_service(name, service, settings)
        if not self.wait_all_alive(timeout_s):
            raise RuntimeError(f"services not up after {timeout_s:.0f} s: {', '.join(self.missing())}"
                               + "".join(f"\n{p}" for p in self.problems))
        self._op_thread = threading.Thread(target=self._operate, name="operator", daemon=True)
        self._op_thread.start()

    def close(self) -> None:
        self._stop.set()
        if self._op_thread is not None:
            self._op_thread.join(5.0)
        if self._obs is not None:
            self._obs.close()
            self._obs = None
        if self._sched is not None:
            self._sched.stop()
            self._sched = None
        self.sup.stop_all()

    def start_router(self) -> None:
        n = self.restarts.get("router", 0)
        name = "router" if n == 0 else f"router.{n}"
        argv = [*ESTHER, "router", *[a for ep in self.router_listen for a in ("--listen", ep)]]
        self.procs["router"] = self.sup.start(name, argv)
        self.restarts["router"] = n + 1

    # ---------------------------------------------------------------- observing
    def _subscribe(self) -> None:
        k, o, bus = self.keys, self.obs_data, self._obs

        def stamp(family: str) -> float:
            t = time.time()
            o.last_rx[family] = t
            return t

        def on_event(m: s.TrialEvent, key: str) -> None:
            t = stamp("trial")
            with self.lock:
                self.log.on_event(m)
                if m.kind == s.TrialEventKind.OUTCOME:
                    self.outcome_times.append(t)

        def on_health(m: s.Health, key: str) -> None:
            t = stamp("health")
            name = f"{m.service}/{m.instance}"
            with self.lock:
                o.health[name] = (t, m)
                self.log.on_health(m)
                if m.service == "fusion":
                    o.fusion_health.append((t, m))

        def on_stats(m: s.ServiceStats, key: str) -> None:
            t = stamp("stats")
            with self.lock:
                o.stats[f"{m.service}/{m.instance}"] = (t, m)
                self.log.on_stats(m)

        def on_mode(m: s.ModeState, key: str) -> None:
            t = stamp("mode")
            with self.lock:
                if not o.modes or o.modes[-1][1].mode != m.mode:
                    o.modes.append((t, m))

        def on_base(m: s.BaseState, key: str) -> None:
            o.base = (stamp("base"), m)

        def on_arm(m: s.ArmState, key: str) -> None:
            t = stamp("arm")
            with self.lock:
                if not o.arm or o.arm[-1][1:] != (m.status, m.plan_id):
                    o.arm.append((t, m.status, m.plan_id))

        def on_detection(m: s.BallDetection, key: str) -> None:
            t = stamp("detection")
            with self.lock:
                o.detections[m.rig_id] = o.detections.get(m.rig_id, 0) + 1
                o.last_detection[m.rig_id] = t

        def on_prediction(m: s.BallPrediction, key: str) -> None:
            stamp("prediction")
            with self.lock:
                self.log.on_prediction(m)

        def on_alive(key: str, alive: bool) -> None:
            with self.lock:
                (o.alive.add if alive else o.alive.discard)(key)
                o.alive_log.append((time.time(), key, alive))

        bus.subscribe(k.trial_events, on_event)
        bus.subscribe(k.all_health, on_health)
        bus.subscribe(k.all_stats, on_stats)
        bus.subscribe(k.mode, on_mode)
        bus.subscribe(k.base_state, on_base, latest_only=True)
        bus.subscribe(k.arm_state, on_arm, latest_only=True)
        bus.subscribe(k.all_detections, on_detection)
        bus.subscribe(k.ball_prediction, on_prediction)
        bus.watch_alive(k.all_alive, on_alive)

    def expected_alive(self) -> set[str]:
        return {self.keys.alive(svc, st.get("instance", "0")) for svc, st in self.settings.values()}

    def missing(self) -> list[str]:
        with self.lock:
            gone = self.expected_alive() - self.obs_data.alive
        return sorted("/".join(key.rsplit("/", 2)[-2:]) for key in gone)

    def wait_all_alive(self, timeout_s: float) -> bool:
        t_end = time.monotonic() + timeout_s
        while time.monotonic() < t_end:
            self.check_deaths()
            if not self.missing():
                return True
            time.sleep(0.1)
        return not self.missing()

    def check_deaths(self) -> None:
        for d in self.sup.deaths():
            self.problems.append(f"{d.name} exited with {d.exit_code}:\n{d.log_tail}")

    def done(self) -> int:
        with self.lock:
            return len(self.log.done())

    def success_rate(self) -> float | None:
        with self.lock:
            summary = self.log.summary()
        return float(summary["success_rate"]) if summary["trials"] else None

    def wait_trials(self, n: int, timeout_s: float) -> bool:
        t_end = time.monotonic() + timeout_s
        while time.monotonic() < t_end:
            self.check_deaths()
            if self.done() >= n:
                return True
            time.sleep(0.2)
        return self.done() >= n

    def last_trial(self) -> int:
        """The number of the latest trial whose outcome arrived (an outcome lost with the bus is skipped)."""
        with self.lock:
            done = self.log.done()
        return max((tr.trial for tr in done), default=0)

    def outcome_after(self, t: float) -> bool:
        """Whether a trial's outcome arrived after wall time ``t``."""
        with self.lock:
            return any(ts > t for ts in self.outcome_times)

    def wait_last_trial(self, n: int, timeout_s: float) -> bool:
        return self.wait_for(lambda: self.last_trial() >= n, timeout_s, every_s=0.2) is not None

    def wait_for(self, pred: Callable[[], bool], timeout_s: float, every_s: float = 0.02) -> float | None:
        """Wall time at which ``pred`` first held, or None after ``timeout_s``."""
        t_end = time.monotonic() + timeout_s
        while time.monotonic() < t_end:
            if pred():
                return time.time()
            time.sleep(every_s)
        return None

    def mode(self) -> s.RobotMode | None:
        with self.lock:
            return self.obs_data.modes[-1][1].mode if self.obs_data.modes else None

    def request_mode(self, mode: s.RobotMode) -> tuple[bool, str]:
        replies = self._obs.query(self.keys.mode_request, s.ModeRequest(
            stamp=time.time(), mode=mode, requester="ops"), timeout_s=3.0)
        ok = bool(replies) and replies[0].accepted
        why = (replies[0].reason if replies else "no reply from the base driver")
        if ok:
            with self.lock:
                m = s.ModeState(stamp=replies[0].stamp, mode=replies[0].mode, source="ops")
                if not self.obs_data.modes or self.obs_data.modes[-1][1].mode != m.mode:
                    self.obs_data.modes.append((time.time(), m))
        self.mode_requests.append((time.time(), ok, why))
        return ok, why

    def _operate(self) -> None:
        """The operator of ``esther sim``: ask for autonomy while the robot is idle, every 2 s at most."""
        next_request = 0.0
        while not self._stop.wait(0.25):
            if not self.operator or time.monotonic() < next_request:
                continue
            if self.mode() in (None, s.RobotMode.IDLE):
                next_request = time.monotonic() + 2.0
                with contextlib.suppress(Exception):  # no router: the next round asks again
                    self.request_mode(s.RobotMode.AUTONOMOUS)

    # ---------------------------------------------------------------- faults
    def kill(self, name: str, sig: int = signal.SIGKILL) -> float:
        """Kill one process (its whole group); returns the wall time of the kill."""
        m = self.procs[name]
        m.expected_exit = True
        t = time.time()
        assert m.proc is not None
        with contextlib.suppress(ProcessLookupError):
            os.killpg(m.proc.pid, sig)
        m.proc.wait(10.0)
        return t

    def restart(self, name: str) -> float:
        """Start a killed service again with the same settings (its log: NAME.N.log)."""
        service, settings = self.settings[name]
        n = self.restarts.get(name, 0) + 1
        self.restarts[name] = n
        t = time.time()
        self.procs[name] = self.sup.start_service(f"{name}.{n}", service, settings)
        return t

    def service_log(self, name: str) -> Path:
        """The log of the latest process of ``name``."""
        return self.procs[name].log_path

    def chair_speed(self) -> float:
        b = self.obs_data.base
        return abs(b[1].v) if b is not None else 0.0

    def pids(self) -> dict[str, int]:
        """Running service processes (router included) by name."""
        return {name: m.proc.pid for name, m in self.procs.items() if m.proc is not None and m.proc.poll() is None}


def _cfg(trials: int, seed: int, scenario: str = "court-8m") -> MatchConfig:
    # As esther sim: twelve processes on two cores take 5-100 ms to deliver a message (match.real_time).
    return real_time(MatchConfig(scenario=scenario, trials=trials, seed=seed, vision="images", resolution="HD"))


def _match_timeout(trials: int) -> float:
    return 60.0 + 20.0 * trials


def _folder(base: Path | None, name: str) -> Path:
    root = base or Path(tempfile.mkdtemp(prefix="esther-faults-"))
    out = root / name
    out.mkdir(parents=True, exist_ok=True)
    return out


# ------------------------------------------------------------------------------------------------
# Scenarios on a running stack


def clean_run(trials: int, seed: int, folder: Path | None = None) -> float | None:
    """The success rate of the live match with no fault (the reference of the other scenarios)."""
    with LiveStack(_cfg(trials, seed), _folder(folder, "clean")) as st:
        st.start()
        st.wait_trials(trials, _match_timeout(trials))
        return st.success_rate()


def pick_rig(st: LiveStack) -> str:
    """The rig that sent the most detections so far (the worst one to lose)."""
    with st.lock:
        counts = dict(st.obs_data.detections)
    return max(RIG_IDS, key=lambda r: counts.get(r, 0))


def rig_restart_on(st: LiveStack, kill_at: int, restart_at: int, rig: str | None = None) -> dict[str, Any]:
    """Kill a rig process after ``kill_at`` trials, start it again after ``restart_at``; what was seen."""
    timeout = _match_timeout(restart_at)
    st.wait_trials(kill_at, timeout)
    rig = rig or pick_rig(st)
    t_kill = st.kill(rig)

    def fusion_says(after: float, lost: bool) -> float | None:
        with st.lock:
            hs = list(st.obs_data.fusion_health)
        for t, h in hs:
            if t >= after and h.summary.startswith("rigs ") and ((f"{rig} missing" in h.summary) == lost):
                return t
        return None

    t_lost = st.wait_for(lambda: fusion_says(t_kill, True) is not None, 15.0)
    t_lost = fusion_says(t_kill, True) if t_lost is not None else None
    st.wait_trials(restart_at, timeout)
    t_restart = st.restart(rig)
    with st.lock:
        before = st.obs_data.detections.get(rig, 0)
    t_back = st.wait_for(lambda: fusion_says(t_restart, False) is not None, 60.0)
    t_back = fusion_says(t_restart, False) if t_back is not None else None
    t_det = st.wait_for(lambda: st.obs_data.detections.get(rig, 0) > before, 60.0)
    return {"rig": rig, "t_kill": t_kill, "t_lost": t_lost, "t_restart": t_restart, "t_back": t_back,
            "t_detections_again": t_det}


def router_restart_on(st: LiveStack, after_trials: int, outage_s: float = 3.0) -> dict[str, Any]:
    """SIGKILL the router while the chair moves (after ``after_trials`` trials), start it again
    ``outage_s`` later, check the robot is idle until asked, then ask for autonomy again."""
    st.wait_trials(after_trials, _match_timeout(after_trials))
    # Mid-move and autonomous if it comes to that (a loaded machine drops autonomy now and then: the
    # operator asks again within 2 s).
    if st.wait_for(lambda: st.mode() == s.RobotMode.AUTONOMOUS and st.chair_speed() > 0.1, 20.0,
                   every_s=0.005) is None:
        st.wait_for(lambda: st.mode() == s.RobotMode.AUTONOMOUS, 10.0)
    speed = st.chair_speed()
    st.operator = False
    mode_before = st.mode()
    t_kill = st.kill("router")
    time.sleep(outage_s)
    t_restart = time.time()
    st.start_router()
    expected = st.expected_alive()

    def alive_again() -> bool:
        with st.lock:
            back = {k for t, k, a in st.obs_data.alive_log if a and t >= t_restart}
        return expected <= back

    t_alive = st.wait_for(alive_again, 60.0, every_s=0.05)
    families = ("base", "health", "stats", "arm")  # trial events wait for a launch
    t_data = st.wait_for(lambda: all(st.obs_data.last_rx.get(f, 0.0) > t_restart for f in families), 30.0)
    # Without a request the robot must stay idle: watch a few seconds of its mode reports.
    time.sleep(3.0)
    with st.lock:
        modes_after = [(t, m) for t, m in st.obs_data.modes if t >= t_restart]
        arm_after = [(t, a, p) for t, a, p in st.obs_data.arm if t >= t_kill]
        last_mode = st.obs_data.modes[-1][1] if st.obs_data.modes else None
    idle_until_asked = (last_mode is not None and last_mode.mode == s.RobotMode.IDLE
                        and all(m.mode != s.RobotMode.AUTONOMOUS for _, m in modes_after))
    executing = [f"{t - t_kill:.2f} s: plan {p}" for t, a, p in arm_after if a == s.ArmStatus.EXECUTING]
    t_ask = time.time()
    refusals: list[str] = []
    for _ in range(5):  # as the operator of esther sim: ask again (a loaded machine may stall the driver)
        ok, why = st.request_mode(s.RobotMode.AUTONOMOUS)
        if ok:
            break
        refusals.append(why)
        time.sleep(1.0)
    t_auto = time.time() if ok else None
    st.operator = True
    world_log = st.sup.log_dir / "sim.log"
    base_log = st.sup.log_dir / "base_driver.log"
    seen: dict[str, Any] = {
        "t_kill": t_kill, "t_restart": t_restart, "t_alive": t_alive, "t_data": t_data, "t_ask": t_ask,
        "t_auto": t_auto, "auto_refused": "; ".join(refusals), "speed_at_kill": speed, "mode_before": mode_before,
        "idle_until_asked": idle_until_asked, "last_mode": last_mode, "executing_before_request": executing,
        "t_base_left_autonomy": first_log(base_log, t_kill, "leaving autonomous mode"),
    }
    # The chair stopped (its ODrive at zero, at rest) within the ODrive's 1 s watchdog and a braking
    # from its speed; the stop may have come before the kill.
    seen["t_odrive_watchdog"], seen["t_chair_at_rest"] = motors_at_zero(world_log, t_kill, 1.3 + speed / 1.6)
    return seen


def _since(t: float | None, t0: float) -> float | None:
    return None if t is None else round(t - t0, 3)


def _within(success: float | None, clean: float | None) -> bool:
    return success is not None and clean is not None and success >= clean - WITHIN_POINTS - 1e-9


def _pct(v: float | None) -> str:
    return "n/a" if v is None else f"{100 * v:.0f}%"


def rig_result(seen: dict[str, Any], trials: int, success: float | None, clean: float | None) -> FaultResult:
    ok = seen["t_lost"] is not None and seen["t_back"] is not None and seen["t_detections_again"] is not None
    return FaultResult(
        name="live_rig_restart",
        description=f"{seen['rig']} (the rig with the most detections) SIGKILLed mid-match and started again, "
                    "every service its own process over zenoh",
        trials=trials, success_rate=success, clean_success_rate=clean,
        detect_s=_since(seen["t_lost"], seen["t_kill"]), stop_s=None,
        recover_s=_since(seen["t_detections_again"], seen["t_restart"]),
        passed=ok and _within(success, clean),
        criteria="the fusion reports the rig missing, then back, its detections arrive again; success within "
                 "5 points of the clean run on the same seeded launches",
        notes=(f"success {_pct(success)} vs clean {_pct(clean)} over {trials} live trials (small counts are noisy); "
               f"fusion reported it back {_since(seen['t_back'], seen['t_restart'])} s after the restart"),
    )


def router_result(seen: dict[str, Any], trials: int, success: float | None, clean: float | None, *,
                  odrive_watchdog_s: float = 1.0, decel_mps2: float = 1.6) -> FaultResult:
    """Pass: the base driver left autonomy within its goal timeout (0.3 s), the simulated chair was at
    rest within the ODrive watchdog plus a braking from its speed, every service alive again and data
    flowing, the robot idle until asked, no arm plan executing before the request, autonomy granted."""
    t0 = seen["t_kill"]
    left = _since(seen["t_base_left_autonomy"], t0)
    rest = _since(seen["t_chair_at_rest"], t0)
    rest = None if rest is None else max(0.0, rest)  # at rest already when the router went
    stop_limit = odrive_watchdog_s + seen["speed_at_kill"] / decel_mps2 + 0.3
    checks = {
        "base driver left autonomy within 0.3 s": left is not None and left <= 0.3,
        f"chair at rest within {stop_limit:.2f} s": rest is not None and rest <= stop_limit,
        "every service alive again": seen["t_alive"] is not None,
        "data flowing again": seen["t_data"] is not None,
        "idle until asked": seen["idle_until_asked"],
        "no arm plan executing before the request": not seen["executing_before_request"],
        "autonomy granted on request": seen["t_auto"] is not None,
    }
    failed = [k for k, v in checks.items() if not v]
    recover = None
    if seen["t_alive"] is not None and seen["t_data"] is not None:
        recover = round(max(seen["t_alive"], seen["t_data"]) - seen["t_restart"], 3)
    return FaultResult(
        name="live_router_restart",
        description=f"the zenoh router (its own process) SIGKILLed with the chair at {seen['speed_at_kill']:.2f} m/s "
                    f"and started again {seen['t_restart'] - t0:.1f} s later",
        trials=trials, success_rate=success, clean_success_rate=clean,
        detect_s=left, stop_s=rest, recover_s=recover, passed=not failed,
        criteria="; ".join(checks),
        notes=(f"failed: {', '.join(failed)}; " if failed else "")
        + f"ODrive watchdog in force from {_since(seen['t_odrive_watchdog'], t0)} s after the kill (the simulated "
          "ODrive's setpoints cross the bus, so the plant stops by its own 1 s watchdog; on a court the MCU "
          "wires the driver's zero command through at once); every service alive again "
          f"{_since(seen['t_alive'], seen['t_restart'])} s after the restart, data "
          f"{_since(seen['t_data'], seen['t_restart'])} s; autonomy granted "
          f"{_since(seen['t_auto'], seen['t_ask'])} s after the explicit request"
          + (f" (refused first: {seen['auto_refused']})" if seen["auto_refused"] else "")
          + f"; success {_pct(success)} vs clean {_pct(clean)} (the trials during the outage are lost by design)",
    )


def rig_restart(trials: int, seed: int, clean: float | None, folder: Path | None = None) -> FaultResult:
    with LiveStack(_cfg(trials, seed), _folder(folder, "rig")) as st:
        st.start()
        seen = rig_restart_on(st, max(1, trials // 3), max(2, 2 * trials // 3))
        st.wait_trials(trials, _match_timeout(trials))
        return rig_result(seen, st.done(), st.success_rate(), clean)


def router_restart(trials: int, seed: int, clean: float | None, folder: Path | None = None) -> FaultResult:
    with LiveStack(_cfg(trials, seed), _folder(folder, "router")) as st:
        st.start()
        seen = router_restart_on(st, max(1, trials // 3))
        # The outcome of the trial in flight at the kill went into the void: wait for the last one.
        st.wait_last_trial(trials, _match_timeout(trials))
        return router_result(seen, st.done(), st.success_rate(), clean)


# ------------------------------------------------------------------------------------------------
# Wi-Fi emulation: a user-space UDP relay


class WifiRelay:
    """A TCP relay between the rigs and the router that delays every chunk by a uniform
    ``delay_ms +- jitter_ms`` and turns a lost segment (``loss`` of the chunks) into TCP's
    retransmission: ``retransmit_ms`` more, holding back what follows (head-of-line), both directions.

    Zenoh 1.x over UDP was tried first: its UDP link is best effort (no hop-to-hop retransmission) and
    drops a frame older than the last one received, so with reordering or loss the rigs' declarations
    (key expressions, liveliness) went missing and the router refused their data ("Route data with
    unknown scope"); even without loss, 30 +- 20 ms reordering delivered 3 detections of 500. A TCP
    stream cannot reorder: the jitter and the loss show as extra delay, as on a real Wi-Fi link under TCP.
    """

    def __init__(self, upstream: tuple[str, int], *, delay_ms: float = 30.0, jitter_ms: float = 20.0,
                 loss: float = 0.05, retransmit_ms: float = 200.0, seed: int = 0) -> None:
        self.upstream = upstream
        self.delay_s, self.jitter_s, self.loss, self.rto_s = delay_ms / 1e3, jitter_ms / 1e3, loss, retransmit_ms / 1e3
        self.rng = random.Random(seed)
        self.rng_lock = threading.Lock()
        self.listener = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        self.listener.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self.listener.bind(("127.0.0.1", 0))
        self.listener.listen(16)
        self.port = int(self.listener.getsockname()[1])
        self.counts = {"chunks": 0, "lost": 0, "connections": 0}
        self.delays: list[float] = []
        self._stop = threading.Event()
        self._socks: list[socket.socket] = []
        threading.Thread(target=self._accept, daemon=True, name="relay-accept").start()

    @property
    def endpoint(self) -> str:
        return f"tcp/127.0.0.1:{self.port}"

    def _delay(self) -> float:
        with self.rng_lock:
            d = max(0.0, self.delay_s + self.rng.uniform(-self.jitter_s, self.jitter_s))
            lost = self.rng.random() < self.loss
            self.counts["chunks"] += 1
            if lost:
                self.counts["lost"] += 1
                d += self.rto_s
            if len(self.delays) < 100_000:
                self.delays.append(d)
            return d

    def _accept(self) -> None:
        self.listener.settimeout(0.2)
        while not self._stop.is_set():
            try:
                client, _ = self.listener.accept()
            except TimeoutError:
                continue
            except OSError:
                return
            try:
                up = socket.create_connection(self.upstream, timeout=2.0)
            except OSError:
                client.close()  # the router is away: the client retries
                continue
            for sk in (client, up):
                sk.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
                sk.settimeout(0.2)
            self._socks += [client, up]
            self.counts["connections"] += 1
            for src, dst in ((client, up), (up, client)):
                self._pipe(src, dst)

    def _pipe(self, src: socket.socket, dst: socket.socket) -> None:
        """One direction: a reader stamps each chunk with its due time (never before the previous
        chunk's: a stream keeps its order), a writer sends it then."""
        q: list[tuple[float, bytes]] = []
        cv = threading.Condition()
        closed = threading.Event()

        def reader() -> None:
            last_due = 0.0
            while not self._stop.is_set() and not closed.is_set():
                try:
                    data = src.recv(65536)
                except TimeoutError:
                    continue
                except OSError:
                    data = b""
                with cv:
                    if not data:
                        closed.set()
                        cv.notify()
                        return
                    last_due = max(last_due, time.monotonic() + self._delay())
                    q.append((last_due, data))
                    cv.notify()

        def writer() -> None:
            while not self._stop.is_set():
                with cv:
                    while not q and not closed.is_set() and not self._stop.is_set():
                        cv.wait(0.2)
                    if not q:
                        break
                    due, data = q[0]
                    wait = due - time.monotonic()
                    if wait > 0:
                        cv.wait(wait)
                        continue
                    q.pop(0)
                try:
                    dst.sendall(data)
                except OSError:
                    break
            closed.set()
            for sk in (src, dst):
                with contextlib.suppress(OSError):
                    sk.shutdown(socket.SHUT_RDWR)

        threading.Thread(target=reader, daemon=True, name="relay-read").start()
        threading.Thread(target=writer, daemon=True, name="relay-write").start()

    def close(self) -> None:
        self._stop.set()
        with contextlib.suppress(OSError):
            self.listener.close()
        for sk in self._socks:
            with contextlib.suppress(OSError):
                sk.close()


def wifi_run(trials: int, seed: int, folder: Path | None = None) -> dict[str, Any]:
    """The match with the six rigs behind :class:`WifiRelay` (TCP: see there why not UDP)."""
    with LiveStack(_cfg(trials, seed), _folder(folder, "wifi")) as st:
        port = int(st.endpoint.rsplit(":", 1)[1])
        relay = WifiRelay(("127.0.0.1", port), seed=seed)
        st.rig_connect = relay.endpoint
        try:
            st.start()
            st.wait_trials(trials, _match_timeout(trials))
            with st.lock:
                stats = {k: v[1] for k, v in st.obs_data.stats.items() if k.startswith("fusion/")}
                per_rig = dict(st.obs_data.detections)
            fusion_ms = [tp.latency_p50_ms for m in stats.values() for tp in m.topics
                         if tp.key.endswith("/detection") and tp.latency_p50_ms is not None]
            return {"success": st.success_rate(), "trials": st.done(), "per_rig": per_rig, "counts": dict(relay.counts),
                    "delays_ms": [d * 1e3 for d in relay.delays], "fusion_detection_p50_ms": fusion_ms,
                    "problems": list(st.problems)}
        finally:
            relay.close()


def wifi(trials: int, seed: int, clean: float | None, folder: Path | None = None) -> FaultResult:
    import numpy as np

    got = wifi_run(trials, seed, folder)
    success, n, c = got["success"], got["trials"], got["counts"]
    d = np.array(got["delays_ms"] or [math.nan])
    fusion = (f"; the fusion's detection latency p50 {max(got['fusion_detection_p50_ms']):.0f} ms"
              if got["fusion_detection_p50_ms"] else "")
    return FaultResult(
        name="live_wifi",
        description="the six rigs' zenoh sessions through a user-space TCP relay: 30 +- 20 ms each way, 5% of "
                    "chunks lost and retransmitted (+200 ms, head-of-line) each way; zenoh's UDP link could not "
                    "carry reordering and loss",
        trials=n, success_rate=success, clean_success_rate=clean, detect_s=None, stop_s=None, recover_s=None,
        passed=n == trials and _within(success, clean),
        criteria="every trial completes; success within 5 points of the clean run on the same seeded launches",
        notes=(f"success {_pct(success)} vs clean {_pct(clean)}; relay: {c['connections']} connections, "
               f"{c['chunks']} chunks, {c['lost']} lost ({100 * c['lost'] / max(1, c['chunks']):.1f}%), added delay "
               f"p50 {np.percentile(d, 50):.0f} / p99 {np.percentile(d, 99):.0f} ms{fusion}; detections per "
               f"rig {got['per_rig']}"),
    )


# ------------------------------------------------------------------------------------------------
# The serial link cut: the base driver (its own process) and the firmware over a pseudo-terminal


class _PtyPort:
    """The firmware's host UART on a pty's master side; ``cut`` makes it a dead wire."""

    def __init__(self) -> None:
        self.master, self.slave = os.openpty()
        tty.setraw(self.master)
        os.set_blocking(self.master, False)
        self.path = os.ttyname(self.slave)
        self.cut = False

    def read(self) -> bytes:
        if self.cut:
            return b""
        try:
            return os.read(self.master, 4096)
        except (BlockingIOError, OSError):
            return b""

    def write(self, data: bytes) -> None:
        if self.cut:
            return
        with contextlib.suppress(OSError):
            os.write(self.master, data)

    def close(self) -> None:
        self.cut = True
        for fd in (self.master, self.slave):
            with contextlib.suppress(OSError):
                os.close(fd)


class _SwitchPort:
    """The firmware's UART: whichever pty is plugged in now (none while the cable is out)."""

    def __init__(self) -> None:
        self.port: _PtyPort | None = None

    def read(self) -> bytes:
        return self.port.read() if self.port is not None else b""

    def write(self, data: bytes) -> None:
        if self.port is not None:
            self.port.write(data)


class _Rc:
    """RC receiver: idle at boot, then the switch at autonomous."""

    def __init__(self) -> None:
        self.reads = 0

    def widths(self) -> list[int | None]:
        self.reads += 1
        return [1500, 1500, 1000 if self.reads < 5 else 2000, 1000]


@contextlib.contextmanager
def _firmware_on(port: _SwitchPort, zero_log: list[tuple[float, bool]]) -> Iterator[Any]:
    """The real firmware stepped in real time in a thread; ``zero_log`` gets (time, wheels at zero) on change."""
    from esther_base_driver.sim_mcu import SimOdrive, load_firmware
    from esther_shared.clock import WallClock

    fw = load_firmware()

    def on_motor(m: s.ChairMotorCommand) -> None:
        zero = m.left_turns_s == 0.0 and m.right_turns_s == 0.0
        if not zero_log or zero_log[-1][1] != zero:
            zero_log.append((time.time(), zero))

    odrive = SimOdrive(on_motor, WallClock())
    firmware = fw.Firmware(port, odrive, _Rc(), fw.Config(watchdog_timeout_ms=200))
    stop = threading.Event()

    def loop() -> None:
        t0 = time.monotonic()
        while not stop.is_set():
            firmware.step(int((time.monotonic() - t0) * 1e6))
            time.sleep(0.004)

    th = threading.Thread(target=loop, daemon=True, name="firmware")
    th.start()
    try:
        yield firmware
    finally:
        stop.set()
        th.join(2.0)


def serial_cut(folder: Path | None = None, cut_s: float = 2.0) -> FaultResult:
    """Drive the base driver (``esther service base_driver``, serial link to a pty path) toward a goal,
    close the pty mid-move, plug a new one in ``cut_s`` later (the same device path, as udev's symlink
    after a re-plug), and time: firmware watchdog to zero wheels, the driver's report, its reconnection."""
    from esther_shared.bus.settings import BusSettings
    from esther_shared.bus.zenoh_bus import ZenohBus
    from esther_shared.scheduler import ThreadScheduler

    out = _folder(folder, "serial")
    sup = Supervisor(out / "logs")
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    keys = Keys()
    link_path = out / "ttyESTHER"
    switch = _SwitchPort()
    zero_log: list[tuple[float, bool]] = []
    states: list[tuple[float, s.BaseState]] = []
    healths: list[tuple[float, s.Health]] = []
    ports: list[_PtyPort] = []

    def plug() -> None:
        p = _PtyPort()
        ports.append(p)
        tmp = link_path.with_suffix(".new")
        with contextlib.suppress(FileNotFoundError):
            tmp.unlink()
        tmp.symlink_to(p.path)
        tmp.replace(link_path)
        switch.port = p

    plug()
    settings = {"bus": {"connect": [endpoint]}, "imu": {"enabled": False}, "lidar": {"enabled": False},
                "link": {"type": "serial", "port": str(link_path)}, "link_retry_s": 0.5}
    sched = ThreadScheduler(name="observer")
    bus = None
    seen: dict[str, Any] = {}
    try:
        with _firmware_on(switch, zero_log):
            sup.start("router", [*ESTHER, "router", "--listen", endpoint])
            sched.start()
            bus = ZenohBus(BusSettings(connect=[endpoint]), sched)
            bus.subscribe(keys.base_state, lambda m, k: states.append((time.time(), m)), latest_only=True)
            bus.subscribe(keys.health("base_driver", "0"), lambda m, k: healths.append((time.time(), m)))
            alive: list[str] = []
            bus.watch_alive(keys.alive("base_driver", "0"), lambda k, a: alive.append(k) if a else None)
            sup.start_service("base_driver", "base_driver", settings)
            goal_pub = bus.publisher(keys.base_goal)
            t_end = time.monotonic() + 60.0
            while not alive and time.monotonic() < t_end:
                time.sleep(0.1)
            if not alive:
                raise RuntimeError("the base driver did not come up:\n" + sup.tail(sup.procs[-1]))

            def goals_for(seconds: float) -> None:
                t_stop = time.monotonic() + seconds
                while time.monotonic() < t_stop:
                    goal_pub.put(s.BaseGoal(stamp=time.time(), x=3.0, y=0.0, yaw=0.0, arrive_by=time.time() + 3.0,
                                            flight_id=1))
                    time.sleep(0.02)

            def request() -> tuple[bool, str]:
                r = bus.query(keys.mode_request, s.ModeRequest(stamp=time.time(), mode=s.RobotMode.AUTONOMOUS,
                                                               requester="ops"), timeout_s=3.0)
                return (bool(r) and r[0].accepted, r[0].reason if r else "no reply")

            granted = None
            for _ in range(20):  # the firmware needs the RC switch through idle first: a few tries
                ok, why = request()
                if ok:
                    granted = time.time()
                    break
                time.sleep(0.25)
            if granted is None:
                raise RuntimeError(f"autonomy refused before the cut: {why}")
            goals_for(0.6)
            moving = bool(zero_log) and not zero_log[-1][1]
            # The cut: the cable out mid-move (the pty closed), goals still coming from the strategizer.
            t_cut = time.time()
            old = switch.port
            switch.port = None
            assert old is not None
            old.close()
            goals_for(cut_s)
            t_plug = time.time()
            plug()
            goals_for(3.0)
            t_ask = time.time()
            ok_after, why_after = request()
            t_after = time.time()
            goals_for(0.5)
            seen = {"t_cut": t_cut, "t_plug": t_plug, "moving": moving, "ok_after": ok_after, "t_after": t_after,
                    "why_after": why_after, "t_ask": t_ask}
    finally:
        if bus is not None:
            bus.close()
        sched.stop()
        sup.stop_all()
        for p in ports:
            p.close()
    t_cut, t_plug = seen["t_cut"], seen["t_plug"]
    t_zero = next((t for t, z in zero_log if z and t >= t_cut), None)
    t_report = next((t for t, st_ in states if t >= t_cut and "link_down" in st_.faults), None)
    t_health = next((t for t, h in healths if t >= t_cut and h.level == s.HealthLevel.ERROR), None)
    t_link_back = next((t for t, st_ in states if t >= t_plug and "link_down" not in st_.faults), None)
    # From the driver's first report of the cut to the new request (by the states' own stamps).
    t_down = next((st_.stamp for t, st_ in states if t >= t_cut and "link_down" in st_.faults), math.inf)
    idle_after = [st_.mode for _, st_ in states if t_down <= st_.stamp < seen["t_ask"]]
    log_failed = first_log(out / "logs" / "base_driver.log", t_cut, "microcontroller link")
    moved_again = any(t > seen["t_after"] and not z for t, z in zero_log)
    checks = {
        "moving before the cut": seen["moving"],
        "wheels at zero by the firmware watchdog within 0.3 s": t_zero is not None and t_zero - t_cut <= 0.3,
        "driver reports link_down": t_report is not None,
        "driver's health in error": t_health is not None,
        "never autonomous while cut or before a new request": all(m != s.RobotMode.AUTONOMOUS for m in idle_after),
        "link back after the re-plug": t_link_back is not None,
        "autonomy granted on a new request, wheels driven again": seen["ok_after"] and moved_again,
    }
    failed = [k for k, v in checks.items() if not v]
    return FaultResult(
        name="live_serial_cut",
        description="the base driver's serial link (pyserial on a pty to the real firmware) closed mid-move "
                    f"and a new pty plugged in at the same path {cut_s:.1f} s later; driver its own process",
        trials=0, success_rate=None, clean_success_rate=None,
        detect_s=_since(min((t for t in (t_report, log_failed) if t is not None), default=None), t_cut),
        stop_s=_since(t_zero, t_cut), recover_s=_since(t_link_back, t_plug), passed=not failed,
        criteria="; ".join(checks),
        notes=(f"failed: {', '.join(failed)}; " if failed else "")
        + (f"autonomy after the re-plug refused: {seen['why_after']}; " if not seen["ok_after"] else "")
        + f"driver logged the link failure {_since(log_failed, t_cut)} s after the cut, link_down on its state "
          f"{_since(t_report, t_cut)} s, health error {_since(t_health, t_cut)} s; firmware watchdog 200 ms",
    )


# ------------------------------------------------------------------------------------------------


def run_live(trials: int, seed: int, folder: Path | None = None,
             progress: Callable[[str], None] | None = None) -> list[FaultResult]:
    """Every live scenario; the clean run first (same trials, same seed)."""
    say = progress or (lambda msg: print(msg, file=sys.stderr))
    say(f"live: clean run, {trials} trials")
    clean = clean_run(trials, seed, folder)
    say(f"live: clean success {_pct(clean)}; serial cut")
    out = [serial_cut(folder)]
    say("live: rig killed and restarted")
    out.append(rig_restart(trials, seed, clean, folder))
    say("live: router killed and restarted")
    out.append(router_restart(trials, seed, clean, folder))
    say("live: Wi-Fi relay")
    out.append(wifi(trials, seed, clean, folder))
    return out

