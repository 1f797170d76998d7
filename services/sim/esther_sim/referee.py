"""The referee: per trial, ``miss`` / ``hit_unsuccessful`` / ``success`` and a JSON-serialisable record.

Pure: fed the flight's events (ball.py) and the racket contact, in time order; no clock, no bus.

Rules (the paper's):
- ``miss``: no racket contact before the ball dies (net, wall, rest) or passes ``miss_margin_m``
  behind the hitting plane;
- court ``success``: after contact the ball clears the net and first lands inside the far singles
  court (a ball touching a line is in: the landing centre within a ball radius of the lines);
  otherwise ``hit_unsuccessful`` with the reason ``net``, ``short`` (first lands on the robot's side)
  or ``out`` (lands beyond the lines, or meets a wall first);
- lab ``success``: after contact the ball crosses the feeder's plane (x of the feeder, toward it)
  with its centre above 1.07 m; otherwise ``hit_unsuccessful`` (``low``, or ``short`` if it dies
  before reaching the plane).
"""

from __future__ import annotations

from pydantic import BaseModel, ConfigDict, Field

from esther_shared import court
from esther_shared.schemas import TrialEvent, TrialEventKind, TrialOutcome
from esther_sim.ball import FlightEvent, FlightEventKind
from esther_sim.feeder import Launch, PlaneTruth, Scenario

Vec3 = tuple[float, float, float]
LAB_SUCCESS_HEIGHT_M = court.NET_HEIGHT_POST_M  # the paper: above the net's height at the posts, 1.07 m
_DEAD = (FlightEventKind.NET, FlightEventKind.WALL, FlightEventKind.SETTLE, FlightEventKind.TIMEOUT)


class Contact(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)

    t: float
    point: Vec3 = Field(description="ball centre at contact, m")
    velocity_out: Vec3 = Field(description="ball velocity leaving the racket, m/s")


class TrialRecord(BaseModel):
    """One trial, as the referee saw it (``model_dump_json()`` for the log)."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    trial: int = Field(ge=0)
    scenario: str
    venue: str
    launch: Launch
    plane: PlaneTruth | None = Field(description="the untouched ball at the hitting plane (None: never reached it)")
    chair_moved_m: float = Field(ge=0.0, description="distance the chair travelled during the trial")
    contact: Contact | None
    outcome: TrialOutcome
    reason: str = Field(description="why: miss/net/short/out/low/in/over")
    landing: Vec3 | None = Field(default=None, description="first landing of the return (court), m")
    return_crossing: Vec3 | None = Field(default=None, description="return at the feeder's plane (lab), m")
    t_decided: float

    def outcome_event(self) -> TrialEvent:
        """The trial's outcome as the bus message the world publishes."""
        c = self.contact
        pos = c.point if c is not None else (self.launch.position if self.plane is None else
                                             (0.0, self.plane.y, self.plane.z))
        vel = c.velocity_out if c is not None else self.launch.velocity
        return TrialEvent(stamp=self.t_decided, trial=self.trial, kind=TrialEventKind.OUTCOME, position=pos,
                          velocity=vel, outcome=self.outcome, detail=self.reason)


_KIND = {
    FlightEventKind.BOUNCE: TrialEventKind.BOUNCE,
    FlightEventKind.TAPE: TrialEventKind.NET,
    FlightEventKind.NET: TrialEventKind.NET,
    FlightEventKind.CROSS_X: TrialEventKind.CROSS_PLANE,
}


def trial_event(ev: FlightEvent, trial: int) -> TrialEvent | None:
    """A flight event as a TrialEvent (None for kinds the trial log does not carry: walls, rest)."""
    kind = _KIND.get(ev.kind)
    if kind is None:
        return None
    detail = ev.detail if ev.plane_x is None else f"x={ev.plane_x:g}"
    if ev.kind not in (FlightEventKind.BOUNCE, FlightEventKind.CROSS_X):
        detail = f"{ev.kind.value} {ev.detail}".strip()
    return TrialEvent(stamp=ev.t, trial=trial, kind=kind, position=ev.position, velocity=ev.velocity_out,
                      spin=ev.spin_out, detail=detail[:200])


class Referee:
    """Judges one trial at a time: ``start``, then events and the contact in time order, then ``record``."""

    def __init__(self, scenario: Scenario, miss_margin_m: float = 1.0) -> None:
        self.scenario = scenario
        self.miss_margin_m = miss_margin_m
        self._launch: Launch | None = None

    @property
    def miss_plane_x(self) -> float:
        return self.scenario.plane_x_m - self.miss_margin_m

    def watch_planes(self) -> tuple[float, ...]:
        """The planes x = const whose crossings the flight must report to this referee."""
        planes = [self.scenario.plane_x_m, self.miss_plane_x]
        if self.scenario.venue == "lab":
            planes.append(self.scenario.feeder_x_m)
        return tuple(sorted(set(planes)))

    def start(self, launch: Launch, plane: PlaneTruth | None) -> None:
        self._launch = launch
        self._plane = plane
        self._contact: Contact | None = None
        self._outcome: TrialOutcome | None = None
        self._reason = ""
        self._t_decided = launch.t
        self._landing: Vec3 | None = None
        self._crossing: Vec3 | None = None

    @property
    def decided(self) -> bool:
        return self._launch is not None and self._outcome is not None

    @property
    def outcome(self) -> TrialOutcome | None:
        return self._outcome

    def _decide(self, t: float, outcome: TrialOutcome, reason: str) -> TrialOutcome:
        self._outcome, self._reason, self._t_decided = outcome, reason, t
        return outcome

    def on_contact(self, t: float, point: Vec3, velocity_out: Vec3) -> None:
        """The racket met the ball (the first contact counts; one after the decision is ignored)."""
        if self._launch is None:
            raise RuntimeError("on_contact before start")
        if self._outcome is None and self._contact is None:
            self._contact = Contact(t=t, point=point, velocity_out=velocity_out)

    def on_event(self, ev: FlightEvent) -> TrialOutcome | None:
        """Feed one flight event; returns the outcome once decided (then further events change nothing)."""
        if self._launch is None:
            raise RuntimeError("on_event before start")
        if self._outcome is not None:
            return self._outcome
        if self._contact is None or ev.t < self._contact.t:
            if ev.kind in _DEAD:
                return self._decide(ev.t, TrialOutcome.MISS, "miss")
            if ev.kind == FlightEventKind.CROSS_X and ev.plane_x == self.miss_plane_x and ev.velocity_in[0] < 0.0:
                return self._decide(ev.t, TrialOutcome.MISS, "miss")
            return None
        return self._court(ev) if self.scenario.venue == "court" else self._lab(ev)

    def _court(self, ev: FlightEvent) -> TrialOutcome | None:
        net_x = court.NET_X_M
        r = self._launch.radius_m if self._launch is not None else court.BALL_RADIUS_M
        if ev.kind == FlightEventKind.NET:
            return self._decide(ev.t, TrialOutcome.HIT_UNSUCCESSFUL, "net")
        if ev.kind == FlightEventKind.BOUNCE:
            x, y, _ = ev.position
            self._landing = ev.position
            if x <= net_x:
                return self._decide(ev.t, TrialOutcome.HIT_UNSUCCESSFUL, "short")
            if x <= court.FAR_BASELINE_X_M + r and abs(y) <= court.SINGLES_HALF_WIDTH_M + r:
                return self._decide(ev.t, TrialOutcome.SUCCESS, "in")
            return self._decide(ev.t, TrialOutcome.HIT_UNSUCCESSFUL, "out")
        if ev.kind == FlightEventKind.WALL:
            reason = "out" if ev.position[0] > net_x else "short"
            return self._decide(ev.t, TrialOutcome.HIT_UNSUCCESSFUL, reason)
        if ev.kind in _DEAD:
            return self._decide(ev.t, TrialOutcome.HIT_UNSUCCESSFUL, "short")
        return None

    def _lab(self, ev: FlightEvent) -> TrialOutcome | None:
        fx = self.scenario.feeder_x_m
        if ev.kind == FlightEventKind.CROSS_X and ev.plane_x == fx and ev.velocity_in[0] > 0.0:
            self._crossing = ev.position
            if ev.position[2] > LAB_SUCCESS_HEIGHT_M:
                return self._decide(ev.t, TrialOutcome.SUCCESS, "over")
            return self._decide(ev.t, TrialOutcome.HIT_UNSUCCESSFUL, "low")
        if ev.kind in _DEAD:
            return self._decide(ev.t, TrialOutcome.HIT_UNSUCCESSFUL, "short")
        return None

    def record(self, t: float, chair_moved_m: float) -> TrialRecord:
        """Close the trial at ``t``: undecided means a miss without contact and a short return with one."""
        if self._launch is None:
            raise RuntimeError("record before start")
        if self._outcome is None:
            if self._contact is None:
                self._decide(t, TrialOutcome.MISS, "miss")
            else:
                self._decide(t, TrialOutcome.HIT_UNSUCCESSFUL, "short")
        assert self._outcome is not None
        return TrialRecord(trial=self._launch.trial, scenario=self.scenario.name, venue=self.scenario.venue,
                           launch=self._launch, plane=self._plane, chair_moved_m=max(0.0, float(chair_moved_m)),
                           contact=self._contact, outcome=self._outcome, reason=self._reason,
                           landing=self._landing, return_crossing=self._crossing, t_decided=self._t_decided)
