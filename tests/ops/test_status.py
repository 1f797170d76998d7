"""`esther status` against a running stack: a router and real services as processes."""

from __future__ import annotations

import contextlib
import json
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
from factories import examples
from zenoh_helpers import client, free_port, router, stop_processes, wait_for

from esther_shared import schemas as s
from esther_shared.keys import Keys

ESTHER = str(Path(sys.executable).with_name("esther"))
K = Keys()
DET = next(m for m in examples() if isinstance(m, s.BallDetection))


def esther(*args: str, timeout: float = 60.0) -> subprocess.CompletedProcess[str]:
    return subprocess.run([ESTHER, *args], capture_output=True, text=True, timeout=timeout, check=False)


@pytest.fixture(scope="module")
def stack() -> Iterator[str]:
    """A router, the simulated world (idle: waiting for autonomous mode) and the fusion, each its own
    process."""
    with router() as endpoint:
        common = ["--set", f"bus.connect=[{endpoint}]", "--set", "log_level=warning"]
        procs = [
            # A slow tick keeps the idle world cheap on a loaded machine; nothing is launched.
            subprocess.Popen([ESTHER, "service", "sim", *common, "--set", "tick_rate_hz=50",
                              "--set", "truth_rate_hz=10", "--set", "with_lidar=false"],
                             stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL),
            subprocess.Popen([ESTHER, "service", "fusion", *common], stdout=subprocess.DEVNULL,
                             stderr=subprocess.DEVNULL),
        ]
        try:
            with client(endpoint) as bus:
                up = wait_for(lambda: {"sim", "fusion"} <= {k.split("/")[3] for k in bus.alive_now(K.all_alive)},
                              90.0, every_s=0.5)
            assert up, "the services never came up"
            yield endpoint
        finally:
            stop_processes(procs)


@contextlib.contextmanager
def fake_rigs(endpoint: str, delays_s: dict[str, float], reported_ms: dict[str, float]) -> Iterator[None]:
    """Rigs stamping detections ``delay`` before they are sent, and rigs reporting an offset in health."""
    stop = threading.Event()

    def run() -> None:
        with client(endpoint) as bus:
            pubs = {r: bus.publisher(K.detection(r)) for r in delays_s}
            health = {r: bus.publisher(K.health("camera_rig", r)) for r in reported_ms}
            seq = 0
            while not stop.wait(0.02):
                seq += 1
                for i, (r, d) in enumerate(delays_s.items()):
                    # Each rig sees a different, motionless "ball": nothing for the fusion to track.
                    at = (DET.position[0] + 100.0 * i, DET.position[1], DET.position[2])
                    pubs[r].put(DET.model_copy(update={"rig_id": r, "seq": seq, "stamp": time.time() - d,
                                                       "position": at}))
                if seq % 25 == 0:
                    for r, off in reported_ms.items():
                        health[r].put(s.Health(stamp=time.time(), service="camera_rig", instance=r,
                                               level=s.HealthLevel.OK, rate_hz=25.0, clock_offset_ms=off))

    th = threading.Thread(target=run, daemon=True)
    th.start()
    try:
        yield
    finally:
        stop.set()
        th.join(10)


@pytest.mark.slow
def test_status_reports_every_service_its_rates_and_the_rigs_clocks(stack: str) -> None:
    with fake_rigs(stack, {"rig1": 0.030, "rig2": 0.080}, {"rig3": 12.5}):
        r = esther("status", "--connect", stack, "--json", "--window-s", "4")
        text = esther("status", "--connect", stack, "--window-s", "2")
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    rows = {(x["service"], x["instance"]): x for x in out["services"]}
    assert rows[("sim", "0")]["alive"] and rows[("fusion", "0")]["alive"]
    fusion = rows[("fusion", "0")]
    assert fusion["health"] in ("ok", "degraded") and fusion["uptime_s"] > 0, out
    assert fusion["in_hz"] > 0 and fusion["latency_p50_ms"] is not None  # it took the rigs' detections
    assert rows[("sim", "0")]["health"] is not None
    assert not rows[("camera_rig", "rig3")]["alive"]  # reports health, holds no liveliness token
    assert out["mode"] is None  # no base driver in this stack
    clocks = {c["rig"]: c for c in out["rig_clocks"]}
    # Capture-to-arrival minimum: the stamp's lag plus at least the link's latency.
    assert 30.0 <= clocks["rig1"]["min_delay_ms"] < 30.0 + 500.0
    assert 80.0 <= clocks["rig2"]["min_delay_ms"] < 80.0 + 500.0
    assert clocks["rig3"]["reported_offset_ms"] == 12.5
    assert text.returncode == 0, text.stderr
    for needle in ("fusion/0", "sim/0", "mode: unknown", "rig rig3: clock offset reported 12.5 ms"):
        assert needle in text.stdout, text.stdout


def test_status_without_a_router_is_one_clear_line_and_non_zero() -> None:
    from typer.testing import CliRunner

    from esther_stack.cli import app

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    r = CliRunner().invoke(app, ["status", "--connect", endpoint])
    assert r.exit_code == 1
    lines = r.output.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"error: no router answered at {endpoint}"), r.output
