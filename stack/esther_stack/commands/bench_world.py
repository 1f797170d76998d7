"""``esther bench world``: how much faster than real time the simulated world runs without rendering."""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Annotated

import typer

from esther_stack.cli import bench_app


def measure(seconds: float, tick_hz: float, with_lidar: bool, seed: int = 0) -> dict[str, float]:
    import numpy as np

    from esther_sim.feeder import load_scenario
    from esther_sim.world import World, WorldConfig

    w = World(load_scenario("court-8m"), np.random.default_rng(seed),
              WorldConfig(trials=0, first_launch_s=0.2, gap_s=0.5, with_lidar=with_lidar))
    dt = 1.0 / tick_hz
    n = round(seconds * tick_hz)
    msgs = 0
    t0 = time.perf_counter()
    cpu0 = time.process_time()
    for i in range(1, n + 1):
        msgs += len(w.advance(i * dt).messages)
    wall = time.perf_counter() - t0
    cpu = time.process_time() - cpu0
    return {"simulated_s": seconds, "tick_hz": tick_hz, "lidar": float(with_lidar), "trials": w.trials_done,
            "messages": msgs, "wall_s": wall, "cpu_s": cpu, "x_real_time_wall": seconds / wall,
            "x_real_time_cpu": seconds / cpu}


@bench_app.command("world")
def bench_world(
    seconds: Annotated[float, typer.Option(min=1.0, help="simulated seconds (balls fed back to back)")] = 30.0,
    json_out: Annotated[Path | None, typer.Option("--json")] = None,
) -> None:
    """The world (ball flight and events, bounce, net, racket contact checks, chair with encoders and IMU,
    arm plant, referee, truth and sensor messages) without rendering: times faster than real time."""
    # First the world service's defaults (200 Hz tick, LiDAR on), then without the LiDAR's ray casting,
    # then a finer tick.
    rows = [measure(seconds, 200.0, True), measure(seconds, 200.0, False), measure(seconds, 500.0, True)]
    for r in rows:
        typer.echo(f"  tick {r['tick_hz']:>5.0f} Hz, lidar {'on ' if r['lidar'] else 'off'}: "
                   f"{r['x_real_time_cpu']:6.1f}x real time (cpu), {r['x_real_time_wall']:6.1f}x (wall), "
                   f"{r['trials']} trials, {r['messages']} messages")
    typer.echo("  goal: 50x real time without rendering")
    if json_out is not None:
        json_out.parent.mkdir(parents=True, exist_ok=True)
        json_out.write_text(json.dumps({"benchmark": "world", "goal_x_real_time": 50.0, "runs": rows}, indent=2))
