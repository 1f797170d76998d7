"""Track start, gating, gap reset, racket contact, late fixes, and hostile input."""

from __future__ import annotations

import math
from functools import lru_cache

import numpy as np
import pytest
from flightlib import Truth, crossing, fly, sample
from hypothesis import given, settings
from hypothesis import strategies as st

from esther_fusion.tracker import Fix, Fusion, TrackerConfig

R_ANISO = np.diag([0.01**2, 0.015**2, 0.05**2])


@lru_cache(maxsize=8)
def flight(kind: str = "flat") -> Truth:
    spin = {"flat": (0.0, 0.0, 0.0), "top": (0.0, -125.0, 0.0), "slice": (0.0, 110.0, 0.0)}[kind]
    return fly([8.5, 0.1, 1.0], [-8.0, 0.3, 3.5], spin, duration=2.0)


def fixes(tr: Truth, t_end: float, *, seed: int = 0, rate_hz: float = 150.0, R: np.ndarray = R_ANISO,
          t_start: float = 0.0, seq0: int = 0) -> list[Fix]:
    rng = np.random.default_rng(seed)
    out = []
    L = np.linalg.cholesky(R)
    for k, t in enumerate(np.arange(t_start, t_end, 1.0 / rate_hz)):
        out.append(Fix(f"r{k % 6}", seq0 + k, float(t), sample(tr, float(t)) + L @ rng.standard_normal(3), R))
    return out


def run(fs: list[Fix]) -> Fusion:
    f = Fusion()
    for x in fs:
        f.ingest(x)
    return f


def test_track_starts_from_the_first_fixes_with_their_velocity() -> None:
    for v0 in ([-8.0, 0.3, 3.5], [-12.0, -1.0, 2.0]):
        tr = fly([8.5, 0.1, 1.0], v0, (0.0, 0.0, 0.0), duration=0.3)
        f = Fusion()
        for i, x in enumerate(fixes(tr, 0.25)):
            f.ingest(x)
            if i == 2:
                assert f.track is None  # three fixes are not enough
        assert f.track is not None
        got = f.state_at(0.2)
        assert got is not None
        v, sd = got[1].x[3:6], np.sqrt(np.diag(got[1].P))[3:6]
        assert np.all(np.abs(v - tr.v[np.searchsorted(tr.t, 0.2)]) < 4 * sd)
        assert np.all(sd < 0.5)


def test_prediction_converges_to_the_true_crossing() -> None:
    tr = flight()
    tc, pc = crossing(tr, 0.5)
    f = run(fixes(tr, 0.9 * tc))
    got = f.predict_plane(0.9 * tc, 0.5)
    assert got is not None
    track, t0, c, _ = got
    assert c.crosses and track.bounced
    assert abs(t0 + c.t - tc) < 0.02
    assert np.linalg.norm(c.point[1:] - pc[1:]) < 0.06


def test_outliers_are_gated_counted_and_harmless() -> None:
    tr = flight()
    clean = fixes(tr, 0.9)
    bad = [Fix("r9", 1000 + i, x.stamp + 1e-4, x.z + np.array([0.0, 1.0, 0.5]), x.R)
           for i, x in enumerate(clean[30::20])]
    mixed = sorted(clean + bad, key=lambda x: x.stamp)
    f_clean, f_mixed = run(clean), run(mixed)
    assert f_mixed.state.counters.gated == len(bad)
    assert f_mixed.state.counters.contacts == 0
    a, b = f_clean.state.track, f_mixed.state.track
    assert a is not None and b is not None and a.flight_id == b.flight_id == 1
    assert np.allclose(a.g.x[:6], b.g.x[:6], atol=1e-6)


def test_a_ball_unseen_for_a_while_coasts_and_its_fixes_rejoin_the_track() -> None:
    """A lob above the rigs' views: 0.4 s without a fix, the place still known to a few cm."""
    tr = flight()
    f = run(fixes(tr, 0.5))
    got = f.state_at(0.85)
    assert got is not None and got[0].flight_id == 1
    e = got[1].x[:3] - sample(tr, 0.85)
    assert np.linalg.norm(e) < 0.15 and float(e @ np.linalg.solve(got[1].P[:3, :3], e)) < 16.3  # and as sure as it says
    assert float(np.max(np.diag(got[1].P)[:3])) < f.cfg.lost_std_m**2
    for x in fixes(tr, 1.0, t_start=0.9, seq0=10_000):
        f.ingest(x)
    assert f.track is not None and f.track.flight_id == 1
    assert f.state.counters.tracks_lost == 0 and f.state.counters.tracks_started == 1


def test_a_gap_ends_the_track_and_the_next_ball_is_a_new_flight() -> None:
    """Lost after max_coast_s unseen, or once the place it predicts is vaguer than lost_std_m."""
    from esther_fusion.ekf import NoiseModel

    tr = flight()
    f = run(fixes(tr, 0.5))
    assert f.track is not None and f.track.flight_id == 1
    assert f.state_at(0.5 + f.cfg.max_coast_s + 0.05) is None  # the readout stops, before any new fix
    ball2 = fly([8.5, -0.5, 1.0], [-8.0, 0.2, 3.5], (0.0, 0.0, 0.0), t0=2.2, duration=0.5)
    for x in fixes(ball2, 2.6, t_start=2.2, seq0=10_000):
        f.ingest(x)
    assert f.track is not None and f.track.flight_id == 2
    assert f.state.counters.tracks_lost == 1
    # A fix a day later ends the track at once, without predicting the flight across the day.
    late = Fix("r0", 99_999, 86_400.0, np.array([8.0, 0.0, 1.0]), R_ANISO)
    f.ingest(late)
    assert f.state.counters.tracks_lost == 2
    # A model that knows the flight less well: 0.4 s unseen is too long.
    vague = Fusion(noise=NoiseModel(accel_psd=20.0))
    for x in fixes(tr, 0.5):
        vague.ingest(x)
    assert vague.state_at(0.6) is not None and vague.state_at(0.85) is None
    for x in fixes(tr, 1.0, t_start=0.9, seq0=10_000):
        vague.ingest(x)
    assert vague.track is not None and vague.track.flight_id == 2 and vague.state.counters.tracks_lost == 1


def test_racket_contact_starts_a_new_flight() -> None:
    tr = flight()
    t_hit = 1.0
    i = int(np.searchsorted(tr.t, t_hit))
    back = fly(tr.p[i], [9.0, -0.5, 3.0], (0.0, -60.0, 0.0), t0=t_hit, duration=0.5)
    fs = fixes(tr, t_hit) + fixes(back, t_hit + 0.3, t_start=t_hit + 1 / 150, seq0=5000)
    f = run(fs)
    assert f.state.counters.contacts == 1
    assert f.track is not None and f.track.flight_id == 2
    got = f.state_at(t_hit + 0.3)
    assert got is not None
    assert got[1].x[3] > 7.0  # the return goes toward the net


def test_rewind_and_replay_equals_in_order_arrival() -> None:
    tr = flight()
    fs = fixes(tr, 1.2, seed=4)
    rng = np.random.default_rng(9)
    arrival = [x.stamp + rng.uniform(0.04, 0.10) for x in fs]  # Wi-Fi: 40-100 ms late, any order
    shuffled = [fs[i] for i in np.argsort(arrival, kind="stable")]
    assert shuffled != fs
    a, b = run(fs), run(shuffled)
    assert b.counts.late > 0 and b.counts.too_old == 0
    ta, tb = a.state.track, b.state.track
    assert ta is not None and tb is not None
    assert ta.t == tb.t and ta.detections == tb.detections
    assert np.allclose(ta.g.x, tb.g.x, rtol=0, atol=1e-9)
    assert np.allclose(ta.g.P, tb.g.P, rtol=0, atol=1e-12)
    assert a.state.counters == b.state.counters


def test_fixes_older_than_the_history_are_dropped_and_counted() -> None:
    tr = flight()
    fs = fixes(tr, 1.0)
    f = run(fs)
    late = Fix("r0", 99_999, fs[-1].stamp - 0.7, fs[0].z, fs[0].R)
    assert not f.ingest(late)
    assert f.counts.too_old == 1


def test_duplicates_are_rejected_and_counted() -> None:
    tr = flight()
    fs = fixes(tr, 0.6)
    f = run(fs + fs[-5:])
    assert f.counts.duplicate == 5
    assert f.state.counters.fused == run(fs).state.counters.fused


def test_confident_flag_follows_its_criterion() -> None:
    tr = flight()
    tc, _ = crossing(tr, 0.5)
    f = Fusion()
    for x in fixes(tr, 0.9 * tc):
        f.ingest(x)
        got = f.predict_plane(x.stamp, 0.5)
        if got is None:
            continue
        track, _, c, conf = got
        sd = math.sqrt(max(np.linalg.eigvalsh(c.cov_tyz[1:, 1:])))
        expect = (c.crosses and track.detections >= f.cfg.min_detections_confident
                  and sd <= f.cfg.confident_point_std_m and math.sqrt(c.cov_tyz[0, 0]) <= f.cfg.confident_time_std_s)
        assert conf == expect
    assert conf  # late in a clean flight it is sure
    # Vague rigs (0.5 m everywhere): never sure, however many fixes.
    f = run(fixes(tr, 0.9 * tc, R=np.eye(3) * 0.25))
    got = f.predict_plane(0.9 * tc, 0.5)
    assert got is None or not got[3]


@pytest.mark.parametrize("kind", ["top", "slice"])
def test_spin_is_estimated_with_the_right_sign(kind: str) -> None:
    tr = flight(kind)
    f = run(fixes(tr, 0.7, R=np.eye(3) * 0.005**2))
    assert f.track is not None
    wy = f.track.g.x[7]
    assert (wy < -30.0) if kind == "top" else (wy > 30.0)


_NAN = float("nan")
_kinds = st.sampled_from(["ok", "nan_pos", "nan_cov", "inf_stamp", "absurd_pos", "neg_cov", "huge_cov",
                          "asym_cov", "dup", "old"])


@settings(max_examples=40, deadline=None)
@given(st.lists(st.tuples(_kinds, st.integers(0, 10_000)), min_size=1, max_size=60), st.randoms())
def test_hostile_input_never_crashes_and_every_rejection_is_counted(ops, rnd) -> None:
    base = fixes(flight(), 0.6)
    f = Fusion()
    sent: list[Fix] = []
    good: list[Fix] = []
    expected_bad = 0
    for kind, k in ops:
        x = base[k % len(base)]
        x = Fix(x.rig_id, 100_000 + len(sent), x.stamp, x.z, x.R)
        if kind == "nan_pos":
            x = Fix(x.rig_id, x.seq, x.stamp, np.array([_NAN, 0.0, 1.0]), x.R)
        elif kind == "nan_cov":
            x = Fix(x.rig_id, x.seq, x.stamp, x.z, np.full((3, 3), _NAN))
        elif kind == "inf_stamp":
            x = Fix(x.rig_id, x.seq, math.inf, x.z, x.R)
        elif kind == "absurd_pos":
            x = Fix(x.rig_id, x.seq, x.stamp, np.array([1e6, -3e5, 2e4]), x.R)
        elif kind == "neg_cov":
            x = Fix(x.rig_id, x.seq, x.stamp, x.z, -np.eye(3))
        elif kind == "huge_cov":
            x = Fix(x.rig_id, x.seq, x.stamp, x.z, np.eye(3) * 1e6)
        elif kind == "asym_cov":
            x = Fix(x.rig_id, x.seq, x.stamp, x.z, x.R + np.array([[0, 1e-3, 0], [0, 0, 0], [0, 0, 0]]))
        elif kind == "dup" and good:
            x = rnd.choice(good)
        elif kind == "old" and math.isfinite(f.newest):
            x = Fix(x.rig_id, x.seq, f.newest - 10.0, x.z, x.R)
        bad = kind not in ("ok", "dup", "old")
        expected_bad += bad
        f.ingest(x)
        sent.append(x)
        if not bad:
            good.append(x)
        got = f.predict_plane(max(f.newest, 0.0), 0.5)
        if got is not None:
            assert np.all(np.isfinite(got[2].cov_tyz))
    c = f.counts
    assert c.invalid == expected_bad
    accepted = len(sent) - c.invalid - c.duplicate - c.too_old
    k = f.state.counters
    # every accepted fix is fused, gated, or still waiting to start a track (or pruned with it)
    assert accepted >= 0 and k.fused + k.gated <= accepted + c.replayed


def test_a_rigs_constant_bias_is_learned_and_removed() -> None:
    tr = flight()
    fs = fixes(tr, 0.9, R=np.eye(3) * 0.005**2)
    off = np.array([0.0, 0.06, 0.0])
    biased = [Fix(x.rig_id, x.seq, x.stamp, x.z + off if x.rig_id == "r0" else x.z, x.R) for x in fs]
    on, off_ = Fusion(), Fusion(cfg=TrackerConfig(self_calibrate=False))
    for x in biased:
        on.ingest(x)
        off_.ingest(x)
    N, s = on.state.rig_bias["r0"]
    b = np.linalg.solve(N, s)[:3]
    assert b[1] > 0.03 and abs(b[0]) < 0.02 and abs(b[2]) < 0.02
    truth_y = sample(tr, 0.9)[1]
    ta, tb = on.state_at(0.9), off_.state_at(0.9)
    assert ta is not None and tb is not None
    assert abs(ta[1].x[1] - truth_y) < abs(tb[1].x[1] - truth_y)


def test_what_the_rigs_biases_share_is_not_applied() -> None:
    """A shift of every rig at once is a shift of the track, which innovations cannot tell from the
    track's own lag: learned biases that share +3 cm along x (as court-8m's drifted to, each flight
    adding to it) move no fix by it; what is one rig's own still is."""
    from esther_fusion.tracker import TrackState

    tr = flight()
    fs = fixes(tr, 0.6, R=np.eye(3) * 0.005**2)
    common, own = np.array([0.03, 0.0, 0.0]), np.array([0.0, 0.04, 0.0])

    def primed(shared: np.ndarray) -> Fusion:
        f = Fusion()
        st = TrackState()
        for k in range(6):
            b = shared + (own if k == 0 else 0.0)
            N = np.eye(3) / 0.001**2  # learned to a millimetre: nothing the flight adds moves it
            st.rig_bias[f"r{k}"] = (N, N @ b)
            st.rig_bias_est[f"r{k}"] = b
        f.state = st
        for x in fs:
            f.ingest(x)
        return f

    a, b = primed(common), primed(np.zeros(3))
    ga, gb = a.state_at(0.6), b.state_at(0.6)
    assert ga is not None and gb is not None
    assert np.allclose(ga[1].x[:3], gb[1].x[:3], atol=2e-3)
    # r0's own 4 cm is removed (the other five rigs' share of it, -4/6 cm, is the common mean's)
    assert abs(ga[1].x[1] - sample(tr, 0.6)[1]) < 0.015


def _prior_off_heading(g, cfg, deg: float) -> np.ndarray:
    """The start prior's spin covariance on axes ``deg`` off the heading of ``g``."""
    from esther_fusion.bounce_learn import across_axis

    a = across_axis(g.x[3:6])
    h = np.array([a[1], -a[0], 0.0])
    c, s = np.cos(np.radians(deg)), np.sin(np.radians(deg))
    a0, h0 = c * a + s * h, c * h - s * a
    up = np.array([0.0, 0.0, 1.0])
    return (cfg.init_spin_std_radps**2 * np.outer(a0, a0) + cfg.init_side_spin_std_radps**2 * np.outer(up, up)
            + cfg.init_rifle_spin_std_radps**2 * np.outer(h0, h0))


@pytest.mark.parametrize("population", [None, (170.0, 20.0)])
def test_anchoring_swaps_the_start_spin_prior_exactly(population) -> None:
    """Before any fix the swap is exact: the spin's mean and covariance become the prior on the
    heading's axes (the session's population across the path when there is one), and nothing else
    moves."""
    from esther_fusion.ekf import Gaussian
    from esther_fusion.tracker import StartSpin, TrackerConfig, anchor_spin, spin_prior_on

    cfg = TrackerConfig(spin_prior=population)
    x = np.zeros(9)
    x[3:6] = [-4.0, -1.0, 3.0]
    P = np.eye(9) * 0.01
    P[0, 3] = P[3, 0] = 0.004
    g = Gaussian(x, P)
    P[6:9, 6:9] = _prior_off_heading(g, cfg, 25.0)
    g = Gaussian(x, P)
    out, _ = anchor_spin(g, StartSpin.of(g), cfg)
    m1, P1 = spin_prior_on(x[3:6], cfg)
    assert np.allclose(out.x[6:9], m1, atol=1e-9)
    assert np.allclose(out.P[6:9, 6:9], P1, rtol=1e-9, atol=1e-6)
    assert np.allclose(out.x[:6], x[:6]) and np.allclose(out.P[:6, :6], P[:6, :6])
    assert np.allclose(out.P[:6, 6:9], 0.0, atol=1e-9)


def test_anchoring_mid_flight_agrees_with_a_filter_started_on_the_right_axes() -> None:
    """One form against another: a track whose start prior was 25 degrees off the heading, swapped
    onto the heading's axes after 20 fixes, against the same track started on those axes."""
    from esther_fusion.dynamics import BallModel
    from esther_fusion.ekf import Gaussian, NoiseModel
    from esther_fusion.tracker import StartSpin, Track, TrackState, fit_start, process, spin_prior_on

    tr = flight("top")
    fs = fixes(tr, 0.6, R=np.diag([0.01**2, 0.01**2, 0.02**2]))
    model, noise = BallModel(), NoiseModel()
    cfg = TrackerConfig(spin_anchor_max_fixes=24, spin_anchor_heading_std_rad=1e-6)
    got = fit_start(fs[:4], model, cfg)
    assert got is not None
    g0 = got[0]
    truth_v = tr.v[np.searchsorted(tr.t, fs[3].stamp)]
    off = g0.P.copy()
    off[6:9, 6:9] = _prior_off_heading(g0, cfg, 25.0)
    right = g0.P.copy()
    right[6:9, 6:9] = spin_prior_on(truth_v, cfg)[1]
    a = TrackState(track=Track(Gaussian(g0.x, off), fs[3].stamp, 1, 4, False, fs[3].stamp,
                               start_spin=StartSpin.of(Gaussian(g0.x, off))))
    b = TrackState(track=Track(Gaussian(g0.x, right), fs[3].stamp, 1, 4, False, fs[3].stamp, spin_anchored=True))
    c = TrackState(track=Track(Gaussian(g0.x, off), fs[3].stamp, 1, 4, False, fs[3].stamp, spin_anchored=True))
    for f in fs[4:]:
        for st_ in (a, b, c):
            process(st_, f, model, noise, cfg)
    assert a.track is not None and b.track is not None and c.track is not None
    assert a.track.spin_anchored  # and still carrying its start spin: the heading is never known to 1e-6
    assert not (a.track.bounced or b.track.bounced)
    va = a.track.g.x[3:6]
    h = np.array([va[0], va[1], 0.0]) / np.hypot(va[0], va[1])
    wa, wb, wc = (s_.track.g.x[6:9] for s_ in (a, b, c))
    # the swapped track holds no rifle spin the bounce would throw sideways; the one left off does
    assert abs(float(h @ wa)) < 3.0 and abs(float(h @ wc)) > 10.0
    assert np.allclose(wa, wb, atol=3.0)
    sa, sb = np.sqrt(np.diag(a.track.g.P)), np.sqrt(np.diag(b.track.g.P))
    assert np.allclose(sa, sb, rtol=0.1)
    assert np.allclose(a.track.g.x[:6], b.track.g.x[:6], atol=2e-3)


def test_a_spin_prior_put_on_an_uncertain_heading_is_put_again_as_the_heading_improves() -> None:
    """The original noise model's lab launcher: 180 rad/s of topspin, fixes 0.2 m off, the heading
    still ~0.1 rad uncertain after the 40 fixes that anchor the prior. Anchored once, the session's
    topspin sits on that wrong axis (rifle spin the bounce throws sideways, tens of rad/s); put again
    as the heading improves, it follows the true axis."""
    from esther_fusion.bounce_learn import across_axis
    from esther_fusion.dynamics import BallModel
    from esther_fusion.ekf import NoiseModel
    from esther_fusion.tracker import TrackState, process

    v0 = np.array([-4.3, -0.6, 5.1])
    tr = fly([7.5, 0.0, 1.3], v0, tuple(-180.0 * across_axis(v0)), duration=1.0)
    R = np.eye(3) * 0.2**2
    rifle: dict[float, list[float]] = {0.7: [], 1e-9: []}
    for seed in range(8):
        fs = fixes(tr, 0.9, seed=seed, R=R)
        for ratio, errs in rifle.items():
            cfg = TrackerConfig(spin_prior=(180.0, 20.0), spin_reanchor_ratio=ratio, self_calibrate=False)
            st_ = TrackState()
            for f in fs:
                process(st_, f, BallModel(), NoiseModel(), cfg)
            assert st_.track is not None and st_.track.spin_anchored and not st_.track.bounced
            a = across_axis(tr.v[np.searchsorted(tr.t, fs[-1].stamp)])
            errs.append(float(np.array([a[1], -a[0], 0.0]) @ st_.track.g.x[6:9]))
    again, once = (float(np.sqrt(np.mean(np.square(rifle[r])))) for r in (0.7, 1e-9))
    assert again < 8.0 and once > 2.0 * again, (again, once)
