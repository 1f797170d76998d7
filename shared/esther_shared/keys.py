"""Every zenoh key expression of the stack, in one place, each paired with its message model.

Layout: ``esther/<robot>/<area>/...``; rigs by id. Simulation-only keys live under
``esther/<robot>/sim/`` so that a court deployment's access control can deny them wholesale.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from enum import Enum
from typing import Generic, TypeVar

from pydantic import BaseModel

from esther_shared import schemas as s

T = TypeVar("T", bound=BaseModel)
Q = TypeVar("Q", bound=BaseModel)
R = TypeVar("R", bound=BaseModel)

_SEGMENT = re.compile(r"^[A-Za-z0-9_\-]+$")
DEFAULT_ROBOT = "esther"


def _seg(value: str, what: str) -> str:
    if not _SEGMENT.match(value):
        raise ValueError(f"{what} {value!r} must be letters, digits, '_' or '-'")
    return value


class Delivery(Enum):
    """How a topic's messages cross a congested link (a Wi-Fi rig, a router on two busy cores).

    - ``STREAM``: periodic, or superseded by the next message (detections, states, truth): dropped
      when the link's queue is full, so a sender's loop never waits on the network;
    - ``EVENT``: each message matters and the next may not come for seconds (a mode change, a plan,
      a stroke's trajectory, a trial's outcome): a queue of its own above the streams' priority, and
      the sender waits rather than drop it;
    - ``SAFETY``: the E-stop: the highest priority, sent at once (not batched), never dropped.
    """

    STREAM = "stream"
    EVENT = "event"
    SAFETY = "safety"


@dataclass(frozen=True)
class Topic(Generic[T]):
    """A key expression, the model of the messages published on it and how they are delivered."""

    key: str
    model: type[T]
    delivery: Delivery = Delivery.STREAM


@dataclass(frozen=True)
class Service(Generic[Q, R]):
    """A queryable: requests of one model answered by replies of another."""

    key: str
    request: type[Q]
    reply: type[R]


class Keys:
    """Key expressions for one robot."""

    def __init__(self, robot: str = DEFAULT_ROBOT) -> None:
        self.robot = _seg(robot, "robot name")
        self.root = f"esther/{self.robot}"

    # --- camera rigs
    def detection(self, rig_id: str) -> Topic[s.BallDetection]:
        return Topic(f"{self.root}/rig/{_seg(rig_id, 'rig id')}/detection", s.BallDetection)

    @property
    def all_detections(self) -> Topic[s.BallDetection]:
        return Topic(f"{self.root}/rig/*/detection", s.BallDetection)

    # --- fusion
    @property
    def ball_state(self) -> Topic[s.BallState]:
        return Topic(f"{self.root}/ball/state", s.BallState)

    @property
    def ball_prediction(self) -> Topic[s.BallPrediction]:
        return Topic(f"{self.root}/ball/prediction", s.BallPrediction)

    # --- strategizer
    @property
    def hit_plane(self) -> Topic[s.HitPlane]:
        return Topic(f"{self.root}/plan/hit_plane", s.HitPlane, Delivery.EVENT)

    @property
    def stroke_plan(self) -> Topic[s.StrokePlan]:
        return Topic(f"{self.root}/plan/stroke", s.StrokePlan, Delivery.EVENT)

    @property
    def base_goal(self) -> Topic[s.BaseGoal]:
        return Topic(f"{self.root}/plan/base_goal", s.BaseGoal)

    @property
    def arm_command(self) -> Topic[s.ArmCommand]:
        return Topic(f"{self.root}/plan/arm_command", s.ArmCommand, Delivery.EVENT)

    # --- drivers
    @property
    def base_command(self) -> Topic[s.BaseCommand]:
        return Topic(f"{self.root}/base/command", s.BaseCommand)

    @property
    def base_state(self) -> Topic[s.BaseState]:
        return Topic(f"{self.root}/base/state", s.BaseState)

    @property
    def arm_state(self) -> Topic[s.ArmState]:
        return Topic(f"{self.root}/arm/state", s.ArmState)

    # --- operations
    @property
    def mode(self) -> Topic[s.ModeState]:
        return Topic(f"{self.root}/ops/mode", s.ModeState, Delivery.EVENT)

    @property
    def mode_request(self) -> Service[s.ModeRequest, s.ModeReply]:
        return Service(f"{self.root}/ops/mode/request", s.ModeRequest, s.ModeReply)

    @property
    def estop(self) -> Topic[s.EStop]:
        return Topic(f"{self.root}/ops/estop", s.EStop, Delivery.SAFETY)

    @property
    def estop_release(self) -> Topic[s.EStop]:
        """Releases only (``engaged`` false), on their own key: the router lets only ``ops`` publish
        here, while anyone may engage on ``estop`` (an ACL cannot look inside a payload)."""
        return Topic(f"{self.root}/ops/estop/release", s.EStop, Delivery.SAFETY)

    def health(self, service: str, instance: str) -> Topic[s.Health]:
        return Topic(f"{self.root}/health/{_seg(service, 'service')}/{_seg(instance, 'instance')}", s.Health)

    @property
    def all_health(self) -> Topic[s.Health]:
        return Topic(f"{self.root}/health/**", s.Health)

    def stats(self, service: str, instance: str) -> Topic[s.ServiceStats]:
        return Topic(
            f"{self.root}/stats/{_seg(service, 'service')}/{_seg(instance, 'instance')}", s.ServiceStats
        )

    @property
    def all_stats(self) -> Topic[s.ServiceStats]:
        return Topic(f"{self.root}/stats/**", s.ServiceStats)

    def alive(self, service: str, instance: str) -> str:
        """Liveliness token of one running service instance."""
        return f"{self.root}/alive/{_seg(service, 'service')}/{_seg(instance, 'instance')}"

    @property
    def all_alive(self) -> str:
        return f"{self.root}/alive/**"

    # --- simulation only
    @property
    def sim_truth(self) -> Topic[s.SimTruth]:
        return Topic(f"{self.root}/sim/truth", s.SimTruth)

    @property
    def trial_events(self) -> Topic[s.TrialEvent]:
        return Topic(f"{self.root}/sim/trial", s.TrialEvent, Delivery.EVENT)

    @property
    def sim_chair_motor(self) -> Topic[s.ChairMotorCommand]:
        return Topic(f"{self.root}/sim/chair/motor", s.ChairMotorCommand)

    @property
    def sim_chair_encoders(self) -> Topic[s.EncoderSample]:
        return Topic(f"{self.root}/sim/chair/encoders", s.EncoderSample)

    @property
    def sim_chair_imu(self) -> Topic[s.ImuSample]:
        return Topic(f"{self.root}/sim/chair/imu", s.ImuSample)

    @property
    def sim_lidar(self) -> Topic[s.LidarScan]:
        return Topic(f"{self.root}/sim/chair/lidar", s.LidarScan)

    @property
    def sim_arm_setpoint(self) -> Topic[s.ArmSetpoint]:
        return Topic(f"{self.root}/sim/arm/setpoint", s.ArmSetpoint)

    @property
    def sim_arm_feedback(self) -> Topic[s.ArmFeedback]:
        return Topic(f"{self.root}/sim/arm/feedback", s.ArmFeedback)

    def catalogue(self) -> list[Topic[BaseModel]]:
        """Every topic of the robot, with ``*`` for rig ids, services and instances."""
        out: list[Topic[BaseModel]] = []
        for name in dir(self):
            if name.startswith("_") or name in ("all_detections", "all_health", "all_stats"):
                continue
            attr = getattr(type(self), name, None)
            if isinstance(attr, property):
                value = getattr(self, name)
                if isinstance(value, Topic):
                    out.append(value)
        out.append(self.all_detections)  # type: ignore[arg-type]
        out.append(Topic(f"{self.root}/health/*/*", s.Health))
        out.append(Topic(f"{self.root}/stats/*/*", s.ServiceStats))
        return sorted(out, key=lambda t: t.key)

    def model_for(self, key: str) -> type[BaseModel] | None:
        """The message model of a concrete key, or None if the key is not one of ours."""
        from esther_shared.bus.core import key_matches

        for topic in self.catalogue():
            if key_matches(topic.key, key):
                return topic.model
        return None

    def parse_alive(self, key: str) -> tuple[str, str] | None:
        """(service, instance) from a liveliness key, or None if it is not one of ours."""
        prefix = f"{self.root}/alive/"
        if not key.startswith(prefix):
            return None
        parts = key[len(prefix) :].split("/")
        return (parts[0], parts[1]) if len(parts) == 2 else None

    def rig_of(self, key: str) -> str | None:
        """The rig id in a detection key."""
        prefix = f"{self.root}/rig/"
        if not key.startswith(prefix):
            return None
        parts = key[len(prefix) :].split("/")
        return parts[0] if parts else None
