"""The match in the deterministic harness, with every node's subscriptions and queryables discovered
(recorded as the nodes declare them, not listed by hand), and the means to feed them raw payloads."""

from __future__ import annotations

import contextlib
import os
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from typing import Any

from fuzz_inputs import Tally
from pydantic import BaseModel

from esther_shared.bus.core import key_matches
from esther_shared.bus.memory import MemoryBus
from esther_shared.keys import Service, Topic
from esther_shared.runtime import Attached
from esther_stack.harness import Harness

# Inputs per target in a CI-sized run (issue 10: at least 100,000); smaller for a quick local try.
N_INPUTS = int(os.environ.get("ESTHER_FUZZ_N", "100000"))
# Concrete ids for a wildcard chunk of a key expression: known rigs and one nobody configured.
WILDCARD_IDS = ("rig1", "rig4", "rig9")


@dataclass
class Declared:
    """What one bus endpoint declared: (key expression, model) per subscription, and its queryables."""

    topics: list[tuple[str, type[BaseModel]]] = field(default_factory=list)
    services: list[Service[Any, Any]] = field(default_factory=list)


@contextlib.contextmanager
def discover() -> Iterator[dict[str, Declared]]:
    """Record every ``subscribe`` and ``serve`` made on a memory bus, by endpoint name."""
    found: dict[str, Declared] = {}
    sub0, serve0 = MemoryBus.subscribe, MemoryBus.serve

    def subscribe(self: MemoryBus, topic: Topic[Any], callback: Any, **kw: Any) -> Any:
        found.setdefault(self.name, Declared()).topics.append((topic.key, topic.model))
        return sub0(self, topic, callback, **kw)

    def serve(self: MemoryBus, service: Service[Any, Any], handler: Any) -> Any:
        found.setdefault(self.name, Declared()).services.append(service)
        return serve0(self, service, handler)

    patches: dict[str, Any] = {"subscribe": subscribe, "serve": serve}
    for name, fn in patches.items():
        setattr(MemoryBus, name, fn)
    try:
        yield found
    finally:
        for name, fn in (("subscribe", sub0), ("serve", serve0)):
            setattr(MemoryBus, name, fn)


def concrete_keys(expr: str) -> list[str]:
    """Keys a publisher could use that the expression matches (each wildcard chunk instantiated)."""
    if "*" not in expr:
        return [expr]
    out = []
    for ident in WILDCARD_IDS:
        key = "/".join(ident if c in ("*", "**") else c for c in expr.split("/"))
        assert key_matches(expr, key)
        out.append(key)
    return out


def node(h: Harness, service: str) -> Any:
    """The attached node of ``service`` (typed loosely: tests read each node's own state)."""
    return next(a for a in h.nodes if a.node.service == service)


def errors(h: Harness) -> tuple[int, int]:
    """(callbacks that raised, scheduled tasks that raised) over every node."""
    return sum(a.ctx.bus.stats.handler_errors for a in h.nodes), h.scheduler.errors


def feed(h: Harness, target: Attached, key: str, payloads: Iterable[bytes], *, n_malformed: int,
         tally: Tally) -> None:
    """Publish ``payloads`` raw on ``key`` from another endpoint until ``n_malformed`` of them were
    rejected, the target draining each at once. Each one must be either rejected and counted on the
    target's own bus or (a mutant that is a valid message again) delivered; nothing may raise."""
    fz = h.bus("fuzzer")
    counters = target.ctx.bus.stats._c
    err0 = errors(h)
    run = h.scheduler.run_until
    clock = h.clock
    fed = rejected = accepted = 0
    for p in payloads:
        if rejected >= n_malformed:
            break
        c = counters.get((key, "in"))
        rej0, rec0 = (c.rejected, c.count) if c is not None else (0, 0)
        fz.publish_raw(key, p)
        run(clock.now())
        c = counters[(key, "in")]
        fed += 1
        if c.rejected > rej0:
            rejected += 1
        elif c.count > rec0:
            accepted += 1
        else:
            raise AssertionError(f"{key}: payload {p[:200]!r} was neither rejected nor delivered")
    tally.add(key, fed, rejected, accepted)
    assert errors(h) == err0, f"{target.node.service} raised on a payload of {key}: {h.scheduler.last_error}"
    assert rejected >= n_malformed
    fz.close()
