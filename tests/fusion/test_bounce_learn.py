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


# A launcher's topspin ball on a gripping floor (the lab's): slow and steep enough for the floor to grip.
X_TOP = np.array([7.5, 0.0, 1.3, -4.3, -0.6, 5.2, 0.0, 0.0, 0.0])


def _topspin(x0: np.ndarray, spin: float) -> np.ndarray:
    from esther_fusion.bounce_learn import across_axis

    x = x0.copy()
    x[6:9] = spin * across_axis(x[3:6])
    return x


def test_a_gripping_bounce_gives_back_the_spin_it_turned_into_speed() -> None:
    from esther_fusion.bounce_learn import across_axis, measure_spin

    ts, xs = _flight(BallModel(), _topspin(X_TOP, 180.0), 2.0)
    i = int(np.argmax(np.diff(np.sign(xs[:, 5])) > 0))
    pre, post = xs[i - 50].copy(), xs[i + 60]
    pre[6:9] = 30.0 * across_axis(pre[3:6])  # the estimate before the bounce: the lift hid most of it
    w = measure_spin((ts[i - 50], pre), (ts[i + 60], post), BallModel(), BounceLearnConfig(), spin_std=100.0)
    assert w is not None and abs(w - 180.0) < 8.0  # the grip share (+-0.12) takes a little of it
    # an estimate sure of its spin (a flat court ball's lift shows it): the grip takes more of the difference
    w_sure = measure_spin((ts[i - 50], pre), (ts[i + 60], post), BallModel(), BounceLearnConfig(), spin_std=20.0)
    assert w_sure is not None and 30.0 < w_sure < w - 20.0


def test_a_sliding_bounce_says_nothing_of_the_spin() -> None:
    from esther_fusion.bounce_learn import measure_spin

    ts, xs = _flight(COURT, X0, 1.6)  # fast and flat: slides throughout
    i = int(np.argmax(np.diff(np.sign(xs[:, 5])) > 0))
    assert measure_spin((ts[i - 50], xs[i - 50]), (ts[i + 60], xs[i + 60]), BallModel(), BounceLearnConfig()) is None


def test_the_spin_population_needs_three_flights_and_rejects_an_odd_one() -> None:
    from esther_fusion.bounce_learn import SpinBelief

    sb = SpinBelief(prior_std=100.0, min_flights=3, min_std=15.0, outlier_sigma=4.0)
    assert sb.add(170.0) and sb.add(176.0) and sb.prior() is None
    assert sb.add(173.0)
    got = sb.prior()
    assert got is not None and got[0] == pytest.approx(173.0) and 15.0 <= got[1] < 20.0
    assert not sb.add(-20.0) and sb.rejected == 1  # a slice (or a racket touch) among topspin balls
    wide = SpinBelief(prior_std=100.0, min_flights=3, min_std=15.0, outlier_sigma=4.0)
    for v in (-150.0, 0.0, 150.0):
        wide.add(v)
    assert wide.prior() is None  # no narrower than the start prior: nothing to learn


def test_the_fusion_learns_a_launchers_topspin_and_predicts_the_bounce_with_it() -> None:
    """Five flights with 180 rad/s of topspin: from the second on the spin is the population's
    before the bounce, and the crossing is predicted within 30 ms at 60% of the flight."""
    rng = np.random.default_rng(5)
    model = BallModel()
    fusion = Fusion(model)
    R = np.diag([0.01**2, 0.01**2, 0.04**2])
    errors = []
    for flight in range(5):
        x0 = _topspin(X_TOP, 180.0 + rng.normal(0.0, 5.0))
        ts, xs = _flight(model, x0, 1.9)
        i_cross = int(np.argmax(xs[:, 0] < 0.0))
        t0 = 10.0 * flight
        k_eval = int(0.6 * i_cross)
        for k in range(0, len(ts), 4):  # 125 Hz of fixes
            if k > i_cross:
                break
            fusion.ingest(Fix("rig1", 1000 * flight + k, t0 + ts[k], xs[k, :3] + rng.normal(0.0, [0.01, 0.01, 0.04]),
                              R, 8.0))
            if k <= k_eval < k + 4:
                got = fusion.predict_plane(t0 + ts[k], 0.0)
                assert got is not None
                _, start, c, _ = got
                errors.append(start + c.t - (t0 + ts[i_cross]))
    assert fusion.spin is not None and len(fusion.spin.values) >= 4
    assert abs(fusion.spin.mean() - 180.0) < 10.0
    assert fusion.cfg.spin_prior is not None
    assert all(abs(e) < 0.03 for e in errors[1:]), errors
    assert abs(errors[0]) > 0.1, errors  # the first flight, unlearned, is predicted late
