"""The replay's ``Membership`` counts changes of the stages' live workers from the moment it is made:
the workers already live when it starts (which its trackers learn from the liveliness history,
asynchronously, sometimes after the first frames are out) are no change, so they never make a
replayer resend what it has published; a worker leaving or joining afterwards is one."""

from __future__ import annotations

import time

import pytest

from nabrt.common import zenoh_runtime as zr
from nabrt.services.replay.service import Membership

pytestmark = [pytest.mark.integration, pytest.mark.timeout(120)]


def test_the_workers_live_at_the_start_are_no_change_and_a_later_leave_is(loopback_cfg) -> None:
    cfg = loopback_cfg()
    with zr.EmbeddedRouter(cfg), zr.open_session(cfg, wait_s=30.0) as workers:
        tokens = [
            zr.declare_alive(workers, svc, f"{svc}-w{i}")
            for svc in ("predictor", "negotiation", "arbiter", "verdicts")
            for i in range(2)
        ]
        with zr.open_session(cfg, wait_s=30.0) as session:
            time.sleep(0.3)  # the tokens reach the router
            m = Membership(session)
            try:
                # the history came in while it started (it waited for it), and counted as no change
                assert all(t.workers() == {f"{t.service}-w0", f"{t.service}-w1"} for t in m._trackers)
                time.sleep(0.3)
                assert m.latest() == (0, None)
                tokens[0].undeclare()  # predictor-w0 leaves
                t0 = time.monotonic()
                while m.latest()[0] == 0 and time.monotonic() - t0 < 5.0:
                    time.sleep(0.02)
                gen, at = m.latest()
                assert gen == 1 and at is not None
                late = zr.declare_alive(workers, "arbiter", "arbiter-w2")  # a worker joins
                t0 = time.monotonic()
                while m.latest()[0] == 1 and time.monotonic() - t0 < 5.0:
                    time.sleep(0.02)
                assert m.latest()[0] == 2
                late.undeclare()
            finally:
                m.close()
        for t in tokens[1:]:
            t.undeclare()
