"""Which camera rigs the fusion can count on: missing, unhealthy, or with a clock off the others'.

Pure bookkeeping (time passed in). A rig is *missing* when its liveliness token goes (its process
or link died) or its health, published once a second, has not arrived for ``silent_s``; it is
*unhealthy* while its own health says error (a frozen or unplugged camera). A rig whose clock runs
ahead stamps its fixes late: a ball moving at v is then seen where it was ``offset`` earlier, so
its residuals against the fused track lie along the velocity, ``r = -v * offset``. Each fix gives
``-(r . v) / |v|^2``; the median of a rig's samples, less the median over the rigs, is its clock's
offset to the others (the fused track leans a little toward the offset rig, the others' median
does not). Past ``offset_threshold_s`` it is reported and compensated: the rig's later stamps are
shifted back by the estimate, which goes on being refined the same way (past ``refine_threshold_s``:
the first estimate mixes samples from before a clock jump with samples after it).
"""

from __future__ import annotations

import statistics
from collections import deque
from dataclasses import dataclass, field

import numpy as np

F64 = np.ndarray


@dataclass(frozen=True)
class RigWatchConfig:
    silent_s: float = 3.0
    min_speed_mps: float = 3.0
    max_dt_s: float = 0.15
    max_residual_m: float = 0.5
    offset_min_samples: int = 40
    offset_window: int = 120
    offset_threshold_s: float = 0.012
    refine_threshold_s: float = 0.002
    compensate: bool = True


@dataclass
class RigInfo:
    rig_id: str
    alive: bool | None = None  # None: no liveliness seen (a rig without tokens, e.g. replayed)
    last_health: float | None = None
    error: str = ""  # the rig's own health last_error while it reports an error
    last_accepted: float | None = None
    accepted: int = 0
    offset_s: float = 0.0  # the compensation applied to its stamps
    samples: deque[float] = field(default_factory=deque)
    missing_since: float | None = None


class RigWatch:
    def __init__(self, cfg: RigWatchConfig | None = None) -> None:
        self.cfg = cfg or RigWatchConfig()
        self.rigs: dict[str, RigInfo] = {}

    def rig(self, rig_id: str) -> RigInfo:
        r = self.rigs.get(rig_id)
        if r is None:
            r = self.rigs[rig_id] = RigInfo(rig_id, samples=deque(maxlen=self.cfg.offset_window))
        return r

    # --- inputs
    def on_alive(self, rig_id: str, alive: bool, t: float) -> None:
        self.rig(rig_id).alive = alive

    def on_health(self, rig_id: str, t: float, error: str) -> None:
        r = self.rig(rig_id)
        r.last_health = t
        r.error = error

    def on_accepted(self, rig_id: str, t: float) -> None:
        r = self.rig(rig_id)
        r.last_accepted = t
        r.accepted += 1

    def corrected_stamp(self, rig_id: str, stamp: float) -> float:
        r = self.rigs.get(rig_id)
        return stamp - r.offset_s if r is not None else stamp

    def on_residual(self, rig_id: str, dt_s: float, residual: F64, velocity: F64) -> bool:
        """One fix against the fused track predicted to its (corrected) stamp. True if the rig's
        compensation changed."""
        c = self.cfg
        v2 = float(velocity @ velocity)
        if abs(dt_s) > c.max_dt_s or v2 < c.min_speed_mps**2 or float(np.linalg.norm(residual)) > c.max_residual_m:
            return False
        r = self.rig(rig_id)
        r.samples.append(-float(residual @ velocity) / v2)
        if len(r.samples) < c.offset_min_samples:
            return False
        e = self.relative_offset(rig_id)
        threshold = c.offset_threshold_s if r.offset_s == 0.0 else c.refine_threshold_s
        if e is None or abs(e) < threshold or not c.compensate:
            return False
        r.offset_s += e
        r.samples.clear()
        return True

    # --- readout
    def relative_offset(self, rig_id: str) -> float | None:
        """The rig's clock against the others', from the rigs with enough samples (at least 3)."""
        n = self.cfg.offset_min_samples
        medians = {k: statistics.median(r.samples) for k, r in self.rigs.items() if len(r.samples) >= n}
        if rig_id not in medians or len(medians) < 3:
            return None
        return medians[rig_id] - statistics.median(medians.values())

    def missing(self, now: float) -> list[str]:
        out = []
        for k, r in sorted(self.rigs.items()):
            gone = r.alive is False or (r.last_health is not None and now - r.last_health > self.cfg.silent_s)
            if gone and r.missing_since is None:
                r.missing_since = now
            elif not gone:
                r.missing_since = None
            if gone:
                out.append(k)
        return out

    def unhealthy(self) -> list[str]:
        return [k for k, r in sorted(self.rigs.items()) if r.error and r.alive is not False]

    def offsets(self) -> dict[str, float]:
        return {k: r.offset_s for k, r in sorted(self.rigs.items()) if abs(r.offset_s) >= self.cfg.offset_threshold_s}

    def status(self, now: float) -> tuple[bool, str]:
        """(degraded, a short text) for the fusion's health."""
        missing, bad, off = self.missing(now), self.unhealthy(), self.offsets()
        parts = [f"{k} missing" for k in missing]
        parts += [f"{k} error: {self.rigs[k].error[:40]}" for k in bad if k not in missing]
        parts += [f"{k} clock {v * 1e3:+.0f} ms compensated" for k, v in off.items()]
        n = len(self.rigs)
        head = f"rigs {n - len(missing)}/{n}" if n else "rigs 0"
        return bool(parts), "; ".join([head, *parts])
