"""``esther status`` and ``esther doctor``: what is running, and whether a court is fit to play.

Both are clients of the router like any service. On a court (mTLS) they present the ``ops``
identity's certificate: ``--certs DIR`` (or ``ESTHER_CERTS``) holding ``ca.pem``, ``ops.pem`` and
``ops.key`` as ``esther certs init`` writes them.
"""

from __future__ import annotations

import datetime as dt
import json
import math
import os
import shutil
import statistics
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Any

import typer

from esther_stack.cli import app, fail

ROUTER_HELP = "router endpoint, e.g. tcp/192.168.1.10:7447 or tls/onboard.local:7447"
CERTS_HELP = "directory with ca.pem, ops.pem and ops.key (esther certs init); default $ESTHER_CERTS"
CERTS_ENV = "ESTHER_CERTS"


def cli_bus_settings(connect: str | None, certs: Path | None = None, robot: str = "esther",
                     identity: str = "ops", timeout_ms: int = 2000) -> Any:
    """Bus settings of an operator's command: fail fast when no router answers (not wait for one);
    mTLS as ``identity`` when a certificate directory is given (or ``$ESTHER_CERTS`` is set)."""
    from esther_shared.bus.settings import DEFAULT_ENDPOINT, BusSettings, TlsSettings

    certs = certs or (Path(os.environ[CERTS_ENV]) if os.environ.get(CERTS_ENV) else None)
    tls = None
    if certs is not None:
        d = certs.expanduser()
        tls = TlsSettings(ca=d / "ca.pem", cert=d / f"{identity}.pem", key=d / f"{identity}.key")
    return BusSettings(connect=[connect or DEFAULT_ENDPOINT], robot=robot, connect_timeout_ms=timeout_ms, tls=tls)


def open_cli_bus(connect: str | None, certs: Path | None = None, robot: str = "esther") -> tuple[Any, Any]:
    """(bus, scheduler) for a CLI command, or a one-line error (exit 1) when no router answers."""
    from pydantic import ValidationError

    from esther_shared.bus.zenoh_bus import ZenohBus
    from esther_shared.scheduler import ThreadScheduler

    try:
        settings = cli_bus_settings(connect, certs, robot)
    except ValidationError as exc:
        err = exc.errors(include_url=False)[0]
        loc = ".".join(str(x) for x in err.get("loc", ()))
        where = f"{loc}: " if loc else ""
        raise fail(f"bus settings: {where}{err.get('msg', 'invalid').removeprefix('Value error, ')} "
                   f"(mTLS as ops: --certs DIR or ${CERTS_ENV})") from None
    where = ", ".join(settings.connect)
    sched = ThreadScheduler(name="cli")
    sched.start()
    try:
        bus = ZenohBus(settings, sched)
    except Exception as exc:
        sched.stop()
        reason = str(exc).split(" at ")[0]
        raise fail(f"no router answered at {where} ({reason})", code=1) from None
    if not bus.router_connected():
        bus.close()
        sched.stop()
        raise fail(f"no router answered at {where} (start one: esther router)", code=1)
    return bus, sched


# ---------------------------------------------------------------------------------------------
# observing the bus


@dataclass
class RigClock:
    """Clock evidence of one rig: its own report, and capture stamps against arrival here."""

    reported_ms: float | None = None
    min_delay_ms: float = math.inf  # min over detections of (arrival here - capture stamp)
    count: int = 0


@dataclass
class Snapshot:
    alive: set[tuple[str, str]] = field(default_factory=set)
    stats: dict[tuple[str, str], Any] = field(default_factory=dict)
    health: dict[tuple[str, str], Any] = field(default_factory=dict)
    mode: Any = None
    rigs: dict[str, RigClock] = field(default_factory=dict)


def observe(bus: Any, robot: str, window_s: float, now: Callable[[], float] = time.time) -> Snapshot:
    """Listen to liveliness, statistics, health, mode and detections for ``window_s``."""
    from esther_shared.keys import Keys

    keys = Keys(robot)
    snap = Snapshot()
    lock = threading.Lock()

    def on_stats(m: Any, _k: str) -> None:
        with lock:
            snap.stats[(m.service, m.instance)] = m

    def on_health(m: Any, _k: str) -> None:
        with lock:
            snap.health[(m.service, m.instance)] = m
            if m.service == "camera_rig" and m.clock_offset_ms is not None:
                snap.rigs.setdefault(m.instance, RigClock()).reported_ms = m.clock_offset_ms

    def on_mode(m: Any, _k: str) -> None:
        with lock:
            snap.mode = m

    def on_detection(m: Any, _k: str) -> None:
        delay = (now() - m.stamp) * 1e3
        with lock:
            rc = snap.rigs.setdefault(m.rig_id, RigClock())
            rc.min_delay_ms = min(rc.min_delay_ms, delay)
            rc.count += 1

    subs = [bus.subscribe(keys.all_stats, on_stats), bus.subscribe(keys.all_health, on_health),
            bus.subscribe(keys.mode, on_mode), bus.subscribe(keys.all_detections, on_detection)]
    for key in bus.alive_now(keys.all_alive, timeout_s=min(2.0, max(0.5, window_s))):
        parsed = keys.parse_alive(key)
        if parsed:
            snap.alive.add(parsed)
    time.sleep(window_s)
    for key in bus.alive_now(keys.all_alive, timeout_s=1.0):
        parsed = keys.parse_alive(key)
        if parsed:
            snap.alive.add(parsed)
    for sub in subs:
        sub.close()
    with lock:
        return Snapshot(set(snap.alive), dict(snap.stats), dict(snap.health), snap.mode, dict(snap.rigs))


def _fmt(v: float | None, unit: str = "") -> str:
    return "-" if v is None or not math.isfinite(v) else f"{v:.1f}{unit}"


def status_rows(snap: Snapshot) -> list[dict[str, Any]]:
    """One row per service instance seen (alive, or reporting without a token)."""
    rows = []
    for svc, inst in sorted(snap.alive | set(snap.stats) | set(snap.health)):
        st, h = snap.stats.get((svc, inst)), snap.health.get((svc, inst))
        ins = [t for t in st.topics if t.direction == "in"] if st else []
        outs = [t for t in st.topics if t.direction == "out"] if st else []
        p50 = [t.latency_p50_ms for t in ins if t.latency_p50_ms is not None]
        p99 = [t.latency_p99_ms for t in ins if t.latency_p99_ms is not None]
        rows.append({
            "service": svc, "instance": inst, "alive": (svc, inst) in snap.alive,
            "health": h.level.value if h else None, "summary": h.summary if h else "",
            "rate_hz": (h.rate_hz if h and h.rate_hz > 0 else (max((t.rate_hz for t in outs), default=0.0)
                                                                if st else None)),
            "in_hz": sum(t.rate_hz for t in ins) if st else None,
            "out_hz": sum(t.rate_hz for t in outs) if st else None,
            "latency_p50_ms": max(p50) if p50 else None, "latency_p99_ms": max(p99) if p99 else None,
            "rejected": sum(t.rejected for t in ins) if st else None,
            "uptime_s": st.uptime_s if st else None,
            "last_error": h.last_error if h else "",
        })
    return rows


def rig_clock_rows(snap: Snapshot) -> list[dict[str, Any]]:
    """Each rig's clock offset: as it reports it, else measured here from its detections' stamps.

    The measured figure is the smallest (arrival - capture) delay: the rig's processing and the
    link's latency minus its clock's lead. Rigs on one synchronised clock with one pipeline show
    the same figure; a difference between rigs is the difference of their clocks (doctor checks it).
    """
    return [{"rig": rig, "reported_offset_ms": rc.reported_ms,
             "min_delay_ms": rc.min_delay_ms if math.isfinite(rc.min_delay_ms) else None,
             "detections": rc.count}
            for rig, rc in sorted(snap.rigs.items())]


@app.command()
def status(
    connect: Annotated[str | None, typer.Option("--connect", help=ROUTER_HELP)] = None,
    certs: Annotated[Path | None, typer.Option("--certs", help=CERTS_HELP)] = None,
    robot: Annotated[str, typer.Option(help="robot name in the keys")] = "esther",
    window_s: Annotated[float, typer.Option(min=0.2, max=60.0, help="listen this long (services report "
                                            "once a second)")] = 2.5,
    json_out: Annotated[bool, typer.Option("--json", help="print JSON instead of a table")] = False,
) -> None:
    """Every service's liveliness, rates, latencies and last error; the robot's mode; rig clocks."""
    bus, sched = open_cli_bus(connect, certs, robot)
    try:
        snap = observe(bus, robot, window_s)
    finally:
        bus.close()
        sched.stop()
    rows, clocks = status_rows(snap), rig_clock_rows(snap)
    mode = snap.mode
    if json_out:
        typer.echo(json.dumps({"mode": mode.model_dump(mode="json") if mode else None, "services": rows,
                               "rig_clocks": clocks}, indent=2))
        return
    typer.echo(f"mode: {mode.mode.value} (by {mode.source}{': ' + mode.reason if mode.reason else ''})"
               if mode else "mode: unknown (no base driver publishing keys.mode)")
    if not rows:
        typer.echo("no services on the bus")
    else:
        typer.echo(f"{'service/instance':<26} {'alive':<5} {'health':<8} {'rate':>8} {'in':>8} {'out':>8} "
                   f"{'p50':>8} {'p99':>8} {'rej':>5}  last error")
        for r in rows:
            typer.echo(f"{r['service'] + '/' + r['instance']:<26} {'yes' if r['alive'] else 'NO':<5} "
                       f"{r['health'] or '-':<8} {_fmt(r['rate_hz']):>8} {_fmt(r['in_hz']):>8} "
                       f"{_fmt(r['out_hz']):>8} {_fmt(r['latency_p50_ms']):>8} {_fmt(r['latency_p99_ms']):>8} "
                       f"{'-' if r['rejected'] is None else r['rejected']:>5}  {r['last_error'][:60]}")
    for c in clocks:
        typer.echo(f"rig {c['rig']}: clock offset reported {_fmt(c['reported_offset_ms'], ' ms')}, "
                   f"measured min capture-to-arrival {_fmt(c['min_delay_ms'], ' ms')} over {c['detections']} "
                   "detections")


# ---------------------------------------------------------------------------------------------
# doctor


@dataclass
class Check:
    name: str
    ok: bool
    detail: str
    warn: bool = False  # a warning does not fail the doctor

    def line(self) -> str:
        tag = "ok  " if self.ok else ("warn" if self.warn else "FAIL")
        return f"{tag}  {self.name}: {self.detail}"


def check_config(spec: str, insecure: bool = False) -> Check:
    """``NAME=FILE``: validate FILE against service NAME's settings (``router`` for the router's)."""
    from esther_shared import runtime
    from esther_shared.bus.settings import RouterSettings, plaintext
    from esther_shared.config import ConfigError, load_settings

    name, sep, path = spec.partition("=")
    if not sep or not name or not path:
        return Check(f"config {spec}", False, "expected NAME=FILE, e.g. fusion=deploy/court/fusion.yaml")
    label = f"config {name}"
    try:
        if name == "router":
            rs = load_settings(RouterSettings, path)
            if rs.require_tls and not insecure and plaintext(rs.listen):
                return Check(label, False, f"{path}: plaintext listen endpoints {plaintext(rs.listen)} "
                                           "with require_tls")
            return Check(label, True, f"{path} valid" + (", mTLS" if rs.tls else "") + (", ACL" if rs.acl else ""))
        cls = runtime.load_node_class(name)
        settings = load_settings(cls.settings_model, path)
        runtime.check_transport(settings.bus, insecure)
    except (ConfigError, KeyError, TypeError) as exc:
        return Check(label, False, str(exc).strip('"'))
    tls = "mTLS" if settings.bus.tls else "plaintext"
    return Check(label, True, f"{path} valid ({tls}, bus {', '.join(settings.bus.connect)})")


def check_calibration(path: Path, max_age_days: float, today: dt.datetime | None = None) -> Check:
    """A rig's extrinsics file: valid, and younger than ``max_age_days`` (its ``created`` stamp,
    else the file's modification time)."""
    from esther_shared.config import ConfigError

    label = f"calibration {path}"
    try:
        from esther_camera_rig.config import load_extrinsics

        ext = load_extrinsics(path)
    except ConfigError as exc:
        return Check(label, False, str(exc))
    except ImportError:
        return Check(label, False, "the camera_rig package is not installed here")
    now = today or dt.datetime.now(dt.UTC)
    created = None
    if ext.created:
        try:
            created = dt.datetime.fromisoformat(ext.created)
            if created.tzinfo is None:
                created = created.replace(tzinfo=dt.UTC)
        except ValueError:
            created = None
    source = "created"
    if created is None:
        created, source = dt.datetime.fromtimestamp(path.stat().st_mtime, dt.UTC), "file time"
    age = (now - created).total_seconds() / 86400.0
    detail = f"rig {ext.rig_id}, {age:.1f} days old ({source} {created.isoformat(timespec='seconds')})"
    if age > max_age_days:
        return Check(label, False, detail + f": older than {max_age_days:g} days, recalibrate (esther calibrate)",
                     warn=True)
    return Check(label, True, detail)


def check_disk(path: Path, min_free_gb: float) -> Check:
    p = path.expanduser()
    probe = p
    while not probe.exists() and probe != probe.parent:
        probe = probe.parent
    usage = shutil.disk_usage(probe)
    free_gb = usage.free / 1e9
    detail = f"{free_gb:.1f} GB free under {probe} (need {min_free_gb:g} GB)"
    return Check(f"disk {p}", free_gb >= min_free_gb, detail)


def check_clocks(snap: Snapshot, max_spread_ms: float) -> list[Check]:
    """Clock sync between rigs, measured through the bus: reported offsets, and the spread of the
    rigs' smallest capture-to-arrival delays (equal when their clocks agree)."""
    out: list[Check] = []
    clocks = rig_clock_rows(snap)
    reported = {c["rig"]: c["reported_offset_ms"] for c in clocks if c["reported_offset_ms"] is not None}
    for rig, off in sorted(reported.items()):
        out.append(Check(f"clock rig {rig}", abs(off) <= max_spread_ms, f"reports {off:+.1f} ms from the court clock"))
    measured = {c["rig"]: c["min_delay_ms"] for c in clocks if c["min_delay_ms"] is not None}
    if len(measured) >= 2:
        lo, hi = min(measured.values()), max(measured.values())
        mid = statistics.median(measured.values())
        worst = max(measured, key=lambda r: abs(measured[r] - mid))
        spread = hi - lo
        out.append(Check("clock sync between rigs", spread <= max_spread_ms,
                         f"capture-to-arrival minimum spread {spread:.1f} ms over {len(measured)} rigs "
                         f"(max {max_spread_ms:g}); " + ", ".join(f"{r} {v:.1f}" for r, v in sorted(measured.items()))
                         + ("" if spread <= max_spread_ms else f"; check chrony on {worst}")))
    elif not reported:
        out.append(Check("clock sync between rigs", False, f"fewer than two rigs publishing detections "
                         f"({len(measured)}): nothing to compare", warn=True))
    return out


@app.command()
def doctor(  # noqa: PLR0917 - typer options
    config: Annotated[list[str] | None, typer.Option("--config", help="NAME=FILE: a service's (or the router's) "
                                                     "settings file to validate (repeatable)")] = None,
    extrinsics: Annotated[list[Path] | None, typer.Option("--extrinsics", help="a rig's extrinsics file: its "
                                                          "calibration age (repeatable)")] = None,
    max_calibration_age_days: Annotated[float, typer.Option(min=0.0)] = 30.0,
    recordings: Annotated[Path, typer.Option(help="where recordings go")] = Path("~/.esther/recordings"),
    min_free_gb: Annotated[float, typer.Option(min=0.0, help="free disk needed there (a match at 150 Hz of "
                                               "detections is ~1 GB/h with images off)")] = 10.0,
    connect: Annotated[str | None, typer.Option("--connect", help=ROUTER_HELP)] = None,
    certs: Annotated[Path | None, typer.Option("--certs", help=CERTS_HELP)] = None,
    robot: Annotated[str, typer.Option(help="robot name in the keys")] = "esther",
    offline: Annotated[bool, typer.Option("--offline", help="skip the checks through the bus")] = False,
    window_s: Annotated[float, typer.Option(min=0.5, max=120.0, help="listen this long for clocks")] = 3.0,
    max_clock_spread_ms: Annotated[float, typer.Option(min=0.0, help="rigs' clocks must agree within this "
                                                       "(the fusion replays late measurements, not skewed ones)")]
    = 5.0,
    insecure: Annotated[bool, typer.Option("--insecure", help="accept plaintext endpoints in configs that "
                                           "require TLS")] = False,
) -> None:
    """Is the court fit to play: configuration files, calibration age, clock sync, free disk."""
    checks: list[Check] = [check_config(c, insecure) for c in config or []]
    for p in extrinsics or []:
        checks.append(check_calibration(p, max_calibration_age_days) if p.exists()
                      else Check(f"calibration {p}", False, "no such file"))
    checks.append(check_disk(recordings, min_free_gb))
    if not offline:
        from pydantic import ValidationError

        try:
            settings = cli_bus_settings(connect, certs, robot)
        except ValidationError as exc:
            checks.append(Check("bus", False, f"settings: {exc.errors(include_url=False)[0].get('msg')}"))
            settings = None
        if settings is not None:
            from esther_shared.bus.zenoh_bus import ZenohBus
            from esther_shared.scheduler import ThreadScheduler

            sched = ThreadScheduler(name="doctor")
            sched.start()
            bus = None
            try:
                bus = ZenohBus(settings, sched)
                if not bus.router_connected():
                    raise RuntimeError("not connected")
            except Exception as exc:
                checks.append(Check("bus", False, f"no router answered at {', '.join(settings.connect)} "
                                                  f"({str(exc).split(' at ')[0]})"))
            else:
                snap = observe(bus, robot, window_s)
                names = sorted(f"{s}/{i}" for s, i in snap.alive)
                checks.append(Check("bus", True, f"router at {', '.join(settings.connect)}; alive: "
                                                 + (", ".join(names) or "nothing")))
                checks.extend(check_clocks(snap, max_clock_spread_ms))
            finally:
                if bus is not None:
                    bus.close()
                sched.stop()
    for c in checks:
        typer.echo(c.line())
    failed = [c for c in checks if not c.ok and not c.warn]
    if failed:
        typer.echo(f"{len(failed)} check(s) failed", err=True)
        raise typer.Exit(1)
