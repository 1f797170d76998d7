"""The base's pose error at each trial launch of the simulated match (a measurement script, not a test).

    .venv/bin/python tests/base_driver/match_pose_error.py --trials 100 [--lidar | --no-lidar] [--json F]

Runs the match in the harness (model detections, no rendering) and prints, at every launch, the
published base state minus the world's truth (x, y in cm, yaw in mrad), then the worst and RMS.
"""

from __future__ import annotations

import argparse
import json
import math
import time
from pathlib import Path
from typing import Any

from esther_shared import schemas as s
from esther_stack.match import MatchConfig, build_harness


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--trials", type=int, default=30)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--lidar", action=argparse.BooleanOptionalAction, default=None,
                    help="override MatchConfig.with_lidar (default: the match's default)")
    ap.add_argument("--json", type=Path, default=None)
    a = ap.parse_args()
    kw: dict[str, Any] = {} if a.lidar is None else {"with_lidar": a.lidar}
    cfg = MatchConfig(trials=a.trials, seed=a.seed, vision="model", **kw)
    m = build_harness(cfg)
    bus = m.harness.bus("pose-observer")
    last: dict[str, Any] = {}
    rows: list[dict[str, float]] = []

    bus.subscribe(m.keys.base_state, lambda msg, k: last.__setitem__("state", msg))
    bus.subscribe(m.keys.sim_truth, lambda msg, k: last.__setitem__("truth", msg))

    def on_event(ev: s.TrialEvent, key: str) -> None:
        if ev.kind != s.TrialEventKind.LAUNCH or "state" not in last or "truth" not in last:
            return
        st, tr = last["state"], last["truth"]
        row = {"trial": ev.trial, "t": ev.stamp, "ex_cm": 100 * (st.x - tr.base_x), "ey_cm": 100 * (st.y - tr.base_y),
               "eyaw_mrad": 1e3 * math.remainder(st.yaw - tr.base_yaw, 2 * math.pi),
               "sx_cm": 100 * math.sqrt(st.pose_covariance[0][0]), "sy_cm": 100 * math.sqrt(st.pose_covariance[1][1]),
               "syaw_mrad": 1e3 * math.sqrt(st.pose_covariance[2][2])}
        rows.append(row)
        print(f"trial {ev.trial:3d} t {ev.stamp:7.2f}: ex {row['ex_cm']:+6.2f} cm  ey {row['ey_cm']:+6.2f} cm  "
              f"eyaw {row['eyaw_mrad']:+6.2f} mrad   (sigma {row['sx_cm']:.2f} / {row['sy_cm']:.2f} cm, "
              f"{row['syaw_mrad']:.2f} mrad)", flush=True)

    bus.subscribe(m.keys.trial_events, on_event)
    t0, c0 = time.perf_counter(), time.process_time()
    limit = cfg.first_launch_s + cfg.trials * 30.0
    while m.harness.now < limit and not m.world.done:
        m.harness.run_for(1.0)
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    bd = next((a.node for a in m.harness.nodes if type(a.node).__name__ == "BaseDriverNode"), None)
    m.harness.stop()
    summary: dict[str, Any] = {"trials": len(rows), "with_lidar": cfg.with_lidar, "wall_s": wall, "cpu_s": cpu}
    for key in ("ex_cm", "ey_cm", "eyaw_mrad"):
        v = [r[key] for r in rows]
        summary[key] = {"max_abs": max(map(abs, v), default=math.nan),
                        "rms": math.sqrt(sum(x * x for x in v) / len(v)) if v else math.nan}
    if bd is not None and getattr(bd, "map_loc", None) is not None:
        summary["map_fixes_fused"] = bd.ekf.fix_updates
        summary["map_refused"] = dict(bd.map_loc.refused)
    print(json.dumps(summary, indent=1))
    if a.json is not None:
        a.json.write_text(json.dumps({"summary": summary, "launches": rows}, indent=1))


if __name__ == "__main__":
    main()
