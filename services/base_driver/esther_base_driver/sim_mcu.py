"""Simulated backend of the microcontroller link: the real firmware logic, run in-process.

The firmware (esther_base_driver/firmware/esther_fw.py, package data) is loaded from its file and
stepped on the node's scheduler at its loop rate. Its three ports are simulated:
- host port: byte queues to and from this link (the same frames as over the serial cable);
- ODrive port: a simulated ODrive that parses the firmware's ASCII lines, publishes velocity
  setpoint pairs as ``ChairMotorCommand`` on ``sim_chair_motor`` for the world's chair (on change
  and every ``RESEND_S``) and answers encoder reads from the ``EncoderSample`` stream on
  ``sim_chair_encoders`` (interpolated at the read's time, or carried past the last sample);
- RC receiver: pulse widths from the settings (switch position, E-stop, sticks), changeable at run time.
"""

from __future__ import annotations

import importlib.util
import math
import sys
from collections import deque
from pathlib import Path
from types import ModuleType
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field

from esther_base_driver.link import LinkError, McuLink
from esther_shared import schemas as s
from esther_shared.bus.core import Bus, Subscription
from esther_shared.clock import Clock
from esther_shared.keys import Keys
from esther_shared.scheduler import Scheduler, Timer

# The firmware ships inside the package (as package data, not a module of the host): the same file
# is copied to the board, run by the tests and by the simulated microcontroller.
FIRMWARE_FILE = Path(__file__).resolve().parent / "firmware" / "esther_fw.py"

# Pulse widths of a standard RC transmitter, us (see the README's "RC receiver" table).
SWITCH_US = {"idle": 1000, "manual": 1500, "autonomous": 2000}
ESTOP_US = {False: 1000, True: 2000}
# The simulated ODrive carries a count forward over at most this gap since the world's last sample.
MAX_CARRY_S = 1.0
# The simulated board runs the loops it missed while the host process stalled, up to this long.
MAX_CATCH_UP_S = 0.5
# The simulated ODrive passes a setpoint pair to the world's chair when it changes, and an unchanged
# one this often (the plant's own ODrive watchdog zeroes the motors after 1 s without one): a chair
# at rest or cruising does not cost a bus message every 4 ms.
RESEND_S = 0.1


def load_firmware(path: Path = FIRMWARE_FILE) -> ModuleType:
    """Import the firmware's logic module from its file (it is not a package of the host)."""
    name = "esther_fw"
    mod = sys.modules.get(name)
    if mod is not None and getattr(mod, "__file__", None) == str(path):
        return mod
    if not path.exists():
        raise LinkError(f"firmware source not found at {path} (the simulated MCU runs it from the source tree)")
    spec = importlib.util.spec_from_file_location(name, path)
    if spec is None or spec.loader is None:
        raise LinkError(f"cannot load firmware from {path}")
    mod = importlib.util.module_from_spec(spec)
    sys.modules[name] = mod
    spec.loader.exec_module(mod)
    return mod


class SimMcuSettings(BaseModel):
    model_config = ConfigDict(extra="forbid")

    type: Literal["sim"] = "sim"
    # Where the simulated operator leaves the RC mode switch (after flipping it through idle at boot,
    # which the firmware requires before anything moves).
    rc_switch: Literal["idle", "manual", "autonomous"] = "autonomous"
    rc_estop: bool = False
    rc_connected: bool = True
    rc_throttle_us: int = Field(default=1500, ge=800, le=2200)
    rc_steer_us: int = Field(default=1500, ge=800, le=2200)
    # How long the simulated operator holds the switch at idle after boot.
    rc_boot_idle_ms: float = Field(default=20.0, ge=0.0)
    # The firmware's defaults (esther_fw.Config) unless set here.
    watchdog_timeout_ms: int = Field(default=200, gt=0, le=5000)
    loop_rate_hz: float = Field(default=250.0, gt=0.0, le=2000.0)
    # The simulated board runs this far behind the court clock. A real ODrive reads its encoder at
    # once; the simulated one reads the world's samples, which cross the bus (5-100 ms on a loaded
    # machine, in bursts). Behind by more than the bus's delay, every read falls between two samples
    # that have arrived and is interpolated, and its status frame says when it was (court time): the
    # host's filter fuses it at that time (its fusion_lag_ms must exceed this). 0: reads at the
    # court's now, extrapolated from the last two samples (exact in the harness, whose bus is instant).
    board_lag_ms: float = Field(default=0.0, ge=0.0, le=400.0)


class SimRc:
    """A receiver whose pulse widths come from a switch position, an E-stop switch and two sticks."""

    def __init__(self, settings: SimMcuSettings, clock: Clock) -> None:
        self.switch = settings.rc_switch
        self.estop = settings.rc_estop
        self.connected = settings.rc_connected
        self.throttle_us = settings.rc_throttle_us
        self.steer_us = settings.rc_steer_us
        self._clock = clock
        self._idle_until = clock.now() + settings.rc_boot_idle_ms / 1e3
        # The operator holds the switch at idle until the firmware has read it a few times: on a
        # loaded machine the first firmware loop may come later than rc_boot_idle_ms after boot.
        self._idle_reads = 3

    def widths(self) -> list[int | None]:
        if not self.connected:
            return [None, None, None, None]
        holding = self._clock.now() < self._idle_until or self._idle_reads > 0
        if self._idle_reads > 0:
            self._idle_reads -= 1
        switch = "idle" if holding else self.switch
        return [self.steer_us, self.throttle_us, SWITCH_US[switch], ESTOP_US[self.estop]]


class SimOdrive:
    """An ODrive's ASCII protocol on top of the simulated chair (one motor command per velocity pair)."""

    def __init__(self, publish: Any, clock: Clock) -> None:
        self._publish = publish
        self._clock = clock
        self.setpoint = [0.0, 0.0]
        self.state = [1, 1]  # AXIS_STATE_IDLE until the firmware asks for closed loop
        self.counts = [0, 0]
        self._samples: deque[tuple[float, int, int]] = deque(maxlen=128)  # 0.5 s at 250 Hz
        self.read_t: float | None = None  # the firmware loop's time while it steps
        self._line = bytearray()
        self._replies: deque[bytes] = deque()
        self.lines = 0
        self._sent: tuple[float, float, float] | None = None  # (time, left, right) last published
        self.published = 0

    def write(self, data: bytes) -> None:
        for b in data:
            if b == 0x0A:
                self._handle(bytes(self._line).decode(errors="replace").split())
                self._line.clear()
            else:
                self._line.append(b)

    def readline(self) -> bytes | None:
        return self._replies.popleft() if self._replies else None

    def _handle(self, words: list[str]) -> None:
        self.lines += 1
        try:
            if len(words) == 3 and words[0] == "v":
                axis = int(words[1])
                value = float(words[2])
                if axis in (0, 1) and math.isfinite(value):
                    self.setpoint[axis] = value
                if axis == 1:
                    self._emit()
            elif len(words) == 3 and words[0] == "w" and words[1].endswith(".requested_state"):
                axis = int(words[1][4])
                self.state[axis] = int(words[2])
            elif len(words) == 2 and words[0] == "r" and words[1].endswith(".encoder.shadow_count"):
                axis = int(words[1][4])
                self._replies.append(b"%d\r\n" % self.count_now(axis))
        except (ValueError, IndexError):
            return  # a real ODrive ignores what it cannot parse

    def encoder_sample(self, msg: s.EncoderSample) -> None:
        if self._samples and msg.stamp <= self._samples[-1][0]:
            if msg.stamp == self._samples[-1][0]:
                return  # the same sample twice
            self._samples.clear()  # the world restarted (or the bus reordered): start over
        self._samples.append((msg.stamp, msg.left_counts, msg.right_counts))
        self.counts = [msg.left_counts, msg.right_counts]

    def count_now(self, axis: int) -> int:
        """The count at the moment of the read (``read_t``, the firmware's loop time), as a real ODrive's.

        The world's samples reach this process 5-100 ms late on a loaded machine, in bursts. The count
        is carried forward from the last two samples at their speed over the whole gap: a count held
        at the last sample (or carried one period only) would stand still through a delay and then
        jump by all of it in one loop, a wheel-speed spike of ten times the chair's speed that no real
        encoder makes. Past ``MAX_CARRY_S`` the world is taken as stalled and the count held.
        """
        if len(self._samples) < 2:
            return self.counts[axis]
        now = self.read_t if self.read_t is not None else self._clock.now()
        samples = self._samples
        if now < samples[-1][0]:  # a read between samples that have arrived: interpolated
            i = len(samples) - 1
            while i > 0 and samples[i - 1][0] > now:
                i -= 1
            if i == 0:
                return int(samples[0][1 + axis])
            (ta, *ca), (tb, *cb) = samples[i - 1], samples[i]
            if tb <= ta:
                return cb[axis]
            return round(ca[axis] + (cb[axis] - ca[axis]) * (now - ta) / (tb - ta))
        (t0, *c0), (t1, *c1) = samples[-2], samples[-1]
        if t1 <= t0:
            return self.counts[axis]
        dt = min(max(0.0, now - t1), MAX_CARRY_S)
        return round(c1[axis] + (c1[axis] - c0[axis]) * dt / (t1 - t0))

    def _emit(self, force: bool = False) -> None:
        # An axis in AXIS_STATE_IDLE is de-energized: the simulated chair gets no drive from it.
        left = self.setpoint[0] if self.state[0] == 8 else 0.0
        right = self.setpoint[1] if self.state[1] == 8 else 0.0
        now = self._clock.now()
        last = self._sent
        if not force and last is not None and (last[1], last[2]) == (left, right) and now - last[0] < RESEND_S:
            return
        self._sent = (now, left, right)
        self.published += 1
        self._publish(s.ChairMotorCommand(stamp=now, left_turns_s=left, right_turns_s=right))


class SimMcuLink(McuLink):
    """The microcontroller link of the simulated court."""

    court_clock = True  # the board's loop is stamped in court time (see SimMcuSettings.board_lag_ms)

    def __init__(self, settings: SimMcuSettings, bus: Bus, scheduler: Scheduler, clock: Clock, keys: Keys) -> None:
        super().__init__()
        self.settings = settings
        self._bus = bus
        self._scheduler = scheduler
        self._clock = clock
        self._keys = keys
        self._to_mcu = bytearray()
        self._to_host = bytearray()
        self._timer: Timer | None = None
        self._sub: Subscription | None = None
        self.firmware: Any = None
        self.rc = SimRc(settings, clock)
        self.odrive: SimOdrive | None = None
        self._next_t: float | None = None

    # the firmware's host port
    def _fw_read(self) -> bytes:
        data = bytes(self._to_mcu)
        self._to_mcu.clear()
        return data

    def _fw_write(self, data: bytes) -> None:
        self._to_host.extend(data)

    def connect(self) -> None:
        fw = load_firmware()
        pub = self._bus.publisher(self._keys.sim_chair_motor)
        self.odrive = SimOdrive(pub.put, self._clock)
        host = _Port(self._fw_read, self._fw_write)
        period_us = round(1e6 / self.settings.loop_rate_hz)
        cfg = fw.Config(watchdog_timeout_ms=self.settings.watchdog_timeout_ms, loop_period_us=period_us)
        self.firmware = fw.Firmware(host, self.odrive, self.rc, cfg)
        # Every sample, not the latest only: the reads interpolate between them (board_lag_ms).
        self._sub = self._bus.subscribe(self._keys.sim_chair_encoders, self._on_encoders)
        self._next_t = None
        self._timer = self._scheduler.call_every(1.0 / self.settings.loop_rate_hz, self._step)

    def _on_encoders(self, msg: s.EncoderSample, key: str) -> None:
        if self.odrive is not None:
            self.odrive.encoder_sample(msg)

    def _board_now(self) -> float:
        return self._clock.now() - self.settings.board_lag_ms / 1e3

    def _step(self) -> None:
        self._catch_up(self._board_now(), current=True)

    def _catch_up(self, now: float, current: bool = False) -> None:
        """Run the firmware's loop at every period up to ``now``, each at its own time.

        A board keeps its loop while the host stalls; stepped only by this process's timer, the
        simulated one would skip the stalled periods, and the host, polling first after a stall,
        would find no status and call the link lost. Past ``MAX_CATCH_UP_S`` of stall the missed
        loops are dropped (the firmware's watchdog sees the gap either way).
        """
        if self.firmware is None or self.odrive is None:
            return
        period = 1.0 / self.settings.loop_rate_hz
        if self._next_t is None or now - self._next_t > MAX_CATCH_UP_S:
            # Too long a stall to replay: the board's last loop was just now (its status says so).
            self._next_t = now if current or self._next_t is None else now - period
        # The loops missed before now; the timer's own (current) loop runs at its time, now.
        while self._next_t <= now - 0.5 * period and self.firmware is not None:
            self._loop(self._next_t)
        if current and self.firmware is not None:
            self._loop(now)

    def _loop(self, t: float) -> None:
        assert self.firmware is not None and self.odrive is not None
        self.odrive.read_t = t
        self.firmware.step(round(t * 1e6))
        self.odrive.read_t = None
        self._next_t = t + 1.0 / self.settings.loop_rate_hz

    def close(self) -> None:
        if self._timer is not None:
            self._timer.cancel()
            self._timer = None
        if self._sub is not None:
            self._sub.close()
            self._sub = None
        if self.odrive is not None:  # power off: the ODrive stops the motors
            self.odrive.setpoint = [0.0, 0.0]
            self.odrive._emit(force=True)
        self.firmware = None

    def _write(self, data: bytes) -> None:
        if self.firmware is None:
            raise LinkError("simulated MCU not connected")
        self._to_mcu.extend(data)

    def _read(self) -> bytes:
        self._catch_up(self._board_now())
        data = bytes(self._to_host)
        self._to_host.clear()
        return data


class _Port:
    def __init__(self, read: Any, write: Any) -> None:
        self.read = read
        self.write = write
