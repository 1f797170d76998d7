"""An in-memory network of buses for the deterministic harness and for unit tests.

Each node gets its own :class:`MemoryBus` endpoint (its own counters, like its own zenoh
session) on one shared :class:`MemoryNetwork`. Payloads are encoded and decoded exactly as on
zenoh. With a virtual scheduler, a link model may delay (or drop) each payload; deliveries then
run in (time, order of sending), so the same seed gives the same run.
"""

from __future__ import annotations

import functools
import itertools
from collections.abc import Callable
from dataclasses import dataclass

from pydantic import BaseModel

from esther_shared.bus.core import Bus, Payload, Subscription, Token, key_matches
from esther_shared.clock import Clock
from esther_shared.keys import Delivery, Service
from esther_shared.scheduler import Scheduler
from esther_shared.schemas import encode

# (sender name, key) -> delay in seconds, or None to drop the payload
LinkModel = Callable[[str, str], float | None]


@dataclass
class _Sub:
    key_expr: str
    bus: MemoryBus
    on_payload: Callable[[str, Payload], None]
    closed: bool = False


class MemoryNetwork:
    """``serialize=False`` hands the immutable message objects over instead of JSON bytes: the
    same behaviour at a fraction of the cost, for long benchmarks (raw payloads still go as bytes)."""

    def __init__(self, link: LinkModel | None = None, serialize: bool = True) -> None:
        self.link = link
        self.serialize = serialize
        self._subs: list[_Sub] = []
        self._by_key: dict[str, list[_Sub]] = {}
        self._servers: list[tuple[str, MemoryBus, Callable[[str, bytes], bytes | None]]] = []
        self._tokens: dict[str, int] = {}
        self._watchers: list[tuple[str, MemoryBus, Callable[[str, bool], None]]] = []
        self._ids = itertools.count()
        self.on_publish: Callable[[str, str, bytes], None] | None = None

    def bus(self, name: str, scheduler: Scheduler, clock: Clock | None = None) -> MemoryBus:
        return MemoryBus(self, name, scheduler, clock)

    def _matching(self, key: str) -> list[_Sub]:
        subs = self._by_key.get(key)
        if subs is None:
            subs = self._by_key[key] = [s for s in self._subs if key_matches(s.key_expr, key)]
        return subs

    def add_sub(self, sub: _Sub) -> None:
        self._subs.append(sub)
        self._by_key.clear()

    def remove_sub(self, sub: _Sub) -> None:
        if sub in self._subs:
            self._subs.remove(sub)
        self._by_key.clear()

    def send(self, sender: MemoryBus, key: str, payload: bytes | BaseModel) -> None:
        if self.on_publish is not None:
            self.on_publish(sender.name, key, payload if isinstance(payload, bytes) else encode(payload))
        subs = self._matching(key)
        if not subs:
            return
        # One delay per message: the link from the sender to the router (onward delivery is local).
        delay = 0.0 if self.link is None else self.link(sender.name, key)
        if delay is None:
            return
        for sub in list(subs):
            if sub.closed:
                continue
            if delay > 0.0 and sub.bus is not sender:
                def arrive(sub: _Sub = sub) -> None:
                    if not sub.closed:
                        sub.on_payload(key, payload)

                sub.bus.scheduler.call_later(delay, arrive)
            else:
                sub.on_payload(key, payload)

    def set_token(self, key: str, alive: bool) -> None:
        if alive:
            self._tokens[key] = self._tokens.get(key, 0) + 1
            changed = self._tokens[key] == 1
        else:
            n = self._tokens.get(key, 0) - 1
            changed = n == 0
            if n <= 0:
                self._tokens.pop(key, None)
            else:
                self._tokens[key] = n
        if changed:
            for expr, bus, cb in list(self._watchers):
                if key_matches(expr, key):
                    bus.scheduler.post(functools.partial(cb, key, alive))


class MemoryBus(Bus):
    def __init__(self, net: MemoryNetwork, name: str, scheduler: Scheduler, clock: Clock | None = None) -> None:
        super().__init__(scheduler, clock)
        self.net = net
        self.name = name
        self._closers: list[Subscription | Token] = []

    def _sender(self, key: str, delivery: Delivery = Delivery.STREAM) -> Callable[[bytes], None]:
        return lambda payload: self.net.send(self, key, payload)

    def _object_sender(self, key: str) -> Callable[[BaseModel], None] | None:
        if self.net.serialize:
            return None
        return lambda msg: self.net.send(self, key, msg)

    def publish_raw(self, key: str, payload: bytes) -> None:
        self.net.send(self, key, bytes(payload))

    def _declare_subscriber(self, key_expr: str, on_payload: Callable[[str, Payload], None]) -> Subscription:
        sub = _Sub(key_expr, self, on_payload)
        self.net.add_sub(sub)

        def close() -> None:
            sub.closed = True
            self.net.remove_sub(sub)

        s = Subscription(close)
        self._closers.append(s)
        return s

    def serve(self, service: Service, handler: Callable) -> Subscription:
        def on_request(key: str, payload: bytes) -> bytes | None:
            req = self.decode_request(service, key, payload)
            if req is None:
                return None
            return encode(handler(req))

        entry = (service.key, self, on_request)
        self.net._servers.append(entry)
        s = Subscription(lambda: self.net._servers.remove(entry) if entry in self.net._servers else None)
        self._closers.append(s)
        return s

    def query(self, service: Service, request: BaseModel, timeout_s: float = 2.0) -> list:
        payload = encode(request)
        replies = []
        for expr, _bus, on_request in list(self.net._servers):
            if key_matches(expr, service.key) or key_matches(service.key, expr):
                out = on_request(service.key, payload)
                if out is not None:
                    rep = self.decode_reply(service, service.key, out)
                    if rep is not None:
                        replies.append(rep)
        return replies

    def declare_alive(self, key: str) -> Token:
        self.net.set_token(key, True)
        done = [False]

        def undeclare() -> None:
            if not done[0]:
                done[0] = True
                self.net.set_token(key, False)

        t = Token(undeclare)
        self._closers.append(t)
        return t

    def watch_alive(self, key_expr: str, callback: Callable[[str, bool], None]) -> Subscription:
        entry = (key_expr, self, callback)
        self.net._watchers.append(entry)
        for key in sorted(self.net._tokens):
            if key_matches(key_expr, key):
                self.scheduler.post(functools.partial(callback, key, True))
        s = Subscription(lambda: self.net._watchers.remove(entry) if entry in self.net._watchers else None)
        self._closers.append(s)
        return s

    def alive_now(self, key_expr: str, timeout_s: float = 1.0) -> list[str]:
        return sorted(k for k in self.net._tokens if key_matches(key_expr, k))

    def close(self) -> None:
        for c in reversed(self._closers):
            if isinstance(c, Token):
                c.undeclare()
            else:
                c.close()
        self._closers.clear()
