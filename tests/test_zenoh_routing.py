"""Routing by shard over a real router: a worker receives only its shards' messages (counted by its
stats), subscriptions follow ownership when a worker leaves, and one frame sent to several owned
shards is decoded once (a resend passes again)."""

from __future__ import annotations

import dataclasses
import json
import os
import subprocess
import sys
import threading

import pytest
from wait_helpers import wait_queryable, wait_subscribed, wait_until

from nabrt.common import keys
from nabrt.common import messages as m
from nabrt.common import zenoh_runtime as zr
from nabrt.common.service import Service

pytestmark = [pytest.mark.integration, pytest.mark.timeout(300)]

N = 8


class _Probe(Service):
    """A worker of service ``probe`` that records which batches and frames reach it."""

    def setup(self) -> None:
        self.lock = threading.Lock()
        self.items: list[tuple[int, int]] = []  # (shard of the batch, its seq)
        self.frames: list[int] = []

        def on_item(pred: m.Prediction) -> None:
            with self.lock:
                self.items.append((pred.track_id, pred.seq))

        self.subscribe_batches("pred", on_item)
        self.subscribe_control_and_frames(lambda c: None, lambda f: self.frames.append(f.seq))


def _batch(shard: int, seq: int) -> m.PredictionBatch:
    import numpy as np

    t = np.linspace(0.0, 1.0, 3)
    p = m.Prediction(
        run="r1",
        log="L",
        track_id=shard,  # the item names its batch's shard, so the receiver's view can be checked
        seq=seq,
        timestamp_ms=seq * 100,
        times_s=t,
        path_xy=np.stack([t, t], axis=1),
        speed_mps=np.ones(3),
        a_bound_mps2=(-1.0, 1.0),
        omega_bound_radps=(0.0, 0.0),
        model_version="m",
        margin_version="q",
        used_map=False,
        degraded="",
    )
    return m.PredictionBatch(
        run="r1", log="L", seq=seq, timestamp_ms=seq * 100, shard=shard, n_shards=N, predictions=(p,)
    )


def _frame(seq: int) -> m.Frame:
    a = m.AgentState(
        track_id=1, x_m=0.0, y_m=0.0, psi_rad=0.0, v_mps=1.0, length_m=4.0, width_m=2.0, agent_type="car"
    )
    return m.Frame(run="r1", log="L", seq=seq, timestamp_ms=seq * 100, agents=(a,))


def _subscribed(svc: _Probe) -> frozenset[int]:
    return frozenset(svc.stats_reply()["traffic"]["subscribed_shards"]["pred"])


def test_each_worker_gets_only_its_shards_and_takes_over_a_leavers(loopback_cfg):
    cfg = loopback_cfg(**{"service.n_shards": N})
    with zr.EmbeddedRouter(cfg), zr.open_session(cfg) as client:
        assert zr.wait_for_router(client, 10)
        a, b = _Probe(cfg, "probe", "pa").start(), _Probe(cfg, "probe", "pb").start()
        try:
            wait_until(lambda: a.live_workers() == b.live_workers() == {"pa", "pb"}, what="both workers")
            wait_until(
                lambda: _subscribed(a) == a.owned_shards() and _subscribed(b) == b.owned_shards(),
                what="subscriptions that follow ownership",
            )
            own_a, own_b = a.owned_shards(), b.owned_shards()
            assert own_a and own_b and not own_a & own_b and own_a | own_b == set(range(N))
            for s in range(N):
                wait_subscribed(client, keys.batch("pred", "r1", s, "L", 0))
            for seq in range(3):
                for s in range(N):
                    zr.put(client, keys.batch("pred", "r1", s, "L", seq), _batch(s, seq), zr.QOS_OUTPUT)
            wait_until(lambda: len(a.items) + len(b.items) >= 3 * N, what="every batch")
            assert {s for s, _ in a.items} == own_a and {s for s, _ in b.items} == own_b
            assert len(a.items) == 3 * len(own_a) and len(b.items) == 3 * len(own_b)  # nothing twice
            ta, tb = a.stats_reply()["traffic"], b.stats_reply()["traffic"]
            assert (ta["received"], tb["received"]) == (3 * len(own_a), 3 * len(own_b))
            assert ta["processed"] == ta["received"] and ta["errors"] == 0
            # nabrt stats' view: per worker, and the received counts add up
            doc = zr.collect_traffic(client, ["probe"])["probe"]
            assert doc["workers"]["pa"]["received"] == 3 * len(own_a)
            assert doc["total"]["received"] == 3 * N
            assert doc["workers"]["pb"]["by_input"]["pred"] == 3 * len(own_b)
            # and as a user sees it: `nabrt stats --json` in another process (services of the stack)
            out = subprocess.run(
                [
                    sys.executable,
                    "-m",
                    "nabrt",
                    "stats",
                    "--json",
                    "--service",
                    "probe",
                    "--connect",
                    cfg.zenoh.connect[0],
                ],
                capture_output=True,
                text=True,
                timeout=120,
                env={**os.environ, "NABRT_CONFIG": ""},
            )
            assert out.returncode == 0, out.stderr[-2000:]
            shown = json.loads(out.stdout)["probe"]
            assert {w: t["received"] for w, t in shown["workers"].items()} == {
                "pa": 3 * len(own_a),
                "pb": 3 * len(own_b),
            }
            assert (
                shown["workers"]["pa"]["owned_shards"] == len(own_a) and shown["workers"]["pa"]["errors"] == 0
            )

            # b leaves: a subscribes to b's shards before the next messages come
            b.stop()
            wait_until(lambda: a.owned_shards() == set(range(N)), what="a owning every shard")
            wait_until(lambda: _subscribed(a) == set(range(N)), what="a subscribed to every shard")
            for s in own_b:
                wait_subscribed(client, keys.batch("pred", "r1", s, "L", 9))
            before = len(a.items)
            for s in range(N):
                zr.put(client, keys.batch("pred", "r1", s, "L", 9), _batch(s, 9), zr.QOS_OUTPUT)
            wait_until(lambda: len(a.items) >= before + N, what="every shard at a")
            assert {s for s, q in a.items if q == 9} == set(range(N))
        finally:
            a.stop()
            b.stop()


def test_a_frame_on_several_owned_shards_is_decoded_once_and_a_resend_again(loopback_cfg):
    cfg = loopback_cfg(**{"service.n_shards": N})
    with zr.EmbeddedRouter(cfg), zr.open_session(cfg) as client:
        assert zr.wait_for_router(client, 10)
        a = _Probe(cfg, "probe", "solo").start()
        try:
            for s in range(N):
                wait_subscribed(client, keys.frame_shard("r1", s, "L", 0))
            wire = _frame(5).to_wire()
            for s in (1, 4, 6):  # the replay's copies of one frame to its active shards
                zr.put(client, keys.frame_shard("r1", s, "L", 5), wire, zr.QOS_STREAM)
            wait_until(lambda: a.stats_reply()["traffic"]["received"] >= 3, what="three copies")
            wait_until(lambda: a.stats_reply()["traffic"]["dropped"] >= 2, what="two copies dropped")
            assert a.frames == [5]
            zr.put(client, keys.frame_shard("r1", 4, "L", 5), wire, zr.QOS_STREAM)  # resent
            wait_until(lambda: len(a.frames) == 2, what="the resend")
            assert a.frames == [5, 5]
            # a malformed copy is counted as an error, never crashes the worker
            zr.put(client, keys.frame_shard("r1", 2, "L", 6), b"\x00garbage", zr.QOS_STREAM)
            wait_until(lambda: a.stats_reply()["traffic"]["errors"] >= 1, what="the error counted")
        finally:
            a.stop()


def test_each_lookup_reaches_one_reachability_worker(loopback_cfg, services_brt):
    """Two reachability workers: the arbiter's client sends each batch to one worker's own key, so
    one worker computes it and the other never receives it (their stats)."""
    import numpy as np

    from nabrt.brt_cache.cache import ensure_cache
    from nabrt.brt_cache.lookup import BRTSet
    from nabrt.services.arbiter.service import RemoteLookup
    from nabrt.services.reachability.service import ReachabilityService

    from brt_helpers import TINY, random_states

    cfg = loopback_cfg(**TINY, **{"cache.dir": str(services_brt)})
    brt = BRTSet.open(ensure_cache(cfg, progress=False))
    with zr.EmbeddedRouter(cfg), zr.open_session(cfg) as client:
        assert zr.wait_for_router(client, 10)
        ws = [ReachabilityService.create(cfg, f"r{i}", brt=brt).start() for i in (0, 1)]
        try:
            remote = RemoteLookup(client, cfg)
            wait_until(lambda: remote.live.workers() == {"r0", "r1"}, what="both reachability workers")
            for w in ws:
                wait_queryable(client, keys.lookup_worker(brt.cache_id, w.worker))
            states = random_states(np.random.default_rng(3), 50, cfg).astype(np.float32)
            entry = sorted(brt.entries)[0]
            want = brt.lookup(states, [(entry,)], np.zeros(50, np.int64))
            for _ in range(6):
                got = remote(states, [(entry,)], np.zeros(50, np.int32))
                assert np.allclose(got.values, want.values, atol=1e-3)

            def counts(endpoint: str) -> list[int]:  # recorded just after each reply went out
                return [w.stats_reply()["endpoints"].get(endpoint, {}).get("requests", 0) for w in ws]

            wait_until(lambda: sum(counts("lookup_own")) >= 6, what="six lookups counted")
            own, shared = counts("lookup_own"), counts("lookup")
            assert sum(own) == 6 and min(own) >= 2, own  # round robin, each query computed once
            assert remote.addressed == 6
            assert sum(shared) == 1 * 2  # only the one ?info discovery reached both
        finally:
            remote.live.close()
            for w in ws:
                w.stop()


def test_a_batch_of_another_shard_count_is_refused_and_one_bad_item_keeps_no_other_out(loopback_cfg):
    cfg = loopback_cfg(**{"service.n_shards": N})
    seen: list[int] = []

    class _Picky(Service):
        def setup(self) -> None:
            def on_item(p: m.Prediction) -> None:
                if p.track_id == 99:
                    raise m.MessageError("track 99 is unknown here")
                seen.append(p.track_id)

            self.subscribe_batches("pred", on_item)

    with zr.EmbeddedRouter(cfg), zr.open_session(cfg) as client:
        assert zr.wait_for_router(client, 10)
        svc = _Picky(cfg, "picky", "only").start()
        try:
            wait_subscribed(client, keys.batch("pred", "r1", 2, "L", 0))
            other = dataclasses.replace(_batch(2, 1), n_shards=4)  # a stack configured differently
            zr.put(client, keys.batch("pred", "r1", 2, "L", 1), other, zr.QOS_OUTPUT)
            good = _batch(2, 2)
            items = (
                dataclasses.replace(good.predictions[0], track_id=99),
                good.predictions[0],
                dataclasses.replace(good.predictions[0], track_id=5),
            )
            mixed = dataclasses.replace(good, predictions=items)
            zr.put(client, keys.batch("pred", "r1", 2, "L", 2), mixed, zr.QOS_OUTPUT)
            wait_until(lambda: svc.stats_reply()["traffic"]["errors"] >= 2, what="both refusals counted")
            assert seen == [2, 5]  # the good items of the mixed batch, nothing of the other stack's
            st = svc.stats_reply()
            assert st["counters"]["pred_items_rejected"] == 1
            assert st["counters"]["pred_items"] == 3  # the other stack's batch was refused whole
        finally:
            svc.stop()
