"""Map-based LiDAR localization: the map file, registration, refusals, the EKF's absolute fix, the node."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from bd_world import ChairWorld, ChairWorldSettings

from esther_base_driver.localization import BaseEkf
from esther_base_driver.map_loc import (
    Footprints,
    MapLocalizer,
    PoseFix,
    Refusal,
    load_hall_map,
    packaged_map_path,
)
from esther_base_driver.node import BaseDriverNode, BaseDriverSettings
from esther_base_driver.sim_mcu import SimMcuSettings
from esther_shared import schemas as s
from esther_shared.config import ConfigError
from esther_sim.sensors import LidarModel, LidarParams, load_map
from esther_stack.harness import Harness

MOUNT = (-0.35, 0.0, 1.35)


@pytest.fixture(scope="module")
def lidar() -> LidarModel:
    return LidarModel(load_map(), rng=np.random.default_rng(7))


def localizer() -> MapLocalizer:
    return MapLocalizer(Footprints.from_map(load_hall_map(packaged_map_path())), MOUNT, 0.0)


def test_the_drivers_map_is_the_hall_the_simulator_scans() -> None:
    """The base driver keeps its own surveyed map; it must hold the simulated hall's geometry."""
    mine, sim = load_hall_map(packaged_map_path()), load_map()
    assert mine.floor_z_m == sim.floor_z_m
    assert [(p.name, p.a, p.b, p.bottom_m, p.top_m) for p in mine.panels] == \
        [(p.name, p.a, p.b, p.bottom_m, p.top_m) for p in sim.panels]
    assert [(c.name, c.centre, c.radius_m, c.bottom_m, c.top_m) for c in mine.cylinders] == \
        [(c.name, c.centre, c.radius_m, c.bottom_m, c.top_m) for c in sim.cylinders]
    assert [(b.name, b.min, b.max) for b in mine.boxes] == [(b.name, b.min, b.max) for b in sim.boxes]
    assert LidarParams().mount_xyz_m == MOUNT


def test_a_malformed_map_names_the_file_and_field(tmp_path: Path) -> None:
    p = tmp_path / "hall.yaml"
    p.write_text("format: esther-hall-map\nversion: 1\nname: x\npanels:\n  - {name: w, kind: wall, a: [0, 0]}\n")
    with pytest.raises(ConfigError, match="panels"):
        load_hall_map(p)
    with pytest.raises(ConfigError):
        load_hall_map(tmp_path / "missing.yaml")


@pytest.mark.parametrize("truth, v, omega", [
    ((0.0, 0.0, math.pi / 2), 0.0, 0.0),
    ((-2.0, 3.0, 0.3), 1.5, 0.0),
    ((4.0, -2.5, -2.0), 0.8, 0.9),
])
def test_registration_recovers_the_pose_from_a_wrong_prediction(lidar: LidarModel, truth: tuple[float, float, float],
                                                                  v: float, omega: float) -> None:
    """From 5 cm / 15 mrad off, moving or not (the scan is deskewed with the filter's speed)."""
    x, y, yaw = truth
    d = lidar.period_s
    start = (x - v * d * math.cos(yaw), y - v * d * math.sin(yaw), yaw - omega * d)
    pts = lidar.scan(start, truth).astype(float)
    fix = localizer().register(pts, 10.0, d, 10.0 + d, (x + 0.04, y - 0.03, yaw + 0.015), v, omega)
    assert isinstance(fix, PoseFix), fix
    err = np.array([fix.x - x, fix.y - y, math.remainder(fix.yaw - yaw, 2 * math.pi)])
    assert abs(err[0]) < 0.006 and abs(err[1]) < 0.006 and abs(err[2]) < 0.002, err
    # an honest covariance: the error is plausible under it, and it is not absurdly loose
    assert float(err @ np.linalg.solve(fix.covariance, err)) < 16.3
    assert math.sqrt(fix.covariance[0, 0]) < 0.01 and math.sqrt(fix.covariance[2, 2]) < 0.005
    assert fix.inlier_fraction > 0.9


def test_covariance_is_consistent_over_random_poses(lidar: LidarModel) -> None:
    """Mean NEES below its 3 degrees of freedom (not overconfident), and above a tenth (not useless)."""
    rng = np.random.default_rng(4)
    loc = localizer()
    nees = []
    for _ in range(40):
        truth = (rng.uniform(-3, 6), rng.uniform(-4, 4), rng.uniform(-math.pi, math.pi))
        pts = lidar.scan(truth, truth).astype(float)
        fix = loc.register(pts, 0.0, 0.05, 0.05, (truth[0] + rng.normal(0, 0.03), truth[1] + rng.normal(0, 0.03),
                                                  truth[2] + rng.normal(0, 0.01)), 0.0, 0.0)
        assert isinstance(fix, PoseFix)
        e = np.array([fix.x - truth[0], fix.y - truth[1], math.remainder(fix.yaw - truth[2], 2 * math.pi)])
        nees.append(float(e @ np.linalg.solve(fix.covariance, e)))
    assert 0.1 < float(np.mean(nees)) < 3.0, np.mean(nees)


def test_people_and_a_ball_machine_are_outliers_not_a_shift(lidar: LidarModel) -> None:
    truth = (0.0, 0.0, math.pi / 2)
    pts = lidar.scan(truth, truth).astype(float)
    rng = np.random.default_rng(1)
    # two people and a ball machine within a few metres (sensor frame: z relative to the sensor)
    blobs = [np.column_stack((rng.normal(cx, 0.15, 300), rng.normal(cy, 0.15, 300), rng.uniform(-1.2, 0.4, 300)))
             for cx, cy in ((2.0, 1.0), (3.0, -1.5), (-2.0, 2.5))]
    fix = localizer().register(np.concatenate([pts, *blobs]), 0.0, 0.05, 0.05, (0.02, -0.02, truth[2]), 0.0, 0.0)
    assert isinstance(fix, PoseFix)
    assert abs(fix.x) < 0.006 and abs(fix.y) < 0.006 and abs(math.remainder(fix.yaw - truth[2], 2 * math.pi)) < 0.002


def test_scans_that_do_not_match_the_map_are_refused_and_counted(lidar: LidarModel) -> None:
    loc = localizer()
    truth = (0.0, 0.0, math.pi / 2)
    pts = lidar.scan(truth, truth).astype(float)
    # a wrong initial pose: 2 m off and turned
    assert isinstance(loc.register(pts, 0.0, 0.05, 0.05, (2.0, 1.5, truth[2] + 0.6), 0.0, 0.0), Refusal)
    # another hall (the points of this one, scaled), clutter everywhere, nothing at all
    assert isinstance(loc.register(1.7 * pts, 0.0, 0.05, 0.05, truth, 0.0, 0.0), Refusal)
    clutter = np.random.default_rng(2).uniform((-5, -5, -1), (5, 5, 1), (4000, 3))
    assert isinstance(loc.register(clutter, 0.0, 0.05, 0.05, truth, 0.0, 0.0), Refusal)
    assert isinstance(loc.register(np.zeros((0, 3)), 0.0, 0.05, 0.05, truth, 0.0, 0.0), Refusal)
    assert sum(loc.refused.values()) == 4 and loc.fixes == 0
    assert isinstance(loc.register(pts, 0.0, 0.05, 0.05, truth, 0.0, 0.0), PoseFix)
    assert loc.fixes == 1


def test_the_filter_fuses_a_fix_and_gates_an_impossible_one() -> None:
    ekf = BaseEkf(pose=(0.0, 0.0, 0.0))
    ekf.P[:3, :3] = np.diag([0.05 ** 2, 0.05 ** 2, 0.02 ** 2])
    R = np.diag([0.003 ** 2, 0.003 ** 2, 0.001 ** 2])
    assert ekf.pose_fix(0.01, 0.04, -0.03, 0.01, R)
    assert abs(ekf.pose[0] - 0.04) < 0.002 and abs(ekf.pose[1] + 0.03) < 0.002 and abs(ekf.pose[2] - 0.01) < 0.001
    assert ekf.P[0, 0] < 0.004 ** 2
    assert not ekf.pose_fix(0.02, 0.5, -0.03, 0.01, R)  # 46 cm from a filter sure to 4 mm
    assert (ekf.fix_updates, ekf.fix_rejected) == (1, 1)
    assert abs(ekf.pose[0] - 0.04) < 0.002


def _rig(world: tuple[float, float, float], driver: tuple[float, float, float]
         ) -> tuple[Harness, ChairWorld, BaseDriverNode]:
    """The sim chair with its LiDAR scanning the hall, and the driver told it starts at ``driver``."""
    h = Harness(seed=5)
    w = h.add(ChairWorld, ChairWorldSettings(with_lidar=True, x=world[0], y=world[1], yaw=world[2]))
    node = h.add(BaseDriverNode, BaseDriverSettings(link=SimMcuSettings(rc_switch="autonomous"),
                                                    initial_x=driver[0], initial_y=driver[1], initial_yaw=driver[2]))
    return h, w, node


def test_the_node_fuses_map_fixes_and_holds_the_pose_while_driving() -> None:
    home = (0.0, 0.0, math.pi / 2)
    h, world, node = _rig(home, home)
    bus = h.bus("test")
    k = node.ctx.keys
    h.run_for(1.0)
    replies = bus.query(k.mode_request, s.ModeRequest(stamp=h.now, mode=s.RobotMode.AUTONOMOUS, requester="ops"))
    h.run_for(0.0)
    assert replies and replies[0].accepted
    goal = bus.publisher(k.base_goal)
    worst = 0.0
    for i in range(300):  # 3 s: 0.6 m along y and back
        goal.put(s.BaseGoal(stamp=h.now, x=0.0, y=0.6 if i < 150 else 0.0, yaw=home[2], arrive_by=h.now + 1.0,
                            flight_id=1))
        h.run_for(0.01)
        st = world.plant.state
        ex, ey, _ = node.ekf.pose
        worst = max(worst, math.hypot(ex - st.x, ey - st.y))
    assert max(st_[2] for st_ in world.trace) > 0.3  # it did drive
    assert node.ekf.fix_updates > 50
    assert worst < 0.01, worst
    assert "map fixes" in node.health().summary


def test_a_wrong_initial_pose_is_refused_never_fused() -> None:
    h, _world, node = _rig((0.0, 0.0, math.pi / 2), (1.2, -0.8, math.pi / 2 + 0.3))
    h.run_for(1.0)
    assert node.map_loc is not None
    assert node.ekf.fix_updates == 0
    assert sum(node.map_loc.refused.values()) >= 15
    x, y, _ = node.ekf.pose
    assert abs(x - 1.2) < 0.01 and abs(y + 0.8) < 0.01
    assert "refused" in node.health().summary


def test_a_chair_put_on_its_mark_by_hand_is_pulled_onto_the_map() -> None:
    """8 cm and 30 mrad off, within the initial pose's stated uncertainty: the fixes correct it."""
    home = (0.0, 0.0, math.pi / 2)
    h, _world, node = _rig(home, (0.06, -0.05, home[2] + 0.03))
    h.run_for(1.0)
    assert node.ekf.fix_updates > 10
    x, y, yaw = node.ekf.pose
    assert abs(x) < 0.005 and abs(y) < 0.005 and abs(yaw - home[2]) < 0.002


def test_a_filter_that_drifted_while_confident_is_relocked() -> None:
    """Knocked 6 cm off with a millimetre covariance: the gate refuses the map, then agreeing fixes relock it."""
    home = (0.0, 0.0, math.pi / 2)
    h, _world, node = _rig(home, home)
    h.run_for(0.5)
    node.ekf.x[0] += 0.06
    node.ekf.P[:3, :3] = np.diag([1e-6, 1e-6, 1e-7])
    h.run_for(0.2)
    assert node.map_loc is not None and node.map_loc.refused["gate"] >= 2
    h.run_for(0.5)
    assert node.ekf.relocks == 1
    x, y, _ = node.ekf.pose
    assert abs(x) < 0.005 and abs(y) < 0.005
    assert "relocks 1" in node.health().summary


def test_a_filter_drifting_on_is_relocked_and_its_speed_distrusted() -> None:
    """A wheel spinning on while the chair stands: the filter drifts at 0.3 m/s, each fix 1.5 cm further
    off than the last. The fixes agree up to that steady drift: the filter is relocked (a constant
    offset rule never fires while the drift lasts) and the wheel speeds are held as slipping."""
    home = (0.0, 0.0, math.pi / 2)
    h, _world, node = _rig(home, home)
    h.run_for(0.5)
    worst = 0.0
    for _ in range(100):  # 1 s of drift
        node.ekf.x[0] += 0.003
        node.ekf.P[:3, :3] = np.diag([1e-6, 1e-6, 1e-7])
        h.run_for(0.01)
        worst = max(worst, abs(node.ekf.pose[0]))
    assert node.ekf.relocks >= 2
    assert worst < 0.12, worst  # without the relock: 0.3 m
    assert node.ekf.slip_events >= 1
    h.run_for(0.5)
    x, y, _ = node.ekf.pose
    assert abs(x) < 0.005 and abs(y) < 0.005


@pytest.mark.slow
def test_a_2m_dash_at_full_acceleration_ends_on_the_map() -> None:
    """Issue 7's figure (``esther bench base``): a 2 m dash planned at the measured limits, the tyres
    slipping, over several seeds: with the LiDAR on the hall map the chair ends within 3 cm of the
    truth (wheels and IMU alone: reported, not gated; a steadily spinning wheel escapes the
    acceleration test)."""
    from esther_stack.commands import base as bench

    out = bench._reach_times(())
    print({k: v for k, v in out.items() if k.startswith("dash")})
    assert out["dash_2m_full_accel_slip_samples_min"] > 100
    assert out["dash_2m_localization_error_final_max_m"] <= 0.03
    assert out["dash_2m_localization_error_max_m"] <= 0.2
