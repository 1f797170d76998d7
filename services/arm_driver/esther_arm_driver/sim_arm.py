"""The simulated WAM: setpoints to the world on keys.sim_arm_setpoint, feedback from
keys.sim_arm_feedback (the world runs esther_sim.arm.ArmPlant). In the harness the same goes over
the memory bus."""

from __future__ import annotations

import numpy as np

from esther_arm_driver.backend import ArmBackend, ArmNotConnectedError, Feedback, SimArmSettings
from esther_shared import schemas as s
from esther_shared.bus.core import Bus, Publisher, Subscription
from esther_shared.clock import Clock
from esther_shared.geometry import F64
from esther_shared.keys import Keys


def _j(v: F64) -> tuple[float, float, float, float, float, float, float]:
    return (float(v[0]), float(v[1]), float(v[2]), float(v[3]), float(v[4]), float(v[5]), float(v[6]))


class SimArmBackend(ArmBackend):
    def __init__(self, bus: Bus, keys: Keys, clock: Clock, settings: SimArmSettings | None = None) -> None:
        self.bus, self.keys, self.clock = bus, keys, clock
        self.setpoint_lead_s = (settings or SimArmSettings()).setpoint_lead_ms / 1e3
        self._pub: Publisher[s.ArmSetpoint] | None = None
        self._sub: Subscription | None = None
        self._latest: Feedback | None = None

    def connect(self) -> None:
        self._pub = self.bus.publisher(self.keys.sim_arm_setpoint)
        self._sub = self.bus.subscribe(self.keys.sim_arm_feedback, self._on_feedback, latest_only=True)

    def _on_feedback(self, msg: s.ArmFeedback, _key: str) -> None:
        self._latest = Feedback(self.clock.now(), np.asarray(msg.q, dtype=float), np.asarray(msg.qd, dtype=float),
                                sampled=msg.stamp)

    def close(self) -> None:
        if self._sub is not None:
            self._sub.close()
        self._sub = None
        self._pub = None

    def send(self, stamp: float, q: F64, qd: F64, qdd: F64) -> None:
        if self._pub is None:
            raise ArmNotConnectedError("simulated arm: not connected")
        self._pub.put(s.ArmSetpoint(stamp=stamp, q=_j(q), qd=_j(qd), qdd=_j(qdd)))

    def feedback(self) -> Feedback | None:
        return self._latest
