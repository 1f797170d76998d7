"""The access-control rules derived from keys.py: who may publish, subscribe, serve and query what."""

from __future__ import annotations

import itertools

import pytest

from esther_shared.bus.core import key_matches
from esther_shared.keys import Keys
from esther_shared.security import (
    OPS,
    SIM,
    access_control,
    grants,
    identities,
    rig_identity,
)

K = Keys("court7")
RIGS = ["rig1", "rig2", "rig3"]


def may(identity: str, op: str, key: str, simulation: bool = False) -> bool:
    return any(key_matches(expr, key) for expr in getattr(grants(K, identity, simulation), op))


def concrete_topics() -> list[str]:
    """Every concrete key a court uses (rig ids filled in, one instance per service)."""
    out = [t.key for t in K.catalogue() if "*" not in t.key]
    out += [K.detection(r).key for r in RIGS]
    out += [K.health("camera_rig", r).key for r in RIGS] + [K.stats("camera_rig", r).key for r in RIGS]
    for svc in ("fusion", "strategizer", "base_driver", "arm_driver", "sim"):
        out += [K.health(svc, "0").key, K.stats(svc, "0").key]
    return sorted(set(out))


def test_each_rig_publishes_only_its_own_keys_and_an_estop_engage() -> None:
    for rig, other in itertools.permutations(RIGS, 2):
        ident = rig_identity(rig)
        assert may(ident, "publish", K.detection(rig).key)
        assert may(ident, "publish", K.health("camera_rig", rig).key)
        assert may(ident, "publish", K.stats("camera_rig", rig).key)
        assert may(ident, "tokens", K.alive("camera_rig", rig))
        assert may(ident, "publish", K.estop.key)
        assert not may(ident, "publish", K.detection(other).key)
        assert not may(ident, "publish", K.health("camera_rig", other).key)
        assert not may(ident, "tokens", K.alive("camera_rig", other))
        allowed = [k for k in concrete_topics() if may(ident, "publish", k)]
        assert sorted(allowed) == sorted([K.detection(rig).key, K.health("camera_rig", rig).key,
                                          K.stats("camera_rig", rig).key, K.estop.key])


@pytest.mark.parametrize("simulation", [False, True])
def test_only_ops_may_change_the_mode_or_release_an_estop(simulation: bool) -> None:
    for ident in identities(RIGS, simulation):
        is_ops = ident == OPS
        assert may(ident, "query", K.mode_request.key, simulation) is is_ops, ident
        assert may(ident, "publish", K.estop_release.key, simulation) is is_ops, ident
        if ident != "router":
            assert may(ident, "publish", K.estop.key, simulation), f"{ident} cannot engage the E-stop"
    assert [i for i in identities(RIGS, simulation) if may(i, "serve", K.mode_request.key, simulation)] == [
        "base_driver"]


def test_services_publish_only_their_own_area() -> None:
    expect = {
        "fusion": {K.ball_state.key, K.ball_prediction.key},
        "strategizer": {K.hit_plane.key, K.stroke_plan.key, K.base_goal.key, K.arm_command.key},
        "base_driver": {K.base_command.key, K.base_state.key, K.mode.key},
        "arm_driver": {K.arm_state.key},
        OPS: {K.estop_release.key},
    }
    for ident, keys in expect.items():
        allowed = {k for k in concrete_topics() if may(ident, "publish", k)}
        own = {k for k in allowed if "/health/" not in k and "/stats/" not in k} - {K.estop.key}
        assert own == keys, ident
        assert not any(k.startswith(f"{K.root}/sim/") for k in allowed), ident


def test_who_commands_the_base_and_the_arm() -> None:
    court = identities(RIGS)
    assert [i for i in court if may(i, "publish", K.base_goal.key)] == ["strategizer"]
    assert [i for i in court if may(i, "publish", K.arm_command.key)] == ["strategizer"]
    assert [i for i in court if may(i, "subscribe", K.base_goal.key)] == ["base_driver", OPS]


def test_simulation_keys_only_in_a_simulated_deployment() -> None:
    sim_keys = [k for k in concrete_topics() if k.startswith(f"{K.root}/sim/")]
    assert len(sim_keys) >= 6
    for ident in identities(RIGS, simulation=False):
        for op in ("publish", "subscribe"):
            assert not any(may(ident, op, k) for k in sim_keys if ident != OPS or op == "publish"), (ident, op)
    assert SIM not in identities(RIGS) and SIM in identities(RIGS, simulation=True)
    assert all(may(SIM, "publish", k, True) for k in sim_keys)
    assert may("base_driver", "publish", K.sim_chair_motor.key, True)
    assert not may("base_driver", "publish", K.sim_arm_setpoint.key, True)
    assert may(rig_identity("rig1"), "subscribe", K.sim_truth.key, True)
    assert not may(rig_identity("rig1"), "publish", K.sim_truth.key, True)


def test_every_subscription_has_a_publisher() -> None:
    """Nobody subscribes to a key nobody may publish (a rule forgotten would silently starve a service)."""
    for simulation in (False, True):
        ids = identities(RIGS, simulation)
        for ident in ids:
            if ident == OPS:
                continue
            for expr in grants(K, ident, simulation).subscribe:
                keys = [k for k in concrete_topics() if key_matches(expr, k)]
                assert keys, (ident, expr)
                for k in keys:
                    assert any(may(p, "publish", k, simulation) for p in ids), (ident, k)


def test_access_control_section_is_default_deny_with_one_subject_per_identity() -> None:
    acl = access_control(K, RIGS, extra_subjects={"ops-laptop2": OPS})
    assert acl["enabled"] is True and acl["default_permission"] == "deny"
    assert all(r["permission"] == "allow" for r in acl["rules"])
    subjects = {s["id"]: s["cert_common_names"] for s in acl["subjects"]}
    assert subjects[OPS] == [OPS, "ops-laptop2"]
    assert subjects[rig_identity("rig2")] == ["rig-rig2"]
    assert "router" not in subjects  # the router's own session is not a client
    rule_ids = {r["id"] for r in acl["rules"]}
    for p in acl["policies"]:
        assert set(p["rules"]) <= rule_ids and len(p["subjects"]) == 1
    # A publication passes the router twice: what a rig sends (ingress), what the fusion gets (egress).
    flows = {(r["id"], f) for r in acl["rules"] for f in r["flows"]}
    assert ("rig-rig1:publish", "ingress") in flows and ("fusion:subscribe-receive", "egress") in flows
    with pytest.raises(ValueError, match="unknown identity"):
        access_control(K, RIGS, extra_subjects={"x": "root"})
