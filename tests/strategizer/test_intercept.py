"""The planner's return elevation (intercept.flight_range, launch_elevation)."""

from __future__ import annotations

import math

import pytest


def test_an_aim_above_the_contact_is_reached_at_a_low_elevation() -> None:
    """The lab's aim (the feeder's plane at 1.6 m) is above a contact at ~1.15 m: the return must rise
    to it. The range then counts from the ball coming down through the aim's height, and a ball whose
    apex stays below the aim falls short; before, the first step below zero ended every flight, every
    elevation fell short, and the bisection returned its 40 deg bound (returns into the ceiling)."""
    from esther_strategizer.intercept import flight_range, launch_elevation

    th = launch_elevation(15.0, 7.5, -0.45)
    assert math.radians(8.0) < th < math.radians(20.0)
    assert flight_range(15.0, th, -0.45) == pytest.approx(7.5, abs=0.1)
    assert flight_range(15.0, math.radians(1.0), -0.45) == 0.0  # never rises 0.45 m: short
    # a ground aim is as before: landing from the contact height
    assert flight_range(15.0, math.radians(20.0), 1.0) > flight_range(15.0, math.radians(20.0), 0.5)
