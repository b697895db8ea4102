"""A replay into a stack whose stages never answer ends, with the reason, instead of waiting for room
in its window for ever (``replay --wait`` once hung at 300 s after the only arbiter was killed)."""

from __future__ import annotations

import threading
import time

import pytest

from nabrt.common import zenoh_runtime as zr
from nabrt.common.logs import load_log
from nabrt.services.replay.logic import load_pairs
from nabrt.services.replay.service import Replayer, ReplayResult

from services_helpers import LOG_007


@pytest.mark.integration
def test_publishing_gives_up_after_max_resends_when_no_stage_answers(loopback_cfg) -> None:
    cfg = loopback_cfg()
    log = load_log(LOG_007)
    pairs = load_pairs(log, "auto", cfg)
    out: list[ReplayResult] = []
    with zr.EmbeddedRouter(cfg), zr.open_session(cfg, wait_s=30.0) as session:
        # no store, no arbiter: no verdict ever comes, and a window of 4 fills after one frame
        replayer = Replayer(session, cfg, log, "stall1", pairs, window=4, stall_s=0.3, max_resends=2)
        started = time.monotonic()
        worker = threading.Thread(target=lambda: out.append(replayer.run_replay(wait=True)), daemon=True)
        worker.start()
        worker.join(timeout=120.0)  # a hang guard: the replay itself gives up after about 1 s
        assert not worker.is_alive(), "the replay kept waiting for room in its window"
    (res,) = out
    assert not res.complete and res.missing
    assert "no progress after 2 resends while publishing" in res.reason
    assert res.resent_frames > 0 and time.monotonic() - started < 120.0
