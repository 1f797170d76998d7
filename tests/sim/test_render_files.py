"""The files the renderer writes for others: the ZED factory calibration and the AprilTag box layout."""

from __future__ import annotations

import configparser

import cv2
import numpy as np
import pytest

from esther_shared.config import ConfigError
from esther_shared.geometry import Pose, rot_z
from esther_sim.render import RESOLUTIONS, load_rigs
from esther_sim.render_box import DEFAULT_LAYOUT, CalibrationBox, load_box_layout, tag_bits, write_box_layout
from esther_sim.zedconf import write_zed_conf


def read_conf(path, res: str) -> dict:
    """A small reader of the Stereolabs format, written from the format's description."""
    cp = configparser.ConfigParser()
    cp.optionxform = str  # type: ignore[assignment,method-assign]
    cp.read(path)
    out: dict = {}
    for eye in ("LEFT", "RIGHT"):
        sec = cp[f"{eye}_CAM_{res}"]
        K = np.array([[float(sec["fx"]), 0, float(sec["cx"])], [0, float(sec["fy"]), float(sec["cy"])], [0, 0, 1]])
        out[eye] = (K, np.array([float(sec[k]) for k in ("k1", "k2", "p1", "p2", "k3")]))
    st = cp["STEREO"]
    rvec = np.array([float(st[f"RX_{res}"]), float(st[f"CV_{res}"]), float(st[f"RZ_{res}"])])
    out["R"] = cv2.Rodrigues(rvec)[0]
    out["T"] = -np.array([float(st["Baseline"]), float(st["TY"]), float(st["TZ"])]) / 1000.0
    return out


def test_zed_conf_round_trips(tmp_path) -> None:
    for rig in load_rigs("court"):
        path = write_zed_conf(rig, tmp_path)
        assert path.name == f"SN{rig.serial}.conf"
        text = path.read_text()
        for sec in ("[LEFT_CAM_2K]", "[RIGHT_CAM_FHD]", "[LEFT_CAM_HD]", "[LEFT_CAM_VGA]", "[STEREO]"):
            assert sec in text
        R, T = rig.stereo_rt()
        for res in RESOLUTIONS:
            got = read_conf(path, res)
            for eye, name in (("left", "LEFT"), ("right", "RIGHT")):
                cam = rig.camera(res, eye)
                np.testing.assert_array_equal(got[name][0], cam.K)
                np.testing.assert_array_equal(got[name][1], cam.dist)
            np.testing.assert_allclose(got["R"], R, atol=1e-15)
            np.testing.assert_allclose(got["T"], T, atol=1e-15)
        # The right eye, from the file's convention, sits one baseline to the left eye's right.
        fhd = read_conf(path, "FHD")
        assert (-fhd["R"].T @ fhd["T"])[0] == pytest.approx(rig.baseline_m, abs=1e-4)


def test_box_layout_file_matches_the_geometry(tmp_path) -> None:
    packaged = load_box_layout()
    assert packaged == CalibrationBox(packaged.pose, packaged.box_size_m, packaged.tag_size_m, packaged.tag_gap_m)
    # The packaged file is what the code writes (regenerated, not hand-edited).
    fresh = write_box_layout(tmp_path / "box.yaml", packaged)
    assert fresh.read_text() == DEFAULT_LAYOUT.read_text()
    import yaml

    data = yaml.safe_load(DEFAULT_LAYOUT.read_text())
    corners = packaged.corners_world()
    assert sorted(data["corners_world"]) == list(range(16))
    for tag_id, pts in data["corners_world"].items():
        np.testing.assert_allclose(np.array(pts), corners[int(tag_id)], atol=1e-6)


def test_box_geometry() -> None:
    box = CalibrationBox(Pose(rot_z(0.3), np.array([2.0, 1.0, 0.0])))
    cb = box.corners_box()
    assert len(cb) == 16
    for tag_id, c in cb.items():
        # Each tag is a 0.25 m square on a vertical face, on the box's surface, upright.
        for i in range(4):
            assert np.linalg.norm(c[i] - c[(i + 1) % 4]) == pytest.approx(0.25)
        assert c[0, 2] == pytest.approx(c[1, 2]) and c[0, 2] > c[3, 2]
        face = tag_id // 4
        n = np.array([np.cos(face * np.pi / 2), np.sin(face * np.pi / 2), 0.0])
        np.testing.assert_allclose(c @ n, 0.365, atol=1e-12)
        # Seen from outside the face, TL -> TR -> BR runs clockwise: (TR-TL) x (BR-TR) points inward.
        assert np.cross(c[1] - c[0], c[2] - c[1]) @ n < 0
        assert np.all((c[:, 2] > 0) & (c[:, 2] < 0.73))
    assert tag_bits(0).shape == (8, 8) and tag_bits(0)[0].sum() == 0  # the black border


def test_bad_box_layout(tmp_path) -> None:
    p = tmp_path / "box.yaml"
    p.write_text("pose: {position: [0, 0, 0], rotation: [[2, 0, 0], [0, 1, 0], [0, 0, 1]]}\n"
                 "box_size_m: 0.73\ntag_size_m: 0.25\ntag_gap_m: 0.06\n")
    with pytest.raises(ConfigError, match="rotation"):
        load_box_layout(p)
    p.write_text("box_size_m: 0.73\n")
    with pytest.raises(ConfigError, match="pose"):
        load_box_layout(p)
