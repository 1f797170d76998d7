"""The ZED factory calibration parser and the rectification built from it."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest

from esther_camera_rig.zedcalib import RESOLUTIONS, Rectification, read_zed_conf
from esther_shared.config import ConfigError

REAL_LIKE = """[LEFT_CAM_HD]
fx=528.5
fy=528.3
cx=647.1
cy=363.9
k1=-0.0405
k2=0.0093
p1=0.0002
p2=-0.0004
k3=-0.0047

[RIGHT_CAM_HD]
fx=529.2
fy=529.0
cx=640.2
cy=356.4
k1=-0.0409
k2=0.0096
p1=-0.0001
p2=0.0003
k3=-0.0049

[STEREO]
Baseline=119.93
TY=0.21
TZ=-0.35
CV_HD=0.0051
RX_HD=-0.0012
RZ_HD=0.0004
"""


def test_parses_a_factory_file(tmp_path: Path) -> None:
    p = tmp_path / "SN28123456.conf"
    p.write_text(REAL_LIKE)
    cal = read_zed_conf(p, "hd")
    assert cal.size == RESOLUTIONS["HD"] and cal.serial == "28123456"
    assert cal.left.K[0, 0] == pytest.approx(528.5) and cal.right.K[1, 2] == pytest.approx(356.4)
    assert cal.left.dist[0] == pytest.approx(-0.0405) and cal.left.dist[4] == pytest.approx(-0.0047)
    assert pytest.approx([-0.11993, -0.00021, 0.00035]) == cal.T
    expect, _ = cv2.Rodrigues(np.array([[-0.0012], [0.0051], [0.0004]]))
    assert np.allclose(cal.R, expect)
    assert cal.baseline_m == pytest.approx(0.11993, abs=1e-5)


def test_rectification_puts_a_point_on_one_row_with_the_right_disparity(tmp_path: Path) -> None:
    p = tmp_path / "SN1.conf"
    p.write_text(REAL_LIKE)
    cal = read_zed_conf(p, "HD")
    rect = Rectification.build(cal)
    # Project a point at 6 m through the raw (distorted, rotated) eyes, then rectify the pixels.
    X = np.array([[0.4, -0.2, 6.0]])
    pl, _ = cv2.projectPoints(X, np.zeros(3), np.zeros(3), cal.left.K, cal.left.dist)
    rvec, _ = cv2.Rodrigues(cal.R)
    pr, _ = cv2.projectPoints(X, rvec, cal.T, cal.right.K, cal.right.dist)
    # Rectified pixels of those raw pixels.
    ql = cv2.undistortPoints(pl, cal.left.K, cal.left.dist, R=rect.R1, P=rect.P1).reshape(2)
    _, R2, _, P2, *_ = cv2.stereoRectify(cal.left.K, cal.left.dist, cal.right.K, cal.right.dist, cal.size, cal.R,
                                         cal.T.reshape(3, 1), flags=cv2.CALIB_ZERO_DISPARITY, alpha=0.0)
    qr = cv2.undistortPoints(pr, cal.right.K, cal.right.dist, R=R2, P=P2).reshape(2)
    assert abs(ql[1] - qr[1]) < 0.01
    tri = rect.triangulate(float(ql[0]), float(ql[1]), float(qr[0]))
    assert tri is not None
    p_rect, Z = tri
    assert np.allclose(rect.R1.T @ p_rect, X[0], atol=1e-3)
    assert pytest.approx((rect.R1 @ X[0])[2], rel=1e-4) == Z


def test_rectify_roi_equals_the_window_of_the_full_rectified_image(tmp_path: Path) -> None:
    p = tmp_path / "SN1.conf"
    p.write_text(REAL_LIKE)
    rect = Rectification.build(read_zed_conf(p, "HD"))
    img = np.random.default_rng(0).integers(0, 255, (720, 1280, 3), dtype=np.uint8)
    full, _ = rect.rectify(img, img)
    roi = rect.rectify_roi("left", img, (100, 50, 300, 200))
    assert np.array_equal(roi, full[50:200, 100:300])


@pytest.mark.parametrize(
    ("edit", "field"),
    [
        (lambda t: t.replace("fx=528.5", "fx=abc"), "LEFT_CAM_HD.fx"),
        (lambda t: t.replace("fy=529.0\n", ""), "RIGHT_CAM_HD.fy"),
        (lambda t: t.replace("Baseline=119.93", "Baseline=nan"), "STEREO.baseline"),
        (lambda t: t.replace("[RIGHT_CAM_HD]", "[RIGHT_CAM_FHD]"), "RIGHT_CAM_HD"),
        (lambda t: t.replace("cx=647.1", "cx=9000"), "LEFT_CAM_HD.cx"),
        (lambda t: "not an ini file at all", "<file>"),
    ],
)
def test_a_corrupt_file_names_the_file_and_the_field(tmp_path: Path, edit: Any, field: str) -> None:
    p = tmp_path / "SN9.conf"
    p.write_text(edit(REAL_LIKE))
    with pytest.raises(ConfigError) as ei:
        read_zed_conf(p, "HD")
    assert str(p) in str(ei.value)
    assert ei.value.field.lower() == field.lower()


def test_missing_file_and_unknown_resolution(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="no such file"):
        read_zed_conf(tmp_path / "SN0.conf", "HD")
    p = tmp_path / "SN1.conf"
    p.write_text(REAL_LIKE)
    with pytest.raises(ConfigError, match="resolution"):
        read_zed_conf(p, "4K")
