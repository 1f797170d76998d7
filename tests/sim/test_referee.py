"""The referee on real flights: miss, the ways a return fails, success on the court and in the lab."""

from __future__ import annotations

import json

import numpy as np
import pytest

from esther_shared import court
from esther_shared.schemas import TrialEvent, TrialEventKind, TrialOutcome, decode, encode
from esther_sim.ball import FlightEvent, FlightEventKind
from esther_sim.feeder import Feeder, Scenario, flight_for, load_scenario, plane_truth
from esther_sim.referee import LAB_SUCCESS_HEIGHT_M, Referee, TrialRecord, trial_event


def play(sc: Scenario, v_return: tuple[float, float, float] | None, seed: int = 0,
         spin_return: tuple[float, float, float] = (0.0, 0.0, 0.0)) -> tuple[TrialRecord, list[FlightEvent]]:
    """Feed one ball; if ``v_return``, the racket sends it back with that velocity at the plane."""
    launch = Feeder(sc, np.random.default_rng(seed)).launch(10.0)
    ref = Referee(sc)
    pt = plane_truth(launch, sc)
    assert pt is not None
    ref.start(launch, pt)
    flight = flight_for(launch, sc, watch=ref.watch_planes())
    seen: list[FlightEvent] = []
    if v_return is not None:
        for ev in flight.advance(pt.t):
            seen.append(ev)
            ref.on_event(ev)
        s = flight.state(pt.t)
        flight.set_state(pt.t, s.position, v_return, spin_return)
        ref.on_contact(pt.t, s.position, v_return)
    t = pt.t if v_return is not None else launch.t
    while not ref.decided and t < launch.t + 15.0:
        t += 0.01
        for ev in flight.advance(t):
            seen.append(ev)
            ref.on_event(ev)
    return ref.record(t, chair_moved_m=0.4), seen


COURT = load_scenario("court-8m")
LAB = load_scenario("lab-launcher")


def test_no_contact_is_a_miss() -> None:
    rec, _ = play(COURT, None)
    assert rec.outcome == TrialOutcome.MISS and rec.outcome.value == "miss"
    assert rec.contact is None
    assert rec.plane is not None and rec.plane.bounces_before == 1
    assert rec.t_decided > rec.plane.t  # decided once the ball is past the robot


def test_a_return_landing_in_the_far_singles_court_is_a_success() -> None:
    rec, _ = play(COURT, (17.0, 1.0, 4.5))
    assert rec.outcome == TrialOutcome.SUCCESS and rec.outcome.value == "success"
    assert rec.landing is not None
    assert court.NET_X_M < rec.landing[0] <= court.FAR_BASELINE_X_M
    assert abs(rec.landing[1]) <= court.SINGLES_HALF_WIDTH_M
    assert rec.contact is not None and rec.contact.velocity_out == (17.0, 1.0, 4.5)
    assert rec.chair_moved_m == 0.4


@pytest.mark.parametrize(("v", "reason"), [
    ((20.0, 0.0, 2.0), "net"),     # too flat: into the net
    ((6.0, 0.0, -3.0), "short"),    # bounces on the robot's side first
    ((30.0, 0.0, 6.0), "out"),      # beyond the far baseline
    ((15.0, 6.0, 5.0), "out"),      # wide of the singles line
])
def test_failed_returns_are_hit_unsuccessful_with_the_reason(v: tuple[float, float, float], reason: str) -> None:
    rec, _ = play(COURT, v)
    assert rec.outcome == TrialOutcome.HIT_UNSUCCESSFUL and rec.outcome.value == "hit_unsuccessful"
    assert rec.reason == reason


def test_lab_success_is_crossing_the_feeders_plane_above_1_07_m() -> None:
    rec, _ = play(LAB, (10.0, 1.0, 5.0))
    assert rec.outcome == TrialOutcome.SUCCESS
    assert rec.return_crossing is not None
    assert rec.return_crossing[0] == pytest.approx(LAB.feeder_x_m)
    assert rec.return_crossing[2] > LAB_SUCCESS_HEIGHT_M
    low, _ = play(LAB, (9.0, 1.0, -1.0))
    assert low.outcome == TrialOutcome.HIT_UNSUCCESSFUL and low.reason in ("low", "short")


def test_the_record_is_json_and_gives_the_outcome_message() -> None:
    rec, events = play(COURT, (17.0, 1.0, 4.5))
    text = rec.model_dump_json()
    data = json.loads(text)
    assert data["outcome"] == "success"
    assert set(data) >= {"launch", "plane", "chair_moved_m", "contact", "outcome"}
    assert TrialRecord.model_validate_json(text) == rec
    msg = rec.outcome_event()
    assert decode(TrialEvent, encode(msg)) == msg
    assert msg.kind == TrialEventKind.OUTCOME and msg.outcome == TrialOutcome.SUCCESS
    mapped = [trial_event(e, rec.trial) for e in events]
    kinds = {m.kind for m in mapped if m is not None}
    assert {TrialEventKind.BOUNCE, TrialEventKind.CROSS_PLANE} <= kinds


def test_events_after_the_decision_change_nothing_and_order_is_enforced() -> None:
    ref = Referee(COURT)
    with pytest.raises(RuntimeError):
        ref.on_event(FlightEvent(FlightEventKind.BOUNCE, 0.0, (0, 0, 0), (0, 0, 0), (0, 0, 0), (0, 0, 0), (0, 0, 0)))
    rec, _ = play(COURT, None)
    assert rec.outcome == TrialOutcome.MISS
    # Undecided at the end: with a contact, a return that never landed is unsuccessful.
    launch = Feeder(COURT, np.random.default_rng(0)).launch(0.0)
    ref.start(launch, None)
    ref.on_contact(1.9, (0.0, -1.1, 1.3), (10.0, 0.0, 3.0))
    late = ref.record(3.0, 0.0)
    assert late.outcome == TrialOutcome.HIT_UNSUCCESSFUL and late.plane is None
