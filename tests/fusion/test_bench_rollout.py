"""``esther bench rollout`` end to end on one launch: figures, bound, ratio, goals, costs, PNG."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from typer.testing import CliRunner

from esther_stack.cli import app


@pytest.mark.slow
def test_bench_rollout_writes_its_figures(tmp_path: Path) -> None:
    out = tmp_path / "r.json"
    r = CliRunner().invoke(app, ["bench", "rollout", "--scenario", "court-8m", "--trajectories", "1", "--seed", "3",
                                 "--kinds", "flat", "--noise", "stereo", "--json", str(out)])
    assert r.exit_code == 0, r.output
    doc = json.loads(out.read_text())
    rows = doc["conditions"]["stereo/flat"]
    late = [s for s in rows if s["fraction"] >= 0.9]
    assert late and all(s["predicted"] == 1 for s in late)
    for s in late:  # after the bounce the prediction is close and the bound is positive
        assert s["rms_point"] < 0.2 and 0.0 < s["crb_point"] < s["rms_point"] * 20
        assert s["ratio_point"] == pytest.approx(s["rms_point"] / s["crb_point"])
    assert {"fraction_yz_within_0.20_all", "worst_ratio_point_from_40pct"} <= doc["goals"]["stereo/flat"].keys()
    assert doc["cost"]["ingest_ms_mean"] > 0 and doc["cost"]["rollout_ms_median"] > 0
    assert (tmp_path / "r.png").stat().st_size > 10_000


def test_bench_rollout_rejects_an_unknown_scenario() -> None:
    r = CliRunner().invoke(app, ["bench", "rollout", "--scenario", "nowhere", "--trajectories", "1"])
    assert r.exit_code == 2 and "no such scenario" in r.output
