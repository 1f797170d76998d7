"""The WAM bridge backend: the driver's side of the protocol in protocol.py / README.md.

A TCP client to the bridge process on the WAM's computer. ``connect`` says HELLO (rate and
watchdog), waits for HELLO_ACK and refuses to run if the bridge enforces limits other than the
driver's. A reader thread keeps the newest FEEDBACK; ``send`` writes one SETPOINT frame.
"""

from __future__ import annotations

import contextlib
import socket
import threading
import time
from collections.abc import Callable

import numpy as np

from esther_arm_driver import protocol as p
from esther_arm_driver.backend import ArmBackend, ArmBackendError, ArmNotConnectedError, Feedback, WamBridgeSettings
from esther_shared.geometry import F64
from esther_shared.robot import WAM_LIMITS, JointLimits


class WamBridgeBackend(ArmBackend):
    def __init__(self, settings: WamBridgeSettings, rate_hz: float, now: Callable[[], float],
                 limits: JointLimits = WAM_LIMITS) -> None:
        self.settings = settings
        self.rate_hz = rate_hz
        self.now = now
        self.limits = limits
        self._sock: socket.socket | None = None
        self._seq = 0
        self._lock = threading.Lock()
        self._latest: Feedback | None = None
        self._reader: threading.Thread | None = None
        self._closing = threading.Event()
        self.error = ""
        self.decoder = p.FrameDecoder()
        self.seq_gaps = 0
        self.out_of_order = 0  # frames not newer than the last one (replayed or reordered): dropped
        self.bad_payloads = 0  # valid frames whose payload does not parse (unknown status, NaN): dropped

    # ---------------------------------------------------------------- lifecycle
    def connect(self) -> None:
        st = self.settings
        try:
            sock = socket.create_connection((st.host, st.port), timeout=st.connect_timeout_ms / 1e3)
        except OSError as exc:
            raise ArmBackendError(f"WAM bridge at {st.host}:{st.port} unreachable: {exc}") from None
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self._sock = sock
        self._write(p.FrameType.HELLO, p.hello(self.rate_hz, st.watchdog_ms))
        ack = self._await(p.FrameType.HELLO_ACK, st.connect_timeout_ms / 1e3)
        theirs = p.parse_hello_ack(ack)
        ours = self.limits.arrays()
        for name, a, b in zip(("q_min", "q_max", "v_max", "a_max"), theirs, ours, strict=True):
            if not np.allclose(a, b, atol=1e-9):
                self.close()
                raise ArmBackendError(f"WAM bridge enforces other {name} limits {np.round(a, 3).tolist()}")
        sock.settimeout(0.2)
        self._reader = threading.Thread(target=self._read_loop, name="wam-bridge-reader", daemon=True)
        self._reader.start()

    def close(self) -> None:
        self._closing.set()
        sock, self._sock = self._sock, None
        if sock is not None:
            with contextlib.suppress(OSError):
                self._send_on(sock, p.FrameType.HOLD, b"")
            sock.close()
        if self._reader is not None and self._reader is not threading.current_thread():
            self._reader.join(1.0)

    # ---------------------------------------------------------------- streaming
    def send(self, stamp: float, q: F64, qd: F64, qdd: F64) -> None:
        if self.error:
            raise ArmBackendError(self.error)
        self._write(p.FrameType.SETPOINT, p.setpoint(stamp, q, qd, qdd))

    def hold(self) -> None:
        self._write(p.FrameType.HOLD, b"")

    def feedback(self) -> Feedback | None:
        with self._lock:
            return self._latest

    # ---------------------------------------------------------------- internals
    def _write(self, ftype: p.FrameType, payload: bytes) -> None:
        sock = self._sock
        if sock is None:
            raise ArmNotConnectedError("WAM bridge: not connected")
        try:
            self._send_on(sock, ftype, payload)
        except OSError as exc:
            self.error = f"WAM bridge link lost: {exc}"
            raise ArmBackendError(self.error) from None

    def _send_on(self, sock: socket.socket, ftype: p.FrameType, payload: bytes) -> None:
        with self._lock:
            frame = p.encode(ftype, self._seq, payload)
            self._seq += 1
        sock.sendall(frame)

    def _await(self, ftype: p.FrameType, timeout_s: float) -> bytes:
        assert self._sock is not None
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            self._sock.settimeout(max(deadline - time.monotonic(), 1e-3))
            try:
                data = self._sock.recv(4096)
            except TimeoutError:
                break
            except OSError as exc:
                raise ArmBackendError(f"WAM bridge: {exc}") from None
            if not data:
                raise ArmBackendError("WAM bridge closed the connection during the handshake")
            for f in self.decoder.feed(data):
                if f.ftype == ftype:
                    self._last_rx_seq = f.seq
                    return f.payload
        self.close()
        raise ArmBackendError(f"WAM bridge: no {ftype.name} within {timeout_s * 1e3:.0f} ms")

    _last_rx_seq: int | None = None

    def _read_loop(self) -> None:
        while not self._closing.is_set():
            sock = self._sock
            if sock is None:
                return
            try:
                data = sock.recv(65536)
            except TimeoutError:
                continue
            except OSError as exc:
                if not self._closing.is_set():
                    self.error = f"WAM bridge link lost: {exc}"
                return
            if not data:
                if not self._closing.is_set():
                    self.error = "WAM bridge closed the connection"
                return
            self._receive(data)

    def _receive(self, data: bytes) -> None:
        """Bytes from the bridge: only a valid FEEDBACK newer than the last frame becomes the feedback.
        A replayed or older frame and a payload that does not parse are counted and dropped."""
        for f in self.decoder.feed(data):
            last = self._last_rx_seq
            if last is not None and not 0 < (f.seq - last) & 0xFFFFFFFF < 0x80000000:
                self.out_of_order += 1
                continue
            if last is not None and f.seq != (last + 1) & 0xFFFFFFFF:
                self.seq_gaps += 1
            self._last_rx_seq = f.seq
            if f.ftype == p.FrameType.FEEDBACK:
                try:
                    _, q, qd, status = p.parse_feedback(f.payload)
                except p.ProtocolError:
                    self.bad_payloads += 1
                    continue
                remote = "" if status == p.WamStatus.TRACKING else status.name.lower()
                fb = Feedback(self.now(), q, qd, remote)
                with self._lock:
                    self._latest = fb
