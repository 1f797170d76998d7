"""The chair's sensors: motor encoders, the IMU and a Velodyne Puck-like LiDAR, over the plant.

- Encoders: 8192 counts per motor revolution (after the gearbox's input, so 20 x 8192 per wheel
  turn), cumulative, quantised by the quadrature count (floor), sampled at 250 Hz.
- IMU (the ZED2's, at the base link, axes x forward, y left, z up), 400 Hz: angular rate and
  specific force (+g on z at rest) with white noise given by its density, and biases that start
  at a random turn-on value and random-walk.
- LiDAR: 16 rings over -15..+15 deg, 360 deg at ``columns`` azimuths per revolution, 20 Hz, range
  noise, beams lost on netting with the surface's hit probability. Rays are cast from the sensor's
  pose at each column's firing time (the chair moves during a revolution, as on the real sensor),
  against the hall map (:class:`HallMap`, a YAML file in ``maps/``) and the floor. Points are in
  the sensor frame at firing time, in firing order: the sensor turns counter-clockwise from its +x
  axis, so a point's time is ``stamp + duration_s * (atan2(y, x) mod 2 pi) / (2 pi)``.

:class:`ChairWithSensors` steps a plant to each sample's exact time and returns the messages due.
"""

from __future__ import annotations

import base64
import math
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from esther_shared.config import ConfigError, read_mapping
from esther_shared.court import GRAVITY_MPS2
from esther_shared.robot import CHAIR
from esther_shared.schemas import EncoderSample, ImuSample, LidarScan, Message
from esther_sim.chair import ChairPlant

F64 = NDArray[np.float64]
Vec2 = tuple[float, float]

# ---------------------------------------------------------------------------------------------
# The hall map


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)


class Panel(_Strict):
    name: str
    kind: str
    a: Vec2
    b: Vec2
    bottom_m: Vec2 = (0.0, 0.0)
    top_m: Vec2
    hit_probability: float = Field(default=1.0, ge=0.0, le=1.0)


class Cylinder(_Strict):
    name: str
    kind: str
    centre: Vec2
    radius_m: float = Field(gt=0.0)
    bottom_m: float = 0.0
    top_m: float


class Box(_Strict):
    name: str
    kind: str
    min: tuple[float, float, float]
    max: tuple[float, float, float]


class HallMap(_Strict):
    """A hall's static surfaces (format documented in maps/indoor-court.yaml)."""

    format: Literal["esther-hall-map"]
    version: Literal[1]
    name: str
    floor_z_m: float = 0.0
    panels: tuple[Panel, ...] = ()
    cylinders: tuple[Cylinder, ...] = ()
    boxes: tuple[Box, ...] = ()


def map_path(name: str = "indoor-court") -> Path:
    """The packaged map of that name (maps/NAME.yaml)."""
    return Path(str(resources.files("esther_sim.maps").joinpath(f"{name}.yaml")))


def load_map(name_or_path: str | Path = "indoor-court") -> HallMap:
    """A packaged map by name, or a map file by path; ConfigError naming the file and field."""
    path = Path(name_or_path)
    if path.suffix not in (".yaml", ".yml", ".json"):
        path = map_path(str(name_or_path))
    data = read_mapping(path)
    try:
        return HallMap.model_validate(data)
    except ValidationError as exc:
        err = exc.errors(include_url=False)[0]
        loc = ".".join(str(p) for p in err.get("loc", ())) or "<map>"
        raise ConfigError(str(path), loc, err.get("msg", "invalid")) from None


# ---------------------------------------------------------------------------------------------
# Encoders


@dataclass(frozen=True)
class EncoderParams:
    counts_per_rev: int = CHAIR.encoder_cpr  # at the motor
    rate_hz: float = CHAIR.encoder_rate_hz


def encoder_sample(t: float, motor_turns: tuple[float, float], params: EncoderParams | None = None) -> EncoderSample:
    p = params or EncoderParams()
    if not (math.isfinite(t) and math.isfinite(motor_turns[0]) and math.isfinite(motor_turns[1])):
        raise ValueError(f"encoder sample of non-finite input at t={t}: {motor_turns}")
    # Checked above: built without pydantic's re-validation (a third of the sensors' cost).
    return EncoderSample.model_construct(stamp=float(t), left_counts=math.floor(motor_turns[0] * p.counts_per_rev),
                                         right_counts=math.floor(motor_turns[1] * p.counts_per_rev))


# ---------------------------------------------------------------------------------------------
# IMU


@dataclass(frozen=True)
class ImuParams:
    rate_hz: float = CHAIR.imu_rate_hz
    # A BMI085-class MEMS IMU (the ZED2's): datasheet noise densities, bias instabilities.
    gyro_noise_density_rad_s_sqrt_hz: float = 2.4e-4  # 0.014 deg/s/sqrt(Hz)
    accel_noise_density_mps2_sqrt_hz: float = 1.7e-3  # 175 ug/sqrt(Hz)
    gyro_bias_walk_rad_s2_sqrt_hz: float = 2.0e-5
    accel_bias_walk_mps3_sqrt_hz: float = 3.0e-4
    gyro_turn_on_bias_rad_s: float = 0.005  # ~0.3 deg/s
    accel_turn_on_bias_mps2: float = 0.05
    gravity_mps2: float = GRAVITY_MPS2


class ImuModel:
    def __init__(self, params: ImuParams | None = None, rng: np.random.Generator | None = None) -> None:
        self.params = p = params or ImuParams()
        self._rng = rng if rng is not None else np.random.default_rng(1)
        self._current_bias = (list(self._rng.normal(0.0, p.gyro_turn_on_bias_rad_s, 3))
                              + list(self._rng.normal(0.0, p.accel_turn_on_bias_mps2, 3)))
        sq = math.sqrt(p.rate_hz)
        self._sigma = np.array([p.gyro_noise_density_rad_s_sqrt_hz * sq] * 3
                               + [p.accel_noise_density_mps2_sqrt_hz * sq] * 3)
        isq = 1.0 / sq
        self._walk = np.array([p.gyro_bias_walk_rad_s2_sqrt_hz * isq] * 3 + [p.accel_bias_walk_mps3_sqrt_hz * isq] * 3)
        self._noise: list[list[float]] = []
        self._bias: list[list[float]] = []
        self._i = 0

    @property
    def gyro_bias(self) -> F64:
        """Current gyro bias, rad/s (the truth a filter would estimate)."""
        return np.array(self._current_bias[:3])

    @property
    def accel_bias(self) -> F64:
        return np.array(self._current_bias[3:])

    def _draw(self) -> tuple[list[float], list[float]]:
        """This sample's (noise, bias) as lists of (gyro xyz, accel xyz); biases walk in blocks."""
        if self._i >= len(self._noise):
            n = 512
            r = self._rng.standard_normal((n, 12))
            noise = r[:, :6] * self._sigma
            bias = np.asarray(self._current_bias) + np.cumsum(r[:, 6:] * self._walk, axis=0)
            self._noise, self._bias, self._i = noise.tolist(), bias.tolist(), 0
        i = self._i
        self._i += 1
        return self._noise[i], self._bias[i]

    def sample(self, t: float, omega: float, accel_body: tuple[float, float]) -> ImuSample:
        """One sample of a chair moving in the plane: yaw rate and (forward, left) acceleration."""
        n, b = self._draw()
        self._current_bias = b
        gyro = (n[0] + b[0], n[1] + b[1], n[2] + b[2] + omega)
        accel = (n[3] + b[3] + accel_body[0], n[4] + b[4] + accel_body[1], n[5] + b[5] + self.params.gravity_mps2)
        if not all(map(math.isfinite, (t, *gyro, *accel))):
            raise ValueError(f"IMU sample of non-finite input at t={t}: omega={omega}, accel={accel_body}")
        # Checked above: built without pydantic's re-validation (a third of the sensors' cost).
        return ImuSample.model_construct(stamp=float(t), gyro=gyro, accel=accel)


# ---------------------------------------------------------------------------------------------
# LiDAR


@dataclass(frozen=True)
class LidarParams:
    rate_hz: float = CHAIR.lidar_rate_hz
    rings: int = 16
    elevation_min_deg: float = -15.0
    elevation_max_deg: float = 15.0
    columns: int = 450  # 0.8 deg: a Puck at 20 Hz fires ~900 a turn; half keeps a scan cheap
    range_noise_m: float = 0.03  # Puck: +-3 cm typical accuracy
    min_range_m: float = 0.5  # closer returns (the robot itself) are blanked
    max_range_m: float = 100.0
    # On the chair (base link): on a mast behind the arm, above the WAM's shoulder so it sees over it.
    mount_xyz_m: tuple[float, float, float] = (-0.35, 0.0, 1.35)
    mount_yaw_rad: float = 0.0


def pack_points(points: ArrayLike, stamp: float, duration_s: float) -> LidarScan:
    pts = np.ascontiguousarray(np.asarray(points, dtype="<f4").reshape(-1, 3))
    return LidarScan(stamp=stamp, duration_s=duration_s, count=len(pts),
                     points_b64=base64.b64encode(pts.tobytes()).decode("ascii"))


def unpack_points(scan: LidarScan) -> NDArray[np.float32]:
    """(count, 3) float32 points of a scan; ValueError if the payload does not hold ``count`` points."""
    raw = base64.b64decode(scan.points_b64, validate=True)
    if len(raw) != 12 * scan.count:
        raise ValueError(f"LidarScan holds {len(raw)} bytes, {12 * scan.count} expected for {scan.count} points")
    return np.frombuffer(raw, dtype="<f4").reshape(-1, 3)


def _min_into(best: F64, rows: NDArray[np.intp], values: F64) -> None:
    """best[rows[i]] = min(best[rows[i]], values[i]) for rows sorted ascending (np.nonzero's order)."""
    if len(rows) == 0:
        return
    starts = np.flatnonzero(np.concatenate(([True], rows[1:] != rows[:-1])))
    r = rows[starts]
    best[r] = np.minimum(best[r], np.minimum.reduceat(values, starts, axis=0))


# Beams that may pass a porous surface (a net, a fence): column, horizontal distance, geometric hit
# per ring, probability of a return.
_Porous = tuple[NDArray[np.intp], F64, NDArray[np.bool_], F64]


class LidarModel:
    """Casts a revolution's beams against a :class:`HallMap`."""

    def __init__(self, hall: HallMap, params: LidarParams | None = None,
                 rng: np.random.Generator | None = None) -> None:
        self.params = p = params or LidarParams()
        self.hall = hall
        self._rng = rng if rng is not None else np.random.default_rng(2)
        el = np.radians(np.linspace(p.elevation_min_deg, p.elevation_max_deg, p.rings))
        az = 2.0 * np.pi * np.arange(p.columns) / p.columns
        # (columns, rings): column-major firing order
        self._cos_el = np.broadcast_to(np.cos(el), (p.columns, p.rings)).reshape(-1)
        self._sin_el = np.broadcast_to(np.sin(el), (p.columns, p.rings)).reshape(-1)
        self._az = np.repeat(az, p.rings)
        self._col_az = az
        self._col_frac = np.arange(p.columns) / p.columns
        self._tan_el = np.tan(el)
        self._cos_el_ring = np.cos(el)
        # unit beam directions in the sensor frame, (columns x rings, 3), firing order
        self.directions = np.column_stack((self._cos_el * np.cos(self._az), self._cos_el * np.sin(self._az),
                                           self._sin_el))
        self._directions32 = self.directions.astype(np.float32)
        pa = np.array([q.a for q in hall.panels], dtype=float).reshape(-1, 2)
        pb = np.array([q.b for q in hall.panels], dtype=float).reshape(-1, 2)
        self._pa, self._pe = pa, pb - pa
        self._pbot = np.array([q.bottom_m for q in hall.panels], dtype=float).reshape(-1, 2)
        self._ptop = np.array([q.top_m for q in hall.panels], dtype=float).reshape(-1, 2)
        self._pprob = np.array([q.hit_probability for q in hall.panels], dtype=float)
        self._cc = np.array([c.centre for c in hall.cylinders], dtype=float).reshape(-1, 2)
        self._cr = np.array([c.radius_m for c in hall.cylinders], dtype=float)
        self._cz = np.array([(c.bottom_m, c.top_m) for c in hall.cylinders], dtype=float).reshape(-1, 2)
        self._bmin = np.array([b.min for b in hall.boxes], dtype=float).reshape(-1, 3)
        self._bmax = np.array([b.max for b in hall.boxes], dtype=float).reshape(-1, 3)
        self._cache: tuple[tuple[bytes, bytes], F64, _Porous] | None = None

    @property
    def period_s(self) -> float:
        return 1.0 / self.params.rate_hz

    def ranges(self, origins: F64, headings: F64) -> F64:
        """True ranges (columns, rings) of the beams (inf: no return) fired from each column's world
        origin (columns, 3) at its world heading (columns,).

        Every surface is vertical or horizontal and a column's rings share their origin, so the
        intersections are found in the plane once per column (horizontal distance t) and each
        ring only checks the height it reaches there, oz + t tan(elevation). A chair standing
        still fires from the same origins every revolution: the geometry is kept from the last one
        and only the porous surfaces' returns (nets, fences) are drawn again.
        """
        p = self.params
        key = (origins.tobytes(), headings.tobytes())
        if self._cache is not None and self._cache[0] == key:
            solid, porous = self._cache[1], self._cache[2]
        else:
            solid, porous = self._geometry(origins, headings)
            self._cache = (key, solid, porous)
        best = solid.copy()
        ci, t, ok, prob = porous
        if len(ci):
            hit = ok & (self._rng.random((len(ci), p.rings)) < prob[:, None])
            _min_into(best, ci, np.where(hit, t[:, None], np.inf))
        r = best / self._cos_el_ring[None, :]
        r[r > p.max_range_m] = np.inf
        return r

    def _geometry(self, origins: F64, headings: F64) -> tuple[F64, _Porous]:
        """(horizontal distance of the nearest solid return per beam, porous candidates: column,
        distance, geometric hit per ring, hit probability)."""
        p = self.params
        cols = len(headings)
        tan = self._tan_el
        hx, hy = np.cos(headings)[:, None], np.sin(headings)[:, None]
        ox, oy, oz = origins[:, 0:1], origins[:, 1:2], origins[:, 2]
        lo = p.min_range_m * self._cos_el_ring  # the blanking range as a horizontal distance, per ring
        best = np.full((cols, p.rings), np.inf)
        porous_out: _Porous = (
            np.zeros(0, dtype=np.intp), np.zeros(0), np.zeros((0, p.rings), dtype=bool), np.zeros(0))

        # Vertical surfaces (panels, posts): candidates (column, horizontal distance t, bottom, top,
        # hit probability), then one pass over the rings: ring j hits if bottom <= oz + t tan_j <= top.
        cand: list[tuple[NDArray[np.intp], F64, F64, F64, F64]] = []
        if len(self._pa):
            ex, ey = self._pe[:, 0], self._pe[:, 1]
            wx, wy = self._pa[:, 0] - ox, self._pa[:, 1] - oy  # (cols, P)
            den = hx * ey - hy * ex
            den = np.where(np.abs(den) < 1e-12, 1e-12, den)  # parallel: the hit lands far out of range
            t = (wx * ey - wy * ex) / den
            s = (wx * hy - wy * hx) / den
            ci, k = np.nonzero((t > 0.0) & (s >= 0.0) & (s <= 1.0))
            sk = s[ci, k]
            cand.append((ci, t[ci, k], self._pbot[k, 0] + sk * (self._pbot[k, 1] - self._pbot[k, 0]),
                         self._ptop[k, 0] + sk * (self._ptop[k, 1] - self._ptop[k, 0]), self._pprob[k]))
        if len(self._cc):
            fx, fy = ox - self._cc[:, 0], oy - self._cc[:, 1]
            b = fx * hx + fy * hy
            disc = b * b - (fx * fx + fy * fy - self._cr * self._cr)
            t = -b - np.sqrt(np.maximum(disc, 0.0))
            ci, k = np.nonzero((disc >= 0.0) & (t > 0.0))
            cand.append((ci, t[ci, k], self._cz[k, 0], self._cz[k, 1], np.ones(len(k))))
        if cand:
            ci, t, bottom, top, prob = (np.concatenate(parts) for parts in zip(*cand, strict=True))
            order = np.argsort(ci, kind="stable")
            ci, t, bottom, top, prob = ci[order], t[order], bottom[order], top[order], prob[order]
            zo = oz[ci]
            inv = 1.0 / t
            # the ring's slope must lie between the surface's bottom and top as seen from the sensor
            lo_tan, hi_tan = ((bottom - zo) * inv)[:, None], ((top - zo) * inv)[:, None]
            ok = (tan[None, :] >= lo_tan) & (tan[None, :] <= hi_tan) & (t[:, None] > lo[None, :])
            porous = prob < 1.0
            solid = ~porous
            _min_into(best, ci[solid], np.where(ok[solid], t[solid, None], np.inf))
            porous_out = (ci[porous], t[porous], ok[porous], prob[porous])
        if len(self._bmin):
            sx = np.where(np.abs(hx) < 1e-12, 1e-12, hx)
            sy = np.where(np.abs(hy) < 1e-12, 1e-12, hy)
            ax1, ax2 = (self._bmin[:, 0] - ox) / sx, (self._bmax[:, 0] - ox) / sx
            ay1, ay2 = (self._bmin[:, 1] - oy) / sy, (self._bmax[:, 1] - oy) / sy
            t_in = np.maximum(np.minimum(ax1, ax2), np.minimum(ay1, ay2))
            t_out = np.minimum(np.maximum(ax1, ax2), np.maximum(ay1, ay2))
            ci, k = np.nonzero((t_in <= t_out) & (t_out > 0.0))
            st = np.where(np.abs(tan) < 1e-12, 1e-12, tan)[None, :]
            az1 = (self._bmin[k, 2][:, None] - oz[ci, None]) / st
            az2 = (self._bmax[k, 2][:, None] - oz[ci, None]) / st
            entry = np.maximum(t_in[ci, k][:, None], np.minimum(az1, az2))
            leave = np.minimum(t_out[ci, k][:, None], np.maximum(az1, az2))
            ok = (entry <= leave) & (entry > lo[None, :])
            _min_into(best, ci, np.where(ok, entry, np.inf))
        down = self._tan_el < -1e-12
        if down.any():
            tf = (self.hall.floor_z_m - origins[:, 2:3]) / np.where(down, self._tan_el, -1.0)[None, :]
            tf = np.where(down[None, :] & (tf > lo[None, :]), tf, np.inf)
            best = np.minimum(best, tf)
        return best, porous_out

    def scan(self, pose_start: tuple[float, float, float], pose_end: tuple[float, float, float],
             ) -> NDArray[np.float32]:
        """Points (sensor frame, firing order) of one revolution while the chair's (x, y, yaw) goes
        linearly from ``pose_start`` to ``pose_end``."""
        p = self.params
        x0, y0, yaw0 = pose_start
        x1, y1, yaw1 = pose_end
        f = self._col_frac
        dyaw = math.remainder(yaw1 - yaw0, 2.0 * math.pi)
        yaw = yaw0 + f * dyaw
        cx, cy = x0 + f * (x1 - x0), y0 + f * (y1 - y0)
        mx, my, mz = p.mount_xyz_m
        cyaw, syaw = np.cos(yaw), np.sin(yaw)
        origins = np.column_stack((cx + cyaw * mx - syaw * my, cy + syaw * mx + cyaw * my, np.full_like(f, mz)))
        r = self.ranges(origins, yaw + p.mount_yaw_rad + self._col_az).reshape(-1).astype(np.float32)
        hit = np.isfinite(r)
        measured = r[hit] + np.float32(p.range_noise_m) * self._rng.standard_normal(int(hit.sum()), dtype=np.float32)
        return self._directions32[hit] * measured[:, None]


# ---------------------------------------------------------------------------------------------
# The plant with its sensors


class ChairWithSensors:
    """Steps a :class:`ChairPlant` to each IMU and LiDAR sample's time; ``advance(t)`` returns the
    messages due in (previous t, t], in time order. Encoder samples in between are interpolated
    linearly from the wheel angles at the plant's stops (off by under a micrometre of travel at
    the wheel's 12 m/s^2 spin-up, far below one count). LiDAR scans are stamped at the start of
    their revolution and returned when it completes."""

    def __init__(self, plant: ChairPlant, rng: np.random.Generator, *, hall: HallMap | None = None,
                 encoder: EncoderParams | None = None, imu: ImuParams | None = None,
                 lidar: LidarParams | None = None, with_lidar: bool = True) -> None:
        self.plant = plant
        self.encoder_params = encoder or EncoderParams()
        self.imu = ImuModel(imu, np.random.default_rng(rng.integers(2**63)))
        self.lidar = (LidarModel(hall or load_map(), lidar, np.random.default_rng(rng.integers(2**63)))
                      if with_lidar else None)
        self._t0 = plant.state.t
        self._k = {"encoder": 1, "imu": 1, "lidar": 1}
        self._periods = {"encoder": 1.0 / self.encoder_params.rate_hz, "imu": 1.0 / self.imu.params.rate_hz,
                         "lidar": self.lidar.period_s if self.lidar is not None else math.inf}
        self._due = {name: self._t0 + period for name, period in self._periods.items()}
        s = plant.state
        self._lidar_start = (s.x, s.y, s.yaw)
        self._last = (s.t, plant.motor_turns())
        self.last_points: NDArray[np.float32] | None = None

    def _bump(self, name: str) -> None:
        self._k[name] += 1
        self._due[name] = self._t0 + self._k[name] * self._periods[name]

    def advance(self, t: float) -> list[Message]:
        out: list[Message] = []
        due = self._due
        eps = 1e-12
        plant = self.plant
        while True:
            stop = min(due["imu"], due["lidar"], t)
            plant.advance(stop)
            t_prev, turns_prev = self._last
            turns = plant.motor_turns()
            while due["encoder"] <= stop + eps:
                te = due["encoder"]
                f = (te - t_prev) / (stop - t_prev) if stop - t_prev > eps else 1.0
                interp = (turns_prev[0] + f * (turns[0] - turns_prev[0]),
                          turns_prev[1] + f * (turns[1] - turns_prev[1]))
                out.append(encoder_sample(te, interp, self.encoder_params))
                self._bump("encoder")
            self._last = (stop, turns)
            s = plant.state
            if due["imu"] <= stop + eps:
                out.append(self.imu.sample(due["imu"], s.omega, s.accel_body))
                self._bump("imu")
            if self.lidar is not None and due["lidar"] <= stop + eps:
                end = (s.x, s.y, s.yaw)
                pts = self.lidar.scan(self._lidar_start, end)
                self.last_points = pts
                period = self.lidar.period_s
                out.append(pack_points(pts, due["lidar"] - period, period))
                self._lidar_start = end
                self._bump("lidar")
            if stop >= t - eps:
                return out
