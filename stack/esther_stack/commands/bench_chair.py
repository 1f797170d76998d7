"""``esther bench chair``: what the simulated chair, its sensors and the racket contact cost.

Figures: milliseconds of computation per simulated second of the wheelchair plant with its
encoders (250 Hz) and IMU (400 Hz), driven through dashes, turns and stops by 100 Hz commands;
milliseconds per LiDAR revolution (16 x 450 beams against the hall); microseconds per racket
contact query (a ball near the head, and one rejected by the broad phase). The world must run at
least 50x faster than real time, so the chair's share should stay a small part of 20 ms per
simulated second.
"""

from __future__ import annotations

import json
import math
import time
from pathlib import Path
from typing import Annotated, Any

import typer

from esther_stack.cli import bench_app


def drive_profile(t: float) -> tuple[float, float]:
    """Wheel surface speeds (left, right) m/s of a 10 s cycle: ramped 2 m dashes, a turn, a stop."""
    c = t % 10.0

    def trapezoid(tc: float, v: float) -> float:  # 1.2 m/s^2 ramps, as a planner would command
        up = v / 1.2
        if tc < up:
            return 1.2 * tc
        if tc < up + 0.5:
            return v
        return max(0.0, v - 1.2 * (tc - up - 0.5))

    if c < 3.0:
        v = trapezoid(c, 1.4)
        return v, v
    if c < 6.0:
        v = -trapezoid(c - 3.0, 1.4)
        return v, v
    if c < 8.0:
        w = 0.5 * math.sin(math.pi * (c - 6.0) / 2.0)
        return -w, w
    return 0.0, 0.0


def measure_chair(seconds: float, seed: int) -> dict[str, float]:
    import numpy as np

    from esther_sim.chair import ChairPlant, surface_mps_to_turns_s
    from esther_sim.sensors import ChairWithSensors

    rng = np.random.default_rng(seed)
    plant = ChairPlant(rng=np.random.default_rng(rng.integers(2**63)))
    rig = ChairWithSensors(plant, rng, with_lidar=False)
    steps = round(seconds * 100)
    n_msgs = 0
    start, cpu_start = time.perf_counter(), time.process_time()
    for k in range(steps):
        t = k * 0.01
        left, right = drive_profile(t)
        plant.command(surface_mps_to_turns_s(left), surface_mps_to_turns_s(right), t)
        n_msgs += len(rig.advance(t + 0.01))
    wall, cpu = time.perf_counter() - start, time.process_time() - cpu_start
    return {
        "chair_sensors_ms_per_sim_s": 1e3 * wall / seconds,
        "chair_sensors_cpu_ms_per_sim_s": 1e3 * cpu / seconds,  # less sensitive to a busy machine
        "chair_sensors_realtime_factor": seconds / wall,
        "chair_sensor_messages_per_sim_s": n_msgs / seconds,
    }


def measure_lidar(scans: int, seed: int) -> dict[str, float]:
    import numpy as np

    from esther_sim.sensors import LidarModel, load_map, pack_points

    lidar = LidarModel(load_map(), rng=np.random.default_rng(seed))
    pts = lidar.scan((0.0, 0.0, 0.0), (0.1, 0.0, 0.05))
    start, cpu_start = time.perf_counter(), time.process_time()
    count = 0
    for k in range(scans):
        x = 0.1 * (k % 20)
        pts = lidar.scan((x, 0.2, 0.05 * k), (x + 0.1, 0.2, 0.05 * (k + 1)))
        count += len(pts)
    cast, cpu = time.perf_counter() - start, time.process_time() - cpu_start
    start = time.perf_counter()
    for _ in range(scans):
        pack_points(pts, 0.0, 0.05)
    pack = time.perf_counter() - start
    return {
        "lidar_ms_per_scan": 1e3 * cast / scans,
        "lidar_cpu_ms_per_scan": 1e3 * cpu / scans,
        "lidar_pack_ms_per_scan": 1e3 * pack / scans,
        "lidar_points_per_scan": count / scans,
        "lidar_ms_per_sim_s_at_rate": 1e3 * (cast + pack) / scans * lidar.params.rate_hz,
    }


def measure_contact(iterations: int) -> dict[str, float]:
    from esther_sim.contact import RacketFace, collide

    f0 = RacketFace.make((0.0, 0.0, 1.0), (1.0, 0.0, 0.0), (0.0, 0.0, 1.0), velocity=(10.0, 0.0, 0.0))
    f1 = RacketFace.make((0.02, 0.0, 1.0), (1.0, 0.0, 0.0), (0.0, 0.0, 1.0), velocity=(10.0, 0.0, 0.0))
    start = time.perf_counter()
    hits = 0
    for _ in range(iterations):
        hits += collide((0.06, 0.01, 1.02), (-8.0, 0.0, 0.0), (0.0, 0.0, 0.0), 0.0, 0.002, face=(f0, f1)) is not None
    near = time.perf_counter() - start
    start = time.perf_counter()
    for _ in range(iterations):
        collide((3.0, 0.0, 1.0), (-8.0, 0.0, 0.0), (0.0, 0.0, 0.0), 0.0, 0.002, face=(f0, f1))
    far = time.perf_counter() - start
    return {
        "contact_us_per_query_near": 1e6 * near / iterations,
        "contact_us_per_query_far": 1e6 * far / iterations,
        "contact_hits": float(hits),
    }


@bench_app.command("chair")
def bench_chair(
    seconds: Annotated[float, typer.Option(help="simulated seconds of driving")] = 30.0,
    scans: Annotated[int, typer.Option(help="LiDAR revolutions to time")] = 100,
    contacts: Annotated[int, typer.Option(help="contact queries to time")] = 2000,
    seed: Annotated[int, typer.Option(help="seed of every random process")] = 0,
    json_out: Annotated[Path | None, typer.Option("--json", help="write the figures here")] = None,
) -> None:
    """Cost of the simulated chair with its encoders and IMU, of a LiDAR scan and of a contact query."""
    result: dict[str, Any] = {"seconds": seconds, "seed": seed}
    result.update(measure_chair(seconds, seed))
    result.update(measure_lidar(scans, seed))
    result.update(measure_contact(contacts))
    for k, v in result.items():
        typer.echo(f"{k:>34}: {v:.3f}" if isinstance(v, float) else f"{k:>34}: {v}")
    if json_out is not None:
        json_out.parent.mkdir(parents=True, exist_ok=True)
        json_out.write_text(json.dumps(result, indent=2))
