"""``esther sim`` (the simulated match, every service its own process) and ``esther bench table1``
(the same nodes in the deterministic harness)."""

from __future__ import annotations

import json
import math
import os
import socket
import threading
import time
from pathlib import Path
from typing import Annotated, Any

import typer

from esther_stack.cli import app, bench_app, fail
from esther_stack.match import (
    BLOCK_TRIALS,
    RIG_IDS,
    MatchConfig,
    compile_kernels,
    latency_summary,
    plane_x,
    real_time,
    run_blocks,
    service_plan,
)

# Nice value of the camera rigs in esther sim (see where the Supervisor is made).
RIG_NICE = {"camera_rig": 5}

PAPER = {  # Table I (REFERENCE.md): hit / success
    "court-8m": (0.73, 0.66), "court-12m": (0.60, 0.53), "lab-launcher": (0.93, 0.80), "lab-human": (0.40, 0.33),
}


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _table(summary: dict[str, Any], scenario: str) -> str:
    hit, suc = PAPER.get(scenario, (math.nan, math.nan))
    rows = [
        ("launch to plane", f"{summary.get('launch_distance_m', math.nan):.2f} m"),
        ("launch speed", f"{summary.get('launch_speed_mps', math.nan):.2f} m/s"),
        ("lateral IQR / std",
         f"{summary.get('lateral_iqr_m', math.nan):.2f} / {summary.get('lateral_std_m', math.nan):.2f} m"),
        ("hit", f"{100 * summary['hit_rate']:.0f}%  (paper {100 * hit:.0f}%)"),
        ("success", f"{100 * summary['success_rate']:.0f}%  (paper {100 * suc:.0f}%)"),
        ("trials", str(summary["trials"])),
    ]
    return "\n".join(f"  {k:>18}: {v}" for k, v in rows)


def _scenario_arg(scenario: str | None, scenario_file: Path | None) -> str:
    if scenario_file is not None:
        if not scenario_file.exists():
            raise fail(f"{scenario_file}: no such scenario file")
        return str(scenario_file.resolve())
    return scenario or "court-8m"


@app.command()
def sim(  # noqa: PLR0917 - typer options
    scenario: Annotated[str | None, typer.Option(help="court-8m, court-12m, lab-launcher or lab-human")] = None,
    scenario_file: Annotated[Path | None, typer.Option(help="a scenario YAML file (a copy of one you changed)")] = None,
    trials: Annotated[int, typer.Option(min=1, help="balls to feed (the paper: 15)")] = 15,
    seed: Annotated[int, typer.Option(min=0)] = 0,
    report: Annotated[Path | None, typer.Option(help="report folder (default reports/sim-<time>)")] = None,
    # HD: a court-8m ball is 2.4-6 px there (at VGA 1-3 px, below the orange threshold) and six
    # rigs still run at ~25 Hz beside the match on two cores.
    resolution: Annotated[str, typer.Option(help="simulated cameras' ZED mode: VGA, HD, FHD, 2K")] = "HD",
    rerun: Annotated[bool, typer.Option(help="write a Rerun recording (match.rrd)")] = True,
    lidar: Annotated[bool, typer.Option(help="simulate the LiDAR and localize the chair on the hall map")] = True,
    timeout_s: Annotated[float, typer.Option(help="give up after this long (0: trials x 30 s)")] = 0.0,
) -> None:
    """The simulated match in real time: world, six rendering rigs, fusion, strategizer and drivers, each its own
    process over zenoh; prints Table I and writes a report (summary.json, trials.csv, figures, match.rrd)."""
    from esther_shared import schemas as s
    from esther_shared.bus.settings import BusSettings, RouterSettings
    from esther_shared.bus.zenoh_bus import Router, ZenohBus
    from esther_shared.keys import Keys
    from esther_shared.scheduler import ThreadScheduler
    from esther_stack.report import TrialLog
    from esther_stack.supervisor import Supervisor

    scen = _scenario_arg(scenario, scenario_file)
    try:
        px = plane_x(scen)
    except Exception as exc:
        raise fail(str(exc)) from None
    if resolution.upper() not in ("VGA", "HD", "FHD", "2K"):
        raise fail(f"unknown resolution {resolution!r}: VGA, HD, FHD or 2K")
    folder = report or Path("reports") / time.strftime("sim-%Y%m%d-%H%M%S")
    folder.mkdir(parents=True, exist_ok=True)
    cfg = MatchConfig(scenario=scen, trials=trials, seed=seed, vision="images", resolution=resolution.upper(),  # type: ignore[arg-type]
                      with_lidar=lidar)
    real_time(cfg)
    endpoint = f"tcp/127.0.0.1:{_free_port()}"
    keys = Keys(cfg.robot)
    log = TrialLog(px)
    rec = None
    if rerun:
        from esther_sim.render import load_rigs
        from esther_stack.rerun_log import MatchRecording

        rec = MatchRecording(folder / "match.rrd", load_rigs("court"))
    lock = threading.Lock()
    stamps: dict[str, list[float]] = {"detection_ms": [], "prediction_ms": []}
    finished = threading.Event()
    alive: set[str] = set()

    def on_event(m: s.TrialEvent, k: str) -> None:
        with lock:
            log.on_event(m)
            if rec is not None:
                rec.event(m)
        if m.kind == s.TrialEventKind.OUTCOME:
            done = len(log.done())
            typer.echo(f"  trial {m.trial:>3}: {m.outcome.value if m.outcome else '?':<16} {m.detail:<6} "
                       f"chair moved {m.chair_moved_m or 0.0:.2f} m   [{done}/{trials}]", err=True)
            if done >= trials:
                finished.set()

    def on_prediction(m: s.BallPrediction, k: str) -> None:
        stamps["prediction_ms"].append((time.time() - m.stamp) * 1e3)
        with lock:
            log.on_prediction(m)
            if rec is not None:
                rec.prediction(m)

    def on_detection(m: s.BallDetection, k: str) -> None:
        stamps["detection_ms"].append((time.time() - m.stamp) * 1e3)
        if rec is not None:
            with lock:
                rec.detection(m)

    def locked(fn: Any) -> Any:
        def run(m: Any, k: str) -> None:
            with lock:
                fn(m)
        return run

    # The rigs render and detect a third of the machine's CPU: on two cores they yield to the world,
    # the fusion, the strategizer and the drivers (their frames come a little late or are skipped,
    # rather than the control loops stalling for hundreds of ms). On a court each rig has its Jetson.
    sup = Supervisor(folder / "logs", nice=dict(RIG_NICE))
    died: list[str] = []
    mode_now: list[s.ModeState | None] = [None]
    requests = [0]
    drops: list[str] = []
    typer.echo(f"esther sim: {scen}, {trials} trials, seed {seed}; report in {folder}", err=True)
    with Router(RouterSettings(listen=[endpoint])), sup.running():
        sched = ThreadScheduler(name="observer")
        sched.start()
        obs = ZenohBus(BusSettings(connect=[endpoint], robot=cfg.robot), sched)
        obs.subscribe(keys.trial_events, on_event)
        obs.subscribe(keys.ball_prediction, on_prediction)
        obs.subscribe(keys.all_detections, on_detection)
        obs.subscribe(keys.all_stats, lambda m, k: log.on_stats(m))
        obs.subscribe(keys.all_health, lambda m, k: log.on_health(m))
        if rec is not None:
            obs.subscribe(keys.sim_truth, locked(rec.truth), latest_only=True)
            obs.subscribe(keys.ball_state, locked(rec.state), latest_only=True)
        obs.watch_alive(keys.all_alive, lambda k, a: alive.add(k) if a else alive.discard(k))
        obs.subscribe(keys.mode, lambda m, k: mode_now.__setitem__(0, m))
        plan = service_plan(cfg)
        expected = {keys.alive(svc, settings.get("instance", "0")) for _, svc, settings in plan}
        if (took := compile_kernels(plan)) > 2.0:
            typer.echo(f"  the fusion's kernels compiled in {took:.0f} s (once per machine and version)", err=True)
        try:
            for name, service, settings in plan:  # a Ctrl-C while they start is an interruption too
                sup.start_service(name, service, dict(settings, bus={"robot": cfg.robot, "connect": [endpoint]}))
            t_up = time.monotonic() + 60.0
            while not expected <= alive and time.monotonic() < t_up:
                if (deaths := sup.deaths()):
                    died += [f"{d.name} exited with {d.exit_code}:\n{d.log_tail}" for d in deaths]
                    break
                time.sleep(0.2)
            if not died and not expected <= alive:
                missing = sorted(k.rsplit("/", 2)[-2] + "/" + k.rsplit("/", 1)[-1] for k in expected - alive)
                died.append(f"services not up after 60 s: {', '.join(missing)}")
            if not died:
                typer.echo(f"  all {len(expected)} services up; requesting autonomous mode", err=True)
                limit = time.monotonic() + (timeout_s or trials * 30.0 + 60.0)
                next_request = 0.0
                while not finished.wait(0.5):
                    if (deaths := sup.deaths()):
                        died += [f"{d.name} exited with {d.exit_code}:\n{d.log_tail}" for d in deaths]
                        break
                    if time.monotonic() > limit:
                        died.append("timed out before every trial ended")
                        break
                    # The operator's part: ask for autonomy, and ask again if the robot dropped out of
                    # it (never after an E-stop). Each drop is reported.
                    m = mode_now[0]
                    if (m is None or m.mode == s.RobotMode.IDLE) and time.monotonic() >= next_request:
                        next_request = time.monotonic() + 2.0
                        if m is not None and requests[0]:
                            drops.append(f"{m.stamp:.3f}: {m.source} {m.reason}".strip())
                            typer.echo(f"  robot left autonomous mode ({m.source}: {m.reason}); asking again",
                                       err=True)
                        replies = obs.query(keys.mode_request, s.ModeRequest(
                            stamp=time.time(), mode=s.RobotMode.AUTONOMOUS, requester="ops"), timeout_s=5.0)
                        requests[0] += 1
                        if not replies or not replies[0].accepted:
                            why = replies[0].reason if replies else "no reply from the base driver"
                            typer.echo(f"  autonomous mode refused: {why}", err=True)
                        else:
                            mode_now[0] = s.ModeState(stamp=replies[0].stamp, mode=replies[0].mode, source="ops")
        except KeyboardInterrupt:
            died.append("interrupted (Ctrl-C)")
        finally:
            # A session interrupted inside a query can take its time to close: not the operator's.
            closer = threading.Thread(target=obs.close, daemon=True)
            closer.start()
            closer.join(5.0)
            sched.stop()
    if rec is not None:
        rec.close()

    def pct(v: list[float]) -> dict[str, float]:
        import numpy as np

        return {"p50": float(np.percentile(v, 50)), "p99": float(np.percentile(v, 99))} if v else {}

    rigs = {k: {"rate_hz": h.rate_hz, "dropped": h.dropped, "last_error": h.last_error}
            for k, h in sorted(log.health.items()) if k.startswith("camera_rig/")}
    extra = {
        "scenario": scen, "seed": seed, "conditions": cfg.conditions(), "mode": "esther sim (processes, real time)",
        "paper": dict(zip(("hit_rate", "success_rate"), PAPER.get(Path(scen).stem, (None, None)), strict=True)),
        "rigs": rigs,
        "latency_ms": {"capture_to_observer_detection": pct(stamps["detection_ms"]),
                       "capture_to_observer_prediction": pct(stamps["prediction_ms"])},
        "services": latency_summary(log.stats, keys),
        "problems": died,
        "autonomy_drops": drops,
    }
    from esther_sim.reach import nominal_contact_y

    summary = log.write(folder, extra=extra, reach=nominal_contact_y)
    typer.echo(_table(summary, Path(scen).stem), err=True)
    for rid in RIG_IDS:
        r = rigs.get(f"camera_rig/{rid}")
        if r:
            typer.echo(f"  {rid}: {r['rate_hz']:.1f} Hz, {r['dropped']} dropped", err=True)
    typer.echo(f"report: {folder}", err=True)
    if died:
        for d in died:
            typer.echo(f"error: {d}", err=True)
        raise typer.Exit(1)


@bench_app.command("table1")
def bench_table1(  # noqa: PLR0917 - typer options
    scenario: Annotated[str, typer.Option(help="scenario name or YAML path")] = "court-8m",
    trials: Annotated[int, typer.Option(min=1)] = 100,
    seed: Annotated[int, typer.Option(min=0)] = 0,
    vision: Annotated[str, typer.Option(help="images (render and detect) or model (noise model)")] = "model",
    noise: Annotated[str, typer.Option(help="rig (the rigs' own anisotropic noise) or original")] = "rig",
    json_out: Annotated[Path | None, typer.Option("--json", help="write the figures here")] = None,
    report: Annotated[Path | None, typer.Option(help="also write the report folder (CSV, figures)")] = None,
    jobs: Annotated[int, typer.Option(min=0, help="worker processes (0: one per core); the figures do not "
                                                  "depend on it")] = 0,
) -> None:
    """Table I in the deterministic harness: the same service cores, virtual time, blocks of trials side by side."""
    if vision not in ("images", "model"):
        raise fail("--vision is images or model")
    if noise not in ("rig", "original"):
        raise fail("--noise is rig or original")
    try:
        plane_x(scenario)
    except Exception as exc:
        raise fail(str(exc)) from None
    cfg = MatchConfig(scenario=scenario, trials=trials, seed=seed, vision=vision, noise=noise,  # type: ignore[arg-type]
                      resolution="HD" if vision == "images" else "FHD")
    t0 = time.perf_counter()

    def progress(n: int, total: int) -> None:
        typer.echo(f"  {n}/{total} trials, {time.perf_counter() - t0:.0f} s", err=True)

    m = run_blocks(cfg, jobs or len(os.sched_getaffinity(0)), progress=progress)
    extra = {"benchmark": "table1", "scenario": scenario, "seed": seed, "vision": vision, "noise": noise,
             "conditions": cfg.conditions(), "wall_s": m.wall_s, "virtual_s": m.virtual_s, "jobs": m.jobs,
             "blocks": m.blocks, "block_trials": BLOCK_TRIALS,
             "paper": dict(zip(("hit_rate", "success_rate"), PAPER.get(Path(scenario).stem, (None, None)),
                               strict=True))}
    if report is not None:
        from esther_sim.reach import nominal_contact_y

        summary = m.log.write(report, extra=extra, reach=nominal_contact_y)
    else:
        summary = {**m.log.summary(), **extra}
    summary = {**summary, "trials": summary["trials"]}
    typer.echo(_table(summary, Path(scenario).stem))
    typer.echo(f"  {'wall time':>18}: {m.wall_s:.0f} s for {m.virtual_s:.0f} s of court time "
               f"({m.blocks} blocks of {BLOCK_TRIALS} trials, {m.jobs} at a time)")
    if json_out is not None:
        from esther_stack.report import _finite

        json_out.parent.mkdir(parents=True, exist_ok=True)
        per = summary.pop("per_trial", [])
        out = {**summary, "per_trial": per}
        json_out.write_text(json.dumps(_finite(out), indent=2))
