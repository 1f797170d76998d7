"""A ZED2/ZED2i as the UVC device it is: side-by-side frames through cv2.VideoCapture (V4L2).

Without the ZED SDK the camera is a plain webcam delivering YUYV side-by-side frames at
(2 x width) x height. Exposure and gain go through V4L2 controls where OpenCV exposes them
(``CAP_PROP_AUTO_EXPOSURE``: 1 manual / 3 auto on V4L2; ``CAP_PROP_EXPOSURE`` in units of 100 µs).
The capture stamp is the driver's buffer time (``CAP_PROP_POS_MSEC``, CLOCK_MONOTONIC on V4L2)
carried onto the court clock, minus half the exposure; when the driver gives none, the grab time.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any, ClassVar, Literal

import cv2

from esther_camera_rig.camera import (
    CameraDisconnectedError,
    CameraError,
    StereoCamera,
    StereoFrame,
    split_side_by_side,
)
from esther_camera_rig.zedcalib import FPS_MODES, RESOLUTIONS
from esther_shared.clock import Clock, WallClock

CaptureFactory = Callable[[int | str], Any]  # returns a cv2.VideoCapture-like object


def _open_v4l2(device: int | str) -> Any:
    return cv2.VideoCapture(device, cv2.CAP_V4L2)


class UvcZedCamera(StereoCamera):
    pacing: ClassVar[Literal["device", "timer"]] = "device"

    def __init__(self, device: int | str, resolution: str = "FHD", fps: float = 30.0, *,
                 exposure_ms: float | None = None, gain: float | None = None, clock: Clock | None = None,
                 capture_factory: CaptureFactory = _open_v4l2, read_failures_before_disconnect: int = 5) -> None:
        res = resolution.upper()
        if res not in RESOLUTIONS:
            raise CameraError(f"unknown ZED resolution {resolution!r}")
        if int(fps) not in FPS_MODES[res]:
            raise CameraError(f"the ZED offers {FPS_MODES[res]} fps at {res}, not {fps}")
        super().__init__(res, fps)
        self.device = device
        self.requested_exposure_ms = exposure_ms
        self.gain = gain
        self.clock = clock or WallClock()
        self._factory = capture_factory
        self._cap: Any = None
        self._seq = 0
        self._failures = 0
        self._max_failures = read_failures_before_disconnect

    def connect(self) -> None:
        cap = self._factory(self.device)
        if cap is None or not cap.isOpened():
            raise CameraDisconnectedError(f"cannot open video device {self.device!r}")
        w, h = RESOLUTIONS[self.resolution]
        cap.set(cv2.CAP_PROP_FOURCC, cv2.VideoWriter.fourcc(*"YUYV"))
        cap.set(cv2.CAP_PROP_FRAME_WIDTH, 2 * w)
        cap.set(cv2.CAP_PROP_FRAME_HEIGHT, h)
        cap.set(cv2.CAP_PROP_FPS, self.fps)
        cap.set(cv2.CAP_PROP_BUFFERSIZE, 1)  # the newest frame, not a queue of stale ones
        got_w, got_h = int(cap.get(cv2.CAP_PROP_FRAME_WIDTH)), int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT))
        if (got_w, got_h) != (2 * w, h):
            cap.release()
            raise CameraError(
                f"device {self.device!r} gives {got_w}x{got_h}, not the ZED's {2 * w}x{h} ({self.resolution})")
        if self.requested_exposure_ms is not None:
            cap.set(cv2.CAP_PROP_AUTO_EXPOSURE, 1)  # V4L2 manual
            cap.set(cv2.CAP_PROP_EXPOSURE, self.requested_exposure_ms * 10.0)  # units of 100 µs
        else:
            cap.set(cv2.CAP_PROP_AUTO_EXPOSURE, 3)
        if self.gain is not None:
            cap.set(cv2.CAP_PROP_GAIN, self.gain)
        self._cap = cap
        self._failures = 0
        self._connected = True
        self._read_exposure()

    def _read_exposure(self) -> None:
        v = float(self._cap.get(cv2.CAP_PROP_EXPOSURE)) if self._cap is not None else 0.0
        self.exposure_ms = v / 10.0 if v > 0 else self.requested_exposure_ms

    def close(self) -> None:
        if self._cap is not None:
            try:
                self._cap.release()
            finally:
                self._cap = None
        self._connected = False

    def grab(self, t_request: float | None = None) -> StereoFrame:
        self._require()
        ok, frame = self._cap.read()
        t_grab = self.clock.now()
        mono = time.monotonic()
        if not ok or frame is None:
            self._failures += 1
            if self._failures >= self._max_failures:
                self.close()
                raise CameraDisconnectedError(f"video device {self.device!r} stopped delivering frames")
            raise CameraError(f"video device {self.device!r}: frame read failed ({self._failures})")
        self._failures = 0
        stamp = t_grab
        pos_ms = float(self._cap.get(cv2.CAP_PROP_POS_MSEC) or 0.0)
        age = mono - pos_ms / 1000.0
        if pos_ms > 0 and 0.0 <= age < 1.0:  # a plausible monotonic buffer time: use it
            stamp = t_grab - age
        if self._seq % 30 == 0:
            self._read_exposure()
        if self.exposure_ms:
            stamp -= self.exposure_ms / 2000.0
        left, right = split_side_by_side(frame)
        w, h = RESOLUTIONS[self.resolution]
        if left.shape[:2] != (h, w):
            raise CameraError(f"frame of {frame.shape[1]}x{frame.shape[0]} is not {self.resolution} side by side")
        self._seq += 1
        return StereoFrame(left, right, stamp, self._seq, self.exposure_ms)
