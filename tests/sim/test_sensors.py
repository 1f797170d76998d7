"""The chair's sensors: encoders integrate to the wheel travel, the IMU's noise is what its settings
say, LiDAR points of a known wall lie on it, and the hall map loads (or fails clearly)."""

from __future__ import annotations

import itertools
import math
from pathlib import Path

import numpy as np
import pytest

from esther_shared.config import ConfigError
from esther_shared.court import GRAVITY_MPS2, NET_POST_Y_M, NET_X_M
from esther_shared.robot import CHAIR
from esther_shared.schemas import EncoderSample, ImuSample, LidarScan, decode, encode
from esther_sim.chair import ChairPlant, ChairPlantParams, surface_mps_to_turns_s
from esther_sim.sensors import (
    ChairWithSensors,
    HallMap,
    ImuModel,
    ImuParams,
    LidarModel,
    LidarParams,
    Panel,
    encoder_sample,
    load_map,
    map_path,
    pack_points,
    unpack_points,
)

CPR_WHEEL = CHAIR.encoder_cpr * CHAIR.gear_ratio


def one_wall(x: float = 5.0, hit_probability: float = 1.0) -> HallMap:
    """A single wall at x, and the floor out of range."""
    wall = Panel(name="w", kind="wall", a=(x, -50.0), b=(x, 50.0), top_m=(20.0, 20.0), hit_probability=hit_probability)
    return HallMap(format="esther-hall-map", version=1, name="wall", floor_z_m=-1000.0, panels=(wall,))


def to_world(points: np.ndarray, pose: tuple[float, float, float], params: LidarParams) -> np.ndarray:
    x, y, yaw = pose
    mx, my, mz = params.mount_xyz_m
    c, s = math.cos(yaw), math.sin(yaw)
    ox, oy = x + c * mx - s * my, y + s * mx + c * my
    return np.column_stack((ox + c * points[:, 0] - s * points[:, 1], oy + s * points[:, 0] + c * points[:, 1],
                            mz + points[:, 2]))


def test_encoder_counts_integrate_to_the_wheel_travel() -> None:
    plant = ChairPlant(ChairPlantParams(friction_variation=0.0, watchdog_timeout_s=None))
    rig = ChairWithSensors(plant, np.random.default_rng(0), with_lidar=False)
    msgs = []
    for k in range(400):  # ramped at 1 m/s^2 (under the traction limit): no slip
        ramp = min(1.0, k / 50)
        plant.command(surface_mps_to_turns_s(0.3 * ramp), surface_mps_to_turns_s(0.5 * ramp), k * 0.01)
        msgs += rig.advance((k + 1) * 0.01)
    assert not any(plant.state.slipping)
    enc = [m for m in msgs if isinstance(m, EncoderSample)]
    assert len(enc) == 1000 and enc[0].stamp == pytest.approx(0.004)
    assert all(b.stamp - a.stamp == pytest.approx(0.004) for a, b in itertools.pairwise(enc))
    last = enc[-1]
    assert isinstance(last.left_counts, int)
    # no slip: counts integrate the ground travel of each wheel, to the count
    travel_l = last.left_counts / CPR_WHEEL * 2 * math.pi * CHAIR.wheel_radius_m
    travel_r = last.right_counts / CPR_WHEEL * 2 * math.pi * CHAIR.wheel_radius_m
    ground_l = plant.state.wheel_angle_rad[0] * CHAIR.wheel_radius_m
    quantum = 2 * math.pi * CHAIR.wheel_radius_m / CPR_WHEEL
    assert abs(travel_l - ground_l) <= quantum
    # a differential drive's odometry reproduces the heading from the two travels
    assert (travel_r - travel_l) / CHAIR.track_m == pytest.approx(plant.state.yaw, abs=1e-4)
    # quantisation: the floor of the true count
    assert last.left_counts == math.floor(plant.motor_turns()[0] * CHAIR.encoder_cpr)
    assert decode(EncoderSample, encode(last)) == last
    with pytest.raises(ValueError, match="non-finite"):
        encoder_sample(1.0, (math.inf, 0.0))


def test_encoders_overcount_when_the_wheels_spin() -> None:
    plant = ChairPlant(ChairPlantParams(friction_variation=0.0, watchdog_timeout_s=None))
    rig = ChairWithSensors(plant, np.random.default_rng(0), with_lidar=False)
    plant.command(surface_mps_to_turns_s(3.0), surface_mps_to_turns_s(3.0), 0.0)
    enc = [m for m in rig.advance(1.0) if isinstance(m, EncoderSample)]
    travel = enc[-1].left_counts / CPR_WHEEL * 2 * math.pi * CHAIR.wheel_radius_m
    assert travel > plant.state.x + 0.3


def test_imu_at_rest_reads_g_and_its_noise_matches_the_settings() -> None:
    params = ImuParams(gyro_turn_on_bias_rad_s=0.0, accel_turn_on_bias_mps2=0.0)
    imu = ImuModel(params, np.random.default_rng(3))
    n = 8000
    samples = [imu.sample(k / params.rate_hz, 0.0, (0.0, 0.0)) for k in range(n)]
    acc = np.array([s.accel for s in samples])
    gyr = np.array([s.gyro for s in samples])
    sigma_a = params.accel_noise_density_mps2_sqrt_hz * math.sqrt(params.rate_hz)
    sigma_g = params.gyro_noise_density_rad_s_sqrt_hz * math.sqrt(params.rate_hz)
    assert acc[:, 2].mean() == pytest.approx(GRAVITY_MPS2, abs=4 * sigma_a / math.sqrt(n) + 0.002)
    assert np.abs(acc[:, :2].mean(axis=0)).max() < 4 * sigma_a / math.sqrt(n) + 0.002
    assert np.abs(gyr.mean(axis=0)).max() < 4 * sigma_g / math.sqrt(n) + 2e-4
    assert acc.std(axis=0) == pytest.approx([sigma_a] * 3, rel=0.05)
    assert gyr.std(axis=0) == pytest.approx([sigma_g] * 3, rel=0.05)
    assert decode(ImuSample, encode(samples[0])) == samples[0]  # a valid message on the bus
    with pytest.raises(ValueError, match="non-finite"):
        imu.sample(1.0, math.nan, (0.0, 0.0))


def test_imu_bias_walks_with_the_set_density() -> None:
    params = ImuParams(gyro_turn_on_bias_rad_s=0.0, accel_turn_on_bias_mps2=0.0,
                       gyro_bias_walk_rad_s2_sqrt_hz=1e-3)
    finals = []
    for seed in range(40):
        imu = ImuModel(params, np.random.default_rng(seed))
        for k in range(400):
            imu.sample(k / 400.0, 0.0, (0.0, 0.0))
        finals.append(imu.gyro_bias)
    spread = np.array(finals).std(axis=0)  # after 1 s: density * sqrt(1 s)
    assert spread == pytest.approx([1e-3] * 3, rel=0.35)


def test_imu_in_motion_sees_the_turn_and_the_acceleration() -> None:
    plant = ChairPlant(ChairPlantParams(friction_variation=0.0, watchdog_timeout_s=None))
    rig = ChairWithSensors(plant, np.random.default_rng(0), with_lidar=False)
    v = 0.2
    plant.command(surface_mps_to_turns_s(-v), surface_mps_to_turns_s(v), 0.0)
    imu = [m for m in rig.advance(2.0) if isinstance(m, ImuSample)]
    assert len(imu) == 800
    assert np.mean([m.gyro[2] for m in imu[-200:]]) == pytest.approx(2 * v / CHAIR.track_m, abs=0.02)
    plant.command(surface_mps_to_turns_s(1.0), surface_mps_to_turns_s(1.0), 2.0)
    imu = [m for m in rig.advance(2.1) if isinstance(m, ImuSample)]
    assert np.mean([m.accel[0] for m in imu]) > 0.8  # speeding up hard along x


def test_lidar_scan_of_a_known_wall_lies_on_it() -> None:
    params = LidarParams()
    lidar = LidarModel(one_wall(5.0), params, np.random.default_rng(1))
    pose = (1.0, -0.5, 0.3)
    pts = lidar.scan(pose, pose)
    assert pts.dtype == np.float32 and 0 < len(pts) < params.rings * params.columns
    world = to_world(pts.astype(float), pose, params)
    residual = world[:, 0] - 5.0
    assert np.abs(residual).max() < 5 * params.range_noise_m
    assert residual.std() == pytest.approx(params.range_noise_m, rel=0.3)
    # every ring sees the wall, and only beams facing it return
    az = np.arctan2(pts[:, 1], pts[:, 0]) + pose[2]
    assert np.all(np.cos(az) > 0)


def test_lidar_points_carry_their_firing_time() -> None:
    """While the chair turns, each point is taken at its own time: the documented timing convention
    undoes the motion and puts the points back on the wall."""
    params = LidarParams(range_noise_m=0.0)
    lidar = LidarModel(one_wall(6.0), params, np.random.default_rng(1))
    start, end = (0.0, 0.0, 0.0), (0.1, 0.0, 0.25)  # 5 rad/s and 2 m/s over the revolution
    pts = lidar.scan(start, end).astype(float)
    frac = np.mod(np.arctan2(pts[:, 1], pts[:, 0]), 2 * np.pi) / (2 * np.pi)
    world = []
    for p, f in zip(pts, frac, strict=True):
        pose = tuple(a + f * (b - a) for a, b in zip(start, end, strict=True))
        world.append(to_world(p[None, :], pose, params)[0])
    assert np.abs(np.array(world)[:, 0] - 6.0).max() < 1e-3
    naive = to_world(pts, start, params)
    assert np.abs(naive[:, 0] - 6.0).max() > 0.1  # ignoring the motion would smear the wall


def test_lidar_sees_the_hall_net_posts_and_through_the_net() -> None:
    hall = load_map()
    params = LidarParams()
    lidar = LidarModel(hall, params, np.random.default_rng(0))
    pose = (NET_X_M - 3.0, NET_POST_Y_M - 1.0, 0.0)  # near a post, looking at it
    world = to_world(lidar.scan(pose, pose).astype(float), pose, params)
    near_post = np.hypot(world[:, 0] - NET_X_M, world[:, 1] - NET_POST_Y_M) < 0.05 + 0.1
    assert near_post.sum() >= 3
    on_floor = np.abs(world[:, 2]) < 0.15
    assert on_floor.sum() > 500
    on_walls = (np.abs(world[:, 1] - 9.145) < 0.15) | (np.abs(world[:, 0] + 6.40) < 0.15)
    assert on_walls.sum() > 100
    net = (np.abs(world[:, 0] - NET_X_M) < 0.1) & (world[:, 2] > 0.05) & (world[:, 2] < 1.07)
    behind = (world[:, 0] > NET_X_M + 1.0) & (world[:, 2] > 0.05) & (world[:, 2] < 1.0)
    assert net.sum() > 20 and behind.sum() > 5  # the mesh returns some beams and passes others


def test_a_chair_at_rest_reuses_the_geometry_and_redraws_the_net() -> None:
    """The second revolution from the same pose takes the solid returns from the first and draws the
    mesh's returns again: the same ranges as computing everything afresh with the same draws."""
    hall = load_map()
    pose = (NET_X_M - 3.0, NET_POST_Y_M - 1.0, 0.0)
    cached = LidarModel(hall, LidarParams(), np.random.default_rng(4))
    first, second = cached.scan(pose, pose), cached.scan(pose, pose)
    fresh = LidarModel(hall, LidarParams(), np.random.default_rng(4))
    again = fresh.scan(pose, pose)
    fresh._cache = None  # no reuse: the second revolution's geometry from scratch
    assert np.array_equal(first, again)
    assert np.array_equal(second, fresh.scan(pose, pose))
    assert not np.array_equal(first, second)  # the net's returns were drawn again
    moved = (pose[0] + 0.5, pose[1], 0.0)
    assert not np.array_equal(cached.scan(moved, moved)[:100], first[:100])


def test_pack_and_unpack_points() -> None:
    pts = np.array([[1.0, 2.0, 3.0], [-4.5, 0.25, 1e3]], dtype=np.float32)
    scan = pack_points(pts, 1.0, 0.05)
    again = decode(LidarScan, encode(scan))
    assert np.array_equal(unpack_points(again), pts)
    assert scan.count == 2
    bad = LidarScan(stamp=1.0, duration_s=0.05, count=3, points_b64=scan.points_b64)
    with pytest.raises(ValueError, match="bytes"):
        unpack_points(bad)


def test_the_rig_publishes_at_each_sensors_rate() -> None:
    plant = ChairPlant()
    rig = ChairWithSensors(plant, np.random.default_rng(0))
    msgs = rig.advance(1.0)
    kinds = [type(m).__name__ for m in msgs]
    assert kinds.count("EncoderSample") == 250 and kinds.count("ImuSample") == 400
    assert kinds.count("LidarScan") == 20
    stamps = [m.stamp for m in msgs if not isinstance(m, LidarScan)]
    assert stamps == sorted(stamps)
    scans = [m for m in msgs if isinstance(m, LidarScan)]
    assert scans[0].stamp == pytest.approx(0.0) and scans[-1].stamp == pytest.approx(0.95)
    assert 2000 < scans[0].count <= 16 * 450
    assert plant.state.t == 1.0


def test_packaged_map_and_bad_map_files(tmp_path: Path) -> None:
    hall = load_map("indoor-court")
    assert map_path().is_file()
    assert {p.kind for p in hall.panels} >= {"wall", "fence", "net"}
    assert {c.name for c in hall.cylinders} == {"net_post_left", "net_post_right"}
    assert load_map(map_path()) == hall
    bad = tmp_path / "bad.yaml"
    bad.write_text("format: esther-hall-map\nversion: 1\nname: x\npanels:\n  - {name: a, kind: wall, a: [0, 0]}\n")
    with pytest.raises(ConfigError, match=r"panels\.0\.b"):
        load_map(bad)
    with pytest.raises(ConfigError, match="no such file"):
        load_map(tmp_path / "missing.yaml")
    with pytest.raises(ConfigError):
        load_map("no-such-hall")
