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
    box_distance: Annotated[float, typer.Option(
        "--box-distance", help="(--sim) set the box this far in front of the rig, an edge toward it (m); "
        "0: the layout's spot, turned to show an edge")] = 7.0,
) -> None:
    """Find the AprilTag box over N frames, solve the left camera's pose, write the extrinsics file."""
    import numpy as np

    from esther_camera_rig.calibrate import detect_tags, load_box_layout, make_tag_detector, solve_stereo_rig_pose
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
            truth = srig.pose
            placed = render.load_layout_box(layout) or render.default_box()
            # One face seen from 10 m leaves its tilt (and so the rig's position) loose by ~0.5 deg /
            # 10 cm; two faces at 45 deg pin it, and nearer is better. The operator sets the box on
            # marks in front of each rig in turn, an edge toward it; its layout file says where.
            import numpy as np

            from esther_shared.geometry import Pose, rot_z
            from esther_sim.render_box import CalibrationBox, write_box_layout

            spot = np.asarray(placed.pose.t, dtype=float)
            if box_distance > 0:
                fwd = srig.pose.R[:, 2].copy()
                fwd[2] = 0.0
                fwd /= np.linalg.norm(fwd)
                spot = np.array([srig.pose.t[0], srig.pose.t[1], 0.0]) + box_distance * fwd
            d = srig.pose.t - spot
            yaw = math.atan2(d[1], d[0]) - math.pi / 4
            placed = CalibrationBox(Pose(rot_z(yaw), spot), placed.box_size_m, placed.tag_size_m, placed.tag_gap_m)
            box = write_box_layout(cfg_path.parent / f"{rig}.box.yaml", placed)
            renderer = render.StereoRenderer(srig, resolution, seed=seed, scene=render.scene_with_box(placed))
            lefts, rights = [], []
            for k in range(frames):
                img = renderer.render(k / 30.0)
                lefts.append(img[:, : img.shape[1] // 2])
                rights.append(img[:, img.shape[1] // 2 :])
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
            recorded = list(_frames_from(source, frames))
            lefts, rights = [f.left for f in recorded], [f.right for f in recorded]
        calib = read_zed_conf(conf, resolution)
        layout_box = load_box_layout(box)
    except ConfigError as exc:
        raise fail(str(exc)) from None
    detector = make_tag_detector()
    detections = [detect_tags(detector, img) for img in lefts]
    detections_r = [detect_tags(detector, img) for img in rights]
    seen = sorted({i for d in detections for i in d})
    typer.echo(f"{len(lefts)} frames, tags seen: {seen}")
    try:
        res, eyes_gap = solve_stereo_rig_pose(detections, detections_r, layout_box, calib)
    except ValueError as exc:
        raise fail(f"calibration failed: {exc}") from None
    ext_path = out or cfg_path.parent / f"{rig}.extrinsics.yaml"
    ext = Extrinsics.from_pose(rig, res.pose, reprojection_error_px=res.reprojection_error_px,
                               tags_used=res.tags_used, frames_used=res.frames_used,
                               method=f"AprilTag box over {len(lefts)} frames ({res.observations} tag poses, "
                                      f"{res.rejected} rejected), joint PnP per eye at {resolution}, eyes averaged")
    write_extrinsics(ext_path, ext)
    report: dict[str, Any] = {
        "rig": rig, "extrinsics_file": str(ext_path), "reprojection_error_px": res.reprojection_error_px,
        "tags_used": res.tags_used, "observations": res.observations, "rejected": res.rejected,
        "position_m": [round(float(x), 5) for x in res.pose.t], "left_right_disagreement_m": eyes_gap}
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


def sim_rail(rig: Any, *, near_m: float = 2.8, far_m: float = 11.5, speed_mps: float = 2.0,
             sweep_m: float = 1.0, t0: float = 1.0) -> Any:
    """A rail out along the rig's optical axis, sweeping sideways from -sweep_m to +sweep_m, the ball
    rolled along it at constant speed (the sideways part keeps it moving in the image: a ball that
    only recedes along the axis would melt into the background model)."""
    import numpy as np

    from esther_camera_rig.calibrate import RailLine

    R, c = rig.pose.R, rig.pose.t
    axis, side = R[:, 2], R[:, 0]
    a = c + near_m * axis - sweep_m * side
    b = c + far_m * axis + sweep_m * side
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
    noise["reference_focal_px"] = round(detector.rect.f, 2)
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


# ---------------------------------------------------------------------------------------------
# esther bench vision

from esther_stack.cli import bench_app  # noqa: E402 - the bench sits with the rig's other commands

# The paper's rail figure (REFERENCE.md): true depth -> measured band (min, max), m.
PAPER_DEPTH_BANDS = {3.05: (2.94, 3.05), 5.05: (5.01, 5.18), 8.05: (7.96, 8.90), 10.55: (10.50, 11.72)}


def ballistic_flight(p0: Any, v0: Any, t0: float) -> Any:
    """A ball launched at t0 from p0 with v0: gravity and bounces (COR 0.75, 0.6 of the along-court speed kept)."""
    import numpy as np

    from esther_shared.court import BALL_RADIUS_M, GRAVITY_MPS2

    dt = 0.0005
    ts, ps = [t0], [np.asarray(p0, float)]
    p, v = np.asarray(p0, float).copy(), np.asarray(v0, float).copy()
    t = t0
    while t < t0 + 2.0:
        v = v + np.array([0.0, 0.0, -GRAVITY_MPS2]) * dt
        p = p + v * dt
        if p[2] < BALL_RADIUS_M and v[2] < 0:
            p[2] = BALL_RADIUS_M
            v = np.array([0.6 * v[0], 0.6 * v[1], -0.75 * v[2]])
        t += dt
        ts.append(t)
        ps.append(p.copy())
    T, P = np.array(ts), np.array(ps)

    def at(tq: float) -> tuple[Any, bool]:
        if tq < T[0] or tq > T[-1]:
            return np.zeros(3), False
        return np.array([np.interp(tq, T, P[:, k]) for k in range(3)]), True

    return at


def _flights(rig: Any, rng: Any, n: int, t_first: float, near_m: float = 2.5) -> list[tuple[float, float, Any]]:
    """Ball flights across the rig's view, near_m-9 m away: (t0, t1, ball_at)."""
    import numpy as np

    from esther_shared.court import GRAVITY_MPS2

    def point(depth: float) -> Any:
        x, y = rng.uniform(-0.5, 0.5) * depth * 0.9, rng.uniform(-0.25, 0.25) * depth * 0.9
        p = rig.pose.apply(np.array([x, y, depth]))
        p[2] = max(p[2], 0.3)
        return p

    out = []
    t = t_first
    for _ in range(n):
        a, b = point(rng.uniform(near_m, 9.0)), point(rng.uniform(near_m, 9.0))
        T = rng.uniform(0.5, 1.0)
        v0 = (b - a - 0.5 * np.array([0.0, 0.0, -GRAVITY_MPS2]) * T * T) / T
        out.append((t, t + T, ballistic_flight(a, v0, t)))
        t += T + 0.3
    return out


def _combined(flights: list[tuple[float, float, Any]]) -> Any:
    import numpy as np

    def at(t: float) -> tuple[Any, bool]:
        for t0, t1, f in flights:
            if t0 <= t <= t1:
                return f(t)
        return np.zeros(3), False

    return at


def _rectified_px(rect: Any, calib: Any, eye: str, px: Any) -> Any:
    import cv2
    import numpy as np

    e = calib.left if eye == "left" else calib.right
    R = rect.R1 if eye == "left" else _rect_r2(rect, calib)
    P = rect.P1 if eye == "left" else rect.P2
    return cv2.undistortPoints(np.asarray(px, float).reshape(1, 1, 2), e.K, e.dist, R=R, P=P).reshape(2)


def _rect_r2(rect: Any, calib: Any) -> Any:
    import cv2

    if not hasattr(rect, "_R2"):
        _, R2, *_ = cv2.stereoRectify(calib.left.K, calib.left.dist, calib.right.K, calib.right.dist, calib.size,
                                      calib.R, calib.T.reshape(3, 1), flags=cv2.CALIB_ZERO_DISPARITY, alpha=0.0)
        rect._R2 = R2
    return rect._R2


def _sim_detector(srig: Any, resolution: str, workdir: Path) -> Any:
    from esther_camera_rig.detect import StereoDetector
    from esther_camera_rig.zedcalib import Rectification, read_zed_conf
    from esther_sim.zedconf import write_zed_conf

    conf = write_zed_conf(srig, workdir / f"SN{srig.serial}.conf")
    calib = read_zed_conf(conf, resolution)
    return StereoDetector(Rectification.build(calib), srig.pose), calib


def _sequence_run(srig: Any, resolution: str, workdir: Path, n_flights: int, exposure_s: float | None, *,
                  seed: int) -> dict[str, Any]:
    """Flights across the rig's view: per-stage cost, recall (>= 10 px balls seen by both eyes), centroid error."""
    import time

    import numpy as np

    from esther_sim import render

    det, calib = _sim_detector(srig, resolution, workdir)
    renderer = render.StereoRenderer(srig, resolution, seed=seed)
    rng = np.random.default_rng(seed)
    warm = 1.0
    # Start near enough that some balls are 16 px across at this resolution (FHD: 4.4 m, VGA: 1.5 m).
    near = min(2.5, det.rect.f * 2 * 0.0335 / 16.0)
    flights = _flights(srig, rng, n_flights, warm, near)
    ball_at = _combined(flights)
    fps = 30.0
    n = int((flights[-1][1] + 0.2) * fps)
    stages: dict[str, list[float]] = {"rectify_ms": [], "detect_ms": [], "stereo_ms": [], "total_ms": [], "cpu_ms": []}
    visible = found = visible_small = found_small = 0
    px_err: list[float] = []
    for k in range(n):
        t = k / fps
        frame = renderer.render(t, ball_at, exposure_s)
        w = frame.shape[1] // 2
        c0 = time.process_time()
        res = det.process(frame[:, :w], frame[:, w:], t)
        cpu = (time.process_time() - c0) * 1e3
        for key in ("rectify_ms", "detect_ms", "stereo_ms", "total_ms"):
            stages[key].append(getattr(res, key))
        stages["cpu_ms"].append(cpu)
        p, vis = ball_at(t)
        if not vis:
            continue
        proj = renderer.project_ball(p)
        if proj is None or not (renderer.in_image(proj.left_px, 3) and renderer.in_image(proj.right_px, 3)):
            continue
        big = 2.0 * proj.radius_px >= 10.0
        visible += big
        visible_small += not big
        if res.fix is not None and np.linalg.norm(res.fix.position - p) < 0.5 + 0.1 * res.fix.depth:
            found += big
            found_small += not big
            tl = _rectified_px(det.rect, calib, "left", proj.left_px)
            tr = _rectified_px(det.rect, calib, "right", proj.right_px)
            px_err += [res.fix.left.x - tl[0], res.fix.left.y - tl[1], res.fix.right.x - tr[0], res.fix.right.y - tr[1]]
    out: dict[str, Any] = {k: float(np.mean(v)) for k, v in stages.items()}
    out["pairs_per_s"] = 1000.0 / out["total_ms"]
    out["pairs_per_s_cpu"] = 1000.0 / out["cpu_ms"]
    out["frames"] = n
    out["visible_ge10px"] = visible
    out["recall_ge10px"] = found / visible if visible else None
    out["visible_lt10px"] = visible_small
    out["recall_lt10px"] = found_small / visible_small if visible_small else None
    out["centroid_rms_px"] = float(np.sqrt(np.mean(np.square(px_err)))) if px_err else None
    return out


def _depth_run(srig: Any, resolution: str, workdir: Path, seed: int, png: Path | None) -> dict[str, Any]:
    """The paper's rail: measured against true depth along the optical axis, 3-11 m, and 3D error by distance."""
    import numpy as np

    from esther_sim import render

    det, _ = _sim_detector(srig, resolution, workdir)
    renderer = render.StereoRenderer(srig, resolution, seed=seed)
    rail = sim_rail(srig, near_m=2.8, far_m=11.6, speed_mps=1.5)
    true_p, meas_p, _ = rail_run(det, renderer, rail, 30.0, srig.exposure_ms / 1000.0)
    inv = det.rect_pose.inverse()
    D_true = inv.apply(true_p)[:, 2]
    D_meas = inv.apply(meas_p)[:, 2]
    err3 = np.linalg.norm(meas_p - true_p, axis=1)
    bins = []
    for centre in (3.0, 4.0, 5.0, 6.0, 7.0, 8.0, 9.0, 10.0, 11.0):
        m = np.abs(D_true - centre) <= 0.5
        if m.sum() >= 3:
            bins.append({"depth_m": centre, "n": int(m.sum()), "err3d_rms_m": float(np.sqrt(np.mean(err3[m] ** 2))),
                         "err3d_p95_m": float(np.percentile(err3[m], 95)),
                         "depth_bias_m": float(np.mean(D_meas[m] - D_true[m]))})
    at8 = next((b for b in bins if b["depth_m"] == 8.0), None)
    paper_band_8 = PAPER_DEPTH_BANDS[8.05][1] - PAPER_DEPTH_BANDS[8.05][0]
    if png is not None:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig, ax = plt.subplots(figsize=(5.5, 5))
        ax.plot(D_true, D_meas, ".", ms=3, alpha=0.6, label=f"this rig ({resolution}, rendered rail)")
        for d, (lo, hi) in PAPER_DEPTH_BANDS.items():
            ax.errorbar([d], [(lo + hi) / 2], yerr=[[(hi - lo) / 2], [(hi - lo) / 2]], fmt="s", color="C3",
                        capsize=4, label="ESTHER paper (range)" if d == 3.05 else None)
        ax.plot([2.5, 12], [2.5, 12], "k--", lw=0.8, label="measured = true")
        ax.set_xlabel("ground-truth depth (m)")
        ax.set_ylabel("measured depth (m)")
        ax.set_xlim(2.5, 12)
        ax.set_ylim(2.5, 12)
        ax.legend(loc="upper left")
        ax.grid(alpha=0.3)
        fig.tight_layout()
        png.parent.mkdir(parents=True, exist_ok=True)
        fig.savefig(png, dpi=120)
        plt.close(fig)
    span = [float(D_true.min()), float(D_true.max())] if len(D_true) else None
    return {"detections": len(D_true), "depth_range_m": span,
            "bins": bins, "err3d_at_8m_p95_m": at8["err3d_p95_m"] if at8 else None,
            "err3d_at_8m_rms_m": at8["err3d_rms_m"] if at8 else None,
            "paper_band_at_8m_m": paper_band_8, "goal_err3d_at_8m_m": paper_band_8 / 2.0,
            "png": str(png) if png is not None else None}


def _false_run(srig: Any, resolution: str, workdir: Path, minutes: float, seed: int) -> dict[str, Any]:
    """Ball-free footage with a person walking and an orange object: every fix is a false detection."""
    import numpy as np

    from esther_sim import render

    det, _ = _sim_detector(srig, resolution, workdir)
    renderer = render.StereoRenderer(srig, resolution, seed=seed)
    # In the rig's view: the person paces across it 5 m out, the orange cone stands 7 m out.
    fwd = srig.pose.R[:, 2].copy()
    fwd[2] = 0.0
    fwd /= np.linalg.norm(fwd)
    left = np.array([-fwd[1], fwd[0], 0.0])
    ground = srig.pose.t.copy()
    ground[2] = 0.0
    cone = ground + 7.0 * fwd + 1.0 * left

    def pacing(t: float) -> tuple[float, float]:
        u = (1.2 * t) % 8.0
        s = -2.0 + (u if u < 4.0 else 8.0 - u)
        p = ground + 5.0 * fwd + s * left
        return float(p[0]), float(p[1])

    person = render.Person(pacing)
    orange = render.OrangeObject((float(cone[0]), float(cone[1])))
    fps = 30.0
    n = int(minutes * 60 * fps)
    false = 0
    person_px = orange_px = 0
    for k in range(n):
        t = k / fps
        frame = renderer.render(t, None, None, (person, orange))
        w = frame.shape[1] // 2
        res = det.process(frame[:, :w], frame[:, w:], t)
        false += res.fix is not None
        if k == 0:
            ref = renderer.render(t, None, None, ())
            diff = np.any(frame.astype(int) - ref.astype(int) > 40, axis=2)[:, :w]
            person_px = int(diff.sum())
    # Whether the distractors show: the orange object alone against the empty scene.
    a = renderer.render(0.0, None, None, (orange,))
    b = renderer.render(0.0, None, None, ())
    orange_px = int(np.any(np.abs(a.astype(int) - b.astype(int)) > 40, axis=2)[:, : a.shape[1] // 2].sum())
    return {"resolution": resolution, "minutes": minutes, "frames": n, "false_detections": false,
            "distractor_pixels_first_frame": person_px, "orange_object_pixels": orange_px}


@bench_app.command("vision")
def bench_vision(  # noqa: PLR0917 - typer options
    json_out: Annotated[Path | None, typer.Option("--json", help="write the figures here")] = None,
    png: Annotated[Path, typer.Option("--png", help="measured-versus-true depth figure")] = Path(
        "reports/vision_depth.png"),
    rig: Annotated[str, typer.Option("--rig", help="simulated rig")] = "rig1",
    layout: LayoutOpt = "court",
    flights: Annotated[int, typer.Option("--flights", min=1, help="ball flights per resolution")] = 12,
    false_minutes: Annotated[float, typer.Option("--false-minutes", min=0.0, help="ball-free footage")] = 5.0,
    false_resolution: Annotated[str, typer.Option("--false-resolution", help="its resolution")] = "VGA",
    seed: int = 0,
    sections: Annotated[str, typer.Option(help="comma list of: speed, depth, false")] = "speed,depth,false",
) -> None:
    """Per resolution: ms per stereo pair by stage and pairs/s on one core; on rendered sequences with
    truth: centroid error, 3D error against distance (PNG), recall, false detections."""
    import tempfile

    import cv2

    cv2.setNumThreads(1)  # one core, as on a rig's share of a Jetson
    srig = _sim_rig(layout, rig)
    result: dict[str, Any] = {"benchmark": "vision", "rig": rig, "layout": layout,
                              "conditions": "rendered frames (esther_sim.render), one core (cv2.setNumThreads(1)), "
                                            "the rig's true pose as extrinsics; timings exclude rendering"}
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        per_res: dict[str, Any] = {}
        wanted = {x.strip() for x in sections.split(",")}
        for res in ("FHD", "HD", "VGA") if "speed" in wanted else ():
            typer.echo(f"[{res}] flights with the rig's exposure ...", err=True)
            blurred = _sequence_run(srig, res, work, flights, None, seed=seed)
            typer.echo(f"[{res}] unblurred (zero exposure) ...", err=True)
            sharp = _sequence_run(srig, res, work, max(1, flights // 2), 0.0, seed=seed + 1)
            per_res[res] = {**{k: blurred[k] for k in ("rectify_ms", "detect_ms", "stereo_ms", "total_ms", "cpu_ms",
                                                       "pairs_per_s", "pairs_per_s_cpu", "frames")},
                            "recall_ge10px": blurred["recall_ge10px"], "visible_ge10px": blurred["visible_ge10px"],
                            "recall_lt10px": blurred["recall_lt10px"], "visible_lt10px": blurred["visible_lt10px"],
                            "centroid_rms_px_blurred": blurred["centroid_rms_px"],
                            "centroid_rms_px_unblurred": sharp["centroid_rms_px"],
                            "recall_ge10px_unblurred": sharp["recall_ge10px"]}
        result["per_resolution"] = per_res
        if "depth" in wanted:
            typer.echo("[FHD] rail 3-11 m ...", err=True)
            result["depth"] = _depth_run(srig, "FHD", work, seed, png)
        if false_minutes > 0 and "false" in wanted:
            typer.echo(f"[{false_resolution}] {false_minutes} min of ball-free footage ...", err=True)
            result["false"] = _false_run(srig, false_resolution, work, false_minutes, seed)
    paper_band_8 = PAPER_DEPTH_BANDS[8.05][1] - PAPER_DEPTH_BANDS[8.05][0]
    result["goals"] = {"pairs_per_s_FHD": 30, "pairs_per_s_HD": 60, "centroid_rms_px_unblurred": 0.5,
                       "err3d_at_8m_m": paper_band_8 / 2.0, "recall_ge10px": 0.99, "false_detections": 0}
    for res, r in per_res.items():
        typer.echo(f"{res:>4}: rectify {r['rectify_ms']:.2f} ms, detect {r['detect_ms']:.2f} ms, stereo "
                   f"{r['stereo_ms']:.2f} ms, total {r['total_ms']:.2f} ms -> {r['pairs_per_s']:.0f} pairs/s "
                   f"(cpu {r['pairs_per_s_cpu']:.0f}); recall >=10px {r['recall_ge10px']}, "
                   f"centroid rms {r['centroid_rms_px_unblurred']} px unblurred / "
                   f"{r['centroid_rms_px_blurred']} blurred")
    d = result.get("depth")
    if d is not None:
        typer.echo(f"depth: {d['detections']} fixes, 3D error at 8 m p95 {d['err3d_at_8m_p95_m']} m "
                   f"(goal <= {d['goal_err3d_at_8m_m']:.2f}); figure {d['png']}")
        for b in d["bins"]:
            typer.echo(f"  {b['depth_m']:5.1f} m: n {b['n']:4d}, 3D rms {b['err3d_rms_m']:.3f} m, "
                       f"p95 {b['err3d_p95_m']:.3f} m, depth bias {b['depth_bias_m']:+.3f} m")
    if "false" in result:
        f = result["false"]
        typer.echo(f"false detections: {f['false_detections']} in {f['minutes']} min at {f['resolution']} "
                   f"({f['frames']} frames)")
    if json_out is not None:
        json_out.parent.mkdir(parents=True, exist_ok=True)
        json_out.write_text(json.dumps(result, indent=2))
