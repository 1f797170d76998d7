"""The supervisor: deaths reported, everything stopped, nothing left behind."""

from __future__ import annotations

import os
import sys
import time
from pathlib import Path

from esther_stack.supervisor import Supervisor, renice


def _gone(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return True
    # a zombie still answers kill(0): check its state
    try:
        return Path(f"/proc/{pid}/stat").read_text().split()[2] == "Z"
    except FileNotFoundError:
        return True


def test_death_is_reported_and_all_stop(tmp_path: Path) -> None:
    sup = Supervisor(tmp_path, grace_s=2.0)
    with sup.running():
        a = sup.start("sleeper", [sys.executable, "-c", "import time; time.sleep(60)"])
        # a process that ignores SIGTERM and has a child of its own
        stubborn = ("import signal, subprocess, sys, time; signal.signal(signal.SIGTERM, signal.SIG_IGN);"
                    "subprocess.Popen([sys.executable, '-c', 'import time; time.sleep(60)']); time.sleep(60)")
        b = sup.start("stubborn", [sys.executable, "-c", stubborn])
        c = sup.start("crasher", [sys.executable, "-c", "import sys; print('boom: bad calibration'); sys.exit(3)"])
        t_end = time.monotonic() + 10
        deaths = []
        while time.monotonic() < t_end and not deaths:
            deaths = sup.deaths()
            time.sleep(0.05)
        assert [(d.name, d.exit_code) for d in deaths] == [("crasher", 3)]
        assert "boom: bad calibration" in deaths[0].log_tail
        assert set(sup.alive()) == {"sleeper", "stubborn"}
        time.sleep(0.5)
        children = [int(p) for p in os.listdir("/proc") if p.isdigit()
                    and Path(f"/proc/{p}/stat").exists()
                    and Path(f"/proc/{p}/stat").read_text().split()[4] == str(b.proc.pid)]  # same pgid
    assert len(children) >= 2  # the stubborn process and its own child
    assert a.proc is not None and b.proc is not None and c.proc is not None
    # Killed, they are gone once the kernel has run their exit: at once on an idle machine, a few
    # hundred ms on a loaded one (a fresh-clone CI run found the stubborn child still there).
    t_end = time.monotonic() + 5.0
    pids = [a.proc.pid, b.proc.pid, *children]
    while time.monotonic() < t_end and not all(_gone(pid) for pid in pids):
        time.sleep(0.05)
    assert [pid for pid in pids if not _gone(pid)] == []
    assert sup.deaths() == []  # stopping is not a death


def test_a_service_started_niced_runs_at_lower_priority(tmp_path: Path) -> None:
    sup = Supervisor(tmp_path, grace_s=2.0)
    with sup.running():
        m = sup.start("plain", [sys.executable, "-c", "import time; time.sleep(30)"])
        assert m.proc is not None
        assert renice(m.proc.pid, 7)
        assert os.getpriority(os.PRIO_PROCESS, m.proc.pid) == 7
        autogroup = Path(f"/proc/{m.proc.pid}/autogroup")
        if autogroup.exists():
            assert autogroup.read_text().split()[-1] == "7"
