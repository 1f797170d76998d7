"""Camera rig commands: ``esther calibrate rig``, ``esther calibrate noise``, ``esther detect``.

A rig's files live beside its config (default ``rigs/<ID>.yaml``): the ZED factory file
``SN<serial>.conf``, the extrinsics ``<ID>.extrinsics.yaml``. With ``--sim`` the frames come from
the simulated court's renderer (the rig of a layout, the AprilTag box in place, or a ball rolled
along a rail), are processed exactly like a recording's, and the result is compared with the
truth; the files written then make a rig config that ``esther service camera_rig`` can run.
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterator
from pathlib import Path
from typing import Annotated, Any

import typer

from esther_stack.cli import app, fail

calibrate_app = typer.Typer(help="Calibrate camera rigs: pose from the AprilTag box, noise from a rail.",
                            no_args_is_help=True)
app.add_typer(calibrate_app, name="calibrate")

RigOpt = Annotated[str, typer.Option("--rig", help="rig id (e.g. rig1)")]
ConfigOpt = Annotated[Path | None, typer.Option("--rig-config", help="rig config (default rigs/<ID>.yaml)")]
SimOpt = Annotated[bool, typer.Option("--sim", help="render the frames on the simulated court")]
LayoutOpt = Annotated[str, typer.Option("--layout", help="simulated rig layout (name or path)")]
ResOpt = Annotated[str, typer.Option("--resolution", help="ZED mode: 2K, FHD, HD or VGA")]


def _abs(p: Path) -> str:
    return str(p.resolve())


def _resolve(path: str, base: Path) -> Path:
    q = Path(path)
    return q if q.is_absolute() else base / q


def _load_rig_config(path: Path) -> tuple[Any, dict[str, Any]]:
    from esther_camera_rig.settings import CameraRigSettings
    from esther_shared.config import load_settings, read_mapping

    return load_settings(CameraRigSettings, path), read_mapping(path)


def _write_yaml(path: Path, data: dict[str, Any], header: str = "") -> None:
    import yaml

    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(header + yaml.safe_dump(data, sort_keys=False))


def _sim_rig(layout: str, rig_id: str) -> Any:
    from esther_sim import render

    rigs = render.load_rigs(layout)
    for r in rigs:
        if r.id == rig_id:
            return r
    raise fail(f"layout {layout!r} has no rig {rig_id!r} (has {', '.join(r.id for r in rigs)})")


def _sim_box_file(layout: str) -> Path:
    from esther_shared.config import read_mapping
    from esther_sim import render

    lp = render.layout_path(layout)
    name = read_mapping(lp).get("calibration_box")
    if not name:
        raise fail(f"layout {lp} names no calibration_box")
    return _resolve(str(name), lp.parent)


def _ensure_sim_rig_config(cfg_path: Path, rig: Any, layout: str, resolution: str) -> Path:
    """Write the ZED file of a simulated rig and a rig config that runs it (keeps an existing config)."""
    from esther_sim.zedconf import write_zed_conf

    conf = cfg_path.parent / f"SN{rig.serial}.conf"
    conf.parent.mkdir(parents=True, exist_ok=True)
    write_zed_conf(rig, conf)
    if not cfg_path.exists():
        data = {"instance": rig.id,
                "camera": {"type": "sim", "layout": layout, "rig": rig.id, "resolution": resolution},
                "calibration_file": _abs(conf)}
        _write_yaml(cfg_path, data, f"# Camera rig {rig.id} on the simulated court (written by esther calibrate)\n")
    return conf


def _frames_from(source: Path, n: int) -> Iterator[Any]:
    from esther_camera_rig.camera import EndOfStreamError
    from esther_camera_rig.replay import ReplayCamera

    with ReplayCamera(source) as cam:
        for _ in range(n):
            try:
                yield cam.grab()
            except EndOfStreamError:
                return


@calibrate_app.command("rig")
def calibrate_rig(  # noqa: PLR0917 - typer options
    rig: RigOpt,
    rig_config: ConfigOpt = None,
    source: Annotated[Path | None, typer.Option("--source", help="recorded side-by-side video or image folder")] = None,
    box: Annotated[Path | None, typer.Option("--box", help="box layout YAML (tag_size_m, corners_world)")] = None,
    frames: Annotated[int, typer.Option("--frames", min=1, help="frames to combine")] = 20,
    sim: SimOpt = False,
    layout: LayoutOpt = "court",
    resolution: ResOpt = "FHD",
    out: Annotated[Path | None, typer.Option("--out", help="extrinsics file (default: beside the config)")] = None,
    seed: Annotated[int, typer.Option(help="renderer noise seed (--sim)")] = 0,
) -> None:
    """Find the AprilTag box over N frames, solve the left camera's pose, write the extrinsics file."""
    import numpy as np

    from esther_camera_rig.calibrate import detect_tags, load_box_layout, make_tag_detector, solve_rig_pose
    from esther_camera_rig.config import Extrinsics, write_extrinsics
    from esther_camera_rig.zedcalib import read_zed_conf
    from esther_shared.config import ConfigError, read_mapping
    from esther_shared.geometry import rotation_angle

    cfg_path = rig_config or Path("rigs") / f"{rig}.yaml"
    truth = None
    try:
        if sim:
            from esther_sim import render

            srig = _sim_rig(layout, rig)
            conf = _ensure_sim_rig_config(cfg_path, srig, layout, resolution)
            box = box or _sim_box_file(layout)
            truth = srig.pose
            renderer = render.StereoRenderer(srig, resolution, seed=seed, scene=render.scene_with_box())
            lefts = []
            for k in range(frames):
                img = renderer.render(k / 30.0)
                lefts.append(img[:, : img.shape[1] // 2])
        else:
            settings, _ = _load_rig_config(cfg_path)
            if settings.calibration_file is None:
                raise fail(f"{cfg_path}: calibration_file: needed to calibrate a real rig")
            conf = _resolve(settings.calibration_file, cfg_path.parent)
            resolution = settings.camera.resolution
            if box is None:
                raise fail("--box: the box layout file is needed (tag corners in the world)")
            if source is None:
                raise fail("--source: a recording of the box (the live camera: record it first)")
            lefts = [f.left for f in _frames_from(source, frames)]
        calib = read_zed_conf(conf, resolution)
        layout_box = load_box_layout(box)
    except ConfigError as exc:
        raise fail(str(exc)) from None
    detector = make_tag_detector()
    detections = [detect_tags(detector, img) for img in lefts]
    seen = sorted({i for d in detections for i in d})
    typer.echo(f"{len(lefts)} frames, tags seen: {seen}")
    try:
        res = solve_rig_pose(detections, layout_box, calib.left.K, calib.left.dist)
    except ValueError as exc:
        raise fail(f"calibration failed: {exc}") from None
    ext_path = out or cfg_path.parent / f"{rig}.extrinsics.yaml"
    ext = Extrinsics.from_pose(rig, res.pose, reprojection_error_px=res.reprojection_error_px,
                               tags_used=res.tags_used, frames_used=res.frames_used,
                               method=f"AprilTag box over {len(lefts)} frames ({res.observations} tag poses, "
                                      f"{res.rejected} rejected), joint PnP at {resolution}")
    write_extrinsics(ext_path, ext)
    report: dict[str, Any] = {
        "rig": rig, "extrinsics_file": str(ext_path), "reprojection_error_px": res.reprojection_error_px,
        "tags_used": res.tags_used, "observations": res.observations, "rejected": res.rejected,
        "position_m": [round(float(x), 5) for x in res.pose.t]}
    if truth is not None:
        report["position_error_m"] = float(np.linalg.norm(res.pose.t - truth.t))
        report["rotation_error_deg"] = math.degrees(rotation_angle(res.pose.R.T @ truth.R))
    if cfg_path.exists():
        data = read_mapping(cfg_path)
        if data.get("extrinsics_file") != _abs(ext_path):
            data["extrinsics_file"] = _abs(ext_path)
            _write_yaml(cfg_path, data)
    for name, v in report.items():
        typer.echo(f"{name:>22}: {v:.4f}" if isinstance(v, float) else f"{name:>22}: {v}")


def sim_rail(rig: Any, *, near_m: float = 2.8, far_m: float = 11.5, speed_mps: float = 1.5,
             lateral_m: float = 0.25, t0: float = 1.0) -> Any:
    """A rail along the rig's optical axis (offset sideways), the ball rolled along it at constant speed."""
    import numpy as np

    from esther_camera_rig.calibrate import RailLine

    R, c = rig.pose.R, rig.pose.t
    axis, side = R[:, 2], R[:, 0]
    a = c + near_m * axis + lateral_m * side
    b = c + far_m * axis + lateral_m * side
    length = float(np.linalg.norm(b - a))
    return RailLine(a, b, np.array([[t0, 0.0], [t0 + length / speed_mps, length]]))


def rail_run(detector: Any, renderer: Any, rail: Any, fps: float, exposure_s: float) -> tuple[Any, Any, Any]:
    """Render the rail sequence and detect: (true positions, measured positions, depths) of every fix."""
    import numpy as np

    true_p, meas_p = [], []
    t_end = float(rail.schedule[-1, 0]) + 0.2
    n = int(t_end * fps)

    def ball_at(t: float) -> tuple[Any, bool]:
        p = rail.position(t)
        return (np.zeros(3), False) if p is None else (p, True)

    for k in range(n):
        t = k / fps
        img = renderer.render(t, ball_at, exposure_s)
        w = img.shape[1] // 2
        res = detector.process(img[:, :w], img[:, w:], t)
        p = rail.position(t)
        if res.fix is not None and p is not None:
            true_p.append(p)
            meas_p.append(res.fix.position)
    return np.array(true_p).reshape(-1, 3), np.array(meas_p).reshape(-1, 3), None


@calibrate_app.command("noise")
def calibrate_noise(  # noqa: PLR0917 - typer options
    rig: RigOpt,
    rig_config: ConfigOpt = None,
    source: Annotated[Path | None, typer.Option("--source", help="recording of the ball moved along the rail")] = None,
    rail: Annotated[Path | None, typer.Option("--rail", help="rail YAML: a, b, schedule [[t, s]...]")] = None,
    sim: SimOpt = False,
    layout: LayoutOpt = "court",
    resolution: ResOpt = "FHD",
    seed: Annotated[int, typer.Option(help="renderer noise seed (--sim)")] = 0,
    bin_m: Annotated[float, typer.Option("--bin", help="depth bin width, m")] = 0.5,
) -> None:
    """Fit a, b, c of sigma^2 = a D^2 + b D + c per camera axis from a rail and write them into the rig config."""
    import numpy as np

    from esther_camera_rig.calibrate import fit_noise, load_rail
    from esther_camera_rig.camera import EndOfStreamError
    from esther_camera_rig.node import build_detector
    from esther_camera_rig.replay import ReplayCamera
    from esther_shared.config import ConfigError, read_mapping

    cfg_path = rig_config or Path("rigs") / f"{rig}.yaml"
    try:
        if sim:
            from esther_sim import render

            srig = _sim_rig(layout, rig)
            _ensure_sim_rig_config(cfg_path, srig, layout, resolution)
        settings, _ = _load_rig_config(cfg_path)
        if sim:
            cam_settings = settings.camera.model_copy(update={"resolution": resolution})
            settings = settings.model_copy(update={"camera": cam_settings})
            from esther_camera_rig.sim_camera import SimCamera

            cam: Any = SimCamera(settings.camera, rig)
            detector = build_detector(settings, cam, base_dir=cfg_path.parent)
            line = sim_rail(srig)
            renderer = render.StereoRenderer(srig, resolution, seed=seed)
            true_p, meas_p, _ = rail_run(detector, renderer, line, 30.0, srig.exposure_ms / 1000.0)
        else:
            if source is None or rail is None:
                raise fail("--source and --rail are needed (or --sim)")
            line = load_rail(rail)
            detector = build_detector(settings, ReplayCamera(source), base_dir=cfg_path.parent)
            tp, mp = [], []
            with ReplayCamera(source, fps=settings.camera.fps) as cam:
                while True:
                    try:
                        f = cam.grab()
                    except EndOfStreamError:
                        break
                    res = detector.process(f.left, f.right, f.stamp)
                    p = line.position(f.stamp)
                    if res.fix is not None and p is not None:
                        tp.append(p)
                        mp.append(res.fix.position)
            true_p, meas_p = np.array(tp).reshape(-1, 3), np.array(mp).reshape(-1, 3)
    except ConfigError as exc:
        raise fail(str(exc)) from None
    Rw = detector.rect_pose.R
    cam_t = detector.rect_pose.inverse().apply(true_p)
    err = (meas_p - true_p) @ Rw  # world error into the rectified camera's axes
    try:
        fitted = fit_noise(cam_t[:, 2], err, bin_m=bin_m)
    except ValueError as exc:
        raise fail(f"noise fit failed: {exc}") from None
    data = read_mapping(cfg_path)
    noise = dict(data.get("noise") or {})
    noise["lateral"] = [float(f"{v:.6g}") for v in fitted.lateral]
    noise["depth"] = [float(f"{v:.6g}") for v in fitted.depth]
    data["noise"] = noise
    _write_yaml(cfg_path, data)
    typer.echo(f"{fitted.samples} detections on the rail, depth {cam_t[:, 2].min():.2f}-{cam_t[:, 2].max():.2f} m")
    typer.echo(f"{'depth m':>8} {'n':>5} {'sigma lat m':>12} {'sigma depth m':>14} {'bias m':>8}")
    for b in fitted.bins:
        typer.echo(f"{b['depth_m']:8.2f} {int(b['n']):5d} {math.sqrt(b['lateral_var']):12.4f} "
                   f"{math.sqrt(b['depth_var']):14.4f} {b['depth_bias_m']:8.4f}")
    typer.echo(f"lateral (a, b, c) = {tuple(noise['lateral'])}\ndepth   (a, b, c) = {tuple(noise['depth'])}")
    typer.echo(f"written into {cfg_path}")


@app.command()
def detect(
    source: Annotated[Path, typer.Argument(help="side-by-side video file or image folder")],
    rig_config: Annotated[Path, typer.Option("--rig-config", help="the rig's config (calibration, extrinsics)")],
    out: Annotated[Path, typer.Option("--out", help="detections, one BallDetection JSON per line")],
    rig: Annotated[str | None, typer.Option("--rig", help="rig id in the detections (default: the instance)")] = None,
) -> None:
    """Run one rig's pipeline over a recording and write its detections (the input of `esther replay`)."""
    from esther_camera_rig.camera import CameraError, EndOfStreamError
    from esther_camera_rig.node import build_detector, detection_message
    from esther_camera_rig.replay import ReplayCamera
    from esther_shared.config import ConfigError
    from esther_shared.schemas import encode

    try:
        settings, _ = _load_rig_config(rig_config)
        cam_settings = settings.camera
        fps = getattr(cam_settings, "fps", 30.0)
        camera = ReplayCamera(source, fps=fps, start_s=getattr(cam_settings, "start_s", 0.0))
        detector = build_detector(settings, camera, base_dir=rig_config.parent)
    except ConfigError as exc:
        raise fail(str(exc)) from None
    rig_id = rig or settings.instance
    frames = found = 0
    out.parent.mkdir(parents=True, exist_ok=True)
    try:
        with camera, out.open("wb") as fh:
            while True:
                try:
                    f = camera.grab()
                except EndOfStreamError:
                    break
                frames += 1
                res = detector.process(f.left, f.right, f.stamp)
                if res.fix is not None:
                    fh.write(encode(detection_message(rig_id, f.seq, f.stamp, res, None)) + b"\n")
                    found += 1
    except CameraError as exc:
        raise fail(str(exc)) from None
    typer.echo(json.dumps({"frames": frames, "detections": found, "out": str(out)}))
