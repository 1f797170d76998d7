"""``esther bench bus``: latency between two processes through the router, and schema cost."""

from __future__ import annotations

import json
import multiprocessing as mp
import time
from pathlib import Path
from typing import Annotated, Any

import typer

from esther_stack.cli import bench_app


def sample_message(size_bytes: int = 1000) -> Any:
    """A realistic ~1 kB message: a ball prediction with a sampled trajectory."""
    from esther_shared import schemas as s

    def make(n: int) -> s.BallPrediction:
        return s.BallPrediction(
            stamp=time.time(),
            flight_id=7,
            plane_x=0.0,
            crosses=True,
            t_cross=time.time() + 1.2,
            t_cross_std=0.012,
            point=(0.0, 0.41, 1.32),
            covariance=((0.0, 0.0, 0.0), (0.0, 0.004, 0.0001), (0.0, 0.0001, 0.002)),
            velocity=(-7.1, 0.3, -1.2),
            bounces_before=1,
            confident=True,
            trajectory=tuple((1.0 + 0.01 * i, 8.0 - 0.07 * i, 0.3 + 0.001 * i, 1.1) for i in range(n)),
        )

    n = 1
    while len(s.encode(make(n))) < size_bytes:
        n += 1
    return make(n)


def _subscriber(endpoint: str, n: int, ready: Any, out: Any) -> None:
    import threading

    from esther_shared.bus.settings import BusSettings
    from esther_shared.bus.zenoh_bus import ZenohBus
    from esther_shared.keys import Keys, Topic
    from esther_shared.scheduler import ThreadScheduler
    from esther_shared.schemas import BallPrediction

    sched = ThreadScheduler()
    sched.start()
    bus = ZenohBus(BusSettings(connect=[endpoint]), sched)
    lat: list[float] = []
    done = threading.Event()
    topic = Topic(Keys().root + "/bench/bus", BallPrediction)

    def on_msg(msg: BallPrediction, key: str) -> None:
        lat.append(time.time() - msg.stamp)
        if len(lat) >= n:
            done.set()

    bus.subscribe(topic, on_msg)
    ready.set()
    done.wait(60.0)
    out.put(lat)
    bus.close()
    sched.stop()


def _publisher(endpoint: str, n: int, rate_hz: float, go: Any) -> None:
    from esther_shared.bus.settings import BusSettings
    from esther_shared.bus.zenoh_bus import ZenohBus
    from esther_shared.keys import Keys, Topic
    from esther_shared.scheduler import ThreadScheduler
    from esther_shared.schemas import BallPrediction

    sched = ThreadScheduler()
    bus = ZenohBus(BusSettings(connect=[endpoint]), sched)
    pub = bus.publisher(Topic(Keys().root + "/bench/bus", BallPrediction))
    proto = sample_message()
    go.wait(30.0)
    time.sleep(0.5)  # let the subscription propagate through the router
    period = 1.0 / rate_hz
    t_next = time.perf_counter()
    for _ in range(n + 200):  # a few extra in case the first ones race the subscription
        pub.put(proto.model_copy(update={"stamp": time.time()}))
        t_next += period
        delay = t_next - time.perf_counter()
        if delay > 0:
            time.sleep(delay)
    time.sleep(0.5)
    bus.close()


def measure_latency(n: int = 5000, rate_hz: float = 1000.0, port: int = 17461) -> dict[str, float]:
    import numpy as np

    from esther_shared.bus.settings import RouterSettings
    from esther_shared.bus.zenoh_bus import Router

    endpoint = f"tcp/127.0.0.1:{port}"
    ctx = mp.get_context("spawn")  # zenoh sessions must not cross a fork
    with Router(RouterSettings(listen=[endpoint])):
        ready, out = ctx.Event(), ctx.Queue()
        sub = ctx.Process(target=_subscriber, args=(endpoint, n, ready, out))
        pub = ctx.Process(target=_publisher, args=(endpoint, n, rate_hz, ready))
        sub.start()
        pub.start()
        try:
            lat = out.get(timeout=120.0)
        finally:
            pub.join(30.0)
            sub.join(30.0)
            for p in (pub, sub):
                if p.is_alive():
                    p.kill()
    arr = np.asarray(lat[:n]) * 1e3
    return {
        "messages": int(arr.size),
        "rate_hz": rate_hz,
        "latency_p50_ms": float(np.percentile(arr, 50)),
        "latency_p99_ms": float(np.percentile(arr, 99)),
        "latency_max_ms": float(arr.max()),
    }


def measure_codec(iterations: int = 20000) -> dict[str, float]:
    from esther_shared.schemas import BallPrediction, decode, encode

    msg = sample_message()
    payload = encode(msg)
    for _ in range(200):
        decode(BallPrediction, encode(msg))
    t0 = time.perf_counter()
    for _ in range(iterations):
        decode(BallPrediction, encode(msg))
    dt = time.perf_counter() - t0
    return {"message_bytes": len(payload), "encode_decode_us": dt / iterations * 1e6}


@bench_app.command("bus")
def bench_bus(
    json_out: Annotated[Path | None, typer.Option("--json", help="write the figures here")] = None,
    messages: Annotated[int, typer.Option(min=100, help="messages to time")] = 5000,
    rate_hz: Annotated[float, typer.Option(min=1.0, help="publishing rate")] = 1000.0,
    port: Annotated[int, typer.Option(help="router port on 127.0.0.1")] = 17461,
) -> None:
    """p50/p99 latency between two processes through a router (1 kB at 1 kHz), and encode+decode cost."""
    codec = measure_codec()
    lat = measure_latency(messages, rate_hz, port)
    result = {
        "benchmark": "bus",
        "conditions": "two processes (spawned), client -> in-process router -> client on 127.0.0.1; "
        "BallPrediction JSON payloads",
        **lat,
        **codec,
        "goal_latency_p99_ms": 2.0,
        "goal_encode_decode_us": 50.0,
    }
    for k, v in result.items():
        typer.echo(f"{k:>22}: {v:.3f}" if isinstance(v, float) else f"{k:>22}: {v}")
    if json_out is not None:
        json_out.parent.mkdir(parents=True, exist_ok=True)
        json_out.write_text(json.dumps(result, indent=2))
