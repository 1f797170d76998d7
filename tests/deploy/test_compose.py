"""The simulated match in containers: images from a wheelhouse, the simulated compose, a few launches."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest
import yaml

from esther_shared import schemas as s
from esther_shared.keys import Keys
from esther_stack.commands.deploy import sim_configs

ROOT = Path(__file__).resolve().parents[2]
COMPOSE = ROOT / "deploy" / "sim" / "compose.yaml"
# The services only: the CLI's extras (Rerun, matplotlib) stay out of the images.
PACKAGES = "esther-sim esther-camera-rig esther-fusion esther-strategizer esther-base-driver esther-arm-driver"
BASE = "esther-base:bookworm"
IMAGE = "esther:ci"


def test_sim_configs_match_the_match_plan() -> None:
    want = sim_configs(trials=3)
    for name, settings in want.items():
        got = yaml.safe_load((COMPOSE.parent / "config" / f"{name}.yaml").read_text())
        assert got == settings, f"deploy/sim/config/{name}.yaml is stale: run esther deploy sim-configs --trials 3"
    compose = yaml.safe_load(COMPOSE.read_text())
    assert set(compose["services"]) == {"router", *want}


def _run(*cmd: str, timeout: float = 900, **kw: object) -> subprocess.CompletedProcess[str]:
    return subprocess.run(list(cmd), check=True, text=True, capture_output=True, timeout=timeout, cwd=ROOT, **kw)  # type: ignore[call-overload]


def _docker_ready() -> bool:
    return shutil.which("docker") is not None and subprocess.run(
        ["docker", "info"], capture_output=True, check=False).returncode == 0


def _compose() -> list[str]:
    exe = shutil.which("docker-compose") or str(Path(sys.executable).parent / "docker-compose")
    return [exe, "-f", str(COMPOSE), "-p", "esther-ci"]


@pytest.mark.slow
@pytest.mark.docker
def test_simulated_match_in_containers() -> None:
    if not _docker_ready():
        if os.environ.get("CI"):
            pytest.fail("no Docker engine: .ci/run starts one")
        pytest.skip("no Docker engine here (CI starts one)")
    images = _run("docker", "images", "--format", "{{.Repository}}:{{.Tag}}").stdout.split()
    if BASE not in images:
        tar = ROOT / "build" / "base.tar"
        tar.parent.mkdir(exist_ok=True)
        _run("mmdebstrap", "--variant=minbase", "--include=python3,python3-venv,python3-pip,ca-certificates",
             "bookworm", str(tar))
        _run("docker", "import", str(tar), BASE)
        tar.unlink()
    _run(str(ROOT / "dev"), "wheelhouse")
    _run("docker", "build", "-q", "-f", "deploy/Dockerfile", "--build-arg", f"BASE={BASE}",
         "--build-arg", f"PACKAGES={PACKAGES}", "-t", IMAGE, ".", timeout=1800)
    # The fusion's numba kernels were compiled at build: the service user loads them from the image's
    # cache instead of compiling for ~10 s before its first fix.
    probe = ("from esther_fusion import dynamics, ekf, tracker; tracker.warm_up(); "
             "st = [f.stats for f in (dynamics.propagate, dynamics._advance, ekf._update, tracker._learn3)]; "
             "print(sum(len(s.cache_hits) for s in st), sum(len(s.cache_misses) for s in st))")
    hits, misses = map(int, _run("docker", "run", "--rm", "--network", "none", IMAGE, "python", "-c", probe,
                                 timeout=120).stdout.split())
    assert hits >= 4 and misses == 0, f"numba kernels at start-up: {hits} from the image's cache, {misses} compiled"
    env = dict(os.environ, ESTHER_IMAGE=IMAGE)
    compose = _compose()
    from zenoh_helpers import client, wait_for

    try:
        _run(*compose, "up", "-d", env=env, timeout=300)
        keys = Keys()
        with client("tcp/127.0.0.1:7447") as bus:
            outcomes: list[s.TrialEvent] = []
            seen: list[str] = []  # every trial event and mode change, for the failure message
            t0 = time.time()

            def on_event(m: s.TrialEvent, k: str) -> None:
                seen.append(f"{time.time() - t0:6.1f} s trial {m.trial} {m.kind.value} {m.outcome or ''} {m.detail}")
                if m.outcome:
                    outcomes.append(m)

            bus.subscribe(keys.trial_events, on_event)
            expected = {keys.alive(v["service"], v["instance"]) for v in _services().values()}
            assert wait_for(lambda: expected <= set(bus.alive_now(keys.all_alive)), 120.0), (
                sorted(expected - set(bus.alive_now(keys.all_alive))))
            modes: list[s.ModeState] = []

            def on_mode(m: s.ModeState, k: str) -> None:
                if not modes or (modes[-1].mode, modes[-1].reason) != (m.mode, m.reason):
                    seen.append(f"{time.time() - t0:6.1f} s mode {m.mode.value} by {m.source}: {m.reason}")
                modes.append(m)

            bus.subscribe(keys.mode, on_mode)

            def operator() -> bool:
                """Ask for autonomy whenever the robot is not autonomous (as esther sim does)."""
                if len(outcomes) >= 3:
                    return True
                if not modes or modes[-1].mode != s.RobotMode.AUTONOMOUS:
                    replies = bus.query(keys.mode_request, s.ModeRequest(
                        stamp=time.time(), mode=s.RobotMode.AUTONOMOUS, requester="ops"), timeout_s=5.0)
                    if not any(r.accepted for r in replies):
                        why = "; ".join(r.reason for r in replies) or "no reply"
                        seen.append(f"{time.time() - t0:6.1f} s autonomy not granted: {why}")
                return False

            if not wait_for(operator, 600.0, every_s=2.0):
                pytest.fail(f"{len(outcomes)} trials ended in 600 s\n" + "\n".join(seen[-80:])
                            + _logs(compose, env))
        def health() -> dict[str, str]:
            ps = _run(*compose, "ps", "--format", "json", env=env).stdout
            rows = [json.loads(line) for line in ps.splitlines() if line.strip()] \
                if not ps.lstrip().startswith("[") else json.loads(ps)
            return {r["Service"]: r.get("Health", "") for r in rows}

        # Health checks run every 30 s (deploy/sim/compose.yaml): give every container a few rounds.
        assert wait_for(lambda: len(h := health()) == 12 and set(h.values()) == {"healthy"}, 150.0, every_s=5.0), (
            {k: v for k, v in health().items() if v != "healthy"})
    finally:
        subprocess.run([*compose, "down", "--timeout", "10"], env=env, capture_output=True, check=False, cwd=ROOT)


def _logs(compose: list[str], env: dict[str, str]) -> str:
    """The last lines of the containers that decide whether balls are fed and played."""
    out = []
    for name in ("sim", "base_driver", "strategizer", "arm_driver", "fusion"):
        r = subprocess.run([*compose, "logs", "--no-color", "--tail", "25", name], env=env, capture_output=True,
                           text=True, check=False, cwd=ROOT, timeout=60)
        out.append(f"\n--- {name} ---\n{r.stdout[-4000:]}{r.stderr[-1000:]}")
    return "".join(out)


def _services() -> dict[str, dict[str, str]]:
    compose = yaml.safe_load(COMPOSE.read_text())
    return {n: {"service": c["environment"]["ESTHER_SERVICE"], "instance": c["environment"]["ESTHER_INSTANCE"]}
            for n, c in compose["services"].items()}
