"""``esther bench faults``: the fault scenarios against a clean run on the same seeded launches.

The harness scenarios (esther_stack.faults) run first, each on the same match as one clean run;
then, with ``--live`` (the default) and if ``esther_stack.faults_live`` provides ``run_live``,
the scenarios that need real processes (router, serial pty, rig process, soak).
"""

from __future__ import annotations

import importlib
import time
from pathlib import Path
from typing import Annotated

import typer

from esther_stack.cli import bench_app, fail
from esther_stack.faults import DEFAULT_TRIALS, SCENARIOS, FaultReport, FaultResult


def _s(v: float | None) -> str:
    return "-" if v is None else f"{v:.2f} s"


def _pct(v: float | None) -> str:
    return "-" if v is None else f"{100 * v:.0f}%"


def table(results: list[FaultResult]) -> str:
    rows = [("scenario", "success", "clean", "detect", "stop", "recover", "pass")]
    rows += [(r.name, _pct(r.success_rate), _pct(r.clean_success_rate), _s(r.detect_s), _s(r.stop_s),
              _s(r.recover_s), "yes" if r.passed else "NO") for r in results]
    widths = [max(len(row[i]) for row in rows) for i in range(len(rows[0]))]
    lines = ["  ".join(c.ljust(w) if i == 0 else c.rjust(w) for i, (c, w) in enumerate(zip(row, widths, strict=True)))
             for row in rows]
    return "\n".join(lines)


def live_results(trials: int, seed: int) -> tuple[list[FaultResult], str]:
    """The live scenarios' results, or none and why (module or function not there yet)."""
    try:
        mod = importlib.import_module("esther_stack.faults_live")
    except ImportError as exc:
        return [], f"live scenarios skipped: {exc}"
    fn = getattr(mod, "run_live", None)
    if fn is None:
        return [], "live scenarios skipped: esther_stack.faults_live has no run_live"
    return list(fn(trials, seed)), ""


@bench_app.command("faults")
def bench_faults(  # noqa: PLR0917 - typer options
    scenario: Annotated[str, typer.Option(help="court scenario name or YAML path")] = "court-8m",
    trials: Annotated[int, typer.Option(min=1, help="trials per run (clean and each fault)")] = DEFAULT_TRIALS,
    seed: Annotated[int, typer.Option(min=0)] = 0,
    only: Annotated[list[str] | None, typer.Option(help=f"run only these harness scenarios: {', '.join(SCENARIOS)}")]
    = None,
    live: Annotated[bool, typer.Option("--live/--no-live", help="also the real-process scenarios")] = True,
    json_out: Annotated[Path | None, typer.Option("--json", help="write the FaultReport here")] = None,
) -> None:
    """Fault injection: success against a clean run, time to detect, stop and recover."""
    from esther_stack.faults import match_config, run_harness_scenarios
    from esther_stack.match import plane_x

    unknown = [n for n in only or [] if n not in SCENARIOS]
    if unknown:
        raise fail(f"unknown scenario {unknown[0]!r}; known: {', '.join(SCENARIOS)}")
    try:
        plane_x(scenario)
    except Exception as exc:
        raise fail(str(exc)) from None
    t0 = time.perf_counter()

    def progress(name: str) -> None:
        typer.echo(f"  {name} ({trials} trials), {time.perf_counter() - t0:.0f} s", err=True)

    def done(r: FaultResult) -> None:
        typer.echo(f"    {r.name}: {_pct(r.success_rate)} (clean {_pct(r.clean_success_rate)}), detect "
                   f"{_s(r.detect_s)}, recover {_s(r.recover_s)}, {'pass' if r.passed else 'FAIL'}", err=True)
        partial.append(r)
        if json_out is not None:  # what is done so far, in case a long run is cut short
            write(FaultReport(results=partial, seed=seed, scenario=scenario, wall_s=time.perf_counter() - t0))

    def write(report: FaultReport) -> None:
        assert json_out is not None
        json_out.parent.mkdir(parents=True, exist_ok=True)
        json_out.write_text(report.model_dump_json(indent=2))

    partial: list[FaultResult] = []
    clean, results = run_harness_scenarios(match_config(scenario, trials, seed), only or None, progress, done)
    notes = ""
    if live:
        progress("live scenarios")
        got, notes = live_results(trials, seed)
        results += got
        if notes:
            typer.echo(f"  {notes}", err=True)
    report = FaultReport(results=results, seed=seed, scenario=scenario, wall_s=time.perf_counter() - t0)
    typer.echo(f"clean run: {100 * clean.success_rate:.0f}% success over {clean.trials} trials (seed {seed})")
    typer.echo(table(results))
    for r in results:
        typer.echo(f"  {r.name}: {r.description}. {r.notes}")
    typer.echo(f"  wall time: {report.wall_s:.0f} s")
    if json_out is not None:
        write(report)
