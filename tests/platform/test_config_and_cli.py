"""Settings files and the CLI's clear errors."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from esther_shared.config import ConfigError, load_settings
from esther_shared.node import ServiceSettings

ESTHER = [sys.executable, "-m", "esther_stack"]


def test_settings_file_and_overrides(tmp_path: Path) -> None:
    f = tmp_path / "s.yaml"
    f.write_text("instance: rig4\nbus:\n  connect: [tcp/10.0.0.1:7447]\n")
    s = load_settings(ServiceSettings, f, ["stats_period_s=0.5", "bus.lease_ms=3000"])
    assert s.instance == "rig4" and s.stats_period_s == 0.5 and s.bus.lease_ms == 3000
    assert s.bus.connect == ["tcp/10.0.0.1:7447"]


@pytest.mark.parametrize(
    ("text", "field"),
    [("instance: [1, 2]\n", "instance"), ("bus:\n  lease_ms: 10\n", "bus.lease_ms"), ("nonsense: 1\n", "nonsense"),
     ("- a\n- b\n", "<file>"), ("a: [\n", "<file>")],
)
def test_bad_settings_name_file_and_field(tmp_path: Path, text: str, field: str) -> None:
    f = tmp_path / "bad.yaml"
    f.write_text(text)
    with pytest.raises(ConfigError) as e:
        load_settings(ServiceSettings, f)
    assert e.value.field == field and str(f) in str(e.value)


def test_missing_file() -> None:
    with pytest.raises(ConfigError, match="no such file"):
        load_settings(ServiceSettings, "/nonexistent/x.yaml")


def test_help_is_a_map() -> None:
    out = subprocess.run([*ESTHER, "--help"], capture_output=True, text=True, check=True).stdout
    for cmd in ("service", "router", "bench"):
        assert cmd in out


def test_unknown_service_is_a_one_line_error() -> None:
    r = subprocess.run([*ESTHER, "service", "nope"], check=False, capture_output=True, text=True)
    assert r.returncode == 2
    assert r.stderr.strip().startswith("error: no service named 'nope'")
    assert len(r.stderr.strip().splitlines()) == 1
