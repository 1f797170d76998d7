"""What the ball meets: the ground's surfaces (bounce with friction), the net, the hall's walls.

The bounce is a rigid-ball impulse model after Cross (2005, "Bounce of a spinning ball near normal
incidence"; 2002 "Grip-slip behavior of a bouncing ball"):

- vertical: ``vz_out = -e * vz_in`` (e, the surface's vertical coefficient of restitution);
- tangential: the contact point (bottom of the ball) slides at ``v_c = v_t + omega x (0, 0, -r)``.
  Friction (coefficient ``mu``, impulse at most ``mu`` times the normal impulse) acts against
  ``v_c``. If friction can bring ``v_c`` to ``-e_t * v_c`` within the impact the ball grips (``e_t``
  = 0 is pure rolling; ``e_t`` > 0 is the elastic tangential recoil of a gripping ball); otherwise it
  slides throughout and the friction impulse is ``mu`` times the normal one;
- the friction impulse at the contact point changes the spin (moment of inertia ``alpha m r^2``);
  spin about the vertical is untouched;
- an orthotropic floor (``tangential_cor_lateral`` set) recoils differently along the court (x)
  and across it (y): the two axes grip each with its own ``e_t`` (they are decoupled: an impulse
  along x turns the ball about y only); the friction limit stays one circle.

Energy never increases: sliding friction dissipates, and a grip with ``0 <= e_t <= 1`` keeps at most
the tangential energy it had in the contact frame.

Surfaces are fitted (tests/sim/test_bounce_fit.py re-runs :func:`fit_surface` and checks these
values) to ESTHER's velocity multipliers (REFERENCE.md) at the incoming conditions of
:data:`FIT_CONDITIONS`. An isotropic floor scales both horizontal components of a ball without spin
alike, so ESTHER's lab floor (along 0.37, lateral 0.60) can only be an orthotropic one (or its lateral
figure, fitted on small lateral velocities, an artefact): the lab floor is modelled orthotropic so that
the lab scenarios meet the floor ESTHER measured; the hard court, whose along and lateral figures
nearly agree, stays isotropic. ``concrete`` is the ITF drop-test base (254 cm onto concrete rebounds
135-147 cm).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from esther_shared import court

Vec = tuple[float, float, float]


@dataclass(frozen=True)
class Surface:
    """Ground properties: vertical COR, sliding friction, tangential COR at grip (along the court;
    across it too unless ``tangential_cor_lateral`` is set: an orthotropic floor)."""

    name: str
    cor_vertical: float
    friction: float
    tangential_cor: float = 0.0
    tangential_cor_lateral: float | None = None

    def __post_init__(self) -> None:
        if not 0.0 < self.cor_vertical < 1.0:
            raise ValueError(f"surface {self.name}: cor_vertical must be in (0, 1)")
        if self.friction < 0.0:
            raise ValueError(f"surface {self.name}: friction must be >= 0")
        if not 0.0 <= self.tangential_cor <= 1.0:
            raise ValueError(f"surface {self.name}: tangential_cor must be in [0, 1]")
        if self.tangential_cor_lateral is not None and not 0.0 <= self.tangential_cor_lateral <= 1.0:
            raise ValueError(f"surface {self.name}: tangential_cor_lateral must be in [0, 1]")

    @property
    def tangential_cors(self) -> tuple[float, float]:
        """(along x, across y) tangential COR at grip."""
        lat = self.tangential_cor if self.tangential_cor_lateral is None else self.tangential_cor_lateral
        return self.tangential_cor, lat


# Fitted by fit_surface() at FIT_CONDITIONS (see tests/sim/test_bounce_fit.py, which refits them).
INDOOR_HARD = Surface("indoor_hard", cor_vertical=0.71, friction=0.1691, tangential_cor=0.7681)
LAB_FLOOR = Surface("lab_floor", cor_vertical=0.70, friction=0.60, tangential_cor=0.7755, tangential_cor_lateral=0.1273)
# ITF drop test base: bounce height ratio ~0.555 (135-147 of 254 cm) -> e ~0.75 with drag.
CONCRETE = Surface("concrete", cor_vertical=0.77, friction=0.6, tangential_cor=0.0)

SURFACES: dict[str, Surface] = {s.name: s for s in (INDOOR_HARD, LAB_FLOOR, CONCRETE)}


def surface(name: str) -> Surface:
    try:
        return SURFACES[name]
    except KeyError:
        raise ValueError(f"unknown surface {name!r}; known: {', '.join(sorted(SURFACES))}") from None


@dataclass(frozen=True)
class BounceResult:
    velocity: Vec
    spin: Vec
    gripped: bool


def bounce(velocity: Sequence[float], spin: Sequence[float], surf: Surface, radius_m: float,
           inertia_factor: float) -> BounceResult:
    """Outgoing velocity and spin of a ball hitting the horizontal ground (``velocity[2] < 0``)."""
    vx, vy, vz = (float(v) for v in velocity)
    wx, wy, wz = (float(w) for w in spin)
    r, a = radius_m, inertia_factor
    vn = -vz if vz < 0.0 else 0.0
    e = surf.cor_vertical
    # Contact point's tangential velocity: v_t + omega x (0, 0, -r).
    cx, cy = vx - r * wy, vy + r * wx
    c = math.hypot(cx, cy)
    slide_dv = surf.friction * (1.0 + e) * vn  # the most friction can change v_t (per unit mass)
    et_x, et_y = surf.tangential_cors
    kx = a * (1.0 + et_x) / (1.0 + a)  # share of v_c removed from v_t at grip, per axis
    ky = a * (1.0 + et_y) / (1.0 + a)
    gripped = math.hypot(kx * cx, ky * cy) <= slide_dv
    if c < 1e-12:
        dx = dy = 0.0
        gripped = True
    elif gripped:
        dx, dy = -kx * cx, -ky * cy
    else:
        # Sliding: the friction limit against the slip, no axis pushed past its own grip (an
        # orthotropic floor's softer axis may grip while the other slides; isotropic: never binds).
        dx = -math.copysign(min(slide_dv * abs(cx) / c, kx * abs(cx)), cx)
        dy = -math.copysign(min(slide_dv * abs(cy) / c, ky * abs(cy)), cy)
    # The impulse m*(dx, dy, 0) at (0, 0, -r) turns the ball by r_c x J / I.
    wx2 = wx + dy / (a * r)
    wy2 = wy - dx / (a * r)
    return BounceResult((vx + dx, vy + dy, e * vn), (wx2, wy2, wz), gripped)


def multipliers(velocity: Sequence[float], spin: Sequence[float], surf: Surface, radius_m: float,
                inertia_factor: float) -> Vec:
    """(along, lateral, vertical) = out/in ratios of vx, vy, vz, as ESTHER's multipliers are defined
    (x along the court, y across it); NaN for a component that is zero coming in."""
    out = bounce(velocity, spin, surf, radius_m, inertia_factor).velocity
    return tuple(  # type: ignore[return-value]
        (float(o) / float(v) if abs(float(v)) > 1e-9 else math.nan) * (-1.0 if i == 2 else 1.0)
        for i, (o, v) in enumerate(zip(out, velocity, strict=True)))


@dataclass(frozen=True)
class FitCase:
    """An incoming bounce at which a multiplier triple is to be matched."""

    label: str
    velocity: Vec
    spin: Vec
    target: Vec  # along, lateral, vertical


# Incoming conditions (simulated, see tests/sim/test_bounce_fit.py): the first bounce of court-8m's
# mean launch (8.01 m/s at 48 deg from 1.35 m, aimed at the nominal contact point) flat, with 10 rev/s
# of topspin and with 10 rev/s of backspin at launch (a ball machine's gentle setting; ~7.5 rev/s
# left at the bounce); for the lab floor, a flat 6.79 m/s launch at 45 deg from lab-launcher's
# release point (1.3 m high, 7.5 m out). The balls arrive steeply (~58 deg below the horizontal).
FIT_CONDITIONS: dict[str, tuple[FitCase, ...]] = {
    "indoor_hard": (
        FitCase("flat", (-4.50, -0.64, -7.43), (0.0, 0.0, 0.0), (0.49, 0.54, 0.71)),
        FitCase("topspin", (-4.45, -0.63, -7.46), (6.7, -47.4, 0.0), (0.60, 0.54, 0.73)),
        FitCase("backspin", (-4.54, -0.65, -7.40), (-6.7, 46.9, 0.0), (0.57, 0.54, 0.69)),
    ),
    "lab_floor": (FitCase("flat", (-4.18, -0.63, -6.66), (0.0, 0.0, 0.0), (0.37, 0.60, 0.70)),),
}
FIT_RADIUS_M = court.BALL_RADIUS_M
FIT_INERTIA_FACTOR = 0.55


def fit_residuals(surf: Surface, cases: Sequence[FitCase]) -> np.ndarray:
    """Model minus target multipliers, per case (along, lateral, vertical)."""
    out = []
    for c in cases:
        m = multipliers(c.velocity, c.spin, surf, FIT_RADIUS_M, FIT_INERTIA_FACTOR)
        out.append(np.asarray(m) - np.asarray(c.target))
    return np.asarray(out)


# Surfaces fitted with a tangential COR per axis (see the module's docstring).
ORTHOTROPIC = frozenset({"lab_floor"})


def fit_surface(name: str, cases: Sequence[FitCase] | None = None) -> Surface:
    """Least-squares fit of (cor_vertical, friction, tangential_cor[, tangential_cor_lateral]) to the
    cases' multipliers.

    An isotropic surface's lateral figures weigh a quarter: for a ball without spin across its path an
    isotropic rigid-ball bounce scales both horizontal components alike, so the model cannot tell
    ESTHER's along and lateral figures apart (they were fitted on launches whose lateral velocity was
    small). An orthotropic one (:data:`ORTHOTROPIC`) fits the lateral figure too, with full weight.
    """
    from scipy.optimize import least_squares

    cs = tuple(cases) if cases is not None else FIT_CONDITIONS[name]
    ortho = name in ORTHOTROPIC
    weights = np.array([1.0, 1.0 if ortho else 0.25, 1.0])

    def surf(p: np.ndarray) -> Surface:
        return Surface(name, float(p[0]), float(p[1]), float(p[2]), float(p[3]) if ortho else None)

    def res(p: np.ndarray) -> np.ndarray:
        return (fit_residuals(surf(p), cs) * weights).ravel()

    # Starting points on both sides of the grip/slide boundary; keep the best.
    best = None
    for mu0 in (0.3, 0.6, 1.0):
        for et0 in (0.1, 0.5, 0.9):
            x0 = [0.72, mu0, et0] + ([et0] if ortho else [])
            lo, hi = [0.3, 0.0, 0.0] + ([0.0] if ortho else []), [0.99, 2.0, 1.0] + ([1.0] if ortho else [])
            r = least_squares(res, np.array(x0), bounds=(lo, hi))
            if best is None or r.cost < best.cost:
                best = r
    assert best is not None
    p = np.round(best.x, 4)
    return surf(p)


# ---------------------------------------------------------------------------------------------
# Net and walls


@dataclass(frozen=True)
class Net:
    """The net as a vertical sheet in the plane x = ``x_m`` hanging from a sagging cord (tape).

    The cord's height is ``centre_height_m`` at y = 0 and ``post_height_m`` at the posts, a parabola
    between (the centre strap holds it down). A ball touching the cord is deflected; a ball touching
    the sheet below it stops in the net.
    """

    x_m: float = court.NET_X_M
    centre_height_m: float = court.NET_HEIGHT_CENTRE_M
    post_height_m: float = court.NET_HEIGHT_POST_M
    post_y_m: float = court.NET_POST_Y_M
    # A tape hit: the cord is stiff but the ball loses most of its normal speed (net cords "die").
    tape_cor: float = 0.25
    tape_friction_keep: float = 0.8  # share of the tangential velocity kept

    def height(self, y: float) -> float:
        u = min(abs(y) / self.post_y_m, 1.0)
        return self.centre_height_m + (self.post_height_m - self.centre_height_m) * u * u

    def clearance(self, x: float, y: float, z: float) -> float:
        """Distance from a point to the net (sheet plus cord), m; +inf beyond the posts."""
        if abs(y) > self.post_y_m:
            return math.inf
        dx = x - self.x_m
        dz = z - self.height(y)
        if dz <= 0.0:
            return abs(dx)
        return math.hypot(dx, dz)

    def touches_sheet(self, y: float, z: float) -> bool:
        return z <= self.height(y)

    def tape_deflect(self, position: Sequence[float], velocity: Sequence[float]) -> Vec:
        """Velocity after touching the cord: normal part reversed with ``tape_cor``, tangential damped."""
        x, y, z = (float(p) for p in position)
        n = np.array([x - self.x_m, 0.0, z - self.height(y)])
        n /= max(float(np.linalg.norm(n)), 1e-12)
        v = np.asarray(velocity, dtype=float)
        vn = float(v @ n)
        vt = v - vn * n
        out = self.tape_friction_keep * vt + (-self.tape_cor * vn if vn < 0.0 else vn) * n
        return (float(out[0]), float(out[1]), float(out[2]))


@dataclass(frozen=True)
class Wall:
    """A plane ``normal . p = offset`` with ``normal`` pointing into the hall; it absorbs the ball."""

    name: str
    normal: Vec
    offset: float

    def distance(self, p: Sequence[float] | np.ndarray) -> float:
        return self.normal[0] * p[0] + self.normal[1] * p[1] + self.normal[2] * p[2] - self.offset


def box_walls(x_min: float, x_max: float, y_min: float, y_max: float, ceiling: float | None) -> tuple[Wall, ...]:
    walls = [
        Wall("back", (1.0, 0.0, 0.0), x_min),
        Wall("far", (-1.0, 0.0, 0.0), -x_max),
        Wall("right", (0.0, 1.0, 0.0), y_min),
        Wall("left", (0.0, -1.0, 0.0), -y_max),
    ]
    if ceiling is not None:
        walls.append(Wall("ceiling", (0.0, 0.0, -1.0), -ceiling))
    return tuple(walls)


@dataclass(frozen=True)
class Hall:
    """Where the ball flies: the ground's surface, the net (if any) and the absorbing walls."""

    name: str
    surface: Surface
    net: Net | None
    walls: tuple[Wall, ...] = field(default=())


def court_hall(surf: Surface = INDOOR_HARD) -> Hall:
    """An indoor court: ITF run-back 6.40 m behind each baseline, 3.66 m beside the doubles lines."""
    half = court.DOUBLES_HALF_WIDTH_M + 3.66
    return Hall("court", surf, Net(),
                box_walls(-6.40, court.COURT_LENGTH_M + 6.40, -half, half, ceiling=12.0))


def lab_hall(surf: Surface = LAB_FLOOR, feeder_x_m: float = 7.5) -> Hall:
    """The paper's 11 m x 4.57 m lab, no net; 1 m of room behind the feeder, a 4 m ceiling."""
    return Hall("lab", surf, None,
                box_walls(feeder_x_m + 1.0 - 11.0, feeder_x_m + 1.0, -4.57 / 2, 4.57 / 2, ceiling=4.0))
