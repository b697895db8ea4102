"""The negotiation service: its Zenoh-free core (sharding, ordering, takeover, repeats) and a real
Zenoh round trip through an embedded router."""

from __future__ import annotations

import numpy as np
import pytest
from wait_helpers import wait_subscribed, wait_until

from nabrt.common import keys
from nabrt.common import messages as m
from nabrt.common.config import load_config
from nabrt.services.negotiation.logic import NegotiationModel, NegotiationStage
from nabrt.services.negotiation.rewards import RewardWeights
from nabrt.services.negotiation.service import NegotiationCore

from negotiation_helpers import k733_stream

pytestmark = pytest.mark.timeout(600)  # a hang guard; the Zenoh round trip polls with its own deadline


@pytest.fixture(scope="module")
def setup():
    cfg = load_config(overrides={"service.n_shards": 16})
    model = NegotiationModel(cfg, weights=RewardWeights.defaults(1.0))
    pairs, stream = _moving_window(cfg, model)
    assert pairs and sum(len(p) for _, p, _ in stream) > 20
    return cfg, model, pairs, stream


def _moving_window(cfg, model):
    """The first 4 s window (at an interacting pair's start) in which some belief moves."""
    from nabrt.common.pairs import extract_pairs

    from negotiation_helpers import k733_log

    specs = extract_pairs(k733_log(), interacting=True)
    # longest pair windows first: most likely to hold a real negotiation
    starts = [p.t_start_ms for p in sorted(specs, key=lambda p: p.t_start_ms - p.t_end_ms)]
    for t0 in dict.fromkeys(starts):
        pairs, stream = k733_stream(cfg, t_range_ms=(t0, t0 + 4000))
        stage = NegotiationStage(model, "r1")
        for frame, preds, plans in stream:
            present = [(e, o) for e, o in pairs if {e, o} <= {a.track_id for a in frame.agents}]
            if any(msg.belief_leader != 0.5 for msg in stage.step(frame, present, preds, plans).values()):
                return pairs, stream
    raise AssertionError("no k733 window where a belief moves")


def _stage_reference(model, pairs, stream) -> dict:
    """The pipeline stage's results, in order, keyed (seq, ego, other); results the service would wait
    for (no prediction or plan yet) are left out."""
    stage = NegotiationStage(model, "r1")
    ref = {}
    for frame, preds, plans in stream:
        present = [(e, o) for e, o in pairs if {e, o} <= {a.track_id for a in frame.agents}]
        for k, msg in stage.step(frame, present, preds, plans).items():
            if not msg.degraded.startswith(("no prediction", "no plan")):
                ref[(frame.seq, *k)] = msg
    return ref


def _each(fn):
    """A core's ``publish(key, NegotiationBatch)`` as ``fn(key, result)`` per result, checking the key."""

    def pub(key, batch):
        assert isinstance(batch, m.NegotiationBatch)
        assert key == keys.batch("nego", batch.run, batch.shard, batch.log, batch.seq)
        assert all(r.a_intervals.shape == (0, 2) for r in batch.results)  # never read downstream
        for r in batch.results:
            fn(key, r)

    return pub


def _control(run, log, pairs, kind="start"):
    return m.RunControl(run=run, log=log, kind=kind, pairs=tuple(pairs), n_frames=0, last_seq=0)


def test_core_matches_stage_shards_and_out_of_order(setup) -> None:
    cfg, model, pairs, stream = setup
    log = stream[0][0].log
    ref = _stage_reference(model, pairs, stream)  # the pipeline's stage, in order
    # two workers splitting the shards, messages of each step in a scrambled order
    got: dict = {}

    def publisher(name):
        def pub(key, msg):
            assert key == keys.batch("nego", "r1", keys.pair_shard(log, msg.ego, msg.other, 16), log, msg.seq)
            assert (msg.seq, msg.ego, msg.other) not in got, "published twice"
            got[(msg.seq, msg.ego, msg.other)] = (name, msg)

        return pub

    cores = [
        NegotiationCore(cfg, model, (lambda s, r=r: s % 2 == r), _each(publisher(f"w{r}"))) for r in (0, 1)
    ]
    for c in cores:
        c.on_control(_control("r1", log, pairs))
    rng = np.random.default_rng(0)
    for frame, preds, plans in stream:
        # plans come before their frame (replay order, higher priority); frame and predictions in
        # any order
        for p in plans.values():
            for c in cores:
                c.on_plan(p)
        msgs = [("frame", frame)] + [("pred", p) for p in preds.values()]
        for i in rng.permutation(len(msgs)):
            kind, msg = msgs[i]
            for c in cores:
                {"frame": c.on_frame, "pred": c.on_prediction}[kind](msg)
    assert set(got) == set(ref)
    for k, (worker, msg) in got.items():
        shard = keys.pair_shard(log, k[1], k[2], 16)
        assert worker == f"w{shard % 2}"
        r = ref[k]
        assert msg.kept == r.kept and msg.entries == r.entries and msg.belief_leader == r.belief_leader
    assert any(msg.belief_leader != 0.5 for _, msg in got.values())  # beliefs did move


def test_core_takeover_and_repeated_frames(setup) -> None:
    cfg, model, pairs, stream = setup
    log = stream[0][0].log
    pub_a, pub_b = [], []
    owned_b = {"shards": frozenset()}
    a = NegotiationCore(cfg, model, lambda s: True, _each(lambda k, msg: pub_a.append(msg)))
    b = NegotiationCore(cfg, model, lambda s: s in owned_b["shards"], _each(lambda k, msg: pub_b.append(msg)))
    for c in (a, b):
        c.on_control(_control("r1", log, pairs))
    half = len(stream) // 2
    for frame, preds, plans in stream[:half]:
        for c in (a, b):
            for p in preds.values():
                c.on_prediction(p)
            for p in plans.values():
                c.on_plan(p)
            c.on_frame(frame)
    assert pub_a and not pub_b
    # a repeated frame republishes what was computed, without recomputing (beliefs unchanged)
    n_before = len(pub_a)
    beliefs = {k: v.belief_leader for k, v in a.stage.pairs.items()}
    last = stream[half - 1][0]
    a.on_frame(last)
    again = pub_a[n_before:]
    assert again and all(msg.seq == last.seq for msg in again)
    assert {k: v.belief_leader for k, v in a.stage.pairs.items()} == beliefs
    # worker a dies; b gains every shard and rebuilds the beliefs from its buffers
    owned_b["shards"] = frozenset(range(16))
    n = b.on_gained(owned_b["shards"])
    assert n > 0 and pub_b and all(msg.seq == last.seq for msg in pub_b)
    latest_a = {(msg.ego, msg.other): msg for msg in pub_a if msg.seq == last.seq}
    for msg in pub_b:
        ra = latest_a[(msg.ego, msg.other)]
        assert msg.kept == ra.kept and abs(msg.belief_leader - ra.belief_leader) < 1e-12
    # the control end marker forgets the log
    b.on_control(_control("r1", log, pairs, kind="end"))
    assert b.buffered()["logs"] == 0 and b.buffered()["pairs_with_belief"] == 0


@pytest.mark.integration
def test_service_over_zenoh(setup) -> None:
    from nabrt.common import zenoh_runtime as zr
    from nabrt.services.negotiation.service import create_service

    _, model, pairs, stream = setup
    ep = zr.free_endpoint()
    cfg = load_config(
        overrides={
            "zenoh.connect": [ep],
            "zenoh.listen": [ep],
            "zenoh.retry_period_ms": 50,
            "service.n_shards": 16,
        }
    )
    log = stream[0][0].log
    received: list = []
    with zr.EmbeddedRouter(cfg), zr.open_session(cfg) as client:
        assert zr.wait_for_router(client, 5)
        sub = client.declare_subscriber(
            keys.nego_all("r1"),
            lambda s: received.extend(m.NegotiationBatch.from_wire(s.payload.to_bytes()).results),
        )
        svc = create_service(cfg, "neg-test", model=model).start()
        try:
            # the service's subscriptions known to the client, and the client's results subscriber to it
            sh = keys.pair_shard(log, pairs[0][0], pairs[0][1], 16)
            for key in (
                keys.control("r1"),
                keys.frame_shard("r1", sh, log, 0),
                keys.batch("plan", "r1", sh, log, 0),
                keys.batch("pred", "r1", sh, log, 0),
            ):
                wait_subscribed(client, key)
            wait_subscribed(svc.session, keys.batch("nego", "r1", sh, log, 0))
            zr.put(client, keys.control("r1"), _control("r1", log, pairs), zr.QOS_OUTPUT)
            zr.put(client, keys.frame_shard("r1", sh, log, 99999), b"\x00garbage", zr.QOS_STREAM)  # counted
            n_expected = 0
            for frame, preds, plans in stream[:10]:
                # the predictions travel as the predictor sends them: one batch per shard of their egos
                by_shard: dict[int, dict[int, m.Prediction]] = {}
                for e, o in pairs:
                    if o in preds:
                        by_shard.setdefault(keys.pair_shard(log, e, o, 16), {})[o] = preds[o]
                zr.publish_frame(client, "r1", frame, list(plans.values()), pairs, 16)
                for shard, ps in by_shard.items():
                    b = m.PredictionBatch(
                        run="r1",
                        log=log,
                        seq=frame.seq,
                        timestamp_ms=frame.timestamp_ms,
                        shard=shard,
                        n_shards=16,
                        predictions=tuple(ps.values()),
                    )
                    zr.put(client, keys.batch("pred", "r1", shard, log, frame.seq), b, zr.QOS_OUTPUT)
                present = {a.track_id for a in frame.agents}
                n_expected += sum(1 for e, o in pairs if o in preds and e in plans and e in present)
            wait_until(lambda: len(received) >= n_expected, what=f"{n_expected} negotiation results")
            assert len(received) == n_expected and n_expected > 0
            assert all(r.run == "r1" and r.log == log for r in received)
            import json

            doc = json.loads(zr.get_one(client, keys.stats("negotiation", "neg-test"), None, 3.0))
            assert doc["counters"]["results"] == n_expected
            assert doc["errors"] >= 1  # the garbage frame
            assert doc["weights"] == "defaults"
        finally:
            svc.stop()
            sub.undeclare()


def test_core_waits_for_the_plan(setup) -> None:
    """Zenoh does not order a plan before its frame: a step without its plan waits for it."""
    cfg, model, pairs, stream = setup
    frame, preds, plans = stream[3]
    got = []
    core = NegotiationCore(cfg, model, lambda s: True, _each(lambda k, msg: got.append(msg)))
    core.on_control(_control("r1", frame.log, pairs))
    for p in preds.values():
        core.on_prediction(p)
    core.on_frame(frame)
    assert not got  # no plans yet
    for p in plans.values():
        core.on_plan(p)
    want = {(e, o) for e, o in pairs if o in preds and e in plans}
    assert {(msg.ego, msg.other) for msg in got} == want and want
    assert all(msg.degraded == "" for msg in got)


def test_deferred_core_batches_a_frame_and_matches_the_stage(setup) -> None:
    """The service's deferred mode: inputs only record, flush() runs each frame's ready pairs in one
    batch; the results equal the pipeline stage's, in fewer step_batch calls than eager mode."""
    cfg, model, pairs, stream = setup
    log = stream[0][0].log
    ref = _stage_reference(model, pairs, stream)
    from nabrt.common.zenoh_runtime import Stats

    outs = {}
    stats = {}
    for defer in (False, True):
        got: dict = {}
        st = stats[defer] = Stats()
        core = NegotiationCore(
            cfg,
            model,
            lambda s: True,
            _each(lambda key, msg, got=got: got.setdefault((msg.seq, msg.ego, msg.other), msg)),
            st,
            defer=defer,
        )
        core.on_control(_control("r1", log, pairs))
        for frame, preds, plans in stream:
            core.on_frame(frame)
            for p in plans.values():
                core.on_plan(p)
            for p in preds.values():
                core.on_prediction(p)
            if defer:
                assert not got or max(k[0] for k in got) < frame.seq  # nothing runs before the flush
                core.flush()
        outs[defer] = got
    assert set(outs[True]) == set(outs[False]) == set(ref)
    for k, msg in outs[True].items():
        assert (
            msg.kept == ref[k].kept
            and msg.entries == ref[k].entries
            and msg.belief_leader == ref[k].belief_leader
        )
    assert stats[True].get("batches") < stats[False].get("batches")
