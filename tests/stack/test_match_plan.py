"""The match plan gives each service the scenario's settings."""

from __future__ import annotations

from esther_stack.match import MatchConfig, service_plan
from esther_strategizer.node import StrategizerSettings


def _strategizer(scenario: str) -> StrategizerSettings:
    (settings,) = [st for name, _, st in service_plan(MatchConfig(scenario=scenario, vision="model"))
                   if name == "strategizer"]
    return StrategizerSettings.model_validate(settings)


def test_lab_returns_are_aimed_at_the_feeder_and_court_returns_at_the_far_court() -> None:
    # The lab is 11 m long with its walls 1 m behind the feeder: a return aimed at the far court's
    # centre (20 m) would end on a wall.
    assert _strategizer("lab-launcher").aim_point_m == (7.5, 0.0, 1.6)
    assert _strategizer("lab-human").aim_point_m == (7.5, 0.0, 1.6)
    assert _strategizer("court-8m").aim_point_m == StrategizerSettings.model_fields["aim_point_m"].default
