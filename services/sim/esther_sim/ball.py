"""Ball flight: gravity, quadratic drag, Magnus lift and slow spin decay, integrated with events.

Forces (per unit mass), with ``u = v - wind`` the air-relative velocity and ``k = rho A / (2 m)``:

- drag ``-k C_D |u| u``;
- lift ``k C_L |u|^2`` along ``omega x u`` with ``C_L = S / (1 + 2 S)``, ``S = r |omega| / |u|``;
- gravity; spin decays exponentially with time constant ``spin_decay_s`` (slow: seconds).

Integration: adaptive Dormand-Prince 5(4) with its 4th-order dense output, so the state is
available at any time of an integrated step. Contacts (ground, net, walls) and crossings of watched
planes ``x = const`` are root-found on the dense output at their true times; a step that contains a
contact ends there and the flight continues from the contact's outgoing state.

The world drives it with :meth:`BallFlight.advance` (events up to a time) and may interrupt it at any
time with :meth:`BallFlight.set_state` or :meth:`BallFlight.apply_impulse` (racket contact).
"""

from __future__ import annotations

import bisect
import enum
import itertools
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np
from scipy.optimize import brentq

from esther_shared import court
from esther_sim.bounce import Hall, bounce

Vec = tuple[float, float, float]
Floats = Sequence[float] | np.ndarray


@dataclass(frozen=True)
class BallParams:
    """One ball's physical properties (ITF ranges; drag from Cross & Lindsey 2014 free flight)."""

    mass_kg: float = court.BALL_MASS_KG
    radius_m: float = court.BALL_RADIUS_M
    drag_coefficient: float = 0.507
    lift_scale: float = 1.0  # multiplies C_L = S / (1 + 2S)
    inertia_factor: float = 0.55  # I = alpha m r^2: a thick rubber shell (Cross)
    spin_decay_s: float = 5.0

    @classmethod
    def sample(cls, rng: np.random.Generator) -> BallParams:
        """A ball off the shelf: mass 56.0-59.4 g, diameter 6.541-6.858 cm, C_D 0.507 +- 0.024."""
        return cls(
            mass_kg=float(rng.uniform(0.0560, 0.0594)),
            radius_m=float(rng.uniform(0.06541, 0.06858)) / 2.0,
            drag_coefficient=float(np.clip(rng.normal(0.507, 0.024), 0.43, 0.59)),
            lift_scale=float(np.clip(rng.normal(1.0, 0.08), 0.75, 1.25)),
        )

    @property
    def area_m2(self) -> float:
        return math.pi * self.radius_m**2


@dataclass(frozen=True)
class Air:
    # Sea-level standard air (REFERENCE: 1.21-1.225 kg/m^3).
    density_kg_m3: float = 1.225
    wind_mps: Vec = (0.0, 0.0, 0.0)
    gravity_mps2: float = court.GRAVITY_MPS2


class FlightEventKind(enum.StrEnum):
    BOUNCE = "bounce"  # the ground
    TAPE = "tape"  # the net's cord: deflected, flight goes on
    NET = "net"  # into the net: the ball stops there
    WALL = "wall"  # a wall or the ceiling absorbs the ball
    SETTLE = "settle"  # bounces too small to matter: the ball is at rest
    CROSS_X = "cross_x"  # crossed a watched plane x = plane_x
    TIMEOUT = "timeout"  # the flight lasted longer than max_flight_s


@dataclass(frozen=True)
class FlightEvent:
    kind: FlightEventKind
    t: float
    position: Vec
    velocity_in: Vec
    velocity_out: Vec
    spin_in: Vec
    spin_out: Vec
    plane_x: float | None = None
    detail: str = ""


@dataclass(frozen=True, slots=True)
class BallSnapshot:
    t: float
    position: Vec
    velocity: Vec
    spin: Vec
    in_play: bool


# Dormand-Prince 5(4) tableau and its dense output (Shampine's c6 choice), as in Hairer & Wanner.
_A21 = 1 / 5
_A31, _A32 = 3 / 40, 9 / 40
_A41, _A42, _A43 = 44 / 45, -56 / 15, 32 / 9
_A51, _A52, _A53, _A54 = 19372 / 6561, -25360 / 2187, 64448 / 6561, -212 / 729
_A61, _A62, _A63, _A64, _A65 = 9017 / 3168, -355 / 33, 46732 / 5247, 49 / 176, -5103 / 18656
_B1, _B3, _B4, _B5, _B6 = 35 / 384, 500 / 1113, 125 / 192, -2187 / 6784, 11 / 84  # _B2 = 0
_E1, _E3, _E4, _E5, _E6, _E7 = -71 / 57600, 71 / 16695, -71 / 1920, 17253 / 339200, -22 / 525, 1 / 40
_P = np.array([
    [1.0, -8048581381 / 2820520608, 8663915743 / 2820520608, -12715105075 / 11282082432],
    [0.0, 0.0, 0.0, 0.0],
    [0.0, 131558114200 / 32700410799, -68118460800 / 10900136933, 87487479700 / 32700410799],
    [0.0, -1754552775 / 470086768, 14199869525 / 1410260304, -10690763975 / 1880347072],
    [0.0, 127303824393 / 49829197408, -318862633887 / 49829197408, 701980252875 / 199316789632],
    [0.0, -282668133 / 205662961, 2019193451 / 616988883, -1453857185 / 822651844],
    [0.0, 40617522 / 29380423, -110615467 / 29380423, 69997945 / 29380423],
])


@dataclass
class _Segment:
    """One integrated step: y(t0 + s) = y0 + h Q [th, th^2, th^3, th^4], th = s / h, for t0 <= t <= t1."""

    t0: float
    h: float
    y0: np.ndarray
    Q: np.ndarray  # 9 x 4
    t1: float
    rows: list[tuple[float, float, float, float, float]] = field(default_factory=list)

    def __post_init__(self) -> None:
        hq = (self.h * self.Q).tolist()
        self.rows = [(y, *q) for y, q in zip(self.y0.tolist(), hq, strict=True)]

    def at(self, t: float) -> np.ndarray:
        th = (t - self.t0) / self.h
        return self.y0 + self.h * (self.Q @ np.array([th, th * th, th**3, th**4]))

    def values(self, t: float) -> list[float]:
        """The state at ``t`` as 9 floats (plain Python: cheaper than numpy for one point)."""
        th = (t - self.t0) / self.h
        return [y + th * (a + th * (b + th * (c + th * d))) for y, a, b, c, d in self.rows]

    def comp(self, t: float, i: int) -> float:
        th = (t - self.t0) / self.h
        y, a, b, c, d = self.rows[i]
        return y + th * (a + th * (b + th * (c + th * d)))


def _vec(a: Floats) -> Vec:
    return (float(a[0]), float(a[1]), float(a[2]))


@dataclass
class FlightSettings:
    rtol: float = 1e-7
    atol: float = 1e-7  # m, m/s, rad/s: far below what any consumer resolves
    max_step_s: float = 0.1
    # Below this incoming vertical speed a bounce rises < 1.3 cm: the ball rolls to rest; we stop it.
    settle_speed_mps: float = 0.5
    max_flight_s: float = 30.0
    watch_planes_x: tuple[float, ...] = field(default=())


class BallFlight:
    """A ball's flight from an initial state, with its contacts, queryable at any integrated time."""

    def __init__(self, t: float, position: Floats, velocity: Floats, spin: Floats,
                 *, ball: BallParams | None = None, hall: Hall | None = None, air: Air | None = None,
                 settings: FlightSettings | None = None) -> None:
        self.ball = ball or BallParams()
        self.hall = hall
        self.air = air or Air()
        self.settings = settings or FlightSettings()
        k = self.air.density_kg_m3 * self.ball.area_m2 / (2.0 * self.ball.mass_kg)
        self._kd = k * self.ball.drag_coefficient
        self._kl = k * self.ball.lift_scale
        self._r = self.ball.radius_m
        self._g = self.air.gravity_mps2
        self._wind = self.air.wind_mps
        self._decay = 1.0 / self.ball.spin_decay_s if self.ball.spin_decay_s > 0 else 0.0
        self.nfev = 0
        self.steps = 0
        self._t_begin = float(t)
        self._segs: list[_Segment] = []
        self._t0s: list[float] = []
        self._pending: list[FlightEvent] = []
        self._h = 0.01
        self._t = float(t)
        self._y = np.zeros(9)
        self._dead_at: float | None = None
        self._dead_state: np.ndarray | None = None
        self._tape_hits = 0
        self._last_seg = 0
        self._fsal: list[float] | None = None  # f at the current state, from the last step
        self.set_state(t, position, velocity, spin)

    # --- public API

    @property
    def t_start(self) -> float:
        return self._t_begin

    @property
    def t_integrated(self) -> float:
        """The flight is known (dense output, events found) up to this time."""
        return self._t

    @property
    def in_play(self) -> bool:
        return self._dead_at is None

    def set_state(self, t: float, position: Floats, velocity: Floats, spin: Floats) -> None:
        """Continue the flight from a new state at ``t`` (racket contact); forget what came after ``t``."""
        if t < self._t_begin:
            raise ValueError(f"cannot set the state at {t} before the flight's start {self._t_begin}")
        if t > self._t:
            self._extend(t)  # the flight up to t stays queryable
        keep = bisect.bisect_left(self._t0s, t)
        del self._segs[keep:]
        del self._t0s[keep:]
        if self._segs:
            self._segs[-1].t1 = min(self._segs[-1].t1, t)
        self._pending = [e for e in self._pending if e.t <= t]
        self._t = float(t)
        self._y = np.array([*position, *velocity, *spin], dtype=float)
        if not np.all(np.isfinite(self._y)):
            raise ValueError("ball state must be finite")
        self._y[2] = max(self._y[2], self.ball.radius_m)  # never inside the floor
        self._dead_at = None
        self._dead_state = None
        self._tape_hits = 0
        self._fsal = None

    def apply_impulse(self, t: float, delta_velocity: Floats, delta_spin: Floats = (0.0, 0.0, 0.0)) -> None:
        s = self.state(t)
        self.set_state(t, s.position, np.add(s.velocity, delta_velocity), np.add(s.spin, delta_spin))

    def advance(self, t_target: float) -> list[FlightEvent]:
        """Integrate up to ``t_target`` at least; return the events at times <= ``t_target`` not yet returned."""
        if t_target > self._t:
            self._extend(t_target)
        if not self._pending or self._pending[0].t > t_target:
            return []
        out = [e for e in self._pending if e.t <= t_target]
        self._pending = [e for e in self._pending if e.t > t_target]
        return out

    def state(self, t: float) -> BallSnapshot:
        """The ball at ``t`` (integrating on if needed, without consuming events)."""
        if t < self._t_begin:
            raise ValueError(f"time {t} is before the flight's start {self._t_begin}")
        if t > self._t:
            self._extend(t)
        if self._dead_at is not None and t >= self._dead_at:
            assert self._dead_state is not None
            p = self._dead_state
            return BallSnapshot(t, (float(p[0]), float(p[1]), float(p[2])), (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), False)
        segs = self._segs
        if not segs or t >= segs[-1].t1:
            y = self._y.tolist()
        else:
            i = self._last_seg
            if not (i < len(segs) and segs[i].t0 <= t < segs[i].t1):
                i = max(bisect.bisect_right(self._t0s, t) - 1, 0)
                self._last_seg = i
            y = segs[i].values(t)
        return BallSnapshot(t, (y[0], y[1], y[2]), (y[3], y[4], y[5]), (y[6], y[7], y[8]), True)

    def run(self, t_end: float) -> list[FlightEvent]:
        """All events up to ``t_end`` (convenience for benchmarks and tests)."""
        return self.advance(t_end)

    # --- internals

    def _f(self, y: list[float]) -> list[float]:
        """d/dt of (position, velocity, spin), plain floats (numpy costs more than it saves on 9 numbers)."""
        self.nfev += 1
        _, _, _, vx, vy, vz, wx, wy, wz = y
        ux, uy, uz = vx - self._wind[0], vy - self._wind[1], vz - self._wind[2]
        u = math.sqrt(ux * ux + uy * uy + uz * uz)
        d = self._kd * u
        ax, ay, az = -d * ux, -d * uy, -d * uz - self._g
        cx, cy, cz = wy * uz - wz * uy, wz * ux - wx * uz, wx * uy - wy * ux
        cn = math.sqrt(cx * cx + cy * cy + cz * cz)
        if cn > 1e-12:
            rw = self._r * math.sqrt(wx * wx + wy * wy + wz * wz)
            # k C_L |u|^2 with C_L = S/(1+2S), S = r w/u  ->  k r w u^2 / (u + 2 r w)
            f = self._kl * rw * u * u / (u + 2.0 * rw) / cn
            ax, ay, az = ax + f * cx, ay + f * cy, az + f * cz
        dk = -self._decay
        return [vx, vy, vz, ax, ay, az, dk * wx, dk * wy, dk * wz]

    def _step(self) -> _Segment:
        """One accepted Dormand-Prince step from (self._t, self._y); first-same-as-last reuses f(y1)."""
        s = self.settings
        y0 = self._y.tolist()
        k1 = self._fsal if self._fsal is not None else self._f(y0)
        f = self._f
        while True:
            h = min(self._h, s.max_step_s)
            k2 = f([y + h * (_A21 * a) for y, a in zip(y0, k1, strict=True)])
            k3 = f([y + h * (_A31 * a + _A32 * b) for y, a, b in zip(y0, k1, k2, strict=True)])
            k4 = f([y + h * (_A41 * a + _A42 * b + _A43 * c) for y, a, b, c in zip(y0, k1, k2, k3, strict=True)])
            k5 = f([y + h * (_A51 * a + _A52 * b + _A53 * c + _A54 * d)
                    for y, a, b, c, d in zip(y0, k1, k2, k3, k4, strict=True)])
            k6 = f([y + h * (_A61 * a + _A62 * b + _A63 * c + _A64 * d + _A65 * e)
                    for y, a, b, c, d, e in zip(y0, k1, k2, k3, k4, k5, strict=True)])
            y1 = [y + h * (_B1 * a + _B3 * c + _B4 * d + _B5 * e + _B6 * g)
                  for y, a, c, d, e, g in zip(y0, k1, k3, k4, k5, k6, strict=True)]
            k7 = f(y1)
            en2 = 0.0
            for ya, yb, a, c, d, e, g, q in zip(y0, y1, k1, k3, k4, k5, k6, k7, strict=True):
                err = h * (_E1 * a + _E3 * c + _E4 * d + _E5 * e + _E6 * g + _E7 * q)
                sc = s.atol + s.rtol * max(abs(ya), abs(yb))
                en2 += (err / sc) ** 2
            en = math.sqrt(en2 / 9.0)
            if en <= 1.0:
                self._h = h * (10.0 if en == 0.0 else min(10.0, 0.9 * en ** -0.2))
                self.steps += 1
                self._fsal = k7
                K = np.array([k1, k2, k3, k4, k5, k6, k7])
                return _Segment(self._t, h, np.array(y0), K.T @ _P, self._t + h)
            self._h = h * max(0.2, 0.9 * en ** -0.2)

    def _extend(self, t_target: float) -> None:
        while self._dead_at is None and self._t < t_target:
            if self._t - self._t_begin >= self.settings.max_flight_s:
                self._die(self._t, FlightEventKind.TIMEOUT, "max_flight_s")
                break
            seg = self._step()
            n = len(self._pending)
            self._handle(seg)
            if len(self._pending) > n + 1:  # several events in one step: keep them in time order
                self._pending.sort(key=lambda e: e.t)

    def _push(self, seg: _Segment) -> None:
        self._segs.append(seg)
        self._t0s.append(seg.t0)

    def _die(self, t: float, kind: FlightEventKind, detail: str, y: np.ndarray | None = None) -> None:
        yy = self._y if y is None else y
        self._dead_at = t
        self._dead_state = yy.copy()
        self._t = t
        self._y = np.concatenate([yy[:3], np.zeros(6)])
        zero = (0.0, 0.0, 0.0)
        self._pending.append(FlightEvent(kind, t, _vec(yy[:3]), _vec(yy[3:6]), zero, _vec(yy[6:9]), zero,
                                         detail=detail))

    @staticmethod
    def _root(g: Callable[[float], float], a: float, b: float) -> float:
        """The root of ``g`` in [a, b] (g(a) > 0 >= g(b) or the reverse), to 1e-13 s."""
        return float(brentq(g, a, b, xtol=1e-13, rtol=4 * np.finfo(float).eps))

    def _handle(self, seg: _Segment) -> None:
        """Find the first contact in ``seg``, cut the step there and apply it; record plane crossings."""
        r = self._r
        t0, t1 = seg.t0, seg.t1
        y1 = seg.at(t1)
        best_t = math.inf
        best_kind: str | None = None
        best_info: object = None
        eps = 1e-12

        # Ground: z - r from + to - while falling.
        if y1[2] - r < 0.0 and seg.y0[2] - r > -1e-9:
            def gz(t: float) -> float:
                return seg.comp(t, 2) - r
            a = t0 if gz(t0) > 0.0 else t0 + eps
            if gz(a) > 0.0:
                best_t, best_kind = self._root(gz, a, t1), "ground"
            elif seg.y0[5] < 0.0:
                best_t, best_kind = t0, "ground"

        # Walls.
        if self.hall is not None:
            for w in self.hall.walls:
                d1 = w.distance(y1[:3]) - r
                if d1 < 0.0:
                    def gw(t: float, w: object = w) -> float:
                        return w.distance(seg.at(t)[:3]) - r  # type: ignore[attr-defined]
                    tw = self._root(gw, t0, t1) if gw(t0) > 0.0 else t0
                    if tw < best_t:
                        best_t, best_kind, best_info = tw, "wall", w

        # Net: sample the ball's clearance to the net (sheet and cord) where the step comes near it, at
        # most a ball radius of x apart and at the instant the centre crosses the net's plane (where a
        # ball going through the sheet has clearance 0, and a grazing one its smallest clearance).
        net = self.hall.net if self.hall is not None else None
        if net is not None:
            x0, xe = float(seg.y0[0]), float(y1[0])
            near = r + 0.05
            if min(x0, xe) - near <= net.x_m <= max(x0, xe) + near:
                def gn(t: float) -> float:
                    p = seg.at(t)
                    return net.clearance(p[0], p[1], p[2]) - r
                n = min(400, max(8, math.ceil(abs(xe - x0) / r) + 1))
                ts = [t0 + (t1 - t0) * i / n for i in range(n + 1)]
                if (x0 - net.x_m) * (xe - net.x_m) < 0.0:
                    ts = sorted([*ts, self._root(lambda t: seg.comp(t, 0) - net.x_m, t0, t1)])
                prev = gn(ts[0])
                for ta, tb in itertools.pairwise(ts):
                    cur = gn(tb)
                    if prev > 0.0 >= cur:
                        tn = self._root(gn, ta, tb) if cur < 0.0 else tb
                        if tn < best_t:
                            best_t, best_kind = tn, "net"
                        break
                    prev = cur

        t_cut = min(best_t, t1)
        # Watched planes crossed before the cut.
        for px in self.settings.watch_planes_x:
            xa, xb = float(seg.y0[0]) - px, seg.comp(t_cut, 0) - px
            if (xa > 0.0 >= xb) or (xa < 0.0 <= xb):
                def gx(t: float, px: float = px) -> float:
                    return seg.comp(t, 0) - px
                tc = self._root(gx, t0, t_cut) if gx(t_cut) != 0.0 else t_cut
                yc = seg.at(tc)
                self._pending.append(FlightEvent(FlightEventKind.CROSS_X, tc, _vec(yc[:3]), _vec(yc[3:6]),
                                                 _vec(yc[3:6]), _vec(yc[6:9]), _vec(yc[6:9]), plane_x=px))
        if best_kind is None:
            self._push(seg)
            self._t, self._y = t1, y1
            return
        self._fsal = None  # the state changes at the contact
        seg.t1 = t_cut
        self._push(seg)
        yc = seg.at(t_cut)
        self._t = t_cut
        p_in, v_in, w_in = _vec(yc[:3]), _vec(yc[3:6]), _vec(yc[6:9])
        if best_kind == "ground":
            if -v_in[2] < self.settings.settle_speed_mps:
                yc[2] = r
                self._die(t_cut, FlightEventKind.SETTLE, self.hall.surface.name if self.hall else "ground", yc)
                return
            surf = self.hall.surface if self.hall is not None else None
            if surf is None:
                from esther_sim.bounce import INDOOR_HARD
                surf = INDOOR_HARD
            b = bounce(v_in, w_in, surf, r, self.ball.inertia_factor)
            yc[2] = r
            self._y = np.array([*yc[:3], *b.velocity, *b.spin])
            self._pending.append(FlightEvent(FlightEventKind.BOUNCE, t_cut, _vec(yc[:3]), v_in, b.velocity, w_in,
                                             b.spin, detail=f"{surf.name} {'grip' if b.gripped else 'slide'}"))
        elif best_kind == "wall":
            self._die(t_cut, FlightEventKind.WALL, best_info.name, yc)  # type: ignore[attr-defined]
        else:
            assert net is not None
            if net.touches_sheet(p_in[1], p_in[2]):
                self._die(t_cut, FlightEventKind.NET, "sheet", yc)
                return
            self._tape_hits += 1
            if self._tape_hits > 8:  # rolling along the cord: it ends in the net
                self._die(t_cut, FlightEventKind.NET, "cord", yc)
                return
            v_out = net.tape_deflect(p_in, v_in)
            self._y = np.array([*p_in, *v_out, *w_in])
            self._pending.append(FlightEvent(FlightEventKind.TAPE, t_cut, p_in, v_in, v_out, w_in, w_in,
                                             detail="cord"))

