"""The reachability worker's traffic figures count its lookup queries (``nabrt stats``, issue 15)."""

from __future__ import annotations

import numpy as np
import pytest
from wait_helpers import wait_queryable, wait_until

from nabrt.common import keys
from nabrt.common import messages as m
from nabrt.common import zenoh_runtime as zr

pytestmark = [pytest.mark.integration, pytest.mark.timeout(300)]


def test_lookups_count_as_received_and_processed_per_worker(loopback_cfg, services_brt):
    """Two workers, queries on one worker's own key, one on the shared key addressed to the other
    (dropped unanswered by the first), one ``?info`` and one malformed request: traffic.received counts
    every query a worker got, processed the answered ones, dropped the ones for another worker."""
    from nabrt.brt_cache.cache import ensure_cache
    from nabrt.brt_cache.lookup import BRTSet
    from nabrt.services.reachability.service import ReachabilityService

    from brt_helpers import TINY, random_states

    cfg = loopback_cfg(**TINY, **{"cache.dir": str(services_brt)})
    brt = BRTSet.open(ensure_cache(cfg, progress=False))
    with zr.EmbeddedRouter(cfg), zr.open_session(cfg) as client:
        assert zr.wait_for_router(client, 10)
        ws = [ReachabilityService.create(cfg, f"r{i}", brt=brt).start() for i in (0, 1)]
        try:
            for w in ws:
                wait_queryable(client, keys.lookup_worker(brt.cache_id, w.worker))
            states = random_states(np.random.default_rng(5), 20, cfg).astype(np.float32)
            entry = sorted(brt.entries)[0]
            req = m.LookupRequest(
                cache_id=brt.cache_id,
                states=states,
                entry_sets=((entry,),),
                set_index=np.zeros(20, np.int32),
            )
            for _ in range(3):
                rep = zr.get_one(
                    client, keys.lookup_worker(brt.cache_id, "r0"), req, 10.0, expect=m.LookupReply
                )
                assert rep.values.shape == (20,)
            # the shared key, addressed to r1: r0 receives it too and drops it without computing
            rep = zr.get_one(
                client, keys.selector(keys.lookup(brt.cache_id), w="r1"), req, 10.0, expect=m.LookupReply
            )
            assert rep.values.shape == (20,)
            info = zr.get_one(
                client, keys.selector(keys.lookup_worker(brt.cache_id, "r1"), info=None), None, 10.0
            )
            assert b"cache_id" in info
            with pytest.raises(zr.RemoteError):
                zr.get_one(client, keys.lookup_worker(brt.cache_id, "r0"), b"\x00not a request", 10.0)

            def traffic() -> list[dict]:
                return [w.stats_reply()["traffic"] for w in ws]

            wait_until(lambda: sum(t["received"] for t in traffic()) >= 7, what="seven queries counted")
            t0, t1 = traffic()
            assert (t0["received"], t0["processed"], t0["dropped"]) == (5, 3, 1), t0  # + 1 malformed
            assert (t1["received"], t1["processed"], t1["dropped"]) == (2, 2, 0), t1
            assert t0["by_input"] == {"lookup_own": 4, "lookup": 1}, t0["by_input"]
            assert t1["by_input"] == {"lookup_own": 1, "lookup": 1}, t1["by_input"]
            assert t0["errors"] == 1 and t1["errors"] == 0
            assert t0["busy_s"] > 0.0
        finally:
            for w in ws:
                w.stop()
