"""The small part of the ZED SDK's Python API (``pyzed.sl``) that detection code uses, on our backends.

Code written as ``import pyzed.sl as sl`` runs with ``import esther_camera_rig.pyzed as sl``::

    cam = sl.Camera()
    init = sl.InitParameters(camera_resolution=sl.RESOLUTION.HD1080, camera_fps=30)
    if cam.open(init) != sl.ERROR_CODE.SUCCESS: ...
    left, right = sl.Mat(), sl.Mat()
    while cam.grab() == sl.ERROR_CODE.SUCCESS:
        cam.retrieve_image(left, sl.VIEW.LEFT)         # rectified, as the SDK gives it
        t_ns = cam.get_timestamp(sl.TIME_REFERENCE.IMAGE).get_nanoseconds()

Images are BGRA like the SDK's (``Mat.get_data()``), rectified with the factory calibration;
``VIEW.LEFT_UNRECTIFIED`` / ``RIGHT_UNRECTIFIED`` give the raw eyes. The backend is a UVC ZED
(``InitParameters.input`` unset: the first video device), a recording (``set_from_svo_file``:
here a side-by-side video or image folder), or any StereoCamera passed to ``Camera(backend=)``.
"""

from __future__ import annotations

import enum
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from esther_camera_rig.camera import CameraError, EndOfStreamError, StereoCamera, StereoFrame
from esther_camera_rig.zedcalib import Rectification, read_zed_conf
from esther_shared.config import ConfigError


class ERROR_CODE(enum.Enum):  # noqa: N801 - the SDK's names
    SUCCESS = 0
    FAILURE = 1
    CAMERA_NOT_DETECTED = 2
    INVALID_CALIBRATION_FILE = 3
    END_OF_SVOFILE_REACHED = 4
    CAMERA_NOT_INITIALIZED = 5


class RESOLUTION(enum.Enum):
    HD2K = "2K"
    HD1080 = "FHD"
    HD720 = "HD"
    VGA = "VGA"


class VIEW(enum.Enum):
    LEFT = "left"
    RIGHT = "right"
    LEFT_UNRECTIFIED = "left_raw"
    RIGHT_UNRECTIFIED = "right_raw"
    SIDE_BY_SIDE = "sbs"


class TIME_REFERENCE(enum.Enum):  # noqa: N801
    IMAGE = 0
    CURRENT = 1


class Timestamp:
    def __init__(self, seconds: float) -> None:
        self._ns = round(seconds * 1e9)

    def get_nanoseconds(self) -> int:
        return self._ns

    def get_microseconds(self) -> int:
        return self._ns // 1000

    def get_milliseconds(self) -> int:
        return self._ns // 1_000_000

    def get_seconds(self) -> float:
        return self._ns / 1e9


class Mat:
    def __init__(self) -> None:
        self._data: np.ndarray = np.zeros((0, 0, 4), np.uint8)

    def get_data(self) -> np.ndarray:
        return self._data

    def get_width(self) -> int:
        return int(self._data.shape[1])

    def get_height(self) -> int:
        return int(self._data.shape[0])


class InitParameters:
    def __init__(self, camera_resolution: RESOLUTION = RESOLUTION.HD1080, camera_fps: int = 30,
                 calibration_file: str | None = None, device: int | str = 0) -> None:
        self.camera_resolution = camera_resolution
        self.camera_fps = camera_fps
        self.optional_settings_path = calibration_file  # the SDK's folder of SN<serial>.conf; here the file
        self.device = device
        self.svo_input: str | None = None

    def set_from_svo_file(self, path: str) -> None:
        self.svo_input = path


class Camera:
    def __init__(self, backend: StereoCamera | None = None) -> None:
        self._backend = backend
        self._frame: StereoFrame | None = None
        self._rect: Rectification | None = None
        self._open = False

    def open(self, init: InitParameters | None = None) -> ERROR_CODE:
        init = init or InitParameters()
        res = init.camera_resolution.value
        if self._backend is None:
            try:
                if init.svo_input is not None:
                    from esther_camera_rig.replay import ReplayCamera

                    self._backend = ReplayCamera(init.svo_input, fps=init.camera_fps)
                else:
                    from esther_camera_rig.uvc import UvcZedCamera

                    self._backend = UvcZedCamera(init.device, res, init.camera_fps)
            except CameraError:
                return ERROR_CODE.CAMERA_NOT_DETECTED
        if init.optional_settings_path:
            try:
                self._rect = Rectification.build(read_zed_conf(Path(init.optional_settings_path), res))
            except ConfigError:
                return ERROR_CODE.INVALID_CALIBRATION_FILE
        try:
            self._backend.connect()
        except CameraError:
            return ERROR_CODE.CAMERA_NOT_DETECTED
        self._open = True
        return ERROR_CODE.SUCCESS

    def is_opened(self) -> bool:
        return self._open

    def grab(self, runtime_parameters: Any = None) -> ERROR_CODE:
        if not self._open or self._backend is None:
            return ERROR_CODE.CAMERA_NOT_INITIALIZED
        try:
            self._frame = self._backend.grab()
        except EndOfStreamError:
            return ERROR_CODE.END_OF_SVOFILE_REACHED
        except CameraError:
            return ERROR_CODE.CAMERA_NOT_DETECTED
        return ERROR_CODE.SUCCESS

    def retrieve_image(self, mat: Mat, view: VIEW = VIEW.LEFT) -> ERROR_CODE:
        f = self._frame
        if f is None:
            return ERROR_CODE.FAILURE
        if view == VIEW.SIDE_BY_SIDE:
            img = np.hstack([f.left, f.right])
        elif view in (VIEW.LEFT_UNRECTIFIED, VIEW.RIGHT_UNRECTIFIED):
            img = f.left if view == VIEW.LEFT_UNRECTIFIED else f.right
        else:
            img = f.left if view == VIEW.LEFT else f.right
            if self._rect is not None:
                lo, ro = self._rect.rectify(f.left, f.right)
                img = lo if view == VIEW.LEFT else ro
        mat._data = cv2.cvtColor(img, cv2.COLOR_BGR2BGRA)
        return ERROR_CODE.SUCCESS

    def get_timestamp(self, reference: TIME_REFERENCE = TIME_REFERENCE.IMAGE) -> Timestamp:
        if reference == TIME_REFERENCE.IMAGE and self._frame is not None:
            return Timestamp(self._frame.stamp)
        import time

        return Timestamp(time.time())

    def get_exposure_ms(self) -> float | None:
        return self._backend.exposure_ms if self._backend is not None else None

    def close(self) -> None:
        if self._backend is not None:
            self._backend.close()
        self._open = False
