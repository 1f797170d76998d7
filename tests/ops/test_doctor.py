"""`esther doctor`: configuration files, calibration age, clock sync between rigs, free disk."""

from __future__ import annotations

import datetime as dt
import os
from pathlib import Path

import numpy as np
import yaml
from typer.testing import CliRunner
from zenoh_helpers import free_port

from esther_stack.cli import app
from esther_stack.commands.ops import RigClock, Snapshot, check_calibration, check_clocks, check_config, check_disk

runner = CliRunner()


def write(path: Path, data: dict) -> Path:
    path.write_text(yaml.safe_dump(data))
    return path


def test_config_files_validate_against_their_service(tmp_path: Path) -> None:
    good = write(tmp_path / "fusion.yaml", {"bus": {"connect": ["tcp/10.0.0.1:7447"]}})
    assert check_config(f"fusion={good}").ok
    bad = write(tmp_path / "bad.yaml", {"bus": {"lease_ms": "soon"}})
    c = check_config(f"fusion={bad}")
    assert not c.ok and "bus.lease_ms" in c.detail and str(bad) in c.detail
    assert not check_config(f"nosuchservice={good}").ok
    assert not check_config("fusion").ok  # not NAME=FILE


def test_a_court_config_refuses_plaintext_unless_insecure(tmp_path: Path) -> None:
    court = write(tmp_path / "court.yaml", {"bus": {"connect": ["tcp/10.0.0.1:7447"], "require_tls": True}})
    c = check_config(f"strategizer={court}")
    assert not c.ok and "--insecure" in c.detail
    assert check_config(f"strategizer={court}", insecure=True).ok
    router = write(tmp_path / "router.yaml", {"listen": ["tcp/0.0.0.0:7447"], "require_tls": True})
    assert not check_config(f"router={router}").ok
    missing = write(tmp_path / "tls.yaml", {"bus": {"connect": ["tls/onboard:7447"]}})
    c = check_config(f"fusion={missing}")
    assert not c.ok and "bus.tls" in c.detail


def test_calibration_age(tmp_path: Path) -> None:
    from esther_camera_rig.config import Extrinsics, write_extrinsics

    ext = Extrinsics(rig_id="rig4", position_m=(1.0, 2.0, 4.0), rotation=tuple(map(tuple, np.eye(3))),
                     created=(dt.datetime.now(dt.UTC) - dt.timedelta(days=40)).isoformat(timespec="seconds"))
    old = tmp_path / "rig4.yaml"
    write_extrinsics(old, ext)
    c = check_calibration(old, max_age_days=30)
    assert not c.ok and c.warn and "rig4" in c.detail and "40.0 days" in c.detail
    assert check_calibration(old, max_age_days=60).ok
    undated = tmp_path / "rig5.yaml"
    write_extrinsics(undated, ext.model_copy(update={"created": None, "rig_id": "rig5"}))
    os.utime(undated, (0, 0))  # the file's time stands in: 1970
    assert not check_calibration(undated, 30).ok
    broken = write(tmp_path / "broken.yaml", {"rig_id": "rig6", "position_m": [0, 0]})
    c = check_calibration(broken, 30)
    assert not c.ok and not c.warn and "position_m" in c.detail


def test_clock_sync_between_rigs_from_the_bus_evidence() -> None:
    snap = Snapshot(rigs={"rig1": RigClock(min_delay_ms=31.0, count=50), "rig2": RigClock(min_delay_ms=32.5, count=50),
                          "rig3": RigClock(min_delay_ms=52.0, count=50)})
    (c,) = check_clocks(snap, max_spread_ms=5.0)
    assert not c.ok and "21.0 ms" in c.detail and "rig3" in c.detail
    snap.rigs.pop("rig3")
    (c,) = check_clocks(snap, max_spread_ms=5.0)
    assert c.ok
    snap.rigs["rig6"] = RigClock(reported_ms=-20.0)
    checks = check_clocks(snap, max_spread_ms=5.0)
    assert [x.ok for x in checks if x.name == "clock rig rig6"] == [False]
    lonely = check_clocks(Snapshot(rigs={"rig1": RigClock(min_delay_ms=30.0, count=3)}), 5.0)
    assert [(x.ok, x.warn) for x in lonely] == [(False, True)]


def test_free_disk(tmp_path: Path) -> None:
    assert check_disk(tmp_path / "not" / "yet", 0.0).ok  # the nearest existing parent counts
    assert not check_disk(tmp_path, 1e9).ok


def test_the_command_prints_each_check_and_fails_on_any_failure(tmp_path: Path) -> None:
    good = write(tmp_path / "fusion.yaml", {})
    r = runner.invoke(app, ["doctor", "--offline", "--config", f"fusion={good}", "--recordings", str(tmp_path),
                            "--min-free-gb", "0"])
    assert r.exit_code == 0, r.output
    assert "ok    config fusion" in r.output and "ok    disk" in r.output
    r = runner.invoke(app, ["doctor", "--offline", "--config", f"fusion={tmp_path / 'missing.yaml'}",
                            "--extrinsics", str(tmp_path / "nope.yaml"), "--min-free-gb", "0"])
    assert r.exit_code == 1
    assert "FAIL  config fusion" in r.output and "FAIL  calibration" in r.output


def test_the_command_reports_no_router() -> None:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    r = runner.invoke(app, ["doctor", "--connect", endpoint, "--min-free-gb", "0"])
    assert r.exit_code == 1
    assert f"FAIL  bus: no router answered at {endpoint}" in r.output
