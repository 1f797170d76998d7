"""``esther bench soak``: the live match for M minutes; memory growth and rate/latency trends."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated

import typer

from esther_stack.cli import bench_app, fail


@bench_app.command("soak")
def bench_soak(  # noqa: PLR0917 - typer options
    minutes: Annotated[float, typer.Option(min=0.1, help="how long to run, warm-up included (CI: 5; long run: 60)")]
    = 5.0,
    seed: Annotated[int, typer.Option(min=0)] = 0,
    sample_s: Annotated[float, typer.Option(min=0.5, help="seconds between samples")] = 5.0,
    warmup_s: Annotated[float, typer.Option(min=0.0, help="seconds left out before judging (caches fill)")] = 60.0,
    folder: Annotated[Path | None, typer.Option(help="logs and settings of the services (default: a temp dir)")]
    = None,
    json_out: Annotated[Path | None, typer.Option("--json", help="write the figures here")] = None,
    judge_file: Annotated[Path | None, typer.Option("--judge", help="judge a saved run's --json file again "
                                                    "(no run): the figures by this code's criteria")] = None,
) -> None:
    """The live match (every service its own process over zenoh) fed balls for MINUTES, sampling every
    process's RSS and the services' rates and latencies; exits 1 if memory grew >= 10% in any service
    or a steady rate or latency decayed (last quarter after the warm-up against the first)."""
    from esther_stack.soak import judge, report_json, run_soak, samples_from_json, summary_lines

    if judge_file is not None:
        try:
            saved = json.loads(judge_file.read_text())
            smp = samples_from_json(saved)
            report = judge(smp, minutes=float(saved["minutes"]), warmup_s=float(saved["warmup_s"]),
                           sample_s=float(saved["sample_s"]), trials=int(saved["trials"]),
                           success_rate=saved.get("success_rate"), problems=list(saved.get("problems", [])))
        except (OSError, ValueError, KeyError, TypeError, IndexError) as exc:
            raise fail(f"{judge_file}: not a soak's --json file ({type(exc).__name__}: {exc})") from None
        for line in summary_lines(report):
            typer.echo(line)
        if not report.passed:
            raise typer.Exit(1)
        return
    if warmup_s >= minutes * 60.0 - 4 * sample_s:
        raise fail(f"--warmup-s {warmup_s:g} leaves fewer than four samples in {minutes:g} min: shorten it")
    try:
        report, smp = run_soak(minutes, seed=seed, sample_s=sample_s, warmup_s=warmup_s, folder=folder,
                               progress=lambda m: typer.echo(m, err=True))
    except RuntimeError as exc:
        raise fail(str(exc).splitlines()[0], code=1) from None
    for line in summary_lines(report):
        typer.echo(line)
    if json_out is not None:
        json_out.parent.mkdir(parents=True, exist_ok=True)
        json_out.write_text(json.dumps(report_json(report, smp), indent=2))
    if not report.passed:
        raise typer.Exit(1)
