"""``esther deploy``: what the containers need, written from the one description of the match."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Any

import typer
import yaml

from esther_stack.cli import app
from esther_stack.match import MatchConfig, real_time, service_plan

deploy_app = typer.Typer(help="Deployment: configuration for the containers.", no_args_is_help=True)
app.add_typer(deploy_app, name="deploy")

SIM_ENDPOINT = "tcp/127.0.0.1:7447"  # every container shares the host's network (network_mode: host)


def sim_configs(trials: int, scenario: str = "court-8m", endpoint: str = SIM_ENDPOINT) -> dict[str, dict[str, Any]]:
    """Settings file per service of the simulated compose (deploy/sim/compose.yaml)."""
    cfg = real_time(MatchConfig(scenario=scenario, trials=trials, vision="images"))
    out = {}
    for name, _service, settings in service_plan(cfg):
        out[name] = dict(settings, bus={"robot": cfg.robot, "connect": [endpoint]})
    return out


@deploy_app.command("sim-configs")
def write_sim_configs(
    out: Annotated[Path, typer.Option(help="folder for the settings files")] = Path("deploy/sim/config"),
    trials: Annotated[int, typer.Option(min=1)] = 5,
    scenario: Annotated[str, typer.Option()] = "court-8m",
) -> None:
    """Write the simulated compose's settings files (one per container)."""
    out.mkdir(parents=True, exist_ok=True)
    for name, settings in sim_configs(trials, scenario).items():
        (out / f"{name}.yaml").write_text(
            "# Written by `esther deploy sim-configs`; tests/deploy checks it matches the match's plan.\n"
            + yaml.safe_dump(settings, sort_keys=True))
    typer.echo(f"wrote {len(sim_configs(trials, scenario))} settings files to {out}", err=True)
