"""Messages carried on the bus: one pydantic model per topic.

Conventions (the world frame is fixed, see the README):
- positions in metres in the world frame (x toward the net, y to the robot's left, z up) unless a
  field says otherwise; velocities in m/s; angles in rad; angular rates in rad/s;
- every time is in seconds on the one court clock (capture time for measurements, never publish
  time), named ``stamp`` or ``*_s``; durations in milliseconds end in ``_ms``;
- every float is finite, every array has a fixed shape, covariances are symmetric positive
  semi-definite;
- every message carries ``schema_version``; a payload of another version is rejected.

A malformed payload raises :class:`MessageError`, which names the offending field.
"""

from __future__ import annotations

import enum
import itertools
from typing import Annotated, Any, Literal, TypeVar

import numpy as np
from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    ValidationError,
    field_validator,
)

SCHEMA_VERSION = 1

Finite = float  # models forbid inf and nan through their config (cheaper than per-field)
NonNeg = Annotated[float, Field(allow_inf_nan=False, ge=0.0)]
Vec2 = tuple[Finite, Finite]
Vec3 = tuple[Finite, Finite, Finite]
Mat3 = tuple[Vec3, Vec3, Vec3]
Joints = tuple[Finite, Finite, Finite, Finite, Finite, Finite, Finite]
Name = Annotated[str, Field(min_length=1, max_length=64, pattern=r"^[A-Za-z0-9_\-]+$")]

N_JOINTS = 7
_COV_TOL = 1e-9


class MessageError(ValueError):
    """A payload that is not a valid message of its topic. ``field`` names where it failed."""

    def __init__(self, model: str, field: str, reason: str) -> None:
        super().__init__(f"invalid {model}: {field}: {reason}")
        self.model = model
        self.field = field
        self.reason = reason


def check_covariance(rows: Any, name: str = "covariance") -> Any:
    """Raise ValueError unless ``rows`` is a symmetric positive semi-definite matrix.

    3x3 matrices (every covariance on the bus) are checked in plain Python through their
    principal minors: numpy's per-call overhead would cost more than the whole decode.
    """
    n = len(rows)
    if any(len(r) != n for r in rows):
        raise ValueError(f"{name} must be square")
    scale = max(1.0, *(abs(v) for r in rows for v in r))
    tol = _COV_TOL * scale
    for i in range(n):
        for j in range(i + 1, n):
            if abs(rows[i][j] - rows[j][i]) > tol:
                raise ValueError(f"{name} must be symmetric")
    if n == 3:
        (a, b, c), (_, d, e), (_, _, f) = rows
        minors = (a, d, f, a * d - b * b, a * f - c * c, d * f - e * e,
                  a * (d * f - e * e) - b * (b * f - c * e) + c * (b * e - c * d))
        # Principal minors can dip below zero by rounding for singular matrices: confirm by eigenvalues.
        if min(minors) < -tol * scale * scale and float(np.min(np.linalg.eigvalsh(np.asarray(rows)))) < -tol:
            raise ValueError(f"{name} must be positive semi-definite")
        return rows
    if float(np.min(np.linalg.eigvalsh(np.asarray(rows, dtype=float)))) < -tol:
        raise ValueError(f"{name} must be positive semi-definite")
    return rows


class Message(BaseModel):
    """Base of every topic's message: immutable, strict about unknown fields and non-finite floats."""

    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)

    schema_version: Literal[1] = 1  # SCHEMA_VERSION


# ---------------------------------------------------------------------------------------------
# Ball: detections, estimates, predictions


class DetectionTimings(BaseModel):
    """Per-stage cost of one detection, milliseconds of processing time on the rig."""

    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)

    rectify_ms: NonNeg = 0.0
    detect_ms: NonNeg = 0.0
    stereo_ms: NonNeg = 0.0
    total_ms: NonNeg = 0.0


class BallDetection(Message):
    """One rig's 3D fix of the ball in one stereo pair."""

    rig_id: Name
    seq: int = Field(ge=0, description="frame counter of the rig, increasing")
    stamp: Finite = Field(description="capture time of the frame, s (court clock)")
    received: Finite | None = Field(
        default=None, description="arrival time at the consumer, s; set by whoever logs it"
    )
    position: Vec3 = Field(description="ball centre in the world frame, m")
    covariance: Mat3 = Field(description="covariance of position in the world frame, m^2")
    pixel_left: Vec2 | None = Field(default=None, description="sub-pixel centroid in the left eye, px")
    pixel_right: Vec2 | None = Field(default=None, description="sub-pixel centroid in the right eye, px")
    radius_px: NonNeg | None = Field(default=None, description="apparent ball radius in the left eye, px")
    depth: NonNeg | None = Field(default=None, description="distance along the optical axis, m")
    published: Finite | None = Field(default=None, description="time the rig sent it, s")
    timings: DetectionTimings = Field(default_factory=DetectionTimings)

    @field_validator("covariance")
    @classmethod
    def _cov(cls, v: Mat3) -> Mat3:
        return check_covariance(v)


class BallState(Message):
    """The fusion's estimate of the ball now."""

    stamp: Finite = Field(description="time the estimate refers to, s")
    flight_id: int = Field(ge=0, description="increments for every new flight (launch, return)")
    position: Vec3
    velocity: Vec3 = Field(description="m/s")
    lift: Vec3 = Field(description="acceleration from spin (Magnus), m/s^2")
    position_covariance: Mat3 = Field(description="m^2")
    velocity_covariance: Mat3 = Field(description="(m/s)^2")
    bounced: bool = Field(description="the ball has bounced in this flight")
    detections: int = Field(ge=0, description="detections fused into this flight")

    @field_validator("position_covariance", "velocity_covariance")
    @classmethod
    def _cov(cls, v: Mat3) -> Mat3:
        return check_covariance(v)


# One sample of a predicted trajectory: (t, x, y, z) in s and m. Flat rows, not models: a
# prediction carries up to a few hundred of them at 100 Hz.
TrajectoryRow = tuple[Finite, Finite, Finite, Finite]


class BallPrediction(Message):
    """Where and when the ball will cross the hitting plane x = plane_x."""

    stamp: Finite = Field(description="time the prediction was made, s")
    flight_id: int = Field(ge=0)
    plane_x: Finite = Field(description="x of the hitting plane, m")
    crosses: bool = Field(description="the predicted flight reaches the plane before it dies out")
    t_cross: Finite = Field(description="predicted crossing time, s (court clock)")
    t_cross_std: NonNeg = Field(description="standard deviation of t_cross, s")
    point: Vec3 = Field(description="predicted crossing point, m (x == plane_x)")
    covariance: Mat3 = Field(description="covariance of point at the crossing, m^2 (x row/col zero)")
    velocity: Vec3 = Field(description="predicted ball velocity at the crossing, m/s")
    bounces_before: int = Field(ge=0, description="bounces predicted between now and the crossing")
    confident: bool = Field(description="criterion in services/fusion/README.md")
    trajectory: tuple[TrajectoryRow, ...] = Field(
        default=(), max_length=400, description="sampled predicted path, rows (t s, x m, y m, z m)"
    )

    @field_validator("covariance")
    @classmethod
    def _cov(cls, v: Mat3) -> Mat3:
        return check_covariance(v)


class HitPlane(Message):
    """The strategizer tells the fusion which plane to predict for."""

    stamp: Finite
    plane_x: Finite = Field(description="m")


# ---------------------------------------------------------------------------------------------
# Strategizer, base, arm


class PlanStatus(enum.StrEnum):
    PLANNED = "planned"
    REFUSED = "refused"
    TRIGGERED = "triggered"
    FROZEN = "frozen"  # past the replanning cut-off: the stroke is committed


class StrokePlan(Message):
    """The stroke the strategizer intends for the current flight, or why it refuses one."""

    stamp: Finite
    flight_id: int = Field(ge=0)
    plan_id: int = Field(ge=0)
    status: PlanStatus
    reason: str = Field(default="", max_length=200, description="why, for a refusal or a change")
    contact_point: Vec3 = Field(description="planned ball-racket contact in the world frame, m")
    t_contact: Finite = Field(description="planned contact time, s")
    t_trigger: Finite = Field(description="time the swing starts, s")
    q_start: Joints = Field(description="joint angles at the start of the swing, rad")
    q_contact: Joints = Field(description="joint angles at contact, rad")
    q_end: Joints = Field(description="joint angles at the end of the swing, rad")
    racket_speed: NonNeg = Field(description="planned racket-centre speed at contact, m/s")
    aim_point: Vec3 = Field(description="where the return is aimed on the far court, m")


class BaseGoal(Message):
    """Where the strategizer wants the wheelchair, and by when."""

    stamp: Finite
    x: Finite = Field(description="m")
    y: Finite = Field(description="m")
    yaw: Finite = Field(description="rad")
    arrive_by: Finite = Field(description="time the chair should be there, s")
    flight_id: int = Field(ge=0)


class BaseCommand(Message):
    """Wheel velocities the base driver sends to the chair's microcontroller."""

    stamp: Finite
    seq: int = Field(ge=0)
    left: Finite = Field(description="left wheel angular velocity, rad/s (wheel, not motor)")
    right: Finite = Field(description="right wheel angular velocity, rad/s")


class RobotMode(enum.StrEnum):
    IDLE = "idle"
    MANUAL = "manual"
    AUTONOMOUS = "autonomous"
    ESTOP = "estop"


class BaseState(Message):
    """The chair's localized pose and twist."""

    stamp: Finite
    x: Finite = Field(description="m")
    y: Finite = Field(description="m")
    yaw: Finite = Field(description="rad")
    v: Finite = Field(description="forward speed, m/s")
    omega: Finite = Field(description="yaw rate, rad/s")
    pose_covariance: Mat3 = Field(description="covariance of (x, y, yaw): m^2, m rad, rad^2")
    mode: RobotMode
    slip: bool = Field(default=False, description="wheel slip detected")
    faults: tuple[str, ...] = Field(default=(), max_length=16)

    @field_validator("pose_covariance")
    @classmethod
    def _cov(cls, v: Mat3) -> Mat3:
        return check_covariance(v)


class JointTrajectoryPoint(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)

    t: Finite = Field(description="s from the trajectory's start")
    q: Joints = Field(description="rad")
    qd: Joints = Field(description="rad/s")
    qdd: Joints = Field(description="rad/s^2")


class ArmCommand(Message):
    """A joint trajectory for the arm, to start at ``start``."""

    stamp: Finite
    plan_id: int = Field(ge=0)
    start: Finite = Field(description="court-clock time of the first point, s")
    points: tuple[JointTrajectoryPoint, ...] = Field(min_length=1, max_length=4000)

    @field_validator("points")
    @classmethod
    def _increasing(cls, v: tuple[JointTrajectoryPoint, ...]) -> tuple[JointTrajectoryPoint, ...]:
        for a, b in itertools.pairwise(v):
            if not b.t > a.t:
                raise ValueError("point times must increase")
        return v


class ArmStatus(enum.StrEnum):
    HOLDING = "holding"
    EXECUTING = "executing"
    REFUSED = "refused"
    SAFE_HOLD = "safe_hold"  # stale command or E-stop
    FAULT = "fault"


class ArmState(Message):
    stamp: Finite
    q: Joints = Field(description="rad")
    qd: Joints = Field(description="rad/s")
    status: ArmStatus
    plan_id: int = Field(ge=0, description="plan being executed or last executed (0: none)")
    reason: str = Field(default="", max_length=200)


# ---------------------------------------------------------------------------------------------
# Operations: mode, E-stop, health, statistics


class ModeState(Message):
    """The robot's mode, published by the base driver whenever it changes and once a second."""

    stamp: Finite
    mode: RobotMode
    source: str = Field(max_length=64, description="who set it: rc, operator, estop, watchdog, ...")
    reason: str = Field(default="", max_length=200)


class ModeRequest(Message):
    stamp: Finite
    mode: RobotMode
    requester: Name


class ModeReply(Message):
    stamp: Finite
    accepted: bool
    mode: RobotMode = Field(description="the mode after the request")
    reason: str = Field(default="", max_length=200)


class EStop(Message):
    """Engage (or, from the operations identity only, release) the emergency stop."""

    stamp: Finite
    engaged: bool
    source: Name
    reason: str = Field(default="", max_length=200)


class HealthLevel(enum.StrEnum):
    OK = "ok"
    DEGRADED = "degraded"
    ERROR = "error"


class Health(Message):
    stamp: Finite
    service: Name
    instance: Name
    level: HealthLevel
    summary: str = Field(default="", max_length=200)
    last_error: str = Field(default="", max_length=500)
    rate_hz: NonNeg = Field(default=0.0, description="the service's main loop or frame rate, Hz")
    dropped: int = Field(default=0, ge=0, description="frames or inputs dropped since start")
    exposure_ms: NonNeg | None = Field(default=None, description="camera rigs: current exposure")
    clock_offset_ms: Finite | None = Field(default=None, description="measured offset to the court clock")


class TopicStats(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)

    key: str = Field(max_length=200)
    direction: Literal["in", "out"]
    count: int = Field(ge=0)
    rejected: int = Field(ge=0, description="payloads that failed validation (inputs only)")
    dropped: int = Field(default=0, ge=0, description="inputs dropped because the consumer's queue was full")
    rate_hz: NonNeg
    latency_p50_ms: NonNeg | None = Field(default=None, description="stamp to arrival, inputs only")
    latency_p99_ms: NonNeg | None = None


class ServiceStats(Message):
    stamp: Finite
    service: Name
    instance: Name
    uptime_s: NonNeg
    topics: tuple[TopicStats, ...] = Field(max_length=64)
    loop_p99_ms: NonNeg = Field(default=0.0, description="p99 of handler run time")


# ---------------------------------------------------------------------------------------------
# Simulation only


class SimTruth(Message):
    """The simulated world's ground truth (simulation keys only)."""

    stamp: Finite
    ball_in_play: bool
    ball_position: Vec3
    ball_velocity: Vec3
    ball_spin: Vec3 = Field(description="angular velocity, rad/s")
    base_x: Finite
    base_y: Finite
    base_yaw: Finite
    base_v: Finite
    base_omega: Finite
    arm_q: Joints
    racket_centre: Vec3
    racket_normal: Vec3


class TrialOutcome(enum.StrEnum):
    SUCCESS = "success"
    HIT_UNSUCCESSFUL = "hit_unsuccessful"
    MISS = "miss"


class TrialEventKind(enum.StrEnum):
    LAUNCH = "launch"
    BOUNCE = "bounce"
    NET = "net"
    CONTACT = "contact"
    CROSS_PLANE = "cross_plane"
    OUTCOME = "outcome"


class TrialEvent(Message):
    """What happened in a simulated trial, at its true time."""

    stamp: Finite
    trial: int = Field(ge=0)
    kind: TrialEventKind
    position: Vec3
    velocity: Vec3
    spin: Vec3 = (0.0, 0.0, 0.0)
    outcome: TrialOutcome | None = None
    chair_moved_m: NonNeg | None = Field(
        default=None, description="outcome: distance from the chair's pose at launch to its pose at contact or miss"
    )
    detail: str = Field(default="", max_length=200)


# ---------------------------------------------------------------------------------------------
# Simulation links: what a driver's or a rig's simulated backend exchanges with the world. They
# stand where a cable would be on a court (ODrive UART, encoder lines, IMU, LiDAR UDP, WAM CAN).


class ChairMotorCommand(Message):
    """Motor velocity setpoints, as the microcontroller sends them to the ODrive (``v <axis> <rev/s>``)."""

    stamp: Finite
    left_turns_s: Finite = Field(description="left motor velocity, rev/s (motor side of the gearbox)")
    right_turns_s: Finite = Field(description="right motor velocity, rev/s")


class EncoderSample(Message):
    """Cumulative motor encoder counts (8192 CPR at the motor), sampled at the encoder rate."""

    stamp: Finite
    left_counts: int
    right_counts: int


class ImuSample(Message):
    """Body-frame IMU sample (x forward, y left, z up)."""

    stamp: Finite
    gyro: Vec3 = Field(description="angular rate, rad/s")
    accel: Vec3 = Field(description="specific force, m/s^2 (includes +g on z at rest)")


class LidarScan(Message):
    """One LiDAR revolution in the sensor frame: float32 little-endian (x, y, z) triples, base64."""

    stamp: Finite = Field(description="time of the start of the revolution, s")
    duration_s: NonNeg = Field(description="time the revolution took, s")
    count: int = Field(ge=0, le=200_000)
    points_b64: str = Field(max_length=4_000_000)


class ArmSetpoint(Message):
    """The joint controllers' reference, streamed at the controller rate."""

    stamp: Finite
    q: Joints = Field(description="rad")
    qd: Joints = Field(description="rad/s")
    qdd: Joints = Field(description="rad/s^2")


class ArmFeedback(Message):
    """Measured joint positions and velocities."""

    stamp: Finite
    q: Joints = Field(description="rad")
    qd: Joints = Field(description="rad/s")


# ---------------------------------------------------------------------------------------------
# Encoding

M = TypeVar("M", bound=BaseModel)


def encode(msg: BaseModel) -> bytes:
    return msg.model_dump_json().encode()


def decode(model: type[M], payload: bytes | bytearray | memoryview | str) -> M:
    """Parse ``payload`` as ``model`` or raise :class:`MessageError` naming the bad field."""
    try:
        if isinstance(payload, str):
            return model.model_validate_json(payload)
        return model.model_validate_json(bytes(payload))
    except ValidationError as exc:
        err = exc.errors(include_url=False)[0]
        loc = ".".join(str(p) for p in err.get("loc", ())) or "<message>"
        raise MessageError(model.__name__, loc, err.get("msg", "invalid")) from None
    except (ValueError, TypeError, UnicodeDecodeError) as exc:  # pragma: no cover - defensive
        raise MessageError(model.__name__, "<message>", str(exc)) from None


ALL_MESSAGES: tuple[type[Message], ...] = (
    BallDetection,
    BallState,
    BallPrediction,
    HitPlane,
    StrokePlan,
    BaseGoal,
    BaseCommand,
    BaseState,
    ArmCommand,
    ArmState,
    ModeState,
    ModeRequest,
    ModeReply,
    EStop,
    Health,
    ServiceStats,
    SimTruth,
    TrialEvent,
    ChairMotorCommand,
    EncoderSample,
    ImuSample,
    LidarScan,
    ArmSetpoint,
    ArmFeedback,
)
