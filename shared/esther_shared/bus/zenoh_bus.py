"""The bus over eclipse-zenoh: every service a client of a router, multicast scouting off."""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable
from typing import Any

import zenoh
from pydantic import BaseModel

from esther_shared.bus.core import Bus, Subscription, Token
from esther_shared.bus.settings import BusSettings, RouterSettings
from esther_shared.clock import Clock
from esther_shared.keys import Delivery, Service
from esther_shared.scheduler import Scheduler
from esther_shared.schemas import encode

log = logging.getLogger("esther.bus")
_init_lock = threading.Lock()
_initialised: list[bool] = []


def _init_zenoh_logging() -> None:
    with _init_lock:
        if not _initialised:
            zenoh.init_log_from_env_or("error")
            _initialised.append(True)


# Each priority has its own transmission queue: events and the E-stop never wait behind (or are
# dropped with) a full queue of streams. zenoh's defaults are the streams': data priority, drop.
_QOS: dict[Delivery, dict[str, Any]] = {
    Delivery.STREAM: {"congestion_control": zenoh.CongestionControl.DROP, "priority": zenoh.Priority.DATA},
    Delivery.EVENT: {"congestion_control": zenoh.CongestionControl.BLOCK, "priority": zenoh.Priority.INTERACTIVE_HIGH},
    Delivery.SAFETY: {"congestion_control": zenoh.CongestionControl.BLOCK, "priority": zenoh.Priority.REAL_TIME,
                      "express": True},
}


class ZenohBus(Bus):
    def __init__(self, settings: BusSettings, scheduler: Scheduler, clock: Clock | None = None) -> None:
        super().__init__(scheduler, clock)
        _init_zenoh_logging()
        self.settings = settings
        self.session = zenoh.open(zenoh.Config.from_json5(settings.zenoh_config()))
        self._publishers: dict[str, zenoh.Publisher] = {}
        self._lock = threading.Lock()
        self._closed = False

    def router_connected(self) -> bool:
        """True when the session has a router."""
        try:
            return bool(list(self.session.info.routers_zid()))
        except Exception:
            return False

    def _sender(self, key: str, delivery: Delivery = Delivery.STREAM) -> Callable[[bytes], None]:
        with self._lock:
            pub = self._publishers.get(key)
            if pub is None:
                pub = self._publishers[key] = self.session.declare_publisher(key, **_QOS[delivery])
        return pub.put

    def publish_raw(self, key: str, payload: bytes) -> None:
        # Blocking, not dropping, when the transport's queue is full: raw sends are replays (esther
        # play) and injected faults whose every payload must reach the receiver to be counted (a
        # burst of 500 into a loaded machine lost 6 at zenoh's default, drop).
        self.session.put(key, bytes(payload), congestion_control=zenoh.CongestionControl.BLOCK)

    def _declare_subscriber(self, key_expr: str, on_payload: Callable[[str, bytes], None]) -> Subscription:
        def cb(sample: zenoh.Sample) -> None:
            on_payload(str(sample.key_expr), sample.payload.to_bytes())

        sub = self.session.declare_subscriber(key_expr, cb)
        return Subscription(sub.undeclare)

    def serve(self, service: Service, handler: Callable) -> Subscription:
        def on_query(query: zenoh.Query) -> None:
            payload = query.payload.to_bytes() if query.payload is not None else b""
            key = str(query.key_expr)
            done = threading.Event()

            def run() -> None:
                try:
                    req = self.decode_request(service, key, payload)
                    if req is not None:
                        query.reply(service.key, encode(handler(req)))
                finally:
                    done.set()

            self.scheduler.post(run)
            # The reply must be sent before the query is dropped; requests are rare and small.
            if not done.wait(5.0):
                log.warning("request on %s not answered in 5 s", key)

        q = self.session.declare_queryable(service.key, on_query)
        return Subscription(q.undeclare)

    def query(self, service: Service, request: BaseModel, timeout_s: float = 2.0) -> list:
        out = []
        for reply in self.session.get(service.key, payload=encode(request), timeout=timeout_s):
            if reply.ok is None:
                continue
            rep = self.decode_reply(service, str(reply.ok.key_expr), reply.ok.payload.to_bytes())
            if rep is not None:
                out.append(rep)
        return out

    def declare_alive(self, key: str) -> Token:
        tok = self.session.liveliness().declare_token(key)
        return Token(tok.undeclare)

    def watch_alive(self, key_expr: str, callback: Callable[[str, bool], None]) -> Subscription:
        def cb(sample: zenoh.Sample) -> None:
            key = str(sample.key_expr)
            alive = sample.kind == zenoh.SampleKind.PUT
            self.scheduler.post(lambda: callback(key, alive))

        sub = self.session.liveliness().declare_subscriber(key_expr, cb, history=True)
        return Subscription(sub.undeclare)

    def alive_now(self, key_expr: str, timeout_s: float = 1.0) -> list[str]:
        keys = set()
        for reply in self.session.liveliness().get(key_expr, timeout=timeout_s):
            if reply.ok is not None:
                keys.add(str(reply.ok.key_expr))
        return sorted(keys)

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        try:
            self.session.close()
        except Exception:
            log.debug("closing session failed", exc_info=True)


class Router:
    """A zenoh router in this process (for local and simulated runs; a court runs it in a container)."""

    def __init__(self, settings: RouterSettings | None = None) -> None:
        _init_zenoh_logging()
        self.settings = settings or RouterSettings()
        self.session = zenoh.open(zenoh.Config.from_json5(self.settings.zenoh_config()))

    def close(self) -> None:
        self.session.close()

    def __enter__(self) -> Router:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
