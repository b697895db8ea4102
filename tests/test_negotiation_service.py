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


def _inputs(pairs, stream, n_shards=16):
    """Per step of ``stream``, what the services send: the replay's plan batches (pairs, cars,
    histories, plans; services/replay/history.py) and the predictor's batches (per shard, the
    predictions of its others)."""
    from nabrt.common.identity import pair_steps_of_frame
    from nabrt.services.replay.history import TrackWindows, history_ms_for, plan_batches

    cfg = load_config()
    w = TrackWindows([f for f, _, _ in stream])
    out = []
    for frame, preds, plans in stream:
        present = pair_steps_of_frame((a.track_id for a in frame.agents), pairs)
        pbs = plan_batches(frame, list(plans.values()), present, n_shards, w, history_ms_for(cfg))
        prs = []
        for b in pbs:
            ps = tuple(preds[o] for o in sorted({o for _, o in b.pairs}) if o in preds)
            if ps:
                prs.append(
                    m.PredictionBatch(
                        run=frame.run,
                        log=frame.log,
                        seq=frame.seq,
                        timestamp_ms=frame.timestamp_ms,
                        shard=b.shard,
                        n_shards=n_shards,
                        predictions=ps,
                    )
                )
        out.append((frame, pbs, prs))
    return out


def test_core_matches_stage_shards_and_out_of_order(setup) -> None:
    cfg, model, pairs, stream = setup
    log = stream[0][0].log
    ref = _stage_reference(model, pairs, stream)  # the pipeline's stage, fed every frame, in order
    # two workers splitting the shards, the batches of each step in a scrambled order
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
    for _, pbs, prs in _inputs(pairs, stream):
        msgs = [("plan", b) for b in pbs] + [("pred", b) for b in prs]
        for i in rng.permutation(len(msgs)):
            kind, b = msgs[i]
            c = cores[b.shard % 2]  # routed: only the shard's owner receives it
            {"plan": c.on_plan_batch, "pred": c.on_prediction_batch}[kind](b)
    assert set(got) == set(ref)
    for k, (worker, msg) in got.items():
        shard = keys.pair_shard(log, k[1], k[2], 16)
        assert worker == f"w{shard % 2}"
        r = ref[k]
        assert msg.kept == r.kept and msg.entries == r.entries and msg.belief_leader == r.belief_leader
        assert msg.kept_mass == r.kept_mass and msg.degraded == r.degraded
    assert any(msg.belief_leader != 0.5 for _, msg in got.values())  # beliefs did move


def test_core_repeated_batches_takeover_and_end(setup) -> None:
    cfg, model, pairs, stream = setup
    log = stream[0][0].log
    pub = []
    from nabrt.common.zenoh_runtime import Stats

    st = Stats()
    a = NegotiationCore(cfg, model, lambda s: True, _each(lambda k, msg: pub.append(msg)), st)
    a.on_control(_control("r1", log, pairs))
    inputs = _inputs(pairs, stream)
    half = len(inputs) // 2
    for _, pbs, prs in inputs[:half]:
        for b in prs:
            a.on_prediction_batch(b)
        for b in pbs:
            a.on_plan_batch(b)
    assert pub
    # a repeated plan batch republishes what was computed, without recomputing (beliefs unchanged)
    n_before = len(pub)
    beliefs = {k: v.belief_leader for k, v in a.stage.pairs.items()}
    last_frame, last_pbs, _ = inputs[half - 1]
    for b in last_pbs:
        a.on_plan_batch(b)
    again = pub[n_before:]
    assert again and all(msg.seq == last_frame.seq for msg in again)
    assert {k: v.belief_leader for k, v in a.stage.pairs.items()} == beliefs
    assert st.get("batches_repeated") == len(last_pbs)
    # a takeover has nothing buffered to replay: the batches carry the histories
    assert a.on_gained(frozenset(range(16))) == 0
    # a shard not owned (its batch queued before the shard moved) is dropped and counted
    a.owns = lambda s: False
    frame, pbs, _ = inputs[half]
    assert a.on_plan_batch(pbs[0]) == 0 and st.get("batches_not_owned") == 1
    # the control end marker forgets the log
    a.on_control(_control("r1", log, pairs, kind="end"))
    assert a.buffered()["logs"] == 0 and a.buffered()["pairs_with_belief"] == 0 and not a.fed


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
                keys.batch("plan", "r1", sh, log, 0),
                keys.batch("pred", "r1", sh, log, 0),
            ):
                wait_subscribed(client, key)
            wait_subscribed(svc.session, keys.batch("nego", "r1", sh, log, 0))
            zr.put(client, keys.control("r1"), _control("r1", log, pairs), zr.QOS_OUTPUT)
            zr.put(client, keys.batch("plan", "r1", sh, log, 99999), b"\x00garbage", zr.QOS_STREAM)  # counted
            n_expected = 0
            for frame, pbs, prs in _inputs(pairs, stream[:10]):
                for b in pbs:
                    zr.put(client, keys.batch("plan", "r1", b.shard, log, frame.seq), b, zr.QOS_OUTPUT)
                for b in prs:
                    zr.put(client, keys.batch("pred", "r1", b.shard, log, frame.seq), b, zr.QOS_OUTPUT)
                preds = {p.track_id for b in prs for p in b.predictions}
                plans = {p.track_id for b in pbs for p in b.plans}
                n_expected += sum(1 for b in pbs for e, o in b.pairs if o in preds and e in plans)
            wait_until(lambda: len(received) >= n_expected, what=f"{n_expected} negotiation results")
            assert len(received) == n_expected and n_expected > 0
            assert all(r.run == "r1" and r.log == log for r in received)
            import json

            doc = json.loads(zr.get_one(client, keys.stats("negotiation", "neg-test"), None, 3.0))
            assert doc["counters"]["results"] == n_expected
            assert doc["errors"] >= 1  # the garbage batch
            assert doc["weights"] == "defaults"
            assert "frames" not in doc["traffic"]["by_input"]  # no frame reaches it
        finally:
            svc.stop()
            sub.undeclare()


def test_core_waits_for_the_plan_batch_and_the_prediction(setup) -> None:
    """Zenoh does not order a plan batch before its predictions: a step waits for both."""
    cfg, model, pairs, stream = setup
    frame, pbs, prs = _inputs(pairs, stream)[3]
    got = []
    core = NegotiationCore(cfg, model, lambda s: True, _each(lambda k, msg: got.append(msg)))
    core.on_control(_control("r1", frame.log, pairs))
    for b in prs:
        core.on_prediction_batch(b)
    assert not got  # no plan batch yet
    for b in pbs:
        core.on_plan_batch(b)
    preds = {p.track_id for b in prs for p in b.predictions}
    want = {(e, o) for b in pbs for e, o in b.pairs if o in preds and e in {p.track_id for p in b.plans}}
    assert {(msg.ego, msg.other) for msg in got} == want and want
    assert all(msg.degraded == "" for msg in got)
    # and the other way round: plan batches first, each step runs when its prediction comes
    got.clear()
    core2 = NegotiationCore(cfg, model, lambda s: True, _each(lambda k, msg: got.append(msg)))
    for b in pbs:
        core2.on_plan_batch(b)
    assert not got
    for b in prs:
        core2.on_prediction_batch(b)
    assert {(msg.ego, msg.other) for msg in got} == want


def test_deferred_core_batches_a_burst_and_matches_the_stage(setup) -> None:
    """The service's deferred mode: inputs only record, flush() runs every ready pair of the burst in
    one stage call; the results equal the pipeline stage's, in fewer calls than eager mode."""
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
        for i, (frame, pbs, prs) in enumerate(_inputs(pairs, stream)):
            for b in pbs:
                core.on_plan_batch(b)
            for b in prs:
                core.on_prediction_batch(b)
            if defer:
                assert not got or max(k[0] for k in got) < frame.seq  # nothing runs before the flush
                if i % 3 == 2:
                    core.flush()  # a burst of three frames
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
