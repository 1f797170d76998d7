"""``esther bench feeder``: a scenario's launches at the interception plane, compared with REFERENCE.md."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated

import typer

from esther_stack.cli import bench_app, fail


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
    from esther_sim.feeder import TOLERANCE, interception_statistics

    try:
        result = interception_statistics(scenario, launches, seed)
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
