"""Replay of a recorded side-by-side video file or image folder, with its timestamps.

Timestamps, first found wins:
- a ``timestamps.csv`` beside the images (or ``<video>.timestamps.csv``): ``name,stamp`` rows for a
  folder, one ``stamp`` per line (frame order) for a video; stamps are court-clock seconds of the
  middle of the exposure;
- image file names that are numbers: ``12.345678.png`` is a frame captured at 12.345678 s;
- otherwise ``start_s + index / fps`` (videos: the container's ``CAP_PROP_POS_MSEC``).
"""

from __future__ import annotations

import csv
import math
from pathlib import Path
from typing import Any, ClassVar, Literal

import cv2
import numpy as np

from esther_camera_rig.camera import CameraError, EndOfStreamError, StereoCamera, StereoFrame, split_side_by_side

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff")


def _stamp_of_name(p: Path) -> float | None:
    try:
        v = float(p.stem)
    except ValueError:
        return None
    return v if math.isfinite(v) else None


def _read_csv_stamps(path: Path) -> list[list[str]]:
    rows: list[list[str]] = []
    with path.open(newline="") as fh:
        for row in csv.reader(fh):
            if not row or row[0].startswith("#") or row[0].strip().lower() in ("name", "stamp"):
                continue
            rows.append([c.strip() for c in row])
    return rows


class ReplayCamera(StereoCamera):
    pacing: ClassVar[Literal["device", "timer"]] = "timer"

    def __init__(self, source: Path | str, *, fps: float = 30.0, start_s: float = 0.0, loop: bool = False,
                 exposure_ms: float | None = None) -> None:
        super().__init__("", fps)
        self.source = Path(source)
        self.start_s = start_s
        self.loop = loop
        self.exposure_ms = exposure_ms
        self._files: list[Path] = []
        self._stamps: list[float] = []
        self._cap: Any = None
        self._i = 0
        self._seq = 0
        self._loops = 0
        self.duration_s = 0.0

    def connect(self) -> None:
        src = self.source
        if not src.exists():
            raise CameraError(f"{src}: no such file or folder")
        if src.is_dir():
            self._files = sorted(p for p in src.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
            if not self._files:
                raise CameraError(f"{src}: no images")
            csv_path = src / "timestamps.csv"
            if csv_path.exists():
                table = {}
                for row in _read_csv_stamps(csv_path):
                    try:
                        table[row[0]] = float(row[1])
                    except (IndexError, ValueError):
                        raise CameraError(f"{csv_path}: bad row {row!r} (expected name,stamp)") from None
                missing = [p.name for p in self._files if p.name not in table]
                if missing:
                    raise CameraError(f"{csv_path}: no stamp for {missing[0]}")
                self._stamps = [table[p.name] for p in self._files]
            else:
                named = [_stamp_of_name(p) for p in self._files]
                if all(s is not None for s in named):
                    pairs = sorted(zip(named, self._files, strict=True), key=lambda x: x[0] or 0.0)
                    self._files = [p for _, p in pairs]
                    self._stamps = [float(s or 0.0) for s, _ in pairs]
                else:
                    self._stamps = [self.start_s + i / self.fps for i in range(len(self._files))]
        else:
            cap = cv2.VideoCapture(str(src))
            if not cap.isOpened():
                raise CameraError(f"{src}: cannot open as video")
            self._cap = cap
            fps = float(cap.get(cv2.CAP_PROP_FPS) or 0.0)
            if fps > 0:
                self.fps = fps
            side = src.with_name(src.name + ".timestamps.csv")
            if side.exists():
                try:
                    self._stamps = [float(r[0]) for r in _read_csv_stamps(side)]
                except (IndexError, ValueError):
                    raise CameraError(f"{side}: one stamp (s) per line expected") from None
        if any(not math.isfinite(s) for s in self._stamps) or any(
                b <= a for a, b in zip(self._stamps, self._stamps[1:], strict=False)):
            raise CameraError(f"{src}: timestamps must be finite and increasing")
        if self._stamps:
            self.duration_s = self._stamps[-1] - self._stamps[0] + 1.0 / self.fps
        self._i = 0
        self._connected = True

    def close(self) -> None:
        if self._cap is not None:
            self._cap.release()
            self._cap = None
        self._connected = False

    def _next_image(self) -> tuple[np.ndarray, float]:
        if self._cap is not None:
            ok, frame = self._cap.read()
            if not ok:
                if not self.loop or self._i == 0:
                    raise EndOfStreamError(f"{self.source}: end of video")
                self._cap.set(cv2.CAP_PROP_POS_FRAMES, 0)
                self._loops += 1
                self._i = 0
                ok, frame = self._cap.read()
                if not ok:
                    raise EndOfStreamError(f"{self.source}: end of video")
            if self._i < len(self._stamps):
                stamp = self._stamps[self._i]
            elif self._stamps:
                raise CameraError(f"{self.source}: more frames than timestamps")
            else:
                stamp = self.start_s + self._i / self.fps
            self._i += 1
            return frame, stamp
        if self._i >= len(self._files):
            if not self.loop:
                raise EndOfStreamError(f"{self.source}: no more images")
            self._i = 0
            self._loops += 1
        p = self._files[self._i]
        frame = cv2.imread(str(p), cv2.IMREAD_COLOR)
        if frame is None:
            raise CameraError(f"{p}: unreadable image")
        stamp = self._stamps[self._i]
        self._i += 1
        return frame, stamp

    def grab(self, t_request: float | None = None) -> StereoFrame:
        self._require()
        frame, stamp = self._next_image()
        left, right = split_side_by_side(frame)
        stamp += self._loops * self.duration_s  # a looped recording keeps time moving forward
        self._seq += 1
        return StereoFrame(np.ascontiguousarray(left), np.ascontiguousarray(right), stamp, self._seq, self.exposure_ms)
