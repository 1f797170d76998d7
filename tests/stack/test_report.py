"""The match report: rates, Table I figures, prediction errors and the files."""

from __future__ import annotations

import csv
import json
from pathlib import Path

from esther_shared import schemas as s
from esther_stack.report import TrialLog

Z = (0.0, 0.0, 0.0)


def ev(trial: int, t: float, kind: s.TrialEventKind, pos=Z, vel=Z, **kw) -> s.TrialEvent:  # type: ignore[no-untyped-def]
    return s.TrialEvent(stamp=t, trial=trial, kind=kind, position=pos, velocity=vel, **kw)


def test_summary_and_files(tmp_path: Path) -> None:
    log = TrialLog(plane_x=0.0)
    outcomes = [s.TrialOutcome.SUCCESS, s.TrialOutcome.SUCCESS, s.TrialOutcome.HIT_UNSUCCESSFUL, s.TrialOutcome.MISS]
    for i, outcome in enumerate(outcomes):
        t0 = 10.0 * i
        log.on_event(ev(i, t0, s.TrialEventKind.LAUNCH, (8.0, -1.0, 1.0), (-7.0, 0.0, 4.0)))
        log.on_event(ev(i, t0 + 0.9, s.TrialEventKind.BOUNCE))
        for k in range(1, 20):
            frac = k / 20
            err = 0.4 * (1 - frac)
            log.on_prediction(s.BallPrediction(
                stamp=t0 + 2.0 * frac, flight_id=i, plane_x=0.0, crosses=True, t_cross=t0 + 2.0 + err / 10,
                t_cross_std=0.01, point=(0.0, -1.1 + err, 1.3), covariance=((0, 0, 0), (0, 0.01, 0), (0, 0, 0.01)),
                velocity=(-5.0, 0, 0), bounces_before=0, confident=frac > 0.5))
        log.on_event(ev(i, t0 + 2.0, s.TrialEventKind.CROSS_PLANE, (0.0, -1.1 + 0.1 * i, 1.3), (-5.0, 0.0, -1.0)))
        if outcome != s.TrialOutcome.MISS:
            log.on_event(ev(i, t0 + 2.0, s.TrialEventKind.CONTACT, (0.0, -1.1, 1.3), (9.0, 0.0, 3.0)))
        log.on_event(ev(i, t0 + 3.0, s.TrialEventKind.OUTCOME, outcome=outcome, chair_moved_m=0.3 * i))
    out = log.write(tmp_path, extra={"conditions": "test"})
    assert out["trials"] == 4 and out["hit_rate"] == 0.75 and out["success_rate"] == 0.5
    assert abs(out["launch_distance_m"] - 8.0) < 1e-9
    eb = {r["fraction"]: r for r in out["prediction_error_by_fraction"]}
    assert abs(eb[0.5]["y_mean_m"] - 0.1) < 1e-6  # |0.2 - 0.1 i| over i = 0..3
    data = json.loads((tmp_path / "summary.json").read_text())
    assert data["conditions"] == "test" and len(data["per_trial"]) == 4
    rows = list(csv.DictReader((tmp_path / "trials.csv").open()))
    assert [r["outcome"] for r in rows] == ["success", "success", "hit_unsuccessful", "miss"]
    for png in ("outcomes", "prediction_error", "success_by_chair_move", "time_to_plane", "interception_plane"):
        assert (tmp_path / f"{png}.png").stat().st_size > 1000


def test_a_prediction_on_the_chairs_plane_is_scored_against_the_truth_carried_there() -> None:
    """The hitting plane follows the chair's x: a perfect prediction 5 cm off the scenario's plane
    scores zero error, one beyond the tolerance is not scored."""
    log = TrialLog(plane_x=0.0)
    v = (-5.0, 0.5, -1.0)
    log.on_event(ev(0, 0.0, s.TrialEventKind.LAUNCH, (8.0, -1.0, 1.0), (-7.0, 0.0, 4.0)))
    for px, stamp in ((-0.05, 1.0), (-0.5, 1.1)):
        dt = px / v[0]
        log.on_prediction(s.BallPrediction(
            stamp=stamp, flight_id=0, plane_x=px, crosses=True, t_cross=2.0 + dt, t_cross_std=0.01,
            point=(px, -1.1 + v[1] * dt, 1.3 + v[2] * dt - 4.905 * dt * dt),
            covariance=((0, 0, 0), (0, 0.01, 0), (0, 0, 0.01)), velocity=v, bounces_before=0, confident=True))
    log.on_event(ev(0, 2.0, s.TrialEventKind.CROSS_PLANE, (0.0, -1.1, 1.3), v))
    log.on_event(ev(0, 3.0, s.TrialEventKind.OUTCOME, outcome=s.TrialOutcome.MISS))
    (trial,) = log.done()
    assert len(trial.predictions) == 1
    _, ey, ez, et, _ = trial.predictions[0]
    assert max(ey, ez, et) < 1e-9
