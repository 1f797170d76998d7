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


def test_device_camera_on_a_capture_thread_drops_stale_frames_and_reopens(
        tmp_path: Path, tools: dict[str, Any], conf_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """A UVC camera (a fake V4L2 device) under the wall-clock scheduler: frames are read on a thread."""
    import threading
    import time

    import cv2

    from esther_camera_rig.uvc import UvcZedCamera
    from esther_shared.bus.memory import MemoryNetwork
    from esther_shared.clock import WallClock
    from esther_shared.runtime import Attached
    from esther_shared.scheduler import ThreadScheduler

    cfg, drawer, _ = recording(tmp_path, tools, conf_path, n=1)
    frame = np.hstack(drawer.pair([]))

    class Device:
        """Delivers frames as fast as asked (so some go stale), then fails for good after 40."""

        def __init__(self) -> None:
            self.reads = 0

        def isOpened(self) -> bool:  # noqa: N802 - OpenCV's name
            return True

        def set(self, prop: int, value: float) -> bool:
            return True

        def get(self, prop: int) -> float:
            return {cv2.CAP_PROP_FRAME_WIDTH: 1344.0, cv2.CAP_PROP_FRAME_HEIGHT: 376.0}.get(prop, 0.0)

        def read(self) -> tuple[bool, Any]:
            self.reads += 1
            time.sleep(0.002)
            if self.reads > 40:
                return False, None
            out = frame.copy()
            out[0, 0, 0] = self.reads % 256  # a sensor's noise: no two frames alike (a repeat is a frozen camera)
            return True, out

        def release(self) -> None:
            pass

    devices: list[Device] = []

    def factory(dev: int | str) -> Device:
        devices.append(Device())
        return devices[-1]

    clock = WallClock()
    monkeypatch.setattr(node_mod, "make_camera",
                        lambda s, c, base_dir=None: UvcZedCamera(0, "VGA", 30, clock=c, capture_factory=factory))
    settings = load_settings(CameraRigSettings, cfg).model_copy(update={"reopen_initial_s": 0.05})
    sched = ThreadScheduler(clock)
    bus = MemoryNetwork().bus("rig", sched, clock)
    attached = Attached(CameraRigNode, settings, bus, sched, clock)
    sched.start()
    started, done = threading.Event(), threading.Event()

    def start() -> None:
        attached.start()
        started.set()

    def stop() -> None:
        attached.stop()
        done.set()

    sched.post(start)
    assert started.wait(5.0)
    deadline = time.monotonic() + 10.0
    node = attached.node
    assert isinstance(node, CameraRigNode)
    while time.monotonic() < deadline and len(devices) < 2:
        time.sleep(0.05)
    sched.post(stop)
    assert done.wait(5.0)
    sched.stop()
    assert len(devices) >= 2 and node.reopens >= 1  # stopped delivering -> closed and opened again
    assert node.frames > 0 and node.frames + node.dropped <= sum(d.reads for d in devices)
    assert "stopped delivering" in node.last_error
