"""Strategizer + arm driver + arm plant in the harness, on fed court-8m balls with perfect predictions."""

from __future__ import annotations

import pytest

from esther_stack.commands.stroke import run_trials, summarize


def test_one_court_launch_is_met_within_2cm_at_10mps() -> None:
    results = run_trials(1, seed=5, interval_s=0.0)
    assert len(results) == 1
    r = results[0]
    assert r.planned, r.reason
    assert r.min_distance_m <= 0.02
    assert abs(r.t_min - r.t_contact_planned) <= 0.005
    assert r.racket_speed_mps >= 10.0


@pytest.mark.slow
def test_deterministic() -> None:
    a = run_trials(1, seed=2, interval_s=0.0)
    b = run_trials(1, seed=2, interval_s=0.0)
    assert a == b


@pytest.mark.slow
def test_court_8m_launches() -> None:
    results = run_trials(12, seed=11)
    summary = summarize(results)
    assert summary["reachable"] >= 10
    assert summary["within_2cm_share"] >= 0.99
    assert summary["racket_speed_at_contact_min_mps"] >= 10.0
