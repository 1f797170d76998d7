"""Where the chair may go: map files, free distance along a line, LiDAR obstacle filtering."""

from __future__ import annotations

import base64
from pathlib import Path

import numpy as np
import pytest

from esther_base_driver.safety import (
    CourtMap,
    ObstacleFilter,
    decode_scan,
    free_distance,
    inside_fence,
    load_court_map,
)
from esther_shared.config import ConfigError

HALL = Path(__file__).resolve().parents[2] / "services" / "sim" / "esther_sim" / "maps" / "indoor-court.yaml"


def test_the_simulators_hall_map_loads_as_obstacles() -> None:
    m = load_court_map(HALL)
    assert len(m.segments) >= 8 and len(m.circles) == 2
    # the low barrier behind the baseline (x = -4.5, |y| < 6) blocks a drive backwards from the centre
    d = free_distance((0.0, 0.0), (-6.0, 0.0), 0.6, m, np.zeros((0, 2)))
    assert d == pytest.approx(4.5 - 0.6, abs=0.06)


def test_malformed_hall_map_is_a_config_error(tmp_path: Path) -> None:
    f = tmp_path / "bad.yaml"
    f.write_text("format: esther-hall-map\npanels:\n  - {name: w, a: [0, 0]}\n")
    with pytest.raises(ConfigError, match=r"bad\.yaml"):
        load_court_map(f)


def test_free_distance_with_obstacle_points_and_escape() -> None:
    m = CourtMap(circles=[], segments=[])
    pts = np.array([[3.0, 0.1]])
    assert free_distance((0.0, 0.0), (5.0, 0.0), 0.5, m, pts) == pytest.approx(2.5, abs=0.06)
    assert free_distance((0.0, 0.0), (0.0, 5.0), 0.5, m, pts) == pytest.approx(5.0)
    # already touching the point: moving away is allowed, moving closer is not
    assert free_distance((2.8, 0.0), (0.0, 0.0), 0.5, m, pts) == pytest.approx(2.8)
    assert free_distance((2.8, 0.0), (5.0, 0.0), 0.5, m, pts) == 0.0


def test_net_blocks_and_fence() -> None:
    m = CourtMap()
    assert free_distance((10.0, 0.0), (13.0, 0.0), 0.6, m, np.zeros((0, 2))) < 1.3
    assert inside_fence(0.0, 0.0, m.fence) and not inside_fence(0.0, 20.0, m.fence)


def test_obstacle_filter_keeps_dense_cells_at_body_height() -> None:
    f = ObstacleFilter((0.0, 0.0, 1.0), 0.0, 0.1, 1.8, 0.7, 8.0, 0.1, 3)
    wall = np.array([[3.0, 0.02 * i, 0.0] for i in range(5)])  # 1 m above ground
    ball = np.array([[2.0, -1.0, 0.2]])
    floor = np.array([[2.0, 1.0, -1.0]] * 5)
    out = f.update(np.vstack([wall, ball, floor]), (1.0, 0.0, np.pi / 2))
    assert len(out) >= 1
    # world: the wall 3 m ahead of a chair at (1, 0) facing +y
    assert np.allclose(out[:, 1], 3.0, atol=0.1) and np.allclose(out[:, 0], 1.0, atol=0.15)


def test_decode_scan_checks_the_count() -> None:
    raw = np.arange(9, dtype="<f4").tobytes()
    b64 = base64.b64encode(raw).decode()
    assert decode_scan(b64, 3).shape == (3, 3)
    with pytest.raises(ValueError, match="header says 4"):
        decode_scan(b64, 4)
    bad = np.arange(9, dtype="<f4")
    bad[4] = np.nan  # the middle point
    pts = decode_scan(base64.b64encode(bad.tobytes()).decode(), 3)
    assert pts.shape == (2, 3) and pts.dtype == np.float64 and pts[1, 0] == 6.0
