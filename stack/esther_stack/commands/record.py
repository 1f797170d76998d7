"""``esther record`` and ``esther play``: MCAP recordings of the bus."""

from __future__ import annotations

import signal
import threading
import time
from pathlib import Path
from typing import TYPE_CHECKING, Annotated

import typer

from esther_stack.cli import app, fail

if TYPE_CHECKING:
    from esther_shared.bus.zenoh_bus import ZenohBus
    from esther_shared.scheduler import ThreadScheduler


def _bus(connect: str, robot: str) -> tuple[ZenohBus, ThreadScheduler]:
    from esther_shared.bus.settings import BusSettings
    from esther_shared.bus.zenoh_bus import ZenohBus
    from esther_shared.scheduler import ThreadScheduler

    sched = ThreadScheduler(name="cli")
    sched.start()
    # Fail fast when no router answers, instead of waiting for ever.
    return ZenohBus(BusSettings(connect=[connect], robot=robot, connect_timeout_ms=3000), sched), sched


@app.command()
def record(
    out: Annotated[Path, typer.Argument(help="the .mcap file to write")],
    connect: Annotated[str, typer.Option(help="router endpoint")] = "tcp/127.0.0.1:7447",
    robot: Annotated[str, typer.Option(help="robot name in the keys")] = "esther",
    duration_s: Annotated[float, typer.Option(min=0.0, help="stop after this long (0: until Ctrl-C)")] = 0.0,
) -> None:
    """Record every key of the robot, each with its JSON schema, into an MCAP file."""
    from esther_shared.keys import Keys
    from esther_stack.recording import McapRecorder

    keys = Keys(robot)
    try:
        bus, sched = _bus(connect, robot)
    except Exception as exc:
        raise fail(f"no router answered at {connect}: {exc}") from None
    rec = McapRecorder(out, keys)
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    first = threading.Event()

    def on_message(key: str, payload: bytes) -> None:
        rec.put(key, payload, time.time())
        first.set()

    sub = bus.subscribe_raw(f"{keys.root}/**", on_message)
    typer.echo(f"recording {keys.root}/** to {out}", err=True)
    t_end = time.monotonic() + duration_s if duration_s > 0 else float("inf")
    told = False
    while not stop.wait(0.2) and time.monotonic() < t_end:
        if first.is_set() and not told:
            told = True
            typer.echo("recording: messages arriving", err=True)  # a silent bus is the usual mistake
    sub.close()
    bus.close()
    sched.stop()
    rec.close()
    typer.echo(f"recorded {rec.count} messages on {len(rec._channels)} keys to {out}", err=True)


@app.command()
def play(
    src: Annotated[Path, typer.Argument(help="the .mcap file to republish")],
    connect: Annotated[str, typer.Option(help="router endpoint")] = "tcp/127.0.0.1:7447",
    robot: Annotated[str, typer.Option(help="robot name in the keys")] = "esther",
    speed: Annotated[float, typer.Option(min=0.01, help="playback speed factor")] = 1.0,
    include_sim: Annotated[bool, typer.Option(help="also republish simulation-only keys")] = True,
) -> None:
    """Republish a recording in time order, with its original timing (scaled by --speed)."""
    from esther_stack.recording import read

    if not src.exists():
        raise fail(f"{src}: no such file")
    try:
        bus, sched = _bus(connect, robot)
    except Exception as exc:
        raise fail(f"no router answered at {connect}: {exc}") from None
    n = 0
    t0_log: float | None = None
    t0_wall = time.monotonic()
    try:
        for m in read(src):
            if not include_sim and "/sim/" in m.key:
                continue
            if t0_log is None:
                t0_log = m.log_time_s
            delay = (m.log_time_s - t0_log) / speed - (time.monotonic() - t0_wall)
            if delay > 0:
                time.sleep(delay)
            bus.publish_raw(m.key, m.payload)
            n += 1
    except Exception as exc:
        raise fail(f"{src}: not a readable MCAP recording ({exc})") from None
    finally:
        time.sleep(0.2)
        bus.close()
        sched.stop()
    typer.echo(f"played {n} messages from {src}", err=True)
