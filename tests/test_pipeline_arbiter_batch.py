"""``Arbiter.decide`` on the steps of many frames and logs in one call (the fleet pipeline's batch)
decides each step as deciding its frame alone does; malformed states still fail unsafe."""

from __future__ import annotations

import math

import pytest

from services_helpers import LOG_001, LOG_007, tiny_overrides


@pytest.fixture(scope="module")
def setup(services_brt):
    from nabrt.brt_cache.cache import ensure_cache
    from nabrt.brt_cache.lookup import BRTSet
    from nabrt.common.config import load_config
    from nabrt.common.identity import pair_steps_of_frame
    from nabrt.common.logs import load_log
    from nabrt.services.arbiter.logic import step_inputs
    from nabrt.services.predictor.logic import PredictionStage
    from nabrt.services.replay.logic import frames_of, load_pairs

    cfg = load_config(env={}, overrides={**tiny_overrides(), "cache.dir": str(services_brt)})
    brt = BRTSet.open(ensure_cache(cfg, progress=False))
    stage = PredictionStage.from_config(cfg)
    per_frame = []  # the steps of each (log, frame) with pairs, predictions included
    for path in (LOG_007, LOG_001):
        log = load_log(path)
        pairs = load_pairs(log, "auto", cfg)
        for frame in frames_of(log, "r", t_range_ms=(0, 6000)):
            present = pair_steps_of_frame((a.track_id for a in frame.agents), pairs)
            preds = stage.step(frame, sorted({o for _, o in present}))
            if present:
                per_frame.append(step_inputs(frame, present, preds, {}, "", "no negotiation stage"))
    return cfg, brt, per_frame


def _key(d):
    return (d.step.log, d.step.seq, d.step.ego, d.step.other, d.monitors)


def test_one_decide_for_many_frames_equals_one_per_frame(setup):
    from nabrt.services.arbiter.logic import Arbiter
    from nabrt.services.pipeline import LocalLookup

    cfg, brt, per_frame = setup
    arb = Arbiter(cfg, lattice=brt.lattice, known_entries=list(brt.entries))
    lookup = LocalLookup(brt)
    alone = [_key(d) for steps in per_frame for d in arb.decide(steps, lookup)]
    batched = [_key(d) for d in arb.decide([s for steps in per_frame for s in steps], lookup)]
    assert len(alone) > 50 and batched == alone
    used = [m for k in alone for m in k[4] if m.monitor == "prediction" and "→ full BRT" not in m.reason]
    assert used, "no step used its prediction"


def test_malformed_states_in_a_batch_fail_unsafe_alone(setup):
    import dataclasses

    import numpy as np

    from nabrt.services.arbiter.logic import NO_LOOKUP_VALUE, Arbiter
    from nabrt.services.pipeline import LocalLookup

    cfg, brt, per_frame = setup
    arb = Arbiter(cfg, lattice=brt.lattice, known_entries=list(brt.entries))
    lookup = LocalLookup(brt)
    good = per_frame[3][0]
    bad_states = [
        (math.nan, 0.0, 0.0, 1.0),
        (0.0, 0.0, 1.0),
        ("x", 0.0, 0.0, 1.0),
        (0.0, math.inf, 0.0, 1.0),
        None,
    ]
    steps = [good] + [dataclasses.replace(good, ego_state=b) for b in bad_states]
    steps.append(dataclasses.replace(good, other_state=tuple(np.float32(v) for v in good.other_state)))
    out = arb.decide(steps, lookup)
    ref = arb.decide([good], lookup)[0]
    assert out[0].monitors == ref.monitors
    for d in out[1:-1]:
        for m in d.monitors:
            assert m.breach and m.degraded and m.value == NO_LOOKUP_VALUE
            assert m.reason == "invalid state (non-finite input)"
    assert not any("invalid state" in m.reason for m in out[-1].monitors)  # numpy floats are numbers
