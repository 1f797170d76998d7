"""A short `esther sim`: every service its own process, trials complete, the report is written,
nothing is left running (also after Ctrl-C)."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from procs import leftovers

ESTHER = [sys.executable, "-m", "esther_stack"]


@pytest.mark.slow
def test_short_match_completes_and_cleans_up(tmp_path: Path) -> None:
    """As on a fresh machine: numba's cache empty, so the fusion's kernels are compiled first."""
    report = tmp_path / "report"
    env = dict(os.environ, NUMBA_CACHE_DIR=str(tmp_path / "numba-cache"))
    r = subprocess.run([*ESTHER, "sim", "--trials", "2", "--seed", "1", "--report", str(report)],
                       capture_output=True, text=True, timeout=600, check=False, env=env)
    assert r.returncode == 0, r.stderr[-3000:]
    assert "the fusion's kernels compiled" in r.stderr
    summary = json.loads((report / "summary.json").read_text())
    assert summary["trials"] == 2
    assert all(t["outcome"] in ("success", "hit_unsuccessful", "miss") for t in summary["per_trial"])
    for f in ("trials.csv", "outcomes.png", "interception_plane.png", "time_to_plane.png", "match.rrd"):
        assert (report / f).stat().st_size > 0, f
    assert "hit" in r.stderr and "success" in r.stderr  # the Table I summary
    time.sleep(0.5)
    assert leftovers(str(report)) == []


@pytest.mark.slow
def test_ctrl_c_stops_every_service(tmp_path: Path) -> None:
    report = tmp_path / "interrupted"
    # A suite started in the background inherits SIGINT ignored, and so would the match: give it the default.
    p = subprocess.Popen([*ESTHER, "sim", "--trials", "50", "--report", str(report), "--no-rerun"],
                         stderr=subprocess.PIPE, text=True, start_new_session=True,
                         preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))  # noqa: PLW1509
    t_end = time.monotonic() + 120
    while time.monotonic() < t_end and len(leftovers(str(report / "logs"))) < 11:
        time.sleep(0.5)
    assert len(leftovers(str(report / "logs"))) >= 11  # every service is running
    os.killpg(p.pid, signal.SIGINT)
    _, err = p.communicate(timeout=60)
    assert p.returncode != 0 and "interrupted" in err
    time.sleep(0.5)
    assert leftovers(str(report)) == []
