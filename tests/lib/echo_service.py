"""A small service for the bus tests, run as its own process: it answers a query, keeps a
liveliness token, counts what it receives and re-publishes each valid detection as a BallState-free
echo (a HitPlane with the detection's stamp)."""

from __future__ import annotations

import sys
from typing import ClassVar

from esther_shared import schemas as s
from esther_shared.config import load_settings
from esther_shared.keys import Service, Topic
from esther_shared.node import Node, ServiceSettings
from esther_shared.runtime import exit_process, run


class EchoSettings(ServiceSettings):
    stats_period_s: float = 0.2


class EchoNode(Node):
    service: ClassVar[str] = "echo"
    settings_model = EchoSettings

    def start(self) -> None:
        k = self.ctx.keys
        self.out = self.ctx.bus.publisher(Topic(f"{k.root}/test/echo", s.HitPlane))
        self.ctx.bus.subscribe(k.all_detections, self.on_detection)
        self.ctx.bus.serve(Service(f"{k.root}/test/ask", s.ModeRequest, s.ModeReply), self.on_ask)

    def on_detection(self, msg: s.BallDetection, key: str) -> None:
        self.out.put(s.HitPlane(stamp=msg.stamp, plane_x=msg.position[0]))

    def on_ask(self, req: s.ModeRequest) -> s.ModeReply:
        return s.ModeReply(stamp=req.stamp, accepted=req.requester == "ops", mode=req.mode, reason=req.requester)


if __name__ == "__main__":
    settings = load_settings(EchoSettings, None, sys.argv[1:])
    exit_process(run(EchoNode, settings))
