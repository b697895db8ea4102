"""The run store keeps expected / verified / missing as inputs come (no scan per query): checked
against a recount from scratch over random arrival orders (verdicts before their frames, the pair
list after some frames, repeats)."""

from __future__ import annotations

import numpy as np

from nabrt.common.identity import pair_steps_of_frame
from nabrt.common.messages import Verdict
from nabrt.common.run_store import RunStore


def _verdict(log: str, ego: int, other: int, seq: int) -> Verdict:
    return Verdict(
        run="r",
        log=log,
        ego=ego,
        other=other,
        seq=seq,
        timestamp_ms=seq,
        monitors=(),
        latency_ms={},
        worker="w",
    )


def test_incremental_counts_match_a_recount_in_any_order():
    rng = np.random.default_rng(7)
    pairs = [(1, 2), (2, 1), (3, 1), (4, 5)]
    for trial in range(20):
        frames = {
            seq: tuple(int(t) for t in rng.choice(6, size=rng.integers(1, 6), replace=False) + 1)
            for seq in range(40)
        }
        events = [("frame", "L", s, ids) for s, ids in frames.items()]
        steps = [("L", e, o, s) for s, ids in frames.items() for e, o in pair_steps_of_frame(ids, pairs)]
        picked = [steps[i] for i in rng.permutation(len(steps))[: len(steps) * 2 // 3]]
        events += [("verdict", *st) for st in picked] + [("verdict", *picked[0])] if picked else []
        events += [("verdict", "L", 9, 8, 3)]  # a verdict no frame expects: verified, never missing
        order = rng.permutation(len(events))
        cut = int(rng.integers(0, len(events)))  # the pair list arrives after `cut` events
        rs = RunStore("r")
        for i, k in enumerate(order):
            if i == cut:
                rs.on_control("L", "start", pairs)
            ev = events[k]
            if ev[0] == "frame":
                rs.on_frame(ev[1], ev[2], ev[3])
            else:
                rs.on_verdict(_verdict(*ev[1:]))
        if cut >= len(events):
            rs.on_control("L", "start", pairs)
        got = set(picked)
        want_missing = sorted(st for st in steps if st not in got)
        assert rs.expected_steps() == len(steps), trial
        assert rs.missing_count() == len(want_missing), trial
        assert rs.missing() == want_missing
        assert rs.missing(limit=3) == want_missing[:3]
        s = rs.summary()
        assert (s["steps"], s["missing"], s["verified"]) == (
            len(steps),
            len(want_missing),
            len(set(picked)) + 1,
        )
        assert s["duplicates"] == (1 if picked else 0)
