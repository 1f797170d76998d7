"""Camera backends against one contract: replay, UVC (a fake V4L2 device), the pyzed-style subset."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest

from esther_camera_rig import pyzed as sl
from esther_camera_rig.camera import (
    CameraDisconnectedError,
    CameraError,
    CameraNotConnectedError,
    EndOfStreamError,
    StereoCamera,
)
from esther_camera_rig.replay import ReplayCamera
from esther_camera_rig.uvc import UvcZedCamera
from esther_shared.clock import VirtualClock


class FakeCapture:
    """A V4L2 device as cv2.VideoCapture shows it: side-by-side YUYV frames, properties, failures."""

    def __init__(self, w2: int = 2 * 672, h: int = 376, frames: int = 1000, opened: bool = True) -> None:
        self.props: dict[int, float] = {cv2.CAP_PROP_FRAME_WIDTH: w2, cv2.CAP_PROP_FRAME_HEIGHT: h}
        self.frames, self.opened, self.reads, self.released = frames, opened, 0, False
        self.w2, self.h = w2, h

    def isOpened(self) -> bool:  # noqa: N802 - OpenCV's name
        return self.opened

    def set(self, prop: int, value: float) -> bool:
        if prop in (cv2.CAP_PROP_FRAME_WIDTH, cv2.CAP_PROP_FRAME_HEIGHT):
            return True  # the device keeps its mode
        self.props[prop] = value
        return True

    def get(self, prop: int) -> float:
        return self.props.get(prop, 0.0)

    def read(self) -> tuple[bool, Any]:
        self.reads += 1
        if self.reads > self.frames:
            return False, None
        img = np.zeros((self.h, self.w2, 3), np.uint8)
        img[:, : self.w2 // 2] = 10
        img[:, self.w2 // 2 :] = 200
        return True, img

    def release(self) -> None:
        self.released = True


def contract(cam: StereoCamera, t: float | None = None) -> None:
    with pytest.raises(CameraNotConnectedError):
        cam.grab(t)
    with cam:
        f1 = cam.grab(t)
        f2 = cam.grab(None if t is None else t + 1 / 30)
        assert f1.left.shape == f1.right.shape and f1.left.ndim == 3
        assert f2.seq == f1.seq + 1 and f2.stamp > f1.stamp
    assert not cam.connected
    cam.close()  # twice is fine


def test_replay_folder_uses_the_file_stamps(tmp_path: Path, tools: dict[str, Any]) -> None:
    d = tools["Drawer"]("VGA")
    stamps = tools["write_recording"](tmp_path / "rec", d, tools["ball_path"], 4)
    cam = ReplayCamera(tmp_path / "rec")
    contract(cam)
    with ReplayCamera(tmp_path / "rec") as rc:
        got = [rc.grab().stamp for _ in range(4)]
        with pytest.raises(EndOfStreamError):
            rc.grab()
    assert got == pytest.approx(stamps, abs=1e-6)


def test_replay_folder_with_timestamps_csv_and_loop(tmp_path: Path) -> None:
    rec = tmp_path / "rec"
    rec.mkdir()
    for k in range(3):
        cv2.imwrite(str(rec / f"frame{k:03d}.png"), np.full((20, 40, 3), 50 * k, np.uint8))
    (rec / "timestamps.csv").write_text("name,stamp\nframe000.png,5.0\nframe001.png,5.1\nframe002.png,5.2\n")
    with ReplayCamera(rec, fps=10.0, loop=True) as cam:
        stamps = [cam.grab().stamp for _ in range(5)]
    assert stamps == pytest.approx([5.0, 5.1, 5.2, 5.3, 5.4])
    (rec / "timestamps.csv").write_text("frame000.png,5.0\nframe001.png,4.0\nframe002.png,5.2\n")
    with pytest.raises(CameraError, match="increasing"):
        ReplayCamera(rec).connect()


def test_replay_video_file(tmp_path: Path) -> None:
    path = tmp_path / "rec.avi"
    vw = cv2.VideoWriter(str(path), cv2.VideoWriter.fourcc(*"MJPG"), 30.0, (80, 30))
    for k in range(5):
        vw.write(np.full((30, 80, 3), 40 * k, np.uint8))
    vw.release()
    (tmp_path / "rec.avi.timestamps.csv").write_text("\n".join(f"{7 + k * 0.04}" for k in range(5)) + "\n")
    with ReplayCamera(path) as cam:
        frames = [cam.grab() for _ in range(5)]
        with pytest.raises(EndOfStreamError):
            cam.grab()
    assert [f.stamp for f in frames] == pytest.approx([7.0, 7.04, 7.08, 7.12, 7.16])
    assert frames[0].left.shape == (30, 40, 3)


def test_replay_missing_source() -> None:
    with pytest.raises(CameraError, match="no such"):
        ReplayCamera("/nonexistent/rec").connect()


def test_uvc_contract_mode_exposure_and_stamps() -> None:
    clock = VirtualClock(50.0)
    fake = FakeCapture()
    cam = UvcZedCamera(0, "VGA", 30, exposure_ms=4.0, gain=20.0, clock=clock, capture_factory=lambda dev: fake)
    with cam:
        assert fake.props[cv2.CAP_PROP_AUTO_EXPOSURE] == 1 and fake.props[cv2.CAP_PROP_EXPOSURE] == 40.0
        assert fake.props[cv2.CAP_PROP_GAIN] == 20.0 and fake.props[cv2.CAP_PROP_FPS] == 30
        f1 = cam.grab()
        clock.advance(1 / 30)
        f2 = cam.grab()
    assert fake.released
    assert f1.left.mean() == 10 and f1.right.mean() == 200  # left eye on the left half
    assert f1.stamp == pytest.approx(50.0 - 0.002)  # grab time minus half the exposure (no driver stamp)
    assert f2.seq == f1.seq + 1 and f2.stamp > f1.stamp and cam.exposure_ms == 4.0


def test_uvc_refuses_wrong_mode_and_reports_unplug() -> None:
    with pytest.raises(CameraError, match="offers"):
        UvcZedCamera(0, "FHD", 60)
    cam = UvcZedCamera(0, "FHD", 30, capture_factory=lambda dev: FakeCapture())  # the device gives VGA
    with pytest.raises(CameraError, match="not the ZED"):
        cam.connect()
    with pytest.raises(CameraDisconnectedError):
        UvcZedCamera(0, "VGA", 30, capture_factory=lambda dev: FakeCapture(opened=False)).connect()
    fake = FakeCapture(frames=2)
    cam = UvcZedCamera("/dev/video9", "VGA", 30, capture_factory=lambda dev: fake, read_failures_before_disconnect=3)
    cam.connect()
    cam.grab()
    cam.grab()
    for _ in range(2):
        with pytest.raises(CameraError):
            cam.grab()
    with pytest.raises(CameraDisconnectedError, match="stopped"):
        cam.grab()
    assert not cam.connected and fake.released


def test_pyzed_subset_runs_pyzed_style_code(tmp_path: Path, tools: dict[str, Any], conf_path: Path) -> None:
    d = tools["Drawer"]("VGA")
    stamps = tools["write_recording"](tmp_path / "rec", d, tools["ball_path"], 3)
    cam = sl.Camera(backend=ReplayCamera(tmp_path / "rec"))
    init = sl.InitParameters(camera_resolution=sl.RESOLUTION.VGA, camera_fps=30, calibration_file=str(conf_path))
    assert cam.open(init) == sl.ERROR_CODE.SUCCESS
    left, right = sl.Mat(), sl.Mat()
    got = []
    while cam.grab() == sl.ERROR_CODE.SUCCESS:
        assert cam.retrieve_image(left, sl.VIEW.LEFT) == sl.ERROR_CODE.SUCCESS
        cam.retrieve_image(right, sl.VIEW.RIGHT_UNRECTIFIED)
        got.append(cam.get_timestamp(sl.TIME_REFERENCE.IMAGE).get_nanoseconds())
    assert left.get_data().shape == (376, 672, 4) and right.get_width() == 672
    assert got == pytest.approx([s * 1e9 for s in stamps], abs=2000)  # names keep 6 decimals
    assert cam.grab() == sl.ERROR_CODE.END_OF_SVOFILE_REACHED
    cam.close()
    bad = tmp_path / "SN0.conf"
    bad.write_text("[STEREO]\nBaseline=120\n")
    assert sl.Camera(backend=ReplayCamera(tmp_path / "rec")).open(
        sl.InitParameters(camera_resolution=sl.RESOLUTION.VGA, calibration_file=str(bad))
    ) == sl.ERROR_CODE.INVALID_CALIBRATION_FILE
