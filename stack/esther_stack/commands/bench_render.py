"""``esther bench render``: cost of a simulated rig's side-by-side frame at each ZED2 resolution."""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Annotated, Any

import typer

from esther_stack.cli import bench_app, fail

RATE_HZ = 25.0  # ESTHER's rigs ran at 25 Hz


def measure(resolution: str, frames: int, rig_id: str, layout: str, seed: int = 0) -> dict[str, Any]:
    import numpy as np

    from esther_sim.render import (
        Distractor,
        OrangeObject,
        Person,
        StereoRenderer,
        load_layout_box,
        load_rigs,
        scene_with_box,
    )

    rigs = {r.id: r for r in load_rigs(layout)}
    if rig_id not in rigs:
        raise KeyError(f"no rig {rig_id!r} in layout {layout!r} (rigs: {sorted(rigs)})")
    rig = rigs[rig_id]
    t0 = time.perf_counter()
    r = StereoRenderer(rig, resolution, seed=seed, scene=scene_with_box(load_layout_box(layout)))
    static_s = time.perf_counter() - t0

    # A ball crossing the robot's half at 12 m/s (blurred over the exposure), as in a rally.
    def ball(t: float) -> tuple[np.ndarray, bool]:
        return np.array([9.0 - 12.0 * t, 0.4 + 0.3 * t, 1.4 + 2.0 * t - 4.9 * t * t]), True

    person = Person(lambda t: (-2.0 + 0.8 * t, -3.0))
    cone = OrangeObject((1.0, 3.5))
    out: dict[str, Any] = {"static_trace_s": round(static_s, 3)}
    cases: tuple[tuple[str, list[Distractor]], ...] = (("ball", []), ("ball_person_cone", [person, cone]))
    for name, distractors in cases:
        r.render(0.0, ball, distractors=distractors)  # warm-up
        ms = []
        for k in range(frames):
            t = k / RATE_HZ % 0.7
            t1 = time.perf_counter()
            frame = r.render(t, ball, distractors=distractors)
            ms.append((time.perf_counter() - t1) * 1e3)
        a = np.asarray(ms)
        out[f"{name}_ms_mean"] = float(a.mean())
        out[f"{name}_ms_p50"] = float(np.percentile(a, 50))
        out[f"{name}_ms_p95"] = float(np.percentile(a, 95))
    out["frame_shape"] = list(frame.shape)
    seen = 0
    for k in range(frames):
        proj = r.project_ball(ball(k / RATE_HZ % 0.7)[0])
        seen += int(proj is not None and r.in_image(proj.left_px) and r.in_image(proj.right_px))
    out["ball_in_both_eyes_share"] = seen / frames
    out["rigs_at_25hz_per_core"] = float(1000.0 / (RATE_HZ * out["ball_ms_p50"]))
    return out


@bench_app.command("render")
def bench_render(
    json_out: Annotated[Path | None, typer.Option("--json", help="write the figures here")] = None,
    frames: Annotated[int, typer.Option(min=5, help="frames to time per resolution and case")] = 40,
    rig: Annotated[str, typer.Option(help="rig id in the layout")] = "rig1",
    layout: Annotated[str, typer.Option(help="rig layout: packaged name or YAML path")] = "court",
    resolutions: Annotated[str, typer.Option(help="comma-separated ZED2 modes")] = "2K,FHD,HD,VGA",
) -> None:
    """ms per side-by-side frame (ball with motion blur, noise; then with a person and an orange cone)."""
    results: dict[str, Any] = {}
    for res in [s.strip().upper() for s in resolutions.split(",") if s.strip()]:
        try:
            results[res] = measure(res, frames, rig, layout)
        except (KeyError, ValueError) as exc:
            raise fail(str(exc).strip('"')) from None
        f = results[res]
        typer.echo(f"{res:>4} {f['frame_shape'][1]}x{f['frame_shape'][0]}: static trace {f['static_trace_s']:.1f} s, "
                   f"frame {f['ball_ms_p50']:.1f} ms p50 (mean {f['ball_ms_mean']:.1f}, p95 {f['ball_ms_p95']:.1f}), "
                   "with distractors "
                   f"{f['ball_person_cone_ms_p50']:.1f} ms; {f['rigs_at_25hz_per_core']:.1f} rigs at 25 Hz per core")
    import os

    summary = {
        "benchmark": "render",
        "load_average_1min": os.getloadavg()[0],  # this machine is shared: figures scale with load
        "conditions": f"rig {rig} of layout {layout}, {frames} frames per case, one process on this machine; "
        "static scene traced once per resolution (included as static_trace_s), each frame composites the "
        "ball (12 m/s, blurred over the rig's exposure) and sensor noise",
        "resolutions": results,
        "goal_fhd_frame_ms": 40.0,
    }
    if json_out is not None:
        json_out.parent.mkdir(parents=True, exist_ok=True)
        json_out.write_text(json.dumps(summary, indent=2))
