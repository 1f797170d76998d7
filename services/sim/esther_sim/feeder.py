"""Feeders (a ball launcher, a human) and the scenarios that place them, as copyable YAML files.

A scenario says where the ball is fed from, how (distributions of release point, speed, elevation,
azimuth and spin), onto which surface in which hall, and the figures it should reproduce
(``reference``, from REFERENCE.md). Load one by name (``court-8m``: the package's
``scenarios/court-8m.yaml``) or by path; a bad file raises ConfigError naming the file and field.

Aim: the feeder points at the robot's nominal forehand contact point in the hitting plane,
``(plane_x, y_c(aim_height_m))`` (see reach.py); the azimuth distribution is about that aim.
Directions: elevation above the horizontal; spin ``topspin_rps`` about the horizontal axis across
the ball's path (positive: topspin, the ball dips), ``sidespin_rps`` about the vertical (positive:
counter-clockwise seen from above).
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from importlib import resources
from pathlib import Path
from typing import Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, model_validator

from esther_shared.config import ConfigError, read_mapping, validate
from esther_sim.ball import Air, BallFlight, BallParams, FlightEventKind, FlightSettings
from esther_sim.bounce import Hall, court_hall, lab_hall, surface
from esther_sim.reach import nominal_contact_y, reachable_without_moving

Venue = Literal["court", "lab"]


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)


class Dist(_Model):
    """A scalar distribution: normal, or Student-t with ``dof`` degrees of freedom (heavier tails),
    scaled so that its standard deviation is ``std``; optionally clipped to [min, max]."""

    mean: float = 0.0
    std: float = Field(default=0.0, ge=0.0)
    dof: float | None = Field(default=None, gt=2.0, description="Student-t degrees of freedom; none: normal")
    min: float | None = None
    max: float | None = None

    @model_validator(mode="after")
    def _bounds(self) -> Dist:
        if self.min is not None and self.max is not None and self.min > self.max:
            raise ValueError("min must not exceed max")
        return self

    def sample(self, rng: np.random.Generator) -> float:
        if self.std == 0.0:
            x = self.mean
        elif self.dof is None:
            x = self.mean + self.std * float(rng.standard_normal())
        else:
            x = self.mean + self.std * math.sqrt((self.dof - 2.0) / self.dof) * float(rng.standard_t(self.dof))
        lo = -math.inf if self.min is None else self.min
        hi = math.inf if self.max is None else self.max
        return float(min(max(x, lo), hi))


class ReleasePoint(_Model):
    x: Dist
    y: Dist = Dist()
    z: Dist


class FeederSpec(_Model):
    kind: Literal["launcher", "human"]
    position_m: ReleasePoint
    speed_mps: Dist
    elevation_deg: Dist
    azimuth_deg: Dist = Field(default=Dist(), description="about the aim at the nominal contact point")
    topspin_rps: Dist = Dist()
    sidespin_rps: Dist = Dist()
    aim_height_m: float = Field(default=1.36, gt=0.0, lt=3.0)
    interval_s: float = Field(default=6.0, gt=0.5, description="time between launches")


class AirSpec(_Model):
    density_kg_m3: float = Field(default=1.225, gt=0.5, lt=1.5)
    wind_mps: tuple[float, float, float] = (0.0, 0.0, 0.0)


class Reference(_Model):
    """The figures the scenario should reproduce (REFERENCE.md); absent ones are not compared."""

    distance_m: float | None = None
    launch_speed_mps: float | None = None
    lateral_iqr_m: float | None = None
    lateral_std_m: float | None = None
    height_mean_m: float | None = None
    height_std_m: float | None = None
    time_min_s: float | None = None
    time_max_s: float | None = None
    time_mode_s: float | None = None
    share_needing_move: float | None = None
    hit_rate: float | None = None
    success_rate: float | None = None


class Scenario(_Model):
    name: str = Field(min_length=1, max_length=64)
    description: str = ""
    venue: Venue
    surface: str = "indoor_hard"
    plane_x_m: float = Field(default=0.0, description="the hitting plane x = plane_x_m through the robot's centre")
    ball_variation: bool = Field(default=True, description="draw each ball's mass, size and drag (ITF ranges)")
    air: AirSpec = AirSpec()
    feeder: FeederSpec
    reference: Reference = Reference()
    # Where the robot is to send its returns: the match gives it to the strategizer as its aim point.
    # None: the strategizer's own (the far court's centre).
    return_target_m: tuple[float, float, float] | None = None

    @model_validator(mode="after")
    def _check(self) -> Scenario:
        surface(self.surface)  # ValueError naming the known surfaces
        if self.feeder.position_m.x.mean <= self.plane_x_m:
            raise ValueError("the feeder must stand beyond the hitting plane (x > plane_x_m)")
        return self

    @property
    def feeder_x_m(self) -> float:
        return self.feeder.position_m.x.mean

    def hall(self) -> Hall:
        s = surface(self.surface)
        return court_hall(s) if self.venue == "court" else lab_hall(s, self.feeder_x_m)

    def air_model(self) -> Air:
        return Air(density_kg_m3=self.air.density_kg_m3, wind_mps=self.air.wind_mps)


def scenario_names() -> list[str]:
    root = resources.files("esther_sim") / "scenarios"
    return sorted(p.name[:-5] for p in root.iterdir() if p.name.endswith(".yaml"))


def load_scenario(name_or_path: str | Path) -> Scenario:
    """A packaged scenario by name (``court-8m``) or a YAML/JSON file by path."""
    text = str(name_or_path)
    path = Path(text)
    if not (path.suffix in (".yaml", ".yml", ".json") or "/" in text or path.exists()):
        names = scenario_names()
        if text not in names:
            raise ConfigError(text, "<scenario>", f"no such scenario; known: {', '.join(names)}")
        path = Path(str(resources.files("esther_sim") / "scenarios" / f"{text}.yaml"))
    return validate(Scenario, read_mapping(path), str(path))


class Launch(_Model):
    """One fed ball: its release state and the ball's properties."""

    trial: int = Field(ge=0)
    t: float
    position: tuple[float, float, float]
    velocity: tuple[float, float, float]
    spin: tuple[float, float, float]
    speed_mps: float
    elevation_rad: float
    azimuth_rad: float = Field(description="heading of the launch in the world frame (pi: toward -x)")
    mass_kg: float
    radius_m: float
    drag_coefficient: float
    lift_scale: float

    def ball(self) -> BallParams:
        return BallParams(mass_kg=self.mass_kg, radius_m=self.radius_m, drag_coefficient=self.drag_coefficient,
                          lift_scale=self.lift_scale)


class Feeder:
    """Draws launches from a scenario's feeder with its own random generator.

    With ``seed`` set, trial n's launch is drawn from a generator of its own, seeded by (seed, n): the
    same ball whatever ran before it, so that a benchmark split into blocks of trials run side by side
    feeds the balls of one long run. ``first_trial`` numbers the first launch.
    """

    def __init__(self, scenario: Scenario, rng: np.random.Generator, *, seed: int | None = None,
                 first_trial: int = 1) -> None:
        self.scenario = scenario
        self.spec = scenario.feeder
        self.rng = rng
        self.seed = seed
        self._trial = first_trial - 1

    def launch(self, t: float) -> Launch:
        sp = self.spec
        rng = self.rng if self.seed is None else np.random.default_rng((self.seed, self._trial + 1))
        p = np.array([sp.position_m.x.sample(rng), sp.position_m.y.sample(rng), sp.position_m.z.sample(rng)])
        aim_y = nominal_contact_y(sp.aim_height_m)
        heading = math.atan2(aim_y - p[1], self.scenario.plane_x_m - p[0]) + math.radians(sp.azimuth_deg.sample(rng))
        el = math.radians(sp.elevation_deg.sample(rng))
        speed = max(sp.speed_mps.sample(rng), 0.1)
        d = np.array([math.cos(el) * math.cos(heading), math.cos(el) * math.sin(heading), math.sin(el)])
        top_axis = np.array([-math.sin(heading), math.cos(heading), 0.0])  # z x (horizontal heading)
        spin = (2.0 * math.pi) * (sp.topspin_rps.sample(rng) * top_axis + sp.sidespin_rps.sample(rng) * np.array(
            [0.0, 0.0, 1.0]))
        ball = BallParams.sample(rng) if self.scenario.ball_variation else BallParams()
        v = speed * d
        self._trial += 1
        return Launch(trial=self._trial, t=t, position=_v(p), velocity=_v(v), spin=_v(spin), speed_mps=speed,
                      elevation_rad=el, azimuth_rad=heading, mass_kg=ball.mass_kg, radius_m=ball.radius_m,
                      drag_coefficient=ball.drag_coefficient, lift_scale=ball.lift_scale)


def _v(a: np.ndarray) -> tuple[float, float, float]:
    return (float(a[0]), float(a[1]), float(a[2]))


class PlaneTruth(_Model):
    """Where and when the fed ball (untouched) crosses the hitting plane."""

    t: float = Field(description="court-clock time of the crossing, s")
    time_from_launch_s: float
    y: float
    z: float
    velocity: tuple[float, float, float]
    bounces_before: int = Field(ge=0)


def flight_for(launch: Launch, scenario: Scenario, watch: tuple[float, ...] = ()) -> BallFlight:
    """The ball's flight from ``launch`` in the scenario's hall and air."""
    planes = tuple(sorted({scenario.plane_x_m, *watch}))
    return BallFlight(launch.t, launch.position, launch.velocity, launch.spin, ball=launch.ball(),
                      hall=scenario.hall(), air=scenario.air_model(), settings=FlightSettings(watch_planes_x=planes))


def plane_truth(launch: Launch, scenario: Scenario, horizon_s: float = 8.0) -> PlaneTruth | None:
    """The untouched ball's first crossing of the hitting plane (toward -x); None if it never gets there."""
    f = flight_for(launch, scenario)
    bounces = 0
    for ev in f.advance(launch.t + horizon_s):
        if ev.kind == FlightEventKind.BOUNCE:
            bounces += 1
        elif ev.kind == FlightEventKind.CROSS_X and ev.plane_x == scenario.plane_x_m and ev.velocity_in[0] < 0.0:
            return PlaneTruth(t=ev.t, time_from_launch_s=ev.t - launch.t, y=ev.position[1], z=ev.position[2],
                              velocity=ev.velocity_in, bounces_before=bounces)
        elif ev.kind in (FlightEventKind.NET, FlightEventKind.WALL, FlightEventKind.SETTLE, FlightEventKind.TIMEOUT):
            return None
    return None


# ---------------------------------------------------------------------------------------------
# Statistics at the interception plane (``esther bench feeder``)

# Figures compared with the scenario's reference, and the tolerance of the check (a ratio).
TOLERANCE = 0.20
COMPARED = (
    ("distance_m", "distance_m"),
    ("launch_speed_mps", "launch_speed_mps"),
    ("lateral_std_m", "lateral_std_m"),
    ("lateral_iqr_m", "lateral_iqr_m"),
    ("height_mean_m", "height_mean_m"),
    ("height_std_m", "height_std_m"),
    ("time_min_s", "time_min_s"),
    ("time_max_s", "time_max_s"),
    ("time_mode_s", "time_mode_s"),
    ("share_needing_move", "share_needing_move"),
)


def kde_mode(values: Sequence[float] | np.ndarray) -> float:
    """Peak of a Gaussian kernel density estimate (Silverman's bandwidth): a histogram's mode without bins."""
    x = np.asarray(values, dtype=float)
    if x.size == 1:
        return float(x[0])
    iqr = float(np.subtract(*np.percentile(x, [75, 25])))
    sd = float(np.std(x, ddof=1))
    spread = min(sd, iqr / 1.349) if iqr > 0 else sd
    bw = 0.9 * max(spread, 1e-6) * x.size ** -0.2
    grid = np.linspace(x.min() - bw, x.max() + bw, 2001)
    dens = np.exp(-0.5 * ((grid[:, None] - x[None, :]) / bw) ** 2).sum(axis=1)
    return float(grid[int(np.argmax(dens))])


def interception_statistics(scenario_name: str, launches: int, seed: int) -> dict[str, Any]:
    """Feed ``launches`` balls and measure them where they cross the hitting plane (untouched)."""
    sc = load_scenario(scenario_name)
    feeder = Feeder(sc, np.random.default_rng(seed))
    ys, zs, ts, speeds, dists, bounces = [], [], [], [], [], []
    lost = 0
    t0 = time.perf_counter()
    sim_s = 0.0
    for i in range(launches):
        launch = feeder.launch(i * sc.feeder.interval_s)
        pt = plane_truth(launch, sc)
        speeds.append(launch.speed_mps)
        dists.append(launch.position[0] - sc.plane_x_m)
        if pt is None:
            lost += 1
            continue
        sim_s += pt.time_from_launch_s
        ys.append(pt.y)
        zs.append(pt.z)
        ts.append(pt.time_from_launch_s)
        bounces.append(pt.bounces_before)
    wall = time.perf_counter() - t0
    if not ys:
        raise ValueError(f"no ball of {scenario_name} reached the plane x = {sc.plane_x_m}")
    y, z, t = np.asarray(ys), np.asarray(zs), np.asarray(ts)
    move = [not reachable_without_moving(float(a), float(b)) for a, b in zip(y, z, strict=True)]
    fig = {
        "distance_m": float(np.mean(dists)),
        "launch_speed_mps": float(np.mean(speeds)),
        "lateral_mean_m": float(np.mean(y)),
        "lateral_std_m": float(np.std(y, ddof=1)) if y.size > 1 else 0.0,
        "lateral_iqr_m": float(np.subtract(*np.percentile(y, [75, 25]))),
        "height_mean_m": float(np.mean(z)),
        "height_std_m": float(np.std(z, ddof=1)) if z.size > 1 else 0.0,
        "time_mean_s": float(np.mean(t)),
        "time_min_s": float(np.min(t)),
        "time_max_s": float(np.max(t)),
        "time_mode_s": kde_mode(t),
        "share_needing_move": float(np.mean(move)),
        "share_one_bounce": float(np.mean(np.asarray(bounces) == 1)),
        "nominal_contact_y_m": nominal_contact_y(sc.feeder.aim_height_m),
        "balls_reaching_plane": int(y.size),
        "balls_lost": lost,
        "flight_cost_ms_per_sim_s": wall * 1e3 / max(sim_s, 1e-9),
    }
    ref = sc.reference.model_dump()
    comparison = {}
    for name, ref_name in COMPARED:
        r = ref.get(ref_name)
        if r is None:
            continue
        ratio = fig[name] / r if r != 0 else math.nan
        comparison[name] = {"measured": fig[name], "reference": r, "ratio": ratio,
                            "within_tolerance": bool(abs(ratio - 1.0) <= TOLERANCE)}
    return {"benchmark": "feeder", "scenario": sc.name, "launches": launches, "seed": seed,
            "conditions": f"{sc.description.strip()} Untouched balls, first crossing of x = {sc.plane_x_m} m.",
            "figures": fig, "reference_comparison": comparison, "tolerance_ratio": TOLERANCE,
            "all_within_tolerance": all(c["within_tolerance"] for c in comparison.values())}
