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
:class:`RunDB` commits when :meth:`RunDB.flush` is called (the service calls it at most every
``verdicts.commit_ms``), so a kill -9 loses at most the last uncommitted batch.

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
import os
import sqlite3
import time
from collections.abc import Collection, Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

from nabrt.common import keys

if TYPE_CHECKING:
    from nabrt.common.messages import Verdict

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
    """One run's SQLite file. Not thread-safe: the caller serialises (the store holds its lock)."""

    def __init__(self, path: Path, run: str, writer: str = "") -> None:
        self.path = Path(path)
        self.run = run
        self._dirty = 0
        self._since = 0.0
        try:
            self.conn = sqlite3.connect(
                str(self.path), timeout=10.0, check_same_thread=False, isolation_level="DEFERRED"
            )
            self.conn.execute("PRAGMA journal_mode=WAL")
            self.conn.execute("PRAGMA synchronous=NORMAL")
            for stmt in _DDL:
                self.conn.execute(stmt)
            with self.conn:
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

    # -- writes (committed by flush) ------------------------------------------------------------
    def _touch(self) -> None:
        if not self._dirty:
            self._since = time.monotonic()
        self._dirty += 1

    def control(
        self,
        log: str,
        kind: str,
        pairs: Sequence[tuple[int, int]] | None,
        n_frames: int = 0,
        last_seq: int = -1,
    ) -> None:
        self.conn.execute("INSERT OR IGNORE INTO logs(log) VALUES (?)", (log,))
        if pairs is not None:
            self.conn.execute(
                "UPDATE logs SET pairs = ? WHERE log = ?",
                (json.dumps([[int(e), int(o)] for e, o in pairs]), log),
            )
        if kind == "end":
            self.conn.execute(
                "UPDATE logs SET ended = 1, n_frames = ?, last_seq = ? WHERE log = ?",
                (int(n_frames), int(last_seq), log),
            )
        self._touch()

    def frame(self, log: str, seq: int, track_ids: Iterable[int]) -> None:
        self.conn.execute(
            "INSERT OR IGNORE INTO frames VALUES (?, ?, ?)",
            (log, int(seq), ",".join(str(int(t)) for t in track_ids)),
        )
        self._touch()

    def steps(self, log: str, seq: int, shard: int, pairs: Iterable[tuple[int, int]]) -> None:
        """A shard's present pairs at ``seq``; a resend adds its pairs to the stored ones."""
        ps = sorted({(int(e), int(o)) for e, o in pairs})
        key = (log, int(seq), int(shard))
        cur = self.conn.execute(
            "INSERT OR IGNORE INTO steps VALUES (?, ?, ?, ?)", (*key, json.dumps([[e, o] for e, o in ps]))
        )
        if cur.rowcount == 0:  # a resend: merge with what is stored
            row = self.conn.execute(
                "SELECT pairs FROM steps WHERE log = ? AND seq = ? AND shard = ?", key
            ).fetchone()
            old = {(int(e), int(o)) for e, o in json.loads(row[0])} if row is not None else set()
            if old.issuperset(ps):
                return
            merged = sorted(old.union(ps))
            self.conn.execute(
                "UPDATE steps SET pairs = ? WHERE log = ? AND seq = ? AND shard = ?",
                (json.dumps([[e, o] for e, o in merged]), *key),
            )
        self._touch()

    def verdict(self, v: Verdict, wire: bytes) -> None:
        digest = hashlib.blake2b(wire, digest_size=16).digest()
        self.conn.execute(
            "INSERT OR IGNORE INTO verdicts(log, ego, other, seq, worker, digest, wire, received_unix) "
            "VALUES (?, ?, ?, ?, ?, ?, ?, ?)",
            (v.log, int(v.ego), int(v.other), int(v.seq), v.worker, digest, wire, time.time()),
        )
        self._touch()

    def rejected(self, n: int = 1) -> None:
        self.conn.execute(
            "UPDATE meta SET v = CAST(CAST(v AS INTEGER) + ? AS TEXT) WHERE k = 'rejected_untrusted'",
            (int(n),),
        )
        self._touch()

    def claim(self, log: str, claim_id: str, mode: str) -> None:
        """Record that ``log`` is claimed by ``claim_id`` (committed at once: a claim is answered after it)."""
        with self.conn:
            self.conn.execute("INSERT OR IGNORE INTO logs(log) VALUES (?)", (log,))
            self.conn.execute(
                "UPDATE logs SET claim = ?, mode = ?, claimed_unix = ? WHERE log = ?",
                (claim_id, mode, time.time(), log),
            )
        self._dirty = 0

    def clear(self) -> None:
        """Drop every log, frame and verdict of the run (``--overwrite``), committed at once."""
        with self.conn:
            for table in ("logs", "frames", "steps", "verdicts"):
                self.conn.execute(f"DELETE FROM {table}")
            self.conn.execute("UPDATE meta SET v = '0' WHERE k = 'rejected_untrusted'")
        self._dirty = 0

    @property
    def pending(self) -> int:
        """Writes not committed yet."""
        return self._dirty

    def pending_age_s(self) -> float:
        return time.monotonic() - self._since if self._dirty else 0.0

    def flush(self) -> int:
        """Commit what was written since the last flush; returns how many writes that was."""
        n = self._dirty
        if n:
            self.conn.commit()
            self._dirty = 0
        return n

    def close(self) -> None:
        with contextlib.suppress(Exception):
            self.flush()
        with contextlib.suppress(Exception):
            self.conn.close()

    # -- reads ----------------------------------------------------------------------------------
    def logs(self) -> list[LogRow]:
        out = []
        for log, claim, mode, pairs, ended, n_frames, last_seq in self.conn.execute(
            "SELECT log, claim, mode, pairs, ended, n_frames, last_seq FROM logs ORDER BY log"
        ):
            pl = None if pairs is None else tuple((int(e), int(o)) for e, o in json.loads(pairs))
            out.append(LogRow(log, claim, mode, pl, bool(ended), int(n_frames), int(last_seq)))
        return out

    def counts(self) -> dict[str, int]:
        """Rows of the run: ``logs``, ``frames``, ``verdicts``, ``rejected_untrusted``."""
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
        rows = self.conn.execute("SELECT k FROM meta WHERE k LIKE 'writer:%'").fetchall()
        return frozenset(k[len("writer:") :] for (k,) in rows)

    def rejected_untrusted(self) -> int:
        row = self.conn.execute("SELECT v FROM meta WHERE k = 'rejected_untrusted'").fetchone()
        return int(row[0]) if row else 0

    def load_into(self, rs: Any, shards: Collection[int] | None = None) -> int:
        """Replay the file into a ``services.verdicts.store.ShardedRun`` (markers, frames and steps, then verdicts in arrival
        order, then end markers); with ``shards``, only those shards' steps and verdicts (the markers
        are already in ``rs``: a takeover). Returns the number of verdicts read. A row that does not
        decode is a DBError."""
        from nabrt.common.messages import MessageError, Verdict

        rows = self.logs()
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
            rs.rejected_untrusted_unsharded = self.rejected_untrusted()
        return n

    def verdict_wires(self) -> Iterable[bytes]:
        """Every stored verdict's wire bytes, in arrival order."""
        for (wire,) in self.conn.execute("SELECT wire FROM verdicts ORDER BY id"):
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
