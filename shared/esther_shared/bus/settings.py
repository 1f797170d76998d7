"""How a service reaches the bus."""

from __future__ import annotations

import json
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field

DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"


class BusSettings(BaseModel):
    model_config = ConfigDict(extra="forbid")

    kind: Literal["zenoh"] = "zenoh"
    robot: str = Field(default="esther", pattern=r"^[A-Za-z0-9_\-]+$", description="first key segment after esther/")
    connect: list[str] = Field(
        default_factory=lambda: [DEFAULT_ENDPOINT],
        min_length=1,
        description="router endpoints; every service is a client of a router, never a peer",
    )
    # A hung service is noticed after the lease; 2 s instead of zenoh's 10 s default (ENVIRONMENT.md).
    lease_ms: int = Field(default=2000, ge=500, le=60000)
    # -1: keep retrying for ever, so a service may start before its router and survive restarts.
    connect_timeout_ms: int = -1

    def zenoh_config(self) -> str:
        return json.dumps(
            {
                "mode": "client",
                "connect": {"endpoints": self.connect, "timeout_ms": self.connect_timeout_ms},
                "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
                "transport": {"link": {"tx": {"lease": self.lease_ms}}},
            }
        )


class RouterSettings(BaseModel):
    model_config = ConfigDict(extra="forbid")

    listen: list[str] = Field(default_factory=lambda: [DEFAULT_ENDPOINT], min_length=1)
    lease_ms: int = Field(default=2000, ge=500, le=60000)

    def zenoh_config(self) -> str:
        return json.dumps(
            {
                "mode": "router",
                "listen": {"endpoints": self.listen},
                "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
                "transport": {"link": {"tx": {"lease": self.lease_ms}}},
            }
        )
