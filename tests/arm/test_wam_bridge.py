"""The WAM bridge protocol and backend against a fake WAM server that checks framing, rates, limits."""

from __future__ import annotations

import socket
import threading
import time

import numpy as np
import pytest

from esther_arm_driver import protocol as p
from esther_arm_driver.backend import ArmBackendError, WamBridgeSettings
from esther_arm_driver.wam_bridge import WamBridgeBackend
from esther_shared.robot import WAM_LIMITS, JointLimits

Q0 = np.array([-1.1, 1.2, -1.57, 0.9, -0.9, 0.0, 0.0])


class FakeWam:
    """The WAM computer's side: HELLO -> HELLO_ACK, then FEEDBACK at its own rate; checks each frame.

    It follows setpoints perfectly (q = setpoint), trips its watchdog when setpoints stop, and
    refuses (LIMIT_FAULT, holding) a setpoint beyond its limits or a jump its speed limit forbids.
    """

    def __init__(self, limits: JointLimits = WAM_LIMITS, feedback_hz: float = 500.0) -> None:
        self.limits = limits
        self.feedback_hz = feedback_hz
        self.srv = socket.create_server(("127.0.0.1", 0))
        self.port = self.srv.getsockname()[1]
        self.errors: list[str] = []
        self.setpoints: list[tuple[float, np.ndarray]] = []  # (arrival monotonic s, q)
        self.watchdog_trips = 0
        self.status = p.WamStatus.HOLDING
        self.q = Q0.copy()
        self.hello: tuple[float, float] | None = None
        self.holds = 0
        self.decoder = p.FrameDecoder()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._serve, daemon=True)
        self._thread.start()

    def close(self) -> None:
        self._stop.set()
        self.srv.close()
        self._thread.join(2.0)

    def _serve(self) -> None:
        self.srv.settimeout(0.2)
        while not self._stop.is_set():
            try:
                conn, _ = self.srv.accept()
            except (TimeoutError, OSError):
                continue
            self._session(conn)

    def _session(self, conn: socket.socket) -> None:
        conn.settimeout(0.001)
        seq_out, last_seq = 0, None
        q_min, q_max, v_max, _ = self.limits.arrays()
        last_sp: float | None = None
        next_fb = time.monotonic()
        while not self._stop.is_set():
            try:
                data = conn.recv(65536)
                if not data:
                    break
            except TimeoutError:
                data = b""
            except OSError:
                break
            for f in self.decoder.feed(data):
                if last_seq is not None and f.seq != last_seq + 1:
                    self.errors.append(f"sequence {last_seq} -> {f.seq}")
                last_seq = f.seq
                if f.ftype == p.FrameType.HELLO:
                    self.hello = p.parse_hello(f.payload)
                    conn.sendall(p.encode(p.FrameType.HELLO_ACK, seq_out, p.hello_ack(*self.limits.arrays())))
                    seq_out += 1
                elif f.ftype == p.FrameType.SETPOINT:
                    now = time.monotonic()
                    _, q, qd, _ = p.parse_setpoint(f.payload)
                    dt = (now - last_sp) if last_sp is not None else None
                    last_sp = now
                    self.setpoints.append((now, q))
                    if self.status == p.WamStatus.LIMIT_FAULT:
                        continue
                    # A jump no speed can make in one period (with a generous 5x margin for jitter).
                    period = 1.0 / self.hello[0] if self.hello else 0.002
                    jump = np.abs(q - self.q) > v_max * 5.0 * max(period, dt or 0.0) + 1e-9
                    if np.any(q < q_min - 1e-9) or np.any(q > q_max + 1e-9) or np.any(np.abs(qd) > v_max + 1e-9) \
                            or jump.any():
                        self.status = p.WamStatus.LIMIT_FAULT
                        continue
                    self.q = q
                    self.status = p.WamStatus.TRACKING
                elif f.ftype == p.FrameType.HOLD:
                    self.holds += 1
                    self.status = p.WamStatus.HOLDING
                else:
                    self.errors.append(f"unexpected {f.ftype.name}")
            now = time.monotonic()
            if self.hello and last_sp is not None and self.status == p.WamStatus.TRACKING and \
                    now - last_sp > self.hello[1] / 1e3:
                self.watchdog_trips += 1
                self.status = p.WamStatus.WATCHDOG_HOLD
            if self.hello and now >= next_fb:
                next_fb = now + 1.0 / self.feedback_hz
                try:
                    conn.sendall(p.encode(p.FrameType.FEEDBACK, seq_out,
                                          p.feedback(now, self.q, np.zeros(7), self.status)))
                except OSError:
                    break
                seq_out += 1
        conn.close()


@pytest.fixture
def wam():
    f = FakeWam()
    yield f
    f.close()


def _backend(port: int, watchdog_ms: float = 60.0, limits: JointLimits = WAM_LIMITS) -> WamBridgeBackend:
    st = WamBridgeSettings(host="127.0.0.1", port=port, connect_timeout_ms=1000.0, watchdog_ms=watchdog_ms)
    return WamBridgeBackend(st, 500.0, time.monotonic, limits)


def _wait(cond, timeout=2.0) -> bool:
    t = time.monotonic() + timeout
    while time.monotonic() < t:
        if cond():
            return True
        time.sleep(0.002)
    return False


def test_frames_round_trip_and_bad_frames_are_dropped() -> None:
    sp = p.encode(p.FrameType.SETPOINT, 7, p.setpoint(1.5, Q0, np.ones(7), -np.ones(7)))
    fb = p.encode(p.FrameType.FEEDBACK, 8, p.feedback(2.0, Q0, np.zeros(7), p.WamStatus.WATCHDOG_HOLD))
    corrupt = bytearray(sp)
    corrupt[20] ^= 0xFF
    dec = p.FrameDecoder()
    # Noise, a corrupt frame, then two good ones split across reads.
    frames = dec.feed(b"\x00\x13garbage" + bytes(corrupt) + sp[:10])
    frames += dec.feed(sp[10:] + fb)
    assert [f.ftype for f in frames] == [p.FrameType.SETPOINT, p.FrameType.FEEDBACK]
    assert dec.bad_crc == 1
    stamp, q, _qd, qdd = p.parse_setpoint(frames[0].payload)
    assert stamp == 1.5 and np.array_equal(q, Q0) and np.array_equal(qdd, -np.ones(7))
    assert p.parse_feedback(frames[1].payload)[3] == p.WamStatus.WATCHDOG_HOLD
    with pytest.raises(p.ProtocolError):
        p.encode(p.FrameType.SETPOINT, 0, b"short")


def test_handshake_streaming_rate_and_watchdog(wam: FakeWam) -> None:
    b = _backend(wam.port, watchdog_ms=60.0)
    with b:
        assert wam.hello == (500.0, 60.0)
        assert _wait(lambda: b.feedback() is not None)
        # Stream a slow base-yaw ramp at 500 Hz for 0.3 s.
        t0 = time.monotonic()
        i = 0
        while (now := time.monotonic()) - t0 < 0.3:
            q = Q0.copy()
            q[0] += 0.5 * (now - t0)
            b.send(now, q, np.r_[0.5, np.zeros(6)], np.zeros(7))
            i += 1
            time.sleep(max(t0 + i / 500.0 - time.monotonic(), 0.0))
        assert _wait(lambda: b.feedback() is not None and b.feedback().q[0] > Q0[0] + 0.1)
        assert b.feedback().remote_status == ""
        arrivals = np.array([t for t, _ in wam.setpoints])
        assert len(arrivals) >= 100
        assert np.median(np.diff(arrivals)) < 0.004  # the server saw the 500 Hz stream
        assert wam.watchdog_trips == 0
        # Setpoints stop: the bridge brakes and says so.
        assert _wait(lambda: b.feedback().remote_status == "watchdog_hold")
        assert wam.watchdog_trips == 1
    assert _wait(lambda: wam.holds == 1)  # close() leaves the arm holding
    assert wam.errors == []
    assert wam.decoder.bad_crc == 0


def test_the_bridge_refuses_a_setpoint_beyond_its_limits(wam: FakeWam) -> None:
    with _backend(wam.port) as b:
        q = Q0.copy()
        q[3] = -1.2  # elbow below -0.9
        b.send(time.monotonic(), Q0, np.zeros(7), np.zeros(7))
        b.send(time.monotonic(), q, np.zeros(7), np.zeros(7))
        assert _wait(lambda: b.feedback() is not None and b.feedback().remote_status == "limit_fault")
        assert wam.q[3] == pytest.approx(0.9)


def test_limits_mismatch_and_unreachable_bridge_are_clear_errors(wam: FakeWam) -> None:
    other = JointLimits(WAM_LIMITS.q_min, WAM_LIMITS.q_max, (5.0, *WAM_LIMITS.v_max[1:]), WAM_LIMITS.a_max)
    with pytest.raises(ArmBackendError, match="v_max"):
        _backend(wam.port, limits=other).connect()
    free = socket.socket()
    free.bind(("127.0.0.1", 0))
    port = free.getsockname()[1]
    free.close()
    with pytest.raises(ArmBackendError, match="unreachable"):
        _backend(port).connect()
