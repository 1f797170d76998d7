"""The AprilTag calibration box: geometry, tag textures and its layout file.

A cube of side ``box_size_m`` (~0.73 m) standing on the court. Each of its four vertical faces
carries a 2x2 bundle of tag36h11 tags of ``tag_size_m`` (0.25 m, the black square's outer edge,
the AprilTag/aruco convention). Face ``f`` (0..3) faces outward along the box frame's
+x, +y, -x, -y and carries ids ``4f + 2*row + col`` (row 0 on top, col 0 on the viewer's left).

Tag corners are listed in cv2.aruco's order as seen by a viewer facing the tag: top-left,
top-right, bottom-right, bottom-left. The layout file (``rigs/calibration_box.yaml``) gives each
id's four corners in the world for the box at its placement, and in the box frame (origin at the
centre of the bottom face, z up), so ``esther calibrate rig`` can take the box from a file.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import cache
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import yaml
from numpy.typing import NDArray

from esther_shared.config import ConfigError, read_mapping
from esther_shared.geometry import Pose, rot_z

F64 = NDArray[np.float64]

RIGS_DIR = Path(__file__).resolve().parent / "rigs"
DEFAULT_LAYOUT = RIGS_DIR / "calibration_box.yaml"
TAG_BITS = 8  # tag36h11 as an aruco marker: 6x6 data bits inside a 1-bit black border


@dataclass(frozen=True)
class CalibrationBox:
    """The box's shape and where it stands: ``pose`` maps box-frame points into the world."""

    pose: Pose = field(default_factory=lambda: Pose(rot_z(np.pi / 4), np.array([4.0, 0.0, 0.0])))
    box_size_m: float = 0.73  # ESTHER's box (code): ~0.73 m wide
    tag_size_m: float = 0.25  # ESTHER's tags (code)
    tag_gap_m: float = 0.06  # white space between the tags of a bundle: keeps a white quiet zone

    def face_frames(self) -> list[tuple[F64, F64, F64]]:
        """Per face, in the box frame: (face centre, outward normal, viewer's right); up is +z."""
        h = self.box_size_m / 2.0
        out = []
        for f in range(4):
            a = f * np.pi / 2.0
            n = np.array([np.cos(a), np.sin(a), 0.0])
            right = np.cross(-n, np.array([0.0, 0.0, 1.0]))
            out.append((n * h + np.array([0.0, 0.0, h]), n, right))
        return out

    def tag_centres_local(self) -> dict[int, tuple[float, float]]:
        """Tag id -> (right, up) offset of its centre from its face centre, m."""
        d = (self.tag_size_m + self.tag_gap_m) / 2.0
        out = {}
        for f in range(4):
            for row in range(2):
                for col in range(2):
                    out[4 * f + 2 * row + col] = ((col - 0.5) * 2 * d, (0.5 - row) * 2 * d)
        return out

    def corners_box(self) -> dict[int, F64]:
        """Tag id -> (4, 3) corners in the box frame, aruco order (TL, TR, BR, BL)."""
        s = self.tag_size_m / 2.0
        frames = self.face_frames()
        z = np.array([0.0, 0.0, 1.0])
        out = {}
        for tag_id, (a, b) in self.tag_centres_local().items():
            c, _, r = frames[tag_id // 4]
            centre = c + a * r + b * z
            out[tag_id] = np.array([centre - s * r + s * z, centre + s * r + s * z,
                                    centre + s * r - s * z, centre - s * r - s * z])
        return out

    def corners_world(self) -> dict[int, F64]:
        return {k: self.pose.apply(v) for k, v in self.corners_box().items()}


@cache
def tag_bits(tag_id: int) -> NDArray[np.uint8]:
    """The 8x8 bit pattern of a tag36h11 tag (1 = white), from cv2.aruco."""
    d = cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_APRILTAG_36h11)
    img = cv2.aruco.generateImageMarker(d, tag_id, TAG_BITS)
    return (img > 127).astype(np.uint8)


def box_albedo(box: CalibrationBox, face: NDArray[np.int64], a: NDArray[np.float64],
               b: NDArray[np.float64]) -> NDArray[np.float32]:
    """Reflectance (0..1) on the box's vertical faces at face-local (right, up) coordinates.

    White card with the tags printed on it; a thin grey edge marks the box's outline.
    """
    refl = np.full(a.shape, 0.92, dtype=np.float32)
    s = box.tag_size_m
    centres = box.tag_centres_local()
    for tag_id, (ca, cb) in centres.items():
        on_face = face == tag_id // 4
        col = np.floor((a - (ca - s / 2)) / s * TAG_BITS)
        row = np.floor(((cb + s / 2) - b) / s * TAG_BITS)
        inside = on_face & (col >= 0) & (col < TAG_BITS) & (row >= 0) & (row < TAG_BITS)
        if not inside.any():
            continue
        bits = tag_bits(tag_id)
        refl[inside] = np.where(bits[row[inside].astype(int), col[inside].astype(int)] > 0, 0.92, 0.04)
    edge = (np.abs(a) > box.box_size_m / 2 - 0.01) | (b < -box.box_size_m / 2 + 0.01) | (b > box.box_size_m / 2 - 0.01)
    refl[edge] = 0.45
    return refl


def write_box_layout(path: Path | str, box: CalibrationBox | None = None) -> Path:
    """Write the box's layout file: placement, sizes and every tag's corners (world and box frame)."""
    box = box or CalibrationBox()
    p = Path(path)
    cw, cb = box.corners_world(), box.corners_box()

    def rows(a: F64) -> list[list[float]]:
        return [[round(float(v), 6) for v in c] for c in a]

    data: dict[str, Any] = {
        "description": "AprilTag calibration box (tag36h11). Corners per tag id in cv2.aruco order "
        "(top-left, top-right, bottom-right, bottom-left as seen facing the tag), metres.",
        "family": "tag36h11",
        "box_size_m": box.box_size_m,
        "tag_size_m": box.tag_size_m,
        "tag_gap_m": box.tag_gap_m,
        "pose": {"position": [round(float(v), 6) for v in box.pose.t],
                 "rotation": [[round(float(v), 12) for v in r] for r in box.pose.R]},
        "corners_world": {int(k): rows(cw[k]) for k in sorted(cw)},
        "corners_box": {int(k): rows(cb[k]) for k in sorted(cb)},
    }
    p.parent.mkdir(parents=True, exist_ok=True)
    p.write_text("# Written by esther_sim.render_box.write_box_layout; regenerate rather than edit by hand.\n"
                 + yaml.safe_dump(data, sort_keys=False, default_flow_style=None, width=120))
    return p


def load_box_layout(path: Path | str | None = None) -> CalibrationBox:
    """Read a layout file (default: the packaged one); ConfigError names the file and field."""
    p = Path(path) if path is not None else DEFAULT_LAYOUT
    data = read_mapping(p)
    try:
        pose = data["pose"]
        R = np.asarray(pose["rotation"], dtype=float).reshape(3, 3)
        t = np.asarray(pose["position"], dtype=float).reshape(3)
        box = CalibrationBox(Pose(R, t), float(data["box_size_m"]), float(data["tag_size_m"]),
                             float(data["tag_gap_m"]))
    except KeyError as exc:
        raise ConfigError(str(p), str(exc.args[0]), "missing") from None
    except (TypeError, ValueError) as exc:
        raise ConfigError(str(p), "pose", f"not a valid placement: {exc}") from None
    orthonormal = np.allclose(R.T @ R, np.eye(3), atol=1e-6) and abs(np.linalg.det(R) - 1.0) < 1e-6
    if not np.all(np.isfinite(R)) or not orthonormal:
        raise ConfigError(str(p), "pose.rotation", "not a rotation matrix")
    if not 0 < 2 * box.tag_size_m + box.tag_gap_m < box.box_size_m:
        raise ConfigError(str(p), "tag_size_m", "two tags and their gap must fit on a face")
    return box
