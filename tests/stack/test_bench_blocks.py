"""The Table I benchmark's blocks: run apart, side by side, they make up the run of one seed."""

from __future__ import annotations

import subprocess
import sys
import time
from pathlib import Path

import psutil
import pytest

from esther_stack import match
from esther_stack.match import MatchConfig, run_blocks


@pytest.mark.slow
def test_blocks_side_by_side_give_the_figures_of_one_process(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(match, "BLOCK_TRIALS", 1)
    cfg = MatchConfig(trials=2, seed=3, vision="model", with_lidar=False, first_launch_s=1.0)
    seen: list[int] = []
    apart = run_blocks(cfg, jobs=2, progress=lambda n, total: seen.append(n))
    alone = run_blocks(cfg, jobs=1)
    assert apart.blocks == 2 and apart.jobs == 2 and alone.jobs == 1
    assert sorted(apart.log.trials) == [1, 2] and seen[-1] == 2
    for n in (1, 2):
        a, b = apart.log.trials[n], alone.log.trials[n]
        assert a.outcome in ("success", "hit_unsuccessful", "miss")
        assert (a.outcome, a.launch_velocity, a.cross_point) == (b.outcome, b.launch_velocity, b.cross_point)


@pytest.mark.slow
def test_a_killed_benchmark_leaves_no_worker_running(tmp_path: Path) -> None:
    """SIGKILL, so that nothing of the parent's own runs: its workers notice and end."""
    proc = subprocess.Popen(
        [sys.executable, "-m", "esther_stack", "bench", "table1", "--scenario", "court-8m", "--trials", "100",
         "--seed", "0", "--vision", "model", "--jobs", "2", "--json", str(tmp_path / "t1.json")],
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        parent = psutil.Process(proc.pid)
        workers: list[psutil.Process] = []
        deadline = time.monotonic() + 120
        while len(workers) < 2 and time.monotonic() < deadline and proc.poll() is None:
            time.sleep(0.2)
            workers = [c for c in parent.children() if "spawn_main" in " ".join(c.cmdline())]
        assert len(workers) == 2, "the benchmark did not start its two workers"
        time.sleep(1.0)  # into their blocks
    finally:
        proc.kill()
        proc.wait()
    _, alive = psutil.wait_procs(workers, timeout=10)
    for w in alive:
        w.kill()
    assert not alive, f"{len(alive)} workers outlived the benchmark"
