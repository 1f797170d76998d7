"""Both calibrations end to end on frames rendered by the simulated court (slow: FHD rendering)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import yaml
from typer.testing import CliRunner

from esther_camera_rig.config import load_extrinsics
from esther_shared.geometry import rotation_angle

render = pytest.importorskip("esther_sim.render")


@pytest.mark.slow
def test_calibrate_rig_then_noise_on_the_simulated_court(tmp_path: Path) -> None:
    from esther_stack.cli import app

    cfg = tmp_path / "rigs" / "rig3.yaml"
    r = CliRunner().invoke(app, ["calibrate", "rig", "--rig", "rig3", "--sim", "--rig-config", str(cfg),
                                 "--frames", "3"])
    assert r.exit_code == 0, r.output
    truth = next(x for x in render.load_rigs("court") if x.id == "rig3").pose
    ext = load_extrinsics(tmp_path / "rigs" / "rig3.extrinsics.yaml")
    assert np.linalg.norm(ext.pose().t - truth.t) < 0.05
    assert np.degrees(rotation_angle(ext.pose().R.T @ truth.R)) < 0.3
    assert ext.reprojection_error_px is not None and ext.reprojection_error_px < 0.5 and ext.created
    data = yaml.safe_load(cfg.read_text())
    assert data["extrinsics_file"].endswith("rig3.extrinsics.yaml") and data["camera"]["type"] == "sim"

    # The same box, as a recording on disk, through the path a real rig takes (--source, --box).
    import cv2

    from esther_sim.render_box import load_box_layout as load_sim_box

    srig = next(x for x in render.load_rigs("court") if x.id == "rig3")
    box_file = tmp_path / "rigs" / "rig3.box.yaml"
    renderer = render.StereoRenderer(srig, "FHD", seed=9, scene=render.scene_with_box(load_sim_box(box_file)))
    rec = tmp_path / "boxrec"
    rec.mkdir()
    for k in range(2):
        cv2.imwrite(str(rec / f"{10 + k / 30:.6f}.png"), renderer.render(10 + k / 30))
    out = tmp_path / "from_recording.yaml"
    r = CliRunner().invoke(app, ["calibrate", "rig", "--rig", "rig3", "--rig-config", str(cfg), "--source", str(rec),
                                 "--box", str(box_file), "--out", str(out)])
    assert r.exit_code == 0, r.output
    pose = load_extrinsics(out).pose()
    assert np.linalg.norm(pose.t - truth.t) < 0.05
    r = CliRunner().invoke(app, ["calibrate", "noise", "--rig", "rig3", "--sim", "--rig-config", str(cfg),
                                 "--resolution", "HD"])
    assert r.exit_code == 0, r.output
    noise = yaml.safe_load(cfg.read_text())["noise"]
    depth, lateral = noise["depth"], noise["lateral"]
    D = 8.0
    assert np.polyval(depth, D) > 20 * np.polyval(lateral, D) > 0  # depth dominates


RIG_IDS = [r.id for r in render.load_rigs("court")]


@pytest.fixture(scope="module")
def calibrated(tmp_path_factory: pytest.TempPathFactory) -> dict[str, tuple[Path, str]]:
    """Every rig calibrated by `esther calibrate rig --sim`, two at a time (one per core: each traces
    its FHD views for ~20 s). Rig id -> (folder, the command's output)."""
    import subprocess
    import sys
    from concurrent.futures import ThreadPoolExecutor

    root = tmp_path_factory.mktemp("calibrated")

    def one(rig_id: str) -> tuple[str, tuple[Path, str]]:
        cfg = root / f"{rig_id}.yaml"
        r = subprocess.run([sys.executable, "-m", "esther_stack", "calibrate", "rig", "--rig", rig_id, "--sim",
                            "--rig-config", str(cfg), "--frames", "2"], capture_output=True, text=True, timeout=600,
                           check=False)
        assert r.returncode == 0, r.stdout + r.stderr[-2000:]
        return rig_id, (root, r.stdout)

    with ThreadPoolExecutor(max_workers=2) as pool:
        return dict(pool.map(one, RIG_IDS))


@pytest.mark.slow
@pytest.mark.parametrize("rig_id", RIG_IDS)
def test_calibration_recovers_every_rig_within_1_cm_and_0_2_deg(calibrated: dict[str, tuple[Path, str]],
                                                                rig_id: str) -> None:
    # Issue 4's goal, with a margin: each of the court's six rigs, FHD, the box 7 m in front of it.
    # Each eye alone was 0.5-1.6 cm off (rig3 1.0 cm after averaging them, the same from 5 frames
    # or 60): a bias, not noise. Now ~1 mm, and the eyes agree to ~2 mm through the factory R, T.
    import re

    folder, output = calibrated[rig_id]
    truth = next(x for x in render.load_rigs("court") if x.id == rig_id).pose
    pose = load_extrinsics(folder / f"{rig_id}.extrinsics.yaml").pose()
    assert np.linalg.norm(pose.t - truth.t) < 0.004
    assert np.degrees(rotation_angle(pose.R.T @ truth.R)) < 0.04
    gap = re.search(r"left_right_disagreement_m: ([0-9.]+)", output)
    assert gap is not None and float(gap.group(1)) < 0.005, output
