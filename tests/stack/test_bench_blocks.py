"""The Table I benchmark's blocks: run apart, side by side, they make up the run of one seed."""

from __future__ import annotations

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
