"""Routers and client buses for tests, on free loopback ports."""

from __future__ import annotations

import contextlib
import os
import socket
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path

from esther_shared.bus.settings import BusSettings, RouterSettings
from esther_shared.bus.zenoh_bus import Router, ZenohBus
from esther_shared.scheduler import ThreadScheduler

LIB = Path(__file__).parent


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


@contextlib.contextmanager
def router() -> Iterator[str]:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    with Router(RouterSettings(listen=[endpoint])):
        yield endpoint


@contextlib.contextmanager
def client(endpoint: str) -> Iterator[ZenohBus]:
    sched = ThreadScheduler()
    sched.start()
    bus = ZenohBus(BusSettings(connect=[endpoint]), sched)
    try:
        yield bus
    finally:
        bus.close()
        sched.stop()


def spawn_echo(endpoint: str, *extra: str) -> subprocess.Popen[bytes]:
    env = dict(os.environ, PYTHONPATH=str(LIB))
    return subprocess.Popen(
        [sys.executable, str(LIB / "echo_service.py"), f"bus.connect=[{endpoint}]", *extra],
        env=env,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
    )


def wait_for(pred: Callable[[], bool], timeout_s: float = 10.0, every_s: float = 0.05) -> bool:
    t_end = time.monotonic() + timeout_s
    while time.monotonic() < t_end:
        if pred():
            return True
        time.sleep(every_s)
    return pred()


def stop_processes(procs: list[subprocess.Popen[bytes]] | list[subprocess.Popen[str]], grace_s: float = 15.0) -> None:
    """SIGTERM every process, then wait; kill whichever does not exit in ``grace_s``."""
    for p in procs:
        p.terminate()
    for p in procs:
        try:
            p.wait(grace_s)
        except subprocess.TimeoutExpired:
            p.kill()
