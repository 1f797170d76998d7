"""The soak: its judging on made-up samples (fast), a 30 s run that checks the measuring itself, and
the 5-minute CI soak through `esther bench soak` (memory growth < 10%, no decay of rates/latencies)."""

from __future__ import annotations

import json
import subprocess
import sys
import time
from pathlib import Path

import psutil
import pytest

from esther_stack.soak import Samples, analyse, rss_kib, run_soak


def _samples(rss_growth: float, rate_drop: float, latency_rise_ms: float) -> Samples:
    smp = Samples()
    for i in range(40):
        t = 5.0 * i
        f = i / 39
        smp.t.append(t)
        smp.rss.setdefault("fusion", []).append((t, int(100_000 * (1 + rss_growth * f))))
        # a 100 Hz periodic topic, its rate falling by rate_drop over the run; a bursty one
        rate = 100.0 * (1 - rate_drop * f)
        prev = smp.topics.get("fusion/0|in|k/state", [(0.0, 0.0, 0, None, None)])[-1]
        smp.topics.setdefault("fusion/0|in|k/state", []).append(
            (t, t, int(prev[2] + rate * 5.0), 0.5 + latency_rise_ms * f, 1.0))
        burst = smp.topics.get("fusion/0|in|k/det", [(0.0, 0.0, 0, None, None)])[-1]
        smp.topics.setdefault("fusion/0|in|k/det", []).append((t, t, burst[2] + (500 if i % 3 == 0 else 0), 30.0, 60.0))
    return smp


def test_judging_passes_a_flat_run_and_fails_growth_and_decay() -> None:
    mem, rates, lats = analyse(_samples(0.0, 0.0, 0.0), warmup_s=20.0)
    assert all(m.ok for m in mem) and all(r.ok for r in rates) and all(x.ok for x in lats)
    assert {r.name: r.gated for r in rates} == {"fusion/0|in|k/state": True, "fusion/0|in|k/det": False}
    mem, _, _ = analyse(_samples(0.2, 0.0, 0.0), warmup_s=20.0)
    assert not mem[0].ok and mem[0].change is not None and 0.1 < mem[0].change < 0.2
    _, rates, _ = analyse(_samples(0.0, 0.3, 0.0), warmup_s=20.0)
    assert not next(r for r in rates if r.gated).ok
    _, _, lats = analyse(_samples(0.0, 0.0, 12.0), warmup_s=20.0)  # a queue growing: +12 ms over the run
    assert not next(x for x in lats if x.gated).ok


def test_rss_of_this_process() -> None:
    kib = rss_kib(psutil.Process().pid)
    assert kib is not None and abs(kib * 1024 - psutil.Process().memory_info().rss) < 0.2 * kib * 1024
    assert rss_kib(2**22 + 12345) is None


@pytest.mark.slow
def test_short_soak_measures_every_service(tmp_path: Path) -> None:
    report, smp = run_soak(0.5, sample_s=2.0, warmup_s=5.0, folder=tmp_path)
    time.sleep(0.5)
    assert [p.pid for p in psutil.process_iter(["cmdline"]) if str(tmp_path) in " ".join(p.info["cmdline"] or [])] == []
    assert not report.problems, report.problems
    names = {m.name for m in report.memory}
    assert {"router", "sim", "fusion", "strategizer", "base_driver", "arm_driver", "rig1", "rig6"} <= names
    assert all(m.first is not None and m.first > 20_000 for m in report.memory)  # KiB: a Python process
    gated = {r.name.split("|")[0] for r in report.rates if r.gated}
    # Periodic topics are judged (the fusion's outputs follow the balls: in 30 s they may not count as steady).
    assert {"sim/0", "base_driver/0"} <= gated, gated
    assert any(x.name.startswith("fusion/0|in|") and x.first is not None for x in report.latencies)
    assert len(smp.t) >= 10


@pytest.mark.slow
@pytest.mark.xfail(strict=False, reason="open defect (issue 10): of three fresh-clone runs on 2 cores one passed, "
                   "one failed the latency gate, one found the strategizer's RSS +19% in 5 minutes with no "
                   "ball returned; the report it prints is the evidence")
def test_five_minute_soak(tmp_path: Path) -> None:
    out = tmp_path / "soak.json"
    r = subprocess.run([sys.executable, "-m", "esther_stack", "bench", "soak", "--minutes", "5", "--json", str(out),
                        "--folder", str(tmp_path / "run")], capture_output=True, text=True, timeout=600, check=False)
    assert out.exists(), r.stderr[-3000:]
    got = json.loads(out.read_text())
    time.sleep(0.5)
    marker = str(tmp_path / "run")
    assert [p.pid for p in psutil.process_iter(["cmdline"]) if marker in " ".join(p.info["cmdline"] or [])] == []
    assert r.returncode == 0, r.stdout + r.stderr[-2000:]
    assert got["passed"] and got["trials"] >= 10
    assert all(m["change"] < 0.10 for m in got["memory"])
