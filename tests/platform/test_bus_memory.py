"""The memory bus: the same typed interface as zenoh, deterministic under the virtual scheduler."""

from __future__ import annotations

from factories import examples

from esther_shared import schemas as s
from esther_shared.bus import MemoryNetwork, key_matches
from esther_shared.keys import Keys
from esther_shared.scheduler import VirtualScheduler

K = Keys()
DET = next(m for m in examples() if isinstance(m, s.BallDetection))


def test_key_matching() -> None:
    assert key_matches("a/*/c", "a/b/c")
    assert not key_matches("a/*/c", "a/b/d/c")
    assert key_matches("a/**", "a/b/d/c")
    assert key_matches("a/**/c", "a/c")
    assert not key_matches("a/b", "a/b/c")


def test_pub_sub_wildcards_rejections_and_handler_errors() -> None:
    sched = VirtualScheduler()
    net = MemoryNetwork()
    a, b = net.bus("a", sched), net.bus("b", sched)
    got: list[tuple[str, str]] = []
    b.subscribe(K.all_detections, lambda m, key: got.append((m.rig_id, key)))
    a.publisher(K.detection("rig2")).put(DET)
    a.publish_raw(K.detection("rig2").key, b'{"nope": 1}')
    a.publish_raw(K.detection("rig2").key, b"\xff\xfe")
    sched.run_until(1.0)
    assert got == [("rig1", K.detection("rig2").key)]
    assert b.stats.rejected_count() == 2 and b.stats.received_count() == 1

    def boom(m: s.BallDetection, key: str) -> None:
        raise RuntimeError("bug")

    b.subscribe(K.detection("rig2"), boom)
    a.publisher(K.detection("rig2")).put(DET)
    sched.run_until(2.0)
    assert b.stats.handler_errors == 1 and len(got) == 2


def test_latest_only_keeps_the_newest() -> None:
    sched = VirtualScheduler()
    net = MemoryNetwork()
    a, b = net.bus("a", sched), net.bus("b", sched)
    got: list[int] = []
    b.subscribe(K.all_detections, lambda m, key: got.append(m.seq), latest_only=True)
    pub = a.publisher(K.detection("r"))
    for i in range(5):
        pub.put(DET.model_copy(update={"seq": i}))
    sched.run_until(1.0)
    assert got == [4]


def test_link_delay_orders_by_arrival() -> None:
    sched = VirtualScheduler()
    delays = {"a": 0.08, "c": 0.02}
    net = MemoryNetwork(link=lambda sender, key: delays.get(sender, 0.0))
    a, b, c = net.bus("a", sched), net.bus("b", sched), net.bus("c", sched)
    got: list[tuple[float, str]] = []
    b.subscribe(K.all_detections, lambda m, key: got.append((round(sched.clock.now(), 6), m.rig_id)))
    a.publisher(K.detection("ra")).put(DET.model_copy(update={"rig_id": "ra"}))
    c.publisher(K.detection("rc")).put(DET.model_copy(update={"rig_id": "rc"}))
    sched.run_until(1.0)
    assert got == [(0.02, "rc"), (0.08, "ra")]


def test_query_and_liveliness() -> None:
    sched = VirtualScheduler()
    net = MemoryNetwork()
    a, b = net.bus("a", sched), net.bus("b", sched)
    svc = K.mode_request
    b.serve(svc, lambda req: s.ModeReply(stamp=req.stamp, accepted=True, mode=req.mode))
    replies = a.query(svc, s.ModeRequest(stamp=1.0, mode=s.RobotMode.MANUAL, requester="ops"))
    assert [r.mode for r in replies] == [s.RobotMode.MANUAL]
    changes: list[tuple[str, bool]] = []
    tok = b.declare_alive(K.alive("fusion", "0"))
    a.watch_alive(K.all_alive, lambda key, alive: changes.append((key, alive)))
    sched.run_until(0.1)
    assert a.alive_now(K.all_alive) == [K.alive("fusion", "0")]
    tok.undeclare()
    sched.run_until(0.2)
    assert changes == [(K.alive("fusion", "0"), True), (K.alive("fusion", "0"), False)]


def test_a_stamp_far_off_the_clock_does_not_spoil_the_latency_figures() -> None:
    sched = VirtualScheduler()
    net = MemoryNetwork()
    a, b = net.bus("a", sched), net.bus("b", sched)
    b.subscribe(K.all_detections, lambda m, key: None)
    pub = a.publisher(K.detection("r"))
    sched.run_until(1.0)
    pub.put(DET.model_copy(update={"stamp": 0.99}))
    pub.put(DET.model_copy(update={"stamp": -1e306, "seq": 2}))
    sched.run_until(2.0)
    (st,) = [t for t in b.stats.snapshot() if t.direction == "in" and t.key == K.detection("r").key]
    assert st.count == 2
    assert st.latency_p99_ms is not None and 0.0 < st.latency_p99_ms < 100.0
