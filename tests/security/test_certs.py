"""`esther certs init`: a CA and one certificate per identity; keys 0600, never in a repository."""

from __future__ import annotations

import stat
from pathlib import Path

from cryptography import x509
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import NameOID
from typer.testing import CliRunner

from esther_stack.cli import app

runner = CliRunner()


def test_init_writes_a_ca_and_a_certificate_per_identity(court_certs: Path) -> None:
    ca = x509.load_pem_x509_certificate((court_certs / "ca.pem").read_bytes())
    assert ca.extensions.get_extension_for_class(x509.BasicConstraints).value.ca
    expect = {"router", "rig-rig1", "rig-rig2", "fusion", "strategizer", "base_driver", "arm_driver", "ops", "sim"}
    assert {p.stem for p in court_certs.glob("*.pem")} == expect | {"ca"}
    for ident in expect | {"ca"}:
        key = court_certs / f"{ident}.key"
        assert stat.S_IMODE(key.stat().st_mode) == 0o600, key
    for ident in expect:
        cert = x509.load_pem_x509_certificate((court_certs / f"{ident}.pem").read_bytes())
        assert cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)[0].value == ident
        assert cert.issuer == ca.subject
        pub = ca.public_key()
        assert isinstance(pub, ec.EllipticCurvePublicKey)
        cert.verify_directly_issued_by(ca)
    router = x509.load_pem_x509_certificate((court_certs / "router.pem").read_bytes())
    san = router.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
    assert "localhost" in san.get_values_for_type(x509.DNSName)
    assert [str(ip) for ip in san.get_values_for_type(x509.IPAddress)] == ["127.0.0.1"]


def test_the_command(tmp_path: Path) -> None:
    out = tmp_path / "court"
    r = runner.invoke(app, ["certs", "init", "--out", str(out), "--rig", "north", "--host", "onboard.local",
                            "--host", "192.168.1.10"])
    assert r.exit_code == 0, r.output
    assert (out / "rig-north.key").exists() and stat.S_IMODE(out.stat().st_mode) == 0o700
    router = x509.load_pem_x509_certificate((out / "router.pem").read_bytes())
    san = router.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
    assert san.get_values_for_type(x509.DNSName) == ["onboard.local"]
    # An existing CA is not replaced by accident; a bad rig id is refused; never inside a repository.
    r = runner.invoke(app, ["certs", "init", "--out", str(out)])
    assert r.exit_code == 2 and "--force" in r.output
    assert runner.invoke(app, ["certs", "init", "--out", str(out), "--force"]).exit_code == 0
    r = runner.invoke(app, ["certs", "init", "--out", str(tmp_path / "x"), "--rig", "no/slash"])
    assert r.exit_code == 2 and "rig id" in r.output
    repo = tmp_path / "checkout"
    (repo / ".git").mkdir(parents=True)
    r = runner.invoke(app, ["certs", "init", "--out", str(repo / "certs")])
    assert r.exit_code == 2 and "repository" in r.output and not (repo / "certs").exists()
