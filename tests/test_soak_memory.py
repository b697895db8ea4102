"""What keeps a long soak flat (issue 15, the 30-minute soak): finished runs leave the stateful
workers' memory (``services/run_linger.py``; the verdict store's eviction, lossless with a database),
a takeover reads back only the open runs, and the verdict store's two workers sharing one run file
never wait on each other's open transaction (each batch is one short transaction)."""

from __future__ import annotations

import json
import sqlite3
import threading
import time

import pytest
from verdicts_helpers import control, feed, frame, run_messages, verdict

from nabrt.services.run_linger import RunLinger
from nabrt.services.verdicts.db import DBError, RunDB, VerdictDB
from nabrt.services.verdicts.service import StoreCore


class Clock:
    def __init__(self) -> None:
        self.t = 1000.0

    def __call__(self) -> float:
        return self.t


def test_a_run_is_forgotten_only_once_every_log_ended_and_it_lingered():
    clk = Clock()
    lg = RunLinger(linger_s=20.0, idle_s=600.0, clock=clk)
    lg.control("r", "A", "start")
    lg.control("r", "B", "start")
    lg.touch("r")
    lg.control("r", "A", "end")
    clk.t += 30
    assert lg.due() == []  # B is still open
    lg.control("r", "B", "end")
    clk.t += 19
    assert lg.due() == []  # not lingered yet
    lg.touch("r")  # a resend after the end marker: the linger starts again
    clk.t += 19
    assert lg.due() == []
    clk.t += 2
    assert lg.due() == ["r"] and lg.ended("r")
    lg.control("r", "B", "start")  # the log starts again (appended, replayed anew): open
    clk.t += 100
    assert lg.due() == []
    lg.forget("r")
    assert lg.runs() == [] and lg.forgotten == 1


def test_a_run_whose_markers_never_came_is_forgotten_after_the_idle_limit():
    clk = Clock()
    lg = RunLinger(linger_s=20.0, idle_s=600.0, clock=clk)
    lg.touch("late")  # batches, no start marker seen
    clk.t += 599
    assert lg.due() == []
    clk.t += 2
    assert lg.due() == ["late"]


def _summary(core: StoreCore, run: str) -> dict:
    return json.loads(core.answer(f"nabrt/{run}/verdicts/summary", ""))


def test_an_ended_run_leaves_the_store_and_reads_back_the_same(tmp_path):
    core = StoreCore(db=VerdictDB(tmp_path))
    feed(core, run_messages("e1", "A", n_frames=4))
    feed(core, [control("e2", "B"), frame("e2", "B", 0)])  # e2 stays open
    before = _summary(core, "e1")
    assert before["ended"] and before["missing"] == 0
    now = time.monotonic()
    assert core.evict_due(now + core.evict_after_s - 1) == []  # not lingered yet
    assert core.evict_due(now + core.evict_after_s + 1) == ["e1"]  # an open run is never evicted
    assert set(core.store.runs) == {"e2"}
    assert _summary(core, "e1") == before  # read back whole from its file
    assert "e1" in core.store.runs
    hist = core.answer("nabrt/e1/verdicts/history/A/1/2", "")
    assert hist  # the history is back too


def test_a_run_being_queried_stays_in_memory(tmp_path):
    """A replay waiting for the store polls the run's summary: the run is not evicted (and read back
    whole) between polls; the linger counts from the last input or query."""
    core = StoreCore(db=VerdictDB(tmp_path))
    feed(core, run_messages("q1", "A", n_frames=3))
    core.evict_after_s = 0.3
    for _ in range(4):
        time.sleep(0.1)
        _summary(core, "q1")
        assert core.evict_due() == []
    time.sleep(0.35)
    assert core.evict_due() == ["q1"]


def test_an_evicted_run_takes_a_late_verdict_without_losing_any(tmp_path):
    core = StoreCore(db=VerdictDB(tmp_path))
    msgs = run_messages("e3", "A", n_frames=3)
    late = [x for x in msgs if type(x).__name__ == "Verdict"][-1]
    feed(core, [x for x in msgs if x is not late])
    assert _summary(core, "e3")["missing"] == 1
    assert core.evict_due(time.monotonic() + core.evict_after_s + 1) == ["e3"]
    core.on_verdict(late, late.to_wire())  # reads the run back first
    sm = _summary(core, "e3")
    assert sm["missing"] == 0 and sm["verified"] == sm["steps"]


def test_a_takeover_reads_back_the_open_runs_only(tmp_path):
    db = VerdictDB(tmp_path)
    core = StoreCore(db=db, n_shards=64)
    feed(core, run_messages("done", "A", n_frames=4))
    feed(core, [control("open", "B"), frame("open", "B", 0), verdict("open", "B", 1, 2, 0)])
    n = core.take_over(frozenset(range(64)), frozenset({"verdicts-1"}))
    assert core.store.reloaded == ["open"]
    assert n == 1  # the open run's one verdict, not the ended run's
    assert "done" not in core.store.runs  # it left memory; it is in its file
    assert _summary(core, "done")["ended"]


def test_two_writers_of_one_file_never_wait_for_each_others_queued_batch(tmp_path):
    """The soak's failure: both store workers wrote one <run>.sqlite and each kept its transaction
    open between commits, so the other waited on "database is locked" for seconds. Now a queued
    batch holds no lock: the other writer commits at once."""
    a = RunDB(tmp_path / "r.sqlite", "r", "verdicts-0")
    b = RunDB(tmp_path / "r.sqlite", "r", "verdicts-1")
    a.control("A", "start", [(1, 2)])
    a.verdict(verdict("r", "A", 1, 2, 0), verdict("r", "A", 1, 2, 0).to_wire())  # queued, not written
    b.verdict(verdict("r", "A", 1, 2, 1), verdict("r", "A", 1, 2, 1).to_wire())
    t0 = time.perf_counter()
    assert b.flush() == 1
    assert time.perf_counter() - t0 < 1.0
    assert a.pending == 2 and a.flush() == 2
    n = sqlite3.connect(tmp_path / "r.sqlite").execute("SELECT count(*) FROM verdicts").fetchone()[0]
    assert n == 2
    a.close()
    b.close()


def test_a_batch_that_cannot_be_written_stays_queued_in_order(tmp_path, monkeypatch):
    monkeypatch.setattr(RunDB, "BUSY_TIMEOUT_S", 0.2)
    a = RunDB(tmp_path / "r.sqlite", "r")
    other = sqlite3.connect(tmp_path / "r.sqlite", isolation_level=None)
    other.execute("BEGIN IMMEDIATE")  # another process holds the write lock
    for s in range(3):
        a.verdict(verdict("r", "A", 1, 2, s), verdict("r", "A", 1, 2, s).to_wire())
    with pytest.raises(DBError, match="3 writes not committed yet"):
        a.flush()
    assert a.pending == 3
    a.verdict(verdict("r", "A", 1, 2, 3), verdict("r", "A", 1, 2, 3).to_wire())
    other.execute("COMMIT")
    assert a.flush() == 4
    seqs = [
        r[0] for r in sqlite3.connect(tmp_path / "r.sqlite").execute("SELECT seq FROM verdicts ORDER BY id")
    ]
    assert seqs == [0, 1, 2, 3]  # the kept batch first, in arrival order
    a.close()


def test_the_store_lock_is_not_held_while_a_file_is_written(tmp_path, monkeypatch):
    """A flush waiting for the database must not keep inputs and queries out (they take the lock)."""
    monkeypatch.setattr(RunDB, "BUSY_TIMEOUT_S", 2.0)
    core = StoreCore(db=VerdictDB(tmp_path))
    feed(core, run_messages("w1", "A", n_frames=2))
    core.flush()
    other = sqlite3.connect(tmp_path / "w1.sqlite", isolation_level=None)
    other.execute("BEGIN IMMEDIATE")
    core.on_verdict(verdict("w1", "A", 2, 1, 1, total_ms=5.0))
    t = threading.Thread(target=core.flush_if_due, args=(0,))
    t.start()
    time.sleep(0.2)  # the flush is waiting for the other connection's lock
    t0 = time.perf_counter()
    assert _summary(core, "w1")["ended"]  # answered while the flush waits
    assert time.perf_counter() - t0 < 0.5
    other.execute("COMMIT")
    t.join(5)
    assert core.store.pending_writes()[0] == 0


_OPENER = """
import sys, time
from pathlib import Path
from nabrt.services.verdicts.db import RunDB
root, w, t0, n = Path(sys.argv[1]), sys.argv[2], float(sys.argv[3]), int(sys.argv[4])
while time.time() < t0:
    time.sleep(0.001)
for k in range(n):
    RunDB(root / f"c{k}.sqlite", f"c{k}", w).close()
print("ok")
"""


def test_store_workers_creating_one_run_file_at_once_all_open_it(tmp_path):
    """Both store workers answer a replay's claim, so both may create <run>.sqlite at the same moment
    (the soak of 2026-12-18: one claim failed with "database is locked" opening the file): separate
    processes (SQLite's locks are per process) creating the same files at once all open them."""
    import subprocess
    import sys

    n, workers = 30, 4
    t0 = time.time() + 3.0  # after every interpreter started
    procs = [
        subprocess.Popen(
            [sys.executable, "-c", _OPENER, str(tmp_path), f"verdicts-{w}", repr(t0), str(n)],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        for w in range(workers)
    ]
    outs = [p.communicate(timeout=120) for p in procs]
    assert [p.returncode for p in procs] == [0] * workers, [e[-800:] for _, e in outs]
    for k in range(n):
        f = RunDB(tmp_path / f"c{k}.sqlite", f"c{k}")
        assert f.writers() == {f"verdicts-{w}" for w in range(workers)}
        f.close()
