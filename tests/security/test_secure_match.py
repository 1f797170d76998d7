"""The simulated stack over mTLS with the simulation ACL: every flow a service needs still passes."""

from __future__ import annotations

import json
import subprocess
import sys
import time
from pathlib import Path

import pytest
from zenoh_helpers import free_port, stop_processes, wait_for

from esther_shared import schemas as s
from esther_shared.bus.settings import AclSettings, BusSettings, RouterSettings
from esther_shared.bus.zenoh_bus import Router, ZenohBus
from esther_shared.keys import Keys
from esther_shared.scheduler import ThreadScheduler
from esther_stack.match import MatchConfig, service_plan

ESTHER = str(Path(sys.executable).with_name("esther"))
K = Keys()


@pytest.mark.slow
def test_a_simulated_match_runs_through_the_secure_router(court_certs: Path, tls_for, tmp_path: Path) -> None:
    endpoint = f"tls/127.0.0.1:{free_port()}"
    plan = [p for p in service_plan(MatchConfig(vision="model", trials=1, first_launch_s=2.0)) if p[1] != "camera_rig"]
    procs = []
    router = RouterSettings(listen=[endpoint], tls=tls_for(court_certs, "router"),
                            acl=AclSettings(rigs=["rig1", "rig2"], simulation=True), require_tls=True)
    with Router(router):
        for name, service, st in plan:
            tls = tls_for(court_certs, service).model_dump(mode="json")
            st["bus"] = dict(st["bus"], connect=[endpoint], tls=tls, require_tls=True)
            st["log_level"] = "warning"
            if service == "sim":  # modelled detections stall the world here; the flows under test are the others
                st["model_detections"] = "none"
            cfg = tmp_path / f"{name}.json"
            cfg.write_text(json.dumps(st))
            procs.append(subprocess.Popen([ESTHER, "service", service, "--config", str(cfg)],
                                          stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL))
        sched = ThreadScheduler(name="ops")
        sched.start()
        ops = ZenohBus(BusSettings(connect=[endpoint], tls=tls_for(court_certs, "ops")), sched)
        stats: dict[str, s.ServiceStats] = {}
        events: list[s.TrialEvent] = []
        ops.subscribe(K.all_stats, lambda m, _k: stats.__setitem__(m.service, m))
        ops.subscribe(K.trial_events, lambda m, _k: events.append(m))
        try:
            assert wait_for(lambda: len(ops.alive_now(K.all_alive)) == len(plan), 120.0, every_s=1.0)

            def autonomous() -> bool:
                rep = ops.query(K.mode_request, s.ModeRequest(stamp=time.time(), mode=s.RobotMode.AUTONOMOUS,
                                                              requester="ops"), timeout_s=2.0)
                return bool(rep and rep[0].accepted)

            assert wait_for(autonomous, 60.0, every_s=1.0), "ops could not set autonomous mode"
            assert wait_for(lambda: any(e.kind == s.TrialEventKind.LAUNCH for e in events), 60.0), "no launch"

            def received(service: str, key: str) -> int:
                st = stats.get(service)
                return next((t.count for t in st.topics if t.key == key and t.direction == "in"), 0) if st else 0

            need = {
                "base_driver": [K.sim_chair_encoders.key, K.sim_chair_imu.key],
                "arm_driver": [K.sim_arm_feedback.key],
                "sim": [K.sim_chair_motor.key, K.sim_arm_setpoint.key, K.mode.key],
                "strategizer": [K.base_state.key, K.arm_state.key, K.mode.key],
                "fusion": [K.hit_plane.key],
            }
            assert wait_for(lambda: all(received(svc, k) > 0 for svc, ks in need.items() for k in ks), 30.0), {
                svc: {k: received(svc, k) for k in ks} for svc, ks in need.items()}
        finally:
            ops.close()
            sched.stop()
            stop_processes(procs)
