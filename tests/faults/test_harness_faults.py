"""Fault injection in the deterministic harness (esther_stack.faults) and what detects the faults.

The match scenarios run on a few trials with short gaps (the full 30-trial figures come from
``esther bench faults``): their detection, report and safety parts are asserted strictly; their
success rates only loosely, three trials being too few to tell 5 points apart.
"""

from __future__ import annotations

import functools
import json
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from esther_fusion.dynamics import BallModel, deriv
from esther_fusion.node import FusionNode
from esther_fusion.rigwatch import RigWatch, RigWatchConfig
from esther_shared import schemas as s
from esther_shared.keys import Keys
from esther_stack import faults
from esther_stack.harness import Harness

K = Keys()
RIGS = [f"r{i}" for i in range(6)]


def short_match(trials: int = 2) -> faults.MatchConfig:
    """Few trials, services up after 2 s, 2 s between balls: ~11 s of court time a 2-trial run."""
    return faults.match_config(trials=trials, seed=0, first_launch_s=2.0, gap_s=2.0)


# ------------------------------------------------------------------------------------------------
# The rig watch (pure) and the fusion node's reports


def test_rig_watch_reports_missing_and_failing_rigs() -> None:
    w = RigWatch(RigWatchConfig(silent_s=3.0))
    for r in ("rig1", "rig2", "rig3"):
        w.on_alive(r, True, 0.0)
        w.on_health(r, 0.0, "")
    assert w.status(1.0) == (False, "rigs 3/3")
    w.on_alive("rig1", False, 1.5)  # its process died: the token goes
    w.on_health("rig2", 1.5, "camera: frozen for 25 frames")
    w.on_health("rig3", 1.5, "")
    degraded, text = w.status(2.0)
    assert degraded and text == "rigs 2/3; rig1 missing; rig2 error: camera: frozen for 25 frames"
    w.on_health("rig2", 4.0, "")
    assert w.missing(4.4) == ["rig1"]
    assert w.missing(4.6) == ["rig1", "rig3"]  # token still there, but silent for 3.1 s (its Wi-Fi)
    w.on_alive("rig1", True, 5.0)
    w.on_health("rig1", 5.0, "")
    w.on_health("rig3", 5.0, "")
    assert w.status(5.0) == (False, "rigs 3/3")


def _truth(p0: tuple[float, float, float], v0: tuple[float, float, float], t0: float, duration: float,
           model: BallModel) -> tuple[np.ndarray, np.ndarray]:
    """The fusion's own ball model integrated (RK4, 1 ms): times and states."""
    x = np.array([*p0, *v0, 0.0, 0.0, 0.0])
    dt = 1e-3
    ts, xs = [t0], [x.copy()]
    for k in range(round(duration / dt)):
        k1 = deriv(x, model)
        k2 = deriv(x + 0.5 * dt * k1, model)
        k3 = deriv(x + 0.5 * dt * k2, model)
        k4 = deriv(x + dt * k3, model)
        x = x + dt / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)
        ts.append(t0 + (k + 1) * dt)
        xs.append(x.copy())
    return np.array(ts), np.array(xs)


def test_fusion_finds_and_compensates_a_rig_clock_20_ms_ahead() -> None:
    """Six rigs at 25 Hz see four flights; r3 stamps every fix 20 ms late (its clock ahead)."""
    h = Harness(seed=4)
    node = h.add(FusionNode)
    bus = h.bus("rigs")
    pubs = {r: bus.publisher(K.detection(r)) for r in RIGS}
    health: list[s.Health] = []
    bus.subscribe(K.health("fusion", "0"), lambda m, k: health.append(m))
    rng = np.random.default_rng(5)
    model = node.fusion.model
    cov = ((4e-4, 0.0, 0.0), (0.0, 4e-4, 0.0), (0.0, 0.0, 4e-4))
    seq = dict.fromkeys(RIGS, 0)
    offsets = {r: float(rng.normal(0.0, 0.002)) for r in RIGS}  # chrony's few ms
    offsets["r3"] += 0.020
    t_start = 1.0
    for flight in range(4):
        ts, xs = _truth((11.0, float(rng.uniform(-1, 1)), 1.2), (-16.0, float(rng.uniform(-1, 1)), 3.0),
                        t_start, 0.9, model)
        for r in RIGS:
            for tc in np.arange(t_start + rng.uniform(0, 0.04), ts[-1], 0.04):
                p = np.array([np.interp(tc, ts, xs[:, i]) for i in range(3)]) + rng.normal(0, 0.02, 3)
                seq[r] += 1
                msg = s.BallDetection(rig_id=r, seq=seq[r], stamp=float(tc + offsets[r]), position=tuple(p),
                                      covariance=cov)
                h.scheduler.call_at(float(tc) + rng.uniform(0.04, 0.1), functools.partial(pubs[r].put, msg))
        t_start += 3.0 + flight * 0.1
    h.run_until(t_start)
    h.stop()
    others = np.median([offsets[r] for r in RIGS if r != "r3"])
    est = node.watch.rigs["r3"].offset_s
    assert est == pytest.approx(offsets["r3"] - others, abs=0.004)
    assert all(node.watch.rigs[r].offset_s == 0.0 for r in RIGS if r != "r3")  # no false alarm
    reported = [m for m in health if "r3 clock" in m.summary]
    assert reported and reported[0].level == s.HealthLevel.DEGRADED
    assert "compensated" in reported[-1].summary


def test_fusion_reports_a_lost_rig_at_once_on_its_health_key() -> None:
    h = Harness(seed=6)
    h.add(FusionNode)
    bus = h.bus("rig7")
    health: list[tuple[float, s.Health]] = []
    h.bus("observer").subscribe(K.health("fusion", "0"), lambda m, k: health.append((h.now, m)))
    token = bus.declare_alive(K.alive("camera_rig", "rig7"))
    rig_health = bus.publisher(K.health("camera_rig", "rig7"))
    h.scheduler.call_every(1.0, lambda: rig_health.put(
        s.Health(stamp=h.now, service="camera_rig", instance="rig7", level=s.HealthLevel.OK)))
    h.run_until(2.3)
    token.undeclare()
    h.run_until(2.8)
    h.stop()
    lost = [t for t, m in health if "rig7 missing" in m.summary]
    assert lost and lost[0] - 2.3 < 0.3  # published when noticed, not at the next once-a-second report


# ------------------------------------------------------------------------------------------------
# The match scenarios (rendered images, real rig nodes)


@pytest.mark.slow
def test_rig_killed_and_restarted_is_reported_and_fused_again() -> None:
    # Killed after the first outcome, back 1 s later: the second ball is the one it must see again.
    r = faults.rig_restart(short_match(2), None, rig="rig2", restart_after_s=1.0)
    assert r.trials == 2
    assert r.detect_s is not None and r.detect_s < 0.5  # its liveliness token went with it
    assert r.recover_s is not None  # back in the fusion's health and its detections delivered
    assert r.passed, r.notes
    assert r.success_rate is not None and r.success_rate >= 0.5  # loose: two trials


@pytest.mark.slow
def test_frozen_and_unplugged_cameras_are_reported_without_phantom_detections() -> None:
    # From the first outcome to the second (the last), then 4 s to see both cameras back.
    r = faults.camera_faults(short_match(2), None, frozen="rig1", unplugged="rig2", tail_s=4.0)
    assert "0 detections from them during the fault" in r.notes
    assert r.detect_s is not None and r.detect_s <= 1.1  # the next once-a-second health of each rig
    assert r.recover_s is not None
    assert r.passed, r.notes


@pytest.mark.slow
def test_wifi_emulation_drops_and_reorders_and_the_match_goes_on() -> None:
    r = faults.wifi(short_match(1), None)
    assert r.trials == 1 and r.passed, r.notes
    dropped, sent = (int(x) for x in r.notes.split("; ")[1].split()[0].split("/"))
    assert sent > 300 and 0.02 < dropped / sent < 0.09  # 5% of a few hundred: 2-9% with high odds
    assert int(r.notes.split("; ")[1].split(", ")[1].split()[0]) > 0  # some overtaken: reordering


# ------------------------------------------------------------------------------------------------
# The command


def test_bench_faults_prints_the_table_and_writes_the_report(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """The command's plumbing, with the runs replaced (each run is a match: minutes)."""
    from esther_stack.cli import app
    from esther_stack.commands import faults as cmd

    seen: list[tuple[str, int, int]] = []

    def fake_runs(cfg: faults.MatchConfig, only: list[str] | None, progress: object,
                  done: object) -> tuple[faults.Clean, list[faults.FaultResult]]:
        seen.append((cfg.scenario, cfg.trials, cfg.seed))
        res = faults.FaultResult(name=(only or ["wifi"])[0], description="d", trials=cfg.trials, success_rate=0.9,
                                 clean_success_rate=0.93, detect_s=0.25, stop_s=None, recover_s=1.5, passed=True,
                                 criteria="c")
        return faults.Clean(0.93, cfg.trials, {}, 1.0), [res]

    monkeypatch.setattr(faults, "run_harness_scenarios", fake_runs)
    monkeypatch.setattr(cmd, "live_results", lambda trials, seed: ([], "live scenarios skipped: none yet"))
    out = tmp_path / "f.json"
    r = CliRunner().invoke(app, ["bench", "faults", "--trials", "4", "--seed", "2", "--only", "rig_restart",
                                 "--json", str(out)])
    assert r.exit_code == 0, r.output
    assert seen == [("court-8m", 4, 2)]
    assert "rig_restart" in r.output and "90%" in r.output and "0.25 s" in r.output and "1.50 s" in r.output
    rep = faults.FaultReport.model_validate(json.loads(out.read_text()))
    assert rep.seed == 2 and rep.scenario == "court-8m" and rep.results[0].name == "rig_restart"
    bad = CliRunner().invoke(app, ["bench", "faults", "--only", "nope"])
    assert bad.exit_code == 2 and "unknown scenario" in bad.output


def test_live_results_come_from_run_live_when_the_module_has_it(monkeypatch: pytest.MonkeyPatch) -> None:
    import types

    from esther_stack.commands import faults as cmd

    res = faults.FaultResult(name="router", description="d", trials=2, success_rate=None, clean_success_rate=None,
                             detect_s=None, stop_s=0.2, recover_s=3.0, passed=True, criteria="c")
    calls: list[tuple[int, int]] = []
    live = types.ModuleType("esther_stack.faults_live")

    def run_live(trials: int, seed: int) -> list[faults.FaultResult]:
        calls.append((trials, seed))
        return [res]

    live.run_live = run_live  # type: ignore[attr-defined]
    monkeypatch.setitem(__import__("sys").modules, "esther_stack.faults_live", live)
    assert cmd.live_results(2, 7) == ([res], "") and calls == [(2, 7)]
    monkeypatch.setitem(__import__("sys").modules, "esther_stack.faults_live", types.ModuleType("x"))
    got, why = cmd.live_results(2, 7)
    assert got == [] and "no run_live" in why
