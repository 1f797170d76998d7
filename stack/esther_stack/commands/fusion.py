"""``esther replay`` (the fusion on a recorded detection log, in virtual time) and
``esther bench rollout`` (prediction error at the hitting plane against the Cramer-Rao bound)."""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any

import typer

from esther_stack.cli import app, fail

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
        h.scheduler.call_at(float(d.received), lambda d=d, pub=pub: pub.put(d))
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
    typer.echo(f"{r.detections} detections ({r.bad_lines} unreadable lines skipped, {r.rejected} rejected by the "
               f"fusion) -> {r.predictions} predictions in {out}", err=True)
