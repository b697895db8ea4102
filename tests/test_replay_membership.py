"""Takeover through the replay: a worker that leaves loses what was in flight to it (each worker gets
only its shards' batches), and the replay, which follows the stages' live workers, resends its frames
with unverified steps soon after the change, long before its stall clock would."""

from __future__ import annotations

import threading
import time

import pytest

from nabrt.common import keys
from nabrt.common import zenoh_runtime as zr
from nabrt.common.logs import load_log
from nabrt.common.messages import MONITORS, MonitorVerdict, PlanBatch, Verdict, VerdictBatch
from nabrt.services.replay.logic import load_pairs
from nabrt.services.replay.service import Replayer, ReplayResult

from services_helpers import LOG_007

pytestmark = [pytest.mark.integration, pytest.mark.timeout(300)]


def _verdicts(b: PlanBatch) -> VerdictBatch:
    mons = tuple(
        MonitorVerdict(
            monitor=m,
            value=1.0,
            breach=False,
            entries=("full",),
            degraded=False,
            reason="",
            control=(0.0, 0.0),
        )
        for m in MONITORS
    )
    vs = tuple(
        Verdict(
            run=b.run,
            log=b.log,
            ego=e,
            other=o,
            seq=b.seq,
            timestamp_ms=b.timestamp_ms,
            monitors=mons,
            latency_ms={},
            worker="probe",
        )
        for e, o in b.pairs
    )
    return VerdictBatch(
        run=b.run,
        log=b.log,
        seq=b.seq,
        timestamp_ms=b.timestamp_ms,
        shard=b.shard,
        n_shards=b.n_shards,
        verdicts=vs,
    )


def test_a_change_of_workers_resends_the_unverified_frames_at_once(loopback_cfg) -> None:
    cfg = loopback_cfg()
    log = load_log(LOG_007)
    pairs = load_pairs(log, "auto", cfg)
    out: list[ReplayResult] = []
    with zr.EmbeddedRouter(cfg), zr.open_session(cfg, wait_s=30.0) as session:
        # a stand-in arbiter that answers every plan batch, except while "hung": what reaches it then
        # is lost, as with a worker past its lease
        hung = threading.Event()
        hung.set()
        seen = []

        def on_batch(sample) -> None:
            b = PlanBatch.from_wire(sample.payload.to_bytes())
            seen.append(b.seq)
            if not hung.is_set():
                zr.put(
                    session, keys.batch("verdict", b.run, b.shard, b.log, b.seq), _verdicts(b), zr.QOS_OUTPUT
                )

        sub = session.declare_subscriber(keys.all_runs("plan"), on_batch)
        token = zr.declare_alive(session, "arbiter", "a0")
        # stall_s far beyond the test: only the membership change can bring the lost steps back
        replayer = Replayer(session, cfg, log, "member1", pairs, window=64, frames_ahead=4, stall_s=600.0)
        worker = threading.Thread(target=lambda: out.append(replayer.run_replay(wait=True)), daemon=True)
        worker.start()
        deadline = time.monotonic() + 60.0
        while len(seen) < 3 and time.monotonic() < deadline:
            time.sleep(0.05)
        assert len(seen) >= 3, "no plan batch came"
        hung.clear()  # the worker answers again, but what it missed is gone ...
        token.undeclare()  # ... and it "left and came back": the live set changes twice
        token = zr.declare_alive(session, "arbiter", "a1")
        worker.join(timeout=120.0)
        assert not worker.is_alive(), "the replay waited for its stall clock"
        token.undeclare()
        sub.undeclare()
    (res,) = out
    assert res.complete and not res.missing, res.reason
    assert res.resent_frames > 0
    assert res.summary["missing"] == 0
