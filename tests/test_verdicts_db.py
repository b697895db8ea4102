"""The verdict store's database, claims, trust gate and export, without Zenoh (StoreCore on a temp dir)."""

from __future__ import annotations

import csv
import importlib.util
import json
import sqlite3
from pathlib import Path

import msgpack
import pytest
from verdicts_helpers import control, feed, frame, run_messages, verdict

from nabrt.common import messages as m
from nabrt.services.verdicts.client import ExportError, export_rows, write_export
from nabrt.services.verdicts.db import DBError, VerdictDB
from nabrt.services.verdicts.service import StoreCore, TrustGate


def answers(core: StoreCore, run: str) -> dict[str, object]:
    hist = msgpack.unpackb(core.answer(f"nabrt/{run}/verdicts/history/A/1/2", ""), raw=False)
    return {
        "summary": json.loads(core.answer(f"nabrt/{run}/verdicts/summary", "")),
        "pairs": json.loads(core.answer(f"nabrt/{run}/verdicts/pairs", "")),
        "missing": json.loads(core.answer(f"nabrt/{run}/verdicts/missing", "")),
        "history": [m.Verdict.from_wire(b).seq for b in hist],
    }


def test_a_new_store_on_the_same_directory_answers_as_the_first(tmp_path):
    core = StoreCore(db=VerdictDB(tmp_path))
    msgs = run_messages("r1", "A", n_frames=6)
    feed(core, msgs[:-1])
    core.on_frame(frame("r1", "A", 6))  # expected, never verified: one missing step per pair
    core.on_verdict(
        verdict("r1", "A", 1, 2, 3, total_ms=9.0)
    )  # a recomputed step: a duplicate, in the history
    feed(core, msgs[-1:])
    before = answers(core, "r1")
    core.close()
    assert before["summary"]["missing"] == 2 and before["summary"]["duplicates"] == 1

    again = StoreCore(db=VerdictDB(tmp_path))
    after = answers(again, "r1")
    assert after == before
    assert after["summary"]["monitors"]["full"]["breaches"] == 2 * 3
    assert after["history"] == [0, 1, 2, 3, 4, 5, 3]
    assert (tmp_path / "r1.sqlite").is_file()
    mode = sqlite3.connect(tmp_path / "r1.sqlite").execute("PRAGMA journal_mode").fetchone()[0]
    assert mode == "wal"


def test_uncommitted_writes_are_only_what_the_last_batch_held(tmp_path):
    core = StoreCore(db=VerdictDB(tmp_path))
    feed(core, run_messages("r1", "A", n_frames=3))
    assert core.flush_if_due(60_000) == 0  # not due yet
    assert core.store.pending_writes()[0] > 0
    assert core.flush_if_due(0) > 0
    assert core.store.pending_writes()[0] == 0
    core.on_verdict(verdict("r1", "A", 2, 1, 0, total_ms=9.0))  # written, never committed
    # another connection (a new process after a kill -9) sees the committed rows only
    n = sqlite3.connect(tmp_path / "r1.sqlite").execute("SELECT count(*) FROM verdicts").fetchone()[0]
    assert n == 6


def test_a_file_of_another_run_or_not_sqlite_is_refused(tmp_path):
    (tmp_path / "bad.sqlite").write_bytes(b"not a database at all" * 100)
    db = VerdictDB(tmp_path)
    with pytest.raises(DBError, match="not a verdict database"):
        db.open("bad")
    db.open("r1").close()
    (tmp_path / "r1.sqlite").rename(tmp_path / "r2.sqlite")
    with pytest.raises(DBError, match="holds run 'r1'"):
        db.open("r2")


def test_claims_new_append_overwrite(tmp_path):
    core = StoreCore(db=VerdictDB(tmp_path))
    assert core.claim("r1", "A", "new", "c1")["granted"]
    assert core.claim("r1", "A", "new", "c1")["granted"]  # the same claim again: a retry
    feed(core, run_messages("r1", "A", n_frames=4))
    refused = core.claim("r1", "A", "new", "c2")
    assert (
        not refused["granted"]
        and "already holds 1 log" in refused["reason"]
        and "--overwrite" in refused["reason"]
    )
    assert not core.claim("r1", "B", "new", "c3")["granted"]  # another log, but mode new
    rep = core.claim("r1", "A", "append", "c4")
    assert not rep["granted"] and "already part of run" in rep["reason"]
    assert core.claim("r1", "B", "append", "c5")["granted"]
    feed(core, run_messages("r1", "B", n_frames=3))
    sm = json.loads(core.answer("nabrt/r1/verdicts/summary", ""))
    assert (
        sm["logs"] == ["A", "B"]
        and sm["steps"] == 2 * (4 + 3)
        and sm["verified"] == 14
        and sm["missing"] == 0
    )
    assert sm["duplicates"] == 0

    # overwrite drops both logs: the run holds only the new one, counted from zero
    assert core.claim("r1", "A", "overwrite", "c6")["granted"]
    assert json.loads(core.answer("nabrt/r1/verdicts/summary", ""))["verified"] == 0
    feed(core, run_messages("r1", "A", n_frames=2))
    core.close()
    again = StoreCore(db=VerdictDB(tmp_path))
    sm = json.loads(again.answer("nabrt/r1/verdicts/summary", ""))
    assert sm["logs"] == ["A"] and sm["verified"] == 4 and sm["duplicates"] == 0
    assert not again.claim("r1", "A", "new", "c7")["granted"]  # still refused after a restart
    assert again.claim("r1", "A", "new", "c6")["granted"]  # its own claim id is known from the file
    with pytest.raises(ValueError, match="claim mode"):
        again.claim("r1", "A", "merge", "c8")


def test_two_replicas_sharing_a_directory_grant_the_same_claim_and_write_one_row(tmp_path):
    a, b = StoreCore(db=VerdictDB(tmp_path)), StoreCore(db=VerdictDB(tmp_path))
    assert a.claim("r1", "A", "new", "c1")["granted"]
    assert b.claim("r1", "A", "new", "c1")["granted"]
    msgs = run_messages("r1", "A", n_frames=3)
    feed(a, msgs)
    a.flush()
    feed(b, msgs)
    b.flush()
    n = sqlite3.connect(tmp_path / "r1.sqlite").execute("SELECT count(*) FROM verdicts").fetchone()[0]
    assert n == 6
    assert not b.claim("r1", "A", "new", "c2")["granted"]


def test_runs_list_counts_runs_in_memory_and_on_disk(tmp_path):
    core = StoreCore(db=VerdictDB(tmp_path))
    feed(core, run_messages("r1", "A", n_frames=3))
    core.reject_untrusted(verdict("r1", "A", 1, 2, 0, worker="mallory"))
    core.reject_untrusted(verdict("nosuch", "A", 1, 2, 0))  # no run is created by a forgery
    core.close()
    fresh = StoreCore(db=VerdictDB(tmp_path))
    feed(fresh, run_messages("r2", "A", n_frames=2))
    runs = {r["run"]: r for r in fresh.runs_list()}
    assert sorted(runs) == ["r1", "r2"]
    assert runs["r1"]["verdicts"] == 6 and runs["r1"]["logs"] == ["A"] and runs["r1"]["ended"]
    assert runs["r1"]["rejected_untrusted"] == 1
    assert runs["r2"]["verdicts"] == 4 and runs["r2"]["verified"] == 4
    assert json.loads(fresh.answer("nabrt/r1/verdicts/summary", ""))["rejected_untrusted"] == 1


def test_memory_only_store_keeps_no_file(tmp_path):
    core = StoreCore()
    feed(core, run_messages("r1", "A", n_frames=2))
    assert [r["run"] for r in core.runs_list()] == ["r1"]
    assert not list(tmp_path.iterdir())


def test_trust_gate_live_and_grace():
    g = TrustGate(grace_s=5.0)
    assert not g.trusted("arbiter-0", now=0.0)
    g.update(frozenset({"arbiter-0"}), now=1.0)
    assert g.trusted("arbiter-0", now=2.0) and not g.trusted("arbiter-1", now=2.0)
    g.update(frozenset(), now=10.0)  # its token went
    assert g.trusted("arbiter-0", now=14.9)  # its last verdicts may still be on the way
    assert not g.trusted("arbiter-0", now=15.1)


def test_export_rows_and_csv(tmp_path):
    vs = [
        verdict("r1", "A", 1, 2, 1),
        verdict("r1", "A", 1, 2, 0, breach=True),
        verdict("r1", "A", 1, 2, 1, breach=True, worker="arbiter-1"),
    ]  # a repeat of seq 1: the last wins
    rows = export_rows("r1", vs)
    assert [(r["seq"], r["worker"]) for r in rows] == [(0, "arbiter-0"), (1, "arbiter-1")]
    assert rows[1]["full_breach"] is True and rows[1]["full_value"] == -1.0
    assert rows[0]["prediction_degraded"] is True and rows[0]["prediction_reason"] == "no prediction"
    path = write_export(rows, tmp_path / "r1.csv")
    got = list(csv.DictReader(path.open()))
    assert len(got) == 2 and got[0]["negotiation_breach"] == "True" and got[1]["log"] == "A"
    with pytest.raises(ExportError, match=r"\.csv or \.parquet"):
        write_export(rows, tmp_path / "r1.json")


@pytest.mark.skipif(importlib.util.find_spec("pyarrow") is not None, reason="pyarrow is installed")
def test_parquet_without_pyarrow_says_so(tmp_path):
    with pytest.raises(ExportError, match="needs pyarrow"):
        write_export([], tmp_path / "r1.parquet")
    assert not (tmp_path / "r1.parquet").exists()


@pytest.mark.skipif(importlib.util.find_spec("pyarrow") is None, reason="pyarrow is not installed")
def test_parquet_export(tmp_path):
    import pyarrow.parquet as pq

    rows = export_rows("r1", [verdict("r1", "A", 1, 2, 0)])
    t = pq.read_table(write_export(rows, tmp_path / "r1.parquet"))
    assert t.num_rows == 1 and "full_value" in t.column_names


def test_claim_of_control_only_log_then_frames(tmp_path):
    core = StoreCore(db=VerdictDB(tmp_path))
    assert core.claim("r1", "A", "new", "c1")["granted"]
    core.on_control(control("r1", "A"))
    assert Path(tmp_path / "r1.sqlite").is_file()
