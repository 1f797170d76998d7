"""Scenarios load (and fail clearly), feeders aim where they should, and reproduce REFERENCE.md."""

from __future__ import annotations

import math
import shutil
from importlib import resources
from pathlib import Path

import numpy as np
import pytest

from esther_shared.config import ConfigError
from esther_sim.feeder import Dist, Feeder, interception_statistics, load_scenario, plane_truth, scenario_names
from esther_sim.reach import (
    REACH_TOLERANCE_M,
    SHOULDER_HEIGHT_M,
    nominal_contact_y,
    reachable_without_moving,
)

SCENARIOS = ("court-8m", "court-12m", "lab-launcher", "lab-human")


def test_the_four_scenarios_load_by_name_and_by_path(tmp_path: Path) -> None:
    assert set(SCENARIOS) <= set(scenario_names())
    for name in SCENARIOS:
        sc = load_scenario(name)
        assert sc.name == name
        copy = tmp_path / f"my-{name}.yaml"
        shutil.copy(str(resources.files("esther_sim") / "scenarios" / f"{name}.yaml"), copy)
        assert load_scenario(copy) == sc
        assert load_scenario(str(copy)) == sc
    assert load_scenario("court-8m").venue == "court"
    assert load_scenario("lab-human").feeder.kind == "human"


def _broken(tmp_path: Path, old: str, new: str) -> Path:
    text = (resources.files("esther_sim") / "scenarios" / "court-8m.yaml").read_text()
    assert old in text
    p = tmp_path / "broken.yaml"
    p.write_text(text.replace(old, new, 1))
    return p


@pytest.mark.parametrize(("old", "new", "field"), [
    ("speed_mps: {mean: 8.01", "speed_mps: {mean: fast", "feeder.speed_mps.mean"),
    ("elevation_deg: {mean: 48.0, std: 1.3}", "elevation_deg: {mean: 48.0, std: -1.3}", "feeder.elevation_deg.std"),
    ("surface: indoor_hard", "surface: grass", "surface"),
    ("  interval_s: 6.0", "  interval_s: 6.0\n  colour: yellow", "feeder.colour"),
    ("venue: court ", "venue: moon ", "venue"),
])
def test_a_malformed_scenario_fails_naming_the_file_and_the_field(tmp_path: Path, old: str, new: str,
                                                                  field: str) -> None:
    p = _broken(tmp_path, old, new)
    with pytest.raises(ConfigError) as exc:
        load_scenario(p)
    assert exc.value.source == str(p)
    assert exc.value.field.startswith(field) or field in str(exc.value)
    assert str(p) in str(exc.value)


def test_missing_unknown_and_unparsable_scenarios(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="no such scenario; known: court-12m, court-8m"):
        load_scenario("court-9m")
    with pytest.raises(ConfigError, match="no such file"):
        load_scenario(tmp_path / "nope.yaml")
    bad = tmp_path / "bad.yaml"
    bad.write_text("name: [unclosed\n")
    with pytest.raises(ConfigError, match="not valid YAML"):
        load_scenario(bad)


def test_the_nominal_contact_point_and_what_is_reachable() -> None:
    assert abs(SHOULDER_HEIGHT_M - 0.491) < 1e-9
    assert nominal_contact_y(1.36) == pytest.approx(-math.sqrt(1.42**2 - (1.36 - 0.491) ** 2))
    assert nominal_contact_y(1.36) == pytest.approx(-1.12, abs=0.01)
    assert nominal_contact_y(1.36, chair_y=0.5) == pytest.approx(nominal_contact_y(1.36) + 0.5)
    assert math.isnan(nominal_contact_y(2.5))
    yc = nominal_contact_y(1.2)
    assert reachable_without_moving(yc + 0.9 * REACH_TOLERANCE_M, 1.2)
    assert not reachable_without_moving(yc + 1.1 * REACH_TOLERANCE_M, 1.2)
    assert not reachable_without_moving(nominal_contact_y(0.8), 0.8)  # below the lowest contact
    assert not reachable_without_moving(0.0, 2.5)


def test_a_quiet_feeder_hits_the_nominal_contact_point_laterally() -> None:
    """No noise, no sidespin, no wind: the ball stays in its vertical plane and crosses at y_c."""
    sc = load_scenario("court-8m")
    fd = sc.feeder
    quiet = fd.model_copy(update={k: Dist(mean=getattr(fd, k).mean) for k in
                                  ("speed_mps", "elevation_deg", "azimuth_deg", "topspin_rps", "sidespin_rps")})
    sc = sc.model_copy(update={"feeder": quiet})
    launch = Feeder(sc, np.random.default_rng(1)).launch(0.0)
    pt = plane_truth(launch, sc)
    assert pt is not None
    assert pt.y == pytest.approx(nominal_contact_y(fd.aim_height_m), abs=1e-6)
    assert pt.bounces_before == 1


def test_student_t_distribution_has_the_stated_std_and_heavier_tails() -> None:
    rng = np.random.default_rng(5)
    d = Dist(mean=1.0, std=0.5, dof=4.0)
    x = np.array([d.sample(rng) for _ in range(40000)])
    assert x.mean() == pytest.approx(1.0, abs=0.01)
    assert x.std() == pytest.approx(0.5, rel=0.05)
    iqr = np.subtract(*np.percentile(x, [75, 25]))
    assert iqr / x.std() < 1.2  # a normal has 1.35
    assert Dist(mean=0.0, std=1.0, min=-0.1, max=0.1).sample(rng) <= 0.1
    with pytest.raises(ValueError):
        Dist(min=1.0, max=0.0)


def test_launches_are_reproducible_from_the_seed() -> None:
    sc = load_scenario("lab-human")
    a = [Feeder(sc, np.random.default_rng(7)).launch(0.0) for _ in range(2)]
    assert a[0] == a[1]
    assert Feeder(sc, np.random.default_rng(8)).launch(0.0) != a[0]


def test_a_seeded_feeder_draws_each_trials_ball_alone() -> None:
    """With a launch seed, trial n's ball is the same in a long run and in a block starting at n."""
    sc = load_scenario("court-8m")
    long_run = Feeder(sc, np.random.default_rng(1), seed=5)
    balls = [long_run.launch(float(i)) for i in range(6)]
    block = Feeder(sc, np.random.default_rng(2), seed=5, first_trial=4)
    later = [block.launch(float(i)) for i in range(3, 6)]
    assert [b.trial for b in later] == [4, 5, 6]
    assert later == balls[3:]
    assert Feeder(sc, np.random.default_rng(1), seed=6).launch(0.0) != balls[0]
    assert len({b.velocity for b in balls}) == 6


def test_court_8m_reproduces_the_interception_plane_statistics() -> None:
    """REFERENCE.md: every figure within 20% (the benchmark's check), every ball bounces once."""
    result = interception_statistics("court-8m", 200, 0)
    comp = result["reference_comparison"]
    assert set(comp) >= {"lateral_std_m", "lateral_iqr_m", "height_mean_m", "height_std_m", "time_min_s",
                         "time_max_s", "time_mode_s", "share_needing_move", "launch_speed_mps", "distance_m"}
    bad = {k: round(c["ratio"], 2) for k, c in comp.items() if not c["within_tolerance"]}
    assert not bad
    assert result["figures"]["share_one_bounce"] == 1.0
    assert result["figures"]["balls_lost"] == 0


@pytest.mark.slow
@pytest.mark.parametrize("name", ["court-12m", "lab-launcher", "lab-human"])
def test_other_scenarios_reproduce_table_one(name: str) -> None:
    result = interception_statistics(name, 300, 0)
    comp = result["reference_comparison"]
    for k in ("distance_m", "launch_speed_mps", "lateral_std_m", "lateral_iqr_m"):
        assert comp[k]["within_tolerance"], (k, comp[k])
    # A wild human feed can leave the 4.57 m-wide lab before the plane.
    assert result["figures"]["balls_lost"] <= 0.05 * 300
