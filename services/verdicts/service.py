"""``nabrt serve verdicts``: the verdict store, a queryable at ``nabrt/<run>/verdicts/**``.

Sharded like the other stages: a store worker takes every run's control markers, and only the plan
and verdict batches of the shards it holds (``nabrt/*/plan/<shard>/**``, ``nabrt/*/verdict/<shard>/**``;
the shards whose top-``verdicts.replicas`` rendezvous workers among the live store workers include it),
so each of W workers receives about R/W of the traffic. The expected pair-steps of a shard at a frame
are its PlanBatch's ``pairs`` (version 2; earlier ones are refused). It keeps them in :class:`services.verdicts.store.VerdictStore` (one RunStore per shard),
written through to one SQLite file per run (``services/verdicts/db.py``; ``verdicts.dir``, shared by
the workers of a stack, committed at most ``verdicts.commit_ms`` after arrival), so a new store
process answers for earlier runs, and a worker that gains shards (another one left) reads them back
from the file. Queries (``<run>`` any run id; replies are JSON unless said otherwise):

- ``nabrt/<run>/verdicts/summary`` — the per-run summary (``common/run_store.py``) of the shards this
  worker owns; ``?by_shard=1`` adds what a client merges the workers' answers with: ``by_shard``
  (each held shard's counts), ``held_shards``, ``shards`` (owned), ``pair_shards`` (the shards of the
  run's pairs), ``latency_hist``, ``worker`` (``VerdictClient.summary`` merges them);
- ``nabrt/<run>/verdicts/latest/<log>/<ego>/<other>`` — the latest ``Verdict`` (wire bytes);
- ``nabrt/<run>/verdicts/history/<log>/<ego>/<other>[?since=SEQ]`` — msgpack list of ``Verdict``
  wire bytes, in arrival order;
- ``nabrt/<run>/verdicts/pairs`` — the run's pairs as ``LOG/EGO/OTHER``;
- ``nabrt/<run>/verdicts/missing[?limit=N][;by_shard=1]`` — expected pair-steps without a verdict;
- ``nabrt/<run>/claim?log=LOG;mode=new|overwrite|append;id=ID`` — a replay claims a log of a run
  before it publishes: ``{"granted": bool, "reason": str, "run", "log", "mode", "logs"}``. ``new``
  is refused when the run holds any log of another claim, ``append`` when it holds this log, and
  ``overwrite`` drops the run's earlier logs and verdicts first; the same ``id`` is always granted
  again (retries, replicas sharing a directory);
- ``@nabrt/verdicts/runs`` — ``{"runs": [{"run", "logs", "verdicts", "frames", "ended", ...}]}``.

An unknown run or pair is NOT_FOUND (404), a malformed key or parameter BAD_REQUEST (400). A client
asks every store worker and merges (``services/verdicts/client.py``): counts add up over the shards
(per shard the most complete copy), and a shard of the run that no answering worker holds is named in
``incomplete_shards`` (the run then never reads as ended).

Trust rule (``verdicts.trust = "live_arbiter"``): a verdict whose ``worker`` is not a live arbiter
(liveliness ``@nabrt/alive/arbiter/<worker>``; still trusted ``verdicts.trust_grace_s`` after its
token went) is held up to ``verdicts.hold_s`` for its token, then ignored and counted as the run's
``rejected_untrusted``. It keeps a client that merely names a worker out; with access control
(``common/security.py``) the router already drops verdicts of non-arbiter identities.
"""

from __future__ import annotations

import json
import logging
import sys
import threading
import time
from collections import deque
from collections.abc import Iterable, Sequence
from typing import TYPE_CHECKING, Any

from nabrt.common import keys
from nabrt.common.config import Config
from nabrt.common.identity import pair_id
from nabrt.services.verdicts.db import DBError, VerdictDB
from nabrt.services.verdicts.store import ShardedRun, VerdictStore

if TYPE_CHECKING:
    import zenoh

    from nabrt.common.messages import Frame, RunControl, Verdict
    from nabrt.common.service import Service
    from nabrt.common.zenoh_runtime import Request

__all__ = ["CLAIM_MODES", "StoreCore", "TrustGate", "create_service", "replica_shards", "serve"]

_log = logging.getLogger("nabrt.verdicts")

CLAIM_MODES = ("new", "overwrite", "append")
LINGER_S = 2.0  # a shard handed to another worker is still taken this long (verdicts in flight)
#: a run whose logs have all ended leaves memory this long after its last input (with a database: it
#: is in its file, and is read back whole if asked for again); bounds the store's memory in a soak
EVICT_AFTER_S = 20.0
MAX_HELD = 100_000  # verdicts waiting for their worker's token; beyond it they are rejected at once


class StoreCore:
    """The store and its query answers, independent of Zenoh (thread-safe).

    ``held``: the shards this worker stores (its top-``verdicts.replicas`` rendezvous shards; None =
    every shard), ``primary``: those it answers for by default (the shards it owns; None = every
    shard held). A worker holding every shard answers what one unsharded store did."""

    def __init__(
        self, max_runs: int = 64, db: VerdictDB | None = None, n_shards: int = 64, worker: str = ""
    ) -> None:
        self.store = VerdictStore(max_runs=max_runs, db=db, n_shards=n_shards)
        self.lock = threading.Lock()
        self.n_shards = int(n_shards)
        self.worker = worker
        self.replicas = 1
        self.held: frozenset[int] | None = None
        self.primary: frozenset[int] | None = None
        # a run read from its file, or shards taken over, are read once more this long after: what
        # the worker that had them still wrote (uncommitted, or in the handover's linger) is then in
        self.refresh_after_s = 3.0
        self._refresh: dict[str, tuple[float, frozenset[int] | None]] = {}
        self.evict_after_s = EVICT_AFTER_S
        self.evicted = 0  # runs evicted so far

    def set_shards(self, held: frozenset[int] | None, primary: frozenset[int] | None) -> None:
        with self.lock:
            self.held, self.primary = held, primary

    def preload(self, run: str) -> None:
        """Read a run that is not in memory (evicted, or of an earlier store process) from its file
        WITHOUT the store's lock, then install it: a slow read (a whole run) keeps no input or query
        of another run waiting. A no-op when the run is in memory or has no file."""
        if run in self.store.runs or self.store.db is None:
            return
        loaded = self.store.load(run)
        if loaded is not None:
            with self.lock:
                self.store.install(run, *loaded)

    def _run(self, run: str) -> ShardedRun:
        rs = self.store.run(run)
        assert rs is not None  # create=True always gives one
        rs.touched = time.monotonic()
        return rs

    def on_control(self, msg: RunControl) -> None:
        self.preload(msg.run)
        with self.lock:
            self._run(msg.run).on_control(msg.log, msg.kind, msg.pairs, msg.n_frames, msg.last_seq)
            f = self.store.file(msg.run)
            if f is not None:
                pairs = msg.pairs if (msg.kind == "start" or msg.pairs) else None
                f.control(msg.log, msg.kind, pairs, msg.n_frames, msg.last_seq)

    def on_frame(self, msg: Frame) -> None:
        self.preload(msg.run)
        with self.lock:
            rs = self._run(msg.run)
            ids = tuple(a.track_id for a in msg.agents)
            rs.on_frame(msg.log, msg.seq, ids)
            f = self.store.file(msg.run)
            if f is not None:
                f.frame(msg.log, msg.seq, ids)

    def on_steps(self, run: str, log: str, seq: int, shard: int, pairs: Sequence[tuple[int, int]]) -> None:
        """A shard's present pairs at ``seq`` (a PlanBatch's ``pairs``): they become expected."""
        self.preload(run)
        with self.lock:
            rs = self._run(run)
            rs.on_steps(log, seq, shard, pairs)  # ValueError: a pair outside the run's or the shard
            f = self.store.file(run)
            if f is not None:
                f.steps(log, seq, shard, pairs)

    def on_verdict(self, msg: Verdict, wire: bytes | None = None) -> None:
        self.preload(msg.run)
        with self.lock:
            rs = self._run(msg.run)
            if not rs.knows_pair(
                msg.log, msg.ego, msg.other
            ):  # O(1): this was a set of every pair per verdict
                raise ValueError(f"verdict for unknown pair {pair_id(msg.log, msg.ego, msg.other)}")
            rs.on_verdict(msg)
            f = self.store.file(msg.run)
            if f is not None:
                f.verdict(msg, wire if wire is not None else msg.to_wire())

    def reject_untrusted(self, msg: Verdict) -> None:
        """Count a verdict the trust rule ignored (against its run, when the store knows the run)."""
        self.preload(msg.run)
        with self.lock:
            rs = self.store.run(msg.run, create=False)
            if rs is None:
                return  # a forged verdict does not create a run
            rs.reject_untrusted(msg.log, msg.ego)
            f = self.store.file(msg.run)
            if f is not None:
                f.rejected()

    def take_over(self, gained: frozenset[int], departed: frozenset[str] = frozenset()) -> int:
        """Shards newly held (``departed``: the store workers that left): read them back from the run
        files of the open runs (see VerdictStore.reload_shards; the ended ones leave memory), and once
        more ``refresh_after_s`` later."""
        with self.lock:
            n = self.store.reload_shards(gained, departed)
            for run in set(self._refresh) - set(self.store.runs):
                self._refresh.pop(run, None)
            due = time.monotonic() + self.refresh_after_s
            for run in self.store.reloaded:
                prev = self._refresh.get(run)
                sel = gained if prev is None or prev[1] is None else prev[1] | gained
                self._refresh[run] = (due, None if prev is not None and prev[1] is None else sel)
            return n

    def refresh_due(self, now: float | None = None) -> int:
        """Read again the runs (or shards) whose refresh is due (see ``refresh_after_s``); returns the
        verdicts read. A run read from its file schedules one (``ShardedRun.read_back``)."""
        t = time.monotonic() if now is None else now
        n = 0
        with self.lock:
            for run, rs in self.store.runs.items():
                if rs.read_back:
                    rs.read_back = False
                    self._refresh[run] = (t + self.refresh_after_s, None)
            for run in [r for r, (due, _) in self._refresh.items() if due <= t]:
                _, shards = self._refresh.pop(run)
                if shards is None:
                    shards = self.held if self.held is not None else frozenset(range(self.n_shards))
                n += self.store.refresh(run, shards)
        return n

    def flush_if_due(self, commit_ms: float) -> int:
        """Commit the database when its oldest uncommitted write is ``commit_ms`` old; returns writes
        committed. The files are written WITHOUT the store's lock (each file has its own): inputs and
        queries go on while a batch is written. A file whose batch cannot be written yet (DBError)
        keeps it for the next call."""
        with self.lock:
            n, age = self.store.pending_writes()
            if not n or age * 1000.0 < commit_ms:
                return 0
            files = self.store.open_files()
        return self._flush_files(files)

    def _flush_files(self, files: Sequence[Any]) -> int:
        total = 0
        for f in files:
            try:
                total += f.flush()
            except DBError as exc:
                _log.warning("verdict store %s: %s", self.worker, exc)
        return total

    def flush(self) -> int:
        with self.lock:
            files = self.store.open_files()
        return self._flush_files(files)

    def evict_due(self, now: float | None = None) -> list[str]:
        """Drop from memory the runs that ended ``evict_after_s`` ago or more (with a database: they
        are in their files); returns their ids."""
        out = []
        with self.lock:
            for run in self.store.evictable(self.evict_after_s, now):
                if self.store.evict(run):
                    self._refresh.pop(run, None)
                    out.append(run)
            self.evicted += len(out)
        if out:
            _log.info("verdict store %s: runs %s ended; left memory", self.worker, out)
        return out

    def close(self) -> None:
        with self.lock:
            self.store.close()

    def _answered(self, rs: ShardedRun) -> frozenset[int] | None:
        """The shards a default answer covers: the primary ones (None: every shard in memory)."""
        return self.primary

    def _shard_doc(self, rs: ShardedRun) -> dict[str, Any]:
        """What a client needs to merge this worker's answer with the others' (``?by_shard=1``)."""
        pair_shards = rs.pair_shards()
        held = set(pair_shards) if self.held is None else self.held.intersection(pair_shards)
        primary = held if self.primary is None else self.primary.intersection(pair_shards)
        return {
            "worker": self.worker,
            "n_shards": self.n_shards,
            "replicas": self.replicas,
            "pair_shards": pair_shards,
            "held_shards": sorted(held),
            "shards": sorted(primary),
            "log_order": list(rs.logs),
            "rejected_untrusted_unsharded": rs.rejected_untrusted_unsharded,
        }

    # -- claims and the run list ---------------------------------------------------------------
    def claim(self, run: str, log: str, mode: str, claim_id: str) -> dict[str, Any]:
        """A replay's claim of ``log`` in ``run`` (see the module doc); the reply document."""
        keys.check_part(run, "run")
        keys.check_part(log, "log")
        keys.check_part(claim_id, "claim id")
        if mode not in CLAIM_MODES:
            raise ValueError(f"claim mode must be one of {', '.join(CLAIM_MODES)}, got {mode!r}")
        self.preload(run)
        with self.lock:
            rs = self.store.run(run, create=False)
            reason = ""
            if rs is not None and rs.claims.get(log) != claim_id:
                held = sorted(lg for lg in rs.logs if rs.claims.get(lg) != claim_id)
                n = rs.stored_verdicts()
                if mode == "new" and held:
                    reason = (
                        f"run {run!r} already holds {len(held)} log(s) ({', '.join(held[:5])}) with {n} "
                        "verdicts: choose another run id, or --overwrite to replace them, or --append "
                        "to add another log"
                    )
                elif mode == "append" and log in rs.logs:
                    reason = (
                        f"log {log!r} is already part of run {run!r} ({n} verdicts in the run): a log "
                        "is counted once; --overwrite replaces the run"
                    )
                elif mode == "overwrite" and held:
                    _log.warning(
                        "run %s: overwritten by claim %s (dropped logs %s, %d verdicts)",
                        run,
                        claim_id,
                        held,
                        n,
                    )
                    rs = self.store.reset(run)
            if reason:
                return {
                    "granted": False,
                    "reason": reason,
                    "run": run,
                    "log": log,
                    "mode": mode,
                    "logs": sorted(rs.logs) if rs is not None else [],
                }
            if rs is None:
                rs = self._run(run)
            rs.claims[log] = claim_id
            rs.add_log(log)
            f = self.store.file(run)
            if f is not None:
                f.claim(log, claim_id, mode)
            return {
                "granted": True,
                "reason": "",
                "run": run,
                "log": log,
                "mode": mode,
                "logs": sorted(rs.logs),
            }

    def runs_list(self) -> list[dict[str, Any]]:
        """Every run the store holds, with counts (files are counted, not read back). ``scope``:
        ``shards`` (counts of this worker's primary shards: a client adds the workers' up) or ``file``
        (the whole run file, shared by the workers: a client takes one)."""
        out = []
        with self.lock:
            for run in self.store.known_runs():
                rs = self.store.runs.get(run)
                if rs is not None:
                    sel = self._answered(rs)
                    sm = rs.summary(sel)
                    out.append(
                        {
                            "run": run,
                            "logs": sm["logs"],
                            "verdicts": rs.stored_verdicts(sel),
                            "frames": rs.frames_seen(),
                            "steps": sm["steps"],
                            "verified": sm["verified"],
                            "missing": sm["missing"],
                            "ended": sm["ended"],
                            "rejected_untrusted": sm["rejected_untrusted"],
                            "scope": "shards",
                            "shards": sorted(sel) if sel is not None else None,
                        }
                    )
                    continue
                assert self.store.db is not None
                f = self.store.db.open(run)
                try:
                    counts = f.counts()
                    rows = f.logs()
                finally:
                    f.close()
                out.append(
                    {
                        "run": run,
                        **counts,
                        "logs": [r.log for r in rows],
                        "ended": bool(rows) and all(r.ended for r in rows),
                        "scope": "file",
                    }
                )
        return out

    def answer(self, key: str, parameters: str) -> bytes:
        """The reply bytes for a store query key; KeyError (404) or ValueError (400)."""
        import msgpack

        q = keys.parse_store_query(key)
        if q is None:
            raise ValueError(f"not a verdict store key: {key!r}")
        run, what, rest = q.run, q.what, list(q.rest)
        params = keys.parse_params(parameters)
        self.preload(run)
        with self.lock:
            rs = self.store.run(run, create=False)
            if rs is None:
                raise KeyError(f"run {run!r} is not known to this store")
            # a run someone is reading (a replay waiting for the last verdicts polls its summary)
            # stays in memory: evicted, it would be read back whole from its file at every poll
            rs.touched = time.monotonic()
            merge = params.get("by_shard") == "1"
            sel = self._answered(rs)
            if what == "summary" and not rest:
                doc = rs.summary(sel)
                if merge:
                    doc.update(self._shard_doc(rs))
                    doc["by_shard"] = rs.by_shard(doc["held_shards"])
                    doc["latency_hist"] = rs.latency_hist(sel)
                return json.dumps(doc).encode()
            if what == "pairs" and not rest:
                return json.dumps([pair_id(*p) for p in rs.pairs()]).encode()
            if what == "missing" and not rest:
                limit = _int_param(params, "limit", 10_000)
                if merge:  # every held shard's steps, and per shard what chooses among replicas
                    held = self._shard_doc(rs)
                    miss = rs.missing(limit, held["held_shards"])
                    held["by_shard"] = {
                        s: [d["missing"], d["verified"], d["steps"], d["taken_over"], d["lost"]]
                        for s, d in rs.by_shard(held["held_shards"]).items()
                    }
                    held.update(count=rs.missing_count(sel), steps=[list(m) for m in miss])
                    return json.dumps(held).encode()
                miss = rs.missing(limit, sel)  # kept as verdicts come: costs what is missing, not the run
                return json.dumps({"count": rs.missing_count(sel), "steps": [list(m) for m in miss]}).encode()
            if what in ("latest", "history") and len(rest) == 3:
                log = rest[0]
                try:
                    ego, other = int(rest[1]), int(rest[2])
                except ValueError:
                    raise ValueError(
                        f"pair must be LOG/EGO/OTHER with integer ids, got {'/'.join(rest)!r}"
                    ) from None
                if what == "latest":
                    v = rs.latest(log, ego, other)
                    if v is None:
                        raise KeyError(f"no verdict for {pair_id(log, ego, other)} in run {run!r}")
                    return v.to_wire()
                since = _int_param(params, "since", -1)
                hist = [v.to_wire() for v in rs.history(log, ego, other) if v.seq > since]
                if (
                    not hist
                    and rs.latest(log, ego, other) is None
                    and (ego, other) not in {p for st in rs.logs.values() for p in st.pairs}
                ):
                    raise KeyError(f"pair {pair_id(log, ego, other)} is not part of run {run!r}")
                return msgpack.packb(hist, use_bin_type=True)
        raise ValueError(
            f"unknown verdict store query {key!r} (summary, pairs, missing, latest/L/E/O, history/L/E/O)"
        )


def _int_param(params: dict[str, str], name: str, default: int) -> int:
    if name not in params:
        return default
    try:
        return int(params[name])
    except ValueError:
        raise ValueError(f"parameter {name} must be an integer, got {params[name]!r}") from None


class TrustGate:
    """Which workers' verdicts the store accepts: live arbiters, and those gone less than ``grace_s`` ago."""

    def __init__(self, grace_s: float) -> None:
        self.grace_s = float(grace_s)
        self._lock = threading.Lock()
        self._alive: frozenset[str] = frozenset()
        self._gone: dict[str, float] = {}

    def update(self, workers: frozenset[str], now: float | None = None) -> None:
        t = time.monotonic() if now is None else now
        with self._lock:
            for w in self._alive - workers:
                self._gone[w] = t
            for w in workers:
                self._gone.pop(w, None)
            self._alive = frozenset(workers)

    def trusted(self, worker: str, now: float | None = None) -> bool:
        t = time.monotonic() if now is None else now
        with self._lock:
            if worker in self._alive:
                return True
            gone = self._gone.get(worker)
            return gone is not None and t - gone <= self.grace_s


def replica_shards(worker: str, workers: Iterable[str], n_shards: int, replicas: int) -> frozenset[int]:
    """The shards ``worker`` stores: those whose top-``replicas`` rendezvous owners among ``workers``
    (``keys.owner`` order; ``worker`` added if missing) include it. ``replicas`` 1 = the shards it owns."""
    ws = set(workers) | {worker}
    out = set()
    for s in range(n_shards):
        rest = set(ws)
        for _ in range(min(int(replicas), len(ws))):
            o = keys.owner(s, rest, n_shards)
            if o == worker:
                out.add(s)
                break
            rest.discard(o)
    return frozenset(out)


def create_service(cfg: Config, worker: str | None = None, session: zenoh.Session | None = None) -> Service:
    """The store as a ``common.service.Service``."""
    from nabrt.common import messages
    from nabrt.common import zenoh_runtime as zr
    from nabrt.common.messages import ErrorCode
    from nabrt.common.service import Service
    from nabrt.common.zenoh_runtime import ServiceError

    vc = cfg.verdicts

    class _Svc(Service):
        def setup(self) -> None:
            db = VerdictDB(cfg.verdicts_root(), writer=self.worker) if vc.durable else None
            self.replicas = max(1, int(getattr(vc, "replicas", 1)))
            self.core = StoreCore(db=db, n_shards=cfg.service.n_shards, worker=self.worker)
            self.core.replicas = self.replicas
            self.core.refresh_after_s = LINGER_S + 2.0 * vc.commit_ms / 1000.0 + 0.5
            self.gate = TrustGate(vc.trust_grace_s)
            self._held: deque[tuple[float, Verdict, bytes]] = deque()
            self._held_lock = threading.Lock()
            self._arbiters: zr.LivenessTracker | None = None
            if vc.trust == "live_arbiter":
                self._arbiters = zr.LivenessTracker(self.session, "arbiter", on_change=self.gate.update)
                self.gate.update(self._arbiters.workers())
            # Sharded like the other stages: the plan and verdict batches of the held shards only
            # (shards_to_follow; queued: decoding and storing run on the work thread, since a store that
            # kept Zenoh's receive path busy under load lost its session). The expected pair-steps come
            # from the shards' PlanBatch.pairs. A shard no longer held is still followed LINGER_S: the
            # verdicts of steps handed over.
            self._held_shards: frozenset[int] = frozenset()
            self._live_before: frozenset[str] = frozenset()
            self.subscribe_messages(
                keys.all_runs("control"),
                messages.RunControl,
                self.core.on_control,
                name="control",
                queued=True,
            )
            self.subscribe_shards("plan", self._on_plan, name="plan", linger_s=LINGER_S)
            self.subscribe_shards("verdict", self._on_verdict, name="verdicts", linger_s=LINGER_S)
            self._follow_shards(self.live_workers(), self.owned_shards(), initial=True)
            self.queryable(keys.all_runs("verdicts"), self._on_query, name="store")
            self.queryable(keys.all_runs("claim"), self._on_claim, name="claim")
            self.queryable(keys.verdict_runs(), self._on_runs, name="runs")
            self._house = threading.Thread(
                target=self._housekeeping, name="verdicts-housekeeping", daemon=True
            )
            self._house.start()
            if db is not None:
                _log.info("verdict store %s: databases in %s", self.worker, db.root)

        # -- the held shards' batches -----------------------------------------------------------
        def on_workers_changed(self, workers: frozenset[str], owned: frozenset[int]) -> None:
            self._follow_shards(workers, owned)

        def shards_to_follow(self, workers: frozenset[str], owned: frozenset[int]) -> frozenset[int]:
            return replica_shards(self.worker, workers, cfg.service.n_shards, self.replicas)

        def _follow_shards(
            self, workers: frozenset[str], owned: frozenset[int], initial: bool = False
        ) -> None:
            held = self.shards_to_follow(workers, owned)
            gained = held - self._held_shards
            self._held_shards = held
            departed = self._live_before - frozenset(workers)
            self._live_before = frozenset(workers) | {self.worker}
            self.stats.set("held_shards", len(held))
            self.core.set_shards(held, owned)
            if gained and not initial:
                threading.Thread(
                    target=self._take_over, args=(gained, departed), daemon=True, name="verdicts-takeover"
                ).start()

        def _take_over(self, gained: frozenset[int], departed: frozenset[str]) -> None:
            try:
                n = self.core.take_over(gained, departed)
                self.stats.incr("takeover_verdicts_read", n)
                _log.info(
                    "verdict store %s: took over shards %s (%d verdicts read back)",
                    self.worker,
                    sorted(gained),
                    n,
                )
            except Exception:
                _log.exception("verdict store %s: takeover of shards %s failed", self.worker, sorted(gained))
                self.stats.incr("takeover_errors")

        def _on_plan(self, _key: str, payload: bytes) -> None:
            b = messages.PlanBatch.from_wire(payload)
            if b.n_shards != cfg.service.n_shards:
                raise messages.MessageError(
                    f"PlanBatch: n_shards {b.n_shards} differs from this store's {cfg.service.n_shards}"
                )
            try:
                self.core.on_steps(b.run, b.log, b.seq, b.shard, b.pairs)
            except ValueError as exc:
                self.stats.incr("steps_refused")
                raise messages.MessageError(str(exc)) from None

        def _on_verdict(self, _key: str, payload: bytes) -> None:
            msg = messages.decode(payload)
            if isinstance(msg, messages.VerdictBatch):  # an arbiter's verdicts of one shard at one frame
                if msg.n_shards != cfg.service.n_shards:
                    raise messages.MessageError(
                        f"VerdictBatch: n_shards {msg.n_shards} differs from this store's {cfg.service.n_shards}"
                    )
                bad = []
                for v in msg.verdicts:
                    try:
                        self._take(v, None)
                    except messages.MessageError as exc:
                        bad.append(str(exc))
                if bad:
                    raise messages.MessageError(
                        f"{len(bad)} of {len(msg.verdicts)} verdicts refused: {bad[0]}"
                    )
                return
            if not isinstance(msg, messages.Verdict):
                raise messages.MessageError(f"not a Verdict or VerdictBatch: {type(msg).__name__}")
            self._take(msg, payload)

        def _take(self, msg: Verdict, payload: bytes | None) -> None:
            """Store one verdict (``payload``: its own wire bytes, None to encode it), or hold it
            while its worker is not a known live arbiter."""
            if payload is None:
                payload = msg.to_wire()
            if self._arbiters is not None and not self.gate.trusted(msg.worker):
                with self._held_lock:
                    if len(self._held) < MAX_HELD:
                        self._held.append((time.monotonic() + vc.hold_s, msg, payload))
                        return
                self._reject(msg)
                return
            self._store(msg, payload)

        def _store(self, msg: Verdict, payload: bytes) -> None:
            try:
                self.core.on_verdict(msg, payload)
            except ValueError as exc:
                self.stats.incr("verdicts_unknown_pair")
                raise messages.MessageError(str(exc)) from None

        def _reject(self, msg: Verdict) -> None:
            self.stats.incr("rejected_untrusted")
            _log.warning(
                "verdict of %s in run %s from %r ignored: not a live arbiter",
                pair_id(msg.log, msg.ego, msg.other),
                msg.run,
                msg.worker,
            )
            self.core.reject_untrusted(msg)

        def _release_held(self) -> None:
            now = time.monotonic()
            with self._held_lock:
                items = list(self._held)
                self._held.clear()
            keep = []
            for deadline, msg, payload in items:
                if self.gate.trusted(msg.worker, now):
                    try:
                        self._store(msg, payload)
                    except messages.MessageError:
                        pass
                elif now >= deadline:
                    self._reject(msg)
                else:
                    keep.append((deadline, msg, payload))
            if keep:
                with self._held_lock:
                    self._held.extendleft(reversed(keep))
            self.stats.set("held_verdicts", len(keep))

        def _housekeeping(self) -> None:
            next_evict = time.monotonic() + 1.0
            while not self.stopping:
                try:
                    if self._held:
                        self._release_held()
                    self.core.flush_if_due(vc.commit_ms)
                    self.core.refresh_due()
                    if time.monotonic() >= next_evict:
                        next_evict = time.monotonic() + 1.0
                        self.stats.incr("runs_evicted", len(self.core.evict_due()))
                        self.stats.set("runs_in_memory", len(self.core.store.runs))
                except Exception:
                    _log.exception("verdict store housekeeping failed")
                    self.stats.incr("housekeeping_errors")
                self._stop.wait(min(0.05, max(vc.commit_ms / 1000.0, 0.005)))

        # (no after_queued_batch flush: the housekeeping thread writes the files, so the work thread
        # that takes the inputs never waits on the database)

        def teardown(self) -> None:
            if self._arbiters is not None:
                self._arbiters.close()
            self._house.join(timeout=5.0)
            self.core.close()

        def _on_query(self, req: Request) -> bytes | None:
            if keys.parse_store_query(req.key) is None:
                return None  # a wildcard query over several runs' stores (e.g. nabrt/*/verdicts/**)
            try:
                return self.core.answer(req.key, req.parameters)
            except KeyError as exc:
                raise ServiceError(ErrorCode.NOT_FOUND, str(exc.args[0] if exc.args else exc)) from None
            except ValueError as exc:
                raise ServiceError(ErrorCode.BAD_REQUEST, str(exc)) from None

        def _on_claim(self, req: Request) -> bytes | None:
            parts = str(req.key).split("/")
            if len(parts) != 3 or keys.ANY in str(req.key):
                return None
            params = keys.parse_params(req.parameters)
            for name in ("log", "mode", "id"):
                if not params.get(name):
                    raise ServiceError(
                        ErrorCode.BAD_REQUEST, f"claim needs ?log=LOG;mode=MODE;id=ID ({name} missing)"
                    )
            try:
                doc = self.core.claim(parts[1], params["log"], params["mode"], params["id"])
            except ValueError as exc:
                raise ServiceError(ErrorCode.BAD_REQUEST, str(exc)) from None
            if not doc["granted"]:
                self.stats.incr("claims_refused")
            return json.dumps(doc).encode()

        def _on_runs(self, req: Request) -> bytes:
            return json.dumps({"runs": self.core.runs_list(), "worker": self.worker}).encode()

        def extra_stats(self) -> dict[str, Any]:
            core = getattr(self, "core", None)
            if core is None:
                return {}
            db = core.store.db
            return {
                "runs": list(core.store.runs),
                "db_dir": str(db.root) if db is not None else None,
                "trust": vc.trust,
                "replicas": self.replicas,
                "held_shards": sorted(self._held_shards),
                "expected_from": "plan batches",
                "runs_in_memory": len(core.store.runs),
                "runs_evicted": core.evicted,
                # Python heap blocks (pymalloc): flat while RSS grows = native memory (Zenoh, malloc)
                "py_blocks": sys.getallocatedblocks(),
            }

    return _Svc(cfg, "verdicts", worker, session=session)


def serve(cfg: Config, worker: str | None = None) -> int:
    """Run one verdict store worker until SIGINT/SIGTERM."""
    return create_service(cfg, worker).run_forever()
