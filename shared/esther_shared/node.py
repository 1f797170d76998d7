"""What a service is: a node (thin I/O around a pure core) built from a context and its settings.

The same node runs under the wall-clock runtime over zenoh (`esther service NAME`) and under the
deterministic harness over the memory bus with a virtual clock.
"""

from __future__ import annotations

import logging
from abc import ABC, abstractmethod
from dataclasses import dataclass
from typing import ClassVar

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from esther_shared.bus.core import Bus
from esther_shared.bus.settings import BusSettings
from esther_shared.clock import Clock
from esther_shared.keys import Keys
from esther_shared.scheduler import Scheduler
from esther_shared.schemas import Health, HealthLevel


class ServiceSettings(BaseModel):
    """Settings every service has; each service's own model extends this one."""

    model_config = ConfigDict(extra="forbid")

    instance: str = Field(default="0", pattern=r"^[A-Za-z0-9_\-]+$", description="distinguishes copies (rig id)")
    bus: BusSettings = Field(default_factory=BusSettings)
    # Once a second is enough for `esther status` and costs nothing on the bus.
    stats_period_s: float = Field(default=1.0, gt=0.0, le=60.0)
    log_level: str = Field(default="info", pattern=r"^(debug|info|warning|error)$")
    seed: int = Field(default=0, ge=0, description="seed of the node's random generator (simulation)")


@dataclass
class NodeContext:
    service: str
    instance: str
    bus: Bus
    scheduler: Scheduler
    clock: Clock
    keys: Keys
    rng: np.random.Generator
    log: logging.Logger


class Node(ABC):
    """A service's node. Subclasses set ``service`` and ``settings_model``."""

    service: ClassVar[str]
    settings_model: ClassVar[type[ServiceSettings]] = ServiceSettings

    def __init__(self, ctx: NodeContext, settings: ServiceSettings) -> None:
        self.ctx = ctx
        self.settings = settings

    @abstractmethod
    def start(self) -> None:
        """Declare subscriptions, publishers and timers."""

    def stop(self) -> None:  # noqa: B027 - most nodes need nothing here
        """Leave hardware safe (drivers command zero); called once at shutdown."""

    def health(self) -> Health:
        sch = self.ctx.scheduler
        level = HealthLevel.OK if sch.errors == 0 else HealthLevel.DEGRADED
        return Health(
            stamp=self.ctx.clock.now(),
            service=self.ctx.service,
            instance=self.ctx.instance,
            level=level,
            summary="running",
            last_error=sch.last_error[:500],
        )
