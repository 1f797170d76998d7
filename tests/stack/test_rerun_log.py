"""The match's Rerun recording: what it writes, and at what rate it writes the world's truth."""

from __future__ import annotations

import itertools
from pathlib import Path
from typing import Any

from esther_shared import schemas as s
from esther_stack.rerun_log import TRUTH_PERIOD_S, MatchRecording


def _truth(t: float, in_play: bool) -> s.SimTruth:
    return s.SimTruth(stamp=t, ball_in_play=in_play, ball_position=(1.0, 0.0, 1.0), ball_velocity=(0.0, 0.0, 0.0),
                      ball_spin=(0.0, 0.0, 0.0), base_x=0.0, base_y=0.0, base_yaw=0.0, base_v=0.0, base_omega=0.0,
                      arm_q=(0.0,) * 7, racket_centre=(0.0, 0.0, 1.0), racket_normal=(1.0, 0.0, 0.0))


def test_truth_frames_at_50_hz_and_every_change_of_play(tmp_path: Path) -> None:
    out = tmp_path / "m.rrd"
    rec = MatchRecording(out)
    frames: list[float] = []
    orig = rec.rec.set_time

    def set_time(name: str, **kw: Any) -> None:
        frames.append(kw["duration"])
        orig(name, **kw)

    rec.rec.set_time = set_time  # type: ignore[method-assign]
    for i in range(250):  # one second of the world's 250 Hz truth; the ball in play from 0.5 s
        rec.truth(_truth(i / 250, in_play=i >= 125))
    rec.close()
    assert 50 <= len(frames) <= 52 and 0.5 in frames  # the ball's entry is not held back
    assert min(b - a for a, b in itertools.pairwise(frames)) >= TRUTH_PERIOD_S - 1e-6
    assert out.stat().st_size > 1000
