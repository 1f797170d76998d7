"""Who may do what on the bus: identities and the router's access control, from ``keys.py``.

Each service's client certificate carries its identity as its common name (``esther certs init``
makes them); the router recognises it with mTLS and applies the rules built here, allowing only
what is listed (default deny):

- a rig (``rig-<id>``): publish its own detection, health and statistics, its own liveliness token;
- the fusion: ball state and prediction; the strategizer: the plan keys (hit plane, stroke, base
  goal, arm command); each driver its own state and command keys, the base driver the mode topic
  and the mode queryable;
- ``ops`` (the operations CLI): the only identity that may query ``mode_request`` or publish on
  ``estop_release``; it may watch everything;
- everyone: publish an E-stop engage on ``estop`` (the drivers ignore releases on that key);
- simulation keys (``esther/<robot>/sim/**``) only in a simulated deployment: the world has them
  all; drivers and rigs only those their simulated backends use.

A publication passes the router twice, so both flows are granted: ``ingress`` for what an identity
sends to the router, ``egress`` for what the router forwards to it. A subscription, queryable or
liveliness subscriber wider than the granted key expressions is refused at declaration.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from typing import Any

from esther_shared.keys import Keys, _seg

ROUTER = "router"
OPS = "ops"
FUSION = "fusion"
STRATEGIZER = "strategizer"
BASE_DRIVER = "base_driver"
ARM_DRIVER = "arm_driver"
SIM = "sim"
RIG_PREFIX = "rig-"
SERVICE_IDENTITIES = (FUSION, STRATEGIZER, BASE_DRIVER, ARM_DRIVER)


def rig_identity(rig_id: str) -> str:
    """The certificate common name of one camera rig."""
    return RIG_PREFIX + _seg(rig_id, "rig id")


def identities(rigs: Iterable[str], simulation: bool = False) -> list[str]:
    """Every identity of a court (the router's own first); ``sim`` only for a simulated one."""
    out = [ROUTER, *(rig_identity(r) for r in rigs), *SERVICE_IDENTITIES, OPS]
    return [*out, SIM] if simulation else out


@dataclass
class Grants:
    """Key expressions one identity may use, by kind of operation."""

    publish: list[str] = field(default_factory=list)
    subscribe: list[str] = field(default_factory=list)
    serve: list[str] = field(default_factory=list)
    query: list[str] = field(default_factory=list)
    tokens: list[str] = field(default_factory=list)
    watch_alive: list[str] = field(default_factory=list)

    def all_keys(self) -> list[str]:
        return [*self.publish, *self.subscribe, *self.serve, *self.query, *self.tokens, *self.watch_alive]


def _any_instance(key: str) -> str:
    return key.rsplit("/", 1)[0] + "/*"


def _own(keys: Keys, service: str, instance: str | None) -> tuple[list[str], list[str]]:
    """(publications, liveliness tokens) every running service has: health, statistics, liveliness;
    of one instance, or of any (``None``)."""
    one = instance or "0"
    pubs, toks = [keys.health(service, one).key, keys.stats(service, one).key], [keys.alive(service, one)]
    if instance is None:
        pubs, toks = [_any_instance(k) for k in pubs], [_any_instance(k) for k in toks]
    return pubs, toks


def grants(keys: Keys, identity: str, simulation: bool = False) -> Grants:
    """What ``identity`` may do on ``keys``'s robot. Unknown identities get nothing."""
    k = keys
    engage = k.estop.key
    g = Grants()
    if identity.startswith(RIG_PREFIX):
        rig = _seg(identity[len(RIG_PREFIX):], "rig id")
        pubs, toks = _own(k, "camera_rig", rig)
        g.publish = [k.detection(rig).key, *pubs, engage]
        g.tokens = toks
        if simulation:
            g.subscribe = [k.sim_truth.key]  # the simulated camera renders the world's ball
    elif identity == FUSION:
        pubs, toks = _own(k, FUSION, None)
        g.publish = [k.ball_state.key, k.ball_prediction.key, *pubs, engage]
        g.subscribe = [k.all_detections.key, k.hit_plane.key]
        g.tokens = toks
    elif identity == STRATEGIZER:
        pubs, toks = _own(k, STRATEGIZER, None)
        g.publish = [k.hit_plane.key, k.stroke_plan.key, k.base_goal.key, k.arm_command.key, *pubs, engage]
        g.subscribe = [k.mode.key, k.base_state.key, k.arm_state.key, k.ball_state.key, k.ball_prediction.key]
        g.tokens = toks
    elif identity == BASE_DRIVER:
        pubs, toks = _own(k, BASE_DRIVER, None)
        g.publish = [k.base_command.key, k.base_state.key, k.mode.key, *pubs, engage]
        g.subscribe = [k.base_goal.key, engage, k.estop_release.key]
        g.serve = [k.mode_request.key]
        g.tokens = toks
        if simulation:
            g.publish.append(k.sim_chair_motor.key)
            g.subscribe += [k.sim_chair_encoders.key, k.sim_chair_imu.key, k.sim_lidar.key]
    elif identity == ARM_DRIVER:
        pubs, toks = _own(k, ARM_DRIVER, None)
        g.publish = [k.arm_state.key, *pubs, engage]
        g.subscribe = [k.arm_command.key, engage, k.estop_release.key]
        g.tokens = toks
        if simulation:
            g.publish.append(k.sim_arm_setpoint.key)
            g.subscribe.append(k.sim_arm_feedback.key)
    elif identity == OPS:
        g.publish = [engage, k.estop_release.key]
        g.subscribe = [f"{k.root}/**"]  # status, doctor and recording watch everything
        g.query = [k.mode_request.key]
        g.watch_alive = [k.all_alive]
    elif identity == SIM and simulation:
        pubs, toks = _own(k, SIM, None)
        # The world models rigs too (a whole match in one process), so it may publish detections.
        g.publish = [f"{k.root}/sim/**", k.all_detections.key, *pubs, engage]
        g.subscribe = [f"{k.root}/sim/**", k.mode.key]
        g.tokens = toks
    return g


def _allowed(keys: Keys, g: Grants) -> list[tuple[str, list[str], list[str], list[str]]]:
    """(rule suffix, messages, flows, key expressions) that implement one identity's grants."""
    rules = []
    if g.publish or g.query:
        # A client sends a publication or query only when it knows of a matching subscriber or
        # queryable: it must be told of them (declarations only: what they receive is filtered).
        rules.append(("matching", ["declare_subscriber", "declare_queryable"], ["egress"], [f"{keys.root}/**"]))
    if g.publish:
        rules.append(("publish", ["put", "delete"], ["ingress"], g.publish))
    if g.subscribe:
        rules.append(("subscribe-declare", ["declare_subscriber"], ["ingress"], g.subscribe))
        rules.append(("subscribe-receive", ["put", "delete"], ["egress"], g.subscribe))
    if g.serve:
        rules.append(("serve-declare", ["declare_queryable", "reply"], ["ingress"], g.serve))
        rules.append(("serve-receive", ["query"], ["egress"], g.serve))
    if g.query:
        rules.append(("query-send", ["query"], ["ingress"], g.query))
        rules.append(("query-receive", ["reply"], ["egress"], g.query))
    if g.tokens:
        rules.append(("token", ["liveliness_token"], ["ingress"], g.tokens))
        # A container's health check asks for its own token with its own identity.
        rules.append(("token-check", ["liveliness_query"], ["ingress"], g.tokens))
        rules.append(("token-check-reply", ["liveliness_token", "reply"], ["egress"], g.tokens))
    if g.watch_alive:
        rules.append(("alive-watch", ["declare_liveliness_subscriber", "liveliness_query"], ["ingress"],
                      g.watch_alive))
        rules.append(("alive-receive", ["liveliness_token", "reply"], ["egress"], g.watch_alive))
    return rules


def access_control(keys: Keys, rigs: Sequence[str], simulation: bool = False,
                   extra_subjects: dict[str, str] | None = None) -> dict[str, Any]:
    """The router's zenoh ``access_control`` section: default deny, one subject per identity
    (matched by certificate common name), its rules and a policy tying them together.

    ``extra_subjects`` maps more common names to the identity whose grants they get (a second
    operator's laptop as ``ops``).
    """
    aliases: dict[str, list[str]] = {}
    for ident in identities(rigs, simulation):
        aliases.setdefault(ident, []).append(ident)
    for cn, ident in (extra_subjects or {}).items():
        if ident not in aliases:
            raise ValueError(f"{cn!r} maps to unknown identity {ident!r}")
        aliases[ident].append(cn)
    rules: list[dict[str, Any]] = []
    subjects: list[dict[str, Any]] = []
    policies: list[dict[str, Any]] = []
    for ident, cns in aliases.items():
        g = grants(keys, ident, simulation)
        ids = []
        for suffix, messages, flows, key_exprs in _allowed(keys, g):
            rid = f"{ident}:{suffix}"
            rules.append({"id": rid, "permission": "allow", "messages": messages, "flows": flows,
                          "key_exprs": sorted(set(key_exprs))})
            ids.append(rid)
        if not ids:
            continue
        subjects.append({"id": ident, "cert_common_names": cns})
        policies.append({"id": f"{ident}:policy", "rules": ids, "subjects": [ident]})
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects,
            "policies": policies}
