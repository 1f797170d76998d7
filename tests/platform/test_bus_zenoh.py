"""The zenoh bus between separate processes through the in-process router."""

from __future__ import annotations

import json
import random
import threading
import time

import pytest
from factories import examples
from zenoh_helpers import client, router, spawn_echo, wait_for

from esther_shared import schemas as s
from esther_shared.keys import Delivery, Keys, Service, Topic

K = Keys()
DET = next(m for m in examples() if isinstance(m, s.BallDetection))
ASK = Service(f"{K.root}/test/ask", s.ModeRequest, s.ModeReply)
ECHO = Topic(f"{K.root}/test/echo", s.HitPlane)


@pytest.fixture
def echo_stack():
    with router() as endpoint:
        proc = spawn_echo(endpoint)
        try:
            with client(endpoint) as bus:
                assert wait_for(lambda: bool(bus.alive_now(K.alive("echo", "0"))), 20.0), "echo never came up"
                yield bus, proc
        finally:
            proc.terminate()
            proc.wait(10)


def test_pub_sub_query_and_liveliness_between_processes(echo_stack) -> None:
    bus, proc = echo_stack
    got: list[s.HitPlane] = []
    bus.subscribe(ECHO, lambda m, k: got.append(m))
    pub = bus.publisher(K.detection("rig3"))
    assert wait_for(lambda: (pub.put(DET), len(got) > 0)[1], 10.0)
    assert got[0].stamp == DET.stamp and got[0].plane_x == DET.position[0]

    replies = bus.query(ASK, s.ModeRequest(stamp=1.0, mode=s.RobotMode.IDLE, requester="ops"), timeout_s=5.0)
    assert [r.accepted for r in replies] == [True]
    replies = bus.query(ASK, s.ModeRequest(stamp=1.0, mode=s.RobotMode.AUTONOMOUS, requester="rig1"), 5.0)
    assert [r.accepted for r in replies] == [False]

    changes: list[tuple[str, bool]] = []
    bus.watch_alive(K.all_alive, lambda key, alive: changes.append((key, alive)))
    assert wait_for(lambda: (K.alive("echo", "0"), True) in changes, 5.0)
    proc.kill()  # a killed service's token goes at once
    assert wait_for(lambda: (K.alive("echo", "0"), False) in changes, 5.0)


def test_graceful_shutdown_on_sigterm(echo_stack) -> None:
    bus, proc = echo_stack
    proc.terminate()
    assert proc.wait(10) == 0
    assert wait_for(lambda: not bus.alive_now(K.alive("echo", "0")), 5.0)


def _malformed(rng: random.Random) -> bytes:
    base = json.loads(s.encode(DET))
    kind = rng.randrange(6)
    if kind == 0:
        return bytes(rng.getrandbits(8) for _ in range(rng.randrange(0, 200)))
    if kind == 1:
        base["position"] = [rng.choice([float("nan"), float("inf"), "a", None]), 0, 0]
    elif kind == 2:
        base.pop(rng.choice(["rig_id", "stamp", "position", "covariance", "seq"]))
    elif kind == 3:
        base["covariance"] = [[rng.uniform(-1, 1) for _ in range(3)] for _ in range(rng.choice([2, 3, 4]))]
        base["covariance"][0][1] = 5.0
    elif kind == 4:
        base["schema_version"] = rng.choice([0, 2, 3.5, "1"])
    else:
        return json.dumps(base).encode()[: rng.randrange(1, 100)]
    return json.dumps(base, allow_nan=True).encode()


def test_ten_thousand_malformed_payloads_are_counted_and_never_crash(echo_stack) -> None:
    bus, proc = echo_stack
    latest: list[s.ServiceStats] = []
    bus.subscribe(K.stats("echo", "0"), lambda m, k: latest.append(m))
    echoes = threading.Event()
    bus.subscribe(ECHO, lambda m, k: echoes.set())
    rng = random.Random(4)
    key = K.detection("rig9").key
    n = 10_000

    def rejected() -> int:
        if not latest:
            return -1
        return sum(t.rejected for t in latest[-1].topics if t.key == key)

    # In bursts, as a faulty rig would send them: the service must count every one, not merely survive.
    sent = 0
    while sent < n:
        for _ in range(500):
            bus.publish_raw(key, _malformed(rng))
        sent += 500
        assert wait_for(lambda sent=sent: rejected() == sent, 60.0), f"rejected {rejected()} of {sent}"
    assert proc.poll() is None  # still running
    assert not echoes.is_set()  # nothing malformed was passed on
    bus.publisher(K.detection("rig9")).put(DET)  # and it still works
    assert echoes.wait(5.0)


@pytest.mark.parametrize("delivery", [Delivery.EVENT, Delivery.SAFETY])
def test_events_are_not_dropped_behind_a_congested_stream(delivery: Delivery) -> None:
    """A slow receiver behind a flood of streams: the streams are dropped (they are superseded), every
    event arrives. At zenoh's default (drop, data priority) a trial's outcome or a mode change went
    with the streams: 2 of 50 events arrived in this test."""
    with router() as endpoint, client(endpoint) as pub, client(endpoint) as sub:
        got = {"stream": 0, "event": 0, "ping": 0}

        def on(key: str, payload: bytes) -> None:
            got["ping" if payload == b"ping" else key.rsplit("/", 1)[1]] += 1
            time.sleep(0.001)  # a receiver slower than the sender: the router's queue to it fills

        sub.subscribe_raw(f"{K.root}/test/qos/*", on)
        stream = pub._sender(f"{K.root}/test/qos/stream", Delivery.STREAM)
        event = pub._sender(f"{K.root}/test/qos/event", delivery)
        assert wait_for(lambda: (event(b"ping"), got["ping"] > 0)[1], 10.0)
        blob = bytes(32_000)
        for i in range(5000):
            stream(blob)
            if i % 100 == 0:
                event(b"event")
        assert wait_for(lambda: got["event"] == 50, 30.0), got
        assert got["stream"] < 5000, got  # the link was congested: streams were dropped


def test_topics_declare_their_delivery() -> None:
    assert {t.key for t in K.catalogue() if t.delivery == Delivery.SAFETY} == {K.estop.key, K.estop_release.key}
    events = {t.key for t in K.catalogue() if t.delivery == Delivery.EVENT}
    assert {K.mode.key, K.trial_events.key, K.arm_command.key, K.stroke_plan.key, K.hit_plane.key} == events
    assert K.detection("rig1").delivery == K.ball_prediction.delivery == Delivery.STREAM
