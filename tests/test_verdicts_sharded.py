"""The verdict store sharded like the other stages, as real processes on loopback: each store worker
receives only its shards' plan and verdict batches, the client merges the workers' answers into what
one store answers; with ``verdicts.replicas = 2`` a worker killed mid-run loses nothing; a shard
whose steps were only on a killed worker is reported (``incomplete_shards``), never complete."""

from __future__ import annotations

import signal
import time

import pytest
from verdicts_helpers import control, frame, plan_mode, put_routed, verdict
from wait_helpers import wait_until

from nabrt.common import keys
from nabrt.common import zenoh_runtime as zr
from nabrt.common.run_store import RunStore
from nabrt.services.verdicts.client import VerdictClient, claim_run, merge_summaries
from nabrt.services.verdicts.db import VerdictDB
from nabrt.services.verdicts.service import LINGER_S, StoreCore, replica_shards

from services_helpers import Stack, client_session, free_endpoint, load_cfg, stats_of, wait_workers

pytestmark = [pytest.mark.integration]

START_S = 120
N_SHARDS = 16
TRACKS = tuple(range(1, 9))
PAIRS = tuple((e, o) for e in TRACKS for o in TRACKS if e != o)  # 56 pairs over 8 egos
N = 6  # frames

# the merged answer adds these (who answered, the shards); the rest must equal one store's
ADDED = {"store_workers", "incomplete_shards", "taken_over_shards", "n_shards", "replicas", "pair_shards"}


def run_msgs(run: str, log: str, skip: set[tuple[int, int, int]] = frozenset()):  # type: ignore[assignment]
    """Start marker, N frames of every track (the last frame without track 8), the verdicts (but
    ``skip``: (ego, other, seq)), end marker."""
    start = control(run, log)
    start = type(start)(run=run, log=log, kind="start", pairs=PAIRS, n_frames=0, last_seq=-1)
    out = [start]
    for s in range(N):
        tracks = TRACKS if s < N - 1 else TRACKS[:-1]
        out.append(frame(run, log, s, tracks))
        for e, o in PAIRS:
            if e in tracks and o in tracks and (e, o, s) not in skip:
                out.append(verdict(run, log, e, o, s, breach=(e + o + s) % 3 == 0, total_ms=1.0 + e + s))
    end = control(run, log, "end", N)
    out.append(type(end)(run=run, log=log, kind="end", pairs=PAIRS, n_frames=N, last_seq=N - 1))
    return out


def reference(msgs) -> dict:
    """What one unsharded store answers for these messages: a plain RunStore (``common/run_store.py``,
    the replay's and the pipeline's bookkeeping) fed the frames and verdicts."""
    rs = RunStore(msgs[0].run)
    for msg in msgs:
        name = type(msg).__name__
        if name == "RunControl":
            rs.on_control(msg.log, msg.kind, msg.pairs, msg.n_frames, msg.last_seq)
        elif name == "Frame":
            rs.on_frame(msg.log, msg.seq, [a.track_id for a in msg.agents])
        else:
            rs.on_verdict(msg)
    return {
        "summary": rs.summary(),
        "missing": {"count": rs.missing_count(), "steps": [list(m_) for m_ in rs.missing(10_000)]},
    }


def stack(tmp_path, n: int, replicas: int, shared_dir: bool):
    ep = free_endpoint()
    st = Stack(tmp_path, tmp_path / "brt")
    cfgs = []
    for i in range(n):
        cfgs.append(
            st.config(
                f"store{i}",
                [ep],
                [ep],
                **{
                    "verdicts.dir": str(tmp_path / ("db" if shared_dir else f"db{i}")),
                    "verdicts.commit_ms": 50,
                    "verdicts.trust": "any",
                    "verdicts.replicas": replicas,
                },
            )
        )
    st.router("router", cfgs[0], ep)
    for i in range(n):
        st.worker("verdicts", f"verdicts-{i}", cfgs[i])
    cfg = load_cfg(cfgs[0])
    assert cfg.service.n_shards == N_SHARDS
    session = client_session(cfg)
    wait_workers(session, {"verdicts": {f"verdicts-{i}" for i in range(n)}}, START_S, st)
    time.sleep(LINGER_S + 0.5)  # the shards a worker handed over at the others' start are let go
    return st, cfg, session


def received(session) -> dict[str, int]:
    return {w: int(d["traffic"]["received"]) for w, d in stats_of(session, "verdicts").items()}


def publish(session, msgs) -> None:
    for msg in msgs:
        put_routed(session, msg, N_SHARDS, PAIRS)


def strip(doc: dict) -> dict:
    return {k: v for k, v in doc.items() if k not in ADDED and k != "latency_ms"}


@pytest.mark.skipif(not plan_mode(), reason="needs PlanBatch.pairs (version 2)")
def test_two_store_workers_each_take_their_shards_and_merge_to_one_stores_answer(tmp_path):
    skip = {(1, 2, 3), (5, 4, 0), (8, 7, 2)}  # three steps never verified
    msgs = run_msgs("s1", "L", skip)
    want = reference(msgs)
    st, cfg, session = stack(tmp_path, 2, 1, shared_dir=True)
    client = VerdictClient(cfg, session=session)
    try:
        workers = {"verdicts-0", "verdicts-1"}
        held = {w: replica_shards(w, workers, N_SHARDS, 1) for w in workers}
        pair_shards = {keys.ego_shard("L", e, N_SHARDS) for e, _ in PAIRS}
        assert all(held[w] & pair_shards for w in workers), "the test's pairs must reach both workers"
        before = received(session)
        assert claim_run(session, cfg, "s1", "L", "new", "c1")["granted"]
        publish(session, msgs[:1])
        wait_until(lambda: "L" in client.summary("s1")["logs"], 30, "the start marker at both stores")
        publish(session, msgs[1:])
        wait_until(
            lambda: (d := client.summary("s1"))["ended"] and d["verified"] == want["summary"]["verified"],
            60,
            "every verdict at the stores",
        )
        got = client.summary("s1")
        assert got["store_workers"] == sorted(workers) and got["incomplete_shards"] == []
        assert strip(got) == strip(want["summary"])
        assert got["missing"] == 3 and got["steps"] == want["summary"]["steps"]
        for stage, lat in want["summary"]["latency_ms"].items():  # from merged histograms: within 3%
            assert got["latency_ms"][stage]["n"] == lat["n"] and got["latency_ms"][stage]["max"] == lat["max"]
            for q in ("p50", "p99"):
                assert got["latency_ms"][stage][q] == pytest.approx(lat[q], rel=0.03)
        miss = client.missing("s1")
        assert miss["count"] == want["missing"]["count"] and miss["steps"] == want["missing"]["steps"]
        # each worker received its own shards' verdicts and plan batches, and the two markers
        per = {w: n - before.get(w, 0) for w, n in received(session).items()}
        for w in workers:
            n_verdicts = sum(
                1
                for m_ in msgs
                if type(m_).__name__ == "Verdict" and keys.ego_shard("L", m_.ego, N_SHARDS) in held[w]
            )
            n_plans = sum(
                len({keys.ego_shard("L", e, N_SHARDS) for e, o in PAIRS if e in ids and o in ids} & held[w])
                for ids in ([a.track_id for a in m_.agents] for m_ in msgs if type(m_).__name__ == "Frame")
            )
            assert per[w] == n_verdicts + n_plans + 2, (w, per, n_verdicts, n_plans)
        # a pair's history comes from its shard's worker
        assert [v.seq for v in client.history("s1", "L/1/2")] == [0, 1, 2, 4, 5]
    finally:
        client.close()
        session.close()
        st.close()


@pytest.mark.skipif(not plan_mode(), reason="needs PlanBatch.pairs (version 2)")
def test_with_two_replicas_a_store_worker_killed_mid_run_loses_nothing(tmp_path):
    msgs = run_msgs("s2", "L")
    want = reference(msgs)
    st, cfg, session = stack(tmp_path, 2, 2, shared_dir=False)  # own directories: no file to read back
    client = VerdictClient(cfg, session=session)
    try:
        assert claim_run(session, cfg, "s2", "L", "new", "c1")["granted"]
        publish(session, msgs[:1])
        wait_until(lambda: "L" in client.summary("s2")["logs"], 30, "the start marker")
        half = len(msgs) // 2
        publish(session, msgs[1:half])
        wait_until(
            lambda: all(v.get("verified", 0) > 0 for v in _per_worker(session, "s2").values()),
            30,
            "both workers storing",
        )
        st.kill("verdicts-1", signal.SIGKILL)
        tracker = zr.LivenessTracker(session, "verdicts")
        try:
            assert tracker.wait_for(lambda ws: "verdicts-1" not in ws, 30)
        finally:
            tracker.close()
        publish(session, msgs[half:])
        wait_until(lambda: client.summary("s2")["missing"] == 0 and client.summary("s2")["ended"], 60, "done")
        got = client.summary("s2")
        assert got["store_workers"] == ["verdicts-0"] and got["incomplete_shards"] == []
        assert strip(got) == strip(want["summary"])
        assert got["verified"] == got["steps"] == want["summary"]["steps"]
    finally:
        client.close()
        session.close()
        st.close()


@pytest.mark.skipif(not plan_mode(), reason="needs PlanBatch.pairs (version 2)")
def test_shards_only_a_killed_worker_held_are_reported_incomplete(tmp_path):
    msgs = run_msgs("s3", "L")
    st, cfg, session = stack(tmp_path, 2, 1, shared_dir=False)  # one copy, own directories
    client = VerdictClient(cfg, session=session)
    try:
        held1 = replica_shards("verdicts-1", {"verdicts-0", "verdicts-1"}, N_SHARDS, 1)
        lost = sorted(held1 & {keys.ego_shard("L", e, N_SHARDS) for e, _ in PAIRS})
        assert lost
        assert claim_run(session, cfg, "s3", "L", "new", "c1")["granted"]
        publish(session, msgs[:1])
        wait_until(lambda: "L" in client.summary("s3")["logs"], 30, "the start marker")
        publish(session, msgs[1:4])
        wait_until(lambda: _per_worker(session, "s3").get("verdicts-1", {}).get("verified"), 30, "stored")
        st.kill("verdicts-1", signal.SIGKILL)
        tracker = zr.LivenessTracker(session, "verdicts")
        try:
            assert tracker.wait_for(lambda ws: "verdicts-1" not in ws, 30)
        finally:
            tracker.close()
        wait_until(lambda: client.summary("s3")["incomplete_shards"], 30, "the takeover")
        publish(session, msgs[4:])
        wait_until(lambda: client.summary("s3")["ended"] is not None, 5, "a summary")
        got = client.summary("s3")
        assert got["incomplete_shards"] == lost
        assert got["ended"] is False  # never reported complete
        assert client.missing("s3")["incomplete_shards"] == lost
        assert client.wait_complete("s3", timeout_s=0.5)["incomplete_shards"] == lost
    finally:
        client.close()
        session.close()
        st.close()


def _per_worker(session, run: str) -> dict[str, dict]:
    """Each live store worker's own summary of ``run`` (its primary shards), by worker."""
    import json

    ok, _errors = zr.get_all(
        session, keys.selector(keys.verdict_store_key(run, "summary"), by_shard=1), None, 5.0
    )
    out = {}
    for _k, p in ok:
        d = json.loads(p.decode())
        out[d["worker"]] = d
    return out


def test_merge_reports_a_shard_nobody_answers_for():
    base = {"run": "r", "logs": ["L"], "pairs": 2, "ended": True, "monitors": {}, "latency_ms": {}}
    entry = {"steps": 4, "verified": 4, "missing": 0, "degraded": 0, "duplicates": 0, "rejected_untrusted": 0}
    a = {**base, "worker": "a", "pair_shards": [1, 2], "held_shards": [1], "by_shard": {"1": entry}}
    doc = merge_summaries([a])
    assert doc["incomplete_shards"] == [2] and doc["ended"] is False and doc["steps"] == 4
    b = {**base, "worker": "b", "pair_shards": [1, 2], "held_shards": [2], "by_shard": {"2": entry}}
    both = merge_summaries([a, b])
    assert both["incomplete_shards"] == [] and both["ended"] is True and both["steps"] == 8
    # a replica's copy of shard 1: the more complete copy counts, once
    c = {**b, "worker": "c", "by_shard": {"1": {**entry, "verified": 3, "missing": 1}, "2": entry}}
    assert merge_summaries([a, b, c])["verified"] == 8


def _feed(core: StoreCore, msgs, shards=None) -> None:
    """Feed a core as the service does: markers, the plan batches and verdicts of ``shards`` (None: all)."""
    from verdicts_helpers import plan_batches

    for msg in msgs:
        name = type(msg).__name__
        if name == "RunControl":
            core.on_control(msg)
        elif name == "Frame":
            ids = tuple(a.track_id for a in msg.agents)
            for b in plan_batches(msg.run, msg.log, msg.seq, ids, PAIRS, N_SHARDS):
                if shards is None or b.shard in shards:
                    core.on_steps(b.run, b.log, b.seq, b.shard, b.pairs)
        elif shards is None or keys.ego_shard(msg.log, msg.ego, N_SHARDS) in shards:
            core.on_verdict(msg, msg.to_wire())


@pytest.mark.skipif(not plan_mode(), reason="needs PlanBatch.pairs (version 2)")
def test_a_core_on_plan_batches_answers_what_the_unsharded_run_store_does(tmp_path):
    import json

    msgs = run_msgs("u1", "L", {(1, 2, 3), (3, 1, 5)})
    want = reference(msgs)
    core = StoreCore(db=VerdictDB(tmp_path), n_shards=N_SHARDS)
    _feed(core, msgs)
    # a resent plan batch with a pair already there changes nothing
    _feed(core, [m_ for m_ in msgs if type(m_).__name__ == "Frame"][:2])
    got = json.loads(core.answer("nabrt/u1/verdicts/summary", ""))
    assert got == want["summary"]
    assert json.loads(core.answer("nabrt/u1/verdicts/missing", "")) == want["missing"]
    core.close()
    again = StoreCore(db=VerdictDB(tmp_path), n_shards=N_SHARDS)  # read back from the file
    assert json.loads(again.answer("nabrt/u1/verdicts/summary", "")) == want["summary"]


@pytest.mark.skipif(not plan_mode(), reason="needs PlanBatch.pairs (version 2)")
def test_a_takeover_reads_the_gained_shards_back_from_the_shared_file(tmp_path):
    import json

    msgs = run_msgs("u2", "L", {(2, 1, 1)})
    want = reference(msgs)
    workers = {"verdicts-0", "verdicts-1"}
    held = {w: replica_shards(w, workers, N_SHARDS, 1) for w in workers}
    a = StoreCore(db=VerdictDB(tmp_path, writer="verdicts-0"), n_shards=N_SHARDS, worker="verdicts-0")
    b = StoreCore(db=VerdictDB(tmp_path, writer="verdicts-1"), n_shards=N_SHARDS, worker="verdicts-1")
    a.set_shards(held["verdicts-0"], held["verdicts-0"])
    b.set_shards(held["verdicts-1"], held["verdicts-1"])
    cut = len(msgs) // 2
    for i in range(cut):  # the two workers take turns at the shared file (each commits within commit_ms)
        _feed(a, msgs[i : i + 1], held["verdicts-0"])
        a.flush()
        _feed(b, msgs[i : i + 1], held["verdicts-1"])
        b.flush()
    everything = frozenset(range(N_SHARDS))
    a.set_shards(everything, everything)
    assert a.take_over(held["verdicts-1"], frozenset({"verdicts-1"})) > 0
    _feed(a, msgs[cut:])
    got = json.loads(a.answer("nabrt/u2/verdicts/summary", "by_shard=1"))
    assert {k: got[k] for k in want["summary"]} == want["summary"]
    pair_shards_b = sorted(held["verdicts-1"] & set(got["pair_shards"]))
    assert sorted(int(s) for s, d in got["by_shard"].items() if d["taken_over"]) == pair_shards_b
    assert not any(d["lost"] for d in got["by_shard"].values())  # verdicts-1 wrote this file
    # had the departed worker written another directory, its shards would be lost, and stay so
    c = StoreCore(
        db=VerdictDB(tmp_path / "other", writer="verdicts-0"), n_shards=N_SHARDS, worker="verdicts-0"
    )
    _feed(c, msgs[:cut], held["verdicts-0"])
    c.set_shards(everything, everything)
    c.take_over(held["verdicts-1"], frozenset({"verdicts-1"}))
    _feed(c, msgs[cut:])
    c.refresh_due(now=time.monotonic() + c.refresh_after_s + 1)
    lost = json.loads(c.answer("nabrt/u2/verdicts/summary", "by_shard=1"))
    assert sorted(int(s) for s, d in lost["by_shard"].items() if d["lost"]) == pair_shards_b


@pytest.mark.skipif(not plan_mode(), reason="needs PlanBatch.pairs (version 2)")
def test_a_run_read_from_the_file_is_read_again_once_the_other_worker_committed(tmp_path):
    """A worker that starts (or takes shards) mid-run reads the run file at once, and again a moment
    later: what the worker that had the shards still wrote in between is not lost to its answers."""
    import json

    msgs = run_msgs("u3", "L")
    want = reference(msgs)
    a = StoreCore(db=VerdictDB(tmp_path), n_shards=N_SHARDS, worker="verdicts-0")
    cut = len(msgs) // 2
    _feed(a, msgs[:cut])
    a.flush()
    b = StoreCore(db=VerdictDB(tmp_path), n_shards=N_SHARDS, worker="verdicts-1")
    early = json.loads(b.answer("nabrt/u3/verdicts/summary", ""))  # b reads the file now
    assert early["verified"] < want["summary"]["verified"]
    _feed(a, msgs[cut:])  # a goes on (its handover linger) and commits
    a.flush()
    b.on_control(msgs[-1])  # the markers reach every worker
    assert b.refresh_due() == 0  # not due yet: scheduled refresh_after_s after the read
    assert b.refresh_due(now=time.monotonic() + b.refresh_after_s + 1) > 0
    assert json.loads(b.answer("nabrt/u3/verdicts/summary", "")) == want["summary"]


def test_replica_shards_put_each_shard_on_its_top_r_workers():
    ws = {"verdicts-0", "verdicts-1", "verdicts-2"}
    for r in (1, 2, 3):
        held = {w: replica_shards(w, ws, N_SHARDS, r) for w in ws}
        for s in range(N_SHARDS):
            holders = {w for w in ws if s in held[w]}
            assert len(holders) == r
            assert keys.owner(s, ws, N_SHARDS) in holders  # the owner is always one of them
    assert replica_shards("verdicts-0", {"verdicts-0"}, N_SHARDS, 2) == frozenset(range(N_SHARDS))


def test_merge_runs_adds_the_workers_shards_and_counts_a_shared_file_once():
    from nabrt.services.verdicts.client import merge_runs

    a = [{"run": "r", "logs": ["L"], "verdicts": 5, "steps": 6, "verified": 5, "missing": 1, "frames": 3,
          "ended": True, "rejected_untrusted": 0, "scope": "shards", "shards": [1]},
         {"run": "old", "logs": ["L"], "verdicts": 9, "frames": 2, "ended": True, "scope": "file"}]  # fmt: skip
    b = [{**a[0], "verdicts": 4, "steps": 4, "verified": 4, "missing": 0, "shards": [2]}, a[1]]
    got = {r["run"]: r for r in merge_runs([a, b])}
    assert (got["r"]["verdicts"], got["r"]["steps"], got["r"]["missing"]) == (9, 10, 1)
    assert got["r"]["shards"] == [1, 2] and got["old"]["verdicts"] == 9


@pytest.mark.skipif(not plan_mode(), reason="needs PlanBatch.pairs (version 2)")
def test_with_one_copy_and_a_shared_directory_a_killed_workers_shards_are_read_back(tmp_path):
    """The ``nabrt up`` default (replicas 1, one verdicts.dir): the survivor reads the killed worker's
    shards back from the run file; nothing committed is lost, the shards are named as taken over."""
    import sqlite3

    msgs = run_msgs("s4", "L")
    want = reference(msgs)
    st, cfg, session = stack(tmp_path, 2, 1, shared_dir=True)
    client = VerdictClient(cfg, session=session)
    try:
        held1 = replica_shards("verdicts-1", {"verdicts-0", "verdicts-1"}, N_SHARDS, 1)
        assert claim_run(session, cfg, "s4", "L", "new", "c1")["granted"]
        publish(session, msgs[:1])
        wait_until(lambda: "L" in client.summary("s4")["logs"], 30, "the start marker")
        half = len(msgs) // 2
        publish(session, msgs[1:half])
        n_first = sum(1 for m_ in msgs[1:half] if type(m_).__name__ == "Verdict")

        def committed() -> int:
            try:
                with sqlite3.connect(tmp_path / "db" / "s4.sqlite") as c:
                    return int(c.execute("SELECT count(*) FROM verdicts").fetchone()[0])
            except sqlite3.Error:
                return -1

        wait_until(lambda: committed() == n_first, 30, "the first half committed by both workers")
        st.kill("verdicts-1", signal.SIGKILL)
        wait_until(
            lambda: (
                stats_of(session, "verdicts").get("verdicts-0", {}).get("counters", {}).get("held_shards")
                == N_SHARDS
            ),
            30,
            "the survivor holding every shard",
        )
        publish(session, msgs[half:])
        wait_until(lambda: (d := client.summary("s4"))["ended"] and d["missing"] == 0, 60, "the run done")
        done = client.summary("s4")
        assert done["store_workers"] == ["verdicts-0"] and done["incomplete_shards"] == []
        assert strip(done) == strip(want["summary"])
        pair_shards = {keys.ego_shard("L", e, N_SHARDS) for e, _ in PAIRS}
        assert done["taken_over_shards"] == sorted(held1 & pair_shards)
    finally:
        client.close()
        session.close()
        st.close()
