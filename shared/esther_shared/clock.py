"""Clocks. Every core receives one; none reads the wall clock itself."""

from __future__ import annotations

import time
from typing import Protocol


class Clock(Protocol):
    def now(self) -> float:
        """Seconds on the court clock."""
        ...


class WallClock:
    """The machine's real-time clock (kept in step across machines by chrony on a court)."""

    def now(self) -> float:
        return time.time()


class VirtualClock:
    """Time that moves only when the harness moves it; never backwards."""

    def __init__(self, start_s: float = 0.0) -> None:
        self._t = float(start_s)

    def now(self) -> float:
        return self._t

    def set(self, t: float) -> None:
        if t < self._t:
            raise ValueError(f"virtual time cannot go back ({t} < {self._t})")
        self._t = float(t)

    def advance(self, dt: float) -> None:
        self.set(self._t + dt)


class OffsetClock:
    """A clock that runs ``offset_s`` ahead of another: a rig whose clock is not synchronised."""

    def __init__(self, base: Clock, offset_s: float) -> None:
        self.base = base
        self.offset_s = offset_s

    def now(self) -> float:
        return self.base.now() + self.offset_s
