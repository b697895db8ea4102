"""The replay's plan batches (services/replay/history.py): one per shard with present pairs, carrying
the shard's pairs, their cars' states and every sample of the window before the frame."""

from __future__ import annotations

import numpy as np

from nabrt.common import keys
from nabrt.common.config import load_config
from nabrt.common.identity import pair_steps_of_frame
from nabrt.common.logs import load_log
from nabrt.common.messages import PlanBatch
from nabrt.services.replay.history import TrackWindows, history_ms_for, needed_history_ms, plan_batches
from nabrt.services.replay.logic import frames_of, load_pairs, plans_for_frame

from services_helpers import LOG_007


def test_the_window_covers_what_every_stage_reads():
    cfg = load_config(env={})
    need = needed_history_ms(cfg)
    assert set(need) == {"predictor", "negotiation"}
    assert history_ms_for(cfg) >= max(need.values())
    assert need["negotiation"] == cfg.negotiation.horizon_s * 1000.0 + 250.0
    longer = load_config(env={}, overrides={"negotiation.horizon_s": 5.0})
    assert history_ms_for(longer) == 5250


def test_plan_batches_carry_each_shards_pairs_cars_and_windows():
    cfg = load_config(env={})
    log = load_log(LOG_007)
    pairs = load_pairs(log, "auto", cfg)
    frames = frames_of(log, "r1", t_range_ms=(0, 8000))
    w = TrackWindows(frames)
    h = history_ms_for(cfg)
    samples = {}  # (track, t) -> (x, y, psi, v), from the frames themselves
    for f in frames:
        for a in f.agents:
            samples[(a.track_id, f.timestamp_ms)] = (a.x_m, a.y_m, a.psi_rad, a.v_mps)
    n_batches = 0
    for f in frames:
        present = pair_steps_of_frame((a.track_id for a in f.agents), pairs)
        plans = plans_for_frame(log, f, present, cfg)
        bs = plan_batches(f, plans, present, 16, w, h)
        n_batches += len(bs)
        assert sorted(p for b in bs for p in b.pairs) == sorted(present)  # every present pair once
        assert [b.shard for b in bs] == sorted({keys.ego_shard(f.log, e, 16) for e, _ in present})
        assert sorted(p.track_id for b in bs for p in b.plans) == sorted(p.track_id for p in plans)
        agents = {a.track_id: a for a in f.agents}
        for b in bs:
            assert PlanBatch.from_wire(b.to_wire()) == b
            assert all(agents[a.track_id] == a for a in b.agents)
            for i, a in enumerate(b.agents):
                t, st = b.history_of(i)
                want = sorted(
                    tt
                    for (tid, tt) in samples
                    if tid == a.track_id and f.timestamp_ms - h <= tt < f.timestamp_ms
                )
                assert t.tolist() == want
                assert all(tuple(st[k]) == samples[(a.track_id, tt)] for k, tt in enumerate(want))
    assert n_batches > 20


def test_no_batch_for_a_frame_without_present_pairs():
    cfg = load_config(env={})
    log = load_log(LOG_007)
    f = next(f for f in frames_of(log, "r1") if len(f.agents) >= 2)
    w = TrackWindows([f])  # the replay's first frame: no past
    ids = [a.track_id for a in f.agents]
    absent = (10**9, 10**9 + 1)
    assert plan_batches(f, [], [absent], 16, w, history_ms_for(cfg)) == []
    (b,) = plan_batches(f, [], [(ids[0], ids[1])], 1, w, history_ms_for(cfg))
    assert b.hist_len.tolist() == [0, 0] and b.hist_state.shape == (0, 4)
    assert np.array_equal(w.window(10**9, 0, 1000)[1], np.zeros((0, 4)))
