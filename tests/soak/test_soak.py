"""The soak: its judging on made-up samples (fast), a 30 s run that checks the measuring itself, and
the 5-minute CI soak through `esther bench soak` (memory growth < 10%, no decay of rates/latencies)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from multiprocessing import shared_memory
from pathlib import Path

import numpy as np
import psutil
import pytest

from esther_stack.soak import (
    ALL,
    HOST,
    OTHERS,
    SOAK,
    Samples,
    SoakReport,
    analyse,
    analyse_cost,
    analyse_cpu,
    analyse_probe,
    analyse_shared,
    cpu_s,
    host_cpu_s,
    judge,
    memory_kib,
    probe_cpu_ms,
    report_json,
    rss_kib,
    sample_process,
    samples_from_json,
    success_by_quarter,
    summary_lines,
)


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


def test_latency_noise_is_not_a_decay_but_a_growing_queue_is() -> None:
    """Per-sample p50 latencies as a saturated two-core machine gave them (7-120 ms, the quarters'
    medians 27 -> 41 ms with nothing growing): within chance. A queue growing 1 ms a sample is not."""
    rng = np.random.default_rng(3)

    def run(growth_ms: float) -> bool:
        smp = _samples(0.0, 0.0, 0.0)
        series = smp.topics["fusion/0|in|k/state"]
        for i, (t, up, n, _, p99) in enumerate(series):
            noisy = float(rng.choice([10.0, 20.0, 30.0, 60.0, 90.0])) + growth_ms * i
            series[i] = (t, up, n, noisy, p99)
        _, _, lats = analyse(smp, warmup_s=20.0)
        return next(x for x in lats if x.gated).ok

    assert sum(run(0.0) for _ in range(20)) >= 19
    assert not any(run(4.0) for _ in range(5))


def _costs(slowdown: float, own_growth: float) -> Samples:
    """Three services at 100 Hz whose CPU per message is 0.3 ms, times the machine's slowdown (all of
    them) and the fusion's own growth, both a step halfway, as the machine's was."""
    smp = Samples()
    cpu = {"fusion": 0.0, "sim": 0.0, "rig1": 0.0}
    for i in range(40):
        t = 5.0 * i
        f = 1.0 if i >= 20 else 0.0
        smp.t.append(t)
        for proc in list(cpu):
            cpu[proc] += 500 * 0.3e-3 * (1 + (slowdown - 1) * f) * (1 + (own_growth * f if proc == "fusion" else 0))
            smp.cpu.setdefault(proc, []).append((t, cpu[proc]))
        for svc in ("fusion/0", "sim/0", "camera_rig/rig1"):
            smp.topics.setdefault(f"{svc}|in|k/det", []).append((t, t, 500 * i, 1.0, 2.0))
    return smp


def test_the_machine_is_what_moves_every_service_s_cost_per_message() -> None:
    machine, cost = analyse_cost(_costs(1.0, 0.0), warmup_s=20.0)
    assert machine is not None and abs(machine.change or 0.0) < 0.01
    assert sorted(c.name for c in cost) == ["fusion", "rig1", "sim"]
    assert all(c.first == pytest.approx(300.0) for c in cost)  # us per message
    machine, cost = analyse_cost(_costs(1.6, 0.0), warmup_s=20.0)  # the machine slows: every cost with it
    assert machine is not None and machine.change == pytest.approx(0.6, abs=0.05)
    machine, cost = analyse_cost(_costs(1.0, 0.5), warmup_s=20.0)  # one service's own work per message grows
    assert machine is not None and abs(machine.change or 0.0) < 0.01
    assert next(c for c in cost if c.name == "fusion").change == pytest.approx(0.5, abs=0.05)


def test_the_probe_is_reported_and_the_services_cost_is_the_gate() -> None:
    """A topic decaying 30% while every service's cost per message holds is a decay, whatever the
    probe read (it moved +30% in a run whose services' cost moved +2%): the probe is reported."""
    def run(probe_slowdown: float) -> SoakReport:
        smp = _samples(0.0, 0.3, 0.0)
        # the fusion's CPU follows its messages: 0.3 ms each, its cost per message flat
        counts = [sum(series[i][2] for series in smp.topics.values()) for i in range(len(smp.t))]
        smp.cpu = {"fusion": [(t, 0.3e-3 * n) for t, n in zip(smp.t, counts, strict=True)]}
        smp.probe = [(t, 2.5 * (probe_slowdown if i >= 20 else 1.0)) for i, t in enumerate(smp.t)]
        return judge(smp, minutes=200 / 60, warmup_s=20.0, sample_s=5.0, trials=3, success_rate=1.0, problems=[])

    held = run(1.0)
    assert held.probe is not None and held.probe.change == pytest.approx(0.0)
    assert held.machine_held and not held.passed
    moved = run(1.3)
    assert moved.probe is not None and moved.probe.change == pytest.approx(0.3)
    assert moved.machine_held and not moved.passed
    assert any("probe's CPU 2.50 -> 3.25 ms +30.0% (reported)" in line for line in summary_lines(moved))
    assert analyse_probe(Samples(), warmup_s=0.0) is None


def test_the_probe_measures_its_own_thread_s_cpu() -> None:
    """The probe's work costs the same CPU whether or not another thread keeps the GIL busy beside it."""
    import threading

    quiet = float(np.median([probe_cpu_ms() for _ in range(5)]))
    assert 0.05 < quiet < 200.0
    stop = threading.Event()

    def spin() -> None:
        while not stop.is_set():
            sum(range(1000))

    th = threading.Thread(target=spin, daemon=True)
    th.start()
    try:
        busy = float(np.median([probe_cpu_ms() for _ in range(5)]))
    finally:
        stop.set()
        th.join()
    assert busy < 3.0 * quiet  # the spinning thread's CPU is not counted in the probe's


def test_success_by_quarter_of_the_trials_is_reported_not_judged() -> None:
    """A match that plays worse as it goes on shows it (the live soaks: 75-82% over their first 40
    balls, 63% over 329): each quarter of the trials, in trial order; the run still passes."""
    outcomes = [(n, "success" if n <= 10 or n % 2 else "miss") for n in range(20, 0, -1)]
    assert success_by_quarter(outcomes) == [1.0, 1.0, 0.6, 0.4]
    assert success_by_quarter(outcomes[:3]) == []
    smp = _samples(0.0, 0.0, 0.0)
    smp.outcomes = outcomes
    r = judge(smp, minutes=200 / 60, warmup_s=20.0, sample_s=5.0, trials=20, success_rate=0.75, problems=[])
    assert r.passed and r.success_by_quarter == [1.0, 1.0, 0.6, 0.4]
    assert "(by quarter of the trials: 100% 100% 60% 40%)" in summary_lines(r)[0]
    again = samples_from_json(json.loads(json.dumps(report_json(r, smp))))
    assert again.outcomes == sorted(outcomes, reverse=True)


def test_rss_of_this_process() -> None:
    kib = rss_kib(psutil.Process().pid)
    assert kib is not None and abs(kib * 1024 - psutil.Process().memory_info().rss) < 0.2 * kib * 1024
    assert rss_kib(2**22 + 12345) is None


def test_a_shared_memory_segment_mapped_is_no_growth() -> None:
    """The base driver's +21% in the hour (issue 10): one 16 MiB zenoh pool in /dev/shm (plus its 1.25 MiB
    of metadata) mapped when a new sender's first large message arrived, 17-18 minutes in. Shared memory
    is reported, not judged: the same segment mapped here moves the judged figure by little."""
    smp = Samples()
    pid = os.getpid()
    for i in range(8):
        smp.t.append(float(i))
        sample_process(smp, "base_driver", pid, float(i))
    before = memory_kib(pid)
    vm_before = rss_kib(pid)
    shm = shared_memory.SharedMemory(create=True, size=16 << 20)
    try:
        assert shm.buf is not None
        pages = np.frombuffer(shm.buf, dtype=np.uint8)
        pages[::4096] = 1  # every page resident, as zenoh's pools are
        for i in range(8, 16):
            smp.t.append(float(i))
            sample_process(smp, "base_driver", pid, float(i))
        after = memory_kib(pid)
        vm_after = rss_kib(pid)
        del pages
    finally:
        shm.close()
        shm.unlink()
    assert before is not None and after is not None and vm_before is not None and vm_after is not None
    assert vm_after - vm_before >= 15 << 10  # VmRSS (the judged figure before): +16 MiB
    assert after[1] - before[1] >= 15 << 10  # all of it shared memory
    assert abs(after[0] - before[0]) < 2 << 10
    mem, _, _ = analyse(smp, warmup_s=0.0)
    assert [(m.name, m.gated, m.ok) for m in mem] == [("base_driver", True, True)], mem
    assert mem[0].change is not None and abs(mem[0].change) < 0.05
    shared = analyse_shared(smp, warmup_s=0.0)
    assert shared[0].first is not None and shared[0].last is not None
    assert shared[0].last - shared[0].first >= 15 << 10 and not shared[0].gated


def test_cpu_time_of_this_process_and_the_host() -> None:
    t0 = time.process_time()
    c0 = cpu_s(os.getpid())
    h0 = host_cpu_s()
    while time.process_time() - t0 < 0.3:  # burn 0.3 s of CPU
        pass
    c1 = cpu_s(os.getpid())
    h1 = host_cpu_s()
    assert c0 is not None and c1 is not None and h0 is not None and h1 is not None
    assert 0.2 < c1 - c0 < 1.0  # clock ticks: 10 ms
    busy0, total0 = h0
    busy1, total1 = h1
    assert 0.2 < busy1 - busy0 <= total1 - total0 + 1e-6 and busy1 <= total1  # a host all busy: equal
    assert cpu_s(2**22 + 12345) is None


def test_cpu_shares_first_and_last_quarter() -> None:
    """A service whose demand doubles, a flat one, the soak's parent, and a host whose others take a core."""
    smp = Samples()
    used = {"base_driver": 0.0, "sim": 0.0, SOAK: 0.0}
    busy = 0.0
    for i in range(41):
        t = 5.0 * i
        smp.t.append(t)
        for name, c in used.items():
            smp.cpu.setdefault(name, []).append((t, c))
        smp.host.append((t, busy, 2 * t))
        late = t >= 100.0
        share = {"base_driver": 0.4 if late else 0.2, "sim": 0.3, SOAK: 0.1}
        for name in used:
            used[name] += 5.0 * share[name]
        busy += 5.0 * (sum(share.values()) + (1.0 if late else 0.0))
    # sim restarted after sample 35: its count starts again (that interval, 1.5 s of 15 s, is lost)
    smp.cpu["sim"][36:] = [(t, c - 50.0) for t, c in smp.cpu["sim"][36:]]
    got = {c.name: (c.first, c.last) for c in analyse_cpu(smp, warmup_s=0.0)}
    assert set(got) == {"base_driver", "sim", SOAK, ALL, OTHERS, HOST}

    def near(name: str, first: float, last: float) -> bool:
        f, la = got[name]
        return f is not None and la is not None and abs(f - first) < 1.0 and abs(la - last) < 1.0

    assert near("base_driver", 20.0, 40.0) and near("sim", 30.0, 27.0) and near(SOAK, 10.0, 10.0)
    assert near(ALL, 60.0, 77.0) and near(OTHERS, 0.0, 103.0) and near(HOST, 60.0, 180.0)
    assert all(not c.gated and c.ok for c in analyse_cpu(smp, warmup_s=0.0))
    # the parent's RSS is reported, not judged: its trial log grows with the trials
    for i, t in enumerate(smp.t):
        smp.rss.setdefault(SOAK, []).append((t, 100_000 + 5_000 * i))
    mem, _, _ = analyse(smp, warmup_s=0.0)
    assert [(m.name, m.gated, m.ok) for m in mem] == [(SOAK, False, True)]


def _measures_every_service(report: SoakReport, smp: Samples) -> None:
    names = {m.name for m in report.memory}
    assert {"router", "sim", "fusion", "strategizer", "base_driver", "arm_driver", "rig1", "rig6"} <= names
    assert SOAK in names
    assert all(m.first is not None and m.first > 20_000 for m in report.memory)  # KiB: a Python process
    cpu = {c.name: c for c in report.cpu}
    assert names | {ALL, OTHERS, HOST} <= set(cpu), set(cpu)
    assert all(c.first is not None and c.first > 0.0 for n, c in cpu.items() if n not in (OTHERS, "router"))
    assert any(line.strip().startswith(HOST) for line in summary_lines(report))
    gated = {r.name.split("|")[0] for r in report.rates if r.gated}
    assert {"sim/0", "base_driver/0"} <= gated, gated
    assert any(x.name.startswith("fusion/0|in|") and x.first is not None for x in report.latencies)
    assert len(smp.t) >= 10


# Marked soak: ./dev test runs it after the suite, alone on the machine (it judges rates), as CI does.
@pytest.mark.slow
@pytest.mark.soak
def test_five_minute_soak(tmp_path: Path) -> None:
    """`esther bench soak --minutes 5`: every service measured, no process left, and the run passes."""
    out = tmp_path / "soak.json"
    r = subprocess.run([sys.executable, "-m", "esther_stack", "bench", "soak", "--minutes", "5", "--json", str(out),
                        "--folder", str(tmp_path / "run")], capture_output=True, text=True, timeout=600, check=False)
    assert out.exists(), r.stderr[-3000:]
    got = json.loads(out.read_text())
    time.sleep(0.5)
    marker = str(tmp_path / "run")
    assert [p.pid for p in psutil.process_iter(["cmdline"]) if marker in " ".join(p.info["cmdline"] or [])] == []
    report = SoakReport.model_validate({k: v for k, v in got.items() if k in SoakReport.model_fields})
    _measures_every_service(report, samples_from_json(got))
    assert r.returncode == 0, r.stdout + r.stderr[-2000:]
    assert got["passed"] and got["trials"] >= 10
    assert all(m["change"] < 0.10 for m in got["memory"])


def test_a_saved_run_is_judged_again_by_the_cli(tmp_path: Path) -> None:
    """`esther bench soak --judge FILE`: a run's samples, judged by this code's criteria."""
    from typer.testing import CliRunner

    import esther_stack.commands  # noqa: F401 - registers the bench commands
    from esther_stack.cli import app

    for growth, code in ((0.0, 0), (0.3, 1)):
        smp = _samples(growth, 0.0, 0.0)
        smp.cpu = _costs(1.0, 0.0).cpu
        smp.probe = [(t, 2.5) for t in smp.t]
        report = judge(smp, minutes=200 / 60, warmup_s=20.0, sample_s=5.0, trials=3, success_rate=1.0, problems=[])
        saved = tmp_path / f"soak{code}.json"
        saved.write_text(json.dumps(report_json(report, smp)))
        again = judge(samples_from_json(json.loads(saved.read_text())), minutes=200 / 60, warmup_s=20.0,
                      sample_s=5.0, trials=3, success_rate=1.0, problems=[])
        assert again.model_dump() == report.model_dump()
        r = CliRunner().invoke(app, ["bench", "soak", "--judge", str(saved)])
        assert r.exit_code == code, r.output
        assert ("PASS" if code == 0 else "FAIL") in r.output
    (tmp_path / "bad.json").write_text("{}")
    r = CliRunner().invoke(app, ["bench", "soak", "--judge", str(tmp_path / "bad.json")])
    assert r.exit_code == 2 and "not a soak's --json file" in r.output
