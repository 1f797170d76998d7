"""``esther replay``: a detection log through the fusion in virtual time."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
from flightlib import crossing, fly, sample
from typer.testing import CliRunner

from esther_stack.cli import app


def write_log(path: Path) -> tuple[float, np.ndarray]:
    tr = fly([8.5, 0.1, 1.0], [-8.0, 0.3, 3.5], (0.0, 0.0, 0.0), duration=1.3)
    rng = np.random.default_rng(0)
    cov = [[1e-4, 0, 0], [0, 2e-4, 0], [0, 0, 2.5e-3]]
    lines = []
    for i, t in enumerate(np.arange(0.0, 1.0, 1 / 100)):
        p = sample(tr, float(t)) + rng.normal(0, [0.01, 0.014, 0.05])
        d: dict[str, object] = {"rig_id": f"r{i % 4}", "stamp": float(t), "position": p.tolist(), "covariance": cov}
        if i % 3:  # arrival 40-100 ms later, in any order; some lines leave it out (= stamp)
            d["received"] = float(t + rng.uniform(0.04, 0.1))
        lines.append(json.dumps(d))
    lines.insert(20, '{"rig_id": "r0", "stamp": NaN, "position": [0, 0, 0]}')
    lines.insert(30, "not json")
    path.write_text("\n".join(lines) + "\n")
    return crossing(tr, 0.5)


def test_replay_writes_one_prediction_per_tick_with_the_required_fields(tmp_path: Path) -> None:
    log, out = tmp_path / "det.jsonl", tmp_path / "pred.jsonl"
    tc, pc = write_log(log)
    r = CliRunner().invoke(app, ["replay", str(log), "--plane-x", "0.5", "--out", str(out)])
    assert r.exit_code == 0, r.output
    assert "2 unreadable lines skipped" in r.output
    preds = [json.loads(line) for line in out.read_text().splitlines()]
    assert len(preds) > 50
    for p in preds:
        assert {"stamp", "plane_x", "t_cross", "point", "covariance", "confident"} <= p.keys()
        assert p["plane_x"] == 0.5
    stamps = np.array([p["stamp"] for p in preds])
    assert np.all(np.diff(stamps) > 0)
    late = [p for p in preds if p["crosses"] and p["stamp"] > 0.9]
    assert late and abs(late[-1]["t_cross"] - tc) < 0.03
    assert np.hypot(*(np.array(late[-1]["point"][1:]) - pc[1:])) < 0.1


def test_replay_is_deterministic(tmp_path: Path) -> None:
    log = tmp_path / "det.jsonl"
    write_log(log)
    outs = []
    for k in range(2):
        out = tmp_path / f"p{k}.jsonl"
        assert CliRunner().invoke(app, ["replay", str(log), "--plane-x", "0.5", "--out", str(out)]).exit_code == 0
        outs.append(out.read_bytes())
    assert outs[0] == outs[1]


def test_replay_of_a_missing_file_fails_cleanly(tmp_path: Path) -> None:
    args = ["replay", str(tmp_path / "nope.jsonl"), "--plane-x", "0", "--out", str(tmp_path / "o")]
    r = CliRunner().invoke(app, args)
    assert r.exit_code == 2 and "no such file" in r.output
