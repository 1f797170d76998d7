"""The camera rig service's settings (one YAML per rig: ``esther service camera_rig --config rig1.yaml``).

Relative paths are relative to the working directory of the process (the CLI commands that take
``--rig-config`` resolve them against the config file's folder instead).
"""

from __future__ import annotations

from typing import Annotated, Literal

from pydantic import BaseModel, ConfigDict, Field

from esther_camera_rig.config import ConsistencySettings, CourtVolume, DetectionSettings, NoiseModel
from esther_shared.node import ServiceSettings

Resolution = Literal["2K", "FHD", "HD", "VGA"]


class UvcCameraSettings(BaseModel):
    """A ZED2/ZED2i on USB through V4L2 (no ZED SDK needed)."""

    model_config = ConfigDict(extra="forbid")

    type: Literal["uvc"] = "uvc"
    device: int | str = Field(default=0, description="V4L2 index or /dev/videoN path")
    resolution: Resolution = "FHD"
    # 30 fps is the ZED2's FHD maximum (ESTHER ran 25 Hz).
    fps: float = 30.0
    # Short exposures keep a 20 m/s ball's blur to a few cm; None leaves auto exposure on.
    exposure_ms: float | None = Field(default=None, gt=0.0, le=100.0)
    gain: float | None = Field(default=None, ge=0.0, le=100.0)


class ReplayCameraSettings(BaseModel):
    """A recorded side-by-side video or image folder (see replay.py for its timestamps)."""

    model_config = ConfigDict(extra="forbid")

    type: Literal["replay"] = "replay"
    source: str
    resolution: Resolution = "FHD"
    fps: float = Field(default=30.0, gt=0.0)
    start_s: float = 0.0
    loop: bool = False
    exposure_ms: float | None = None


class SimCameraSettings(BaseModel):
    """The simulated court's renderer, following the world's truth (simulation only)."""

    model_config = ConfigDict(extra="forbid")

    type: Literal["sim"] = "sim"
    layout: str = Field(default="court", description="rig layout of the simulated court: name or path")
    rig: str | None = Field(default=None, description="rig of the layout (default: the instance)")
    # HD: the smallest mode in which a ball 15 m away is still ~2.5 px across (VGA: 1.2 px, lost to
    # the orange threshold); six simulated HD rigs render and detect within real time on two cores.
    resolution: Resolution = "HD"
    fps: float = Field(default=30.0, gt=0.0, le=100.0)
    exposure_ms: float = Field(default=2.0, gt=0.0, le=50.0)
    person: bool = False
    distractor: bool = False
    # Tracing a rig's static hall takes seconds at HD (six rigs starting at once on two cores:
    # ~30 s); kept here it loads in a fraction of that on the next run. None: $ESTHER_RENDER_CACHE
    # if set, else traced every time.
    render_cache: str | None = "~/.cache/esther/render"


CameraSettings = Annotated[UvcCameraSettings | ReplayCameraSettings | SimCameraSettings, Field(discriminator="type")]


class CameraRigSettings(ServiceSettings):
    camera: CameraSettings = Field(default_factory=UvcCameraSettings)
    calibration_file: str | None = Field(
        default=None, description="the ZED factory file SN<serial>.conf (simulated cameras bring their own)")
    extrinsics_file: str | None = Field(
        default=None, description="written by `esther calibrate rig`; simulated cameras fall back to the truth")
    detection: DetectionSettings = Field(default_factory=DetectionSettings)
    noise: NoiseModel = Field(default_factory=NoiseModel)
    volume: CourtVolume = Field(default_factory=CourtVolume)
    consistency: ConsistencySettings = Field(default_factory=ConsistencySettings)
    # Reopen a dead camera after 0.5 s, doubling to 8 s: fast after a glitch, quiet when unplugged.
    reopen_initial_s: float = Field(default=0.5, gt=0.0)
    reopen_max_s: float = Field(default=8.0, gt=0.0)
    # No frame for this long from a device camera counts as a stall (3 frames at 25 fps).
    stall_timeout_ms: float = Field(default=120.0, gt=0.0)
    # A sensor's noise makes two frames never identical: a repeat is a frozen camera (a stalled
    # driver buffer handed out again), never detected on; this many in a row (1 s at 25 fps)
    # and the camera is closed and reopened.
    frozen_reopen_frames: int = Field(default=25, ge=1)
