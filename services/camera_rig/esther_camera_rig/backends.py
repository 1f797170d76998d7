"""Build the camera a rig's settings name (simulated backends are imported only when asked for)."""

from __future__ import annotations

from pathlib import Path

from esther_camera_rig.camera import StereoCamera
from esther_camera_rig.settings import CameraRigSettings, ReplayCameraSettings, SimCameraSettings, UvcCameraSettings
from esther_shared.clock import Clock


def make_camera(settings: CameraRigSettings, clock: Clock, base_dir: Path | None = None) -> StereoCamera:
    cam = settings.camera
    if isinstance(cam, UvcCameraSettings):
        from esther_camera_rig.uvc import UvcZedCamera

        return UvcZedCamera(cam.device, cam.resolution, cam.fps, exposure_ms=cam.exposure_ms, gain=cam.gain,
                            clock=clock)
    if isinstance(cam, ReplayCameraSettings):
        from esther_camera_rig.replay import ReplayCamera

        src = Path(cam.source)
        if base_dir is not None and not src.is_absolute():
            src = base_dir / src
        c = ReplayCamera(src, fps=cam.fps, start_s=cam.start_s, loop=cam.loop, exposure_ms=cam.exposure_ms)
        c.resolution = cam.resolution
        return c
    if isinstance(cam, SimCameraSettings):
        from esther_camera_rig.sim_camera import SimCamera

        return SimCamera(cam, rig_id=cam.rig or settings.instance, clock=clock)
    raise TypeError(f"unknown camera settings {type(cam).__name__}")
