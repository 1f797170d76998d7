"""Wi-Fi emulation: the relay's delays, order and losses (fast), then the rigs over it (slow)."""

from __future__ import annotations

import socket
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from procs import leftovers

from esther_stack.faults_live import WifiRelay, wifi_run


def test_relay_delays_keeps_order_and_turns_loss_into_delay() -> None:
    server = socket.socket()
    server.bind(("127.0.0.1", 0))
    server.listen(1)
    got: list[tuple[float, bytes]] = []

    def serve() -> None:
        conn, _ = server.accept()
        buf = b""
        while len(buf) < 200 * 8:
            data = conn.recv(65536)
            if not data:
                break
            buf += data
            got.append((time.monotonic(), data))
        conn.close()

    th = threading.Thread(target=serve, daemon=True)
    th.start()
    relay = WifiRelay(server.getsockname(), loss=0.05, seed=1)
    try:
        c = socket.create_connection(("127.0.0.1", relay.port))
        c.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        sent = []
        for i in range(200):
            sent.append(time.monotonic())
            c.sendall(i.to_bytes(8, "big"))
            time.sleep(0.005)
        th.join(10.0)
        c.close()
    finally:
        relay.close()
        server.close()
    data = b"".join(d for _, d in got)
    assert [int.from_bytes(data[i:i + 8], "big") for i in range(0, len(data), 8)] == list(range(200))  # in order
    d = np.array(relay.delays) * 1e3
    assert np.percentile(d, 5) >= 10.0 and np.percentile(d, 50) < 60.0
    assert 0 < relay.counts["lost"] < 0.15 * relay.counts["chunks"]
    assert d.max() >= 200.0  # a lost chunk waits for its retransmission
    assert got[0][0] - sent[0] >= 0.009


@pytest.mark.slow
def test_rigs_over_the_wifi_relay_play_the_match(tmp_path: Path) -> None:
    got = wifi_run(2, 0, tmp_path)
    assert leftovers(str(tmp_path)) == []
    assert not got["problems"], got["problems"]
    assert got["trials"] == 2  # every trial completed with every rig behind the relay
    assert got["counts"]["connections"] >= 6 and got["counts"]["lost"] > 0
    assert sum(n > 0 for n in got["per_rig"].values()) >= 3, got["per_rig"]  # detections came through it
