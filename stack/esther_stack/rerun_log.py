"""A Rerun recording of a match: court, rigs and their view cones, ball truth and estimate, the
predicted trajectory, the chair, the arm and the racket. ``rerun FILE.rrd`` opens it."""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import rerun as rr

from esther_shared import court, wam
from esther_shared import schemas as s
from esther_shared.geometry import rot_z

ORANGE = (255, 140, 0)
_T = "court_time"
TRUTH_PERIOD_S = 0.02  # the truth's frames in the recording (50 Hz)


def court_lines() -> list[list[tuple[float, float, float]]]:
    """ITF singles and doubles lines, service lines, centre line, in the world frame (z = 0)."""
    L, hs, hd = court.COURT_LENGTH_M, court.SINGLES_HALF_WIDTH_M, court.DOUBLES_HALF_WIDTH_M
    sv = court.NET_X_M - court.SERVICE_LINE_FROM_NET_M
    sv2 = court.NET_X_M + court.SERVICE_LINE_FROM_NET_M
    out: list[list[tuple[float, float, float]]] = [
        [(0, -hd, 0), (L, -hd, 0), (L, hd, 0), (0, hd, 0), (0, -hd, 0)],
        [(0, -hs, 0), (L, -hs, 0)],
        [(0, hs, 0), (L, hs, 0)],
        [(sv, -hs, 0), (sv, hs, 0)],
        [(sv2, -hs, 0), (sv2, hs, 0)],
        [(sv, 0, 0), (sv2, 0, 0)],
    ]
    return [[(float(p[0]), float(p[1]), float(p[2])) for p in line] for line in out]


class MatchRecording:
    def __init__(self, path: Path, rigs: Sequence[object] = ()) -> None:
        self.rec = rr.RecordingStream("esther-match")
        path.parent.mkdir(parents=True, exist_ok=True)
        self.rec.save(str(path))
        self.rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        self.rec.log("world/court/lines", rr.LineStrips3D(court_lines(), colors=(240, 240, 240)), static=True)
        n, hp = court.NET_X_M, court.NET_POST_Y_M
        self.rec.log("world/court/net", rr.LineStrips3D(
            [[(n, -hp, 0.0), (n, -hp, court.NET_HEIGHT_POST_M), (n, 0.0, court.NET_HEIGHT_CENTRE_M),
              (n, hp, court.NET_HEIGHT_POST_M), (n, hp, 0.0)]], colors=(200, 200, 200)), static=True)
        for rig in rigs:
            self._rig(rig)
        self._last_pred = -math.inf
        self._last_truth = -math.inf
        self._last_in_play: bool | None = None
        self._body_logged = False

    def _rig(self, rig: object) -> None:
        """A simulated rig (esther_sim.render.SimRig): its pose and a pinhole view cone."""
        rid = getattr(rig, "id", "rig")
        pose = getattr(rig, "pose", None)
        if pose is None:
            return
        cam = rig.camera("VGA")  # type: ignore[attr-defined]
        self.rec.log(f"world/rigs/{rid}", rr.Transform3D(translation=pose.t, mat3x3=pose.R), static=True)
        w, h = cam.size
        self.rec.log(f"world/rigs/{rid}", rr.Pinhole(focal_length=float(cam.fx), width=int(w), height=int(h),
                                                     camera_xyz=rr.ViewCoordinates.RDF, image_plane_distance=1.0),
                     static=True)

    def truth(self, m: s.SimTruth) -> None:
        # The world's truth comes at 250 Hz; 50 Hz shows a swing in ten frames, and logging every
        # sample cost the observer of esther sim a third of a core on a machine the match saturates.
        if m.stamp - self._last_truth < TRUTH_PERIOD_S - 1e-6 and m.ball_in_play == self._last_in_play:
            return
        self._last_truth, self._last_in_play = m.stamp, m.ball_in_play
        self.rec.set_time(_T, duration=m.stamp)
        if m.ball_in_play:
            self.rec.log("world/ball/truth", rr.Points3D([m.ball_position], radii=court.BALL_RADIUS_M, colors=ORANGE))
        else:
            self.rec.log("world/ball/truth", rr.Clear(recursive=False))
        R = rot_z(m.base_yaw)
        self.rec.log("world/chair", rr.Transform3D(translation=(m.base_x, m.base_y, 0.0), mat3x3=R))
        if not self._body_logged:
            self._body_logged = True
            self.rec.log("world/chair/body", rr.Boxes3D(centers=[(0.0, 0.0, 0.45)], half_sizes=[(0.5, 0.35, 0.45)],
                                                        colors=(90, 90, 200)), static=True)
        chain = [wam.MOUNT.apply(T[:3, 3]) for T in wam.frames(m.arm_q)]
        chain.insert(0, wam.MOUNT.t)
        self.rec.log("world/chair/arm", rr.LineStrips3D([np.asarray(chain)], colors=(180, 180, 180), radii=0.03))
        face = wam.racket_face(m.arm_q)
        self.rec.log("world/chair/racket", rr.LineStrips3D([np.vstack([face.outline(), face.outline()[:1]])],
                                                           colors=(230, 30, 30), radii=0.01))

    def state(self, m: s.BallState) -> None:
        self.rec.set_time(_T, duration=m.stamp)
        self.rec.log("world/ball/estimate", rr.Points3D([m.position], radii=0.05, colors=(0, 160, 255)))

    def prediction(self, m: s.BallPrediction) -> None:
        if m.stamp - self._last_pred < 0.05:  # 20 Hz is plenty to watch
            return
        self._last_pred = m.stamp
        self.rec.set_time(_T, duration=m.stamp)
        if m.trajectory:
            colour = (0, 200, 120) if m.confident else (150, 150, 0)
            self.rec.log("world/ball/predicted", rr.LineStrips3D([[r[1:] for r in m.trajectory]], colors=colour))
        self.rec.log("world/ball/crossing", rr.Points3D([m.point], radii=0.06, colors=(0, 255, 0)))

    def detection(self, m: s.BallDetection) -> None:
        self.rec.set_time(_T, duration=m.stamp)
        self.rec.log(f"world/detections/{m.rig_id}", rr.Points3D([m.position], radii=0.03, colors=(255, 255, 0)))

    def event(self, e: s.TrialEvent) -> None:
        self.rec.set_time(_T, duration=e.stamp)
        text = f"trial {e.trial}: {e.kind.value}" + (f" {e.outcome.value}" if e.outcome else "")
        self.rec.log("events", rr.TextLog(text))

    def close(self) -> None:
        self.rec.flush()
