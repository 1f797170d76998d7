"""The wall-clock scheduler: FIFO deliveries that do not starve due timers."""

from __future__ import annotations

import threading

from esther_shared.clock import VirtualClock
from esther_shared.scheduler import ThreadScheduler, VirtualScheduler


def test_posts_run_in_order_and_a_due_timer_is_not_starved_by_a_flood() -> None:
    clock = VirtualClock(10.0)
    sched = ThreadScheduler(clock, name="t")
    order: list[str] = []
    done = threading.Event()
    sched.call_at(9.0, lambda: order.append("timer"))  # already due when the flood arrives
    for i in range(5):
        sched.post(lambda i=i: order.append(f"msg{i}"))  # type: ignore[misc]
    sched.post(done.set)
    sched.start()
    try:
        assert done.wait(2.0)
    finally:
        sched.stop()
    assert order == ["timer", "msg0", "msg1", "msg2", "msg3", "msg4"]


def test_virtual_post_is_fifo_at_the_current_time() -> None:
    sched = VirtualScheduler(VirtualClock(1.0))
    seen: list[int] = []
    for i in range(3):
        sched.post(lambda i=i: seen.append(i))  # type: ignore[misc]
    assert sched.run_until(1.0) == 3
    assert seen == [0, 1, 2]
