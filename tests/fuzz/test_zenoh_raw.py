"""The queryable path over real zenoh: raw malformed request bytes through a router get no reply and
are counted on the server's bus; its handler never sees them; a genuine request still gets its reply.
(The volume runs on the memory bus, test_queryables.py; this checks the transport's own path.)"""

from __future__ import annotations

import itertools
import time
from typing import Any

import numpy as np
import pytest
from factories import examples
from fuzz_inputs import Mutator, Tally, fixed_cases
from zenoh_helpers import client, router, wait_for

from esther_shared import schemas as s
from esther_shared.keys import Keys
from esther_shared.schemas import encode

N_RAW = 40  # each get waits out its timeout (zenoh finalizes a query with no reply at the timeout)


@pytest.mark.slow
def test_raw_queries_over_zenoh(record_tally: Any) -> None:
    keys = Keys()
    svc = keys.mode_request
    ex = next(e for e in examples() if isinstance(e, s.ModeRequest))
    handled: list[s.ModeRequest] = []

    def handler(req: s.ModeRequest) -> s.ModeReply:
        handled.append(req)
        return s.ModeReply(stamp=time.time(), accepted=False, mode=s.RobotMode.IDLE, reason="fuzz server")

    with router() as ep, client(ep) as server, client(ep) as asker:
        server.serve(svc, handler)
        assert wait_for(lambda: len(asker.query(svc, ex, timeout_s=0.5)) == 1)
        n_handled = len(handled)
        mut = Mutator(np.random.default_rng(21), [encode(ex)])
        tally = Tally("queryable over zenoh (raw get)")
        for p in itertools.islice(itertools.chain(fixed_cases(ex), mut), N_RAW):
            rej0 = server.stats.rejected_count(svc.key)
            replies = list(asker.session.get(svc.key, payload=p, timeout=0.3))
            rejected = server.stats.rejected_count(svc.key) > rej0
            ok = [r for r in replies if r.ok is not None]
            if rejected:
                assert ok == [], "a malformed request got a reply"
            else:
                assert len(ok) == 1
                s.decode(svc.reply, ok[0].ok.payload.to_bytes())
            tally.add(svc.key, 1, int(rejected), int(not rejected))
        assert len(handled) - n_handled == tally.accepted  # the handler saw only valid requests
        assert tally.rejected > 0.9 * N_RAW
        assert len(asker.query(svc, ex, timeout_s=1.0)) == 1
        record_tally(tally)
