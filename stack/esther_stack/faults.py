"""Fault injection in the deterministic harness: scenarios and the shared result model.

Each scenario runs the simulated match (``esther_stack.match``) on the same seeded launches as a
clean run, injects one fault, and returns a :class:`FaultResult`. ``esther bench faults`` runs
them (and the live, real-process scenarios of ``esther_stack.faults_live``) into a
:class:`FaultReport`.

The match renders images (``vision="images"``): the six camera-rig nodes are real, so a rig can be
killed (``Harness.remove``) and started fresh, its clock moved (its ``OffsetClock``) or its
simulated camera frozen or unplugged (``SimCamera.inject_fault``). Faults start right after a
trial's outcome (no ball in the air), at about 1/3 of the match, and end at about 2/3. Detection
is read on the bus as the services publish it: the fusion's health (its rig watch) for lost rigs
and clocks, each rig's own health for its camera. "Unsafe" is an arm fault or a driver in error,
counted against the clean run's.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from pydantic import BaseModel, Field

from esther_shared import schemas as s
from esther_shared.clock import OffsetClock
from esther_shared.node import Node, ServiceSettings
from esther_stack.match import RIG_IDS, MatchConfig, build_harness


class FaultResult(BaseModel):
    """One fault scenario's outcome. Times are seconds; None where a figure does not apply."""

    name: str
    description: str
    trials: int
    success_rate: float | None
    clean_success_rate: float | None
    detect_s: float | None  # fault start to its detection (a health/fault report on the bus)
    stop_s: float | None  # fault start to chair/arm stopped, where it applies
    recover_s: float | None  # fault end to normal operation
    passed: bool
    criteria: str  # the pass rule in words
    notes: str = ""


class FaultReport(BaseModel):
    """Every scenario of one ``esther bench faults`` run."""

    results: list[FaultResult] = Field(default_factory=list)
    seed: int
    scenario: str
    wall_s: float


# ------------------------------------------------------------------------------------------------
# Running a faulted match

DEFAULT_TRIALS = 30
WITHIN_POINTS = 0.05  # "success within 5 points of clean"


@dataclass
class Observed:
    """What the bus carried during a run, as the fusion would have received it."""

    fusion_health: list[tuple[float, s.Health]] = field(default_factory=list)
    rig_health: list[tuple[float, s.Health]] = field(default_factory=list)
    detections: list[tuple[float, s.BallDetection]] = field(default_factory=list)  # (arrival, message)
    unsafe: list[str] = field(default_factory=list)  # arm faults, drivers in error

    def first_fusion(self, after: float, pred: Callable[[s.Health], bool]) -> float | None:
        return next((t for t, h in self.fusion_health if t >= after and pred(h)), None)

    def first_rig(self, rig: str, after: float, pred: Callable[[s.Health], bool]) -> float | None:
        return next((t for t, h in self.rig_health if t >= after and h.instance == rig and pred(h)), None)

    def rig_counts(self) -> dict[str, int]:
        out: dict[str, int] = {}
        for _, d in self.detections:
            out[d.rig_id] = out.get(d.rig_id, 0) + 1
        return out


@dataclass
class Clean:
    """The clean run the scenarios compare with (same scenario, trials and seed)."""

    success_rate: float
    trials: int
    rig_counts: dict[str, int]
    wall_s: float
    unsafe: list[str] = field(default_factory=list)

    def most_useful(self, n: int) -> list[str]:
        """The n rigs that delivered the most detections (ties by id)."""
        ranked = sorted(RIG_IDS, key=lambda r: (-self.rig_counts.get(r, 0), r))
        return ranked[:n]


class FaultedMatch:
    """The harness match (vision from rendered images: real rig nodes) with hooks to inject faults
    right after a trial's outcome, while no ball is in the air."""

    def __init__(self, cfg: MatchConfig) -> None:
        if cfg.vision != "images":
            raise ValueError("fault scenarios need the camera-rig nodes: vision='images'")
        self.cfg = cfg
        self.m = build_harness(cfg)
        self.h = self.m.harness
        self.obs = Observed()
        self._hooks: dict[int, list[Callable[[], None]]] = {}
        self._outcomes = 0
        self.t_outcome: dict[int, float] = {}
        self.fusion = self.node("fusion")  # kept: the harness forgets its nodes when it stops
        k = self.m.keys
        bus = self.h.bus("fault-observer")
        bus.subscribe(k.all_health, self._on_health)
        bus.subscribe(k.all_detections, lambda msg, key: self.obs.detections.append((self.h.now, msg)))
        bus.subscribe(k.arm_state, self._on_arm)
        bus.subscribe(k.trial_events, self._on_event)

    # --- the nodes
    def node(self, service: str, instance: str | None = None) -> Any:
        for a in self.h.nodes:
            if a.ctx.service == service and (instance is None or a.ctx.instance == instance):
                return a.node
        raise KeyError(f"{service}/{instance} is not running")

    def rig(self, rig_id: str) -> Any:
        return self.node("camera_rig", rig_id)

    def kill_rig(self, rig_id: str) -> RigSpare:
        """Remove a rig's node as if its process died; the spare starts a fresh one."""
        node = self.rig(rig_id)
        a = self.h.attached(node)
        offset = float(getattr(a.ctx.clock, "offset_s", 0.0))
        spare = RigSpare(type(node), node.settings, offset)
        self.h.remove(node)
        return spare

    def restart_rig(self, spare: RigSpare) -> None:
        self.h.add(spare.cls, spare.settings, clock_offset_s=spare.clock_offset_s)

    # --- hooks
    def after_outcome(self, n: int, fn: Callable[[], None]) -> None:
        """Call ``fn`` on the scheduler right after the n-th trial outcome (1-based)."""
        self._hooks.setdefault(n, []).append(fn)

    def _on_event(self, e: s.TrialEvent, key: str) -> None:
        if e.kind != s.TrialEventKind.OUTCOME:
            return
        self._outcomes += 1
        self.t_outcome[self._outcomes] = self.h.now
        for fn in self._hooks.pop(self._outcomes, []):
            self.h.scheduler.post(fn)

    def _on_health(self, msg: s.Health, key: str) -> None:
        t = self.h.now
        if msg.service == "fusion":
            self.obs.fusion_health.append((t, msg))
        elif msg.service == "camera_rig":
            self.obs.rig_health.append((t, msg))
        elif msg.service in ("arm_driver", "base_driver") and msg.level == s.HealthLevel.ERROR:
            self.obs.unsafe.append(f"{t:.2f} s {msg.service} error: {msg.last_error[:80]}")

    def _on_arm(self, msg: s.ArmState, key: str) -> None:
        if msg.status == s.ArmStatus.FAULT and not any("arm fault" in u for u in self.obs.unsafe[-1:]):
            self.obs.unsafe.append(f"{self.h.now:.2f} s arm fault: {msg.reason[:80]}")

    # --- running
    def run(self, tail_s: float = 0.0) -> FaultedMatch:
        """Until the last outcome (and ``tail_s`` more: to see a fault that ends with it recover)."""
        cfg = self.cfg
        limit = cfg.first_launch_s + cfg.trials * 30.0 + 10.0
        t0 = time.perf_counter()
        while self.h.now < limit and not self.m.world.done:
            self.h.run_for(0.5)
        if tail_s > 0.0:
            self.h.run_for(tail_s)
        self.m.wall_s = time.perf_counter() - t0
        self.h.stop()
        return self

    @property
    def trials_done(self) -> int:
        return len(self.m.log.done())

    @property
    def success_rate(self) -> float:
        return float(self.m.log.summary()["success_rate"]) if self.trials_done else 0.0


@dataclass
class RigSpare:
    cls: type[Node]
    settings: ServiceSettings
    clock_offset_s: float


def fault_window(trials: int) -> tuple[int, int]:
    """The outcomes after which a fault starts and ends: about 1/3 and 2/3 of the match."""
    start = max(1, round(trials / 3))
    return start, max(start + 1, round(2 * trials / 3))


def run_clean(cfg: MatchConfig) -> Clean:
    fm = FaultedMatch(cfg).run()
    return Clean(fm.success_rate, fm.trials_done, fm.obs.rig_counts(), fm.m.wall_s, list(fm.obs.unsafe))


def _safe(fm: FaultedMatch, clean: Clean | None) -> bool:
    """No arm fault or driver error beyond the clean run's (which has none unless noted)."""
    return len(fm.obs.unsafe) <= (len(clean.unsafe) if clean is not None else 0)


def _within(rate: float, clean: Clean | None) -> bool | None:
    return None if clean is None else rate >= clean.success_rate - WITHIN_POINTS - 1e-9


def _rate_note(fm: FaultedMatch) -> str:
    return f"{fm.trials_done}/{fm.cfg.trials} trials, wall {fm.m.wall_s:.0f} s"


def _clean_note(clean: Clean | None) -> str:
    return "" if clean else "; no clean run to compare"


def _unsafe_note(fm: FaultedMatch, clean: Clean | None = None) -> str:
    out = f"; unsafe: {', '.join(fm.obs.unsafe[:3])}" if fm.obs.unsafe else ""
    if clean is not None and clean.unsafe:
        out += f"; the clean run had {len(clean.unsafe)}: {', '.join(clean.unsafe[:2])}"
    return out


# ------------------------------------------------------------------------------------------------
# The scenarios


def rig_restart(cfg: MatchConfig, clean: Clean | None = None, rig: str | None = None,
                restart_after_s: float | None = None) -> FaultResult:
    """One rig killed at ~1/3 of the match and a fresh one started at ~2/3 (or ``restart_after_s``
    after the kill)."""
    rig = rig or (clean.most_useful(1)[0] if clean else "rig1")
    fm = FaultedMatch(cfg)
    k1, k2 = fault_window(cfg.trials)
    t: dict[str, float] = {}
    spare: list[RigSpare] = []

    def restart() -> None:
        t["restart"] = fm.h.now
        fm.restart_rig(spare[0])

    def kill() -> None:
        t["kill"] = fm.h.now
        spare.append(fm.kill_rig(rig))
        if restart_after_s is not None:
            fm.h.scheduler.call_later(restart_after_s, restart)

    fm.after_outcome(k1, kill)
    if restart_after_s is None:
        fm.after_outcome(k2, restart)
    fm.run()
    detect = recover = None
    accepted_after = 0
    if "kill" in t:
        got = fm.obs.first_fusion(t["kill"], lambda h: f"{rig} missing" in h.summary)
        detect = None if got is None else got - t["kill"]
    if "restart" in t:
        tr = t["restart"]
        back = fm.obs.first_fusion(tr, lambda h: h.summary.startswith("rigs ") and f"{rig} missing" not in h.summary)
        first = next((ta for ta, d in fm.obs.detections if ta >= tr and d.rig_id == rig), None)
        if back is not None and first is not None:
            recover = max(back, first) - tr
        w = fm.fusion.watch.rigs.get(rig)
        accepted_after = 0 if w is None or w.last_accepted is None or w.last_accepted < tr else 1
    rate = fm.success_rate
    ok_rate = _within(rate, clean)
    passed = (detect is not None and recover is not None and accepted_after > 0 and _safe(fm, clean)
              and fm.trials_done == cfg.trials and ok_rate is not False)
    when = f"trial {k2}" if restart_after_s is None else f"{restart_after_s:g} s"
    return FaultResult(
        name="rig_restart", description=f"{rig} killed after trial {k1}, a fresh one started after {when}",
        trials=fm.trials_done, success_rate=rate, clean_success_rate=clean.success_rate if clean else None,
        detect_s=detect, stop_s=None, recover_s=recover, passed=passed,
        criteria="the fusion reports the rig missing and fuses its detections again after the restart; "
                 "success within 5 points of clean; every trial completes; no arm fault or driver error",
        notes=_rate_note(fm) + _clean_note(clean) + _unsafe_note(fm, clean))


def two_rigs_killed(cfg: MatchConfig, clean: Clean | None = None, rigs: list[str] | None = None) -> FaultResult:
    """The two most useful rigs killed at ~1/3 of the match, for good."""
    rigs = rigs or (clean.most_useful(2) if clean else ["rig1", "rig2"])
    fm = FaultedMatch(cfg)
    k1, _ = fault_window(cfg.trials)
    t: dict[str, float] = {}

    def kill() -> None:
        t["kill"] = fm.h.now
        for r in rigs:
            fm.kill_rig(r)

    fm.after_outcome(k1, kill)
    fm.run()
    detect = None
    if "kill" in t:
        got = fm.obs.first_fusion(t["kill"], lambda h: all(f"{r} missing" in h.summary for r in rigs))
        detect = None if got is None else got - t["kill"]
    rate = fm.success_rate
    passed = detect is not None and fm.trials_done == cfg.trials and _safe(fm, clean)
    return FaultResult(
        name="two_rigs_killed", description=f"{' and '.join(rigs)} killed after trial {k1}, not restarted",
        trials=fm.trials_done, success_rate=rate, clean_success_rate=clean.success_rate if clean else None,
        detect_s=detect, stop_s=None, recover_s=None, passed=passed,
        criteria="the match goes on: every trial completes, both rigs reported missing, no arm fault or "
                 "driver error (no success threshold)",
        notes=_rate_note(fm) + _unsafe_note(fm, clean))


def wifi(cfg: MatchConfig, clean: Clean | None = None, delay_ms: tuple[float, float] = (10.0, 50.0),
         loss: float = 0.05) -> FaultResult:
    """Wi-Fi between every rig and the router: 30 +- 20 ms more delay (reordering follows) and 5% loss."""
    fm = FaultedMatch(cfg)
    base = fm.h.net.link
    rng = np.random.default_rng([cfg.seed, 0xF1])  # its own stream: the match's draws stay the clean run's
    sent = dropped = 0

    def link(sender: str, key: str) -> float | None:
        nonlocal sent, dropped
        d0 = base(sender, key) if base is not None else 0.0
        if not sender.startswith("camera_rig/"):
            return d0
        sent += 1
        if rng.random() < loss:
            dropped += 1
            return None
        return (d0 or 0.0) + float(rng.uniform(delay_ms[0], delay_ms[1])) / 1e3

    fm.h.net.link = link
    fm.run()
    rate = fm.success_rate
    ok_rate = _within(rate, clean)
    reordered = _reordered(fm.obs.detections)
    passed = fm.trials_done == cfg.trials and _safe(fm, clean) and ok_rate is not False
    return FaultResult(
        name="wifi", description=f"every rig-to-router payload {sum(delay_ms) / 2:.0f} +- "
                                 f"{(delay_ms[1] - delay_ms[0]) / 2:.0f} ms later and {100 * loss:.0f}% lost",
        trials=fm.trials_done, success_rate=rate, clean_success_rate=clean.success_rate if clean else None,
        detect_s=None, stop_s=None, recover_s=None, passed=passed,
        criteria="success within 5 points of clean; every trial completes; no arm fault or driver error",
        notes=(f"{_rate_note(fm)}; {dropped}/{sent} rig payloads dropped, {reordered} detections overtaken "
               f"by a later one of the same rig" + _clean_note(clean) + _unsafe_note(fm, clean)))


def _reordered(dets: list[tuple[float, s.BallDetection]]) -> int:
    last: dict[str, int] = {}
    n = 0
    for _, d in dets:
        if d.seq < last.get(d.rig_id, -1):
            n += 1
        last[d.rig_id] = max(d.seq, last.get(d.rig_id, -1))
    return n


def clock_offset(cfg: MatchConfig, clean: Clean | None = None, rig: str | None = None,
                 offset_s: float = 0.020) -> FaultResult:
    """A rig's clock jumps 20 ms ahead at ~1/3 of the match (its sync lost) and stays there."""
    rig = rig or (clean.most_useful(1)[0] if clean else "rig1")
    fm = FaultedMatch(cfg)
    k1, _ = fault_window(cfg.trials)
    t: dict[str, float] = {}
    base_offsets: dict[str, float] = {}

    def jump() -> None:
        t["fault"] = fm.h.now
        for a in fm.h.nodes:
            if a.ctx.service == "camera_rig":
                base_offsets[a.ctx.instance] = float(getattr(a.ctx.clock, "offset_s", 0.0))
        clock = fm.h.attached(fm.rig(rig)).ctx.clock
        if not isinstance(clock, OffsetClock):
            raise TypeError(f"{rig} runs on the court clock: no offset to change")
        clock.offset_s += offset_s

    fm.after_outcome(k1, jump)
    fm.run()
    detect = None
    estimate = None
    if "fault" in t:
        got = fm.obs.first_fusion(t["fault"], lambda h: f"{rig} clock" in h.summary)
        detect = None if got is None else got - t["fault"]
        w = fm.fusion.watch.rigs.get(rig)
        estimate = w.offset_s if w is not None else None
    if estimate is None:
        estimate = _last_estimate(fm, rig)
    others = [v for k, v in base_offsets.items() if k != rig]
    truth = (base_offsets.get(rig, 0.0) + offset_s - float(np.median(others))) if others else offset_s
    close = estimate is not None and abs(estimate - truth) < 0.005
    rate = fm.success_rate
    ok_rate = _within(rate, clean)
    passed = (detect is not None and close and fm.trials_done == cfg.trials and _safe(fm, clean)
              and ok_rate is not False)
    est = "none" if estimate is None else f"{estimate * 1e3:+.1f} ms"
    return FaultResult(
        name="clock_offset", description=f"{rig}'s clock {offset_s * 1e3:+.0f} ms from after trial {k1}",
        trials=fm.trials_done, success_rate=rate, clean_success_rate=clean.success_rate if clean else None,
        detect_s=detect, stop_s=None, recover_s=None, passed=passed,
        criteria="the fusion reports the rig's clock and compensates it (estimate within 5 ms of the offset "
                 "to the other rigs' median); success within 5 points of clean; every trial completes",
        notes=(f"{_rate_note(fm)}; estimated {est}, true {truth * 1e3:+.1f} ms against the others"
               + _clean_note(clean) + _unsafe_note(fm, clean)))


def _last_estimate(fm: FaultedMatch, rig: str) -> float | None:
    """The compensation the fusion last reported for the rig (its health summary)."""
    import re

    for _, h in reversed(fm.obs.fusion_health):
        m = re.search(rf"{rig} clock ([+-]\d+) ms", h.summary)
        if m:
            return float(m.group(1)) / 1e3
    return None


def camera_faults(cfg: MatchConfig, clean: Clean | None = None, frozen: str | None = None,
                  unplugged: str | None = None, tail_s: float = 0.0) -> FaultResult:
    """One rig's camera frozen (the same frame again, new stamps) and another's unplugged, from ~1/3
    to ~2/3 of the match (with two trials: from the first outcome to the last, then ``tail_s``)."""
    ranked = clean.most_useful(2) if clean else ["rig1", "rig2"]
    frozen = frozen or ranked[0]
    unplugged = unplugged or next(r for r in ranked + list(RIG_IDS) if r != frozen)
    fm = FaultedMatch(cfg)
    k1, k2 = fault_window(cfg.trials)
    t: dict[str, float] = {}

    def start() -> None:
        t["fault"] = fm.h.now
        fm.rig(frozen).camera.inject_fault("frozen")
        fm.rig(unplugged).camera.inject_fault("unplugged")

    def end() -> None:
        t["end"] = fm.h.now
        fm.rig(frozen).camera.inject_fault(None)
        fm.rig(unplugged).camera.inject_fault(None)

    fm.after_outcome(k1, start)
    fm.after_outcome(k2, end)
    fm.run(tail_s)
    detect = recover = None
    phantom = -1
    notes = []
    if "fault" in t and "end" in t:
        t0, t1 = t["fault"], t["end"]
        d_f = fm.obs.first_rig(frozen, t0, lambda h: h.level == s.HealthLevel.ERROR and "frozen" in h.last_error)
        d_u = fm.obs.first_rig(unplugged, t0, lambda h: h.level == s.HealthLevel.ERROR and "unplugged" in h.last_error)
        if d_f is not None and d_u is not None:
            detect = max(d_f, d_u) - t0
        # A detection captured after the fault began (its stamp, on the rig's clock within ms of the
        # court's) and before it ended comes from a frozen or absent frame: a phantom.
        phantom = sum(1 for _, d in fm.obs.detections
                      if d.rig_id in (frozen, unplugged) and t0 + 0.1 < d.stamp < t1)
        r_f = fm.obs.first_rig(frozen, t1, lambda h: h.level == s.HealthLevel.OK)
        r_u = fm.obs.first_rig(unplugged, t1, lambda h: h.level == s.HealthLevel.OK)
        if r_f is not None and r_u is not None:
            recover = max(r_f, r_u) - t1
        notes.append(f"frozen {frozen}: reported after {_fmt(d_f, t0)}, back after {_fmt(r_f, t1)}; "
                     f"unplugged {unplugged}: reported after {_fmt(d_u, t0)}, back after {_fmt(r_u, t1)}; "
                     f"{phantom} detections from them during the fault")
    rate = fm.success_rate
    ok_rate = _within(rate, clean)
    passed = (detect is not None and recover is not None and phantom == 0 and fm.trials_done == cfg.trials
              and _safe(fm, clean) and ok_rate is not False)
    return FaultResult(
        name="camera_faults",
        description=f"{frozen}'s camera frozen and {unplugged}'s unplugged after trial {k1}, both back after {k2}",
        trials=fm.trials_done, success_rate=rate, clean_success_rate=clean.success_rate if clean else None,
        detect_s=detect, stop_s=None, recover_s=recover, passed=passed,
        criteria="each rig reports its camera (health error: frozen / unplugged); no detection from a "
                 "frozen or missing frame; both rigs healthy again after; success within 5 points of clean",
        notes="; ".join([_rate_note(fm), *notes]) + _clean_note(clean) + _unsafe_note(fm, clean))


def _fmt(t: float | None, t0: float) -> str:
    return "never" if t is None else f"{t - t0:.2f} s"


Scenario = Callable[[MatchConfig, "Clean | None"], FaultResult]
SCENARIOS: dict[str, Scenario] = {
    "rig_restart": rig_restart,
    "two_rigs_killed": two_rigs_killed,
    "wifi": wifi,
    "clock_offset": clock_offset,
    "camera_faults": camera_faults,
}


def match_config(scenario: str = "court-8m", trials: int = DEFAULT_TRIALS, seed: int = 0, **kw: Any) -> MatchConfig:
    """The match every fault scenario and its clean run share: rendered images (real rig nodes)."""
    return MatchConfig(scenario=scenario, trials=trials, seed=seed, vision="images", resolution="HD", **kw)


def run_harness_scenarios(cfg: MatchConfig, only: list[str] | None = None,
                          progress: Callable[[str], None] | None = None,
                          done: Callable[[FaultResult], None] | None = None) -> tuple[Clean, list[FaultResult]]:
    """The clean run, then each scenario on the same match (``done`` gets each result as it comes)."""
    names = only or list(SCENARIOS)
    unknown = [n for n in names if n not in SCENARIOS]
    if unknown:
        raise ValueError(f"unknown fault scenario(s) {unknown}; known: {list(SCENARIOS)}")
    if progress:
        progress("clean run")
    clean = run_clean(cfg)
    if progress:
        progress(f"clean: {100 * clean.success_rate:.0f}% success over {clean.trials} trials"
                 + (f"; {len(clean.unsafe)} unsafe events" if clean.unsafe else ""))
    out = []
    for n in names:
        if progress:
            progress(n)
        r = SCENARIOS[n](cfg, clean)
        if done:
            done(r)
        out.append(r)
    return clean, out
