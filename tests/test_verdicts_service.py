"""The verdict store service's core without Zenoh: which verdicts it accepts."""

from __future__ import annotations

from types import SimpleNamespace

import pytest

from nabrt.common.identity import MONITORS
from nabrt.services.verdicts.service import StoreCore


def _verdict(log, ego, other, seq=0, run="r"):
    mons = tuple(SimpleNamespace(monitor=m, breach=False, degraded=False, reason="") for m in MONITORS)
    return SimpleNamespace(
        run=run, log=log, ego=ego, other=other, seq=seq, monitors=mons, latency_ms={"total": 1.0}
    )


def test_store_core_checks_the_pair_against_its_own_log():
    core = StoreCore()
    core.on_control(SimpleNamespace(run="r", log="A", kind="start", pairs=((1, 2),), n_frames=0, last_seq=-1))
    core.on_control(SimpleNamespace(run="r", log="B", kind="start", pairs=((3, 4),), n_frames=0, last_seq=-1))
    core.on_verdict(_verdict("A", 1, 2))
    core.on_verdict(_verdict("C", 7, 8))  # a log whose pair list is not known yet: kept
    with pytest.raises(ValueError):
        core.on_verdict(_verdict("A", 3, 4))  # a pair of another log
    with pytest.raises(ValueError):
        core.on_verdict(_verdict("B", 5, 6))
    rs = core.store.run("r")
    assert rs.summary()["verified"] == 2
