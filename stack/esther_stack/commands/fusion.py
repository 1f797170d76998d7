"""``esther replay`` (the fusion on a recorded detection log, in virtual time) and
``esther bench rollout`` (prediction error at the hitting plane against the Cramer-Rao bound)."""

from __future__ import annotations

import functools
import json
import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any

import numpy as np
import typer

from esther_stack.cli import app, bench_app, fail

# ---------------------------------------------------------------------------------------------
# esther replay


@dataclass
class ReplayResult:
    lines: int
    detections: int
    bad_lines: int
    predictions: int
    rejected: int
    errors: list[str]


def read_detections(path: Path) -> tuple[list[Any], int, list[str]]:
    """Parse a JSONL detection log: (detections sorted by arrival, bad lines, first errors).

    Each line is a BallDetection in the schema's JSON; ``seq`` may be missing (numbered per rig in
    file order) and ``received`` defaults to ``stamp``.
    """
    from esther_shared.schemas import BallDetection, MessageError, decode

    out: list[Any] = []
    bad = 0
    errors: list[str] = []
    seqs: dict[str, int] = {}
    with path.open() as fh:
        for n, line in enumerate(fh, 1):
            if not line.strip():
                continue
            try:
                obj = json.loads(line)
                if not isinstance(obj, dict):
                    raise ValueError("not a JSON object")
                rig = obj.get("rig_id")
                if isinstance(rig, str):  # number the rig's frames in file order where seq is absent
                    k = seqs.get(rig, 0)
                    seqs[rig] = k + 1
                    obj.setdefault("seq", k)
                if obj.get("received") is None and "stamp" in obj:
                    obj["received"] = obj["stamp"]
                out.append(decode(BallDetection, json.dumps(obj, allow_nan=True)))
            except (ValueError, MessageError) as exc:
                bad += 1
                if len(errors) < 5:
                    errors.append(f"line {n}: {exc}")
    out.sort(key=lambda d: d.received)
    return out, bad, errors


def run_replay(detections_path: Path, plane_x: float, out_path: Path, rate_hz: float = 100.0,
               trajectory: bool = True) -> ReplayResult:
    """Run FusionNode in the deterministic harness; each detection arrives at its ``received`` time."""
    from esther_fusion.node import FusionNode
    from esther_shared.keys import Keys
    from esther_shared.schemas import BallPrediction, encode
    from esther_stack.harness import Harness

    dets, bad, errors = read_detections(detections_path)
    if not dets:
        out_path.write_text("")
        return ReplayResult(bad, 0, bad, 0, 0, errors)
    t0 = float(dets[0].received) - 0.05
    h = Harness(seed=0, start_s=t0, record=False)
    node = h.add(FusionNode, plane_x_m=plane_x, output_rate_hz=rate_hz)
    keys = Keys()
    bus = h.bus("replay")
    pubs: dict[str, Any] = {}
    preds: list[BallPrediction] = []
    bus.subscribe(keys.ball_prediction, lambda m, k: preds.append(m))
    for d in dets:
        pub = pubs.get(d.rig_id) or pubs.setdefault(d.rig_id, bus.publisher(keys.detection(d.rig_id)))
        h.scheduler.call_at(float(d.received), functools.partial(pub.put, d))
    h.run_until(float(dets[-1].received) + 0.5)
    with out_path.open("w") as fh:
        for p in preds:
            if not trajectory:
                p = p.model_copy(update={"trajectory": ()})
            fh.write(encode(p).decode() + "\n")
    rejected = node.rejected_total()
    h.stop()
    return ReplayResult(len(dets) + bad, len(dets), bad, len(preds), rejected, errors)


@app.command()
def replay(
    detections: Annotated[Path, typer.Argument(help="JSONL, one BallDetection per line (rig_id, stamp, "
                                                    "received, position, covariance, ...)")],
    plane_x: Annotated[float, typer.Option("--plane-x", help="x of the hitting plane, m")],
    out: Annotated[Path, typer.Option("--out", help="JSONL of BallPrediction, one per output tick")],
    rate_hz: Annotated[float, typer.Option("--rate-hz", help="output rate")] = 100.0,
    no_trajectory: Annotated[bool, typer.Option("--no-trajectory", help="leave the sampled path out")] = False,
) -> None:
    """Run the fusion on a recorded detection log in virtual time and write its predictions."""
    if not detections.exists():
        raise fail(f"no such file: {detections}")
    if not (math.isfinite(plane_x) and rate_hz > 0):
        raise fail("--plane-x must be finite and --rate-hz positive")
    r = run_replay(detections, plane_x, out, rate_hz, trajectory=not no_trajectory)
    for e in r.errors:
        typer.echo(f"skipped {e}", err=True)
    if r.detections == 0:
        raise fail(f"no valid detection in {detections} ({r.bad_lines} unreadable lines)")
    typer.echo(f"{r.detections} detections ({r.bad_lines} unreadable lines skipped, {r.rejected} rejected by the "
               f"fusion) -> {r.predictions} predictions in {out}", err=True)


# ---------------------------------------------------------------------------------------------
# esther bench rollout

FRACTIONS = tuple(round(0.10 + 0.05 * i, 2) for i in range(18))  # 10% .. 95% of the flight
KINDS = {"flat": None, "topspin": 20.0, "slice": -20.0}  # rev/s about the axis across the path
RIG_RATE_HZ = 25.0  # each rig (REFERENCE: 25 Hz, < 100 ms to the computer)
LATENCY_S = (0.04, 0.10)  # Wi-Fi: 40-100 ms late, hence out of order across rigs
# Fisher-information priors (one sigma) for the bound. Launch velocity, drag and lift: the
# scenario's own population. Spin: the population of flat, topspin and slice launches together
# (0 +- 25 rev/s across the path; sidespin and rifle spin as the feeder's). Release point and
# bounce: the feeder's point and the surface are fixed in the simulation but unknown to any
# estimator, so the fusion's own priors (1 m; e +- 0.04, mu +- 0.06, grip +- 0.2) stand in.
PRIOR_POSITION_M = 1.0
PRIOR_SPIN_ACROSS_RADPS = 2 * math.pi * 16.0
PRIOR_DRAG_COEFF = 0.027  # C_D 0.024 and the mass and diameter ranges, as one effective drag
PRIOR_LIFT_SCALE = 0.08
PRIOR_BOUNCE = (0.04, 0.06, 0.2)  # vertical COR, sliding friction, tangential COR at grip
CAL_POS_STD_M = 0.01 / math.sqrt(3.0)
CAL_ROT_STD_RAD = math.radians(0.2) / math.sqrt(3.0)
CLOCK_STD_S = 0.002
N_PHYS = 14  # p0 (3), v0 (3), spin (3), C_D, lift scale, e, mu, e_t


@dataclass
class _Traj:
    kind: str
    launch: Any
    t_cross: float
    y: float
    z: float
    T: float  # flight time from launch to the plane


def _rig_geometries(layout: str) -> tuple[list[Any], str]:
    """The simulated court's rigs (layout file) as the measurement model's geometries."""
    from esther_shared.config import ConfigError
    from esther_sim.measure import RigGeometry, court_layout

    try:
        from esther_sim.render import load_rigs  # type: ignore[attr-defined,unused-ignore]

        rigs = load_rigs(layout)
        return [RigGeometry(r.id, r.pose, focal_px=r.left.fx, baseline_m=r.baseline_m) for r in rigs], layout
    except (ImportError, ConfigError, OSError, ValueError, AttributeError):
        return court_layout(), "measure.court_layout (no layout file)"


def _flight(theta: np.ndarray, launch: Any, sc: Any) -> Any:
    """The simulated court's own flight for physical parameters ``theta``."""
    from esther_sim.ball import BallFlight, BallParams, FlightSettings
    from esther_sim.bounce import Surface, court_hall, lab_hall

    s0 = sc.hall().surface
    # An orthotropic floor's lateral recoil is held at its value (the bound's unknowns are the
    # restitution, the friction and the along-court recoil).
    surf = Surface(s0.name, cor_vertical=float(theta[11]), friction=float(theta[12]),
                   tangential_cor=float(min(max(theta[13], 0.0), 1.0)),
                   tangential_cor_lateral=s0.tangential_cor_lateral)
    hall = court_hall(surf) if sc.venue == "court" else lab_hall(surf, sc.feeder_x_m)
    ball = BallParams(mass_kg=launch.mass_kg, radius_m=launch.radius_m, drag_coefficient=float(theta[9]),
                      lift_scale=float(theta[10]))
    return BallFlight(launch.t, theta[0:3], theta[3:6], theta[6:9], ball=ball, hall=hall, air=sc.air_model(),
                      settings=FlightSettings(watch_planes_x=(sc.plane_x_m,)))


def _theta0(launch: Any, sc: Any) -> np.ndarray:
    s0 = sc.hall().surface
    return np.array([*launch.position, *launch.velocity, *launch.spin, launch.drag_coefficient, launch.lift_scale,
                     s0.cor_vertical, s0.friction, s0.tangential_cor], dtype=float)


def _crossing(fl: Any, plane_x: float, t_end: float) -> np.ndarray | None:
    from esther_sim.ball import FlightEventKind

    for ev in fl.advance(t_end):
        if ev.kind == FlightEventKind.CROSS_X and ev.velocity_in[0] < 0.0:
            return np.array([ev.t, ev.position[1], ev.position[2]])
        if ev.kind in (FlightEventKind.NET, FlightEventKind.WALL, FlightEventKind.SETTLE):
            return None
    return None


def _sensitivities(tr: _Traj, sc: Any, times: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """d position(t_k) / d theta (n, 3, 14), d crossing / d theta (3, 14), velocities (n, 3): central differences."""
    th0 = _theta0(tr.launch, sc)
    steps = np.array([1e-4] * 3 + [1e-4] * 3 + [1e-2] * 3 + [1e-4, 1e-4, 1e-4, 1e-4, 1e-4])
    t_end = tr.t_cross + 0.3

    def run(th: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        fl = _flight(th, tr.launch, sc)
        c = _crossing(fl, sc.plane_x_m, t_end)
        pos = np.array([fl.state(float(t)).position for t in times])
        return pos, (c if c is not None else np.full(3, np.nan))

    nom = _flight(th0, tr.launch, sc)
    vel = np.array([nom.state(float(t)).velocity for t in times])
    S = np.zeros((len(times), 3, N_PHYS))
    G = np.zeros((3, N_PHYS))
    for i in range(N_PHYS):
        e = np.zeros(N_PHYS)
        e[i] = steps[i]
        pp, cp = run(th0 + e)
        pm, cm = run(th0 - e)
        S[:, :, i] = (pp - pm) / (2 * steps[i])
        G[:, i] = (cp - cm) / (2 * steps[i])
    return S, G, vel


def _prior_information(tr: _Traj, sc: Any, n_rigs: int) -> np.ndarray:
    fs = sc.feeder
    v = np.array(tr.launch.velocity)
    speed, el, az = tr.launch.speed_mps, tr.launch.elevation_rad, tr.launch.azimuth_rad
    # v = speed (cos el cos az, cos el sin az, sin el): population of speed, elevation, azimuth
    Jv = np.column_stack([
        v / speed,
        speed * np.array([-math.sin(el) * math.cos(az), -math.sin(el) * math.sin(az), math.cos(el)]),
        speed * np.array([-math.cos(el) * math.sin(az), math.cos(el) * math.cos(az), 0.0]),
    ])
    Pv = Jv @ np.diag([max(fs.speed_mps.std, 0.05) ** 2, math.radians(max(fs.elevation_deg.std, 0.5)) ** 2,
                       math.radians(max(fs.azimuth_deg.std, 0.5)) ** 2]) @ Jv.T
    across = np.array([-math.sin(az), math.cos(az), 0.0])
    up = np.array([0.0, 0.0, 1.0])
    along = np.cross(across, up)
    Pw = (PRIOR_SPIN_ACROSS_RADPS**2 * np.outer(across, across)
          + (2 * math.pi * max(fs.sidespin_rps.std, 1.0)) ** 2 * np.outer(up, up)
          + (2 * math.pi * 1.0) ** 2 * np.outer(along, along))
    n = N_PHYS + 7 * n_rigs
    P = np.zeros((n, n))
    P[0:3, 0:3] = np.eye(3) * PRIOR_POSITION_M**2
    P[3:6, 3:6] = Pv
    P[6:9, 6:9] = Pw
    P[9, 9] = PRIOR_DRAG_COEFF**2
    P[10, 10] = PRIOR_LIFT_SCALE**2
    P[11, 11], P[12, 12], P[13, 13] = (s**2 for s in PRIOR_BOUNCE)
    for j in range(n_rigs):
        b = N_PHYS + 7 * j
        P[b:b + 3, b:b + 3] = np.eye(3) * CAL_POS_STD_M**2
        P[b + 3:b + 6, b + 3:b + 6] = np.eye(3) * CAL_ROT_STD_RAD**2
        P[b + 6, b + 6] = CLOCK_STD_S**2
    return np.linalg.inv(P)


def _skew(a: np.ndarray) -> np.ndarray:
    return np.array([[0.0, -a[2], a[1]], [a[2], 0.0, -a[0]], [-a[1], a[0], 0.0]])


def _draw_trajectories(sc: Any, kind: str, n: int, rng: np.random.Generator) -> list[_Traj]:
    from esther_sim.feeder import Dist, Feeder, plane_truth

    spec = sc
    top = KINDS[kind]
    if top is not None:  # 15-25 rev/s of topspin (positive) or slice (negative)
        lo, hi = sorted((top - 5.0 * math.copysign(1, top), top + 5.0 * math.copysign(1, top)))
        fd = sc.feeder.model_copy(update={"topspin_rps": Dist(mean=top, std=3.0, min=lo, max=hi)})
        spec = sc.model_copy(update={"feeder": fd})
    feeder = Feeder(spec, rng)
    out: list[_Traj] = []
    tries = 0
    while len(out) < n and tries < 20 * n:
        tries += 1
        launch = feeder.launch(0.0)
        pt = plane_truth(launch, spec)
        if pt is None or pt.bounces_before > 1:
            continue
        out.append(_Traj(kind, launch, pt.t, pt.y, pt.z, pt.time_from_launch_s))
    return out


def _run_trajectory(tr: _Traj, sc: Any, geos: list[Any], noise: str, rng: np.random.Generator, *,
                    crb: bool) -> dict[str, Any]:
    from esther_fusion.node import fix_of
    from esther_fusion.tracker import Fusion
    from esther_sim.feeder import flight_for
    from esther_sim.measure import NoiseSettings, RigMeasurer

    plane = sc.plane_x_m
    fl = flight_for(tr.launch, sc)
    meas = [RigMeasurer(g, rng, NoiseSettings(model="stereo" if noise == "stereo" else "original")) for g in geos]
    dets: list[tuple[float, float, int, Any]] = []  # (arrival, true capture time, rig, detection)
    for j, m in enumerate(meas):
        t = float(rng.uniform(0.0, 1.0 / RIG_RATE_HZ))
        while t < tr.t_cross:
            st = fl.state(t)
            if st.in_play:
                d = m.measure(t, st.position)
                if d is not None:
                    dets.append((t + float(rng.uniform(*LATENCY_S)), t, j, d))
            t += 1.0 / RIG_RATE_HZ
    dets.sort(key=lambda a: a[0])
    fusion = Fusion()
    rows: list[dict[str, Any]] = []
    k = 0
    ingest_s: list[float] = []
    rollout_s: list[float] = []
    for f in FRACTIONS:
        t_eval = tr.launch.t + f * tr.T
        while k < len(dets) and dets[k][0] <= t_eval:
            fx = fix_of(dets[k][3])
            t0 = time.thread_time()  # CPU time of this thread: the other developers' load does not count
            fusion.ingest(fx)
            ingest_s.append(time.thread_time() - t0)
            k += 1
        t0 = time.thread_time()
        got = fusion.predict_plane(t_eval, plane)
        rollout_s.append(time.thread_time() - t0)
        row: dict[str, Any] = {"fraction": f, "n_det": k}
        if got is not None and got[2].crosses:
            _, ts, c, conf = got
            sd = np.sqrt(np.maximum(np.diag(c.cov_tyz), 0.0))
            row.update(err_t=float(ts + c.t - tr.t_cross), err_y=float(c.point[1] - tr.y),
                       err_z=float(c.point[2] - tr.z), sd_t=float(sd[0]), sd_y=float(sd[1]), sd_z=float(sd[2]),
                       confident=bool(conf))
        else:
            row.update(err_t=None, err_y=None, err_z=None, confident=False)
        rows.append(row)
    out: dict[str, Any] = {"rows": rows, "ingest_s": ingest_s, "rollout_s": rollout_s,
                           "counters": vars(fusion.counts) | vars(fusion.state.counters)}
    if crb and dets:
        times = np.array([d[1] for d in dets])
        S, G, vel = _sensitivities(tr, sc, times)
        n_rigs = len(geos)
        Jp = _prior_information(tr, sc, n_rigs)
        n = Jp.shape[0]
        J = Jp.copy()
        kk = 0
        for row in rows:
            while kk < row["n_det"]:
                _, _, j, d = dets[kk]
                H = np.zeros((3, n))
                H[:, :N_PHYS] = S[kk]
                g = geos[j]
                p_c = g.pose.inverse().apply(np.array(d.position))
                b = N_PHYS + 7 * j
                H[:, b:b + 3] = -g.pose.R
                H[:, b + 3:b + 6] = g.pose.R @ _skew(p_c)
                H[:, b + 6] = -vel[kk]
                Ri = np.linalg.inv(np.array(d.covariance))
                J += H.T @ Ri @ H
                kk += 1
            C = np.linalg.inv(J)[:N_PHYS, :N_PHYS]
            B = G @ C @ G.T
            row.update(crb_t=float(math.sqrt(max(B[0, 0], 0.0))), crb_y=float(math.sqrt(max(B[1, 1], 0.0))),
                       crb_z=float(math.sqrt(max(B[2, 2], 0.0))))
    return out


def _summary(results: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Per fraction: RMS, mean and std of the errors, the RMS bound, ratios, coverage."""
    out = []
    for i, f in enumerate(FRACTIONS):
        rows = [r["rows"][i] for r in results]
        ok = [r for r in rows if r["err_t"] is not None]
        s: dict[str, Any] = {"fraction": f, "predicted": len(ok), "of": len(rows)}
        if ok:
            for a in ("t", "y", "z"):
                e = np.array([r[f"err_{a}"] for r in ok])
                s[f"mean_{a}"], s[f"std_{a}"] = float(e.mean()), float(e.std())
                s[f"rms_{a}"], s[f"max_abs_{a}"] = float(np.sqrt(np.mean(e * e))), float(np.max(np.abs(e)))
            pe = np.array([math.hypot(r["err_y"], r["err_z"]) for r in ok])
            s["rms_point"] = float(np.sqrt(np.mean(pe * pe)))
            s["share_yz_within_0.20"] = float(np.mean([abs(r["err_y"]) <= 0.2 and abs(r["err_z"]) <= 0.2 for r in ok]))
            s["share_yz_within_0.10"] = float(np.mean([abs(r["err_y"]) <= 0.1 and abs(r["err_z"]) <= 0.1 for r in ok]))
            s["confident"] = int(sum(r["confident"] for r in ok))
        if ok and all("crb_t" in r for r in ok):
            for a in ("t", "y", "z"):
                s[f"crb_{a}"] = float(np.sqrt(np.mean([r[f"crb_{a}"] ** 2 for r in ok])))
                s[f"ratio_{a}"] = s[f"rms_{a}"] / max(s[f"crb_{a}"], 1e-12)
            s["crb_point"] = float(math.hypot(s["crb_y"], s["crb_z"]))
            s["ratio_point"] = s["rms_point"] / max(s["crb_point"], 1e-12)
        out.append(s)
    return out


def _first_fraction(summary: list[dict[str, Any]], key: str, need: float = 1.0) -> float | None:
    """The first fraction from which ``key`` stays >= ``need`` at every later fraction."""
    first = None
    for s in summary:
        if s.get(key, 0.0) >= need and s["predicted"] == s["of"]:
            first = s["fraction"] if first is None else first
        else:
            first = None
    return first


def _goals(summary: list[dict[str, Any]], results: list[dict[str, Any]]) -> dict[str, Any]:
    late = [s for s in summary if s["fraction"] >= 0.40 - 1e-9]
    worst = {a: max((s.get(f"ratio_{a}", math.inf) for s in late), default=math.inf) for a in ("t", "point")}
    conf = [r for res in results for r in res["rows"] if r["err_t"] is not None and r["confident"]]
    bad = sum(math.hypot(r["err_y"], r["err_z"]) > 0.2 for r in conf)
    return {
        "fraction_yz_within_0.20_all": _first_fraction(summary, "share_yz_within_0.20"),
        "fraction_yz_within_0.10_all": _first_fraction(summary, "share_yz_within_0.10"),
        "fraction_yz_within_0.20_95pct": _first_fraction(summary, "share_yz_within_0.20", 0.95),
        "fraction_yz_within_0.10_95pct": _first_fraction(summary, "share_yz_within_0.10", 0.95),
        "worst_ratio_time_from_40pct": worst["t"],
        "worst_ratio_point_from_40pct": worst["point"],
        "confident_predictions": len(conf),
        "confident_share_error_over_0.20": (bad / len(conf)) if conf else 0.0,
    }


def _plot(path: Path, by_cond: dict[str, list[dict[str, Any]]], title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(15, 4.5))
    colours = {"stereo": "tab:blue", "original": "tab:orange"}
    for cond, summ in by_cond.items():
        noise = cond.split("/")[0]
        if not cond.endswith("/flat"):
            continue
        fr = [s["fraction"] for s in summ if "rms_t" in s]
        for ax, a, unit in zip(axes, ("t", "y", "z"), ("s", "m", "m"), strict=True):
            m = np.array([s[f"mean_{a}"] for s in summ if "rms_t" in s])
            sd = np.array([s[f"std_{a}"] for s in summ if "rms_t" in s])
            ax.plot(fr, m, color=colours[noise], label=f"{noise}: mean error")
            ax.fill_between(fr, m - sd, m + sd, color=colours[noise], alpha=0.2)
            if all("crb_" + a in s for s in summ if "rms_t" in s):
                b = np.array([s[f"crb_{a}"] for s in summ if "rms_t" in s])
                ax.plot(fr, b, "--", color=colours[noise], label=f"{noise}: CRB (1 sigma)")
                ax.plot(fr, -b, "--", color=colours[noise])
            ax.set_xlabel("fraction of the flight elapsed")
            ax.set_ylabel(f"error at the plane in {'time' if a == 't' else a} ({unit})")
            ax.grid(True, alpha=0.3)
    for ax in axes[1:]:
        ax.axhline(0.2, color="grey", lw=0.8)
        ax.axhline(-0.2, color="grey", lw=0.8)
        ax.set_ylim(-0.6, 0.6)
    axes[0].set_ylim(-0.3, 0.3)
    axes[0].legend(fontsize=8)
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


@bench_app.command("rollout")
def bench_rollout(  # noqa: PLR0917 - typer options
    scenario: Annotated[str, typer.Option("--scenario", help="simulated scenario (esther_sim/scenarios)")] = "court-8m",
    trajectories: Annotated[int, typer.Option("--trajectories", "-n", help="launches per spin kind")] = 10,
    seed: Annotated[int, typer.Option("--seed")] = 0,
    json_out: Annotated[Path | None, typer.Option("--json", help="write the figures here")] = None,
    png: Annotated[Path | None, typer.Option("--png", help="the figure (default: beside --json)")] = None,
    kinds: Annotated[str, typer.Option("--kinds", help="comma list of flat, topspin, slice")] = "flat,topspin,slice",
    noises: Annotated[str, typer.Option("--noise", help="comma list of stereo, original")] = "stereo,original",
    layout: Annotated[str, typer.Option("--layout", help="rig layout file or name")] = "court",
    no_crb: Annotated[bool, typer.Option("--no-crb", help="skip the Cramer-Rao bound (faster)")] = False,
) -> None:
    """Prediction error at the hitting plane vs the fraction of the flight, beside the Cramer-Rao bound."""
    from esther_shared.config import ConfigError
    from esther_sim.feeder import load_scenario

    try:
        sc = load_scenario(scenario)
    except ConfigError as exc:
        raise fail(str(exc)) from None
    kind_list = [k.strip() for k in kinds.split(",") if k.strip()]
    noise_list = [k.strip() for k in noises.split(",") if k.strip()]
    if not set(kind_list) <= set(KINDS) or not set(noise_list) <= {"stereo", "original"} or trajectories < 1:
        raise fail("--kinds from flat,topspin,slice; --noise from stereo,original; --trajectories >= 1")
    geos, layout_used = _rig_geometries(layout)
    rng = np.random.default_rng(seed)
    by_cond: dict[str, list[dict[str, Any]]] = {}
    goals: dict[str, Any] = {}
    costs: dict[str, Any] = {}
    wall0 = time.perf_counter()
    all_ingest: list[float] = []
    all_rollout: list[float] = []
    for kind in kind_list:
        trajs = _draw_trajectories(sc, kind, trajectories, np.random.default_rng(rng.integers(2**63)))
        for noise in noise_list:
            results = [_run_trajectory(tr, sc, geos, noise, np.random.default_rng(rng.integers(2**63)),
                                       crb=not no_crb)
                       for tr in trajs]
            cond = f"{noise}/{kind}"
            summ = _summary(results)
            by_cond[cond] = summ
            goals[cond] = _goals(summ, results)
            ing = [x for r in results for x in r["ingest_s"]]
            rol = [x for r in results for x in r["rollout_s"]]
            all_ingest += ing
            all_rollout += rol
            g = goals[cond]
            typer.echo(f"\n{cond}: {len(trajs)} trajectories, flight to the plane "
                       f"{np.mean([t.T for t in trajs]):.2f} s")
            typer.echo("  frac  rms_t   crb_t  ratio |  rms_y  rms_z  crb_y  crb_z ratio_pt | in0.2 in0.1 conf")
            for s in summ:
                if "rms_t" not in s:
                    typer.echo(f"  {s['fraction']:.2f}  (no prediction yet: {s['predicted']}/{s['of']})")
                    continue
                typer.echo(
                    f"  {s['fraction']:.2f} {s['rms_t']:.4f} {s.get('crb_t', float('nan')):.4f} "
                    f"{s.get('ratio_t', float('nan')):5.2f} | {s['rms_y']:.3f} {s['rms_z']:.3f} "
                    f"{s.get('crb_y', float('nan')):.3f} {s.get('crb_z', float('nan')):.3f} "
                    f"{s.get('ratio_point', float('nan')):5.2f} | {s['share_yz_within_0.20']:.2f} "
                    f"{s['share_yz_within_0.10']:.2f} {s['confident']:3d}/{s['predicted']}")
            typer.echo(f"  goals: {json.dumps(g)}")
    ing_ms = np.array(all_ingest) * 1e3
    rol_ms = np.array(all_rollout) * 1e3
    costs = {
        "ingest_ms_median": float(np.median(ing_ms)) if len(ing_ms) else None,
        "ingest_ms_p99": float(np.percentile(ing_ms, 99)) if len(ing_ms) else None,
        "ingest_ms_mean": float(np.mean(ing_ms)) if len(ing_ms) else None,
        "rollout_ms_median": float(np.median(rol_ms)) if len(rol_ms) else None,
        "rollout_ms_p99": float(np.percentile(rol_ms, 99)) if len(rol_ms) else None,
        "ingest_budget_ratio": float(np.mean(ing_ms) / 0.2) if len(ing_ms) else None,
        "rollout_budget_ratio": float(np.median(rol_ms) / 2.0) if len(rol_ms) else None,
        "note": ("thread CPU time; ingest includes the rewinds for late fixes (40-100 ms latency), mean over "
                 "every detection"),
    }
    typer.echo(f"\ncost: ingest per detection mean {costs['ingest_ms_mean']:.3f} ms (median "
               f"{costs['ingest_ms_median']:.3f}, p99 {costs['ingest_ms_p99']:.3f}; budget 0.2 ms), rollout median "
               f"{costs['rollout_ms_median']:.3f} ms (p99 {costs['rollout_ms_p99']:.3f}; budget 2 ms); "
               f"bench wall time {time.perf_counter() - wall0:.1f} s")
    doc = {
        "bench": "rollout", "scenario": sc.name, "trajectories_per_kind": trajectories, "seed": seed,
        "rig_layout": layout_used, "rigs": len(geos), "rig_rate_hz": RIG_RATE_HZ, "latency_s": LATENCY_S,
        "fractions": FRACTIONS,
        "crb_priors": {
            "release_position_m": PRIOR_POSITION_M, "velocity": "scenario speed/elevation/azimuth spread",
            "spin_across_radps": PRIOR_SPIN_ACROSS_RADPS, "drag_coefficient": PRIOR_DRAG_COEFF,
            "lift_scale": PRIOR_LIFT_SCALE, "bounce_e_mu_et": PRIOR_BOUNCE,
            "rig_calibration_per_axis": [CAL_POS_STD_M, CAL_ROT_STD_RAD], "rig_clock_s": CLOCK_STD_S,
        },
        "conditions": by_cond, "goals": goals, "cost": costs,
    }
    if json_out is not None:
        json_out.write_text(json.dumps(doc, indent=1))
        png = png or json_out.with_suffix(".png")
    if png is not None:
        _plot(png, by_cond, f"{sc.name}: prediction error at x = {sc.plane_x_m} m, {trajectories} launches")
        typer.echo(f"figure: {png}")
