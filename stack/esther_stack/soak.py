"""The soak: the live match (every service its own process over zenoh) fed balls for M minutes while
every service's memory and its statistics are sampled; memory growth and rate/latency trends judged.

- memory: each process's resident memory less its shared memory (VmRSS - RssShmem, ``/proc/<pid>/status``)
  every ``sample_s``, the soak's own process ("soak": its observer, trial log and sampler) included; the
  shared memory (zenoh's pools in /dev/shm, mapped once per sender: see :func:`memory_kib`) is reported;
- CPU: each process's utime + stime (``/proc/<pid>/stat``) and the host's busy time (``/proc/stat``)
  at the same samples: each one's share (% of one core) in the first and the last quarter, and the
  rest of the host's ("others": every process outside the soak). Reported, not judged: it says
  whether a decay is a process's own demand growing or the machine's others taking the cores;
- rates: each topic's message count from the services' statistics topics, as count/uptime between
  samples (exact, unlike a one-second window); latencies: each input's p50/p99 of its last window;
- the machine's speed, two ways: each service's CPU per message (its statistics' counts, in and out)
  and their median over the services, the work being the same all along (judged); and a probe of
  fixed pure-Python work run by the soak at every sample, its thread's CPU time (``time.thread_time``,
  exact, not charged by the tick), the mean of ten runs (reported only: see :func:`probe_cpu_ms`).

After the warm-up, the first and the last quarter of the samples are compared: memory must grow by
less than ``max_growth`` (10%) in every service. Unless the machine slowed (the services' median CPU
per message up by more than 15%: in one 5-minute run every process took 1.5-2.5 times the CPU per
message from one minute to the next, the rigs' whose work per frame is fixed included), every
steady topic (periodic: its rate varies by less than 25% between samples of the first quarter;
ball-driven topics come in bursts and are only reported) must keep at least 90% of its rate, and its
latency (the median over the quarter of each sample's p50) may rise by at most ``latency_rise`` (25%)
plus ``latency_slack_ms`` (5 ms), unless the change is within chance (one-sided Mann-Whitney over the
quarters' samples, p >= 0.01). On two cores shared by twelve processes one sample's p50 ranges 7-120
ms and a quarter's median moved 27 -> 41 ms with nothing growing; a queue that grows moves every sample.
"""

from __future__ import annotations

import itertools
import math
import os
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from pydantic import BaseModel, Field
from scipy.stats import mannwhitneyu

from esther_stack.faults_live import LiveStack, _cfg


def _status_kib(pid: int, fields: tuple[str, ...]) -> dict[str, int] | None:
    try:
        with open(f"/proc/{pid}/status") as f:
            got = {k: int(v.split()[0]) for k, _, v in (line.partition(":") for line in f) if k in fields}
    except (OSError, ValueError, IndexError):
        return None
    return got if len(got) == len(fields) else None


def rss_kib(pid: int) -> int | None:
    """VmRSS of a process in KiB, or None if it is gone."""
    got = _status_kib(pid, ("VmRSS",))
    return None if got is None else got["VmRSS"]


def memory_kib(pid: int) -> tuple[int, int] | None:
    """(own, shared) resident KiB of a process: VmRSS less RssShmem, and RssShmem; None if it is gone.

    Shared memory is left out of the judged figure: zenoh (1.x) moves every message over 3 KiB through
    a 16 MiB pool in /dev/shm per sending session, and a process that receives from a new sender maps
    the sender's pool (16 MiB + 1.25 MiB of metadata, resident at once) whenever that first happens: a
    one-off step of ~17 MiB in VmRSS, counted again in every process that maps it, with nothing grown.
    """
    got = _status_kib(pid, ("VmRSS", "RssShmem"))
    return None if got is None else (got["VmRSS"] - got["RssShmem"], got["RssShmem"])


_TICK_S = 1.0 / os.sysconf("SC_CLK_TCK")


def cpu_s(pid: int) -> float | None:
    """CPU time (user + system, every thread) a process has used, in seconds; None if it is gone."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            stat = f.read()
        # after the command's ")" (which may hold spaces): state is field 3, utime 14, stime 15
        fields = stat[stat.rindex(")") + 2:].split()
        return (int(fields[11]) + int(fields[12])) * _TICK_S
    except (OSError, ValueError, IndexError):
        return None


def host_cpu_s() -> tuple[float, float] | None:
    """The host's (busy, elapsed) CPU seconds summed over its cores since boot (``/proc/stat``)."""
    try:
        with open("/proc/stat") as f:
            head = f.readline().split()
        v = [int(x) for x in head[1:9]]  # user nice system idle iowait irq softirq steal
    except (OSError, ValueError, IndexError):
        return None
    total = sum(v)
    return (total - v[3] - v[4]) * _TICK_S, total * _TICK_S


MACHINE_SLOWED = 0.15  # the median moved -2% and +4% in two 5-minute runs, -20% in the hour, +50% in a run that slowed
SOAK = "soak"  # the soak's own process (the parent of every service)
ALL = "all soak processes"
OTHERS = "others"  # the host's busy time minus every soak process's: what else runs on the machine
HOST = "host"
PROBE_RUNS = 10  # the probe's runs per sample (~25 ms of CPU every 5 s): their mean


def _probe_work(n: int = 20_000) -> int:
    """Fixed pure-Python work (1.2-2.9 ms here): integer arithmetic and a small dict, as a service's
    message handling is (the rigs' numpy work slowed 2-4% where the Python services' slowed 11-21%)."""
    acc = 0
    seen: dict[int, int] = {}
    for i in range(n):
        acc += i * i % 7
        seen[i & 255] = acc
    return acc


def probe_cpu_ms() -> float:
    """The CPU time (ms, this thread's) of the fixed work: the mean of ``PROBE_RUNS`` runs.

    The same work takes one of two CPU times here, 1.2-1.4 ms or 2.2-2.9 ms, on either core (pinned),
    in runs back to back (all slow: 2.3 ms) or 10 ms apart (half and half), beside a busy core (mostly
    fast: 1.35 ms) or beside the live match (fast 10-90% of the runs from one 2-second batch to the
    next): the hypervisor's cores run at two speeds. It is reported, not judged: in CI's failed run of
    2026-12-24 the Python services took 11-21% more CPU per message in the last quarter and the rigs
    (the median) 2-4%, which a probe was to tell; but in a 5-minute run here the probe read +30% while
    the services' median moved +2%, and in others -12% against -6.7%, -2% against -1.1%.
    """
    got = []
    for _ in range(PROBE_RUNS):
        c0 = time.thread_time()
        _probe_work()
        got.append(1e3 * (time.thread_time() - c0))
    return float(np.mean(got))


@dataclass
class Samples:
    t: list[float] = field(default_factory=list)  # seconds since the stack was up
    rss: dict[str, list[tuple[float, int]]] = field(default_factory=dict)  # service -> (t, KiB) own: less shmem
    shmem: dict[str, list[tuple[float, int]]] = field(default_factory=dict)  # service -> (t, KiB) RssShmem
    cpu: dict[str, list[tuple[float, float]]] = field(default_factory=dict)  # service -> (t, CPU seconds)
    host: list[tuple[float, float, float]] = field(default_factory=list)  # (t, busy CPU s, elapsed CPU s)
    # "service|direction|key" -> (t, uptime_s, count, latency_p50_ms, latency_p99_ms)
    topics: dict[str, list[tuple[float, float, int, float | None, float | None]]] = field(default_factory=dict)
    trials: list[tuple[float, int]] = field(default_factory=list)
    probe: list[tuple[float, float]] = field(default_factory=list)  # (t, the fixed work's CPU ms)
    outcomes: list[tuple[int, str]] = field(default_factory=list)  # (trial, outcome) of the trials done, in order


class Trend(BaseModel):
    name: str
    first: float | None
    last: float | None
    change: float | None = Field(description="last / first - 1")
    gated: bool
    ok: bool


class SoakReport(BaseModel):
    minutes: float
    warmup_s: float
    sample_s: float
    samples: int
    trials: int
    success_rate: float | None
    memory: list[Trend]
    shared_memory: list[Trend] = Field(default_factory=list, description="RssShmem KiB; not judged")
    cpu: list[Trend] = Field(default_factory=list, description="% of one core, first and last quarter; not judged")
    cores: int = Field(default=0, description="the host's CPU count")
    rates: list[Trend]
    latencies: list[Trend]
    machine: Trend | None = Field(default=None, description="the services' median CPU per message, last / first")
    probe: Trend | None = Field(default=None, description="the fixed work's mean CPU ms, first quarter and last; "
                                                          "reported")
    machine_held: bool = Field(default=True, description="not slowed by > 15%: rates and latencies judged")
    cost: list[Trend] = Field(default_factory=list, description="each service's CPU us per message; reported")
    success_by_quarter: list[float] = Field(default_factory=list, description="the success rate of each quarter of "
                                            "the trials done, in their order; reported (play, not resources)")
    problems: list[str]
    passed: bool
    criteria: str


def _quarters(ts: list[float], start: float) -> tuple[float, float, float] | None:
    """(start, end of the first quarter, start of the last quarter) of the judged span."""
    kept = [t for t in ts if t >= start]
    if len(kept) < 4:
        return None
    a, b = kept[0], kept[-1]
    q = (b - a) / 4.0
    return a, a + q, b - q


def _mean(v: list[float]) -> float | None:
    return float(np.mean(v)) if v else None


def _beyond_chance(low: list[float], high: list[float]) -> float:
    """p of ``high``'s samples being larger than ``low``'s by chance (one-sided Mann-Whitney); 0.0 with
    fewer than four samples on a side (too few to tell: the bound alone judges)."""
    if len(low) < 4 or len(high) < 4:
        return 0.0
    return float(mannwhitneyu(high, low, alternative="greater").pvalue)


def _median(v: list[float]) -> float | None:
    return float(np.median(v)) if v else None


def analyse(smp: Samples, warmup_s: float, *, max_growth: float = 0.10, min_rate_ratio: float = 0.90,
            latency_slack_ms: float = 5.0, latency_rise: float = 0.25,
            steady_cv: float = 0.25, p_trend: float = 0.01) -> tuple[list[Trend], list[Trend], list[Trend]]:
    """Memory, rate and latency trends: the last quarter after the warm-up against the first.

    A rate or a latency decays when its last quarter is beyond the bound (90% of the rate; +25% + 5 ms
    of latency) and its samples there are lower (rates) or higher (latencies) than the first quarter's
    beyond chance (a one-sided Mann-Whitney test, p < ``p_trend``): on two saturated cores one sample's
    p50 latency ranges 7-120 ms, and a quarter's median moves by half between quarters with nothing
    growing, while a queue that grows moves every sample.
    """
    span = _quarters(smp.t, warmup_s)
    memory: list[Trend] = []
    rates: list[Trend] = []
    lats: list[Trend] = []
    if span is None:
        return memory, rates, lats
    a, q1, q4 = span
    for name, series in sorted(smp.rss.items()):
        first = _mean([v for t, v in series if a <= t <= q1])
        last = _mean([v for t, v in series if t >= q4])
        ch = last / first - 1.0 if first and last is not None else None
        gated = name != SOAK  # the soak's own trial log grows with the trials: reported only
        memory.append(Trend(name=name, first=first, last=last, change=ch, gated=gated,
                            ok=not gated or (ch is not None and ch < max_growth)))
    for name, tseries in sorted(smp.topics.items()):
        pts = [(t, up, n) for t, up, n, _, _ in tseries if t >= a]

        def rate(lo: float, hi: float, pts: list[tuple[float, float, int]] = pts) -> tuple[float | None, list[float]]:
            w = [(up, n) for t, up, n in pts if lo <= t <= hi]
            if len(w) < 2 or w[-1][0] <= w[0][0] or w[-1][1] < w[0][1]:
                return None, []
            per = [(n1 - n0) / (u1 - u0) for (u0, n0), (u1, n1) in itertools.pairwise(w) if u1 > u0]
            return (w[-1][1] - w[0][1]) / (w[-1][0] - w[0][0]), per

        r1, per1 = rate(a, q1)
        r4, per4 = rate(q4, math.inf)
        steady = bool(r1 and r1 >= 1.0 and len(per1) >= 2 and np.std(per1) / np.mean(per1) < steady_cv)
        ch = r4 / r1 - 1.0 if r1 and r4 is not None else None
        rates.append(Trend(name=name, first=r1, last=r4, change=ch, gated=steady,
                           ok=not steady or (r4 is not None and r1 is not None and (
                               r4 >= min_rate_ratio * r1 or _beyond_chance(per4, per1) >= p_trend))))
        if name.split("|")[1] == "in":
            s1 = [p50 for t, _, _, p50, _ in tseries if a <= t <= q1 and p50 is not None]
            s4 = [p50 for t, _, _, p50, _ in tseries if t >= q4 and p50 is not None]
            l1, l4 = _median(s1), _median(s4)
            if l1 is not None:
                lch = l4 / l1 - 1.0 if l4 is not None and l1 > 0 else None
                lats.append(Trend(name=name, first=l1, last=l4, change=lch, gated=steady,
                                  ok=not steady or (l4 is not None and (
                                      l4 <= l1 * (1.0 + latency_rise) + latency_slack_ms
                                      or _beyond_chance(s1, s4) >= p_trend))))
    return memory, rates, lats


def analyse_shared(smp: Samples, warmup_s: float) -> list[Trend]:
    """Each process's shared memory (KiB), first quarter after the warm-up and last (reported only)."""
    span = _quarters(smp.t, warmup_s)
    if span is None:
        return []
    a, q1, q4 = span
    out = []
    for name, series in sorted(smp.shmem.items()):
        first = _mean([v for t, v in series if a <= t <= q1])
        last = _mean([v for t, v in series if t >= q4])
        ch = last / first - 1.0 if first and last is not None else None
        out.append(Trend(name=name, first=first, last=last, change=ch, gated=False, ok=True))
    return out


def _cpu_rate(series: list[tuple[float, float]], lo: float, hi: float) -> float | None:
    """CPU seconds per second over the samples in [lo, hi] (a restarted process's reset skipped)."""
    w = [(t, c) for t, c in series if lo <= t <= hi]
    if len(w) < 2 or w[-1][0] <= w[0][0]:
        return None
    used = sum(c1 - c0 for (_, c0), (_, c1) in itertools.pairwise(w) if c1 >= c0)
    return used / (w[-1][0] - w[0][0])


def analyse_cpu(smp: Samples, warmup_s: float) -> list[Trend]:
    """Each process's CPU (% of one core), every soak process's together, the others' and the host's:
    the first quarter after the warm-up and the last (reported only: ``gated`` False)."""
    span = _quarters(smp.t, warmup_s)
    if span is None:
        return []
    a, q1, q4 = span
    rows: list[tuple[str, float | None, float | None]] = []
    for name, series in sorted(smp.cpu.items()):
        rows.append((name, _cpu_rate(series, a, q1), _cpu_rate(series, q4, math.inf)))

    def total(got: list[float | None]) -> float | None:
        known = [v for v in got if v is not None]
        return sum(known) if known and len(known) == len(got) else None

    soak1, soak4 = total([r[1] for r in rows]), total([r[2] for r in rows])
    rows.append((ALL, soak1, soak4))
    busy = [(t, b) for t, b, _ in smp.host]
    host1, host4 = _cpu_rate(busy, a, q1), _cpu_rate(busy, q4, math.inf)
    if host1 is not None and host4 is not None and soak1 is not None and soak4 is not None:
        rows.append((OTHERS, max(0.0, host1 - soak1), max(0.0, host4 - soak4)))
    rows.append((HOST, host1, host4))
    out = []
    for name, r1, r4 in rows:
        first = None if r1 is None else 100.0 * r1
        last = None if r4 is None else 100.0 * r4
        ch = last / first - 1.0 if first and last is not None else None
        out.append(Trend(name=name, first=first, last=last, change=ch, gated=False, ok=True))
    return out


def _process_of(svc: str) -> str:
    """The process a statistics source runs in: "camera_rig/rig1" is rig1, "fusion/0" is fusion."""
    service, _, instance = svc.partition("/")
    return instance if service == "camera_rig" else service


def analyse_cost(smp: Samples, warmup_s: float) -> tuple[Trend | None, list[Trend]]:
    """Each service's CPU per message (us; in and out, from its statistics), first quarter after the
    warm-up and last, and the machine's change: the median over the services of last / first.

    The work per message is the same all along, so what moves every service's cost together is the
    machine (a neighbour on the hypervisor, the cores' clocks). The median is the rigs' (six of eleven),
    whose numpy work slows less than the Python services'. A probe's wall time could not tell: at a
    higher priority it still read 7-75 ms for 6.4 ms of work, following the load; process CPU times are
    charged by the tick here (an 8 ms probe read 3-24 ms); a thread's own CPU time, exact, is reported
    (:func:`probe_cpu_ms`) but moved without the services. A decay in one service shows in its own rates and latencies;
    one shared by every service at once would be read as the machine (memory is judged whatever the
    machine).
    """
    span = _quarters(smp.t, warmup_s)
    if span is None:
        return None, []
    a, q1, q4 = span
    counts: dict[str, dict[float, int]] = {}
    for name, series in smp.topics.items():
        per = counts.setdefault(_process_of(name.split("|")[0]), {})
        for t, _, n, _, _ in series:
            per[t] = per.get(t, 0) + n

    def cost(proc: str, lo: float, hi: float) -> float | None:
        cpu = {t: c for t, c in smp.cpu.get(proc, []) if lo <= t <= hi}
        pts = sorted((t, c, counts[proc][t]) for t, c in cpu.items() if t in counts[proc])
        used = sent = 0.0
        for (_, c0, n0), (_, c1, n1) in itertools.pairwise(pts):
            if c1 >= c0 and n1 >= n0:  # a restarted process's reset skipped
                used, sent = used + c1 - c0, sent + n1 - n0
        return 1e6 * used / sent if sent > 0 else None

    out = []
    for proc in sorted(counts):
        c1, c4 = cost(proc, a, q1), cost(proc, q4, math.inf)
        if c1 is None:
            continue
        ch = c4 / c1 - 1.0 if c1 and c4 is not None else None
        out.append(Trend(name=proc, first=c1, last=c4, change=ch, gated=False, ok=True))
    changes = [c.change for c in out if c.change is not None]
    if not changes:
        return None, out
    m = float(np.median(changes))
    return Trend(name="machine", first=1.0, last=1.0 + m, change=m, gated=False, ok=True), out


def analyse_probe(smp: Samples, warmup_s: float) -> Trend | None:
    """The probe's mean CPU ms over the first quarter after the warm-up and over the last."""
    span = _quarters(smp.t, warmup_s)
    if span is None:
        return None
    a, q1, q4 = span
    first = _mean([v for t, v in smp.probe if a <= t <= q1])
    last = _mean([v for t, v in smp.probe if t >= q4])
    if first is None or last is None or first <= 0.0:
        return None
    return Trend(name="probe", first=first, last=last, change=last / first - 1.0, gated=False, ok=True)


def sample_process(smp: Samples, name: str, pid: int, t: float) -> None:
    """One process's memory (own and shared) and CPU time at ``t`` (nothing if it is gone)."""
    mem = memory_kib(pid)
    if mem is not None:
        smp.rss.setdefault(name, []).append((t, mem[0]))
        smp.shmem.setdefault(name, []).append((t, mem[1]))
    c = cpu_s(pid)
    if c is not None:
        smp.cpu.setdefault(name, []).append((t, c))


def sample_once(st: LiveStack, smp: Samples, t: float) -> None:
    smp.t.append(t)
    for name, pid in {**st.pids(), SOAK: os.getpid()}.items():
        sample_process(smp, name, pid, t)
    h = host_cpu_s()
    if h is not None:
        smp.host.append((t, *h))
    with st.lock:
        stats = dict(st.obs_data.stats)
    for svc, (_, m) in stats.items():
        for tp in m.topics:
            smp.topics.setdefault(f"{svc}|{tp.direction}|{tp.key}", []).append(
                (t, m.uptime_s, tp.count, tp.latency_p50_ms, tp.latency_p99_ms))
    smp.trials.append((t, st.done()))
    smp.probe.append((t, probe_cpu_ms()))


def run_soak(minutes: float, *, seed: int = 0, sample_s: float = 5.0, warmup_s: float = 60.0,
             folder: Path | None = None, progress: Callable[[str], None] | None = None) -> tuple[SoakReport, Samples]:
    """The live match for ``minutes`` (warm-up included), sampled every ``sample_s``."""
    say = progress or (lambda msg: None)
    folder = folder or Path(tempfile.mkdtemp(prefix="esther-soak-"))
    smp = Samples()
    problems: list[str] = []
    with LiveStack(_cfg(0, seed), folder) as st:  # 0 trials: the feeder launches for ever
        st.start()
        t0 = time.monotonic()
        duration = minutes * 60.0
        next_sample = 0.0
        next_say = 30.0
        while (el := time.monotonic() - t0) < duration:
            st.check_deaths()
            if st.problems:
                problems += st.problems
                break
            if el >= next_sample:
                sample_once(st, smp, el)
                next_sample += sample_s
            if el >= next_say:
                say(f"  soak: {el / 60:.1f} of {minutes:g} min, {st.done()} trials")
                next_say += 30.0
            time.sleep(min(0.5, max(0.0, next_sample - (time.monotonic() - t0))))
        sample_once(st, smp, time.monotonic() - t0)
        trials, success = st.done(), st.success_rate()
        with st.lock:
            smp.outcomes = [(t.trial, t.outcome) for t in st.log.done()]
    return judge(smp, minutes=minutes, warmup_s=warmup_s, sample_s=sample_s, trials=trials, success_rate=success,
                 problems=problems), smp


def success_by_quarter(outcomes: list[tuple[int, str]]) -> list[float]:
    """The success rate of each quarter of the trials (in trial order); empty under four trials."""
    if len(outcomes) < 4:
        return []
    done = [o for _, o in sorted(outcomes)]
    cuts = [round(k * len(done) / 4) for k in range(5)]
    return [sum(o == "success" for o in done[a:b]) / (b - a) for a, b in itertools.pairwise(cuts)]


def judge(smp: Samples, *, minutes: float, warmup_s: float, sample_s: float, trials: int,
          success_rate: float | None, problems: list[str]) -> SoakReport:
    """The report on a run's samples (a live run's, or a saved run's: :func:`samples_from_json`)."""
    problems = list(problems)
    memory, rates, lats = analyse(smp, warmup_s)
    cpu = analyse_cpu(smp, warmup_s)
    shared = analyse_shared(smp, warmup_s)
    machine, cost = analyse_cost(smp, warmup_s)
    probe = analyse_probe(smp, warmup_s)
    if not memory:
        problems.append(f"too few samples after the {warmup_s:g} s warm-up to judge ({len(smp.t)} in all)")
    # The probe is reported, not a gate: in one 5-minute run it read +30% while the services' median
    # CPU per message moved +2% (its two speeds are its own thread's, not the services' average).
    held = machine is None or machine.change is None or machine.change <= MACHINE_SLOWED
    if not held:
        # A slower machine lowers every rate and lengthens every latency: they are reported, not judged
        # (a faster one excuses nothing).
        rates = [x.model_copy(update={"gated": False, "ok": True}) for x in rates]
        lats = [x.model_copy(update={"gated": False, "ok": True}) for x in lats]
    gated = [x for x in (*memory, *rates, *lats) if x.gated]
    passed = not problems and bool(memory) and all(x.ok for x in gated)
    return SoakReport(
        minutes=minutes, warmup_s=warmup_s, sample_s=sample_s, samples=len(smp.t), trials=trials,
        success_rate=success_rate, memory=memory, shared_memory=shared, cpu=cpu, cores=os.cpu_count() or 0,
        rates=rates, latencies=lats, machine=machine, probe=probe, machine_held=held, cost=cost, problems=problems,
        passed=passed, success_by_quarter=success_by_quarter(smp.outcomes),
        criteria="after the warm-up, last quarter vs first: every service's RSS less shared memory grows < 10% "
                 "(the soak's own: reported); unless the machine slowed (the services' median CPU per message up "
                 "> 15%), every steady topic "
                 "keeps >= 90% of its rate and its latency (median of the samples' p50) rises <= 25% + 5 ms, "
                 "or the change is within chance (one-sided Mann-Whitney over the quarters' samples, p >= 0.01)",
    )


def samples_from_json(d: dict[str, Any]) -> Samples:
    """A saved run's samples (``--json``'s file), to judge them again."""
    def rows(v: Any) -> list[Any]:
        return [tuple(x) for x in v]

    smp = Samples()
    smp.t = [float(x) for x in d["sample_t"]] if "sample_t" in d else [float(h[0]) for h in d["host_cpu_s"]]
    smp.rss = {k: rows(v) for k, v in d["rss_kib"].items()}
    smp.shmem = {k: rows(v) for k, v in d.get("shmem_kib", {}).items()}
    smp.cpu = {k: rows(v) for k, v in d["cpu_s"].items()}
    smp.host = rows(d.get("host_cpu_s", []))
    smp.topics = {k: rows(v) for k, v in d["topic_samples"].items()}
    smp.trials = rows(d.get("trials_over_time", []))
    smp.probe = rows(d.get("probe_cpu_ms", []))
    smp.outcomes = [(int(n), str(o)) for n, o in d.get("outcomes", [])]
    return smp


def summary_lines(r: SoakReport) -> list[str]:
    def pct(v: float | None) -> str:
        return "   n/a" if v is None else f"{100 * v:+5.1f}%"

    out = [f"soak: {r.minutes:g} min, {r.samples} samples, {r.trials} trials, success "
           + ("n/a" if r.success_rate is None else f"{100 * r.success_rate:.0f}%")
           + ("" if not r.success_by_quarter else
              " (by quarter of the trials: " + " ".join(f"{100 * v:.0f}%" for v in r.success_by_quarter) + ")")]
    out.append("  memory (RSS less shared memory, first -> last quarter; shared memory after it):")
    shared = {x.name: x for x in r.shared_memory}
    for m in r.memory:
        sh = shared.get(m.name)
        shm = "" if sh is None else f"  shm {(sh.first or 0) / 1024:5.1f} -> {(sh.last or 0) / 1024:5.1f}"
        out.append(f"    {m.name:<14} {(m.first or 0) / 1024:7.1f} -> {(m.last or 0) / 1024:7.1f} MiB {pct(m.change)}"
                   f"{shm}{'' if m.ok else '  FAIL'}{'' if m.gated else '  (reported)'}")
    if r.cpu:
        out.append(f"  CPU (% of one core of {r.cores}, first -> last quarter; reported, not judged):")
        for c in r.cpu:
            first = "  n/a" if c.first is None else f"{c.first:5.1f}"
            last = "  n/a" if c.last is None else f"{c.last:5.1f}"
            out.append(f"    {c.name:<20} {first} -> {last} %")
    if r.machine is not None or r.probe is not None:
        parts = []
        if r.machine is not None:
            parts.append(f"the services' CPU per message {pct(r.machine.change)} (median)")
        if r.probe is not None:
            parts.append(f"the probe's CPU {(r.probe.first or 0):.2f} -> {(r.probe.last or 0):.2f} ms "
                         f"{pct(r.probe.change)} (reported)")
        out.append("  machine: " + ", ".join(parts) + "; "
                   + ("rates and latencies judged" if r.machine_held else
                      "it slowed: rates and latencies reported, not judged"))
    if r.cost:
        out.append("  CPU per message (us, first -> last quarter; reported):")
        for c in r.cost:
            out.append(f"    {c.name:<14} {(c.first or 0):7.1f} -> {(c.last or 0):7.1f} {pct(c.change)}")
    bad = [x for x in (*r.rates, *r.latencies) if x.gated and not x.ok]
    n_rates = sum(x.gated for x in r.rates)
    n_lat = sum(x.gated for x in r.latencies)
    out.append(f"  steady topics judged: {n_rates} rates, {n_lat} latencies; {len(bad)} decayed")
    worst_rate = min((x for x in r.rates if x.gated and x.change is not None), key=lambda x: x.change or 0.0,
                     default=None)
    if worst_rate is not None:
        out.append(f"    largest rate drop: {worst_rate.name} {pct(worst_rate.change)}")
    worst_lat = max((x for x in r.latencies if x.gated and x.change is not None), key=lambda x: x.change or 0.0,
                    default=None)
    if worst_lat is not None:
        out.append(f"    largest latency rise: {worst_lat.name} {(worst_lat.first or 0):.2f} -> "
                   f"{(worst_lat.last or 0):.2f} ms")
    for x in bad:
        out.append(f"    FAIL {x.name}: {x.first} -> {x.last}")
    out += [f"  problem: {p}" for p in r.problems]
    out.append(f"  {'PASS' if r.passed else 'FAIL'}: {r.criteria}")
    return out


def report_json(r: SoakReport, smp: Samples) -> dict[str, Any]:
    out = r.model_dump(mode="json")
    out["rss_kib"] = dict(smp.rss)  # VmRSS less RssShmem
    out["shmem_kib"] = dict(smp.shmem)
    out["cpu_s"] = dict(smp.cpu)  # (t, CPU seconds used so far) per process
    out["host_cpu_s"] = smp.host  # (t, busy, elapsed) CPU seconds of the host, summed over its cores
    # (t, uptime_s, count, latency p50, p99) per topic: the rates over time, for a decay's diagnosis
    out["topic_samples"] = dict(smp.topics)
    out["trials_over_time"] = smp.trials
    out["sample_t"] = smp.t
    out["probe_cpu_ms"] = smp.probe  # (t, CPU ms of the fixed work)
    out["outcomes"] = smp.outcomes  # (trial, outcome) in trial order
    return out
