"""The deterministic in-process harness: service nodes on the memory bus, in virtual time.

Every node gets its own bus endpoint and a random generator seeded from the harness seed and the
node's place, so the same seed and the same composition give the same event log, byte for byte.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, TypeVar

import numpy as np

from esther_shared.bus.memory import LinkModel, MemoryBus, MemoryNetwork
from esther_shared.clock import Clock, OffsetClock, VirtualClock
from esther_shared.node import Node, ServiceSettings
from esther_shared.runtime import Attached
from esther_shared.scheduler import VirtualScheduler

N = TypeVar("N", bound=Node)


class Harness:
    def __init__(self, seed: int = 0, *, start_s: float = 0.0, link: LinkModel | None = None,
                 record: bool = True) -> None:
        self.seed = seed
        self.clock = VirtualClock(start_s)
        self.scheduler = VirtualScheduler(self.clock)
        self.net = MemoryNetwork(link)
        self.nodes: list[Attached] = []
        self._log: list[str] = []
        self._seeds = np.random.SeedSequence(seed)
        self.record = record
        if record:
            self.net.on_publish = self._on_publish
        self._listeners: list[Callable[[float, str, str, bytes], None]] = []

    # --- composition
    def child_seed(self) -> int:
        """A new seed derived from the harness seed, in the order asked."""
        return int(self._seeds.spawn(1)[0].generate_state(1)[0])

    def rng(self) -> np.random.Generator:
        return np.random.default_rng(self.child_seed())

    def bus(self, name: str) -> MemoryBus:
        """A bus endpoint for a test or a tool that is not a node (it shares the virtual clock)."""
        return self.net.bus(name, self.scheduler, self.clock)

    def add(self, node_cls: type[N], settings: ServiceSettings | None = None, *,
            clock_offset_s: float = 0.0, **fields: Any) -> N:
        """Build and start a node. ``fields`` override settings; the seed comes from the harness."""
        base = settings or node_cls.settings_model()
        settings = base.model_copy(update={"seed": self.child_seed(), **fields})
        name = f"{node_cls.service}/{settings.instance}"
        clock: Clock = self.clock if clock_offset_s == 0.0 else OffsetClock(self.clock, clock_offset_s)
        bus = self.net.bus(name, self.scheduler, clock)
        attached = Attached(node_cls, settings, bus, self.scheduler, clock)
        attached.start()
        self.nodes.append(attached)
        return attached.node  # type: ignore[return-value]

    def attached(self, node: Node) -> Attached:
        """The wiring (context, clock, bus) of a node this harness started."""
        for a in self.nodes:
            if a.node is node:
                return a
        raise KeyError(f"{type(node).__name__} is not in this harness")

    def remove(self, node: Node) -> None:
        """Stop one node as if its process died: its timers stop, its subscriptions and liveliness
        token go, messages still in flight to it are not delivered, and anything a leftover timer
        of it publishes goes to a network of its own. ``add`` starts a fresh one."""
        a = self.attached(node)
        a.stop()
        bus = a.ctx.bus
        bus.close()
        if isinstance(bus, MemoryBus):
            bus.net = MemoryNetwork()
        self.nodes.remove(a)

    def stop(self) -> None:
        for a in reversed(self.nodes):
            a.stop()
            a.ctx.bus.close()
        self.nodes.clear()

    # --- time
    @property
    def now(self) -> float:
        return self.clock.now()

    def run_until(self, t: float) -> int:
        return self.scheduler.run_until(t)

    def run_for(self, dt: float) -> int:
        return self.scheduler.run_until(self.clock.now() + dt)

    # --- observation
    def listen(self, fn: Callable[[float, str, str, bytes], None]) -> None:
        """Call ``fn(t, sender, key, payload)`` for every payload sent on the network."""
        self._listeners.append(fn)
        self.net.on_publish = self._on_publish

    def _on_publish(self, sender: str, key: str, payload: bytes) -> None:
        t = self.clock.now()
        if self.record:
            self._log.append(f"{t:.9f} {sender} {key} {payload.decode(errors='replace')}\n")
        for fn in self._listeners:
            fn(t, sender, key, payload)

    def event_log(self) -> bytes:
        return "".join(self._log).encode()
