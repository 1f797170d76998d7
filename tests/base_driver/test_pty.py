"""Host and firmware over a pseudo-terminal with real pyserial: the watchdog stops the wheels in time."""

from __future__ import annotations

import os
import threading
import time
import tty

from bd_fakes import FakeRc, RecordingOdrive, fw

from esther_base_driver import protocol as p
from esther_base_driver.link import SerialLink, SerialLinkSettings


class FdPort:
    """The firmware's host UART: the pty's master side, non-blocking."""

    def __init__(self, fd: int) -> None:
        self.fd = fd
        os.set_blocking(fd, False)

    def read(self) -> bytes:
        try:
            return os.read(self.fd, 4096)
        except BlockingIOError:
            return b""

    def write(self, data: bytes) -> None:
        view = memoryview(data)
        while view:
            try:
                n = os.write(self.fd, view)
                view = view[n:]
            except BlockingIOError:
                time.sleep(0.0005)


class TimedOdrive(RecordingOdrive):
    def __init__(self) -> None:
        super().__init__()
        self.zero_since: float | None = None

    def write(self, data: bytes) -> None:
        super().write(data)
        if self.velocity == [0.0, 0.0]:
            if self.zero_since is None:
                self.zero_since = time.monotonic()
        else:
            self.zero_since = None


def test_watchdog_over_a_pty_with_pyserial() -> None:
    master, slave = os.openpty()
    tty.setraw(master)
    odrive = TimedOdrive()
    rc = FakeRc(mode_us=1000)
    firmware = fw.Firmware(FdPort(master), odrive, rc, fw.Config(watchdog_timeout_ms=200))
    stop = threading.Event()

    def loop() -> None:
        t0 = time.monotonic()
        while not stop.is_set():
            firmware.step(int((time.monotonic() - t0) * 1e6))
            if rc.w[2] == 1000 and firmware.mode == fw.MODE_IDLE:
                rc.w[2] = 2000  # the operator flips the switch to autonomous after boot
            time.sleep(0.004)

    th = threading.Thread(target=loop, daemon=True)
    th.start()
    link = SerialLink(SerialLinkSettings(port=os.ttyname(slave), baudrate=500_000))
    statuses: list[p.McuStatus] = []
    try:
        with link:
            t_end = time.monotonic() + 0.8
            seq = 0
            moving_seen = False
            while time.monotonic() < t_end:
                seq += 1
                link.send(p.WheelCommand(seq, 3.0, 3.0, enable=True))
                statuses += link.poll()
                moving_seen = moving_seen or odrive.velocity[0] > 0
                time.sleep(0.01)
            last_sent = time.monotonic()
            assert moving_seen, "the firmware never applied the host's command"
            deadline = last_sent + 1.0
            while time.monotonic() < deadline and odrive.zero_since is None:
                statuses += link.poll()
                time.sleep(0.002)
            zero_at = odrive.zero_since
            time.sleep(0.05)
            statuses += link.poll()
    finally:
        stop.set()
        th.join(2.0)
        os.close(master)
        os.close(slave)
    assert zero_at is not None, "wheels never commanded to zero"
    latency_ms = (zero_at - last_sent) * 1e3
    print(f"watchdog: wheels commanded to zero {latency_ms:.1f} ms after the last command")
    assert latency_ms <= 250.0
    assert latency_ms >= 150.0  # not stopped early by a framing problem: the watchdog did it
    assert link.counters.rejected() == 0 and firmware.rx_errors() == 0
    assert len(statuses) > 100
    assert statuses[-1].faults & p.Fault.WATCHDOG
    assert statuses[-1].ack_seq == seq
