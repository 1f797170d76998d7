"""Every queryable (``bus.serve``) of the match's nodes, queried with raw malformed requests.

The servers are discovered as the nodes declare them. A malformed request must get no reply (the
requester times out) and be counted as rejected on the server's bus, and must never change the
robot's mode; a request that is a valid message again gets a valid reply. A structure-aware pass
(hypothesis, derandomized) replaces one field of a valid request with a value of the wrong kind.
"""

from __future__ import annotations

import itertools
import json
from typing import Any

import numpy as np
import pytest
from factories import examples
from fuzz_harness import N_INPUTS, discover, errors, node
from fuzz_inputs import DELETE, Mutator, Tally, each_leaf, fixed_cases, replaced
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from esther_base_driver.node import BaseDriverNode, BaseDriverSettings
from esther_base_driver.sim_mcu import SimMcuSettings
from esther_shared import schemas as s
from esther_shared.bus.core import key_matches
from esther_shared.keys import Service
from esther_shared.schemas import encode
from esther_stack.harness import Harness

EXAMPLES = {type(e): e for e in examples()}


class Servers:
    def __init__(self) -> None:
        with discover() as found:
            self.h = Harness(seed=5)
            self.h.add(BaseDriverNode, BaseDriverSettings(link=SimMcuSettings(rc_switch="autonomous"),
                                                          lidar={"enabled": False}))
            self.h.run_for(0.2)
        self.base = node(self.h, "base_driver")
        self.services: list[Service[Any, Any]] = found[self.base.ctx.bus.name].services
        assert self.services, "the base driver serves the mode request"

    def ask_raw(self, key: str, payload: bytes) -> list[bytes]:
        """A raw query, as a zenoh ``get`` with these bytes would reach every server of ``key``."""
        out = []
        for expr, _bus, on_request in list(self.h.net._servers):
            if key_matches(expr, key):
                reply = on_request(key, payload)
                if reply is not None:
                    out.append(reply)
        self.h.run_for(0.0)
        return out

    def mode(self) -> tuple[Any, Any, bool]:
        n = self.base.node
        return n.mode, n.requested, n.estop_latched


def _ask(sv: Servers, svc: Service[Any, Any], payload: bytes, tally: Tally) -> None:
    stats = sv.base.ctx.bus.stats
    rej0 = stats.rejected_count(svc.key)
    before = sv.mode()
    replies = sv.ask_raw(svc.key, payload)
    if stats.rejected_count(svc.key) > rej0:
        assert replies == [], "a malformed request got a reply"
        assert sv.mode() == before, f"a malformed request changed the mode: {payload[:200]!r}"
        tally.add(svc.key, 1, 1, 0)
    else:
        assert len(replies) == 1
        s.decode(svc.reply, replies[0])  # a valid reply, whatever it says
        tally.add(svc.key, 1, 0, 1)


@pytest.mark.slow
def test_every_queryable_rejects_raw_malformed_requests(record_tally: Any) -> None:
    sv = Servers()
    err0 = errors(sv.h)
    for i, svc in enumerate(sv.services):
        tally = Tally(f"queryable {svc.key.split('/', 2)[-1]}")
        ex = EXAMPLES[svc.request]
        mut = Mutator(np.random.default_rng([77, i]), [encode(ex)])
        for p in itertools.chain(fixed_cases(ex), mut):
            if tally.rejected >= N_INPUTS:
                break
            _ask(sv, svc, p, tally)
            if sv.base.node.estop_latched:  # a valid mutant asked for the E-stop: an operator releases it
                sv.base.node.release_estop("ops")
        record_tally(tally)
        assert tally.rejected >= N_INPUTS
    assert errors(sv.h) == err0
    # Still answers a genuine request afterwards.
    req = s.ModeRequest(stamp=sv.h.now, mode=s.RobotMode.AUTONOMOUS, requester="ops")
    reply = sv.h.bus("ops").query(sv.services[0], req)
    assert len(reply) == 1 and reply[0].accepted and sv.base.node.mode == s.RobotMode.AUTONOMOUS


_SERVERS: list[Servers] = []
_BAD = st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.integers(min_value=-(2**80), max_value=2**80),
                 st.text(max_size=300), st.none(), st.booleans(), st.lists(st.integers(), max_size=5),
                 st.dictionaries(st.text(max_size=5), st.integers(), max_size=3), st.just(DELETE),
                 st.sampled_from(["autonomous", "AUTONOMOUS", "estop ", "idle\x00", "", "a" * 65, "ops/../x"]))


@settings(max_examples=300, derandomize=True, deadline=None, database=None,
          suppress_health_check=[HealthCheck.too_slow])
@given(data=st.data())
def test_mode_request_structure_aware(data: st.DataObject) -> None:
    if not _SERVERS:
        _SERVERS.append(Servers())
    sv = _SERVERS[0]
    svc = sv.services[0]
    d = json.loads(encode(EXAMPLES[svc.request]))
    path = data.draw(st.sampled_from(list(each_leaf(d))))
    value = data.draw(_BAD)
    payload = json.dumps(replaced(d, path, value), allow_nan=True).encode()
    _ask(sv, svc, payload, Tally("structure"))
    if sv.base.node.estop_latched:
        sv.base.node.release_estop("ops")
    assert errors(sv.h) == (0, 0)
