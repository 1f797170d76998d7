"""``esther bench world`` plays the world (balls fed, sensors and truth published) and reports its speed."""

from __future__ import annotations

import json
from pathlib import Path

from typer.testing import CliRunner


def test_bench_world_reports_each_configuration(tmp_path: Path) -> None:
    from esther_stack.cli import app

    out = tmp_path / "world.json"
    r = CliRunner().invoke(app, ["bench", "world", "--seconds", "3", "--json", str(out)])
    assert r.exit_code == 0, r.output
    data = json.loads(out.read_text())
    assert data["goal_x_real_time"] == 50.0
    rows = data["runs"]
    assert [(row["tick_hz"], row["lidar"]) for row in rows] == [(200.0, 1.0), (200.0, 0.0), (500.0, 1.0)]
    for row in rows:
        assert row["simulated_s"] == 3.0 and row["x_real_time_cpu"] > 0.0
        # 3 s of court: the first ball is launched and the sensors stream (encoders 250 Hz, IMU 400 Hz, ...).
        assert row["trials"] >= 1 and row["messages"] > 3 * 650
    # The LiDAR's scans are the only difference between the first two runs: 20 a second.
    assert rows[0]["messages"] - rows[1]["messages"] == 3 * 20
