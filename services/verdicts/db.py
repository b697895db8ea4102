"""The verdict store's database: one SQLite file per run, in WAL mode, under ``verdicts.dir``.

Layout of ``<dir>/<run>.sqlite`` (schema version :data:`SCHEMA`, in ``meta``)::

    meta(k TEXT PRIMARY KEY, v TEXT)            run, schema, created_unix, rejected_untrusted, and
                                                writer:<worker> for each store worker writing it
    logs(log TEXT PRIMARY KEY, claim TEXT, mode TEXT, pairs TEXT, ended INTEGER, n_frames INTEGER,
         last_seq INTEGER, claimed_unix REAL)   one row per log of the run; pairs as JSON [[e, o], ...]
    frames(log TEXT, seq INTEGER, tracks TEXT)  the track ids of a frame (what makes steps expected,
                                                when the store takes whole frames)
    steps(log TEXT, seq INTEGER, shard INTEGER, pairs TEXT)
                                                a shard's present pairs at a frame (its PlanBatch's
                                                ``pairs``, JSON [[e, o], ...]): the sharded store's input
    verdicts(id INTEGER PRIMARY KEY, log, ego, other, seq, worker, digest BLOB UNIQUE, wire BLOB,
             received_unix REAL)                every accepted Verdict, in arrival order, as its wire bytes

A verdict row is the message's own msgpack wire bytes (decoded with ``Verdict.from_wire``, which
validates; nothing is unpickled). ``digest`` (blake2b of the wire bytes) makes the same message
written by two store replicas sharing the directory one row. Writes are batched: a
:class:`RunDB` keeps them in memory and writes them in ONE short transaction (``BEGIN IMMEDIATE``
... ``COMMIT``) when :meth:`RunDB.flush` is called (the service calls it at most every
``verdicts.commit_ms``, off its lock), so a kill -9 loses at most the last unwritten batch, and the
file's write lock is held only while a batch is written (milliseconds), never between batches: the
store workers sharing the file take turns at it instead of waiting seconds for each other's
open transaction (the 30-minute soak of 2026-12-17 failed on "database is locked" waits). A batch
that cannot be written (the busy timeout passed) stays queued and is written by the next flush.
Reads (:meth:`RunDB.load_into` and friends) write the queued batch first, so they see this
worker's own writes. A :class:`RunDB` is thread-safe (its own locks).

Everything the summary needs is here, so a new store process recomputes each run's summary,
pairs, history and missing steps from its file (:meth:`RunDB.load_into`), and a store worker that
takes over shards reads those shards back (``load_into(..., shards=...)``). Store workers of one
stack share the directory, so a run's file holds every shard. The ``steps`` table was added to
schema 1 in place (``CREATE TABLE IF NOT EXISTS``): older files gain it when opened.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import logging
import os
import sqlite3
import threading
import time
from collections.abc import Collection, Iterable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

from nabrt.common import keys

if TYPE_CHECKING:
    from nabrt.common.messages import Verdict

_log = logging.getLogger("nabrt.verdicts")

__all__ = ["SCHEMA", "SUFFIX", "DBError", "LogRow", "RunDB", "VerdictDB"]

SCHEMA = 1
SUFFIX = ".sqlite"

_DDL = (
    "CREATE TABLE IF NOT EXISTS meta(k TEXT PRIMARY KEY, v TEXT NOT NULL)",
    "CREATE TABLE IF NOT EXISTS logs(log TEXT PRIMARY KEY, claim TEXT NOT NULL DEFAULT '', "
    "mode TEXT NOT NULL DEFAULT '', pairs TEXT, ended INTEGER NOT NULL DEFAULT 0, "
    "n_frames INTEGER NOT NULL DEFAULT 0, last_seq INTEGER NOT NULL DEFAULT -1, claimed_unix REAL)",
    "CREATE TABLE IF NOT EXISTS frames(log TEXT NOT NULL, seq INTEGER NOT NULL, tracks TEXT NOT NULL, "
    "PRIMARY KEY(log, seq)) WITHOUT ROWID",
    "CREATE TABLE IF NOT EXISTS steps(log TEXT NOT NULL, seq INTEGER NOT NULL, shard INTEGER NOT NULL, "
    "pairs TEXT NOT NULL, PRIMARY KEY(log, seq, shard)) WITHOUT ROWID",
    "CREATE TABLE IF NOT EXISTS verdicts(id INTEGER PRIMARY KEY, log TEXT NOT NULL, ego INTEGER NOT NULL, "
    "other INTEGER NOT NULL, seq INTEGER NOT NULL, worker TEXT NOT NULL, digest BLOB NOT NULL UNIQUE, "
    "wire BLOB NOT NULL, received_unix REAL NOT NULL)",
)


class DBError(RuntimeError):
    """A run's database cannot be opened or read (not SQLite, another schema, another run)."""


@dataclass(frozen=True)
class LogRow:
    """One log of a run as the database holds it."""

    log: str
    claim: str
    mode: str
    pairs: tuple[tuple[int, int], ...] | None  # None: no start marker seen yet (only claimed)
    ended: bool
    n_frames: int
    last_seq: int


class RunDB:
    """One run's SQLite file. Thread-safe: writes are queued (a short lock), :meth:`flush` writes the
    queue in one short transaction under the connection's lock, reads write the queue first."""

    #: seconds a write waits for the other store worker's transaction (each holds it milliseconds)
    BUSY_TIMEOUT_S = 10.0

    def __init__(self, path: Path, run: str, writer: str = "") -> None:
        self.path = Path(path)
        self.run = run
        self._ops: list[tuple[str, tuple[Any, ...]]] = []  # queued writes: (kind, args)
        self._since = 0.0
        self._ops_lock = threading.Lock()
        self._io = threading.RLock()  # the connection
        self._closed = False
        try:
            # autocommit mode: every transaction is an explicit, short BEGIN IMMEDIATE ... COMMIT
            self.conn = sqlite3.connect(
                str(self.path), timeout=self.BUSY_TIMEOUT_S, check_same_thread=False, isolation_level=None
            )
            self._setup_schema()
            with self._txn():
                self.conn.execute("INSERT OR IGNORE INTO meta VALUES ('schema', ?)", (str(SCHEMA),))
                self.conn.execute("INSERT OR IGNORE INTO meta VALUES ('run', ?)", (run,))
                self.conn.execute(
                    "INSERT OR IGNORE INTO meta VALUES ('created_unix', ?)", (repr(time.time()),)
                )
                self.conn.execute("INSERT OR IGNORE INTO meta VALUES ('rejected_untrusted', '0')")
                if writer:  # which store workers write this file (a takeover asks: was the departed one?)
                    self.conn.execute(
                        "INSERT OR IGNORE INTO meta VALUES (?, ?)", (f"writer:{writer}", repr(time.time()))
                    )
            meta = dict(self.conn.execute("SELECT k, v FROM meta").fetchall())
        except sqlite3.DatabaseError as exc:
            with contextlib.suppress(Exception):
                self.conn.close()
            raise DBError(f"{self.path}: not a verdict database ({exc})") from None
        if meta.get("schema") != str(SCHEMA):
            self.conn.close()
            raise DBError(f"{self.path}: schema {meta.get('schema')!r}, this store reads {SCHEMA}")
        if meta.get("run") != run:
            self.conn.close()
            raise DBError(f"{self.path}: holds run {meta.get('run')!r}, not {run!r}")

    def _setup_schema(self) -> None:
        """WAL mode and the tables. Two store workers creating one run's file at once (both answer a
        replay's claim) can meet SQLITE_BUSY here WITHOUT the busy handler (changing the journal mode,
        or the other one's first write): retried for ``BUSY_TIMEOUT_S`` (seen in the soak of
        2026-12-18: a claim failed with "database is locked")."""
        deadline = time.monotonic() + self.BUSY_TIMEOUT_S
        delay = 0.005
        while True:
            try:
                self.conn.execute("PRAGMA journal_mode=WAL")
                self.conn.execute("PRAGMA synchronous=NORMAL")
                for stmt in _DDL:
                    self.conn.execute(stmt)
                return
            except sqlite3.OperationalError as exc:
                if "locked" not in str(exc) and "busy" not in str(exc):
                    raise
                if time.monotonic() + delay > deadline:
                    raise
                time.sleep(delay)
                delay = min(0.1, delay * 2)

    @contextlib.contextmanager
    def _txn(self) -> Iterator[None]:
        """One short write transaction (the caller holds ``_io``, or is ``__init__``)."""
        self.conn.execute("BEGIN IMMEDIATE")
        try:
            yield
        except BaseException:
            with contextlib.suppress(Exception):
                self.conn.execute("ROLLBACK")
            raise
        self.conn.execute("COMMIT")

    # -- writes (queued; written by flush) -------------------------------------------------------
    def _queue(self, kind: str, args: tuple[Any, ...]) -> None:
        with self._ops_lock:
            if not self._ops:
                self._since = time.monotonic()
            self._ops.append((kind, args))

    def control(
        self,
        log: str,
        kind: str,
        pairs: Sequence[tuple[int, int]] | None,
        n_frames: int = 0,
        last_seq: int = -1,
    ) -> None:
        pj = None if pairs is None else json.dumps([[int(e), int(o)] for e, o in pairs])
        self._queue("control", (log, kind, pj, int(n_frames), int(last_seq)))

    def frame(self, log: str, seq: int, track_ids: Iterable[int]) -> None:
        self._queue("frame", (log, int(seq), ",".join(str(int(t)) for t in track_ids)))

    def steps(self, log: str, seq: int, shard: int, pairs: Iterable[tuple[int, int]]) -> None:
        """A shard's present pairs at ``seq``; a resend adds its pairs to the stored ones."""
        ps = sorted({(int(e), int(o)) for e, o in pairs})
        self._queue("steps", (log, int(seq), int(shard), ps))

    def verdict(self, v: Verdict, wire: bytes) -> None:
        digest = hashlib.blake2b(wire, digest_size=16).digest()
        self._queue(
            "verdict", (v.log, int(v.ego), int(v.other), int(v.seq), v.worker, digest, wire, time.time())
        )

    def rejected(self, n: int = 1) -> None:
        self._queue("rejected", (int(n),))

    def _write(self, kind: str, args: tuple[Any, ...]) -> None:
        c = self.conn
        if kind == "verdict":
            c.execute(
                "INSERT OR IGNORE INTO verdicts(log, ego, other, seq, worker, digest, wire, received_unix) "
                "VALUES (?, ?, ?, ?, ?, ?, ?, ?)",
                args,
            )
        elif kind == "steps":
            log, seq, shard, ps = args
            key = (log, seq, shard)
            cur = c.execute(
                "INSERT OR IGNORE INTO steps VALUES (?, ?, ?, ?)", (*key, json.dumps([[e, o] for e, o in ps]))
            )
            if cur.rowcount == 0:  # a resend (or the other worker's copy): merge with what is stored
                row = c.execute(
                    "SELECT pairs FROM steps WHERE log = ? AND seq = ? AND shard = ?", key
                ).fetchone()
                old = {(int(e), int(o)) for e, o in json.loads(row[0])} if row is not None else set()
                if not old.issuperset(ps):
                    merged = sorted(old.union(ps))
                    c.execute(
                        "UPDATE steps SET pairs = ? WHERE log = ? AND seq = ? AND shard = ?",
                        (json.dumps([[e, o] for e, o in merged]), *key),
                    )
        elif kind == "frame":
            c.execute("INSERT OR IGNORE INTO frames VALUES (?, ?, ?)", args)
        elif kind == "control":
            log, ck, pj, n_frames, last_seq = args
            c.execute("INSERT OR IGNORE INTO logs(log) VALUES (?)", (log,))
            if pj is not None:
                c.execute("UPDATE logs SET pairs = ? WHERE log = ?", (pj, log))
            if ck == "end":
                c.execute(
                    "UPDATE logs SET ended = 1, n_frames = ?, last_seq = ? WHERE log = ?",
                    (n_frames, last_seq, log),
                )
        elif kind == "rejected":
            c.execute(
                "UPDATE meta SET v = CAST(CAST(v AS INTEGER) + ? AS TEXT) WHERE k = 'rejected_untrusted'",
                args,
            )
        else:  # pragma: no cover - every kind queued is handled above
            raise AssertionError(kind)

    def claim(self, log: str, claim_id: str, mode: str) -> None:
        """Record that ``log`` is claimed by ``claim_id`` (committed at once: a claim is answered after it)."""
        with self._io:
            self._check_open()
            with self._txn():
                self.conn.execute("INSERT OR IGNORE INTO logs(log) VALUES (?)", (log,))
                self.conn.execute(
                    "UPDATE logs SET claim = ?, mode = ?, claimed_unix = ? WHERE log = ?",
                    (claim_id, mode, time.time(), log),
                )

    def clear(self) -> None:
        """Drop every log, frame and verdict of the run (``--overwrite``), queued writes included,
        committed at once."""
        with self._io:
            self._check_open()
            with self._ops_lock:
                self._ops = []
            with self._txn():
                for table in ("logs", "frames", "steps", "verdicts"):
                    self.conn.execute(f"DELETE FROM {table}")
                self.conn.execute("UPDATE meta SET v = '0' WHERE k = 'rejected_untrusted'")

    @property
    def pending(self) -> int:
        """Writes not written yet."""
        return len(self._ops)

    def pending_age_s(self) -> float:
        return time.monotonic() - self._since if self._ops else 0.0

    def _check_open(self) -> None:
        if self._closed:
            raise DBError(f"{self.path}: closed")

    def flush(self) -> int:
        """Write what was queued since the last flush in one transaction; returns how many writes
        that was. On an error (e.g. the busy timeout passed) the batch stays queued, in order, and
        the error is raised as a DBError."""
        with self._io:
            with self._ops_lock:
                ops, self._ops = self._ops, []
                since = self._since
            if not ops:
                return 0
            try:
                self._check_open()
                with self._txn():
                    for kind, args in ops:
                        self._write(kind, args)
            except (sqlite3.Error, DBError) as exc:
                with self._ops_lock:  # keep them, before what was queued meanwhile
                    self._ops[:0] = ops
                    self._since = since
                raise DBError(f"{self.path}: {len(ops)} writes not committed yet ({exc})") from None
            return len(ops)

    def close(self) -> None:
        """Write what is queued, then close (queued writes that cannot be written are logged and lost:
        :meth:`flush` first when that matters)."""
        with self._io:
            if self._closed:
                return
            try:
                self.flush()
            except DBError as exc:
                _log.error("closing %s: %s", self.path, exc)
            self._closed = True
            with contextlib.suppress(Exception):
                self.conn.close()

    # -- reads ----------------------------------------------------------------------------------
    def _read(self) -> None:
        """Before a read: write the queued batch (a read sees this worker's own writes)."""
        self._check_open()
        self.flush()

    def logs(self) -> list[LogRow]:
        with self._io:
            self._read()
            return self._logs()

    def _logs(self) -> list[LogRow]:
        out = []
        for log, claim, mode, pairs, ended, n_frames, last_seq in self.conn.execute(
            "SELECT log, claim, mode, pairs, ended, n_frames, last_seq FROM logs ORDER BY log"
        ):
            pl = None if pairs is None else tuple((int(e), int(o)) for e, o in json.loads(pairs))
            out.append(LogRow(log, claim, mode, pl, bool(ended), int(n_frames), int(last_seq)))
        return out

    def counts(self) -> dict[str, int]:
        """Rows of the run: ``logs``, ``frames``, ``verdicts``, ``rejected_untrusted``."""
        with self._io:
            self._read()
            c = self.conn
            meta = dict(c.execute("SELECT k, v FROM meta").fetchall())
            return {
                "logs": int(c.execute("SELECT count(*) FROM logs").fetchone()[0]),
                "frames": int(c.execute("SELECT count(*) FROM frames").fetchone()[0]),
                "verdicts": int(c.execute("SELECT count(*) FROM verdicts").fetchone()[0]),
                "rejected_untrusted": int(meta.get("rejected_untrusted", "0") or 0),
            }

    def writers(self) -> frozenset[str]:
        """The store workers that opened this file to write (``meta`` rows ``writer:<worker>``)."""
        with self._io:
            self._check_open()
            rows = self.conn.execute("SELECT k FROM meta WHERE k LIKE 'writer:%'").fetchall()
        return frozenset(k[len("writer:") :] for (k,) in rows)

    def rejected_untrusted(self) -> int:
        with self._io:
            self._read()
            row = self.conn.execute("SELECT v FROM meta WHERE k = 'rejected_untrusted'").fetchone()
        return int(row[0]) if row else 0

    def load_into(self, rs: Any, shards: Collection[int] | None = None) -> int:
        """Replay the file into a ``services.verdicts.store.ShardedRun`` (markers, frames and steps, then verdicts in arrival
        order, then end markers); with ``shards``, only those shards' steps and verdicts (the markers
        are already in ``rs``: a takeover). Returns the number of verdicts read. A row that does not
        decode is a DBError."""
        with self._io:
            self._read()
            return self._load_into(rs, shards)

    def _load_into(self, rs: Any, shards: Collection[int] | None) -> int:
        from nabrt.common.messages import MessageError, Verdict

        rows = self._logs()
        if shards is None:
            for r in rows:
                rs.add_log(r.log)
                if r.pairs is not None:
                    rs.on_control(r.log, "start", r.pairs)
                if r.claim:
                    rs.claims[r.log] = r.claim
        for log, seq, tracks in self.conn.execute("SELECT log, seq, tracks FROM frames ORDER BY log, seq"):
            rs.on_frame(log, int(seq), (int(t) for t in tracks.split(",") if t), shards)
        for log, seq, shard, pairs in self.conn.execute(
            "SELECT log, seq, shard, pairs FROM steps ORDER BY log, seq, shard"
        ):
            if shards is None or int(shard) in shards:
                try:
                    rs.on_steps(log, int(seq), int(shard), [(int(e), int(o)) for e, o in json.loads(pairs)])
                except (ValueError, TypeError) as exc:
                    raise DBError(f"{self.path}: a stored step row does not read ({exc})") from None
        n = 0
        for log, ego, wire in self.conn.execute("SELECT log, ego, wire FROM verdicts ORDER BY id"):
            if shards is not None and rs.shard_of(log, int(ego)) not in shards:
                continue
            try:
                v = Verdict.from_wire(bytes(wire))
            except MessageError as exc:
                raise DBError(f"{self.path}: a stored verdict does not decode ({exc})") from None
            if not isinstance(v, Verdict):
                raise DBError(f"{self.path}: a stored row is a {type(v).__name__}, not a Verdict")
            rs.on_verdict(v)
            n += 1
        if shards is None:
            for r in rows:
                if r.ended:
                    rs.on_control(r.log, "end", (), r.n_frames, r.last_seq)
            row = self.conn.execute("SELECT v FROM meta WHERE k = 'rejected_untrusted'").fetchone()
            rs.rejected_untrusted_unsharded = int(row[0]) if row else 0
        return n

    def verdict_wires(self) -> Iterable[bytes]:
        """Every stored verdict's wire bytes, in arrival order."""
        with self._io:
            self._read()
            rows = self.conn.execute("SELECT wire FROM verdicts ORDER BY id").fetchall()
        for (wire,) in rows:
            yield bytes(wire)


class VerdictDB:
    """The directory of run files."""

    def __init__(self, root: str | os.PathLike[str], writer: str = "") -> None:
        self.root = Path(root).expanduser()
        self.writer = writer
        try:
            self.root.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise DBError(f"cannot create the verdict directory {self.root}: {exc}") from None

    def path_of(self, run: str) -> Path:
        return self.root / f"{keys.check_part(run, 'run')}{SUFFIX}"

    def exists(self, run: str) -> bool:
        return self.path_of(run).is_file()

    def open(self, run: str) -> RunDB:
        """The run's file, created if missing."""
        return RunDB(self.path_of(run), run, self.writer)

    def runs(self) -> list[str]:
        """Run ids with a file here, sorted."""
        out = []
        for p in sorted(self.root.glob(f"*{SUFFIX}")):
            run = p.name[: -len(SUFFIX)]
            try:
                keys.check_part(run, "run")
            except keys.KeyPartError:
                continue
            out.append(run)
        return out
