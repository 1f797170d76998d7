"""The live distributed stack (every service its own process over zenoh, the router too): one rig
killed and restarted, then the router killed and restarted, on one shared stack (CI time).

Few trials: the success rate is not judged here (`esther bench faults` does, on the larger live runs);
the detection, the safe stop and the recovery are, strictly. No process is left behind."""

from __future__ import annotations

import time
from collections.abc import Iterator

import pytest
from procs import leftovers

from esther_shared import schemas as s
from esther_stack.faults_live import LiveStack, _cfg, rig_restart_on, router_restart_on


@pytest.fixture(scope="module")
def stack(tmp_path_factory: pytest.TempPathFactory) -> Iterator[LiveStack]:
    folder = tmp_path_factory.mktemp("live")
    st = LiveStack(_cfg(20, 0), folder)  # the feeder keeps launching; the tests end the match
    try:
        st.start()
        yield st
    finally:
        st.close()
        time.sleep(0.5)
        assert leftovers(str(folder)) == []


@pytest.mark.slow
def test_rig_killed_is_reported_lost_then_back(stack: LiveStack) -> None:
    seen = rig_restart_on(stack, kill_at=0, restart_at=1)
    assert seen["t_lost"] is not None, "the fusion never reported the killed rig missing"
    assert seen["t_lost"] - seen["t_kill"] < 3.0  # liveliness: at once; silent health: ~2 s
    assert seen["t_back"] is not None, "the fusion never reported the rig back"
    assert seen["t_detections_again"] is not None, "the restarted rig's detections never arrived"
    assert not stack.problems


@pytest.mark.slow
def test_router_killed_chair_stops_services_reconnect_robot_idle(stack: LiveStack) -> None:
    seen = router_restart_on(stack, after_trials=2, outage_s=2.0)
    t0 = seen["t_kill"]
    assert seen["mode_before"] == s.RobotMode.AUTONOMOUS
    # the base driver drops autonomy at once (the strategizer's token goes with the router) ...
    assert seen["t_base_left_autonomy"] is not None and seen["t_base_left_autonomy"] - t0 < 0.3
    # ... and the simulated chair, whose ODrive setpoints cross the bus, stops by its 1 s watchdog
    # (in force by then: a loaded machine may have stalled the setpoints before the kill already)
    assert seen["t_odrive_watchdog"] is not None and seen["t_odrive_watchdog"] - t0 < 1.3
    assert seen["t_chair_at_rest"] is not None
    assert seen["t_alive"] is not None, "not every service reconnected by itself"
    assert seen["t_data"] is not None, "data did not flow again"
    assert seen["idle_until_asked"], f"robot not idle after the restart: {seen['last_mode']}"
    assert seen["executing_before_request"] == []
    assert seen["t_auto"] is not None, seen["auto_refused"]
    # The trial in flight at the kill may lose its outcome with the bus; the next one must arrive.
    assert stack.wait_for(lambda: stack.outcome_after(seen["t_auto"]), 90.0), "the match did not go on"
    assert not stack.problems
