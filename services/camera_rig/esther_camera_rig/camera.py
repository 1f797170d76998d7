"""The stereo camera interface every backend implements (ZED over UVC, replay, simulation).

A backend hands out raw (unrectified) left and right images with the frame's capture stamp: the
middle of the exposure on the court clock, taken from the frame itself (driver buffer time,
recorded timestamps, simulated capture time), never from when processing ends.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass
from types import TracebackType
from typing import Any, ClassVar, Literal

import numpy as np

Image = Any  # an OpenCV image (numpy array); cv2's own typing is looser than numpy's


class CameraError(RuntimeError):
    """A camera that cannot deliver frames; the node reopens it with back-off."""


class CameraNotConnectedError(CameraError):
    pass


class CameraDisconnectedError(CameraError):
    """The device vanished or stopped answering (unplugged, driver reset, stream stalled)."""


class EndOfStreamError(CameraError):
    """A recording has no more frames."""


@dataclass(frozen=True)
class StereoFrame:
    left: Image  # raw BGR, one eye
    right: Image
    stamp: float  # capture time (middle of the exposure), s, court clock
    seq: int
    exposure_ms: float | None = None


def split_side_by_side(frame: Image) -> tuple[Image, Image]:
    """Left and right eye of a ZED side-by-side frame (left eye on the left half)."""
    if frame.ndim == 2:
        frame = np.repeat(frame[:, :, None], 3, axis=2)
    w2 = frame.shape[1]
    if w2 % 2:
        raise CameraError(f"side-by-side frame width {w2} is odd")
    w = w2 // 2
    return frame[:, :w], frame[:, w:]


class StereoCamera(ABC):
    """A stereo camera. Use as a context manager or call connect()/close().

    ``pacing`` says how frames come: "device" backends block in grab() until the sensor delivers
    (the node reads them on a capture thread); "timer" backends produce a frame whenever asked
    (the node asks at the frame rate on its scheduler, which keeps the harness deterministic).
    """

    pacing: ClassVar[Literal["device", "timer"]] = "device"

    def __init__(self, resolution: str, fps: float) -> None:
        self.resolution = resolution
        self.fps = fps
        self._connected = False
        self.exposure_ms: float | None = None

    @property
    def connected(self) -> bool:
        return self._connected

    @abstractmethod
    def connect(self) -> None:
        """Open the device or source; CameraError if it cannot be used."""

    @abstractmethod
    def close(self) -> None:
        """Release the device; safe to call twice."""

    @abstractmethod
    def grab(self, t_request: float | None = None) -> StereoFrame:
        """The next stereo frame. ``t_request``: the court time a timer backend captures at.

        Raises CameraNotConnectedError before connect(), CameraDisconnectedError when the device is gone,
        EndOfStreamError at the end of a recording.
        """

    def _require(self) -> None:
        if not self._connected:
            raise CameraNotConnectedError(f"{type(self).__name__} is not connected")

    def __enter__(self) -> StereoCamera:
        self.connect()
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()
