"""The camera rig node in the deterministic harness: detections with capture stamps, health, faults."""

from __future__ import annotations

from pathlib import Path
from typing import Any, ClassVar, Literal

import numpy as np
import pytest
from typer.testing import CliRunner

import esther_camera_rig.node as node_mod
from esther_camera_rig.camera import CameraDisconnectedError, StereoCamera, StereoFrame
from esther_camera_rig.node import CameraRigNode
from esther_camera_rig.settings import CameraRigSettings
from esther_shared.config import load_settings
from esther_shared.keys import Keys
from esther_shared.schemas import BallDetection, Health, HealthLevel, decode
from esther_stack.harness import Harness


def recording(tmp_path: Path, tools: dict[str, Any], conf: Path, n: int = 24) -> tuple[Path, Any, list[float]]:
    d = tools["Drawer"]("VGA")
    stamps = tools["write_recording"](tmp_path / "rec", d, tools["ball_path"], n)
    return tools["write_rig_config"](tmp_path, d, tmp_path / "rec", conf), d, stamps


def test_node_publishes_detections_with_frame_stamps_and_health(tmp_path: Path, tools: dict[str, Any],
                                                               conf_path: Path) -> None:
    cfg, _, stamps = recording(tmp_path, tools, conf_path)
    settings = load_settings(CameraRigSettings, cfg)
    h = Harness(seed=1)
    keys = Keys()
    dets: list[BallDetection] = []
    health: list[Health] = []
    obs = h.bus("observer")
    obs.subscribe(keys.detection("rig1"), lambda m, k: dets.append(m))
    obs.subscribe(keys.health("camera_rig", "rig1"), lambda m, k: health.append(m))
    node = h.add(CameraRigNode, settings)
    h.run_for(2.5)
    h.stop()
    assert node.frames == 24 and node.state == "end of recording"
    assert len(dets) >= 8
    for m in dets:
        assert m.stamp in stamps  # the frame's capture stamp, not the (virtual) processing time
        truth = tools["ball_path"](m.stamp)[0]
        assert np.linalg.norm(np.asarray(m.position) - truth) < 0.1
        assert m.rig_id == "rig1" and m.timings.total_ms > 0 and m.radius_px and m.depth
        assert m.published is not None
    assert [m.seq for m in dets] == sorted(m.seq for m in dets)
    assert health[0].rate_hz == pytest.approx(30.0, rel=0.05) and health[0].dropped == 0
    assert health[-1].level == HealthLevel.DEGRADED and "end of recording" in health[-1].summary


class FlakyCamera(StereoCamera):
    """Fails to open twice, delivers 5 frames, then 'unplugs'; opens again afterwards."""

    pacing: ClassVar[Literal["device", "timer"]] = "timer"

    def __init__(self) -> None:
        super().__init__("VGA", 30.0)
        self.opens = self.attempts = self.frames = 0

    def connect(self) -> None:
        self.attempts += 1
        if self.attempts <= 2:
            raise CameraDisconnectedError("no device /dev/video0")
        self.opens += 1
        self.frames = 0
        self._connected = True

    def close(self) -> None:
        self._connected = False

    def grab(self, t_request: float | None = None) -> StereoFrame:
        self._require()
        self.frames += 1
        if self.frames > 5 and self.opens == 1:
            raise CameraDisconnectedError("device unplugged")
        img = np.zeros((376, 672, 3), np.uint8)
        return StereoFrame(img, img, float(t_request or 0.0), self.frames)


def test_dead_camera_is_reopened_with_backoff_and_reported(tmp_path: Path, tools: dict[str, Any], conf_path: Path,
                                                           monkeypatch: pytest.MonkeyPatch) -> None:
    cfg, _, _ = recording(tmp_path, tools, conf_path, n=1)
    cam = FlakyCamera()
    monkeypatch.setattr(node_mod, "make_camera", lambda s, clock, base_dir=None: cam)
    settings = load_settings(CameraRigSettings, cfg)
    h = Harness(seed=2)
    health: list[Health] = []
    h.bus("observer").subscribe(Keys().health("camera_rig", "rig1"), lambda m, k: health.append(m))
    node = h.add(CameraRigNode, settings)
    h.run_for(1.6)
    assert cam.attempts == 3 and node.state == "running"  # at 0 s, then after 0.5 s and 1 s of back-off
    assert any(x.level == HealthLevel.ERROR and "no device" in x.last_error for x in health)
    h.run_for(2.0)
    h.stop()
    assert cam.opens == 2 and node.reopens >= 1
    assert any("unplugged" in x.last_error for x in health)


def test_corrupt_calibration_file_is_reported_not_fatal(tmp_path: Path, tools: dict[str, Any],
                                                        conf_path: Path) -> None:
    cfg, _, _ = recording(tmp_path, tools, conf_path, n=1)
    conf_path.write_text(conf_path.read_text().replace("fx=371.0", "fx=oops", 1))
    h = Harness(seed=3)
    health: list[Health] = []
    h.bus("observer").subscribe(Keys().health("camera_rig", "rig1"), lambda m, k: health.append(m))
    node = h.add(CameraRigNode, load_settings(CameraRigSettings, cfg))
    h.run_for(2.5)
    h.stop()
    assert node.state == "config error" and node.frames == 0
    assert health and health[-1].level == HealthLevel.ERROR
    assert str(conf_path) in health[-1].last_error and "LEFT_CAM_VGA.fx" in health[-1].last_error


def test_esther_detect_writes_replayable_jsonl(tmp_path: Path, tools: dict[str, Any], conf_path: Path) -> None:
    from esther_stack.cli import app

    cfg, _, stamps = recording(tmp_path, tools, conf_path, n=16)
    out = tmp_path / "det.jsonl"
    r = CliRunner().invoke(app, ["detect", str(tmp_path / "rec"), "--rig-config", str(cfg), "--out", str(out)])
    assert r.exit_code == 0, r.output
    lines = out.read_bytes().splitlines()
    assert len(lines) >= 5
    for line in lines:
        m = decode(BallDetection, line)
        assert m.stamp in stamps and m.rig_id == "rig1"
    bad = tmp_path / "bad.yaml"
    bad.write_text("camera: {type: replay, source: x}\ndetection: {shrink: 7}\n")
    r = CliRunner().invoke(app, ["detect", str(tmp_path / "rec"), "--rig-config", str(bad), "--out", str(out)])
    assert r.exit_code == 2 and "detection.shrink" in r.output
