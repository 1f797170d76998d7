"""A court refuses plaintext endpoints unless --insecure is explicit; TLS settings become zenoh's."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from typer.testing import CliRunner

from esther_shared.bus.settings import AclSettings, BusSettings, RouterSettings, plaintext
from esther_shared.config import ConfigError, load_settings
from esther_shared.runtime import check_transport, main
from esther_stack.cli import app

runner = CliRunner()


def test_plaintext_endpoints_are_refused_where_tls_is_required(court_certs: Path, tls_for) -> None:
    court = BusSettings(connect=["tcp/10.0.0.1:7447"], require_tls=True)
    with pytest.raises(ConfigError, match="--insecure"):
        check_transport(court)
    check_transport(court, insecure=True)
    check_transport(BusSettings(connect=["tcp/127.0.0.1:7447"]))  # a simulated deployment: either way
    check_transport(BusSettings(connect=["tls/onboard:7447"], tls=tls_for(court_certs, "fusion"), require_tls=True))
    assert plaintext(["tls/a:1", "tcp/b:2", "quic/c:3", "udp/d:4"]) == ["tcp/b:2", "udp/d:4"]


def test_services_start_only_through_the_check(court_certs: Path) -> None:
    r = runner.invoke(app, ["service", "fusion", "--set", "bus.require_tls=true"])
    assert r.exit_code == 2
    assert "bus.connect" in r.output and "--insecure" in r.output
    assert main(None, ["fusion", "--set", "bus.require_tls=true"]) == 2
    r = runner.invoke(app, ["router", "--config", "/nonexistent.yaml"])
    assert r.exit_code == 2 and "no such file" in r.output


def test_router_refuses_plaintext_where_required(tmp_path: Path) -> None:
    cfg = tmp_path / "router.yaml"
    cfg.write_text("listen: ['tcp/127.0.0.1:7447']\nrequire_tls: true\n")
    r = runner.invoke(app, ["router", "--config", str(cfg)])
    assert r.exit_code == 2 and "--insecure" in r.output


def test_tls_files_must_exist_and_tls_endpoints_need_them(tmp_path: Path) -> None:
    cfg = tmp_path / "svc.yaml"
    cfg.write_text(json.dumps({"connect": ["tls/onboard:7447"], "tls": {"ca": str(tmp_path / "ca.pem"),
                                                                       "cert": "x.pem", "key": "x.key"}}))
    with pytest.raises(ConfigError, match=r"tls\.ca"):
        load_settings(BusSettings, cfg)
    with pytest.raises(ValueError, match=r"bus\.tls"):
        BusSettings(connect=["tls/onboard:7447"])


def test_zenoh_configs_carry_mtls_and_the_acl(court_certs: Path, tls_for) -> None:
    client = json.loads(BusSettings(connect=["tls/localhost:7447"], tls=tls_for(court_certs, "ops")).zenoh_config())
    tls = client["transport"]["link"]["tls"]
    assert tls["enable_mtls"] is True and tls["connect_certificate"].endswith("ops.pem")
    assert tls["root_ca_certificate"].endswith("ca.pem") and tls["verify_name_on_connect"] is True
    router = json.loads(RouterSettings(listen=["tls/0.0.0.0:7447"], tls=tls_for(court_certs, "router"),
                                       acl=AclSettings(rigs=["a"])).zenoh_config())
    assert router["transport"]["link"]["tls"]["listen_private_key"].endswith("router.key")
    assert router["access_control"]["default_permission"] == "deny"
    assert {s["id"] for s in router["access_control"]["subjects"]} == {"rig-a", "fusion", "strategizer", "base_driver",
                                                                       "arm_driver", "ops"}


def test_the_security_benchmark_runs_and_writes_its_figures(tmp_path: Path) -> None:
    out = tmp_path / "bench.json"
    r = runner.invoke(app, ["bench", "security", "--n", "100", "--json", str(out)])
    assert r.exit_code == 0, r.output
    figures = json.loads(out.read_text())
    assert figures["tcp_delivered"] > 0.9 and figures["mtls_acl_delivered"] > 0.9
    assert figures["mtls_acl_p50_ms"] > 0 and figures["mtls_acl_connect_ms"] > 0
