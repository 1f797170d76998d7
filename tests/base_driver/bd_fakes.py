"""Fakes around the firmware for host-run tests: a byte port, an ODrive that records, an RC receiver."""

from __future__ import annotations

from typing import Any

from esther_base_driver.sim_mcu import load_firmware

fw: Any = load_firmware()


class BytePort:
    def __init__(self) -> None:
        self.inbox = bytearray()  # to the firmware
        self.outbox = bytearray()  # from the firmware

    def read(self) -> bytes:
        data = bytes(self.inbox)
        self.inbox.clear()
        return data

    def write(self, data: bytes) -> None:
        self.outbox.extend(data)

    def take(self) -> bytes:
        data = bytes(self.outbox)
        self.outbox.clear()
        return data


class RecordingOdrive:
    def __init__(self) -> None:
        self.lines: list[str] = []
        self.velocity = [0.0, 0.0]
        self.state = [1, 1]
        self.counts = [0, 0]
        self.answer = True
        self._pending: list[bytes] = []
        self._buf = b""

    def write(self, data: bytes) -> None:
        self._buf += data
        while b"\n" in self._buf:
            line, self._buf = self._buf.split(b"\n", 1)
            text = line.decode()
            self.lines.append(text)
            w = text.split()
            if w[0] == "v":
                self.velocity[int(w[1])] = float(w[2])
            elif w[0] == "w":
                self.state[int(w[1][4])] = int(w[2])
            elif w[0] == "r":
                self._pending.append(b"%d\r\n" % self.counts[int(w[1][4])])

    def readline(self) -> bytes | None:
        if not self.answer:
            self._pending.clear()
            return None
        return self._pending.pop(0) if self._pending else None


class FakeRc:
    def __init__(self, mode_us: int = 1000, estop_us: int = 1000) -> None:
        self.w: list[int | None] = [1500, 1500, mode_us, estop_us]

    def widths(self) -> list[int | None]:
        return list(self.w)


class Rig:
    """A firmware with fakes on every port, and a clock in microseconds."""

    def __init__(self, **cfg: Any) -> None:
        self.host = BytePort()
        self.odrive = RecordingOdrive()
        self.rc = FakeRc()
        self.fw = fw.Firmware(self.host, self.odrive, self.rc, fw.Config(**cfg))
        self.t_us = 1_000_000

    def step(self, n: int = 1) -> None:
        for _ in range(n):
            self.fw.step(self.t_us)
            self.t_us += self.fw.cfg.loop_period_us

    def to_autonomous(self) -> None:
        self.rc.w[2] = 1000
        self.step()
        self.rc.w[2] = 2000
        self.step()
