"""Container health and router entry points that need nothing but esther_shared.

    python -m esther_shared.probe alive SERVICE/INSTANCE --connect tcp/127.0.0.1:7447
        exits 0 when that service's liveliness token is on the bus (a Docker HEALTHCHECK)
    python -m esther_shared.probe router --listen tcp/0.0.0.0:7447
        runs a zenoh router until SIGINT/SIGTERM
"""

from __future__ import annotations

import argparse
import signal
import sys
import threading

from esther_shared.bus.settings import BusSettings, RouterSettings


def alive(target: str, connect: list[str], robot: str, timeout_s: float) -> int:
    from esther_shared.bus.zenoh_bus import ZenohBus
    from esther_shared.keys import Keys
    from esther_shared.scheduler import ThreadScheduler

    service, _, instance = target.partition("/")
    keys = Keys(robot)
    sched = ThreadScheduler(name="probe")
    try:
        bus = ZenohBus(BusSettings(connect=connect, robot=robot, connect_timeout_ms=int(timeout_s * 1000)), sched)
    except Exception as exc:
        print(f"no router at {connect}: {exc}", file=sys.stderr)
        return 2
    try:
        found = bus.alive_now(keys.alive(service, instance or "0"), timeout_s)
    finally:
        bus.close()
    if not found:
        print(f"{target}: not alive", file=sys.stderr)
        return 1
    return 0


def router(listen: list[str], robot: str) -> int:
    from esther_shared.bus.zenoh_bus import Router
    from esther_shared.keys import Keys

    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    with Router(RouterSettings(listen=listen)) as r:
        # The router holds a token like every service, so one health check fits all containers.
        token = r.session.liveliness().declare_token(Keys(robot).alive("router", "0"))
        print(f"router listening on {', '.join(listen)}", file=sys.stderr, flush=True)
        while not stop.wait(0.5):
            pass
        token.undeclare()
    return 0


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m esther_shared.probe")
    sub = p.add_subparsers(dest="cmd", required=True)
    a = sub.add_parser("alive")
    a.add_argument("target", help="SERVICE/INSTANCE")
    a.add_argument("--connect", action="append", default=None)
    a.add_argument("--robot", default="esther")
    a.add_argument("--timeout-s", type=float, default=2.0)
    r = sub.add_parser("router")
    r.add_argument("--listen", action="append", default=None)
    r.add_argument("--robot", default="esther")
    args = p.parse_args(argv)
    if args.cmd == "alive":
        return alive(args.target, args.connect or BusSettings().connect, args.robot, args.timeout_s)
    return router(args.listen or RouterSettings().listen, args.robot)


if __name__ == "__main__":
    sys.exit(main())
