"""``esther bench feeder``: a scenario's launches at the interception plane, compared with REFERENCE.md."""

from __future__ import annotations

import json
import math
import time
from pathlib import Path
from typing import Annotated, Any

import typer

from esther_stack.cli import bench_app, fail

# Figures compared with the scenario's reference, and the tolerance of the check (a ratio).
TOLERANCE = 0.20
COMPARED = (
    ("distance_m", "distance_m"),
    ("launch_speed_mps", "launch_speed_mps"),
    ("lateral_std_m", "lateral_std_m"),
    ("lateral_iqr_m", "lateral_iqr_m"),
    ("height_mean_m", "height_mean_m"),
    ("height_std_m", "height_std_m"),
    ("time_min_s", "time_min_s"),
    ("time_max_s", "time_max_s"),
    ("time_mode_s", "time_mode_s"),
    ("share_needing_move", "share_needing_move"),
)


def kde_mode(values: Any) -> float:
    """Peak of a Gaussian kernel density estimate (Silverman's bandwidth): a histogram's mode without bins."""
    import numpy as np

    x = np.asarray(values, dtype=float)
    if x.size == 1:
        return float(x[0])
    iqr = float(np.subtract(*np.percentile(x, [75, 25])))
    sd = float(np.std(x, ddof=1))
    spread = min(sd, iqr / 1.349) if iqr > 0 else sd
    bw = 0.9 * max(spread, 1e-6) * x.size ** -0.2
    grid = np.linspace(x.min() - bw, x.max() + bw, 2001)
    dens = np.exp(-0.5 * ((grid[:, None] - x[None, :]) / bw) ** 2).sum(axis=1)
    return float(grid[int(np.argmax(dens))])


def feeder_statistics(scenario_name: str, launches: int, seed: int) -> dict[str, Any]:
    """Feed ``launches`` balls and measure them where they cross the hitting plane (untouched)."""
    import numpy as np

    from esther_sim.feeder import Feeder, load_scenario, plane_truth
    from esther_sim.reach import nominal_contact_y, reachable_without_moving

    sc = load_scenario(scenario_name)
    feeder = Feeder(sc, np.random.default_rng(seed))
    ys, zs, ts, speeds, dists, bounces = [], [], [], [], [], []
    lost = 0
    t0 = time.perf_counter()
    sim_s = 0.0
    for i in range(launches):
        launch = feeder.launch(i * sc.feeder.interval_s)
        pt = plane_truth(launch, sc)
        speeds.append(launch.speed_mps)
        dists.append(launch.position[0] - sc.plane_x_m)
        if pt is None:
            lost += 1
            continue
        sim_s += pt.time_from_launch_s
        ys.append(pt.y)
        zs.append(pt.z)
        ts.append(pt.time_from_launch_s)
        bounces.append(pt.bounces_before)
    wall = time.perf_counter() - t0
    if not ys:
        raise ValueError(f"no ball of {scenario_name} reached the plane x = {sc.plane_x_m}")
    y, z, t = np.asarray(ys), np.asarray(zs), np.asarray(ts)
    move = [not reachable_without_moving(float(a), float(b)) for a, b in zip(y, z, strict=True)]
    fig = {
        "distance_m": float(np.mean(dists)),
        "launch_speed_mps": float(np.mean(speeds)),
        "lateral_mean_m": float(np.mean(y)),
        "lateral_std_m": float(np.std(y, ddof=1)) if y.size > 1 else 0.0,
        "lateral_iqr_m": float(np.subtract(*np.percentile(y, [75, 25]))),
        "height_mean_m": float(np.mean(z)),
        "height_std_m": float(np.std(z, ddof=1)) if z.size > 1 else 0.0,
        "time_mean_s": float(np.mean(t)),
        "time_min_s": float(np.min(t)),
        "time_max_s": float(np.max(t)),
        "time_mode_s": kde_mode(t),
        "share_needing_move": float(np.mean(move)),
        "share_one_bounce": float(np.mean(np.asarray(bounces) == 1)),
        "nominal_contact_y_m": nominal_contact_y(sc.feeder.aim_height_m),
        "balls_reaching_plane": int(y.size),
        "balls_lost": lost,
        "flight_cost_ms_per_sim_s": wall * 1e3 / max(sim_s, 1e-9),
    }
    ref = sc.reference.model_dump()
    comparison = {}
    for name, ref_name in COMPARED:
        r = ref.get(ref_name)
        if r is None:
            continue
        ratio = fig[name] / r if r != 0 else math.nan
        comparison[name] = {"measured": fig[name], "reference": r, "ratio": ratio,
                            "within_tolerance": bool(abs(ratio - 1.0) <= TOLERANCE)}
    return {"benchmark": "feeder", "scenario": sc.name, "launches": launches, "seed": seed,
            "conditions": f"{sc.description.strip()} Untouched balls, first crossing of x = {sc.plane_x_m} m.",
            "figures": fig, "reference_comparison": comparison, "tolerance_ratio": TOLERANCE,
            "all_within_tolerance": all(c["within_tolerance"] for c in comparison.values())}


@bench_app.command("feeder")
def bench_feeder(
    scenario: Annotated[str, typer.Option("--scenario", help="scenario name (court-8m, ...) or a YAML/JSON path")] = (
        "court-8m"),
    launches: Annotated[int, typer.Option("--launches", min=2, help="balls to feed")] = 50,
    seed: Annotated[int, typer.Option("--seed", min=0, help="random seed")] = 0,
    json_out: Annotated[Path | None, typer.Option("--json", help="write the figures here")] = None,
) -> None:
    """Statistics at the interception plane (lateral, height, time to plane, share needing the chair to move)."""
    from esther_shared.config import ConfigError

    try:
        result = feeder_statistics(scenario, launches, seed)
    except (ConfigError, ValueError) as exc:
        raise fail(str(exc)) from None
    typer.echo(f"scenario {result['scenario']}: {launches} launches, seed {seed}")
    for k, v in result["figures"].items():
        typer.echo(f"{k:>26}: {v:.3f}" if isinstance(v, float) else f"{k:>26}: {v}")
    if result["reference_comparison"]:
        typer.echo(f"{'vs REFERENCE.md':>26}  measured  reference  ratio")
        for k, c in result["reference_comparison"].items():
            mark = "ok" if c["within_tolerance"] else f"outside +-{TOLERANCE:.0%}"
            typer.echo(f"{k:>26}: {c['measured']:8.3f}  {c['reference']:9.3f}  {c['ratio']:5.2f}  {mark}")
    if json_out is not None:
        json_out.parent.mkdir(parents=True, exist_ok=True)
        json_out.write_text(json.dumps(result, indent=2))
