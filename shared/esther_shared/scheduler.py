"""Schedulers run a node's callbacks one at a time: timers and message deliveries.

A node's code never runs on two threads at once. The wall-clock scheduler has one worker thread
fed by the bus's (tiny) transport callbacks; the virtual scheduler is a discrete-event loop that
the deterministic harness drives.
"""

from __future__ import annotations

import heapq
import itertools
import logging
import threading
import time
from abc import ABC, abstractmethod
from collections.abc import Callable
from dataclasses import dataclass, field

from esther_shared.clock import Clock, VirtualClock, WallClock

log = logging.getLogger(__name__)

Task = Callable[[], None]


@dataclass
class Timer:
    """Handle to a scheduled call; ``cancel()`` stops it (and every later repetition)."""

    cancelled: bool = False

    def cancel(self) -> None:
        self.cancelled = True


@dataclass(order=True)
class _Entry:
    due: float
    seq: int
    fn: Task = field(compare=False)
    timer: Timer = field(compare=False)
    period: float | None = field(compare=False, default=None)


class Scheduler(ABC):
    clock: Clock

    def __init__(self) -> None:
        self.errors = 0
        self.last_error = ""
        self.on_error: Callable[[BaseException], None] | None = None

    @abstractmethod
    def post(self, fn: Task) -> None:
        """Run ``fn`` as soon as possible, after what is already queued (FIFO)."""

    @abstractmethod
    def call_at(self, t: float, fn: Task) -> Timer: ...

    def call_later(self, delay_s: float, fn: Task) -> Timer:
        return self.call_at(self.clock.now() + max(0.0, delay_s), fn)

    @abstractmethod
    def call_every(self, period_s: float, fn: Task, *, first_s: float | None = None) -> Timer:
        """Run ``fn`` every ``period_s``, first at clock time ``first_s`` (default: now + period)."""

    def _run(self, fn: Task) -> None:
        try:
            fn()
        except Exception as exc:  # a handler's bug must not stop the service
            self.errors += 1
            self.last_error = f"{type(exc).__name__}: {exc}"
            log.exception("handler failed")
            if self.on_error is not None:
                self.on_error(exc)


class VirtualScheduler(Scheduler):
    """Discrete-event loop on a virtual clock: events run in (time, insertion order)."""

    def __init__(self, clock: VirtualClock | None = None) -> None:
        super().__init__()
        self.clock: VirtualClock = clock or VirtualClock()
        self._heap: list[_Entry] = []
        self._seq = itertools.count()

    def post(self, fn: Task) -> None:
        self.call_at(self.clock.now(), fn)

    def call_at(self, t: float, fn: Task) -> Timer:
        timer = Timer()
        heapq.heappush(self._heap, _Entry(max(t, self.clock.now()), next(self._seq), fn, timer))
        return timer

    def call_every(self, period_s: float, fn: Task, *, first_s: float | None = None) -> Timer:
        if period_s <= 0:
            raise ValueError("period must be positive")
        timer = Timer()
        due = self.clock.now() + period_s if first_s is None else first_s
        heapq.heappush(self._heap, _Entry(due, next(self._seq), fn, timer, period_s))
        return timer

    def next_due(self) -> float | None:
        while self._heap and self._heap[0].timer.cancelled:
            heapq.heappop(self._heap)
        return self._heap[0].due if self._heap else None

    def run_until(self, t_end: float) -> int:
        """Run every event due at or before ``t_end``; leave the clock at ``t_end``."""
        n = 0
        while True:
            due = self.next_due()
            if due is None or due > t_end:
                break
            e = heapq.heappop(self._heap)
            self.clock.set(e.due)
            if e.period is not None:
                heapq.heappush(self._heap, _Entry(e.due + e.period, next(self._seq), e.fn, e.timer, e.period))
            self._run(e.fn)
            n += 1
        self.clock.set(max(self.clock.now(), t_end))
        return n


class ThreadScheduler(Scheduler):
    """One worker thread on the wall clock. ``post`` is safe to call from any thread."""

    def __init__(self, clock: Clock | None = None, name: str = "node") -> None:
        super().__init__()
        self.clock = clock or WallClock()
        self._heap: list[_Entry] = []
        self._seq = itertools.count()
        self._cv = threading.Condition()
        self._stop = False
        self._thread = threading.Thread(target=self._loop, name=f"sched-{name}", daemon=True)
        self.busy_s = 0.0

    def start(self) -> None:
        self._thread.start()

    def stop(self, timeout_s: float = 2.0) -> None:
        with self._cv:
            self._stop = True
            self._cv.notify_all()
        if self._thread.is_alive() and threading.current_thread() is not self._thread:
            self._thread.join(timeout_s)

    def post(self, fn: Task) -> None:
        # Due now, not ahead of everything: a flood of deliveries must not starve the timers that
        # were already due (a control tick, a watchdog) behind it.
        with self._cv:
            heapq.heappush(self._heap, _Entry(self.clock.now(), next(self._seq), fn, Timer()))
            self._cv.notify()

    def call_at(self, t: float, fn: Task) -> Timer:
        timer = Timer()
        with self._cv:
            heapq.heappush(self._heap, _Entry(t, next(self._seq), fn, timer))
            self._cv.notify()
        return timer

    def call_every(self, period_s: float, fn: Task, *, first_s: float | None = None) -> Timer:
        if period_s <= 0:
            raise ValueError("period must be positive")
        timer = Timer()
        due = self.clock.now() + period_s if first_s is None else first_s
        with self._cv:
            heapq.heappush(self._heap, _Entry(due, next(self._seq), fn, timer, period_s))
            self._cv.notify()
        return timer

    def _loop(self) -> None:
        while True:
            with self._cv:
                while True:
                    if self._stop:
                        return
                    while self._heap and self._heap[0].timer.cancelled:
                        heapq.heappop(self._heap)
                    if self._heap:
                        wait = self._heap[0].due - self.clock.now()
                        if wait <= 0:
                            e = heapq.heappop(self._heap)
                            break
                        self._cv.wait(min(wait, 0.5))
                    else:
                        self._cv.wait(0.5)
                if e.period is not None:
                    nxt = e.due + e.period
                    now = self.clock.now()
                    if nxt < now - e.period:  # fell behind: skip missed ticks rather than burst
                        nxt = now + e.period
                    heapq.heappush(self._heap, _Entry(nxt, next(self._seq), e.fn, e.timer, e.period))
            t0 = time.perf_counter()
            self._run(e.fn)
            self.busy_s += time.perf_counter() - t0
