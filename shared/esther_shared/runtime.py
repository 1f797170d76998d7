"""The one way every service starts: settings from a file, CLI overrides, graceful shutdown,
liveliness, structured logs, and statistics and health on the bus."""

from __future__ import annotations

import argparse
import contextlib
import logging
import os
import signal
import sys
import threading
import time
from importlib.metadata import entry_points
from pathlib import Path
from typing import NoReturn

import numpy as np

from esther_shared.bus.core import Bus, Subscription, Token
from esther_shared.bus.settings import BusSettings, plaintext
from esther_shared.clock import Clock, WallClock
from esther_shared.config import ConfigError, load_settings
from esther_shared.keys import Keys
from esther_shared.logs import setup_logging
from esther_shared.node import Node, NodeContext, ServiceSettings
from esther_shared.scheduler import Scheduler, ThreadScheduler
from esther_shared.schemas import ServiceStats

log = logging.getLogger("esther.runtime")
ENTRY_POINT_GROUP = "esther.services"


def services() -> dict[str, str]:
    """Installed services: name -> 'module:NodeClass'."""
    return {ep.name: ep.value for ep in entry_points(group=ENTRY_POINT_GROUP)}


def load_node_class(name: str) -> type[Node]:
    for ep in entry_points(group=ENTRY_POINT_GROUP):
        if ep.name == name:
            cls = ep.load()
            if not (isinstance(cls, type) and issubclass(cls, Node)):
                raise TypeError(f"entry point {name} is not a Node")
            return cls
    known = ", ".join(sorted(services())) or "none installed"
    raise KeyError(f"no service named {name!r} (installed: {known})")


def check_transport(bus: BusSettings, insecure: bool = False) -> None:
    """Refuse plaintext endpoints where TLS is required (a court's ``bus.require_tls``), unless the
    operator explicitly asked for ``--insecure``. A simulated deployment may run either way."""
    if not bus.require_tls or insecure:
        return
    bad = plaintext(bus.connect)
    if bad:
        raise ConfigError("settings", "bus.connect",
                          f"plaintext endpoint(s) {', '.join(bad)} where bus.require_tls is set: use tls/ "
                          "endpoints with bus.tls (esther certs init), or pass --insecure explicitly")


class Attached:
    """A node wired to a bus: its liveliness token and periodic stats/health publishing."""

    def __init__(self, node_cls: type[Node], settings: ServiceSettings, bus: Bus, scheduler: Scheduler,
                 clock: Clock) -> None:
        keys = Keys(settings.bus.robot)
        service, instance = node_cls.service, settings.instance
        self.ctx = NodeContext(
            service=service,
            instance=instance,
            bus=bus,
            scheduler=scheduler,
            clock=clock,
            keys=keys,
            rng=np.random.default_rng(settings.seed),
            log=logging.getLogger(f"esther.{service}.{instance}"),
        )
        self.node = node_cls(self.ctx, settings)
        self.started_wall = time.monotonic()
        self.started = clock.now()
        self._token: Token | None = None
        self._subs: list[Subscription] = []
        self._stats_pub = bus.publisher(keys.stats(service, instance))
        self._health_pub = bus.publisher(keys.health(service, instance))
        self.period_s = settings.stats_period_s

    def start(self) -> None:
        self.node.start()
        self._token = self.ctx.bus.declare_alive(self.ctx.keys.alive(self.ctx.service, self.ctx.instance))
        self._timer = self.ctx.scheduler.call_every(self.period_s, self.publish_status)

    def publish_status(self) -> None:
        now = self.ctx.clock.now()
        self._stats_pub.put(
            ServiceStats(
                stamp=now,
                service=self.ctx.service,
                instance=self.ctx.instance,
                uptime_s=max(0.0, now - self.started),
                topics=self.ctx.bus.stats.snapshot(),
            )
        )
        self._health_pub.put(self.node.health())

    def stop(self) -> None:
        self._timer.cancel()
        try:
            self.node.stop()
        finally:
            if self._token is not None:
                self._token.undeclare()


def run(node_cls: type[Node], settings: ServiceSettings, stop_event: threading.Event | None = None,
        insecure: bool = False) -> int:
    """Run a node on the wall clock over zenoh until SIGINT/SIGTERM (or ``stop_event``).

    ConfigError if the settings require TLS and name a plaintext endpoint (see ``check_transport``).
    """
    from esther_shared.bus.zenoh_bus import ZenohBus

    check_transport(settings.bus, insecure)

    stop = stop_event or threading.Event()
    if threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, lambda *_: stop.set())
    clock = WallClock()
    scheduler = ThreadScheduler(clock, name=node_cls.service)
    bus = ZenohBus(settings.bus, scheduler, clock)
    attached = Attached(node_cls, settings, bus, scheduler, clock)
    scheduler.start()
    done = threading.Event()

    def start_on_scheduler() -> None:
        attached.start()
        done.set()

    scheduler.post(start_on_scheduler)
    done.wait(30.0)
    log.info("started %s/%s, bus %s", node_cls.service, settings.instance, settings.bus.connect)
    try:
        while not stop.wait(0.2):
            pass
    finally:
        log.info("stopping")
        stopped = threading.Event()

        def stop_on_scheduler() -> None:
            try:
                attached.stop()
            finally:
                stopped.set()

        scheduler.post(stop_on_scheduler)
        stopped.wait(5.0)
        scheduler.stop()
        bus.close()
    return 0


def exit_process(code: int) -> NoReturn:
    """End a service's process once ``run`` has stopped it: flush, then ``os._exit``.

    After the bus is closed zenoh's own threads may still be unwinding; the interpreter's
    finalisation tearing them down now and then aborts the process ("FATAL: exception not
    rethrown", SIGABRT) and turns a clean stop into a crash. Everything is stopped and flushed
    by now, so nothing is lost by skipping finalisation.
    """
    logging.shutdown()
    for stream in (sys.stdout, sys.stderr):
        with contextlib.suppress(Exception):
            stream.flush()
    os._exit(code)


def main(node_cls: type[Node] | None = None, argv: list[str] | None = None) -> int:
    """``python -m esther_<service> --config FILE --set key=value``."""
    parser = argparse.ArgumentParser(prog=f"esther service {node_cls.service if node_cls else 'NAME'}")
    if node_cls is None:
        parser.add_argument("name")
    parser.add_argument("--config", type=Path, default=None, help="settings file (YAML or JSON)")
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE")
    parser.add_argument("--insecure", action="store_true", help="allow plaintext endpoints where bus.require_tls")
    args = parser.parse_args(argv)
    try:
        cls = node_cls or load_node_class(args.name)
        settings = load_settings(cls.settings_model, args.config, args.overrides)
        check_transport(settings.bus, args.insecure)
    except (ConfigError, KeyError, TypeError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    setup_logging(cls.service, settings.instance, settings.log_level)
    return run(cls, settings, insecure=args.insecure)
