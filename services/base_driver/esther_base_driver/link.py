"""The hardware interface of the base driver: the link to the chair's microcontroller.

One ABC, two backends chosen by the ``type`` tag of ``link`` in the settings:
- ``serial``: the real microcontroller over a serial port (pyserial, 500000 baud);
- ``sim``: :mod:`esther_base_driver.sim_mcu`, the same firmware logic run in-process, its ODrive port
  wired to the simulated chair over the bus.
"""

from __future__ import annotations

import contextlib
from abc import ABC, abstractmethod
from types import TracebackType
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field

from esther_base_driver.protocol import LinkCounters, McuStatus, StatusDecoder, WheelCommand


class LinkError(RuntimeError):
    """The microcontroller link cannot be used (no device, unplugged, write failed)."""


class McuLink(ABC):
    """Wheel commands out, status frames (encoders, mode, faults) in. Not thread-safe: one node owns it."""

    # True when the board's clock is the court's own (the simulated board): the host then takes its
    # status stamps as they are instead of synchronising to the earliest arrival.
    court_clock: bool = False

    def __init__(self) -> None:
        self.decoder = StatusDecoder()
        self.sent = 0

    @property
    def counters(self) -> LinkCounters:
        return self.decoder.counters

    @abstractmethod
    def connect(self) -> None:
        """Open the link; LinkError if it cannot be opened."""

    @abstractmethod
    def close(self) -> None:
        """Release the link; safe to call twice."""

    @abstractmethod
    def _write(self, data: bytes) -> None: ...

    @abstractmethod
    def _read(self) -> bytes:
        """Whatever bytes have arrived (non-blocking)."""

    def send(self, cmd: WheelCommand) -> None:
        self._write(cmd.encode())
        self.sent += 1

    def poll(self) -> list[McuStatus]:
        """Valid status frames received since the last poll, oldest first."""
        return self.decoder.feed(self._read())

    def __enter__(self) -> McuLink:
        self.connect()
        return self

    def __exit__(self, et: type[BaseException] | None, ev: BaseException | None, tb: TracebackType | None) -> None:
        self.close()


class SerialLinkSettings(BaseModel):
    model_config = ConfigDict(extra="forbid")

    type: Literal["serial"] = "serial"
    # A pyserial port or URL: /dev/ttyACM0 (the board's USB CDC port), or loop:// in tests.
    port: str = "/dev/ttyACM0"
    # The original ESTHER firmware's rate: 50 kB/s, ~40x what 250 Hz of frames needs.
    baudrate: int = Field(default=500_000, gt=0)
    # A write that blocks this long means a dead or wedged device.
    write_timeout_ms: float = Field(default=50.0, gt=0.0)


class SerialLink(McuLink):
    def __init__(self, settings: SerialLinkSettings) -> None:
        super().__init__()
        self.settings = settings
        self._port: object | None = None

    def connect(self) -> None:
        import serial

        try:
            self._port = serial.serial_for_url(
                self.settings.port, baudrate=self.settings.baudrate, timeout=0,
                write_timeout=self.settings.write_timeout_ms / 1e3,
            )
        except (serial.SerialException, ValueError, OSError) as exc:
            raise LinkError(f"cannot open {self.settings.port}: {exc}") from None

    def close(self) -> None:
        port, self._port = self._port, None
        if port is not None:
            with contextlib.suppress(Exception):  # closing a vanished device must not raise
                port.close()  # type: ignore[attr-defined]

    def _require(self) -> object:
        if self._port is None:
            raise LinkError("link not connected")
        return self._port

    def _write(self, data: bytes) -> None:
        import serial

        port = self._require()
        try:
            port.write(data)  # type: ignore[attr-defined]
        except (serial.SerialException, OSError) as exc:
            raise LinkError(f"write to {self.settings.port} failed: {exc}") from None

    def _read(self) -> bytes:
        import serial

        port = self._require()
        try:
            n = port.in_waiting  # type: ignore[attr-defined]
            return bytes(port.read(n)) if n else b""  # type: ignore[attr-defined]
        except (serial.SerialException, OSError) as exc:
            raise LinkError(f"read from {self.settings.port} failed: {exc}") from None
