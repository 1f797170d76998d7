"""How a service reaches the bus."""

from __future__ import annotations

import json
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, FilePath, model_validator

DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"
# Link protocols that authenticate and encrypt (zenoh's quic runs TLS too).
SECURE_PROTOCOLS = ("tls", "quic")


def plaintext(endpoints: list[str]) -> list[str]:
    """The endpoints that neither encrypt nor authenticate (``tcp/``, ``udp/``, ...)."""
    return [e for e in endpoints if e.split("/", 1)[0] not in SECURE_PROTOCOLS]


class TlsSettings(BaseModel):
    """mTLS files for one identity (``esther certs init`` writes them): the court's CA, this
    identity's certificate and its private key (0600)."""

    model_config = ConfigDict(extra="forbid")

    ca: FilePath = Field(description="the court CA's certificate (PEM): peers must be signed by it")
    cert: FilePath = Field(description="this identity's certificate (PEM); its common name is the ACL subject")
    key: FilePath = Field(description="this identity's private key (PEM, PKCS#8)")
    # The router's certificate must name the host a client dials; off only for a lab with raw IPs
    # missing from the certificate (the CA still authenticates the router).
    verify_name: bool = True


class AclSettings(BaseModel):
    """The router's access control, built by ``esther_shared.security`` from ``keys.py``."""

    model_config = ConfigDict(extra="forbid")

    robot: str = Field(default="esther", pattern=r"^[A-Za-z0-9_\-]+$")
    rigs: list[str] = Field(default_factory=lambda: [f"rig{i}" for i in range(1, 7)])
    # A simulated deployment adds the `sim` identity and the simulated backends' keys.
    simulation: bool = False
    extra_subjects: dict[str, str] = Field(default_factory=dict,
                                           description="more certificate common names -> identity")

    def zenoh(self) -> dict[str, Any]:
        from esther_shared.keys import Keys
        from esther_shared.security import access_control

        return access_control(Keys(self.robot), self.rigs, self.simulation, self.extra_subjects)


class BusSettings(BaseModel):
    model_config = ConfigDict(extra="forbid")

    kind: Literal["zenoh"] = "zenoh"
    robot: str = Field(default="esther", pattern=r"^[A-Za-z0-9_\-]+$", description="first key segment after esther/")
    connect: list[str] = Field(
        default_factory=lambda: [DEFAULT_ENDPOINT],
        min_length=1,
        description="router endpoints; every service is a client of a router, never a peer",
    )
    # A hung service is noticed after the lease; 2 s instead of zenoh's 10 s default (ENVIRONMENT.md).
    lease_ms: int = Field(default=2000, ge=500, le=60000)
    # -1: keep retrying for ever, so a service may start before its router and survive restarts.
    connect_timeout_ms: int = -1
    tls: TlsSettings | None = Field(default=None, description="mTLS files; needed by tls/ endpoints")
    # A court sets this: a service then refuses plaintext endpoints unless started with --insecure.
    require_tls: bool = False

    @model_validator(mode="after")
    def _tls_endpoints_need_files(self) -> BusSettings:
        if self.tls is None and len(plaintext(self.connect)) < len(self.connect):
            raise ValueError("tls/ endpoints need bus.tls (ca, cert and key files: esther certs init)")
        return self

    def zenoh_config(self) -> str:
        link: dict[str, Any] = {"tx": {"lease": self.lease_ms}}
        if self.tls is not None:
            link["tls"] = {
                "root_ca_certificate": str(self.tls.ca),
                "connect_certificate": str(self.tls.cert),
                "connect_private_key": str(self.tls.key),
                "enable_mtls": True,
                "verify_name_on_connect": self.tls.verify_name,
            }
        return json.dumps(
            {
                "mode": "client",
                "connect": {"endpoints": self.connect, "timeout_ms": self.connect_timeout_ms},
                "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
                "transport": {"link": link},
            }
        )


class RouterSettings(BaseModel):
    model_config = ConfigDict(extra="forbid")

    listen: list[str] = Field(default_factory=lambda: [DEFAULT_ENDPOINT], min_length=1)
    lease_ms: int = Field(default=2000, ge=500, le=60000)
    tls: TlsSettings | None = Field(default=None, description="the router's mTLS files; needed by tls/ endpoints")
    acl: AclSettings | None = Field(default=None, description="access control (needs tls: subjects are "
                                                               "certificate common names)")
    # A court sets this: the router then refuses plaintext endpoints unless started with --insecure.
    require_tls: bool = False

    @model_validator(mode="after")
    def _check(self) -> RouterSettings:
        if self.tls is None and len(plaintext(self.listen)) < len(self.listen):
            raise ValueError("tls/ endpoints need tls (ca, cert and key files: esther certs init)")
        return self

    def zenoh_config(self) -> str:
        link: dict[str, Any] = {"tx": {"lease": self.lease_ms}}
        if self.tls is not None:
            link["tls"] = {
                "root_ca_certificate": str(self.tls.ca),
                "listen_certificate": str(self.tls.cert),
                "listen_private_key": str(self.tls.key),
                "enable_mtls": True,
            }
        cfg: dict[str, Any] = {
            "mode": "router",
            "listen": {"endpoints": self.listen},
            "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
            "transport": {"link": link},
        }
        if self.acl is not None:
            cfg["access_control"] = self.acl.zenoh()
        return json.dumps(cfg)
