"""``esther certs init``: a court's certificate authority and one certificate per bus identity.

Every zenoh link of a court runs mTLS: the router and every client present a certificate signed by
the court's CA, and the router's access control recognises each client by its certificate's common
name (see ``esther_shared.security``). Keys are written readable by their owner only (0600) and, by
default, outside the checkout.
"""

from __future__ import annotations

import datetime as dt
import ipaddress
import json
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Annotated, Any

import typer

from esther_stack.cli import bench_app, fail

certs_app = typer.Typer(help="Certificates for mTLS on the bus: a court's CA and one per identity.",
                        no_args_is_help=True)

DEFAULT_OUT = Path("~/.esther/certs")
# The router's certificate must name the host clients dial (ENVIRONMENT.md); these cover loopback.
DEFAULT_HOSTS = ("localhost", "127.0.0.1")
CA_DAYS = 3650
LEAF_DAYS = 825  # the usual ceiling for a leaf certificate; re-run `esther certs init` to renew


def _write_private(path: Path, data: bytes) -> None:
    """Create ``path`` with mode 0600 from the start (never world-readable, not even briefly)."""
    if path.exists():
        path.unlink()
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    with os.fdopen(fd, "wb") as f:
        f.write(data)
    os.chmod(path, 0o600)


def _inside_repository(path: Path) -> bool:
    """True when ``path`` lies in a git working tree (key files must never be committed)."""
    return any((parent / ".git").exists() for parent in (path, *path.parents))


def _names(hosts: Sequence[str]) -> list:
    from cryptography import x509

    out: list = []
    for h in hosts:
        try:
            out.append(x509.IPAddress(ipaddress.ip_address(h)))
        except ValueError:
            out.append(x509.DNSName(h))
    return out


def create_court_certs(out: Path, rigs: Sequence[str], hosts: Sequence[str] = DEFAULT_HOSTS,
                       robot: str = "esther", extra: Sequence[str] = ()) -> dict[str, tuple[Path, Path]]:
    """Write ``ca.pem``/``ca.key`` and ``<identity>.pem``/``<identity>.key`` for every identity.

    Returns identity -> (certificate, key). The router's certificate carries ``hosts`` as its
    subject alternative names; each client's common name is its identity (the ACL's subject).
    """
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

    from esther_shared.security import identities

    names = identities(rigs, simulation=True) + [e for e in extra if e]
    out.mkdir(parents=True, exist_ok=True)
    os.chmod(out, 0o700)
    now = dt.datetime.now(dt.UTC) - dt.timedelta(minutes=5)  # tolerate a little clock skew

    def pem_key(key: ec.EllipticCurvePrivateKey) -> bytes:
        return key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                                 serialization.NoEncryption())

    ca_key = ec.generate_private_key(ec.SECP256R1())
    ca_name = x509.Name([x509.NameAttribute(NameOID.ORGANIZATION_NAME, "ESTHER"),
                         x509.NameAttribute(NameOID.COMMON_NAME, f"esther-{robot}-court-ca")])
    ca_cert = (
        x509.CertificateBuilder().subject_name(ca_name).issuer_name(ca_name).public_key(ca_key.public_key())
        .serial_number(x509.random_serial_number()).not_valid_before(now)
        .not_valid_after(now + dt.timedelta(days=CA_DAYS))
        .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
        .add_extension(x509.KeyUsage(digital_signature=True, key_cert_sign=True, crl_sign=True,
                                     content_commitment=False, key_encipherment=False, data_encipherment=False,
                                     key_agreement=False, encipher_only=False, decipher_only=False), critical=True)
        .add_extension(x509.SubjectKeyIdentifier.from_public_key(ca_key.public_key()), critical=False)
        .sign(ca_key, hashes.SHA256())
    )
    (out / "ca.pem").write_bytes(ca_cert.public_bytes(serialization.Encoding.PEM))
    _write_private(out / "ca.key", pem_key(ca_key))

    result: dict[str, tuple[Path, Path]] = {}
    for ident in names:
        key = ec.generate_private_key(ec.SECP256R1())
        # Every certificate names the hosts: a client's SAN is not checked by the router, but any
        # identity's certificate can then also serve a listener on these hosts (a relay, a test).
        builder = (
            x509.CertificateBuilder()
            .subject_name(x509.Name([x509.NameAttribute(NameOID.ORGANIZATION_NAME, "ESTHER"),
                                     x509.NameAttribute(NameOID.COMMON_NAME, ident)]))
            .issuer_name(ca_name).public_key(key.public_key()).serial_number(x509.random_serial_number())
            .not_valid_before(now).not_valid_after(now + dt.timedelta(days=LEAF_DAYS))
            .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
            .add_extension(x509.KeyUsage(digital_signature=True, key_cert_sign=False, crl_sign=False,
                                         content_commitment=False, key_encipherment=False,
                                         data_encipherment=False, key_agreement=True, encipher_only=False,
                                         decipher_only=False), critical=True)
            .add_extension(x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH,
                                                  ExtendedKeyUsageOID.CLIENT_AUTH]), critical=False)
            .add_extension(x509.SubjectAlternativeName(_names(hosts)), critical=False)
            .add_extension(x509.AuthorityKeyIdentifier.from_issuer_public_key(ca_key.public_key()), critical=False)
        )
        cert = builder.sign(ca_key, hashes.SHA256())
        cert_path, key_path = out / f"{ident}.pem", out / f"{ident}.key"
        cert_path.write_bytes(cert.public_bytes(serialization.Encoding.PEM))
        _write_private(key_path, pem_key(key))
        result[ident] = (cert_path, key_path)
    return result


@certs_app.command("init")
def init(  # noqa: PLR0917 - typer options
    out: Annotated[Path, typer.Option("--out", help="directory for the CA and certificates (outside the checkout)")]
    = DEFAULT_OUT,
    rig: Annotated[list[str] | None, typer.Option("--rig", help="a rig id (repeatable); default rig1..rig6")] = None,
    host: Annotated[list[str] | None, typer.Option("--host", help="a name or IP clients dial for the router "
                                                   "(repeatable); default localhost, 127.0.0.1")] = None,
    robot: Annotated[str, typer.Option(help="robot name (in the CA's name)")] = "esther",
    force: Annotated[bool, typer.Option("--force", help="replace an existing CA (every certificate changes)")]
    = False,
    allow_in_repo: Annotated[bool, typer.Option("--allow-in-repository", hidden=True,
                                                help="tests only: write inside a git working tree")] = False,
) -> None:
    """Create a court's CA and one certificate per identity (router, each rig, services, ops)."""
    from esther_shared.keys import _seg

    out = out.expanduser().resolve()
    rigs = rig or [f"rig{i}" for i in range(1, 7)]
    try:
        for r in rigs:
            _seg(r, "rig id")
    except ValueError as exc:
        raise fail(str(exc)) from None
    if _inside_repository(out) and not allow_in_repo:
        raise fail(f"{out} is inside a git working tree: private keys must never be in a repository "
                   "(use --out outside it, default ~/.esther/certs)")
    if (out / "ca.key").exists() and not force:
        raise fail(f"{out / 'ca.key'} exists: pass --force to replace the court's CA and every certificate")
    try:
        made = create_court_certs(out, rigs, host or DEFAULT_HOSTS, robot)
    except OSError as exc:
        raise fail(f"cannot write certificates to {out}: {exc}") from None
    typer.echo(f"CA: {out / 'ca.pem'} (its key {out / 'ca.key'} stays on this machine)")
    for ident, (cert, key) in made.items():
        typer.echo(f"{ident:>12}: {cert} {key.name}")
    typer.echo("next: copy ca.pem and one identity's .pem/.key to each machine (never ca.key); a service's "
               "bus: {connect: [tls/HOST:7447], tls: {ca, cert, key}, require_tls: true}; the router's: "
               "{listen: [tls/0.0.0.0:7447], tls: {...}, acl: {rigs: [...]}, require_tls: true} "
               "(esther router --config FILE); operators: esther status --certs DIR")


def _register() -> None:
    from esther_stack.cli import app

    app.add_typer(certs_app, name="certs")


_register()


def _latency(endpoint: str, pub_tls: Any, sub_tls: Any, n: int) -> dict[str, float]:
    """Put-to-callback latency of 1 kB detections between two client sessions through the router."""
    import statistics
    import threading
    import time

    from esther_shared.bus.settings import BusSettings
    from esther_shared.bus.zenoh_bus import ZenohBus
    from esther_shared.keys import Keys
    from esther_shared.scheduler import ThreadScheduler

    keys = Keys()
    sched = ThreadScheduler(name="bench")
    sched.start()
    t0 = time.perf_counter()
    sub = ZenohBus(BusSettings(connect=[endpoint], tls=sub_tls), sched)
    pub = ZenohBus(BusSettings(connect=[endpoint], tls=pub_tls), sched)
    connect_ms = (time.perf_counter() - t0) / 2 * 1e3
    got: dict[int, float] = {}
    done = threading.Event()

    def on(key: str, payload: bytes) -> None:
        got[int(payload[:8])] = time.perf_counter()
        if len(got) >= n:
            done.set()

    sub.subscribe_raw(keys.detection("rig1").key, on)
    time.sleep(0.5)
    key = keys.detection("rig1").key
    sent: dict[int, float] = {}
    pad = b"x" * 1016
    for i in range(n):
        sent[i] = time.perf_counter()
        pub.publish_raw(key, b"%08d" % i + pad)
        time.sleep(0.001)
    done.wait(10.0)
    lat = sorted((got[i] - sent[i]) * 1e3 for i in got if i in sent)
    pub.close()
    sub.close()
    sched.stop()
    if not lat:
        raise RuntimeError(f"nothing arrived through {endpoint}")
    return {"connect_ms": connect_ms, "delivered": len(lat) / n, "p50_ms": statistics.median(lat),
            "p99_ms": lat[min(len(lat) - 1, int(0.99 * len(lat)))]}


@bench_app.command("security")
def bench_security(
    json_out: Annotated[Path | None, typer.Option("--json", help="write the figures here")] = None,
    n: Annotated[int, typer.Option(min=100, help="messages per case (1 kB at ~1 kHz)")] = 2000,
) -> None:
    """What mTLS and the router's access control cost: connect time and latency, tcp vs tls+ACL."""
    import tempfile

    from esther_shared.bus.settings import AclSettings, RouterSettings, TlsSettings
    from esther_shared.bus.zenoh_bus import Router

    def free_port() -> int:
        import socket

        with socket.socket() as sock:
            sock.bind(("127.0.0.1", 0))
            return int(sock.getsockname()[1])

    result: dict[str, Any] = {"benchmark": "security", "conditions": f"in-process router on 127.0.0.1, two client "
                              f"sessions in this process, {n} x 1 kB puts at ~1 kHz, rig-rig1 -> fusion"}
    with tempfile.TemporaryDirectory() as tmp:
        d = Path(tmp)
        create_court_certs(d, ["rig1"])

        def tls(ident: str) -> TlsSettings:
            return TlsSettings(ca=d / "ca.pem", cert=d / f"{ident}.pem", key=d / f"{ident}.key")

        ep = f"tcp/127.0.0.1:{free_port()}"
        with Router(RouterSettings(listen=[ep])):
            result.update({f"tcp_{k}": v for k, v in _latency(ep, None, None, n).items()})
        ep = f"tls/127.0.0.1:{free_port()}"
        with Router(RouterSettings(listen=[ep], tls=tls("router"), acl=AclSettings(rigs=["rig1"]))):
            result.update({f"mtls_acl_{k}": v for k, v in _latency(ep, tls("rig-rig1"), tls("fusion"), n).items()})
    for k, v in result.items():
        typer.echo(f"{k:>24}: {v:.3f}" if isinstance(v, float) else f"{k:>24}: {v}")
    if json_out is not None:
        json_out.parent.mkdir(parents=True, exist_ok=True)
        json_out.write_text(json.dumps(result, indent=2))
