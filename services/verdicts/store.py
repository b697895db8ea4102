"""The verdict store's runs: :class:`VerdictStore` keeps a :class:`ShardedRun` per run id, at most
``max_runs`` in memory.

A :class:`ShardedRun` keeps one :class:`~common.run_store.RunStore` per routing shard (the shard of a
pair is its ego's, ``keys.ego_shard``; the bookkeeping and summary live in ``common/run_store.py``)
beside a run-level one (``meta``: the control markers, pair lists and claims, which reach every store
worker). A sharded store worker receives only its shards' plan and verdict batches, so it answers for
those shards; :meth:`ShardedRun.summary` and friends add up the shards asked for, so a worker holding
every shard answers exactly what one unsharded store did.

With a database (:class:`services.verdicts.db.VerdictDB`) every input is also written to the run's
file, a run that is not in memory (evicted, or held by an earlier store process) is read back from
its file when asked for, and nothing is forgotten: a run that has ended leaves memory
(:meth:`VerdictStore.evict`, the service's linger after its last input) and is read back if asked
for again; without one, the oldest run beyond ``max_runs`` is forgotten. The queryable around it is ``services/verdicts/service.py``.
"""

from __future__ import annotations

import logging
import time
from collections import OrderedDict
from collections.abc import Collection, Iterable, Sequence
from typing import TYPE_CHECKING, Any

import numpy as np

from nabrt.common import keys
from nabrt.common.identity import MONITORS, pair_steps_of_frame
from nabrt.common.run_store import RunStore
from nabrt.services.verdicts.db import DBError, RunDB, VerdictDB

if TYPE_CHECKING:
    from nabrt.common.messages import Verdict

__all__ = ["LAT_BINS_PER_DECADE", "RunStore", "ShardedRun", "VerdictStore", "hist_percentile"]

_log = logging.getLogger("nabrt.verdicts")

#: latency histograms (merged across store workers): log-spaced bins from 1 µs, this many a decade
LAT_BINS_PER_DECADE = 40
_LAT_LO_MS = 1e-3


def _lat_bin(ms: np.ndarray) -> np.ndarray:
    x = np.maximum(np.asarray(ms, dtype=np.float64), _LAT_LO_MS)
    return np.floor(np.log10(x / _LAT_LO_MS) * LAT_BINS_PER_DECADE).astype(np.int64)


def hist_percentile(hist: dict[int, int], q: float) -> float:
    """The ``q``-th percentile (0-100) of a latency histogram ``{bin: count}`` (the bin's geometric
    middle; within 3% of the exact value at 40 bins a decade)."""
    n = sum(hist.values())
    if n <= 0:
        return float("nan")
    rank = q / 100.0 * (n - 1)
    acc = 0
    for b in sorted(hist):
        acc += hist[b]
        if acc > rank:
            return float(_LAT_LO_MS * 10 ** ((b + 0.5) / LAT_BINS_PER_DECADE))
    b = max(hist)
    return float(_LAT_LO_MS * 10 ** ((b + 0.5) / LAT_BINS_PER_DECADE))


class ShardedRun:
    """One run in a store worker: a RunStore per shard it has data for, and the run-level markers."""

    def __init__(self, run: str, n_shards: int, max_history: int = 100_000) -> None:
        self.run = run
        self.n_shards = int(n_shards)
        self.max_history = max_history
        self.meta = RunStore(run, max_history)  # markers, pair lists, claims; no steps, no verdicts
        self.shards: dict[int, RunStore] = {}
        self.rejected_untrusted_unsharded = 0  # untrusted verdicts whose shard cannot be told
        self.taken_over: set[int] = set()  # shards gained (and read back) while a log of the run was open
        self.lost: set[int] = set()  # taken over, but the run file held nothing of them (another dir)
        self.read_back = False  # made from its file (VerdictStore.run): read again once others committed
        self._shard_pairs: dict[str, dict[int, tuple[tuple[int, int], ...]]] = {}  # log -> shard -> pairs
        self._pending_frames: dict[str, dict[int, tuple[int, ...]]] = {}  # frames before the pair list
        self._frames: dict[str, set[int]] = {}  # seqs seen per log (frames or plan batches)
        self._ego_shard: dict[tuple[str, int], int] = {}  # keys.ego_shard, computed once per track
        self.touched = time.monotonic()  # the last input (the store's eviction linger counts from it)

    # -- the run level --------------------------------------------------------------------------
    @property
    def logs(self) -> dict[str, Any]:
        return self.meta.logs

    @property
    def claims(self) -> dict[str, str]:
        return self.meta.claims

    def add_log(self, log: str) -> None:
        self.meta.add_log(log)

    def shard_of(self, log: str, ego: int) -> int:
        k = (log, ego)
        s = self._ego_shard.get(k)
        if s is None:
            s = keys.ego_shard(log, int(ego), self.n_shards)
            if len(self._ego_shard) < 1_000_000:
                self._ego_shard[k] = s
        return s

    def _pairs_of(self, log: str, shard: int) -> tuple[tuple[int, int], ...]:
        return self._shard_pairs.get(log, {}).get(shard, ())

    def pair_shards(self) -> list[int]:
        """The shards with at least one pair of the run (the shards a complete answer covers)."""
        return sorted({s for by in self._shard_pairs.values() for s, ps in by.items() if ps})

    def shard(self, shard: int) -> RunStore:
        """The shard's RunStore, made on first use with the run's markers so far."""
        rs = self.shards.get(shard)
        if rs is None:
            rs = self.shards[shard] = RunStore(self.run, self.max_history)
            for log, st in self.meta.logs.items():
                rs.add_log(log)
                if log in self._shard_pairs:
                    rs.on_control(log, "start", self._pairs_of(log, shard))
                if st.ended:
                    rs.on_control(log, "end", (), st.n_frames, st.last_seq)
        return rs

    def on_control(
        self, log: str, kind: str, pairs: Sequence[tuple[int, int]], n_frames: int = 0, last_seq: int = -1
    ) -> None:
        self.meta.on_control(log, kind, pairs, n_frames, last_seq)
        if kind == "start" or pairs:
            by: dict[int, list[tuple[int, int]]] = {}
            for e, o in self.meta.logs[log].pairs:
                by.setdefault(self.shard_of(log, e), []).append((e, o))
            self._shard_pairs[log] = {s: tuple(ps) for s, ps in by.items()}
        for s, rs in self.shards.items():
            shard_pairs = self._pairs_of(log, s) if (kind == "start" or pairs) else ()
            rs.on_control(log, kind, shard_pairs, n_frames, last_seq)
        pending = self._pending_frames.pop(log, None) if log in self._shard_pairs else None
        for seq, ids in sorted((pending or {}).items()):
            self._frame_steps(log, seq, ids)

    # -- inputs ---------------------------------------------------------------------------------
    def on_steps(self, log: str, seq: int, shard: int, pairs: Iterable[tuple[int, int]]) -> int:
        """A shard's present pairs at ``seq`` (its PlanBatch's ``pairs``): they become expected."""
        ps = [(int(e), int(o)) for e, o in pairs]
        for e, _o in ps:
            if self.shard_of(log, e) != shard:
                raise ValueError(f"log {log!r} seq {seq}: ego {e} is not in shard {shard}")
        self._frames.setdefault(log, set()).add(int(seq))
        self.meta.add_log(log)
        return self.shard(shard).on_steps(log, seq, ps)

    def on_frame(
        self, log: str, seq: int, track_ids: Iterable[int], shards: Collection[int] | None = None
    ) -> int:
        """A whole frame (the fallback input while plan batches carry no pairs): its present pairs of
        ``shards`` (None: every shard) become expected."""
        ids = tuple(int(t) for t in track_ids)
        self._frames.setdefault(log, set()).add(int(seq))
        self.meta.add_log(log)
        if log not in self._shard_pairs:
            self._pending_frames.setdefault(log, {})[int(seq)] = ids
            return 0
        return self._frame_steps(log, int(seq), ids, shards)

    def _frame_steps(
        self, log: str, seq: int, ids: tuple[int, ...], shards: Collection[int] | None = None
    ) -> int:
        by: dict[int, list[tuple[int, int]]] = {}
        for e, o in pair_steps_of_frame(ids, self.meta.logs[log].pairs):
            by.setdefault(self.shard_of(log, e), []).append((e, o))
        n = 0
        for s, ps in by.items():
            if shards is None or s in shards:
                n += self.shard(s).on_steps(log, seq, ps)
        return n

    def knows_pair(self, log: str, ego: int, other: int) -> bool:
        return self.meta.knows_pair(log, ego, other)

    def on_verdict(self, verdict: Verdict) -> bool:
        return self.shard(self.shard_of(verdict.log, verdict.ego)).on_verdict(verdict)

    def reject_untrusted(self, log: str, ego: int) -> None:
        try:
            self.shard(self.shard_of(log, ego)).rejected_untrusted += 1
        except (ValueError, TypeError, keys.KeyPartError):
            self.rejected_untrusted_unsharded += 1

    def drop_shards(self, shards: Iterable[int]) -> None:
        """Forget what memory holds of ``shards`` (before reading them back from the file)."""
        for s in shards:
            self.shards.pop(s, None)

    def open_logs(self) -> bool:
        """Whether a log of the run started and has not ended."""
        return any(not st.ended for st in self.meta.logs.values())

    def ended(self) -> bool:
        """Whether the run has logs and every one of them has ended."""
        return bool(self.meta.logs) and not self.open_logs()

    # -- queries (over the shards asked for; None = every shard held) ---------------------------
    def _sel(self, shards: Collection[int] | None) -> list[RunStore]:
        if shards is None:
            return list(self.shards.values())
        return [self.shards[s] for s in sorted(shards) if s in self.shards]

    def n_verified(self, shards: Collection[int] | None = None) -> int:
        return sum(st.n_verified for rs in self._sel(shards) for st in rs.logs.values())

    def stored_verdicts(self, shards: Collection[int] | None = None) -> int:
        return self.n_verified(shards) + sum(rs.duplicates for rs in self._sel(shards))

    def frames_seen(self) -> int:
        return sum(len(v) for v in self._frames.values())

    def missing_count(self, shards: Collection[int] | None = None) -> int:
        return sum(rs.missing_count() for rs in self._sel(shards))

    def missing(
        self, limit: int | None = None, shards: Collection[int] | None = None
    ) -> list[tuple[str, int, int, int]]:
        """(log, ego, other, seq) without a verdict: logs in arrival order, then by pair and seq (what
        one unsharded store listed); costs what is missing."""
        sel = self._sel(shards)
        out: list[tuple[str, int, int, int]] = []
        for log in self.meta.logs:
            miss: set[tuple[int, int, int]] = set()
            for rs in sel:
                st = rs.logs.get(log)
                if st is not None:
                    miss |= st.missing
            out.extend((log, e, o, s) for e, o, s in sorted(miss))
            if limit is not None and len(out) >= limit:
                return out[:limit]
        return out

    def latest(self, log: str, ego: int, other: int) -> Verdict | None:
        rs = self.shards.get(self.shard_of(log, ego))
        return None if rs is None else rs.latest.get((log, int(ego), int(other)))

    def history(self, log: str, ego: int, other: int) -> list[Verdict]:
        rs = self.shards.get(self.shard_of(log, ego))
        return [] if rs is None else rs.history(log, ego, other)

    def pairs(self) -> list[tuple[str, int, int]]:
        return self.meta.pairs()

    def counts(self, rs: RunStore) -> dict[str, Any]:
        """The additive figures of one shard's RunStore."""
        return {
            "steps": rs.expected_steps(),
            "verified": sum(st.n_verified for st in rs.logs.values()),
            "missing": rs.missing_count(),
            "degraded": rs.degraded_steps,
            "duplicates": rs.duplicates,
            "rejected_untrusted": rs.rejected_untrusted,
            "monitors": {m: dict(c) for m, c in rs.counts.items()},
        }

    def by_shard(self, shards: Collection[int]) -> dict[str, dict[str, Any]]:
        """``{shard: counts}`` of ``shards`` (a held shard with no input yet counts zeros)."""
        out = {}
        for s in sorted(shards):
            rs = self.shards.get(s)
            doc = self.counts(rs) if rs is not None else self.counts(RunStore(self.run))
            doc["taken_over"] = s in self.taken_over
            doc["lost"] = s in self.lost
            out[str(s)] = doc
        return out

    def latency_hist(self, shards: Collection[int] | None = None) -> dict[str, dict[str, Any]]:
        """Per stage: ``{"bins": {bin: count}, "max", "n"}`` of the shards' latencies."""
        out: dict[str, dict[str, Any]] = {}
        for stage, a in self._latencies(shards).items():
            b, c = np.unique(_lat_bin(a), return_counts=True)
            out[stage] = {
                "bins": {str(int(k)): int(v) for k, v in zip(b, c, strict=True)},
                "max": float(a.max()),
                "n": int(a.size),
            }
        return out

    def _latencies(self, shards: Collection[int] | None) -> dict[str, np.ndarray]:
        per: dict[str, list[Any]] = {}
        for rs in self._sel(shards):
            for stage, xs in rs.latencies.items():
                if xs:
                    per.setdefault(stage, []).append(np.fromiter(xs, dtype=np.float64, count=len(xs)))
        return {k: np.concatenate(v) for k, v in per.items()}

    def summary(self, shards: Collection[int] | None = None) -> dict[str, Any]:
        """RunStore.summary's document over ``shards`` (None: every shard in memory)."""
        sel = self._sel(shards)
        lat = {}
        for stage, a in self._latencies(shards).items():
            lat[stage] = {
                "p50": float(np.percentile(a, 50)),
                "p99": float(np.percentile(a, 99)),
                "max": float(a.max()),
                "n": int(a.size),
            }
        monitors = {m: {"verdicts": 0, "breaches": 0, "degraded": 0, "outside_grid": 0} for m in MONITORS}
        for rs in sel:
            for m, c in rs.counts.items():
                for k, v in c.items():
                    monitors[m][k] += v
        meta = self.meta
        return {
            "run": self.run,
            "logs": sorted(meta.logs),
            "pairs": sum(len(st.pairs) for st in meta.logs.values()),
            "steps": sum(rs.expected_steps() for rs in sel),
            "verified": sum(st.n_verified for rs in sel for st in rs.logs.values()),
            "missing": sum(rs.missing_count() for rs in sel),
            "ended": bool(meta.logs) and all(st.ended for st in meta.logs.values()),
            "degraded": sum(rs.degraded_steps for rs in sel),
            "duplicates": sum(rs.duplicates for rs in sel),
            "rejected_untrusted": sum(rs.rejected_untrusted for rs in sel)
            + self.rejected_untrusted_unsharded,
            "monitors": monitors,
            "latency_ms": lat,
        }


class VerdictStore:
    """Runs by id, at most ``max_runs`` in memory; written through to ``db`` when given."""

    def __init__(
        self, max_runs: int = 64, max_history: int = 100_000, db: VerdictDB | None = None, n_shards: int = 64
    ) -> None:
        self.max_runs = max_runs
        self.max_history = max_history
        self.db = db
        self.n_shards = int(n_shards)
        self.runs: OrderedDict[str, ShardedRun] = OrderedDict()
        self._files: dict[str, RunDB] = {}
        self.reloaded: list[str] = []  # the runs the last reload_shards read

    def _new(self, run: str) -> ShardedRun:
        return ShardedRun(run, self.n_shards, self.max_history)

    def run(self, run: str, create: bool = True) -> ShardedRun | None:
        """The run (read back from its file when it has one), created when ``create``; else None."""
        st = self.runs.get(run)
        if st is not None:
            self.runs.move_to_end(run)
            return st
        loaded = self.load(run)
        if loaded is not None:
            return self.install(run, *loaded)
        if not create:
            return None
        st = self._new(run)
        f = self.db.open(run) if self.db is not None else None
        return self.install(run, st, f)

    def load(self, run: str) -> tuple[ShardedRun, RunDB] | None:
        """A run read whole from its file, NOT installed (the caller needs no lock: the file has its
        own, so a slow read keeps nobody else out); None when it has no file. :meth:`install` it."""
        if self.db is None or not self.db.exists(run):
            return None
        f = self.db.open(run)
        st = self._new(run)
        try:
            n = f.load_into(st)
        except BaseException:
            f.close()
            raise
        _log.info("run %s: %d verdicts read back from %s", run, n, f.path)
        st.read_back = True
        return st, f

    def install(self, run: str, st: ShardedRun, f: RunDB | None) -> ShardedRun:
        """Put a run (and its open file) in memory; one installed meanwhile wins (``f`` is closed).
        The oldest runs beyond ``max_runs`` leave memory."""
        cur = self.runs.get(run)
        if cur is not None:
            if f is not None and self._files.get(run) is not f:
                f.close()
            self.runs.move_to_end(run)
            return cur
        self.runs[run] = st
        if f is not None:
            self._files[run] = f
        while len(self.runs) > self.max_runs:
            old, _ = self.runs.popitem(last=False)
            f_old = self._files.pop(old, None)
            if f_old is not None:
                f_old.close()
        return st

    def reload_shards(self, shards: frozenset[int], departed: frozenset[str] = frozenset()) -> int:
        """Read ``shards`` of the OPEN runs in memory back from the run files (a takeover: what the
        worker that held them committed, and what this one wrote); returns the verdicts read. A run
        that has ended is not read (the soak of 2026-12-17 read every run ever stored at each
        takeover): it leaves memory instead (:meth:`evict`), and is read whole from its file if asked
        for again. A shard gained while a log of the run is open is marked ``taken_over``, and
        ``lost`` when none of the ``departed`` workers wrote this run's file (their directory was
        another: what they held of the shard is gone). Without a database nothing can be read back.
        :attr:`reloaded` names the runs read."""
        self.reloaded = []
        if self.db is None or not shards:
            return 0
        n = 0
        for run, st in list(self.runs.items()):
            f = self._files.get(run)
            if f is None:
                continue
            if st.ended():
                if not self.evict(run):
                    n += self.refresh(run, shards)  # its queued writes could not be written: keep it
                    self.reloaded.append(run)
                continue
            mid_run = st.open_logs() and st.frames_seen() > 0
            shared = bool(departed & f.writers())
            n += self.refresh(run, shards)
            self.reloaded.append(run)
            if mid_run:
                pair_shards = set(st.pair_shards())
                for s in shards:
                    if s in pair_shards:
                        st.taken_over.add(s)
                        if not shared:
                            st.lost.add(s)
        return n

    def evict(self, run: str) -> bool:
        """Drop ``run`` from memory (it is in its file: with a database only), after writing what is
        queued for it; False (kept) when there is no database or the write failed."""
        if self.db is None or run not in self.runs:
            return False
        f = self._files.get(run)
        if f is not None:
            try:
                f.flush()
            except DBError as exc:
                _log.warning("run %s kept in memory: %s", run, exc)
                return False
        self.runs.pop(run, None)
        f = self._files.pop(run, None)
        if f is not None:
            f.close()
        return True

    def evictable(self, linger_s: float, now: float | None = None) -> list[str]:
        """Runs that have ended and had no input for ``linger_s`` (with a database only)."""
        if self.db is None:
            return []
        t = time.monotonic() if now is None else now
        return [r for r, st in self.runs.items() if st.ended() and t - st.touched >= linger_s]

    def refresh(self, run: str, shards: Iterable[int]) -> int:
        """Read ``shards`` of ``run`` again from its file (replacing what memory holds of them: this
        worker's own writes are in the file too: the read writes its queued ones first); returns the
        verdicts read."""
        f, st = self._files.get(run), self.runs.get(run)
        if f is None or st is None:
            return 0
        sel = frozenset(shards)
        st.drop_shards(sel)
        n = f.load_into(st, shards=sel)
        pair_shards = set(st.pair_shards())
        for s in sel:  # a held shard of the run's pairs answers even before its first input
            if s in pair_shards:
                st.shard(s)
        return n

    def file(self, run: str) -> RunDB | None:
        """The open database file of a run in memory (None without a database)."""
        return self._files.get(run)

    def reset(self, run: str) -> ShardedRun:
        """Drop everything of ``run`` (memory and file) and start it empty."""
        st = self._new(run)
        self.runs[run] = st
        self.runs.move_to_end(run)
        if self.db is not None:
            f = self._files.get(run)
            if f is None:
                f = self._files[run] = self.db.open(run)
            f.clear()
        return st

    def known_runs(self) -> list[str]:
        """Every run id in memory or with a file, sorted."""
        names = set(self.runs)
        if self.db is not None:
            names.update(self.db.runs())
        return sorted(names)

    def pending_writes(self) -> tuple[int, float]:
        """(writes not committed, age in s of the oldest of them) over every open file."""
        n, age = 0, 0.0
        for f in self._files.values():
            n += f.pending
            age = max(age, f.pending_age_s())
        return n, age

    def flush(self) -> int:
        """Commit every open file; returns the number of writes committed."""
        return sum(f.flush() for f in list(self._files.values()))

    def open_files(self) -> list[RunDB]:
        """The open files (a snapshot: :meth:`RunDB.flush` may then run without the caller's lock)."""
        return list(self._files.values())

    def close(self) -> None:
        for f in self._files.values():
            f.close()
        self._files.clear()
