"""Key layout, part validation, crc32 shards and rendezvous ownership."""

from __future__ import annotations

import subprocess
import sys
import zlib
from collections import Counter

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from nabrt.common import keys


def test_layout_matches_design():
    assert keys.frames("r1", "k733") == "nabrt/r1/frames/k733"
    assert keys.frames_all("r1") == "nabrt/r1/frames/**"
    assert keys.frame_shard("r1", 3, "k733", 40) == "nabrt/r1/frames/3/k733/40"
    for kind in keys.BATCH_KINDS:
        assert keys.batch(kind, "r1", 3, "k733", 40) == f"nabrt/r1/{kind}/3/k733/40"
        assert keys.shard_stream(kind, 3) == f"nabrt/*/{kind}/3/**"
    assert keys.shard_stream("frames", 7, "r1") == "nabrt/r1/frames/7/**"
    with pytest.raises(keys.KeyPartError):
        keys.batch("frames", "r1", 3, "k733", 40)  # frames are routed copies, not batches
    assert keys.control("r1") == "nabrt/r1/control"
    assert keys.plan("r1", 3, "k733", 12) == "nabrt/r1/plan/3/k733/12"
    assert keys.pred("r1", 3, "k733", 12) == "nabrt/r1/pred/3/k733/12"
    assert keys.nego("r1", 3, "k733", 12, 17) == "nabrt/r1/nego/3/k733/12/17"
    assert keys.verdict("r1", 3, "k733", 12, 17) == "nabrt/r1/verdict/3/k733/12/17"
    assert keys.verdict_store("r1") == "nabrt/r1/verdicts/**"
    assert keys.verdict_store_key("r1", "latest", "k733", 12, 17) == "nabrt/r1/verdicts/latest/k733/12/17"
    assert keys.lookup("c0ffee") == "@nabrt/brt/c0ffee/lookup"
    assert keys.lookup_worker("c0ffee", "reachability-0") == "@nabrt/brt/c0ffee/lookup/reachability-0"
    assert keys.alive("predictor", "w1") == "@nabrt/alive/predictor/w1"
    assert keys.alive_all("predictor") == "@nabrt/alive/predictor/*"
    assert keys.stats("predictor", "w1") == "@nabrt/svc/predictor/w1/stats"
    assert keys.stats_all() == "@nabrt/svc/*/*/stats"
    assert keys.pred_all("r1", 5) == "nabrt/r1/pred/5/**"
    assert keys.verdict_all("r1") == "nabrt/r1/verdict/*/**"
    assert keys.pred("r1", keys.ANY, keys.ANY, keys.ANY) == "nabrt/r1/pred/*/*/*"


def test_every_run_patterns_and_selectors():
    assert keys.all_runs("control") == "nabrt/*/control"
    assert keys.all_runs("frames") == "nabrt/*/frames/**"
    for kind in ("plan", "pred", "nego", "verdict", "verdicts"):
        assert keys.all_runs(kind) == f"nabrt/*/{kind}/**"
    with pytest.raises(keys.KeyPartError):
        keys.all_runs("lookup")
    assert keys.selector(keys.lookup(keys.ANY), info=None) == "@nabrt/brt/*/lookup?info"
    assert keys.selector("k", w="arbiter-h-12") == "k?w=arbiter-h-12"
    assert keys.selector("k", since=-1, limit=5) == "k?since=-1;limit=5"
    assert keys.selector("k") == "k"
    for bad in ({"w": "a;b"}, {"w": "a b"}, {"w": ""}, {"w": True}, {"w": 1.5}, {"a=b": "1"}):
        with pytest.raises(keys.KeyPartError):
            keys.selector("k", **bad)
    assert keys.parse_params("since=-1;limit=5;info") == {"since": "-1", "limit": "5", "info": ""}
    assert keys.parse_params(None) == {} and keys.parse_params("") == {}
    sel = keys.selector("k", w="x=y", info=None)
    assert keys.parse_params(sel.partition("?")[2]) == {"w": "x=y", "info": ""}


def test_store_queries_parse_and_wildcards_are_not_queries():
    q = keys.parse_store_query(keys.verdict_store_key("r1", "history", "k733", 12, 17))
    assert q == keys.StoreQuery("r1", "history", ("k733", "12", "17"))
    assert keys.parse_store_query(keys.verdict_store_key("r1", "summary")).rest == ()
    for bad in (
        "nabrt/*/verdicts/**",
        "nabrt/r1/verdicts",
        "nabrt/r1/verdict/0/k/1/2",
        "x/r1/verdicts/summary",
        keys.verdict_store_key("r1", keys.ANY),
    ):
        assert keys.parse_store_query(bad) is None, bad


@pytest.mark.parametrize("bad", ["", "a/b", "a*", "$x", "a#", "q?", "a b", "x" * 200, -1, True, 1.5, None])
def test_bad_parts_refused(bad):
    with pytest.raises(keys.KeyPartError):
        keys.pred("r1", 0, bad, 1)
    with pytest.raises(keys.KeyPartError):
        keys.pair_key(bad, 1, 2)


def test_reserved_run_and_no_wildcard_run():
    with pytest.raises(keys.KeyPartError, match="reserved"):
        keys.frames("brt", "x")
    with pytest.raises(keys.KeyPartError):
        keys.frames("*", "x")


def test_parse_inverts_builders():
    p = keys.parse(keys.nego("r1", 3, "k733", 12, 17))
    assert (p.kind, p.run, p.shard, p.log, p.ego, p.other) == ("nego", "r1", 3, "k733", 12, 17)
    p = keys.parse(keys.batch("pred", "r1", 4, "k733", 9))
    assert (p.kind, p.shard, p.log, p.seq) == ("pred", 4, "k733", 9)
    p = keys.parse(keys.frame_shard("r1", 5, "k733", 11))
    assert (p.kind, p.shard, p.log, p.seq) == ("frames", 5, "k733", 11)
    assert keys.parse(keys.frames("r1", "k733")).log == "k733"
    assert keys.parse(keys.control("r1")).kind == "control"
    for bad in [
        "other/r1/frames/x",
        "nabrt/r1/pred/x/k/1",
        "nabrt/r1/nego/1/k",
        "nabrt/r1/frames/1/k/x",
        "nabrt/r1/unknown",
    ]:
        with pytest.raises(keys.KeyPartError):
            keys.parse(bad)


def test_shard_of_is_crc32_and_stable_across_processes():
    k = keys.pair_key("k733", 12, 17)
    assert k == "k733/12/17"
    assert keys.shard_of(k, 64) == zlib.crc32(b"k733/12/17") % 64
    out = subprocess.run(
        [sys.executable, "-c", "from common import keys; print(keys.shard_of('k733/12/17', 64))"],
        capture_output=True,
        text=True,
        check=True,
        env={"PYTHONHASHSEED": "123"},
    )
    assert int(out.stdout) == keys.shard_of(k, 64)
    with pytest.raises(ValueError):
        keys.shard_of(k, 0)


def test_shards_spread_evenly():
    counts = Counter(
        keys.shard_of(keys.pair_key("log", e, o), 16) for e in range(60) for o in range(60) if e != o
    )
    assert len(counts) == 16
    assert max(counts.values()) < 1.3 * min(counts.values())


@settings(max_examples=50, deadline=None)
@given(st.sets(st.text("abcdefgh0123", min_size=1, max_size=6), min_size=2, max_size=6), st.data())
def test_a_leaver_s_shards_move_and_few_others(workers, data):
    leaver = data.draw(st.sampled_from(sorted(workers)))
    before = {s: keys.owner(s, workers, 64) for s in range(64)}
    after = {s: keys.owner(s, workers - {leaver}, 64) for s in range(64)}
    assert all(after[s] != leaver for s in range(64))
    kept = [s for s in range(64) if before[s] != leaver]
    moved = [s for s in kept if after[s] != before[s]]
    # bounded loads move a few shards besides the leaver's to keep the split even (never most of them)
    assert len(moved) <= max(2, len(kept) // 4), (len(moved), len(kept))
    # order of the worker collection does not matter
    assert all(keys.owner(s, sorted(workers, reverse=True), 64) == before[s] for s in range(64))


@settings(max_examples=50, deadline=None)
@given(
    st.sets(st.text("abcdefgh0123-", min_size=1, max_size=12), min_size=1, max_size=9),
    st.sampled_from([1, 7, 16, 64, 256]),
)
def test_every_worker_holds_an_even_share_of_the_shards(workers, n_shards):
    owned = [keys.owned_shards(w, workers, n_shards) for w in workers]
    assert sum(len(o) for o in owned) == n_shards
    assert frozenset().union(*owned) == frozenset(range(n_shards))
    cap = -(-n_shards // len(workers))
    assert max(len(o) for o in owned) <= cap  # no worker above an even share, rounded up
    assert all(keys.owner(s, workers, n_shards) in workers for s in range(n_shards))


def test_plain_names_split_evenly_where_rendezvous_did_not():
    # the benchmark's worker names: plain rendezvous gave 15/15/16/18 (predictor-*) and 14/14/17/19
    for name in ("predictor", "verdicts", "arbiter"):
        ws = [f"{name}-{i}" for i in range(4)]
        assert sorted(len(keys.owned_shards(w, ws, 64)) for w in ws) == [16, 16, 16, 16]
    with pytest.raises(ValueError, match="no live workers"):
        keys.owner(0, [], 64)
    with pytest.raises(ValueError, match="not in"):
        keys.owner(64, ["w0"], 64)


def test_pairs_route_by_their_ego_and_frames_reach_every_shard_of_their_tracks():
    n = 64
    # every pair of one ego is in one shard: its batch of a frame is one message
    assert {keys.pair_shard("k729", 12, o, n) for o in range(1, 40) if o != 12} == {
        keys.ego_shard("k729", 12, n)
    }
    assert keys.ego_shard("k729", 12, n) == keys.shard_of(keys.track_key("k729", 12), n)
    # a busy log spreads: 200 egos of one log fall into most of the 64 shards
    assert len({keys.ego_shard("busy", e, n) for e in range(200)}) > 50
    pairs = [(1, 2), (2, 1), (3, 4), (5, 6)]
    # a shard is active when its pair's ego OR other is present (so a worker has the track's history)
    got = keys.frame_shards("L", [2, 4], pairs, n)
    assert got == {keys.ego_shard("L", 1, n), keys.ego_shard("L", 2, n), keys.ego_shard("L", 3, n)}
    assert keys.frame_shards("L", [9], pairs, n) == frozenset()
