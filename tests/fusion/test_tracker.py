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


def test_a_gap_ends_the_track_and_the_next_ball_is_a_new_flight() -> None:
    tr = flight()
    first = fixes(tr, 0.5)
    second = fixes(tr, 1.0, t_start=0.9, seq0=10_000)  # nothing for 0.4 s > gap_s
    f = run(first)
    assert f.track is not None and f.track.flight_id == 1
    assert f.state_at(0.85) is None  # the readout stops after the gap, before any new fix
    for x in second:
        f.ingest(x)
    assert f.track is not None and f.track.flight_id == 2
    assert f.state.counters.tracks_lost == 1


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


def test_anchoring_replaces_the_start_spin_prior_by_the_population() -> None:
    """In information form: a start prior N(0, s0^2) across the path becomes N(mean, std^2), the
    rifle spin is held near zero along the heading now known, and nothing else moves."""
    from esther_fusion.bounce_learn import across_axis
    from esther_fusion.ekf import Gaussian
    from esther_fusion.tracker import TrackerConfig, anchor_spin

    cfg = TrackerConfig(spin_prior=(170.0, 20.0))
    x = np.zeros(9)
    x[3:6] = [-4.0, -1.0, 3.0]
    a = across_axis(x[3:6])
    h = np.array([a[1], -a[0], 0.0])
    up = np.array([0.0, 0.0, 1.0])
    P = np.eye(9) * 0.01
    # the start prior, on axes 25 degrees off the heading now known
    c, s = np.cos(np.radians(25.0)), np.sin(np.radians(25.0))
    a0, h0 = c * a + s * h, c * h - s * a
    P[6:9, 6:9] = (cfg.init_spin_std_radps**2 * np.outer(a0, a0) + cfg.init_side_spin_std_radps**2 * np.outer(up, up)
                   + 60.0**2 * np.outer(h0, h0))
    g = anchor_spin(Gaussian(x, P), cfg)
    assert float(a @ g.x[6:9]) == pytest.approx(170.0, rel=0.1)
    assert abs(float(h @ g.x[6:9])) < 0.2 * cfg.init_rifle_spin_std_radps * 170.0 / 20.0
    assert np.sqrt(float(a @ g.P[6:9, 6:9] @ a)) < 21.0
    assert np.sqrt(float(h @ g.P[6:9, 6:9] @ h)) < cfg.init_rifle_spin_std_radps
    assert np.allclose(g.x[:6], x[:6]) and np.allclose(g.P[:6, :6], P[:6, :6])
    # without the rotation the across part is exact: N(0, s0^2) -> N(170, 20^2)
    P[6:9, 6:9] = (cfg.init_spin_std_radps**2 * np.outer(a, a) + cfg.init_side_spin_std_radps**2 * np.outer(up, up)
                   + cfg.init_rifle_spin_std_radps**2 * np.outer(h, h))
    g = anchor_spin(Gaussian(x, P), cfg)
    assert float(a @ g.x[6:9]) == pytest.approx(170.0, abs=1e-6)
    assert float(a @ g.P[6:9, 6:9] @ a) == pytest.approx(400.0, rel=1e-6)
