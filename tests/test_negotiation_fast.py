"""The negotiation stage's fast paths (issue 15): the compiled acting intervals, the vectorised
Algorithm 1 over many steps, and ``NegotiationStage.step_many`` over many frames and logs."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from nabrt.common.config import load_config
from nabrt.services.negotiation import kernel as nego_kernel
from nabrt.services.negotiation.controllers import (
    _acting_intervals_reference,
    _stop_grid,
    controller_set,
)

pytestmark = pytest.mark.skipif(not nego_kernel.available(), reason="numba is not importable")


def test_compiled_acting_intervals_are_bit_identical_to_numpy() -> None:
    """Every controller of several sets, from speeds that stop none, some and all of them."""
    rng = np.random.default_rng(3)
    speeds = [0.0, 1e-9, 0.05, 0.3, 1.0, 2.0, 5.0, 12.0, *rng.uniform(0.0, 8.0, 200)]
    n_stopping = 0
    for bound in [(-5.0, 3.0), (-2.0, 1.0), (-0.3, 0.2), (0.5, 2.0), (-4.0, -1.0)]:
        c = controller_set(bound, 200, 2.0, 0.1, 0).coeffs_mps2
        lo_never = c[:, 0] + 0.0  # a copy: the reference must not write into the set
        for v0 in speeds:
            ref = _acting_intervals_reference(c, 2.0, float(v0))
            fast = nego_kernel.acting_intervals(c, 2.0, float(v0), _stop_grid(2.0))
            assert fast.dtype == ref.dtype and fast.shape == ref.shape == (200, 2)
            assert np.array_equal(fast, ref), (bound, v0)
            n_stopping += int(np.any(ref[:, 0] == 0.0))
        assert np.array_equal(c[:, 0], lo_never)
    assert n_stopping > 50  # the stop branch was exercised


def _stream(cfg, seconds: float = 10.0, run: str = "r1"):
    from negotiation_helpers import K729_004, log_stream

    pairs, stream = log_stream(cfg, K729_004, "auto", run=run, t_range_ms=(0, int(seconds * 1000)))
    from nabrt.common.identity import pair_steps_of_frame

    items = [
        (frame, pair_steps_of_frame((a.track_id for a in frame.agents), pairs), preds, plans)
        for frame, preds, plans in stream
    ]
    return items


def _same(a: dict, b: dict) -> None:
    assert list(a) == list(b)  # the same pairs, in the same order
    for key, ma in a.items():
        mb = b[key]
        assert ma.to_wire() == mb.to_wire(), key  # every field, bit for bit


@pytest.fixture(scope="module")
def cfg():
    return load_config(env={})


@pytest.fixture(scope="module")
def k729_items(cfg):
    items = _stream(cfg)
    assert sum(len(p) for _, p, _, _ in items) > 100
    return items


def test_step_many_equals_sequential_steps_on_a_real_log(cfg, k729_items) -> None:
    """k729 file 004, first 10 s: all frames in one call, in chunks, and frame by frame agree
    message for message (beliefs carried across the frames of one call)."""
    from nabrt.services.negotiation.logic import NegotiationModel, NegotiationStage

    model = NegotiationModel(cfg)
    seq = NegotiationStage(model)
    want = [seq.step(*it) for it in k729_items]
    whole = NegotiationStage(model).step_many(k729_items)
    assert len(whole) == len(want)
    chunked_stage = NegotiationStage(model)
    chunked = []
    for i in range(0, len(k729_items), 7):
        chunked += chunked_stage.step_many(k729_items[i : i + 7])
    n = upd = 0
    for w, a, b in zip(want, whole, chunked):
        _same(w, a)
        _same(w, b)
        n += len(w)
    st = NegotiationStage(model)
    st.step_many(k729_items)
    assert st.counts == seq.counts == chunked_stage.counts
    upd = seq.counts["updates"]
    assert n > 100 and upd > 30 and seq.counts["degraded"] < n
    # the pairs' states agree too
    for key, p in seq.pairs.items():
        q = st.pairs[key]
        assert (p.belief_leader, p.n_steps, p.n_updates, p.n_degraded, p.last_degraded) == (
            q.belief_leader,
            q.n_steps,
            q.n_updates,
            q.n_degraded,
            q.last_degraded,
        )


def test_step_many_with_degraded_steps_in_between(cfg, k729_items) -> None:
    """Missing predictions and plans in some frames: the degraded steps take their place in each
    pair's sequence (the belief they report, the counters), as frame by frame."""
    from nabrt.services.negotiation.logic import NegotiationModel, NegotiationStage

    items = []
    for i, (frame, pairs, preds, plans) in enumerate(k729_items[:60]):
        if i % 3 == 1:
            preds = {k: v for j, (k, v) in enumerate(preds.items()) if j % 2}
        if i % 5 == 2:
            plans = {}
        items.append((frame, pairs, preds, plans))
    model = NegotiationModel(cfg)
    seq = NegotiationStage(model)
    want = [seq.step(*it) for it in items]
    got = NegotiationStage(model).step_many(items)
    degraded = 0
    for w, g in zip(want, got):
        _same(w, g)
        degraded += sum(bool(m.degraded) for m in w.values())
    assert degraded > 20


def test_step_many_keeps_logs_apart(cfg, k729_items) -> None:
    """Two logs with the same track ids (the same recording under two names, the second shifted
    by 2 s so that its cars are elsewhere at each step), interleaved frame by frame in one call:
    each log's results equal those of a stage that saw that log alone. Nothing per car (rollouts,
    paths, observations, beliefs) leaks between logs with the same track ids."""
    from nabrt.services.negotiation.logic import NegotiationModel, NegotiationStage

    a = k729_items[:60]
    b = [(dataclasses.replace(f, log=f.log + "-twin"), p, pr, pl) for (f, p, pr, pl) in k729_items[20:80]]
    model = NegotiationModel(cfg)
    alone_a = NegotiationStage(model)
    want_a = [alone_a.step(*it) for it in a]
    alone_b = NegotiationStage(model)
    want_b = [alone_b.step(*it) for it in b]
    mixed = []
    for x, y in zip(a, b):
        mixed += [x, y]
    got = NegotiationStage(model).step_many(mixed)
    n = 0
    for i, (wa, wb) in enumerate(zip(want_a, want_b)):
        _same(wa, got[2 * i])
        _same(wb, got[2 * i + 1])
        n += len(wa) + len(wb)
    assert n > 100
    # the same track ids really met: some frame of each log has a pair the other has too
    assert any(set(x[1]) & set(y[1]) for x, y in zip(a, b))


def test_step_many_of_the_numpy_reference_agrees_with_the_kernel(cfg, k729_items) -> None:
    """The oracle still agrees through the batched path: backend="numpy" and the kernel give the
    same kept sets, entries and degradations over the stream, beliefs to float32 round-off."""
    from nabrt.services.negotiation.logic import NegotiationModel, NegotiationStage

    items = k729_items
    sk = NegotiationStage(NegotiationModel(cfg, backend="kernel"))
    sn = NegotiationStage(NegotiationModel(cfg, backend="numpy"))
    n = 0
    for a, b in zip(sk.step_many(items), sn.step_many(items)):
        assert list(a) == list(b)
        for key, ma in a.items():
            mb = b[key]
            assert ma.kept == mb.kept and ma.entries == mb.entries and ma.degraded == mb.degraded
            assert ma.belief_leader == pytest.approx(mb.belief_leader, abs=1e-6)
            n += 1
    assert n > 100


def test_step_batch_still_refuses_a_pair_twice_and_reports_its_prior_belief(cfg, k729_items) -> None:
    from nabrt.services.negotiation.logic import (
        NegotiationModel,
        NegotiationStage,
        inputs_from_messages,
        log_key,
    )

    model = NegotiationModel(cfg)
    st = NegotiationStage(model)
    for it in k729_items[:30]:  # some history: beliefs away from 0.5
        st.step(*it)
    frame, pairs, preds, plans = k729_items[30]
    ego, other = next((e, o) for e, o in pairs if o in preds and e in plans)
    pair = st.pair_state(log_key(frame), ego, other)
    b0 = pair.belief_leader
    h, r = inputs_from_messages(frame, ego, other, preds[other], plans[ego])
    obs = st.history.observation(log_key(frame), other, frame.timestamp_ms, model.horizon_s)
    t = frame.timestamp_ms
    x, y = model.step_batch([(pair, t + 50, h, r, obs), (pair, t + 60, h, r, obs)])
    assert x.degraded == "" and "twice" in y.degraded and y.belief_leader == b0


def test_headings_only_where_the_kernel_reads_them(cfg, k729_items, monkeypatch) -> None:
    """games_frame gives headings only at the times some pair's box terms may use (about a third
    of them on k729 004): the games are bit for bit those with every heading computed."""
    from nabrt.services.negotiation.logic import NegotiationModel, inputs_from_messages

    model = NegotiationModel(cfg)
    assert model.backend == "kernel" and model._uses_box()
    frames = []
    for frame, pairs, preds, plans in k729_items:
        ok = [(e, o) for e, o in pairs if o in preds and e in plans]
        if ok:
            frames.append([inputs_from_messages(frame, e, o, preds[o], plans[e]) for e, o in ok])
    lazy = [model.games_frame(items) for items in frames]
    seen = []
    real = NegotiationModel._box_times

    def count(self, *a):
        need_h, need_r = real(self, *a)
        seen.append((need_h.mean(), need_r.mean()))
        return np.ones_like(need_h), np.ones_like(need_r)

    monkeypatch.setattr(NegotiationModel, "_box_times", count)
    full = [model.games_frame(items) for items in frames]
    n = 0
    for a_frame, b_frame in zip(lazy, full):
        for a, b in zip(a_frame, b_frame):
            assert type(a) is type(b)
            if isinstance(a, Exception):
                continue
            assert np.array_equal(a.q_follower, b.q_follower) and np.array_equal(a.q_leader, b.q_leader)
            assert np.array_equal(a.best_response, b.best_response)
            n += 1
    frac = np.mean([s[0] for s in seen])
    assert n > 100 and 0.0 < frac < 0.9  # some times skipped, some not


def test_positions_of_times_by_rollouts_are_np_interp_bit_for_bit() -> None:
    """Polyline.positions_complex queries (times, rollouts) arc lengths rollout by rollout (faster):
    every value must be np.interp's in the given order, ends, vertices and beyond included."""
    from nabrt.services.negotiation.game import Polyline

    rng = np.random.default_rng(7)
    for trial in range(40):
        n_v = int(rng.integers(2, 60))
        xy = np.cumsum(rng.normal(size=(n_v, 2)) * rng.uniform(0.1, 5.0), axis=0)
        path = Polyline.from_xy(xy)
        n1, k = int(rng.integers(2, 25)), int(rng.integers(26, 300))
        s0 = rng.uniform(-10.0, path.length_m + 10.0)
        s = s0 + np.cumsum(rng.uniform(0.0, 3.0, size=(n1, k)), axis=0)
        s[:, : k // 4] = path.s[rng.integers(0, len(path.s), size=k // 4)]  # exactly at vertices
        xp, fp = path._extended()
        want = np.interp(s.reshape(-1), xp, fp).reshape(s.shape)
        got = path.positions_complex(s)
        assert got.shape == s.shape
        bits = np.ascontiguousarray(got).view(np.int64)
        assert np.array_equal(bits, np.ascontiguousarray(want).view(np.int64)), trial
        # the other orientation, and 1-D, are queried as given
        assert np.array_equal(path.positions_complex(s.T), want.T)
        assert np.array_equal(path.positions_complex(s[0]), want[0])


def test_compiled_geometry_gives_the_numpy_games(cfg, k729_items, monkeypatch) -> None:
    """games_frame with the compiled per-car geometry (headings, conflict samples and points) and
    with numpy's (kernel.headings_exact off): every pair's q_f, q_l and best responses bit for bit."""
    from nabrt.services.negotiation.logic import NegotiationModel, inputs_from_messages

    model = NegotiationModel(cfg)
    assert model.backend == "kernel" and model._uses_box() and model._uses_conflict()
    assert nego_kernel.headings_exact()
    frames = []
    for frame, pairs, preds, plans in k729_items:
        ok = [(e, o) for e, o in pairs if o in preds and e in plans]
        if ok:
            frames.append([inputs_from_messages(frame, e, o, preds[o], plans[e]) for e, o in ok])
    fast = [model.games_frame(items) for items in frames]
    monkeypatch.setattr(nego_kernel, "headings_exact", lambda: False)
    slow = [model.games_frame(items) for items in frames]
    n = 0
    for a_frame, b_frame in zip(fast, slow):
        for a, b in zip(a_frame, b_frame):
            assert type(a) is type(b)
            if isinstance(a, Exception):
                continue
            assert np.array_equal(a.q_follower, b.q_follower) and np.array_equal(a.q_leader, b.q_leader)
            assert np.array_equal(a.best_response, b.best_response)
            n += 1
    assert n > 100
