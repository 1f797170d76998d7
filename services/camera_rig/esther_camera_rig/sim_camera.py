"""The simulated stereo camera: the simulated court's renderer, following the world's truth.

The world publishes ``SimTruth`` at ~250 Hz (``keys.sim_truth``); the node hands every sample to
``feed()`` (the harness or a benchmark may call it directly). A frame asked for at court time
``t`` is exposed over ``[t - exposure, t]``; its capture stamp is the middle of that exposure.
When the truth lags (a loaded machine delivers the world's messages tens of ms late) the
exposure ends at the newest truth instead, never earlier than half a frame after the last one:
the frame shows what the world says, with an honest, earlier capture stamp (its extra latency
shows up as capture-to-detection time), rather than a court without the ball. The ball's path inside the exposure is
interpolated between truth samples (ballistic from the nearest earlier one when the next has
not arrived), so motion blur follows the true path.

The rig's clock may be off the court's (the harness gives a rig an ``OffsetClock``): the sensor
exposes at true court time and the rig stamps the frame with its own clock, so a rig whose clock
runs ``offset_s`` ahead stamps every frame ``offset_s`` late, as on a court. ``inject_fault``
makes the camera freeze (the last frame again, with new stamps, as a stalled driver buffer) or
vanish (unplugged: grab and connect fail) for fault-injection tests.
"""

from __future__ import annotations

import tempfile
from bisect import bisect_right
from collections import deque
from pathlib import Path
from typing import ClassVar, Literal

import cv2
import numpy as np

from esther_camera_rig.camera import (
    CameraDisconnectedError,
    CameraError,
    StereoCamera,
    StereoFrame,
    split_side_by_side,
)
from esther_camera_rig.settings import SimCameraSettings
from esther_shared.clock import Clock
from esther_shared.court import GRAVITY_MPS2
from esther_shared.geometry import Pose
from esther_shared.schemas import SimTruth
from esther_sim import render

_G = np.array([0.0, 0.0, -GRAVITY_MPS2])
# Truth older than this (s) no longer says where the ball is: it is treated as not visible.
_MAX_EXTRAPOLATION_S = 0.02
# Truth later than this is a stopped world, not a slow one: frames go on at the requested times.
_MAX_LAG_S = 0.15


def person_walking(t: float) -> tuple[float, float]:
    """A person pacing 4 m back and forth beside the court at 1.2 m/s."""
    phase = (1.2 * t) % 8.0
    return 2.5, -3.0 + (phase if phase < 4.0 else 8.0 - phase)


class SimCamera(StereoCamera):
    pacing: ClassVar[Literal["device", "timer"]] = "timer"

    def __init__(self, settings: SimCameraSettings, rig_id: str, seed: int = 0, clock: Clock | None = None) -> None:
        super().__init__(settings.resolution, settings.fps)
        self.settings = settings
        self.clock = clock
        self.fault: Literal["frozen", "unplugged"] | None = None
        self._last_frame: StereoFrame | None = None
        try:
            rigs = render.load_rigs(settings.layout)
        except (OSError, ValueError) as exc:
            raise CameraError(f"simulated rig layout {settings.layout!r}: {exc}") from None
        match = [r for r in rigs if r.id == rig_id]
        if not match:
            raise CameraError(f"layout {settings.layout!r} has no rig {rig_id!r} (has {[r.id for r in rigs]})")
        self.rig = match[0]
        self.seed = seed
        self.exposure_ms = settings.exposure_ms
        self.renderer: render.StereoRenderer | None = None
        self._truth: deque[tuple[float, np.ndarray, np.ndarray, bool]] = deque(maxlen=128)
        self._stamps: deque[float] = deque(maxlen=128)
        # Frames exposed while the ball was in play but the newest truth was too old to say where
        # it was (the world's messages late on a loaded machine): rendered without the ball.
        self.stale_frames = 0
        # Frames whose exposure saw the ball inside both eyes' images (statistics only: the
        # detector never sees this; published detections / ball frames is the rig's recall).
        self.ball_frames = 0
        self._fov: list[tuple[float, float]] = []
        self._last_end = -float("inf")
        self._seq = 0
        self._conf_dir: tempfile.TemporaryDirectory[str] | None = None
        self.distractors: list[render.Distractor] = []
        if settings.person:
            self.distractors.append(render.Person(person_walking))
        if settings.distractor:
            self.distractors.append(render.OrangeObject((6.0, 3.5)))

    # --- what a real rig gets from its files
    def calibration_file(self) -> Path:
        """The rig's ZED calibration file, written as the simulated camera's factory file."""
        from esther_sim.zedconf import write_zed_conf

        if self._conf_dir is None:
            self._conf_dir = tempfile.TemporaryDirectory(prefix="esther-simzed-")
        path = Path(self._conf_dir.name) / f"SN{self.rig.serial}.conf"
        write_zed_conf(self.rig, path)
        return path

    def true_pose(self) -> Pose:
        return self.rig.pose

    # --- truth
    def feed(self, truth: SimTruth) -> None:
        if self._truth and truth.stamp <= self._truth[-1][0]:
            return
        self._truth.append((truth.stamp, np.asarray(truth.ball_position, dtype=float),
                            np.asarray(truth.ball_velocity, dtype=float), truth.ball_in_play))
        self._stamps.append(truth.stamp)

    def ball_at(self, t: float) -> tuple[np.ndarray, bool]:
        tr = self._truth
        if not tr:
            return np.zeros(3), False
        i = bisect_right(self._stamps, t)
        if i == 0:
            s0, p0, v0, vis = tr[0]
            dt = t - s0
        elif i < len(tr):
            (s0, p0, v0, vis), (s1, p1, v1, vis1) = tr[i - 1], tr[i]
            # Cubic Hermite between two samples: exact for a ballistic arc over a few ms.
            h = s1 - s0
            u = (t - s0) / h
            h00, h10, h01, h11 = 2 * u**3 - 3 * u**2 + 1, u**3 - 2 * u**2 + u, -2 * u**3 + 3 * u**2, u**3 - u**2
            return h00 * p0 + h10 * h * v0 + h01 * p1 + h11 * h * v1, vis and vis1
        else:
            s0, p0, v0, vis = tr[-1]
            dt = t - s0
        if abs(dt) > _MAX_EXTRAPOLATION_S:
            return p0, False
        return p0 + v0 * dt + 0.5 * _G * dt * dt, vis

    # --- faults
    def inject_fault(self, fault: Literal["frozen", "unplugged"] | None) -> None:
        """Start a fault (None ends it): ``frozen`` repeats the last frame's pixels under new
        stamps and sequence numbers; ``unplugged`` fails every grab and connect."""
        self.fault = fault
        self._last_frame = None

    def clock_offset_s(self) -> float:
        """How far the rig's clock runs ahead of the court's (an OffsetClock's offset; else 0)."""
        return float(getattr(self.clock, "offset_s", 0.0))

    # --- camera
    def connect(self) -> None:
        if self.fault == "unplugged":
            raise CameraError(f"rig {self.rig.id}: no ZED on the USB bus (unplugged)")
        if self.renderer is None:
            # The node detects on a frame before it grabs the next: the renderer's own buffers do.
            self.renderer = render.StereoRenderer(self.rig, self.resolution, seed=self.seed, reuse_frames=True,
                                                  cache_dir=self.settings.render_cache)
        self._connected = True

    def close(self) -> None:
        self._connected = False

    def _in_both_eyes(self, p: np.ndarray, margin_px: float = 3.0) -> bool:
        """Whether the ball's centre projects inside both images (``margin_px`` in), within the
        lens's field of view (the distortion polynomial folds far-off points back into the image)."""
        assert self.renderer is not None
        if not self._fov:
            for view in self.renderer.views:
                w, h = view.cam.size
                corners = np.array([[0, 0], [w - 1, 0], [0, h - 1], [w - 1, h - 1]], float).reshape(-1, 1, 2)
                n = cv2.undistortPoints(corners, view.cam.K, view.cam.dist).reshape(-1, 2)
                self._fov.append((float(np.abs(n[:, 0]).max()), float(np.abs(n[:, 1]).max())))
        for view, (fx, fy) in zip(self.renderer.views, self._fov, strict=True):
            pc = view.world_to_cam.apply(np.asarray(p, dtype=float))
            if pc[2] <= 0.1 or abs(pc[0] / pc[2]) > fx or abs(pc[1] / pc[2]) > fy:
                return False
            px, _ = cv2.projectPoints(pc.reshape(1, 1, 3), np.zeros(3), np.zeros(3), view.cam.K, view.cam.dist)
            if not self.renderer.in_image(px.reshape(2), margin_px):
                return False
        return True

    def grab(self, t_request: float | None = None) -> StereoFrame:
        """The frame exposed up to ``t_request``; its pixels are valid until the next grab (copy to keep)."""
        self._require()
        if t_request is None:
            raise CameraError("a simulated camera captures at a court time: pass t_request")
        assert self.renderer is not None
        if self.fault == "unplugged":
            self._connected = False
            raise CameraDisconnectedError(f"rig {self.rig.id}: the camera is gone (unplugged)")
        offset = self.clock_offset_s()
        if self.fault == "frozen" and self._last_frame is not None:
            last = self._last_frame
            self._seq += 1
            return StereoFrame(last.left, last.right, t_request - self.settings.exposure_ms / 2000.0, self._seq,
                               last.exposure_ms)
        t_request -= offset  # the court time the sensor exposes at
        exp_s = self.settings.exposure_ms / 1000.0
        t_end = t_request
        if self._truth:
            newest, in_play = self._truth[-1][0], self._truth[-1][3]
            if t_request - _MAX_LAG_S < newest < t_request:
                t_end = min(t_request, max(newest, self._last_end + 0.5 / self.fps))
            if in_play and newest < t_end - _MAX_EXTRAPOLATION_S:
                self.stale_frames += 1
        self._last_end = t_end
        t_capture = t_end - exp_s / 2.0
        frame = self.renderer.render(t_capture, self.ball_at, exp_s, self.distractors)
        p, visible = self.ball_at(t_capture)
        if visible and self._in_both_eyes(p):
            self.ball_frames += 1
        left, right = split_side_by_side(frame)
        self._seq += 1
        out = StereoFrame(left, right, t_capture + offset, self._seq, self.settings.exposure_ms)
        if self.fault == "frozen":  # the frame the camera will go on repeating (its buffers are reused)
            self._last_frame = StereoFrame(left.copy(), right.copy(), out.stamp, out.seq, out.exposure_ms)
        return out
