"""A small Python client of the verdict store: the queries ``nabrt verdicts`` makes, from any process.

Example::

    from nabrt.common.config import load_config
    from nabrt.services.verdicts.client import VerdictClient
    with VerdictClient(load_config()) as c:
        print(c.summary("run1")["missing"])
        for v in c.history("run1", "k729_7/3/4"):
            print(v.seq, [m.breach for m in v.monitors])
        c.export("run1", "run1.csv")      # one row per (log, ego, other, seq); .parquet needs pyarrow
        print([r["run"] for r in c.runs()])

A replay claims its log before publishing (:func:`claim_run`; ``services/replay/service.py`` does it):
``mode="new"`` is refused by a store that already holds the run, ``"append"`` adds another log (a log
already in the run is refused), ``"overwrite"`` drops what the run held.
"""

from __future__ import annotations

import csv
import json
import os
import uuid
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any

from nabrt.common.config import Config
from nabrt.common.identity import MONITORS, parse_pair_id

if TYPE_CHECKING:
    import zenoh

__all__ = [
    "VerdictClient",
    "merge_summaries",
    "merge_missing",
    "merge_runs",
    "RunClaimRefused",
    "ExportError",
    "claim_run",
    "export_rows",
    "write_export",
    "check_export_path",
    "EXPORT_COLUMNS",
]

#: the columns of ``export`` (CSV header, parquet schema), one row per (log, ego, other, seq)
EXPORT_COLUMNS: tuple[str, ...] = ("run", "log", "ego", "other", "seq", "timestamp_ms", "worker") + tuple(
    f"{m}_{f}" for m in MONITORS for f in ("value", "breach", "degraded", "reason")
)


class RunClaimRefused(RuntimeError):
    """The verdict store refused a replay's claim of a log in a run (a used run id, a repeated log)."""

    def __init__(self, run: str, log: str, mode: str, reason: str) -> None:
        super().__init__(f"run {run!r}: {reason}")
        self.run, self.log, self.mode, self.reason = run, log, mode, reason


class ExportError(RuntimeError):
    """An export cannot be written (unknown format, pyarrow missing for parquet, an unwritable file)."""


def claim_run(
    session: zenoh.Session,
    cfg: Config,
    run: str,
    log: str,
    mode: str = "new",
    claim_id: str | None = None,
    timeout_s: float | None = None,
) -> dict[str, Any] | None:
    """Claim ``log`` of ``run`` at every verdict store before publishing it (``nabrt/<run>/claim``).

    Returns the store's granted reply, or None when no store answers (nothing holds the run to check
    against). Raises :class:`RunClaimRefused` when a store refuses, ValueError for a bad mode, and the
    query's error (``common.zenoh_runtime.QueryError``) when the stores only answered with errors.
    """
    from nabrt.common import keys
    from nabrt.common import zenoh_runtime as zr

    if mode not in ("new", "overwrite", "append"):
        raise ValueError(f"mode must be new, overwrite or append, got {mode!r}")
    cid = claim_id or uuid.uuid4().hex[:16]
    t = timeout_s if timeout_s is not None else cfg.timeouts.query_ms / 1000.0
    ok, errors = zr.get_all(session, keys.selector(keys.claim(run), log=log, mode=mode, id=cid), None, t)
    if not ok:
        if errors:
            raise errors[0]
        return None
    docs = [json.loads(p.decode()) for _, p in ok]
    for d in docs:
        if not d.get("granted"):
            raise RunClaimRefused(run, log, mode, str(d.get("reason") or "refused"))
    return docs[0]


def export_rows(run: str, verdicts: list[Any]) -> list[dict[str, Any]]:
    """One row per (log, ego, other, seq): the last verdict that arrived for it, every monitor's
    value, breach, degraded and reason (empty cells for a monitor the verdict lacks)."""
    last: dict[tuple[str, int, int, int], Any] = {}
    for v in verdicts:
        last[(v.log, int(v.ego), int(v.other), int(v.seq))] = v
    rows = []
    for k in sorted(last):
        v = last[k]
        row: dict[str, Any] = {
            "run": run,
            "log": v.log,
            "ego": int(v.ego),
            "other": int(v.other),
            "seq": int(v.seq),
            "timestamp_ms": int(v.timestamp_ms),
            "worker": v.worker,
        }
        for m in MONITORS:
            mv = v.monitor(m)
            row[f"{m}_value"] = float(mv.value) if mv is not None else None
            row[f"{m}_breach"] = bool(mv.breach) if mv is not None else None
            row[f"{m}_degraded"] = bool(mv.degraded) if mv is not None else None
            row[f"{m}_reason"] = mv.reason if mv is not None else None
        rows.append(row)
    return rows


def check_export_path(path: str | os.PathLike[str]) -> str:
    """The export format of ``path`` (``csv`` or ``parquet``); ExportError for another suffix, or for
    parquet when pyarrow is not installed."""
    suffix = Path(path).suffix.lower()
    if suffix not in (".csv", ".parquet"):
        raise ExportError(f"{path}: export format is chosen by the suffix: .csv or .parquet")
    if suffix == ".parquet":
        try:
            import pyarrow  # type: ignore[import-not-found, unused-ignore]  # noqa: F401
        except ImportError:
            raise ExportError(
                "parquet export needs pyarrow, which is not installed (pip install pyarrow); "
                "CSV works without it (--export FILE.csv)"
            ) from None
    return suffix[1:]


def write_export(rows: list[dict[str, Any]], path: str | os.PathLike[str]) -> Path:
    """Write export rows as CSV (``.csv``) or parquet (``.parquet``, needs pyarrow)."""
    p = Path(path)
    if check_export_path(p) == "parquet":
        import pyarrow as pa  # type: ignore[import-not-found, unused-ignore]
        import pyarrow.parquet as pq  # type: ignore[import-not-found, unused-ignore]

        table = pa.Table.from_pylist(rows) if rows else pa.table({c: [] for c in EXPORT_COLUMNS})
        try:
            pq.write_table(table, str(p))
        except OSError as exc:
            raise ExportError(f"cannot write {p}: {exc}") from None
        return p
    try:
        with p.open("w", newline="") as fh:
            w = csv.DictWriter(fh, fieldnames=list(EXPORT_COLUMNS))
            w.writeheader()
            for row in rows:
                w.writerow({k: ("" if val is None else val) for k, val in row.items()})
    except OSError as exc:
        raise ExportError(f"cannot write {p}: {exc}") from None
    return p


class VerdictClient:
    """Queries against ``nabrt/<run>/verdicts/**``; errors are ``common.zenoh_runtime`` QueryErrors."""

    def __init__(
        self,
        cfg: Config,
        session: zenoh.Session | None = None,
        timeout_s: float | None = None,
        wait_s: float = 10.0,
    ) -> None:
        self.cfg = cfg
        self.timeout_s = timeout_s if timeout_s is not None else cfg.timeouts.query_ms / 1000.0
        self._own = session is None
        if session is None:
            import zenoh

            from nabrt.common import zenoh_runtime as zr

            try:
                session = zenoh.open(zr.zenoh_config(cfg, wait_s=wait_s))
            except zenoh.ZError as exc:
                raise zr.RouterUnreachable(
                    f"cannot reach a router at {', '.join(cfg.zenoh.connect)}: {exc}"
                ) from None
        self.session = session
        self._subs: list[Any] = []

    def __enter__(self) -> VerdictClient:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    def close(self) -> None:
        for s in self._subs:
            try:
                s.undeclare()
            except Exception:
                pass
        if self._own:
            try:
                self.session.close()
            except Exception:
                pass

    def _all(self, key: str) -> list[bytes]:
        from nabrt.common import zenoh_runtime as zr

        ok, errors = zr.get_all(self.session, key, None, self.timeout_s)
        if not ok:
            if errors:
                raise errors[0]
            raise zr.NoWorker(f"no verdict store answers {key}")
        return [p for _, p in ok]

    def summary(self, run: str) -> dict[str, Any]:
        """The run's summary, merged over the store workers (each stores its shards of the run).

        Counts add up over the shards (for a shard stored by several workers, ``verdicts.replicas``,
        the most complete copy counts); the latency percentiles come from the workers' merged
        histograms (exact when one worker answers). Added keys: ``store_workers`` (who answered),
        ``incomplete_shards`` (shards of the run's pairs that no answering worker holds: their steps
        are in no count, and ``ended`` is then False, so the run never reads as complete),
        ``taken_over_shards`` (shards read back from the run file after their worker left)."""
        from nabrt.common import keys

        key = keys.selector(keys.verdict_store_key(run, "summary"), by_shard=1)
        return merge_summaries([json.loads(b.decode()) for b in self._all(key)])

    def wait_complete(self, run: str, timeout_s: float = 30.0, poll_s: float = 0.1) -> dict[str, Any]:
        """The run's summary once the stores hold every expected step (``missing`` 0, every log
        ended, no shard without an answering worker), or the latest one when ``timeout_s`` runs out:
        the store takes verdicts on its own subscriber, so right after a replay finishes it may still
        be writing the last ones."""
        import time

        deadline = time.monotonic() + float(timeout_s)
        while True:
            doc = self.summary(run)
            if (
                doc.get("ended") and doc.get("missing") == 0 and not doc.get("incomplete_shards")
            ) or time.monotonic() >= deadline:
                return doc
            time.sleep(poll_s)

    def pairs(self, run: str) -> list[str]:
        from nabrt.common import keys

        return max((json.loads(b.decode()) for b in self._all(keys.verdict_store_key(run, "pairs"))), key=len)

    def missing(self, run: str, limit: int = 10_000) -> dict[str, Any]:
        """``{"count", "steps": [[log, ego, other, seq], ...]}`` merged over the store workers (per
        shard the most complete copy; steps in the order one store lists them: logs in arrival
        order, then pair and seq), with ``incomplete_shards`` as in :meth:`summary`."""
        from nabrt.common import keys

        key = keys.selector(keys.verdict_store_key(run, "missing"), limit=int(limit), by_shard=1)
        return merge_missing([json.loads(b.decode()) for b in self._all(key)], int(limit))

    def latest(self, run: str, pair: str) -> Any:
        from nabrt.common import keys
        from nabrt.common.messages import Verdict

        log, ego, other = parse_pair_id(pair)
        vs = [
            v
            for b in self._all(keys.verdict_store_key(run, "latest", log, ego, other))
            if isinstance(v := Verdict.from_wire(b), Verdict)
        ]
        return max(vs, key=lambda v: v.seq)

    def history(self, run: str, pair: str, since: int = -1) -> list[Any]:
        import msgpack

        from nabrt.common import keys
        from nabrt.common.messages import MessageError, Verdict

        log, ego, other = parse_pair_id(pair)
        best: list[Any] = []
        for b in self._all(
            keys.selector(keys.verdict_store_key(run, "history", log, ego, other), since=int(since))
        ):
            try:
                items = msgpack.unpackb(b, raw=False)
            except Exception as exc:
                raise MessageError(f"history reply is not a msgpack list: {exc}") from None
            if not isinstance(items, list):
                raise MessageError("history reply is not a list")
            vs = [Verdict.from_wire(x) for x in items]
            if len(vs) > len(best):
                best = vs
        return best

    def runs(self) -> list[dict[str, Any]]:
        """Every run the stores hold (``@nabrt/verdicts/runs``), with counts, sorted by run id: a run in
        the workers' memory adds up their shards' counts, a run only in the (shared) file is counted
        once, from the most complete reply."""
        from nabrt.common import keys

        return merge_runs([json.loads(b.decode()).get("runs", []) for b in self._all(keys.verdict_runs())])

    def export(self, run: str, path: str | os.PathLike[str]) -> int:
        """Write the run's verdicts to ``path`` (.csv, or .parquet with pyarrow): one row per (log, ego,
        other, seq) with every monitor's value, breach, degraded and reason; returns the row count."""
        check_export_path(path)
        verdicts: list[Any] = []
        for p in self.pairs(run):
            verdicts.extend(self.history(run, p))
        rows = export_rows(run, verdicts)
        write_export(rows, path)
        return len(rows)

    def follow(self, run: str, callback: Callable[[Any], None], pair: str | None = None) -> Any:
        """Call ``callback(verdict)`` for every new verdict of the run (or one pair); returns the subscriber."""
        from nabrt.common import keys
        from nabrt.common.messages import MessageError, verdicts_of

        want: tuple[str, int, int] | None = None
        if pair is not None:
            log, ego, other = parse_pair_id(pair)
            want = (log, ego, other)
            # a pair's verdicts travel in its ego's shard's batches (keys.pair_shard)
            key = keys.batch(
                "verdict", run, keys.pair_shard(log, ego, other, self.cfg.service.n_shards), log, keys.ANY
            )
        else:
            key = keys.verdict_all(run)

        def on_sample(sample: Any) -> None:
            try:
                vs = verdicts_of(sample.payload.to_bytes())
            except MessageError:
                return
            for v in vs:
                if want is None or (v.log, v.ego, v.other) == want:
                    callback(v)

        sub = self.session.declare_subscriber(key, on_sample)
        self._subs.append(sub)
        return sub


# -- merging the store workers' answers --------------------------------------------------------------
_ADDITIVE = ("steps", "verified", "missing", "degraded", "duplicates", "rejected_untrusted")


def _choose_shards(docs: list[dict[str, Any]], rank: Callable[[Any], tuple[Any, ...]]) -> dict[int, int]:
    """shard -> index of the doc whose copy of it counts: not taken over first, then ``rank``."""
    best: dict[int, tuple[tuple[Any, ...], int]] = {}
    for i, d in enumerate(docs):
        for s, entry in (d.get("by_shard") or {}).items():
            r = rank(entry)
            k = int(s)
            if k not in best or r > best[k][0]:
                best[k] = (r, i)
    return {s: i for s, (_, i) in best.items()}


def _incomplete(docs: list[dict[str, Any]], chosen: dict[int, int], lost: Callable[[Any], bool]) -> list[int]:
    """Shards of the run's pairs no answering worker holds, or held only by a worker that took them
    over with nothing of them in its run file (their earlier steps were on the departed worker)."""
    wanted = {int(s) for d in docs for s in d.get("pair_shards", ())}
    gone = {s for s, i in chosen.items() if lost(docs[i]["by_shard"][str(s)])}
    return sorted((wanted - set(chosen)) | gone)


def merge_summaries(docs: list[dict[str, Any]]) -> dict[str, Any]:
    """One run summary from the store workers' ``summary?by_shard=1`` answers (see
    :meth:`VerdictClient.summary`); a reply without ``by_shard`` (an unsharded store) is taken whole,
    the most complete such one."""
    from nabrt.services.verdicts.store import hist_percentile

    sharded = [d for d in docs if isinstance(d.get("by_shard"), dict)]
    if not sharded:
        return max(docs, key=lambda d: (d.get("verified", 0), d.get("steps", 0)))
    chosen = _choose_shards(
        sharded,
        lambda e: (not e.get("lost"), not e.get("taken_over"), e.get("verified", 0), e.get("steps", 0)),
    )
    incomplete = _incomplete(sharded, chosen, lambda e: bool(e.get("lost")))
    first = max(sharded, key=lambda d: (d.get("pairs", 0), len(d.get("logs", ()))))
    out: dict[str, Any] = {k: v for k, v in first.items() if k not in _SHARD_KEYS}
    for k in _ADDITIVE:
        out[k] = 0
    monitors: dict[str, dict[str, int]] = {
        m: {"verdicts": 0, "breaches": 0, "degraded": 0, "outside_grid": 0} for m in MONITORS
    }
    for s, i in chosen.items():
        e = sharded[i]["by_shard"][str(s)]
        for k in _ADDITIVE:
            out[k] += int(e.get(k, 0))
        for m, c in (e.get("monitors") or {}).items():
            acc = monitors.setdefault(m, {})
            for ck, cv in c.items():
                acc[ck] = acc.get(ck, 0) + int(cv)
    out["rejected_untrusted"] += max(int(d.get("rejected_untrusted_unsharded", 0)) for d in sharded)
    out["monitors"] = monitors
    out["logs"] = sorted({lg for d in sharded for lg in d.get("logs", ())})
    out["ended"] = all(bool(d.get("ended")) for d in sharded) and not incomplete
    if len(sharded) > 1:
        lat: dict[str, dict[str, Any]] = {}
        for d in sharded:
            for stage, h in (d.get("latency_hist") or {}).items():
                acc2 = lat.setdefault(stage, {"bins": {}, "max": float("-inf"), "n": 0})
                for b, c in h.get("bins", {}).items():
                    acc2["bins"][int(b)] = acc2["bins"].get(int(b), 0) + int(c)
                acc2["max"] = max(acc2["max"], float(h.get("max", float("-inf"))))
                acc2["n"] += int(h.get("n", 0))
        out["latency_ms"] = {
            stage: {
                "p50": hist_percentile(h["bins"], 50),
                "p99": hist_percentile(h["bins"], 99),
                "max": h["max"],
                "n": h["n"],
            }
            for stage, h in lat.items()
            if h["n"]
        }
    out["store_workers"] = sorted(str(d.get("worker", "")) for d in sharded)
    out["incomplete_shards"] = incomplete
    out["taken_over_shards"] = sorted(
        s for s, i in chosen.items() if sharded[i]["by_shard"][str(s)].get("taken_over")
    )
    return out


_SHARD_KEYS = frozenset(
    {
        "by_shard",
        "latency_hist",
        "worker",
        "held_shards",
        "shards",
        "log_order",
        "rejected_untrusted_unsharded",
    }
)


def merge_missing(docs: list[dict[str, Any]], limit: int = 10_000) -> dict[str, Any]:
    """One ``missing`` answer from the store workers' ``missing?by_shard=1`` answers (see
    :meth:`VerdictClient.missing`)."""
    from nabrt.common import keys

    sharded = [d for d in docs if isinstance(d.get("by_shard"), dict)]
    if not sharded:
        return min(docs, key=lambda d: d["count"])
    # by_shard entries: [missing, verified, steps, taken_over, lost]
    chosen = _choose_shards(sharded, lambda e: (not e[4], not e[3], e[1], e[2]))
    incomplete = _incomplete(sharded, chosen, lambda e: bool(e[4]))
    n_shards = int(sharded[0].get("n_shards", 64))
    order: dict[str, int] = {}
    for d in sharded:
        for lg in d.get("log_order", ()):
            order.setdefault(lg, len(order))
    steps = set()
    for i, d in enumerate(sharded):
        for st in d.get("steps", ()):
            log, ego, other, seq = str(st[0]), int(st[1]), int(st[2]), int(st[3])
            if chosen.get(keys.ego_shard(log, ego, n_shards)) == i:
                steps.add((log, ego, other, seq))
    listed = sorted(steps, key=lambda t: (order.get(t[0], len(order)), t[0], t[1], t[2], t[3]))
    count = sum(int(sharded[i]["by_shard"][str(s)][0]) for s, i in chosen.items())
    return {
        "count": count,
        "steps": [list(t) for t in listed[:limit]],
        "store_workers": sorted(str(d.get("worker", "")) for d in sharded),
        "incomplete_shards": incomplete,
    }


def merge_runs(replies: list[list[dict[str, Any]]]) -> list[dict[str, Any]]:
    """One run list from the store workers' ``runs`` answers (see :meth:`VerdictClient.runs`)."""
    shards_scope: dict[str, list[dict[str, Any]]] = {}
    best_file: dict[str, dict[str, Any]] = {}
    for runs in replies:
        for r in runs:
            name = r["run"]
            if r.get("scope") == "shards":
                shards_scope.setdefault(name, []).append(r)
            else:
                old = best_file.get(name)
                if old is None or r.get("verdicts", 0) > old.get("verdicts", 0):
                    best_file[name] = r
    out: dict[str, dict[str, Any]] = dict(best_file)
    for name, rs in shards_scope.items():
        if len(rs) == 1:
            out[name] = rs[0]
            continue
        doc = dict(rs[0])
        for k in ("verdicts", "steps", "verified", "missing", "rejected_untrusted"):
            doc[k] = sum(int(r.get(k, 0)) for r in rs)
        doc["frames"] = max(int(r.get("frames", 0)) for r in rs)
        doc["logs"] = sorted({lg for r in rs for lg in r.get("logs", ())})
        doc["ended"] = all(bool(r.get("ended")) for r in rs)
        doc["shards"] = sorted({s for r in rs for s in (r.get("shards") or ())})
        doc["store_workers"] = len(rs)
        out[name] = doc
    return [out[k] for k in sorted(out)]
