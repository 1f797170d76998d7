"""The base driver when the chair's sensors cross a loaded bus (the real-time simulated match).

The world's encoder and IMU samples reach the driver 5-15 ms late, and in bursts after stalls of
30-90 ms every 0.1-0.3 s (what twelve processes on two cores do). Fused on arrival, an IMU sample
80 ms old meets a fresh wheel speed: slips that never happened, a speed estimate off by tenths of
a metre per second. The real-time settings (match.real_time: the simulated board reads its encoders
100 ms in the past, the filter fuses every measurement at its stamp 120 ms behind and predicts to
now) keep the estimate with the chair.
"""

from __future__ import annotations

import bisect
import math
import random
from typing import Any

import pytest
from bd_world import ChairWorld, ChairWorldSettings

from esther_base_driver.node import BaseDriverNode, BaseDriverSettings
from esther_base_driver.sim_mcu import SimMcuSettings
from esther_shared import schemas as s
from esther_stack.harness import Harness
from esther_stack.match import MatchConfig, real_time


class StalledLink:
    """FIFO per key; a base delay, and everything sent during a stall arrives at its end."""

    def __init__(self, h: Harness, keys: set[str], seed: int = 1) -> None:
        self.h, self.keys, self.rng = h, keys, random.Random(seed)
        self.last: dict[str, float] = {}
        self.stall_until = -math.inf
        self.next_stall = 0.0

    def __call__(self, sender: str, key: str) -> float:
        if key not in self.keys:
            return 0.0
        now = self.h.now
        if now >= self.next_stall:
            self.stall_until = now + self.rng.uniform(0.03, 0.09)
            self.next_stall = now + self.rng.uniform(0.1, 0.3)
        arrive = max(now + self.rng.uniform(0.005, 0.015), self.stall_until, self.last.get(key, -math.inf))
        self.last[key] = arrive
        return arrive - now


def _dash(settings: dict[str, Any]) -> dict[str, float]:
    h = Harness(seed=3)
    world = h.add(ChairWorld, ChairWorldSettings())
    node = h.add(BaseDriverNode, BaseDriverSettings(**settings))
    k = h.nodes[0].ctx.keys
    h.net.link = StalledLink(h, {k.sim_chair_imu.key, k.sim_chair_encoders.key})
    bus = h.bus("test")
    states: list[s.BaseState] = []
    bus.subscribe(k.base_state, lambda m, _k: states.append(m))
    goal = bus.publisher(k.base_goal)
    h.run_for(1.0)  # standing: the IMU biases settle
    rep = bus.query(k.mode_request, s.ModeRequest(stamp=h.now, mode=s.RobotMode.AUTONOMOUS, requester="ops"))
    h.run_for(0.0)
    assert rep[0].accepted, rep[0].reason
    t0 = h.now
    for _ in range(350):
        goal.put(s.BaseGoal(stamp=h.now, x=2.0, y=0.0, yaw=0.0, arrive_by=h.now + 2.0, flight_id=1))
        h.run_for(0.01)
    times = [tr[0] for tr in world.trace]
    pos_err, v_err = 0.0, 0.0
    for st in states:
        if st.stamp < t0:
            continue
        i = min(bisect.bisect_left(times, st.stamp), len(times) - 1)
        _, x, y, _, v, _ = world.trace[i]
        pos_err = max(pos_err, math.hypot(st.x - x, st.y - y))
        v_err = max(v_err, abs(st.v - v))
    final = world.plant.state
    assert h.scheduler.errors == 0
    return {"max_pos_err_m": pos_err, "max_v_err_mps": v_err, "slip_events": node.ekf.slip_events,
            "final_x": final.x, "modes_left": sum(1 for st in states if st.stamp > t0 and
                                                  st.mode != s.RobotMode.AUTONOMOUS)}


@pytest.mark.slow
def test_a_2m_dash_with_sensors_late_and_bursty() -> None:
    rt = dict(real_time(MatchConfig()).overrides["base_driver"])
    lagged = _dash(rt)
    naive = _dash({"link": SimMcuSettings(rc_switch="autonomous"), "link_timeout_ms": 250.0})
    print(f"real-time settings: {lagged}\nfused on arrival:   {naive}")
    assert lagged["modes_left"] == 0 and lagged["final_x"] > 1.95
    assert lagged["slip_events"] == 0  # the plan stays inside the tyres' grip: no slip to see
    assert lagged["max_v_err_mps"] <= 0.05  # 0.017 measured
    assert lagged["max_pos_err_m"] <= 0.02  # 0.009 measured
    # The same stalls, fused on arrival: what the real-time settings are for.
    assert naive["max_v_err_mps"] > 2 * lagged["max_v_err_mps"]


@pytest.mark.parametrize("start_s", [0.0, 1.8e9])
def test_status_frames_of_a_board_on_court_time_are_stamped_when_they_were(start_s: float) -> None:
    """The simulated board sends the court's microseconds modulo 2^32 (at the epoch the count has
    wrapped some 400,000 times; at 0 its first loops, 100 ms behind, are before the origin)."""
    h = Harness(seed=3, start_s=start_s)
    h.add(ChairWorld, ChairWorldSettings())
    node = h.add(BaseDriverNode, BaseDriverSettings(link=SimMcuSettings(board_lag_ms=100.0), fusion_lag_ms=120.0))
    h.run_for(0.5)
    assert node.odom.last is not None
    assert abs(node.odom.last[0] - (h.now - 0.1)) <= 0.005
    assert node.ekf.wheel_updates > 50
