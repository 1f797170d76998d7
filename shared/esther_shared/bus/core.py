"""The typed bus: what every node uses, whatever carries the bytes (zenoh or memory).

Payloads are JSON of the topic's pydantic model. A payload that does not validate is counted
(per key, as ``rejected``), logged at a bounded rate, and never handed to the callback. A callback
that raises is counted and logged; it never takes the bus down.
"""

from __future__ import annotations

import functools
import logging
import threading
import time
from abc import ABC, abstractmethod
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Generic, TypeVar

from pydantic import BaseModel

from esther_shared.clock import Clock, WallClock
from esther_shared.keys import Delivery, Service, Topic
from esther_shared.scheduler import Scheduler
from esther_shared.schemas import MessageError, TopicStats, decode, encode

log = logging.getLogger("esther.bus")

T = TypeVar("T", bound=BaseModel)
Q = TypeVar("Q", bound=BaseModel)
R = TypeVar("R", bound=BaseModel)

Payload = bytes | BaseModel  # bytes on the wire; the message itself on an in-memory network

DEFAULT_QUEUE = 1024  # per subscription; beyond it the oldest is dropped and counted
_LOG_EVERY_S = 5.0  # rejected payloads are logged at most once per key per this interval


@functools.lru_cache(maxsize=8192)
def key_matches(expr: str, key: str) -> bool:
    """Zenoh-style matching: ``*`` is one chunk, ``**`` any number (including none). Memoised: the
    memory bus asks it for every subscriber of every message, always of the same few keys."""
    return _match(expr.split("/"), key.split("/"))


def _match(e: list[str], k: list[str]) -> bool:
    if not e:
        return not k
    head = e[0]
    if head == "**":
        return any(_match(e[1:], k[i:]) for i in range(len(k) + 1))
    if not k:
        return False
    if head == "*" or head == k[0]:
        return _match(e[1:], k[1:])
    return False


@dataclass
class _KeyCounters:
    direction: str
    count: int = 0
    rejected: int = 0
    dropped: int = 0
    window_count: int = 0
    latencies_ms: deque[float] = field(default_factory=lambda: deque(maxlen=2000))
    last_log: float = 0.0


class BusStats:
    """Counters per (key, direction); snapshot() turns them into TopicStats and restarts the window."""

    def __init__(self, clock: Clock) -> None:
        self._lock = threading.Lock()
        self._c: dict[tuple[str, str], _KeyCounters] = {}
        self._clock = clock  # the node's clock: virtual in the harness, so stats are reproducible
        self._window_start = clock.now()
        self.handler_errors = 0
        self.dropped = 0

    def _get(self, key: str, direction: str) -> _KeyCounters:
        c = self._c.get((key, direction))
        if c is None:
            c = self._c[(key, direction)] = _KeyCounters(direction)
        return c

    def sent(self, key: str) -> None:
        with self._lock:
            c = self._get(key, "out")
            c.count += 1
            c.window_count += 1

    def received(self, key: str, latency_s: float | None) -> None:
        with self._lock:
            c = self._get(key, "in")
            c.count += 1
            c.window_count += 1
            # A stamp far off the clock (valid per schema, e.g. -1e306) is no latency: it would turn
            # the percentiles into NaN. Beyond an hour either way it is not counted.
            if latency_s is not None and abs(latency_s) < 3600.0:
                c.latencies_ms.append(latency_s * 1e3)

    def rejected(self, key: str, err: MessageError) -> None:
        with self._lock:
            c = self._get(key, "in")
            c.rejected += 1
            now = time.monotonic()
            should_log = now - c.last_log > _LOG_EVERY_S
            if should_log:
                c.last_log = now
            n = c.rejected
        if should_log:
            log.warning("rejected payload on %s (%d so far): %s", key, n, err)

    def dropped_on(self, key: str) -> None:
        with self._lock:
            self._get(key, "in").dropped += 1
            self.dropped += 1

    def rejected_count(self, key_expr: str = "**") -> int:
        with self._lock:
            return sum(c.rejected for (k, _), c in self._c.items() if key_matches(key_expr, k))

    def received_count(self, key_expr: str = "**") -> int:
        with self._lock:
            return sum(c.count for (k, d), c in self._c.items() if d == "in" and key_matches(key_expr, k))

    def snapshot(self) -> tuple[TopicStats, ...]:
        import numpy as np

        with self._lock:
            now = self._clock.now()
            dt = max(now - self._window_start, 1e-6)
            self._window_start = now
            out = []
            for (key, direction), c in sorted(self._c.items()):
                p50 = p99 = None
                if c.latencies_ms:
                    arr = np.fromiter(c.latencies_ms, dtype=float)
                    p50, p99 = (max(0.0, float(v)) for v in np.percentile(arr, [50, 99]))
                    c.latencies_ms.clear()
                out.append(
                    TopicStats(
                        key=key[:200],
                        direction="in" if direction == "in" else "out",
                        count=c.count,
                        rejected=c.rejected,
                        dropped=c.dropped,
                        rate_hz=c.window_count / dt,
                        latency_p50_ms=p50,
                        latency_p99_ms=p99,
                    )
                )
                c.window_count = 0
            return tuple(out[:64])


class Subscription:
    """A live subscription (or queryable, or liveliness watch); ``close()`` ends it."""

    def __init__(self, undeclare: Callable[[], None]) -> None:
        self._undeclare: Callable[[], None] | None = undeclare

    def close(self) -> None:
        if self._undeclare is not None:
            u, self._undeclare = self._undeclare, None
            try:
                u()
            except Exception:  # the session may already be gone at shutdown
                log.debug("undeclare failed", exc_info=True)


class Inbox(Generic[T]):
    """Bridges a transport thread to a node's scheduler: queue raw payloads, decode on the node."""

    def __init__(
        self,
        bus: Bus,
        topic: Topic[T],
        callback: Callable[[T, str], None],
        scheduler: Scheduler,
        maxlen: int,
    ) -> None:
        self.bus = bus
        self.topic = topic
        self.callback = callback
        self.scheduler = scheduler
        self._q: deque[tuple[str, bytes | BaseModel, float]] = deque(maxlen=maxlen)
        self._lock = threading.Lock()
        self._posted = False
        self.closed = False

    def offer(self, key: str, payload: bytes | BaseModel) -> None:
        """Called on the transport's thread: must stay tiny."""
        if self.closed:
            return
        arrival = self.bus.clock.now()
        with self._lock:
            if len(self._q) == self._q.maxlen:
                self.bus.stats.dropped_on(key)
            self._q.append((key, payload, arrival))
            if self._posted:
                return
            self._posted = True
        self.scheduler.post(self._drain)

    def _drain(self) -> None:
        with self._lock:
            items = list(self._q)
            self._q.clear()
            self._posted = False
        for key, payload, arrival in items:
            if self.closed:
                return
            self.bus.deliver(self.topic, key, payload, arrival, self.callback)


class Token:
    def __init__(self, undeclare: Callable[[], None]) -> None:
        self._sub = Subscription(undeclare)

    def undeclare(self) -> None:
        self._sub.close()


class Publisher(Generic[T]):
    def __init__(self, bus: Bus, topic: Topic[T]) -> None:
        self.bus = bus
        self.topic = topic
        self._send = bus._sender(topic.key, topic.delivery)
        self._send_obj = bus._object_sender(topic.key)

    def put(self, msg: T) -> None:
        if not isinstance(msg, self.topic.model):
            raise TypeError(f"{self.topic.key} carries {self.topic.model.__name__}, not {type(msg).__name__}")
        if self._send_obj is not None:
            self._send_obj(msg)
        else:
            self._send(encode(msg))
        self.bus.stats.sent(self.topic.key)


class Bus(ABC):
    """Publish/subscribe, request/reply and liveliness, typed by the shared schemas."""

    def __init__(self, scheduler: Scheduler, clock: Clock | None = None) -> None:
        self.scheduler = scheduler
        self.clock: Clock = clock or getattr(scheduler, "clock", None) or WallClock()
        self.stats = BusStats(self.clock)

    # --- transport, implemented by subclasses
    @abstractmethod
    def _sender(self, key: str, delivery: Delivery = Delivery.STREAM) -> Callable[[bytes], None]: ...

    def _object_sender(self, key: str) -> Callable[[BaseModel], None] | None:
        """A transport that can hand over the (immutable) message object itself, or None."""
        return None

    @abstractmethod
    def _declare_subscriber(self, key_expr: str, on_payload: Callable[[str, Payload], None]) -> Subscription: ...

    @abstractmethod
    def serve(self, service: Service[Q, R], handler: Callable[[Q], R]) -> Subscription:
        """Answer requests on ``service.key``; the handler runs on this bus's scheduler."""

    @abstractmethod
    def query(self, service: Service[Q, R], request: Q, timeout_s: float = 2.0) -> list[R]:
        """Ask every server of ``service``; valid replies only (invalid ones are counted)."""

    @abstractmethod
    def declare_alive(self, key: str) -> Token: ...

    @abstractmethod
    def watch_alive(self, key_expr: str, callback: Callable[[str, bool], None]) -> Subscription:
        """``callback(key, alive)`` on the scheduler, for tokens present now and every change."""

    @abstractmethod
    def alive_now(self, key_expr: str, timeout_s: float = 1.0) -> list[str]: ...

    @abstractmethod
    def publish_raw(self, key: str, payload: bytes) -> None:
        """Send bytes as they are (tests and fault injection use it to send malformed payloads)."""

    def close(self) -> None:  # noqa: B027 - optional for subclasses
        pass

    # --- typed API
    def publisher(self, topic: Topic[T]) -> Publisher[T]:
        return Publisher(self, topic)

    def subscribe(
        self,
        topic: Topic[T],
        callback: Callable[[T, str], None],
        *,
        latest_only: bool = False,
        scheduler: Scheduler | None = None,
        queue: int = DEFAULT_QUEUE,
    ) -> Subscription:
        """Deliver valid messages on ``topic.key`` to ``callback(msg, key)`` on the scheduler.

        ``latest_only`` keeps only the newest undelivered message (a ring channel of one): for
        slow consumers that only care about the present.
        """
        inbox = Inbox(self, topic, callback, scheduler or self.scheduler, 1 if latest_only else queue)
        sub = self._declare_subscriber(topic.key, inbox.offer)

        def close() -> None:
            inbox.closed = True
            sub.close()

        return Subscription(close)

    def subscribe_raw(self, key_expr: str, callback: Callable[[str, bytes], None]) -> Subscription:
        """Payloads as bytes, on the transport's thread: for recorders and relays only (keep it tiny)."""
        return self._declare_subscriber(key_expr, lambda k, p: callback(k, p if isinstance(p, bytes) else encode(p)))

    def deliver(
        self, topic: Topic[T], key: str, payload: bytes | BaseModel, arrival: float,
        callback: Callable[[T, str], None],
    ) -> None:
        """Validate and hand one payload to a callback (on the node's scheduler)."""
        if isinstance(payload, BaseModel):  # handed over in memory: validated when it was built
            if not isinstance(payload, topic.model):
                self.stats.rejected(key, MessageError(topic.model.__name__, "<message>",
                                                      f"got a {type(payload).__name__}"))
                return
            msg = payload
        else:
            try:
                msg = decode(topic.model, payload)
            except MessageError as err:
                self.stats.rejected(key, err)
                return
        stamp = getattr(msg, "stamp", None)
        self.stats.received(key, (arrival - stamp) if isinstance(stamp, float) else None)
        try:
            callback(msg, key)
        except Exception:
            self.stats.handler_errors += 1
            log.exception("callback for %s failed", key)

    def decode_reply(self, service: Service[Q, R], key: str, payload: bytes) -> R | None:
        try:
            return decode(service.reply, payload)
        except MessageError as err:
            self.stats.rejected(key, err)
            return None

    def decode_request(self, service: Service[Q, R], key: str, payload: bytes) -> Q | None:
        try:
            return decode(service.request, payload)
        except MessageError as err:
            self.stats.rejected(key, err)
            return None

    def __enter__(self) -> Bus:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()
