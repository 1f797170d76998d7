"""Board entry point (MicroPython on an RP2040, e.g. a Raspberry Pi Pico): wires esther_fw to the pins.

Copy ``esther_fw.py`` and this file to the board's filesystem; MicroPython runs ``main.py`` at boot.

Wiring (change the constants below for another board):
- host link: the USB CDC serial port (the host opens it as /dev/ttyACM0 at 500000 baud; USB CDC
  ignores the baud rate, a UART bridge would need it);
- ODrive: UART0, TX GP0 / RX GP1, 115200 baud (the ODrive's default ASCII UART rate);
- RC receiver: PWM outputs of channels 1-4 on GP2..GP5 (steering, throttle, mode switch, E-stop
  switch), pulse widths measured by pin interrupts.
"""

import select
import sys

import esther_fw
import machine

# MicroPython's time (ticks_us, ticks_diff, sleep_us); imported by name so that CPython's type
# checker does not hold it to CPython's time module.
time = __import__("time")

ODRIVE_UART = 0
ODRIVE_TX, ODRIVE_RX = 0, 1
ODRIVE_BAUD = 115200
ODRIVE_TIMEOUT_MS = 2  # an encoder read that is not answered within this is a fault, not a stall
RC_PINS = (2, 3, 4, 5)


class UsbHost:
    """The host link over USB CDC, non-blocking."""

    def __init__(self):
        self.poll = select.poll()
        self.poll.register(sys.stdin, select.POLLIN)
        self.inp = sys.stdin.buffer
        self.out = sys.stdout.buffer

    def read(self):
        data = bytearray()
        while self.poll.poll(0) and len(data) < 256:
            b = self.inp.read(1)
            if not b:
                break
            data.extend(b)
        return bytes(data)

    def write(self, data):
        self.out.write(data)


class OdriveUart:
    def __init__(self):
        self.uart = machine.UART(ODRIVE_UART, baudrate=ODRIVE_BAUD, tx=machine.Pin(ODRIVE_TX),
                                 rx=machine.Pin(ODRIVE_RX), timeout=ODRIVE_TIMEOUT_MS)

    def write(self, data):
        self.uart.write(data)

    def readline(self):
        return self.uart.readline()  # None on timeout


class RcReceiver:
    """Pulse widths from pin-change interrupts; a channel is lost without a pulse for rc_lost_ms."""

    def __init__(self, lost_ms):
        self.lost_us = lost_ms * 1000
        self.rise = [0] * len(RC_PINS)
        self.width = [0] * len(RC_PINS)
        self.seen = [None] * len(RC_PINS)
        self.pins = []
        for i, n in enumerate(RC_PINS):
            pin = machine.Pin(n, machine.Pin.IN)
            pin.irq(lambda p, i=i: self._edge(i, p), machine.Pin.IRQ_RISING | machine.Pin.IRQ_FALLING)
            self.pins.append(pin)

    def _edge(self, i, pin):
        now = time.ticks_us()
        if pin.value():
            self.rise[i] = now
        else:
            self.width[i] = time.ticks_diff(now, self.rise[i])
            self.seen[i] = now

    def widths(self):
        now = time.ticks_us()
        out = [None] * 0  # pulse widths in us, None for a lost channel
        for i in range(len(RC_PINS)):
            seen = self.seen[i]
            if seen is None or time.ticks_diff(now, seen) > self.lost_us:
                out.append(None)
            else:
                out.append(self.width[i])
        return out


def run():
    cfg = esther_fw.Config()
    fw = esther_fw.Firmware(UsbHost(), OdriveUart(), RcReceiver(cfg.rc_lost_ms), cfg)
    t_us = 0
    last = time.ticks_us()
    period = cfg.loop_period_us
    while True:
        now = time.ticks_us()
        t_us += time.ticks_diff(now, last)  # a monotonic count that does not wrap like ticks_us
        last = now
        fw.step(t_us)
        spent = time.ticks_diff(time.ticks_us(), now)
        if spent < period:
            time.sleep_us(period - spent)


run()
