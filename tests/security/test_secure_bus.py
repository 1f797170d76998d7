"""Each refusal shown for real: a router with mTLS and access control on loopback, clients by identity."""

from __future__ import annotations

import json
import threading
import time
from pathlib import Path

import pytest
import zenoh
from factories import examples
from zenoh_helpers import wait_for

from esther_shared import schemas as s
from esther_shared.bus.settings import BusSettings
from esther_shared.bus.zenoh_bus import ZenohBus
from esther_shared.keys import Keys
from esther_shared.scheduler import ThreadScheduler

K = Keys()
DET = next(m for m in examples() if isinstance(m, s.BallDetection))
GOAL = next(m for m in examples() if isinstance(m, s.BaseGoal))


def det(rig: str, seq: int = 1) -> s.BallDetection:
    return DET.model_copy(update={"rig_id": rig, "seq": seq})


def refused(settings: BusSettings) -> bool:
    sched = ThreadScheduler(name="intruder")
    sched.start()
    try:
        bus = ZenohBus(settings, sched)
    except Exception:
        return True
    finally:
        sched.stop()
    connected = bus.router_connected()
    bus.close()
    return not connected


def test_a_client_without_a_court_certificate_cannot_connect(secure_router, court_certs: Path,
                                                             other_ca_certs: Path, connect, tls_for) -> None:
    ok = connect("fusion")
    assert ok.router_connected()
    # Plaintext to a TLS endpoint; TLS that trusts the router but presents no certificate; a
    # certificate with the right common name from another court's CA.
    port = secure_router.rsplit(":", 1)[1]
    assert refused(BusSettings(connect=[f"tcp/127.0.0.1:{port}"], connect_timeout_ms=1500))
    no_cert = json.dumps({"mode": "client", "connect": {"endpoints": [secure_router], "timeout_ms": 1500},
                          "scouting": {"multicast": {"enabled": False}},
                          "transport": {"link": {"tls": {"root_ca_certificate": str(court_certs / "ca.pem")}}}})
    with pytest.raises(zenoh.ZError):
        zenoh.open(zenoh.Config.from_json5(no_cert))
    foreign = BusSettings(connect=[secure_router], connect_timeout_ms=1500, tls=tls_for(other_ca_certs, "ops"))
    assert refused(foreign)


def test_a_rig_cannot_publish_as_another_rig(connect) -> None:
    fusion, rig1 = connect("fusion"), connect("rig-rig1")
    got: list[s.BallDetection] = []
    fusion.subscribe(K.all_detections, lambda m, _k: got.append(m))
    pub_own, pub_other = rig1.publisher(K.detection("rig1")), rig1.publisher(K.detection("rig2"))
    ok = wait_for(lambda: (pub_own.put(det("rig1")), bool(got))[1], 10.0)
    assert ok, "a rig's own detections must pass"
    for i in range(20):
        pub_other.put(det("rig2", 100 + i))
        pub_own.put(det("rig1", 200 + i))
    assert wait_for(lambda: any(m.seq == 219 for m in got), 5.0), [(m.rig_id, m.seq) for m in got]
    time.sleep(0.2)
    assert not [m for m in got if m.rig_id == "rig2"], "rig1 published as rig2"


def test_a_rig_cannot_command_the_base_or_release_an_estop(connect) -> None:
    driver, rig1, strategizer, ops = connect("base_driver"), connect("rig-rig1"), connect("strategizer"), connect("ops")
    goals: list[tuple[str, s.BaseGoal]] = []
    releases: list[s.EStop] = []
    engages: list[s.EStop] = []
    driver.subscribe(K.base_goal, lambda m, _k: goals.append((m.flight_id, m)))
    driver.subscribe(K.estop_release, lambda m, _k: releases.append(m))
    driver.subscribe(K.estop, lambda m, _k: engages.append(m))
    time.sleep(0.3)
    rig_goal = GOAL.model_copy(update={"flight_id": 666})
    for _ in range(10):
        rig1.publisher(K.base_goal).put(rig_goal)
        rig1.publisher(K.estop_release).put(s.EStop(stamp=1.0, engaged=False, source="ops"))
    good = GOAL.model_copy(update={"flight_id": 7})
    assert wait_for(lambda: (strategizer.publisher(K.base_goal).put(good), any(f == 7 for f, _ in goals))[1], 5.0)
    # Anyone may stop the robot; only ops may release.
    assert wait_for(lambda: (rig1.publisher(K.estop).put(s.EStop(stamp=2.0, engaged=True, source="rig1")),
                             bool(engages))[1], 5.0)
    assert wait_for(lambda: (ops.publisher(K.estop_release).put(s.EStop(stamp=3.0, engaged=False, source="ops")),
                             bool(releases))[1], 5.0)
    time.sleep(0.2)
    assert not [f for f, _ in goals if f == 666], "a rig commanded the base"
    assert [m.stamp for m in releases] and all(m.stamp == 3.0 for m in releases), "a rig released the E-stop"


def test_a_subscription_wider_than_allowed_is_refused(connect) -> None:
    fusion, snoop, rig1, strategizer = connect("fusion"), connect("fusion"), connect("rig-rig1"), connect("strategizer")
    narrow: set[str] = set()
    wide: set[str] = set()
    fusion.subscribe_raw(K.all_detections.key, lambda key, _p: narrow.add(key))
    snoop.subscribe_raw(f"{K.root}/**", lambda key, _p: wide.add(key))
    assert wait_for(lambda: (rig1.publisher(K.detection("rig1")).put(det("rig1")),
                             strategizer.publisher(K.base_goal).put(GOAL),
                             K.detection("rig1").key in narrow)[2], 5.0)
    time.sleep(0.3)
    assert wide == set(), "the router accepted a subscription wider than the fusion's grants"


@pytest.fixture
def base_driver(secure_router: str, court_certs: Path, tls_for):
    """The real base driver (simulated microcontroller) over the secure bus, as `base_driver`."""
    from esther_base_driver.node import BaseDriverNode, BaseDriverSettings
    from esther_base_driver.sim_mcu import SimMcuSettings
    from esther_shared import runtime

    settings = BaseDriverSettings(link=SimMcuSettings(), log_level="warning",
                                  bus=BusSettings(connect=[secure_router], tls=tls_for(court_certs, "base_driver"),
                                                  require_tls=True))
    stop = threading.Event()
    th = threading.Thread(target=runtime.run, args=(BaseDriverNode, settings, stop), daemon=True)
    th.start()
    yield
    stop.set()
    th.join(15.0)


def test_only_ops_can_set_autonomous_mode(base_driver, connect, secure_router: str, court_certs: Path) -> None:
    ops, strategizer, rig1 = connect("ops"), connect("strategizer"), connect("rig-rig1")
    modes: list[s.ModeState] = []
    ops.subscribe(K.mode, lambda m, _k: modes.append(m))

    def ask(bus: ZenohBus, mode: s.RobotMode, who: str) -> list[s.ModeReply]:
        return bus.query(K.mode_request, s.ModeRequest(stamp=time.time(), mode=mode, requester=who), timeout_s=1.0)

    assert wait_for(lambda: bool(ask(ops, s.RobotMode.IDLE, "ops")), 20.0), "the base driver never answered ops"
    # The base driver would accept these requests; the router drops them before they reach it.
    for bus, who in ((strategizer, "ops"), (rig1, "ops")):
        assert ask(bus, s.RobotMode.AUTONOMOUS, who) == []
    time.sleep(0.3)
    assert all(m.mode != s.RobotMode.AUTONOMOUS for m in modes)
    replies: list[s.ModeReply] = []

    def autonomous() -> bool:
        replies.extend(ask(ops, s.RobotMode.AUTONOMOUS, "ops"))
        return any(r.accepted for r in replies)

    assert wait_for(autonomous, 15.0, every_s=0.3), replies
    assert wait_for(lambda: bool(modes) and modes[-1].mode == s.RobotMode.AUTONOMOUS, 5.0)
    # Anyone may stop it: a rig's E-stop engages; a rig's release is ignored; ops releases into idle.
    rig1.publisher(K.estop).put(s.EStop(stamp=time.time(), engaged=True, source="rig1", reason="test"))
    assert wait_for(lambda: modes[-1].mode == s.RobotMode.ESTOP, 5.0)
    for pub_bus in (rig1, strategizer):
        pub_bus.publisher(K.estop_release).put(s.EStop(stamp=time.time(), engaged=False, source="ops"))
    time.sleep(0.5)
    assert modes[-1].mode == s.RobotMode.ESTOP
    ops.publisher(K.estop_release).put(s.EStop(stamp=time.time(), engaged=False, source="ops"))
    assert wait_for(lambda: modes[-1].mode == s.RobotMode.IDLE, 5.0), modes[-1]

    # The operations CLI presents the ops certificate; without it, no router answers.
    from typer.testing import CliRunner

    from esther_stack.cli import app

    runner = CliRunner()
    r = runner.invoke(app, ["mode", "idle", "--connect", secure_router, "--certs", str(court_certs)])
    assert r.exit_code == 0 and "accepted: mode idle" in r.output, r.output
    r = runner.invoke(app, ["status", "--connect", secure_router, "--certs", str(court_certs), "--window-s", "1.5",
                            "--json"])
    assert r.exit_code == 0, r.output
    out = json.loads(r.output)
    assert out["mode"]["mode"] == "idle"
    assert [(x["service"], x["alive"]) for x in out["services"]] == [("base_driver", True)]
    r = runner.invoke(app, ["status", "--connect", secure_router])
    assert r.exit_code == 2 and "--certs" in r.output, r.output


def test_an_identity_sees_its_own_liveliness_only_ops_sees_all(connect) -> None:
    rig1, rig2, ops = connect("rig-rig1"), connect("rig-rig2"), connect("ops")
    tokens = [rig1.declare_alive(K.alive("camera_rig", "rig1")), rig2.declare_alive(K.alive("camera_rig", "rig2")),
              rig2.declare_alive(K.alive("camera_rig", "rig3"))]  # a token as another rig: refused at the router
    both = [K.alive("camera_rig", "rig1"), K.alive("camera_rig", "rig2")]
    assert wait_for(lambda: ops.alive_now(K.all_alive) == both, 10.0), ops.alive_now(K.all_alive)
    assert rig1.alive_now(K.alive("camera_rig", "rig1")) == [K.alive("camera_rig", "rig1")]  # a health check
    assert rig1.alive_now(K.alive("camera_rig", "rig2")) == []
    assert K.alive("camera_rig", "rig2") not in rig1.alive_now(K.all_alive)  # its own token it knows locally
    assert len(tokens) == 3
