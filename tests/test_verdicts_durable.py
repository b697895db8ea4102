"""The verdict store as a real process on loopback: verdicts read back after kill -9 and after a stop
and start (what ``nabrt down`` + ``nabrt up`` do to it), claims seen by a replay, the trust rule,
``nabrt verdicts --list`` and ``--export``."""

from __future__ import annotations

import csv
import signal
import sqlite3
import subprocess
import sys

import pytest
from verdicts_helpers import PAIRS, control, frame, put_routed, verdict
from wait_helpers import wait_until

from nabrt.common import zenoh_runtime as zr
from nabrt.services.verdicts.client import RunClaimRefused, VerdictClient, claim_run

from services_helpers import REPO, Stack, client_session, free_endpoint, load_cfg, stats_of, wait_workers

pytestmark = [pytest.mark.integration]

START_S = 120
N = 8  # frames of the run; both pairs are in every frame


@pytest.fixture
def store(tmp_path):
    ep = free_endpoint()
    st = Stack(tmp_path, tmp_path / "brt")  # the store opens no cache
    cfg_path = st.config(
        "main",
        [ep],
        [ep],
        **{
            "verdicts.dir": str(tmp_path / "db"),
            "verdicts.commit_ms": 50,
            "verdicts.trust_grace_s": 0.5,
            "verdicts.hold_s": 0.5,
        },
    )
    st.router("router", cfg_path, ep)
    st.worker("verdicts", "verdicts-0", cfg_path)
    cfg = load_cfg(cfg_path)
    assert cfg.service.n_shards == N_SHARDS
    session = client_session(cfg)
    try:
        wait_workers(session, {"verdicts": {"verdicts-0"}}, START_S, st)
        yield st, cfg, cfg_path, session, tmp_path / "db"
    finally:
        try:
            session.close()
        finally:
            st.close()


N_SHARDS = 16  # services_helpers.write_config's service.n_shards (the fixture checks it)


def put(session, msg) -> None:
    put_routed(session, msg, N_SHARDS)


def committed(db, run: str) -> int:
    try:
        with sqlite3.connect(db / f"{run}.sqlite") as c:
            return int(c.execute("SELECT count(*) FROM verdicts").fetchone()[0])
    except sqlite3.Error:
        return -1


def restart(st, session, cfg_path, sig: int) -> None:
    st.kill("verdicts-0", sig)
    tracker = zr.LivenessTracker(session, "verdicts")
    try:
        assert tracker.wait_for(lambda ws: "verdicts-0" not in ws, 30), "the old store's token stayed"
    finally:
        tracker.close()
    st.worker("verdicts", "verdicts-0", cfg_path)
    wait_workers(session, {"verdicts": {"verdicts-0"}}, START_S, st)


def test_kill_9_and_stop_start_keep_the_verdicts(store):
    st, cfg, cfg_path, session, db = store
    token = zr.declare_alive(session, "arbiter", "arbiter-0")  # this test plays the live arbiter
    client = VerdictClient(cfg, session=session)
    try:
        assert claim_run(session, cfg, "d1", "L", "new", "c1")["granted"]
        put(session, control("d1", "L"))
        wait_until(lambda: "L" in client.summary("d1")["logs"], 30, "the start marker at the store")
        for s in range(N):
            put(session, frame("d1", "L", s))
        for s in range(N // 2):
            for e, o in PAIRS:
                put(session, verdict("d1", "L", e, o, s, breach=s == 1))
        wait_until(lambda: committed(db, "d1") == N, 30, "half the run's verdicts committed")
        before = client.summary("d1")
        assert before["steps"] == 2 * N and before["verified"] == N and before["missing"] == N
        hist_before = [v.seq for v in client.history("d1", "L/1/2")]

        restart(st, session, cfg_path, signal.SIGKILL)  # kill -9 mid-run
        after = client.summary("d1")
        assert after == before
        assert [v.seq for v in client.history("d1", "L/1/2")] == hist_before == list(range(N // 2))
        assert sorted(client.pairs("d1")) == ["L/1/2", "L/2/1"]
        assert client.missing("d1")["count"] == N

        for s in range(N // 2, N):  # the run goes on into the new store
            for e, o in PAIRS:
                put(session, verdict("d1", "L", e, o, s))
        put(session, control("d1", "L", "end", N))
        wait_until(
            lambda: (sm := client.summary("d1"))["missing"] == 0 and sm["ended"], 30, "the run completed"
        )
        done = client.summary("d1")
        assert done["monitors"]["full"]["breaches"] == 2

        restart(st, session, cfg_path, signal.SIGTERM)  # what nabrt down + nabrt up do to the store
        again = client.summary("d1")
        assert again == done

        # a used run id is refused; append of the same log too; overwrite drops the old verdicts
        with pytest.raises(RunClaimRefused, match="already holds 1 log"):
            claim_run(session, cfg, "d1", "L", "new", "c2")
        with pytest.raises(RunClaimRefused, match="already part of run"):
            claim_run(session, cfg, "d1", "L", "append", "c3")

        out = subprocess.run(
            [sys.executable, "-m", "nabrt", "verdicts", "--list", "--config", str(cfg_path)],
            cwd=REPO,
            capture_output=True,
            text=True,
            timeout=120,
        )
        assert out.returncode == 0, out.stderr
        assert f"d1: 1 log(s), {2 * N} verdicts, ended" in out.stdout
        path = db.parent / "d1.csv"
        out = subprocess.run(
            [
                sys.executable,
                "-m",
                "nabrt",
                "verdicts",
                "--run",
                "d1",
                "--export",
                str(path),
                "--config",
                str(cfg_path),
            ],
            cwd=REPO,
            capture_output=True,
            text=True,
            timeout=120,
        )
        assert out.returncode == 0, out.stderr
        rows = list(csv.DictReader(path.open()))
        assert len(rows) == 2 * N
        assert sum(r["full_breach"] == "True" for r in rows) == 2
        assert {(r["ego"], r["other"]) for r in rows} == {("1", "2"), ("2", "1")}

        assert claim_run(session, cfg, "d1", "L", "overwrite", "c4")["granted"]
        assert client.summary("d1")["verified"] == 0
    finally:
        token.undeclare()
        client.close()


def test_a_forged_verdict_of_no_live_arbiter_does_not_change_the_summary(store):
    st, cfg, cfg_path, session, db = store
    client = VerdictClient(cfg, session=session)
    token = zr.declare_alive(session, "arbiter", "arbiter-1")
    try:
        assert claim_run(session, cfg, "t1", "L", "new", "c1")["granted"]
        put(session, control("t1", "L"))
        wait_until(lambda: "L" in client.summary("t1")["logs"], 30, "the start marker at the store")
        put(session, frame("t1", "L", 0))
        put(session, verdict("t1", "L", 1, 2, 0, breach=True, worker="arbiter-1"))  # honest: a live arbiter
        wait_until(lambda: client.summary("t1")["verified"] == 1, 30, "the honest verdict")
        honest = client.summary("t1")
        # forgeries: "safe" verdicts as arbiter-0, which is not alive, for both pairs
        put(session, verdict("t1", "L", 1, 2, 0, breach=False, worker="arbiter-0", total_ms=7.0))
        put(session, verdict("t1", "L", 2, 1, 0, breach=False, worker="arbiter-0"))
        wait_until(lambda: client.summary("t1")["rejected_untrusted"] == 2, 30, "the forgeries rejected")
        forged = client.summary("t1")
        assert {k: v for k, v in forged.items() if k != "rejected_untrusted"} == {
            k: v for k, v in honest.items() if k != "rejected_untrusted"
        }
        assert client.latest("t1", "L/1/2").monitor("full").breach
        assert stats_of(session, "verdicts")["verdicts-0"]["counters"]["rejected_untrusted"] == 2
    finally:
        token.undeclare()
        client.close()


def test_the_replay_sees_a_refused_claim(store, tmp_path):
    """Replayer.run_replay claims before it publishes: a second replay into the run is refused unless
    it appends another log or overwrites."""
    from nabrt.common.logs import load_log
    from nabrt.services.replay.service import Replayer

    from services_helpers import LOG_001

    st, cfg, cfg_path, session, db = store
    log = load_log(LOG_001)
    first = Replayer(session, cfg, log, "rp1", [], t_range_ms=(0, 500))
    first.run_replay(wait=False)
    wait_until(
        lambda: VerdictClient(cfg, session=session).summary("rp1")["ended"], 30, "the first replay ended"
    )
    again = Replayer(session, cfg, log, "rp1", [], t_range_ms=(0, 500))
    with pytest.raises(RunClaimRefused, match="already holds"):
        again.run_replay(wait=False)
    with pytest.raises(RunClaimRefused, match="already part of run"):
        Replayer(session, cfg, log, "rp1", [], t_range_ms=(0, 500), mode="append").run_replay(wait=False)
    res = Replayer(session, cfg, log, "rp1", [], t_range_ms=(0, 500), mode="overwrite").run_replay(wait=False)
    assert res.complete
