"""The fusion learns the court's bounce from the bounces it tracks."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from esther_fusion.bounce_learn import BounceLearnConfig, BounceLearner, measure_bounce
from esther_fusion.dynamics import BallModel, step
from esther_fusion.tracker import Fix, Fusion


def _flight(model: BallModel, x0: np.ndarray, t_end: float, h: float = 0.002) -> tuple[np.ndarray, np.ndarray]:
    ts, xs = [0.0], [x0.copy()]
    x, t = x0.copy(), 0.0
    while t < t_end:
        x = step(x, h, model, with_jacobian=False).x
        t += h
        ts.append(t)
        xs.append(x.copy())
    return np.array(ts), np.array(xs)


X0 = np.array([7.9, 0.0, 1.3, -7.5, -0.6, 2.0, 0.0, -10.0, 0.0])
COURT = dataclasses.replace(BallModel(), restitution=0.78, friction=0.26)


def test_one_noise_free_bounce_gives_back_its_parameters() -> None:
    ts, xs = _flight(COURT, X0, 1.6)
    i_bounce = int(np.argmax(np.diff(np.sign(xs[:, 5])) > 0))  # vz turns up at the bounce
    pre, post = i_bounce - 50, i_bounce + 60
    p, informative = measure_bounce((ts[pre], xs[pre]), (ts[post], xs[post]), BallModel(), BounceLearnConfig())
    assert informative[0] and informative[1] and not informative[2]  # a sliding bounce: grip unseen
    assert abs(p[0] - 0.78) < 0.005 and abs(p[1] - 0.26) < 0.005


def test_the_fusion_learns_a_court_unlike_its_prior_and_predicts_better() -> None:
    rng = np.random.default_rng(3)
    fusion = Fusion(BallModel())
    R = np.diag([0.01**2, 0.01**2, 0.01**2])
    for flight in range(6):
        x0 = X0.copy()
        x0[3:6] += rng.normal(0.0, 0.2, 3)
        ts, xs = _flight(COURT, x0, 1.5)
        t0 = 10.0 * flight
        for k in range(0, len(ts), 5):  # 100 Hz of fixes
            z = xs[k, :3] + rng.normal(0.0, 0.01, 3)
            fusion.ingest(Fix("rig1", 1000 * flight + k, t0 + ts[k], z, R, 8.0))
    lr = fusion.learner
    assert lr is not None and lr.measured >= 5 and lr.rejected == 0
    e, mu, _ = lr.means()
    se, smu, _ = lr.stds()
    assert abs(e - 0.78) < 0.02 and abs(mu - 0.26) < 0.03  # prior: 0.71 and 0.18
    assert se < BallModel().restitution_std and smu < BallModel().friction_std
    assert fusion.model.restitution == e  # the estimator now predicts with it


def test_a_measurement_far_from_the_belief_is_rejected() -> None:
    lr = BounceLearner(BounceLearnConfig(), BallModel())
    for court in (COURT,) * 4 + (dataclasses.replace(BallModel(), restitution=0.4, friction=0.26),):
        ts, xs = _flight(court, X0, 1.6)
        i = int(np.argmax(np.diff(np.sign(xs[:, 5])) > 0))
        lr.observe(ts[i - 50], xs[i - 50], ts[i + 60], xs[i + 60])
    assert lr.measured == 4 and lr.rejected == 1
    assert "from 4 bounces (1 rejected)" in lr.summary()


def test_one_odd_bounce_does_not_move_the_model_three_that_agree_do() -> None:
    """The model is the weighted median of the prior (two bounces' worth) and the measurements."""
    lr = BounceLearner(BounceLearnConfig(), BallModel())
    odd = dataclasses.replace(BallModel(), restitution=0.86)
    ts, xs = _flight(odd, X0, 1.6)
    i = int(np.argmax(np.diff(np.sign(xs[:, 5])) > 0))
    assert lr.observe(ts[i - 50], xs[i - 50], ts[i + 60], xs[i + 60])
    assert lr.means()[0] == pytest.approx(0.71, abs=1e-9)
    assert lr.stds()[0] > 0.06  # but the belief is less sure
    for _ in range(2):
        lr.observe(ts[i - 50], xs[i - 50], ts[i + 60], xs[i + 60])
    assert lr.means()[0] == pytest.approx(0.86, abs=0.01)
