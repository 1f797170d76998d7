"""The camera rig node: frames in, BallDetection out (only when a ball is found), health once a second.

Timer-paced cameras (replay, simulation) are grabbed on the node's scheduler at the frame rate,
which keeps the harness deterministic; device cameras (UVC) block in grab() and are read on a
capture thread that keeps only the newest frame (an overwritten frame counts as dropped). A
camera that fails is closed and reopened with exponential back-off; a bad calibration or
extrinsics file leaves the node up, reporting the file and field in its health, retrying. A frame
identical to the previous one (a frozen camera: sensor noise makes real frames differ) is never
detected on; the rig reports itself frozen and reopens the camera if the freeze lasts.
"""

from __future__ import annotations

import functools
import threading
import time
from collections import deque
from pathlib import Path
from typing import Any, ClassVar

import numpy as np

from esther_camera_rig.backends import make_camera
from esther_camera_rig.camera import (
    CameraDisconnectedError,
    CameraError,
    CameraNotConnectedError,
    EndOfStreamError,
    StereoCamera,
    StereoFrame,
)
from esther_camera_rig.config import load_extrinsics
from esther_camera_rig.detect import FrameResult, StereoDetector
from esther_camera_rig.settings import CameraRigSettings
from esther_camera_rig.zedcalib import Rectification, read_zed_conf
from esther_shared.config import ConfigError
from esther_shared.geometry import Pose
from esther_shared.node import Node, NodeContext, ServiceSettings
from esther_shared.scheduler import Timer
from esther_shared.schemas import BallDetection, DetectionTimings, Health, HealthLevel, SimTruth


def detection_message(rig_id: str, seq: int, stamp: float, res: FrameResult, published: float | None) -> BallDetection:
    """The bus message of a frame's fix (``res.fix`` must be set)."""
    fix = res.fix
    assert fix is not None
    cov = fix.covariance
    return BallDetection(
        rig_id=rig_id, seq=seq, stamp=stamp, published=published,
        position=(float(fix.position[0]), float(fix.position[1]), float(fix.position[2])),
        covariance=tuple(tuple(float(x) for x in row) for row in cov),
        pixel_left=(fix.left.x, fix.left.y), pixel_right=(fix.right.x, fix.right.y),
        radius_px=fix.left.radius, depth=fix.depth,
        timings=DetectionTimings(rectify_ms=res.rectify_ms, detect_ms=res.detect_ms, stereo_ms=res.stereo_ms,
                                 total_ms=res.total_ms),
    )


def build_detector(settings: CameraRigSettings, camera: StereoCamera, base_dir: Path | None = None) -> StereoDetector:
    """Calibration file + extrinsics -> the rig's pipeline. ConfigError names the file and field."""

    def path(p: str) -> Path:
        q = Path(p)
        return base_dir / q if base_dir is not None and not q.is_absolute() else q

    resolution = settings.camera.resolution
    sim_calibration = getattr(camera, "calibration_file", None)
    sim_pose = getattr(camera, "true_pose", None)
    if settings.calibration_file is not None:
        calib_path = path(settings.calibration_file)
    elif sim_calibration is not None:
        calib_path = sim_calibration()
    else:
        raise ConfigError("settings", "calibration_file", "required for a real camera (the ZED's SN<serial>.conf)")
    calib = read_zed_conf(calib_path, resolution)
    pose: Pose
    if settings.extrinsics_file is not None:
        pose = load_extrinsics(path(settings.extrinsics_file)).pose()
    elif sim_pose is not None:
        pose = sim_pose()
    else:
        raise ConfigError("settings", "extrinsics_file", "required (run `esther calibrate rig`)")
    return StereoDetector(Rectification.build(calib), pose, settings.detection, settings.noise, settings.volume,
                          settings.consistency)


class CameraRigNode(Node):
    service: ClassVar[str] = "camera_rig"
    settings_model: ClassVar[type[ServiceSettings]] = CameraRigSettings

    def __init__(self, ctx: NodeContext, settings: ServiceSettings) -> None:
        super().__init__(ctx, settings)
        assert isinstance(settings, CameraRigSettings)
        self.s: CameraRigSettings = settings
        self.rig_id = ctx.instance
        self.camera: StereoCamera | None = None
        self.detector: StereoDetector | None = None
        self.published = 0
        self.frames = 0
        self.dropped = 0
        self.reopens = 0
        self.frozen = 0  # repeated frames seen (never detected on)
        self._repeats = 0
        self._last_sig: bytes | None = None
        self.last_error = ""
        self.state = "starting"
        self._backoff_s = self.s.reopen_initial_s
        self._frame_times: deque[float] = deque(maxlen=256)
        self._timer: Timer | None = None
        self._retry: Timer | None = None
        self._thread: threading.Thread | None = None
        self._thread_stop = threading.Event()
        self._slot: StereoFrame | None = None
        self._slot_lock = threading.Lock()
        self._stopped = False
        self._last_frame_wall = 0.0

    # --- life cycle
    def start(self) -> None:
        self._pub = self.ctx.bus.publisher(self.ctx.keys.detection(self.rig_id))
        if self.s.camera.type == "sim":
            self.ctx.bus.subscribe(self.ctx.keys.sim_truth, self._on_truth)
        self._open()

    def stop(self) -> None:
        self._stopped = True
        self.ctx.log.info("%s", self.health().summary)
        self._stop_capture()
        if self.camera is not None:
            self.camera.close()

    def _on_truth(self, msg: SimTruth, key: str) -> None:
        feed = getattr(self.camera, "feed", None)
        if feed is not None:
            feed(msg)

    def _fail(self, what: str, exc: BaseException, retry: bool = True) -> None:
        self.last_error = f"{what}: {exc}"[:500]
        self.ctx.log.warning("%s (retry in %.1f s)", self.last_error, self._backoff_s)
        self._stop_capture()
        if self.camera is not None:
            try:
                self.camera.close()
            except Exception as close_exc:  # a dying device may fail to close too
                self.ctx.log.debug("close failed: %s", close_exc)
        if retry and not self._stopped:
            self._retry = self.ctx.scheduler.call_later(self._backoff_s, self._open)
            self._backoff_s = min(self._backoff_s * 2.0, self.s.reopen_max_s)

    def _open(self) -> None:
        self._retry = None
        if self._stopped:
            return
        try:
            if self.camera is None:
                self.camera = make_camera(self.s, self.ctx.clock)
            if self.detector is None:
                self.detector = build_detector(self.s, self.camera)
        except ConfigError as exc:
            self.state = "config error"
            self._fail("configuration", exc)
            return
        except (CameraError, OSError, ValueError) as exc:
            self.state = "camera error"
            self._fail("camera", exc)
            return
        try:
            self.camera.connect()
        except (CameraError, OSError) as exc:
            self.state = "camera error"
            self._fail("camera", exc)
            return
        if self.state != "starting":
            self.reopens += 1
            self.ctx.log.info("camera reopened (%d)", self.reopens)
        self.state = "running"
        self._backoff_s = self.s.reopen_initial_s
        if self.camera.pacing == "timer":
            self._timer = self.ctx.scheduler.call_every(1.0 / self.camera.fps, self._tick)
        else:
            self._start_capture()

    # --- timer-paced cameras
    def _tick(self) -> None:
        cam = self.camera
        if cam is None or not cam.connected:
            return
        try:
            frame = cam.grab(self.ctx.clock.now())
        except EndOfStreamError as exc:
            self._stop_capture()
            self.state = "end of recording"
            self.last_error = str(exc)[:500]
            return
        except CameraError as exc:
            self.state = "camera error"
            self._fail("camera", exc)
            return
        self._process(frame)

    # --- device cameras: a capture thread keeps the newest frame
    def _start_capture(self) -> None:
        self._thread_stop.clear()
        self._last_frame_wall = time.monotonic()
        self._thread = threading.Thread(target=self._capture_loop, name=f"capture-{self.rig_id}", daemon=True)
        self._thread.start()
        self._timer = self.ctx.scheduler.call_every(self.s.stall_timeout_ms / 1000.0, self._check_stall)

    def _capture_loop(self) -> None:
        cam = self.camera
        stop = self._thread_stop
        while cam is not None and not stop.is_set():
            try:
                frame = cam.grab()
            except (CameraDisconnectedError, EndOfStreamError, CameraNotConnectedError) as exc:
                if not stop.is_set():
                    self.ctx.scheduler.post(functools.partial(self._on_capture_error, exc))
                return
            except CameraError as exc:  # one bad read: the backend decides when it is a disconnect
                self.last_error = f"camera: {exc}"[:500]
                continue
            self._last_frame_wall = time.monotonic()
            with self._slot_lock:
                if self._slot is not None:
                    self.dropped += 1
                self._slot = frame
            self.ctx.scheduler.post(self._process_slot)

    def _on_capture_error(self, exc: CameraError) -> None:
        if self.state == "running":
            self.state = "camera error"
            self._fail("camera", exc)

    def _check_stall(self) -> None:
        stall_s = time.monotonic() - self._last_frame_wall
        if self.state == "running" and stall_s > max(self.s.stall_timeout_ms / 1000.0, 3.0 / self.s.camera.fps):
            self.state = "camera stalled"
            self._fail("camera", CameraError(f"no frame for {stall_s * 1e3:.0f} ms"))

    def _process_slot(self) -> None:
        with self._slot_lock:
            frame, self._slot = self._slot, None
        if frame is not None:
            self._process(frame)

    def _stop_capture(self) -> None:
        if self._timer is not None:
            self._timer.cancel()
            self._timer = None
        self._thread_stop.set()
        t = self._thread
        if t is not None and t is not threading.current_thread():
            t.join(2.0)
        self._thread = None

    # --- the pipeline
    def _process(self, frame: StereoFrame) -> None:
        det = self.detector
        if det is None:
            return
        if self._is_repeat(frame):
            return
        self.frames += 1
        self._frame_times.append(self.ctx.clock.now())
        res = det.process(frame.left, frame.right, frame.stamp)
        if res.fix is None:
            return
        self._pub.put(detection_message(self.rig_id, frame.seq, frame.stamp, res, self.ctx.clock.now()))
        self.published += 1

    def _is_repeat(self, frame: StereoFrame) -> bool:
        """Whether the frame repeats the last one's pixels (a sparse sample of both eyes). A uniform
        frame (a capped lens, a test pattern) has no noise to tell by and no ball to find: never a repeat."""
        left = frame.left[::7, ::7]
        sig = left.tobytes() + frame.right[::7, ::7].tobytes()
        if sig != self._last_sig or left.min() == left.max():
            self._last_sig = sig
            self._repeats = 0
            if self.state == "camera frozen":
                self.state = "running"
            return False
        self.frozen += 1
        self._repeats += 1
        if self.state == "running":
            self.state = "camera frozen"
            self.last_error = f"camera frozen: frame {frame.seq} repeats the last one's pixels"
            self.ctx.log.warning("%s", self.last_error)
        if self._repeats >= self.s.frozen_reopen_frames:
            self._repeats = 0
            self._fail("camera", CameraError(f"frozen for {self.s.frozen_reopen_frames} frames"))
        return True

    # --- health
    def rate_hz(self) -> float:
        """Frames processed per second over the last 2 s (the achieved rate, not the camera's)."""
        now = self.ctx.clock.now()
        recent = [t for t in self._frame_times if t >= now - 2.0]
        if len(recent) < 2 or recent[-1] <= recent[0]:
            return 0.0
        return (len(recent) - 1) / (recent[-1] - recent[0])

    def health(self) -> Health:
        base = super().health()
        level = {"running": HealthLevel.OK, "end of recording": HealthLevel.DEGRADED}.get(self.state, HealthLevel.ERROR)
        if level == HealthLevel.OK and base.level != HealthLevel.OK:
            level = base.level
        exposure = self.camera.exposure_ms if self.camera is not None else None
        summary = f"{self.state}; {self.frames} frames, {self.published} detections, {self.reopens} reopens"
        ball_frames = getattr(self.camera, "ball_frames", None)
        if ball_frames:
            summary += f", {ball_frames} with the ball in view"
        stale = getattr(self.camera, "stale_frames", None)
        if stale:
            summary += f", {stale} with stale truth"
        if self.frozen:
            summary += f", {self.frozen} frozen"
        return Health(
            stamp=self.ctx.clock.now(), service=self.ctx.service, instance=self.ctx.instance, level=level,
            summary=summary[:200], last_error=(self.last_error or base.last_error)[:500],
            rate_hz=float(np.clip(self.rate_hz(), 0.0, 1e4)), dropped=self.dropped,
            exposure_ms=exposure if exposure is None or exposure >= 0 else None,
        )

    def describe(self) -> dict[str, Any]:
        return {"state": self.state, "frames": self.frames, "published": self.published, "dropped": self.dropped}
