"""The arm behind one interface: the simulated WAM over the bus, or the WAM bridge over TCP."""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass
from types import TracebackType
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field

from esther_shared.geometry import F64


class ArmBackendError(RuntimeError):
    """The arm cannot be reached or refuses to work (the message says which and why)."""


class ArmNotConnectedError(ArmBackendError):
    pass


@dataclass(frozen=True)
class Feedback:
    received: float  # court-clock time the driver got it, s
    q: F64
    qd: F64
    remote_status: str = ""  # what the arm's own controller reports beyond q and qd ('' = tracking)
    # Court-clock time the arm measured it, when the arm says (the simulated one stamps its
    # samples): tracking is judged against the reference at that time, not at arrival.
    sampled: float | None = None


class ArmBackend(ABC):
    """connect() before anything else; close() leaves the arm holding where it is."""

    @abstractmethod
    def connect(self) -> None: ...

    @abstractmethod
    def close(self) -> None: ...

    @abstractmethod
    def send(self, stamp: float, q: F64, qd: F64, qdd: F64) -> None:
        """Stream one reference to the joint controllers; raises ArmBackendError."""

    @abstractmethod
    def feedback(self) -> Feedback | None:
        """The newest measurement, or None before the first one."""

    # How far ahead of the court clock setpoints are streamed, each stamped with the time it is for
    # (0: streamed as due). Only the simulated arm, whose setpoints cross a loaded bus, looks ahead.
    setpoint_lead_s: float = 0.0

    def hold(self) -> None:  # noqa: B027 - a backend without a hold command simply stops streaming
        """Ask the arm's own controller to brake and hold (shutdown, faults)."""

    def __enter__(self) -> ArmBackend:
        self.connect()
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()


class SimArmSettings(BaseModel):
    """The simulated WAM in the world service: setpoints and feedback on the sim keys."""

    model_config = ConfigDict(extra="forbid")
    type: Literal["sim"] = "sim"
    # Setpoints reach the world's process 5-100 ms late when twelve processes share two cores (a
    # WAM's CAN bus: ~1 ms). Streamed this far ahead, each stamped with the time it is for, they are
    # applied by the simulated arm at their stamps: it tracks the trajectory, not the bus's delay.
    # A fault's hold then reaches the joints this much later. 0 in the harness (no delay there).
    setpoint_lead_ms: float = Field(default=0.0, ge=0.0, le=200.0)


class WamBridgeSettings(BaseModel):
    """The small process on the WAM's own computer (protocol in README.md)."""

    model_config = ConfigDict(extra="forbid")
    type: Literal["wam_bridge"] = "wam_bridge"
    host: str = Field(default="192.168.1.20", min_length=1, description="the WAM computer (ESTHER's default LAN)")
    port: int = Field(default=5007, ge=1, le=65535)
    connect_timeout_ms: float = Field(default=2000.0, gt=0.0)
    # The bridge brakes and holds when setpoints stop for this long: 10 periods at 500 Hz.
    watchdog_ms: float = Field(default=20.0, ge=2.0, le=1000.0)


BackendSettings = SimArmSettings | WamBridgeSettings
