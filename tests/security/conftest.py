"""A court's certificates and a router with mTLS and access control on loopback."""

from __future__ import annotations

import contextlib
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest
from zenoh_helpers import free_port

from esther_shared.bus.settings import AclSettings, BusSettings, RouterSettings, TlsSettings
from esther_shared.bus.zenoh_bus import Router, ZenohBus
from esther_shared.scheduler import ThreadScheduler
from esther_stack.commands.certs import create_court_certs

RIGS = ["rig1", "rig2"]


def tls_for(certs: Path, identity: str) -> TlsSettings:
    return TlsSettings(ca=certs / "ca.pem", cert=certs / f"{identity}.pem", key=certs / f"{identity}.key")


@pytest.fixture(name="tls_for")
def tls_for_fixture() -> Callable[[Path, str], TlsSettings]:
    return tls_for


@pytest.fixture(scope="session")
def court_certs(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("court") / "certs"
    create_court_certs(out, RIGS, ["localhost", "127.0.0.1"])
    return out


@pytest.fixture(scope="session")
def other_ca_certs(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Another court's CA: its certificates carry the same common names but must not be accepted."""
    out = tmp_path_factory.mktemp("other") / "certs"
    create_court_certs(out, RIGS, ["localhost", "127.0.0.1"])
    return out


@pytest.fixture(scope="module")
def secure_router(court_certs: Path) -> Iterator[str]:
    endpoint = f"tls/127.0.0.1:{free_port()}"
    settings = RouterSettings(listen=[endpoint], tls=tls_for(court_certs, "router"),
                              acl=AclSettings(rigs=RIGS), require_tls=True)
    with Router(settings):
        yield endpoint


Connect = Callable[..., ZenohBus]


@pytest.fixture
def connect(secure_router: str, court_certs: Path) -> Iterator[Connect]:
    """connect(identity) -> a bus through the secure router as that identity (closed afterwards)."""
    opened: list[tuple[ZenohBus, ThreadScheduler]] = []

    def make(identity: str, certs: Path | None = None, endpoint: str | None = None) -> ZenohBus:
        sched = ThreadScheduler(name=identity)
        sched.start()
        settings = BusSettings(connect=[endpoint or secure_router], connect_timeout_ms=3000,
                               tls=tls_for(certs or court_certs, identity))
        try:
            bus = ZenohBus(settings, sched)
        except Exception:
            sched.stop()
            raise
        opened.append((bus, sched))
        return bus

    yield make
    for bus, sched in reversed(opened):
        with contextlib.suppress(Exception):
            bus.close()
        sched.stop()
