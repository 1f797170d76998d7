"""The base driver's node: goals in, wheel commands to the microcontroller out; modes, E-stop, state."""

from __future__ import annotations

import heapq
import itertools
import math
from collections import deque
from pathlib import Path
from typing import Annotated, Any, ClassVar

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from esther_base_driver.imu_source import (
    ImuError,
    ImuSource,
    SimImuSettings,
    SimImuSource,
    Zed2ImuSource,
    Zed2Settings,
)
from esther_base_driver.lidar_source import (
    LidarError,
    LidarSource,
    Scan,
    SimLidarSettings,
    SimLidarSource,
    VelodyneSettings,
    VelodyneSource,
)
from esther_base_driver.link import LinkError, McuLink, SerialLinkSettings
from esther_base_driver.localization import IV, IW, BaseEkf, EkfParams, WheelOdometry, extrapolate
from esther_base_driver.map_loc import (
    Footprints,
    MapLocalizer,
    MapLocParams,
    PoseFix,
    load_hall_map,
    packaged_map_path,
)
from esther_base_driver.planner import Goal, Limits, Planner
from esther_base_driver.protocol import Fault, McuMode, McuStatus, WheelCommand, fault_names
from esther_base_driver.safety import (
    CourtMap,
    ObstacleFilter,
    clamp_to_fence,
    free_distance,
    load_court_map,
)
from esther_base_driver.sim_mcu import SimMcuSettings
from esther_shared import schemas as s
from esther_shared.node import Node, ServiceSettings
from esther_shared.robot import CHAIR

LinkSettings = Annotated[SerialLinkSettings | SimMcuSettings, Field(discriminator="type")]
LidarSourceSettings = Annotated[SimLidarSettings | VelodyneSettings, Field(discriminator="type")]
ImuSourceSettings = Annotated[SimImuSettings | Zed2Settings, Field(discriminator="type")]


class ImuSettings(BaseModel):
    model_config = ConfigDict(extra="forbid")

    # Off: the filter runs on wheels (and LiDAR) alone (a bench with no IMU).
    enabled: bool = True
    # Where the samples come from: the simulated world's IMU on the bus (sim), or a real ZED2's
    # sensor module over USB HID (zed2: device_path, mount_axes, ...; see imu_source.py).
    source: ImuSourceSettings = Field(default_factory=SimImuSettings)
    # No sample for this long is reported (health degraded, `imu_silent` in the state's faults):
    # 100 samples at 400 Hz, beyond the real-time simulated match's 5-100 ms bus bursts and a busy
    # node's stall; an unplugged camera shows at once. The driver keeps running on wheels and LiDAR.
    silence_timeout_ms: float = Field(default=250.0, gt=0.0)


class LidarSettings(BaseModel):
    model_config = ConfigDict(extra="forbid")

    enabled: bool = True
    # Where the revolutions come from: the simulated world's scans on the bus (sim), or a real Puck's
    # UDP packets (velodyne: host, port 2368, ...; see lidar_source.py).
    source: LidarSourceSettings = Field(default_factory=SimLidarSettings)
    # No scan for this long is reported (health degraded, `lidar_silent` in the state's faults): ten
    # revolutions at 20 Hz, far beyond a lost packet or a busy node. The driver keeps running on
    # wheels and IMU alone meanwhile.
    silence_timeout_ms: float = Field(default=500.0, gt=0.0)
    # The Puck on its mast behind the arm (base link frame: x forward, z up from the ground).
    mount_xyz: tuple[float, float, float] = (-0.35, 0.0, 1.35)
    mount_yaw: float = 0.0
    # Obstacles are returns between ankle and head height: the court surface and the ceiling are not.
    min_height_m: float = 0.1
    max_height_m: float = 1.8
    min_range_m: float = 0.7  # inside this: the chair, the arm and the racket themselves
    max_range_m: float = 8.0  # beyond any distance the chair covers in one plan
    cell_m: float = 0.1
    # A flying ball returns a point or two: an obstacle needs at least this many in one cell.
    min_points_per_cell: int = Field(default=3, ge=1)
    # LiDAR odometry (kiss-icp) fused into the localization. Off: in the simulated hall (a few walls
    # seen by 16 rings) kiss-icp's point-to-point registration under-reads the motion (a 5 cm step
    # registered as 1-4 cm, see the README); the wheel + IMU filter alone meets the targets there.
    odometry: bool = False
    # kiss-icp's map voxel: half a metre suits a hall's walls, nets and posts.
    odometry_voxel_m: float = Field(default=0.5, gt=0.0)
    # Map-based localization (map_loc.py): each scan registered to the hall's map is fused as an
    # absolute pose, so the wheel + IMU drift stays bounded (without it the pose drifts ~8 cm over
    # 25 court-8m trials). On whenever scans arrive.
    localization: bool = True
    # The surveyed hall (esther-hall-map format); default: the packaged indoor court.
    map_file: Path = Field(default_factory=packaged_map_path)
    # Returns registered per scan (of ~6600): 600 fix the pose to ~1-2 mm; the cost is per point.
    localization_points: int = Field(default=600, ge=50)
    # A scan older than this on arrival is not registered (its deskew would extrapolate too far).
    localization_max_age_ms: float = Field(default=200.0, gt=0.0)
    # This many gated-out fixes in a row that agree with one another to within these spreads, up to a
    # steady drift of the filter no faster than these rates (a wheel slipping on: ~1 m/s at most),
    # mean the filter drifted while confident (a slip): the last is fused with the filter's
    # covariance grown to match. 0: never. A wrong initial pose far off never gets here: its scans
    # do not fit the map at all.
    localization_relock_scans: int = Field(default=5, ge=0)
    localization_relock_spread_m: float = Field(default=0.02, gt=0.0)
    localization_relock_spread_rad: float = Field(default=0.01, gt=0.0)
    localization_relock_drift_mps: float = Field(default=1.0, gt=0.0)
    localization_relock_drift_radps: float = Field(default=1.0, gt=0.0)


class BaseDriverSettings(ServiceSettings):
    link: LinkSettings = Field(default_factory=SerialLinkSettings)
    # Control at the firmware's loop rate (250 Hz): a fresh command for every ODrive update. Slower
    # control feeds the ODrive's velocity loop a staircase whose steps peak its acceleration above
    # the plan's (and above the tyres' grip).
    control_rate_hz: float = Field(default=250.0, gt=0.0, le=1000.0)
    # Time constant of the wheels' response to a velocity setpoint (the ODrive's velocity loop on the
    # loaded chair, ~3 Hz bandwidth): the commands lead the plan by its inverse (feed-forward).
    actuator_lag_s: float = Field(default=0.05, ge=0.0, le=0.5)
    # The planner plans from the estimated pose advanced by this: the path from a command to the
    # wheels (up to one firmware loop, 4 ms, and one control tick, 4 ms) plus the filter's own lag.
    plan_lead_s: float = Field(default=0.01, ge=0.0, le=0.5)
    state_rate_hz: float = Field(default=100.0, ge=100.0, le=1000.0)
    # The wheel commands sent are echoed on base_command when they change and at least this often
    # (a chair at rest sends the same zeros 250 times a second; each echo is a bus message).
    command_echo_period_ms: float = Field(default=100.0, ge=0.0)
    # The filter fuses the IMU, wheel and LiDAR measurements in the order of their stamps, this long
    # after them, and predicts the pose from there to now for the planner and the state. Measurements
    # that arrive later than this behind their stamp are fused at the filter's time (up to 50 ms) or
    # dropped. On the chair a serial frame or a USB IMU packet is 1-5 ms late: 0 fuses what has
    # arrived at each control tick, in stamp order. The simulated court's sensors cross the bus of a
    # loaded machine 5-100 ms late (match.real_time sets 120 ms); fused on arrival they disagree
    # (an IMU sample 80 ms old against a fresh wheel speed reads as a slip, and the speed estimate
    # wanders off).
    fusion_lag_ms: float = Field(default=0.0, ge=0.0, le=500.0)
    # A goal older than this (no update from the strategizer) stops the chair.
    goal_timeout_ms: float = Field(default=300.0, gt=0.0)
    # No status frame from the microcontroller for this long: the link is down, the chair stops.
    link_timeout_ms: float = Field(default=100.0, gt=0.0)
    link_retry_s: float = Field(default=1.0, gt=0.0)
    # The chair's measured limits (paper): 1.42 m/s^2 speeding up, 1.60 m/s^2 braking, 4.34 m/s the
    # fastest it was driven. Plans use 90% of the accelerations: traction varies along the court (up
    # to 5% below nominal) and the ODrive's velocity loop, fed a 250 Hz staircase of feed-forward
    # setpoints, peaks ~4% above the plan's acceleration; a plan nearer the limit spins or locks the
    # wheels in the simulated
    # chair, which costs more time (sliding rubber grips ~15% less) and corrupts the wheel odometry.
    accel_mps2: float = Field(default=0.9 * CHAIR.accel_mps2, gt=0.0)
    decel_mps2: float = Field(default=0.9 * CHAIR.decel_mps2, gt=0.0)
    speed_mps: float = Field(default=CHAIR.v_max_mps, gt=0.0)
    yaw_rate_rps: float = Field(default=CHAIR.omega_max_rps, gt=0.0)
    # The chair with the arm folded fits a circle of this radius about its centre.
    footprint_radius_m: float = Field(default=0.6, gt=0.0)
    # A CourtMap YAML/JSON, or a hall map (the simulator's services/sim/esther_sim/maps/*.yaml format).
    court_map_file: Path | None = Field(default=None, description="court map or hall map; defaults if unset")
    lidar: LidarSettings = Field(default_factory=LidarSettings)
    imu: ImuSettings = Field(default_factory=ImuSettings)
    # An IMU sample beyond a MEMS IMU's full scale (+-2000 deg/s, +-16 g) or stamped ahead of the
    # court clock is corrupt: fused, it would blow the filter up or stop it accepting anything else.
    imu_max_gyro_rps: float = Field(default=35.0, gt=0.0)
    imu_max_accel_mps2: float = Field(default=160.0, gt=0.0)
    imu_max_lead_ms: float = Field(default=50.0, ge=0.0)
    initial_x: float = 0.0
    initial_y: float = 0.0
    initial_yaw: float = 0.0
    # How well the initial pose is known: a chair put on its mark by hand. The map localization
    # fuses fixes within the filter's gate of it (~5 sigmas) and refuses the rest.
    initial_pose_sigma_m: float = Field(default=0.03, gt=0.0)
    initial_yaw_sigma_rad: float = Field(default=0.02, gt=0.0)
    # Who may release an E-stop (EStop.source, on keys.estop_release; the router's ACL guards the key).
    estop_release_sources: tuple[str, ...] = ("ops",)
    mode_period_s: float = Field(default=1.0, gt=0.0)


class BaseDriverNode(Node):
    service: ClassVar[str] = "base_driver"
    settings_model = BaseDriverSettings

    # --- setup
    def start(self) -> None:
        st = self.settings
        assert isinstance(st, BaseDriverSettings)
        self.st = st
        ctx = self.ctx
        k = ctx.keys
        self.limits = Limits(st.accel_mps2, st.decel_mps2, st.speed_mps, st.yaw_rate_rps, CHAIR.track_m,
                             CHAIR.wheel_radius_m)
        self.planner = Planner(self.limits)
        self.cmap = load_court_map(st.court_map_file) if st.court_map_file else CourtMap()
        ls = st.lidar
        self.obstacles = ObstacleFilter(ls.mount_xyz, ls.mount_yaw, ls.min_height_m, ls.max_height_m,
                                        ls.min_range_m, ls.max_range_m, ls.cell_m, ls.min_points_per_cell)
        now = ctx.clock.now()
        # LiDAR odometry's displacements need the wheels' scale estimated; the map's absolute fixes
        # bound the pose without it (and a driver that never gets a scan keeps the plain filter).
        lidar_fused = st.lidar.enabled and st.lidar.odometry
        self.ekf_params = EkfParams(wheel_scale_sigma=0.02, wheel_scale_walk=1e-4) if lidar_fused else EkfParams()
        self.ekf = BaseEkf(self.ekf_params, (st.initial_x, st.initial_y, st.initial_yaw), now, self._pose_sigma())
        self.odom = WheelOdometry(CHAIR.encoder_cpr, CHAIR.gear_ratio, CHAIR.wheel_radius_m)
        self.goal: s.BaseGoal | None = None
        self.goal_rx = -math.inf
        self.estop_latched = False
        self.estop_reason = ""
        self.requested = s.RobotMode.IDLE
        self.mode = s.RobotMode.IDLE
        self.mode_source = "boot"
        self.mode_reason = ""
        self.status: McuStatus | None = None
        self.status_rx = -math.inf
        self.last_poll = -math.inf  # when the control loop last read the link
        self._echoed: tuple[float, float, float] | None = None  # last base_command echo (time, left, right)
        self.mcu_offset: float | None = None  # court time - MCU time, s
        self.mcu_unwrap = (0, 0)  # (last raw t_us, wraps)
        self.seq = 0
        self.link_error = ""
        self.link: McuLink | None = None
        self.rejected_goals = 0
        self.imu_refused = 0  # samples out of the sensor's range or from the future
        self.imu_fused = 0  # samples the filter took
        # Measurements waiting for their turn (fusion_lag_ms), in stamp order: (t, seq, kind, data).
        self._pending: list[tuple[float, int, str, tuple[Any, ...]]] = []
        self._pending_seq = itertools.count()
        self.late_dropped = 0  # measurements that arrived too far behind the filter to be fused
        # (time, v, omega) the planner asked for at each control tick: the prediction over the lag.
        self._refs: deque[tuple[float, float, float]] = deque(maxlen=512)
        self.lidar_odom = None
        self.map_loc: MapLocalizer | None = None
        # Gated-out fixes minus the filter's pose, with their times.
        self._gated: list[tuple[float, float, float, float]] = []
        if ls.enabled and ls.localization:
            self.map_loc = MapLocalizer(Footprints.from_map(load_hall_map(ls.map_file)), ls.mount_xyz, ls.mount_yaw,
                                        MapLocParams(max_points=ls.localization_points))
        if ls.enabled and ls.odometry:
            try:
                from esther_base_driver.lidar_odom import LidarOdometry

                self.lidar_odom = LidarOdometry(ls.mount_xyz, ls.mount_yaw, min_range_m=ls.min_range_m,
                                                voxel_m=ls.odometry_voxel_m)
            except ImportError as exc:
                ctx.log.error("LiDAR odometry off: kiss-icp is not installed (%s)", exc)
        self.blocked = False
        self.lidar_source: LidarSource | None = None
        self.lidar_error = ""
        self.imu_source: ImuSource | None = None
        self.imu_error = ""

        self.pub_cmd = ctx.bus.publisher(k.base_command)
        self.pub_state = ctx.bus.publisher(k.base_state)
        self.pub_mode = ctx.bus.publisher(k.mode)
        ctx.bus.subscribe(k.base_goal, self.on_goal, latest_only=True)
        ctx.bus.subscribe(k.estop, self.on_estop)
        ctx.bus.subscribe(k.estop_release, self.on_estop_release)
        ctx.bus.serve(k.mode_request, self.on_mode_request)
        # Autonomy follows the strategizer's liveliness: its token vanishes when it dies and when this
        # driver loses the router (every remote token goes with the session's router).
        self.planners: set[str] = set()
        ctx.bus.watch_alive(f"{k.root}/alive/strategizer/*", self.on_planner_alive)
        if st.imu.enabled:
            self._connect_imu()
        if st.lidar.enabled:
            self._connect_lidar()
        self._connect()
        ctx.scheduler.call_every(1.0 / st.control_rate_hz, self.control_tick)
        ctx.scheduler.call_every(1.0 / st.state_rate_hz, self.publish_state)
        ctx.scheduler.call_every(st.mode_period_s, self.publish_mode)
        self.publish_mode()

    def _pose_sigma(self) -> tuple[float, float, float]:
        return self.st.initial_pose_sigma_m, self.st.initial_pose_sigma_m, self.st.initial_yaw_sigma_rad

    def _make_link(self) -> McuLink:
        ls = self.st.link
        if isinstance(ls, SimMcuSettings):
            from esther_base_driver.sim_mcu import SimMcuLink

            return SimMcuLink(ls, self.ctx.bus, self.ctx.scheduler, self.ctx.clock, self.ctx.keys)
        from esther_base_driver.link import SerialLink

        return SerialLink(ls)

    def _make_lidar_source(self) -> LidarSource:
        src = self.st.lidar.source
        ctx = self.ctx
        if isinstance(src, VelodyneSettings):
            return VelodyneSource(src, self.on_scan, ctx.scheduler, ctx.clock)
        return SimLidarSource(self.on_scan, ctx.clock, ctx.bus, ctx.keys, ctx.log)

    def _connect_lidar(self) -> None:
        """Open the LiDAR source; retried every ``link_retry_s`` (a port taken by another process)."""
        source = self._make_lidar_source()
        try:
            source.connect()
        except LidarError as exc:
            self.lidar_error = str(exc)
            self.ctx.log.error("lidar: %s (retrying every %.1f s)", exc, self.st.link_retry_s)
            self.ctx.scheduler.call_later(self.st.link_retry_s, self._connect_lidar)
            return
        self.lidar_source = source
        self.lidar_error = ""

    def _lidar_silent(self, now: float) -> bool:
        if not self.st.lidar.enabled:
            return False
        if self.lidar_source is None:
            return True
        return self.lidar_source.silent_for(now) * 1e3 > self.st.lidar.silence_timeout_ms

    def _make_imu_source(self) -> ImuSource:
        src = self.st.imu.source
        ctx = self.ctx
        if isinstance(src, Zed2Settings):
            return Zed2ImuSource(src, self.on_imu, ctx.scheduler, ctx.clock, ctx.log)
        return SimImuSource(self.on_imu, ctx.clock, ctx.bus, ctx.keys)

    def _connect_imu(self) -> None:
        """Open the IMU source; retried every ``link_retry_s`` (no device yet). A device lost once
        open is reopened by the source itself."""
        source = self._make_imu_source()
        try:
            source.connect()
        except ImuError as exc:
            self.imu_error = str(exc)
            self.ctx.log.error("imu: %s (retrying every %.1f s)", exc, self.st.link_retry_s)
            self.ctx.scheduler.call_later(self.st.link_retry_s, self._connect_imu)
            return
        self.imu_source = source
        self.imu_error = ""

    def _imu_silent(self, now: float) -> bool:
        if not self.st.imu.enabled:
            return False
        if self.imu_source is None:
            return True
        return self.imu_source.silent_for(now) * 1e3 > self.st.imu.silence_timeout_ms

    def _connect(self) -> None:
        link = self._make_link()
        try:
            link.connect()
        except LinkError as exc:
            self.link_error = str(exc)
            self.ctx.log.error("microcontroller link: %s (retrying every %.1f s)", exc, self.st.link_retry_s)
            self.ctx.scheduler.call_later(self.st.link_retry_s, self._connect)
            return
        self.link = link
        self.link_error = ""

    def _link_failed(self, exc: LinkError) -> None:
        self.ctx.log.error("microcontroller link failed: %s", exc)
        self.link_error = str(exc)
        if self.link is not None:
            self.link.close()
        self.link = None
        self.status = None
        self.ctx.scheduler.call_later(self.st.link_retry_s, self._connect)

    # --- inputs
    def on_goal(self, msg: s.BaseGoal, key: str) -> None:
        self.goal = msg
        self.goal_rx = self.ctx.clock.now()

    def _queue(self, t: float, kind: str, data: tuple[Any, ...]) -> None:
        if t + 0.05 < self.ekf.t:
            self.late_dropped += 1  # far older than the filter: a replayed or much delayed measurement
            return
        heapq.heappush(self._pending, (t, next(self._pending_seq), kind, data))

    def _fuse(self, now: float) -> None:
        """Fuse the measurements stamped up to ``now - fusion_lag_ms``, oldest first."""
        horizon = now - self.st.fusion_lag_ms / 1e3
        while self._pending and self._pending[0][0] <= horizon:
            t, _, kind, data = heapq.heappop(self._pending)
            t = max(t, self.ekf.t)  # a little late (within 50 ms): fused at the filter's time
            if kind == "imu":
                gyro_z, accel_x = data
                self.ekf.imu(t, gyro_z, accel_x)
                self.imu_fused += 1
            elif kind == "wheels":
                v, omega = data
                self.ekf.wheels(t, v, omega, CHAIR.track_m)
            else:
                self._scan_at(t, data[0])
        self.ekf.predict(horizon)  # the covariance grows while nothing is measured

    def _predicted(self, now: float) -> tuple[np.ndarray, np.ndarray]:
        """The filter's state carried from its time to ``now`` (by the commands sent since, if any)."""
        if self._refs and self._refs[0][0] <= self.ekf.t < now:
            P3 = self.ekf.P[:3, :3]
            return extrapolate(self.ekf.x, self.ekf.t, now, self._refs), 0.5 * (P3 + P3.T)
        return self.ekf.state_at(now)

    def _predicted_pose(self, now: float) -> tuple[float, float, float]:
        x, _ = self._predicted(now)
        return float(x[0]), float(x[1]), float(x[2])

    def on_imu(self, msg: s.ImuSample) -> None:
        """A sample from the IMU source (base frame, host clock), on the node's scheduler."""
        st = self.st
        if ((msg.stamp - self.ctx.clock.now()) * 1e3 > st.imu_max_lead_ms
                or max(abs(v) for v in msg.gyro) > st.imu_max_gyro_rps
                or max(abs(v) for v in msg.accel) > st.imu_max_accel_mps2):
            self.imu_refused += 1
            return
        self._queue(msg.stamp, "imu", (msg.gyro[2], msg.accel[0]))

    def on_scan(self, scan: Scan) -> None:
        """A revolution from the LiDAR source (on the node's scheduler): obstacles now, fixes in turn."""
        pts = scan.points
        now = self.ctx.clock.now()
        t_end = scan.end
        if not (now - 10.0 <= t_end <= now + self.st.imu_max_lead_ms / 1e3):
            self.ctx.log.warning("lidar scan refused: it ends %.3f s from now", t_end - now)
            return
        self.obstacles.update(pts, self._predicted_pose(max(t_end, self.ekf.t)))
        if self.map_loc is not None and (now - t_end) * 1e3 > self.st.lidar.localization_max_age_ms:
            self.map_loc.refused["stale"] += 1  # its deskew would extrapolate too far
            return
        if self.map_loc is not None or self.lidar_odom is not None:
            self._queue(min(t_end, now), "scan", (scan,))

    def _scan_at(self, t: float, scan: Scan) -> None:
        """A revolution ending at ``t``, the filter's time: map fix and LiDAR odometry."""
        if self.map_loc is not None:
            self._localize(t, scan)
        if self.lidar_odom is None:
            return
        try:
            delta = self.lidar_odom.register(scan.points, scan.stamp, scan.duration_s, scan.times_s)
        except Exception as exc:  # a registration failure must not stop the driver
            self.ctx.log.warning("lidar odometry failed on a scan: %s", exc)
            self.ekf.clone()
            return
        if delta is None:
            self.ekf.clone()
        else:
            self.ekf.lidar_delta(t, delta.dx, delta.dy, delta.dyaw)

    def _localize(self, t: float, scan: Scan) -> None:
        """Register the scan to the map from the filter's pose at the scan's end; fuse the fix."""
        assert self.map_loc is not None
        self.ekf.predict(t)
        x = self.ekf.x
        try:
            fix = self.map_loc.register(scan.points, scan.stamp, scan.duration_s, t, self.ekf.pose, float(x[IV]),
                                        float(x[IW]), scan.times_s)
        except (ValueError, np.linalg.LinAlgError, FloatingPointError) as exc:
            self.map_loc.refused["error"] += 1
            self.ctx.log.warning("map localization failed on a scan: %s", exc)
            return
        if not isinstance(fix, PoseFix):
            self._gated = []
            return
        if self.ekf.pose_fix(t, fix.x, fix.y, fix.yaw, fix.covariance):
            self._gated = []
            return
        self.map_loc.refused["gate"] += 1  # fits the map, but not where the filter can be
        # Fixes that fit the map well, agree with one another (after the odometry's motion
        # between them) and all disagree with the filter: the filter is what drifted.
        pose = self.ekf.pose
        self._gated.append((t, fix.x - pose[0], fix.y - pose[1], math.remainder(fix.yaw - pose[2], 2 * math.pi)))
        n = self.st.lidar.localization_relock_scans
        if n and len(self._gated) >= n:
            d = np.array(self._gated[-n:])
            rate = self._innovation_rate(d)
            if rate is not None:
                yaw = pose[2]
                self.ekf.pose_fix(t, fix.x, fix.y, fix.yaw, fix.covariance, relock=True,
                                  drift_mps=float(rate[0] * math.cos(yaw) + rate[1] * math.sin(yaw)))
                self.ctx.log.warning("map localization relocked: the filter was %.1f cm off",
                                     100 * math.hypot(d[-1, 1], d[-1, 2]))
                self._gated = []

    def _innovation_rate(self, d: np.ndarray) -> np.ndarray | None:
        """Rows (t, dx, dy, dyaw) of consecutive gated-out fixes: if they agree with one another up to a
        steady drift of the filter, that drift's rate (d/dt of dx, dy, dyaw); else None. A filter still
        drifting (a wheel spinning on while the chair stands) moves every innovation on by its drift:
        a line in time fits them to within the spreads, at a rate no faster than a slipping chair's."""
        ls = self.st.lidar
        t = d[:, 0] - d[-1, 0]
        A = np.column_stack([np.ones_like(t), t])
        coef, *_ = np.linalg.lstsq(A, d[:, 1:], rcond=None)
        resid = d[:, 1:] - A @ coef
        ok = (np.ptp(resid[:, :2], axis=0).max() <= ls.localization_relock_spread_m
              and np.ptp(resid[:, 2]) <= ls.localization_relock_spread_rad
              and math.hypot(coef[1, 0], coef[1, 1]) <= ls.localization_relock_drift_mps
              and abs(coef[1, 2]) <= ls.localization_relock_drift_radps)
        return np.asarray(coef[1], dtype=float) if ok else None

    def on_planner_alive(self, key: str, alive: bool) -> None:
        """No strategizer left (its process, or the bus, lost): leave autonomy; a new request is needed."""
        if alive:
            self.planners.add(key)
            return
        self.planners.discard(key)
        if not self.planners and self.requested == s.RobotMode.AUTONOMOUS:
            self.requested = s.RobotMode.IDLE
            self.ctx.log.warning("strategizer gone (its process or the router): leaving autonomous mode")
            self._update_mode("bus", "strategizer lost (process or router)")

    def on_estop(self, msg: s.EStop, key: str) -> None:
        if msg.engaged:
            self.engage_estop(msg.source, msg.reason)
        else:
            self.ctx.log.warning("E-stop release from %r on %s ignored: releases go to %s", msg.source, key,
                                 self.ctx.keys.estop_release.key)

    def on_estop_release(self, msg: s.EStop, key: str) -> None:
        """Releases arrive on their own key (the router lets only operations publish there)."""
        if msg.engaged:
            self.engage_estop(msg.source, msg.reason)  # an engage is an engage, wherever it comes
        elif msg.source in self.st.estop_release_sources:
            self.release_estop(msg.source)
        else:
            self.ctx.log.warning("E-stop release from %r refused (allowed: %s)", msg.source,
                                 ", ".join(self.st.estop_release_sources))

    def engage_estop(self, source: str, reason: str) -> None:
        was = self.estop_latched
        self.estop_latched = True
        self.estop_reason = reason or f"by {source}"
        self.requested = s.RobotMode.IDLE
        self._send(0.0, 0.0)  # at once, not at the next tick
        if not was:
            self.ctx.log.warning("E-stop engaged by %s: %s", source, reason)
        self._update_mode("estop" if not was else self.mode_source, self.estop_reason)

    def release_estop(self, source: str) -> None:
        if not self.estop_latched:
            return
        self.estop_latched = False
        self.requested = s.RobotMode.IDLE  # release goes to idle only
        self.planner.stop_now()
        self.ctx.log.warning("E-stop released by %s", source)
        self._update_mode(source, "E-stop released")

    def on_mode_request(self, req: s.ModeRequest) -> s.ModeReply:
        now = self.ctx.clock.now()

        def reply(ok: bool, reason: str = "") -> s.ModeReply:
            return s.ModeReply(stamp=now, accepted=ok, mode=self.mode, reason=reason[:200])

        want = req.mode
        if want == s.RobotMode.ESTOP:
            self.engage_estop(req.requester, "mode request")
            return reply(True)
        if self.estop_latched or self.mode == s.RobotMode.ESTOP:
            return reply(False, "E-stop engaged: release it first (esther estop --release), into idle")
        if want == s.RobotMode.IDLE:
            self.requested = s.RobotMode.IDLE
            self._update_mode(req.requester, "requested")
            return reply(True)
        st_ = self.status if self._link_alive(now) else None
        if st_ is None:
            return reply(False, f"no microcontroller link{': ' + self.link_error if self.link_error else ''}")
        if want == s.RobotMode.MANUAL:
            if st_.mode == McuMode.MANUAL:
                self.requested = s.RobotMode.IDLE
                return reply(True, "the RC transmitter drives")
            return reply(False, f"manual driving is selected on the RC switch (now {st_.rc_mode.name.lower()})")
        # autonomous
        if st_.rc_mode != McuMode.AUTONOMOUS:
            return reply(False, f"RC switch at {st_.rc_mode.name.lower()}, not autonomous")
        if st_.faults & Fault.NEEDS_IDLE:
            return reply(False, "the RC switch must pass through idle first")
        self.requested = s.RobotMode.AUTONOMOUS
        self.planner.stop_now()
        self._update_mode(req.requester, "requested")
        return reply(self.mode == s.RobotMode.AUTONOMOUS, "" if self.mode == s.RobotMode.AUTONOMOUS else "refused")

    # --- the loop
    def _link_alive(self, now: float) -> bool:
        """A status within ``link_timeout_ms`` of the last read of the link.

        Judged at the read, not at ``now``: a host process descheduled for a while (two busy cores)
        finds the frames the board sent meanwhile at its next read, and must not call the link lost
        for its own stall (the board's watchdog covers a host that stops commanding). A control loop
        that has not read the link for a second has stopped: the link counts as down.
        """
        if self.link is None or self.status is None or now - self.last_poll > max(1.0, self.st.link_timeout_ms / 1e3):
            return False
        return (self.last_poll - self.status_rx) * 1e3 <= self.st.link_timeout_ms

    def _mcu_time(self, st_: McuStatus, now: float) -> float:
        """Court time of a status frame: MCU clock (unwrapped) plus the smallest offset seen.

        A board on court time (the simulated one) sends the court's microseconds modulo 2^32: the
        frame's age is then the difference to now in the same modulus (a frame is minutes old at most).
        """
        if self.link is not None and self.link.court_clock:
            age_us = (round(now * 1e6) - st_.t_us) & 0xFFFFFFFF
            if age_us >= 0x80000000:
                age_us -= 0x100000000  # stamped ahead of the host's clock
            return now - age_us * 1e-6
        last, wraps = self.mcu_unwrap
        if st_.t_us < last and last - st_.t_us > 0x80000000:
            wraps += 1
        self.mcu_unwrap = (st_.t_us, wraps)
        t_mcu = (st_.t_us + wraps * 0x100000000) * 1e-6
        off = now - t_mcu
        if self.mcu_offset is None or off < self.mcu_offset or off - self.mcu_offset > 0.5:
            self.mcu_offset = off  # transport only delays: the minimum is the truest; a jump is a reboot
        return t_mcu + self.mcu_offset

    def _poll(self, now: float) -> None:
        if self.link is None:
            return
        self.last_poll = now
        try:
            statuses = self.link.poll()
        except LinkError as exc:
            self._link_failed(exc)
            return
        for st_ in statuses:
            t = min(self._mcu_time(st_, now), now)
            self.status = st_
            self.status_rx = now
            speeds = self.odom.update(t, st_.left_counts, st_.right_counts)
            if speeds is not None:
                vl, vr = speeds
                self._queue(t, "wheels", (0.5 * (vl + vr), (vr - vl) / CHAIR.track_m))

    def _effective_mode(self, now: float) -> tuple[s.RobotMode, str, str]:
        if self.estop_latched:
            return s.RobotMode.ESTOP, "estop", self.estop_reason
        if not self._link_alive(now) or self.status is None:
            return s.RobotMode.IDLE, "link", self.link_error or "no status from the microcontroller"
        st_ = self.status
        if st_.mode == McuMode.ESTOP:
            return s.RobotMode.ESTOP, "rc", ",".join(fault_names(st_.faults))
        if st_.mode == McuMode.MANUAL:
            return s.RobotMode.MANUAL, "rc", ""
        if self.requested == s.RobotMode.AUTONOMOUS and st_.mode == McuMode.AUTONOMOUS:
            return s.RobotMode.AUTONOMOUS, "operator", ""
        return s.RobotMode.IDLE, "rc" if st_.mode == McuMode.IDLE else "operator", ""

    def _update_mode(self, source: str | None = None, reason: str | None = None, now: float | None = None) -> None:
        now = self.ctx.clock.now() if now is None else now
        mode, src, why = self._effective_mode(now)
        if self.mode == s.RobotMode.AUTONOMOUS and mode != s.RobotMode.AUTONOMOUS:
            self.requested = s.RobotMode.IDLE  # leaving autonomy needs a new explicit request
        if mode != self.mode:
            self.mode = mode
            self.mode_source = source or src
            self.mode_reason = reason if reason is not None else why
            self.publish_mode()

    def _send(self, left_mps: float, right_mps: float) -> None:
        now = self.ctx.clock.now()
        r = CHAIR.wheel_radius_m
        self.seq = (self.seq + 1) & 0xFFFF
        enable = self.mode == s.RobotMode.AUTONOMOUS and not self.estop_latched
        cmd = WheelCommand(self.seq, left_mps / r, right_mps / r, enable=enable, estop=self.estop_latched)
        if self.link is not None:
            try:
                self.link.send(cmd)
            except LinkError as exc:
                self._link_failed(exc)
        last = self._echoed
        if (last is None or (last[1], last[2]) != (cmd.left_rad_s, cmd.right_rad_s)
                or (now - last[0]) * 1e3 >= self.st.command_echo_period_ms):
            self._echoed = (now, cmd.left_rad_s, cmd.right_rad_s)
            self.pub_cmd.put(s.BaseCommand(stamp=now, seq=self.seq, left=cmd.left_rad_s, right=cmd.right_rad_s))

    def _goal_now(self, now: float) -> Goal | None:
        g = self.goal
        if g is None or (now - self.goal_rx) * 1e3 > self.st.goal_timeout_ms:
            return None
        margin = self.st.footprint_radius_m
        gx, gy = clamp_to_fence(g.x, g.y, self.cmap.fence, margin)
        return Goal(gx, gy, g.yaw)

    def control_tick(self) -> None:
        now = self.ctx.clock.now()
        self._poll(now)
        self._fuse(now)
        self._check_localization(now)
        self._update_mode(now=now)
        dt = 1.0 / self.st.control_rate_hz
        if self.mode != s.RobotMode.AUTONOMOUS:
            left, right = self.planner.stop_now()
            self.blocked = False
        else:
            # Plan from where the chair will be after the residual lag of the wheels (a
            # Smith-predictor-like lead; small once the feed-forward below cancels the ODrive's lag).
            x, y, yaw = self._predicted_pose(now)
            lead = self.st.plan_lead_s
            v_c, w_c = self.planner.state.v, self.planner.state.omega
            pose = (x + v_c * lead * math.cos(yaw), y + v_c * lead * math.sin(yaw), yaw + w_c * lead)
            goal = self._goal_now(now)
            limit = None
            if goal is not None:
                limit = free_distance(pose[:2], (goal.x, goal.y), self.st.footprint_radius_m, self.cmap,
                                      self.obstacles.points)
                self.blocked = limit < math.hypot(goal.x - pose[0], goal.y - pose[1]) - 1e-6
            prev = self.planner.wheels
            ref = self.planner.step(pose, goal, dt, travel_limit_m=limit)
            left, right = self._feedforward(prev, ref, dt)
        self._refs.append((now, self.planner.state.v, self.planner.state.omega))
        self._send(left, right)

    def _check_localization(self, now: float, x: np.ndarray | None = None, P3: np.ndarray | None = None) -> bool:
        """False (and the filter reset) if the estimate is not finite: never plan or publish from it."""
        if x is None or P3 is None:
            x, P3 = self.ekf.x, self.ekf.P[:3, :3]
        if np.isfinite(x[:5]).all() and np.isfinite(P3).all():
            return True
        self.ctx.log.error("localization diverged: resetting at the last finite pose")
        self.ekf = BaseEkf(self.ekf_params, (self.st.initial_x, self.st.initial_y, self.st.initial_yaw), now,
                           self._pose_sigma())
        return False

    def _feedforward(self, prev: tuple[float, float], ref: tuple[float, float], dt: float) -> tuple[float, float]:
        """Commands that bring a first-order velocity loop from ``prev`` to ``ref`` in one tick.

        The planner's wheel speeds are what the chair should do (they respect the limits); the
        ODrive's loop lags its setpoint by ``actuator_lag_s``, so the setpoint leads by the inverse of
        that lag: u = (ref - e*prev) / (1 - e), e = exp(-dt/lag). Clamped to the top speed.
        """
        lag = self.st.actuator_lag_s
        if lag <= 0.0:
            return ref
        e = math.exp(-dt / lag)
        top = self.limits.speed_mps
        return tuple(max(-top, min(top, (r - e * p) / (1.0 - e))) for p, r in zip(prev, ref, strict=True))  # type: ignore[return-value]

    # --- outputs
    def publish_state(self) -> None:
        now = self.ctx.clock.now()
        x, P3 = self._predicted(now)
        faults: list[str] = []
        if self.status is not None:
            faults += fault_names(self.status.faults)
        if not self._link_alive(now):
            faults.append("link_down")
        if self.blocked:
            faults.append("path_blocked")
        if self._lidar_silent(now):
            faults.append("lidar_silent")
        if self._imu_silent(now):
            faults.append("imu_silent")
        vals = [float(v) for v in x[:5]]
        if not self._check_localization(now, x, P3):
            return
        self.pub_state.put(s.BaseState(
            stamp=now, x=vals[0], y=vals[1], yaw=vals[2], v=vals[3], omega=vals[4],
            pose_covariance=tuple(tuple(float(v) for v in row) for row in P3),
            mode=self.mode, slip=self.ekf.slipping(now), faults=tuple(faults[:16]),
        ))

    def publish_mode(self) -> None:
        self.pub_mode.put(s.ModeState(stamp=self.ctx.clock.now(), mode=self.mode, source=self.mode_source[:64],
                                      reason=self.mode_reason[:200]))

    def health(self) -> s.Health:
        h = super().health()
        now = self.ctx.clock.now()
        c = self.link.counters if self.link is not None else None
        summary = f"mode {self.mode.value}"
        if c is not None:
            summary += f"; link ok {c.ok}, rejected {c.rejected()}, lost {c.lost}"
        if self.map_loc is not None:
            ml = self.map_loc
            refused = ", ".join(f"{k} {v}" for k, v in sorted(ml.refused.items())) or "none"
            summary += f"; map fixes {self.ekf.fix_updates}, relocks {self.ekf.relocks}, refused: {refused}"
        last_error = self.link_error or h.last_error
        level = h.level
        if self.st.lidar.enabled:
            src = self.lidar_source
            summary += f"; {src.summary()}" if src is not None else "; lidar: not open"
            if self._lidar_silent(now):
                quiet = f"{src.silent_for(now):.1f} s" if src is not None else "not open"
                summary += f" (no scan: {quiet})"
                last_error = last_error or self.lidar_error or f"no LiDAR scan for {quiet}"
                if level == s.HealthLevel.OK:
                    level = s.HealthLevel.DEGRADED
        if self.st.imu.enabled:
            isrc = self.imu_source
            summary += f"; {isrc.brief()}" if isrc is not None else "; imu: not open"
            if self._imu_silent(now):
                quiet = f"{isrc.silent_for(now):.1f} s" if isrc is not None else "not open"
                summary += f" (no sample: {quiet})"
                last_error = (last_error or self.imu_error or (isrc.last_error if isrc is not None else "")
                              or f"no IMU sample for {quiet}")
                if level == s.HealthLevel.OK:
                    level = s.HealthLevel.DEGRADED
        if not self._link_alive(now):
            level = s.HealthLevel.ERROR
        return h.model_copy(update={"level": level, "summary": summary[:200],
                                    "last_error": last_error[:500],
                                    "rate_hz": self.st.control_rate_hz})

    def stop(self) -> None:
        self.mode = s.RobotMode.IDLE
        self.planner.stop_now()
        self._send(0.0, 0.0)
        if self.link is not None:
            self.link.close()
            self.link = None
        if self.lidar_source is not None:
            self.lidar_source.close()
            self.lidar_source = None
        if self.imu_source is not None:
            self.imu_source.close()
            self.imu_source = None
