"""ESTHER chair microcontroller firmware: the board-independent logic (MicroPython and CPython).

Why MicroPython rather than C++: the same file runs unchanged on the board and on the host, where the
tests drive it against a simulated ODrive, a simulated RC receiver and the real host link code, and
where the simulated backend of the base driver runs it inside the simulated court. One 250 Hz loop
of integer and float arithmetic and ~60 bytes of UART traffic is well within an RP2040's budget.

Only the standard library subset MicroPython has is used (struct, math); no typing, no dataclasses,
no enum. ``main.py`` wires this logic to the board's UARTs and RC input pins.

What one :meth:`Firmware.step` does (called every ``loop_period_us``):
1. read the host link, deframe (COBS, 0x00 delimiter), check length, CRC-16/CCITT-FALSE and sequence
   number; only a valid, newer command frame is acted on; every other frame is counted;
2. decode the RC receiver's pulse widths into a mode (idle / manual / autonomous / E-stop);
3. choose wheel velocities: zero in idle and E-stop, from the sticks in manual, from the host in
   autonomous while commands are fresh (the watchdog zeroes them after ``watchdog_timeout_ms``);
4. send them to the ODrive (``v <axis> <rev/s>``), read both encoders, and send a status frame.

The frame layout is documented in services/base_driver/README.md (section "Serial protocol").
"""

import math
import struct

# --- modes (as on the wire)
MODE_IDLE = 0
MODE_MANUAL = 1
MODE_AUTONOMOUS = 2
MODE_ESTOP = 3
MODE_NAMES = ("idle", "manual", "autonomous", "estop")

# --- fault bits (status frame)
F_WATCHDOG = 0x0001  # no valid host command for watchdog_timeout_ms
F_RC_LOST = 0x0002  # a channel gave no pulse for rc_lost_ms
F_RC_RANGE = 0x0004  # a pulse width outside the valid band
F_ESTOP_SWITCH = 0x0008  # the RC E-stop switch is engaged
F_HOST_ESTOP = 0x0010  # the host asked for an E-stop
F_ODRIVE = 0x0020  # the ODrive did not answer an encoder read
F_LIMITED = 0x0040  # a wheel command was clamped to the speed limit
F_NEEDS_IDLE = 0x0080  # after boot or an E-stop: the mode switch must pass through idle

# --- frames
T_WHEEL_CMD = 0x01  # host -> MCU
T_STATUS = 0x81  # MCU -> host
CMD_FLAG_ENABLE = 0x01  # the host is in autonomous mode and wants its velocities applied
CMD_FLAG_ESTOP = 0x02  # the host is E-stopped

CMD_FMT = "<BHffB"  # type, seq, left rad/s, right rad/s, flags
STATUS_FMT = "<BHIiiBBHHH"  # type, seq, t_us, left counts, right counts, mode, rc_mode, faults, ack seq, rx errors
CMD_LEN = struct.calcsize(CMD_FMT) + 2  # + CRC
STATUS_LEN = struct.calcsize(STATUS_FMT) + 2
MAX_FRAME = 64  # bytes between delimiters; longer runs are line noise

# RC channels (index into the receiver's pulse widths)
CH_STEER = 0
CH_THROTTLE = 1
CH_MODE = 2
CH_ESTOP = 3
N_CHANNELS = 4


def _crc_table():
    table = []
    for i in range(256):
        crc = i << 8
        for _ in range(8):
            crc = ((crc << 1) ^ 0x1021) & 0xFFFF if crc & 0x8000 else (crc << 1) & 0xFFFF
        table.append(crc)
    return table


_CRC_TABLE = _crc_table()  # 512 bytes of RAM buys an 8x faster check of every frame


def crc16(data, crc=0xFFFF):
    """CRC-16/CCITT-FALSE (poly 0x1021, init 0xFFFF, no reflection, no final xor); check 0x29B1."""
    table = _CRC_TABLE
    for b in data:
        crc = ((crc << 8) & 0xFF00) ^ table[((crc >> 8) ^ b) & 0xFF]
    return crc


def cobs_encode(data):
    """Consistent Overhead Byte Stuffing: the output holds no zero byte."""
    out = bytearray()
    block = bytearray()
    for b in data:
        if b == 0:
            out.append(len(block) + 1)
            out.extend(block)
            block = bytearray()
        else:
            block.append(b)
            if len(block) == 254:
                out.append(255)
                out.extend(block)
                block = bytearray()
    out.append(len(block) + 1)
    out.extend(block)
    return bytes(out)


def cobs_decode(data):
    """Inverse of :func:`cobs_encode`; None for a malformed block."""
    out = bytearray()
    i = 0
    n = len(data)
    while i < n:
        code = data[i]
        if code == 0 or i + code > n:
            return None
        out.extend(data[i + 1:i + code])
        i += code
        if code < 255 and i < n:
            out.append(0)
    return bytes(out)


def encode_frame(payload):
    """Append the CRC (big-endian), COBS-encode, add the 0x00 delimiter."""
    c = crc16(payload)
    return cobs_encode(payload + bytes(((c >> 8) & 0xFF, c & 0xFF))) + b"\x00"


def seq_newer(seq, last):
    """True if 16-bit ``seq`` comes after ``last`` (serial-number arithmetic, half the space ahead)."""
    d = (seq - last) & 0xFFFF
    return 0 < d < 0x8000


class Config:
    """Firmware settings. Pulse-width bands (us) are the standard 1000-2000 us RC convention."""

    def __init__(self, **kw):
        self.loop_period_us = 4000  # 250 Hz: the encoder rate the host's odometry expects
        self.watchdog_timeout_ms = 200  # no valid command for this long: wheels to zero
        self.rc_lost_ms = 100  # receivers repeat pulses every 10-22 ms: 100 ms is several lost frames
        self.pulse_min_us = 900  # a valid pulse lies in 900-2100 us (1000-2000 nominal, trim margin)
        self.pulse_max_us = 2100
        self.mode_idle_below_us = 1300  # 3-position switch: ~1000 idle, ~1500 manual, ~2000 autonomous
        self.mode_auto_above_us = 1700
        self.estop_above_us = 1500  # 2-position switch: ~1000 run, ~2000 E-stop
        self.stick_centre_us = 1500
        self.stick_half_range_us = 500
        self.stick_deadband_us = 30  # stick centring tolerance of hobby transmitters
        self.manual_speed_mps = 2.0  # well under the 4.34 m/s measured in manual: a person drives it
        self.manual_yaw_rate_rps = 2.5
        self.manual_accel_mps2 = 1.42  # the chair's measured acceleration and deceleration
        self.manual_decel_mps2 = 1.60
        self.max_wheel_rad_s = 13.5  # 4.34 m/s at the 0.3225 m wheel: nothing faster reaches the ODrive
        self.wheel_radius_m = 0.3225
        self.track_m = 0.92
        self.gear_ratio = 20.0
        self.axis_sign = (1, 1)  # sign of each ODrive axis for forward wheel motion (left, right)
        for k, value in kw.items():
            if not hasattr(self, k):
                raise ValueError("unknown firmware setting " + k)
            setattr(self, k, value)


def rc_decode(widths, cfg):
    """(mode the RC asks for, fault bits) from the pulse widths (us, or None for a lost channel)."""
    faults = 0
    for ch in (CH_STEER, CH_THROTTLE, CH_MODE, CH_ESTOP):
        w = widths[ch] if ch < len(widths) else None
        if w is None:
            faults |= F_RC_LOST
        elif w < cfg.pulse_min_us or w > cfg.pulse_max_us:
            faults |= F_RC_RANGE
    if faults:
        return MODE_ESTOP, faults
    if widths[CH_ESTOP] > cfg.estop_above_us:
        return MODE_ESTOP, F_ESTOP_SWITCH
    m = widths[CH_MODE]
    if m < cfg.mode_idle_below_us:
        return MODE_IDLE, 0
    if m > cfg.mode_auto_above_us:
        return MODE_AUTONOMOUS, 0
    return MODE_MANUAL, 0


def stick(width, cfg):
    """A stick's position in [-1, 1] with a dead band around the centre."""
    d = width - cfg.stick_centre_us
    if abs(d) <= cfg.stick_deadband_us:
        return 0.0
    span = cfg.stick_half_range_us - cfg.stick_deadband_us
    x = (abs(d) - cfg.stick_deadband_us) / span
    x = min(1.0, x)
    return x if d > 0 else -x


def ramp(current, target, up, down):
    """Move ``current`` toward ``target``: speed magnitude rises by at most ``up``, falls by ``down``."""
    if current == target:
        return target
    if current * target < 0.0:  # crossing zero: brake to zero first
        if abs(current) <= down:
            return 0.0
        return current - down if current > 0 else current + down
    step = up if abs(target) > abs(current) else down
    if abs(target - current) <= step:
        return target
    return current + step if target > current else current - step


class Firmware:
    """The firmware's state and loop. ``host`` and ``odrive`` are byte ports, ``rc`` the receiver.

    host:   ``read() -> bytes`` (non-blocking, b"" if nothing), ``write(bytes)``
    odrive: ``write(bytes)``, ``readline() -> bytes | None`` (None: no answer within its timeout)
    rc:     ``widths() -> list`` of pulse widths in us per channel, None for a lost channel
    """

    def __init__(self, host, odrive, rc, cfg=None):
        self.host = host
        self.odrive = odrive
        self.rc = rc
        self.cfg = cfg or Config()
        self.rx = bytearray()
        self.rx_discard = False
        self.last_seq = -1  # no command accepted yet
        self.cmd_left = 0.0
        self.cmd_right = 0.0
        self.cmd_flags = 0
        self.last_cmd_us = None
        self.t_us = 0
        self.tx_seq = 0
        self.mode = MODE_IDLE
        self.rc_mode = MODE_IDLE
        self.faults = F_NEEDS_IDLE
        self.latched = True  # boot: the mode switch must be seen at idle before anything moves
        self.host_estop_latched = False
        self.wheel = [0.0, 0.0]  # rad/s sent to the ODrive last (wheel side)
        self.counts = [0, 0]
        self.odrive_state = None  # requested_state last written per axis (None: not yet)
        # counters (diagnostics; rx_errors is reported to the host)
        self.rx_ok = 0
        self.rx_corrupt = 0
        self.rx_truncated = 0
        self.rx_out_of_order = 0
        self.rx_overflow = 0

    # --- host link
    def rx_errors(self):
        return self.rx_corrupt + self.rx_truncated + self.rx_out_of_order + self.rx_overflow

    def _on_frame(self, raw, now_us):
        if self.rx_discard:
            self.rx_discard = False
            self.rx_overflow += 1
            return
        if not raw:
            return
        data = cobs_decode(raw)
        if data is None or len(data) < 5:
            self.rx_corrupt += 1
            return
        body, c = data[:-2], (data[-2] << 8) | data[-1]
        if crc16(body) != c:
            self.rx_corrupt += 1
            return
        if body[0] != T_WHEEL_CMD:
            self.rx_corrupt += 1
            return
        if len(data) != CMD_LEN:
            self.rx_truncated += 1
            return
        _, seq, left, right, flags = struct.unpack(CMD_FMT, body)
        if not (math.isfinite(left) and math.isfinite(right)):
            self.rx_corrupt += 1
            return
        if self.last_seq >= 0 and not seq_newer(seq, self.last_seq):
            self.rx_out_of_order += 1
            return
        self.last_seq = seq
        self.cmd_left = left
        self.cmd_right = right
        self.cmd_flags = flags
        self.last_cmd_us = now_us
        self.rx_ok += 1

    def _read_host(self, now_us):
        data = self.host.read()
        if not data:
            return
        for b in data:
            if b == 0:
                self._on_frame(bytes(self.rx), now_us)
                self.rx = bytearray()
            elif len(self.rx) >= MAX_FRAME:
                self.rx_discard = True  # drop until the next delimiter
                self.rx = bytearray()
            elif not self.rx_discard:
                self.rx.append(b)

    # --- mode
    def _update_mode(self, now_us):
        rc_mode, faults = rc_decode(self.rc.widths(), self.cfg)
        self.rc_mode = rc_mode
        fresh = self.last_cmd_us is not None and (now_us - self.last_cmd_us) <= self.cfg.watchdog_timeout_ms * 1000
        if not fresh:
            faults |= F_WATCHDOG
        host_estop = fresh and bool(self.cmd_flags & CMD_FLAG_ESTOP)
        if host_estop:
            self.host_estop_latched = True
        elif self.host_estop_latched and fresh and not self.cmd_flags & CMD_FLAG_ENABLE:
            self.host_estop_latched = False  # released by the host, into idle
        if self.host_estop_latched:
            faults |= F_HOST_ESTOP
        if rc_mode == MODE_ESTOP:
            self.latched = True
        elif rc_mode == MODE_IDLE:
            self.latched = False
        if rc_mode == MODE_ESTOP or self.host_estop_latched:
            mode = MODE_ESTOP
        elif self.latched:
            mode = MODE_IDLE
            faults |= F_NEEDS_IDLE
        else:
            mode = rc_mode
        self.mode = mode
        self.faults = faults
        return fresh

    # --- wheels
    def _targets(self, fresh):
        cfg = self.cfg
        if self.mode == MODE_MANUAL:
            w = self.rc.widths()
            v = stick(w[CH_THROTTLE], cfg) * cfg.manual_speed_mps
            om = -stick(w[CH_STEER], cfg) * cfg.manual_yaw_rate_rps  # stick right: turn right (yaw < 0)
            half = 0.5 * cfg.track_m
            return (v - om * half) / cfg.wheel_radius_m, (v + om * half) / cfg.wheel_radius_m, True
        if self.mode == MODE_AUTONOMOUS and fresh and self.cmd_flags & CMD_FLAG_ENABLE:
            return self.cmd_left, self.cmd_right, False
        return 0.0, 0.0, False

    def _command_wheels(self, left, right, ramped):
        cfg = self.cfg
        lim = cfg.max_wheel_rad_s
        limited = False
        out = [left, right]
        for i in range(2):
            if out[i] > lim:
                out[i] = lim
                limited = True
            elif out[i] < -lim:
                out[i] = -lim
                limited = True
            if ramped:  # manual driving: a person's stick is smoothed to the chair's limits
                dt = cfg.loop_period_us * 1e-6
                up = cfg.manual_accel_mps2 / cfg.wheel_radius_m * dt
                down = cfg.manual_decel_mps2 / cfg.wheel_radius_m * dt
                out[i] = ramp(self.wheel[i], out[i], up, down)
        if limited:
            self.faults |= F_LIMITED
        self.wheel = out

    def _odrive(self):
        cfg = self.cfg
        want = 8 if self.mode in (MODE_MANUAL, MODE_AUTONOMOUS, MODE_ESTOP) else 1  # closed loop / idle
        if want != self.odrive_state:
            for axis in (0, 1):
                self.odrive.write(b"w axis%d.requested_state %d\n" % (axis, want))
            self.odrive_state = want
        k = cfg.gear_ratio / (2.0 * math.pi)
        for axis in (0, 1):
            turns = self.wheel[axis] * k * cfg.axis_sign[axis]
            self.odrive.write(b"v %d %.4f\n" % (axis, turns))
        for axis in (0, 1):
            self.odrive.write(b"r axis%d.encoder.shadow_count\n" % axis)
            line = self.odrive.readline()
            try:
                if line is None:
                    raise ValueError("no answer")
                self.counts[axis] = int(line.strip()) * cfg.axis_sign[axis]
            except ValueError:
                self.faults |= F_ODRIVE

    def _send_status(self):
        self.tx_seq = (self.tx_seq + 1) & 0xFFFF
        payload = struct.pack(
            STATUS_FMT, T_STATUS, self.tx_seq, self.t_us & 0xFFFFFFFF,
            _i32(self.counts[0]), _i32(self.counts[1]), self.mode, self.rc_mode,
            self.faults & 0xFFFF, max(self.last_seq, 0), self.rx_errors() & 0xFFFF,
        )
        self.host.write(encode_frame(payload))

    def step(self, now_us):
        """One loop iteration at ``now_us`` (a monotonic microsecond count, any origin)."""
        self.t_us = now_us
        self._read_host(now_us)
        fresh = self._update_mode(now_us)
        left, right, ramped = self._targets(fresh)
        self._command_wheels(left, right, ramped)
        self._odrive()
        self._send_status()


def _i32(v):
    """Wrap an encoder count into int32 like the ODrive's own counter."""
    v &= 0xFFFFFFFF
    return v - 0x100000000 if v & 0x80000000 else v
