"""The harness: nodes on the memory bus in virtual time; same seed, same log, byte for byte."""

from __future__ import annotations

from typing import ClassVar

from esther_shared import schemas as s
from esther_shared.node import Node, ServiceSettings
from esther_stack.harness import Harness

COV = ((1e-4, 0.0, 0.0), (0.0, 1e-4, 0.0), (0.0, 0.0, 1e-2))


class NoisyRig(Node):
    """Publishes detections with random noise and random gaps at 25 Hz."""

    service: ClassVar[str] = "noisy_rig"

    def start(self) -> None:
        self.pub = self.ctx.bus.publisher(self.ctx.keys.detection(self.settings.instance))
        self.seq = 0
        self.ctx.scheduler.call_every(0.04, self.tick)

    def tick(self) -> None:
        self.seq += 1
        if self.ctx.rng.random() < 0.2:
            return
        p = self.ctx.rng.normal([8.0, 0.0, 1.0], 0.05)
        self.pub.put(s.BallDetection(rig_id=self.settings.instance, seq=self.seq, stamp=self.ctx.clock.now(),
                                     position=(float(p[0]), float(p[1]), float(p[2])), covariance=COV))


class Averager(Node):
    service: ClassVar[str] = "averager"

    def start(self) -> None:
        self.n = 0
        self.sum = 0.0
        self.pub = self.ctx.bus.publisher(self.ctx.keys.hit_plane)
        self.ctx.bus.subscribe(self.ctx.keys.all_detections, self.on_det)

    def on_det(self, m: s.BallDetection, key: str) -> None:
        self.n += 1
        self.sum += m.position[0]
        self.pub.put(s.HitPlane(stamp=self.ctx.clock.now(), plane_x=self.sum / self.n))


def run(seed: int) -> bytes:
    rng_delays = {}

    h = Harness(seed)
    link_rng = h.rng()

    def link(sender: str, key: str) -> float:
        rng_delays.setdefault(sender, 0)
        return float(link_rng.uniform(0.04, 0.1))

    h.net.link = link
    for rig in ("rig1", "rig2", "rig3"):
        h.add(NoisyRig, ServiceSettings(instance=rig))
    h.add(Averager)
    h.run_until(5.0)
    h.stop()
    return h.event_log()


def test_same_seed_same_log_byte_for_byte() -> None:
    a, b = run(11), run(11)
    assert len(a) > 10_000
    assert a == b
    assert run(12) != a


def test_stats_and_health_are_published_in_virtual_time() -> None:
    h = Harness(1)
    h.add(NoisyRig, ServiceSettings(instance="r1"))
    got: list[s.ServiceStats] = []
    bus = h.bus("observer")
    bus.subscribe(h.nodes[0].ctx.keys.stats("noisy_rig", "r1"), lambda m, k: got.append(m))
    h.run_until(3.5)
    assert [round(m.stamp, 6) for m in got] == [1.0, 2.0, 3.0]
    out = {t.key: t for t in got[-1].topics}
    assert out[h.nodes[0].ctx.keys.detection("r1").key].count > 50
