"""A Stereolabs factory calibration file (``SN<serial>.conf``) for a simulated rig.

The same INI format real ZEDs ship: ``[LEFT_CAM_<RES>]`` / ``[RIGHT_CAM_<RES>]`` for 2K, FHD, HD and
VGA with fx fy cx cy (pixels of that mode) and k1 k2 p1 p2 k3; ``[STEREO]`` with ``Baseline``,
``TY``, ``TZ`` (mm) and per mode the stereo rotation ``RX_<RES>``, ``CV_<RES>``, ``RZ_<RES>`` (rad,
an axis-angle vector: Rodrigues gives OpenCV's left-to-right ``R``, and ``T = -(Baseline, TY, TZ)``).
Values are written at full precision, so a parser recovers the simulated camera exactly.
"""

from __future__ import annotations

from pathlib import Path

from esther_sim.render import SimRig

_ORDER = ("2K", "FHD", "HD", "VGA")


def _num(v: float) -> str:
    return repr(float(v))


def zed_conf_text(rig: SimRig) -> str:
    lines: list[str] = []
    for res in _ORDER:
        for eye in ("left", "right"):
            cam = rig.camera(res, eye)
            k1, k2, p1, p2, k3 = (float(x) for x in cam.dist)
            lines.append(f"[{eye.upper()}_CAM_{res}]")
            lines += [f"fx={_num(cam.K[0, 0])}", f"fy={_num(cam.K[1, 1])}",
                      f"cx={_num(cam.K[0, 2])}", f"cy={_num(cam.K[1, 2])}",
                      f"k1={_num(k1)}", f"k2={_num(k2)}", f"p1={_num(p1)}", f"p2={_num(p2)}", f"k3={_num(k3)}", ""]
    rx, cv, rz = rig.stereo_rvec
    lines += ["[STEREO]", f"Baseline={_num(rig.baseline_m * 1000.0)}", f"TY={_num(rig.ty_m * 1000.0)}",
              f"TZ={_num(rig.tz_m * 1000.0)}"]
    for key, val in (("CV", cv), ("RX", rx), ("RZ", rz)):
        lines += [f"{key}_{res}={_num(val)}" for res in _ORDER]
    lines += ["", "[MISC]", "Sensor_ID=1", ""]
    return "\n".join(lines)


def write_zed_conf(rig: SimRig, path: Path | str) -> Path:
    """Write the rig's calibration file. ``path`` is the file, or a directory to put ``SN<serial>.conf`` in."""
    p = Path(path)
    if p.is_dir() or p.suffix == "":
        p = p / f"SN{rig.serial}.conf"
    p.parent.mkdir(parents=True, exist_ok=True)
    p.write_text(zed_conf_text(rig))
    return p
