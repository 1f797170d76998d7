"""The serial link cut mid-move: the base driver (its own process, pyserial on a pty) and the real
firmware; the firmware's watchdog zeroes the wheels, the driver reports and reconnects."""

from __future__ import annotations

from pathlib import Path

import pytest
from procs import leftovers

from esther_stack.faults_live import serial_cut


@pytest.mark.slow
def test_serial_cut_mid_move(tmp_path: Path) -> None:
    r = serial_cut(tmp_path, cut_s=1.5)
    assert leftovers(str(tmp_path)) == []  # router and driver stopped
    assert r.passed, f"{r.criteria}\n{r.notes}"
    assert r.stop_s is not None and 0.15 <= r.stop_s <= 0.3  # the firmware's 200 ms watchdog did it
    assert r.detect_s is not None and r.detect_s < 0.5
    assert r.recover_s is not None and r.recover_s < 3.0
