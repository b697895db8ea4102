"""The Zenoh key-expression layout (docs/DESIGN.md §3.2) in one place, virtual shards and their owners.

Every key is built here; no other module formats a key by hand. Key parts are validated: a
part is a non-empty string (or a non-negative integer for track ids and shards) without
``/ * $ # ?`` or whitespace. To build a subscription pattern, pass :data:`ANY` (``"*"``, one
chunk) for a part, e.g. ``pred(run, shard, ANY, ANY)``; the ``*_all`` helpers give the
usual ``**`` patterns.

Work is split by virtual shards: ``shard_of(pair_key(log, ego, other), n_shards)`` (crc32,
stable across processes, unlike ``hash()``), and a shard belongs to the live worker that
ranks first under rendezvous (highest-random-weight) hashing among those below an even share
(bounded loads): ``owner(shard, workers, n_shards)``. When a worker leaves, its shards move, and a
few others to keep the split even.

Example::

    from nabrt.common import keys
    shard = keys.shard_of(keys.pair_key("k733", 12, 17), 64)
    keys.verdict("run1", shard, "k733", 12, 17)   # 'nabrt/run1/verdict/<shard>/k733/12/17'
    keys.owner(shard, {"w1", "w2"}, 64)           # the worker that computes this pair
"""

from __future__ import annotations

import functools
import hashlib
import re
import zlib
from collections.abc import Iterable
from dataclasses import dataclass

__all__ = [
    "PREFIX",
    "ANY",
    "KeyPartError",
    "frames",
    "frames_all",
    "frame_shard",
    "batch",
    "BATCH_KINDS",
    "shard_stream",
    "ego_shard",
    "assignment",
    "pair_shard",
    "frame_shards",
    "control",
    "plan",
    "plan_all",
    "pred",
    "pred_all",
    "nego",
    "nego_all",
    "verdict",
    "verdict_all",
    "verdict_store",
    "verdict_store_key",
    "lookup",
    "lookup_worker",
    "alive",
    "alive_all",
    "stats",
    "stats_all",
    "shard_of",
    "owner",
    "owned_shards",
    "pair_key",
    "track_key",
    "check_part",
    "parse",
    "ParsedKey",
    "all_runs",
    "selector",
    "parse_params",
    "StoreQuery",
    "parse_store_query",
    "claim",
    "verdict_runs",
]

PREFIX = "nabrt"
ANY = "*"
_RESERVED_RUNS = frozenset({"brt"})  # held back: the lookup queryables lived at 'nabrt/brt/...' before
_BAD = re.compile(r"[/*$#?\s]")
MAX_PART_LEN = 128


class KeyPartError(ValueError):
    """A key part is empty, too long or contains a character reserved by Zenoh key expressions."""


def check_part(part: str | int, what: str = "key part", *, wildcard: bool = False) -> str:
    """The part as a key chunk; ints (ids, shards) must be >= 0. ``ANY`` only if ``wildcard``."""
    if isinstance(part, bool):
        raise KeyPartError(f"{what}: expected a string or integer, got a bool")
    if isinstance(part, int):
        if part < 0:
            raise KeyPartError(f"{what}: negative number {part}")
        return str(part)
    if not isinstance(part, str):
        raise KeyPartError(f"{what}: expected a string or integer, got {type(part).__name__}")
    if wildcard and part == ANY:
        return part
    if not part:
        raise KeyPartError(f"{what}: empty")
    if len(part) > MAX_PART_LEN:
        raise KeyPartError(f"{what}: longer than {MAX_PART_LEN} characters")
    if _BAD.search(part):
        raise KeyPartError(f"{what}: {part!r} contains one of / * $ # ? or whitespace")
    return part


def _run(run: str) -> str:
    r = check_part(run, "run")
    if r in _RESERVED_RUNS:
        raise KeyPartError(f"run: {run!r} is reserved")
    return r


def _parts(**named: str | int) -> list[str]:
    return [check_part(v, k, wildcard=True) for k, v in named.items()]


def frames(run: str, log: str) -> str:
    """``nabrt/<run>/frames/<log>``: Frame messages of one log (congestion control BLOCK)."""
    return "/".join([PREFIX, _run(run), "frames", *_parts(log=log)])


def frames_all(run: str) -> str:
    """Every frame key of ``run``: the old per-log ``frames/<log>`` and the routed
    ``frames/<shard>/<log>/<seq>`` copies."""
    return f"{PREFIX}/{_run(run)}/frames/**"


def frame_shard(run: str, shard: int | str, log: str, seq: int | str) -> str:
    """``nabrt/<run>/frames/<shard>/<log>/<seq>``: the copy of one full Frame routed to ``shard``.

    The replay puts one copy per active shard of the frame (:func:`frame_shards`), so a worker
    receives a frame only through the shards it owns; the seq in the key lets it drop a second copy
    of a frame it already has without decoding it."""
    return "/".join([PREFIX, _run(run), "frames", *_parts(shard=shard, log=log, seq=seq)])


BATCH_KINDS = ("plan", "pred", "nego", "verdict")
"""Stage outputs sent as one batch message per (run, log, frame, shard)."""


def batch(kind: str, run: str, shard: int | str, log: str, seq: int | str) -> str:
    """``nabrt/<run>/<kind>/<shard>/<log>/<seq>``: the batch of one stage (``plan``: PlanBatch,
    ``pred``: PredictionBatch, ``nego``: NegotiationBatch, ``verdict``: VerdictBatch) for every pair
    (or track) of ``shard`` at frame ``seq`` of ``log``."""
    if kind not in BATCH_KINDS:
        raise KeyPartError(f"kind: {kind!r} is not one of {', '.join(BATCH_KINDS)}")
    return "/".join([PREFIX, _run(run), kind, *_parts(shard=shard, log=log, seq=seq)])


def shard_stream(kind: str, shard: int | str, run: str = ANY) -> str:
    """``nabrt/<run>/<kind>/<shard>/**``: what a worker owning ``shard`` subscribes to (every run by
    default); ``kind`` is ``frames`` or a batch kind."""
    if kind != "frames" and kind not in BATCH_KINDS:
        raise KeyPartError(f"kind: {kind!r} is not frames or one of {', '.join(BATCH_KINDS)}")
    r = ANY if run == ANY else _run(run)
    return "/".join([PREFIX, r, kind, *_parts(shard=shard), "**"])


def control(run: str) -> str:
    """``nabrt/<run>/control``: RunControl start/end markers."""
    return f"{PREFIX}/{_run(run)}/control"


def plan(run: str, shard: int | str, log: str, track: int | str) -> str:
    """``nabrt/<run>/plan/<shard>/<log>/<track>``: the ego's own Plan."""
    return "/".join([PREFIX, _run(run), "plan", *_parts(shard=shard, log=log, track=track)])


def plan_all(run: str, shard: int | str = ANY) -> str:
    return "/".join([PREFIX, _run(run), "plan", *_parts(shard=shard), "**"])


def pred(run: str, shard: int | str, log: str, track: int | str) -> str:
    """``nabrt/<run>/pred/<shard>/<log>/<track>``: Prediction of one track (shard of track_key)."""
    return "/".join([PREFIX, _run(run), "pred", *_parts(shard=shard, log=log, track=track)])


def pred_all(run: str, shard: int | str = ANY) -> str:
    return "/".join([PREFIX, _run(run), "pred", *_parts(shard=shard), "**"])


def nego(run: str, shard: int | str, log: str, ego: int | str, other: int | str) -> str:
    """``nabrt/<run>/nego/<shard>/<log>/<ego>/<other>``: NegotiationResult of one pair."""
    return "/".join([PREFIX, _run(run), "nego", *_parts(shard=shard, log=log, ego=ego, other=other)])


def nego_all(run: str, shard: int | str = ANY) -> str:
    return "/".join([PREFIX, _run(run), "nego", *_parts(shard=shard), "**"])


def verdict(run: str, shard: int | str, log: str, ego: int | str, other: int | str) -> str:
    """``nabrt/<run>/verdict/<shard>/<log>/<ego>/<other>``: Verdict stream of one pair."""
    return "/".join([PREFIX, _run(run), "verdict", *_parts(shard=shard, log=log, ego=ego, other=other)])


def verdict_all(run: str, shard: int | str = ANY) -> str:
    return "/".join([PREFIX, _run(run), "verdict", *_parts(shard=shard), "**"])


def verdict_store(run: str) -> str:
    """``nabrt/<run>/verdicts/**``: the key expression the verdict store's queryable declares."""
    return f"{PREFIX}/{_run(run)}/verdicts/**"


def verdict_store_key(run: str, *parts: str | int) -> str:
    """A query key under the verdict store, e.g. ``verdict_store_key(run, "latest", log, ego, other)``."""
    return "/".join(
        [PREFIX, _run(run), "verdicts", *(check_part(p, "verdicts part", wildcard=True) for p in parts)]
    )


def claim(run: str) -> str:
    """``nabrt/<run>/claim``: the verdict store's claim queryable, asked by a replay before it publishes
    (``?log=LOG;mode=new|overwrite|append;id=ID``; JSON reply ``{"granted": ..., "reason": ...}``).
    Outside ``nabrt/<run>/verdicts/**`` so that the access rules can keep readers from it."""
    return f"{PREFIX}/{_run(run)}/claim"


def verdict_runs() -> str:
    """``@nabrt/verdicts/runs``: the verdict store's list of the runs it holds (JSON)."""
    return f"@{PREFIX}/verdicts/runs"


_ALL_RUNS = {
    "control": "control",
    "claim": "claim",
    "frames": "frames/**",
    "plan": "plan/**",
    "pred": "pred/**",
    "nego": "nego/**",
    "verdict": "verdict/**",
    "verdicts": "verdicts/**",
}


def all_runs(kind: str) -> str:
    """The subscription (or queryable) pattern of one kind of key over every run, as the services
    declare it: ``all_runs("frames")`` = ``nabrt/*/frames/**``, ``all_runs("pred")`` =
    ``nabrt/*/pred/**``, ``all_runs("control")`` = ``nabrt/*/control``, ``all_runs("verdicts")`` =
    the verdict store's ``nabrt/*/verdicts/**``."""
    tail = _ALL_RUNS.get(kind)
    if tail is None:
        raise KeyPartError(f"kind: {kind!r} is not one of {', '.join(_ALL_RUNS)}")
    return f"{PREFIX}/{ANY}/{tail}"


def lookup(cache_id: str) -> str:
    """``@nabrt/brt/<cache_id>/lookup``: the reachability lookup queryable of one BRT cache.

    The leading ``@nabrt`` is a verbatim chunk (no wildcard matches it), so no run key pattern
    (``nabrt/*/verdicts/**``, ``nabrt/**``) can reach the lookup queryables, nor a lookup query
    (``@nabrt/brt/*/lookup``) the verdict store."""
    return f"@{PREFIX}/brt/{check_part(cache_id, 'cache_id', wildcard=True)}/lookup"


def lookup_worker(cache_id: str, worker: str) -> str:
    """``@nabrt/brt/<cache_id>/lookup/<worker>``: one reachability worker's own lookup queryable.

    A client picks the worker (round robin over the liveliness tokens) and queries this key, so the
    router delivers the query to that worker alone; ``lookup(cache_id)`` stays for ``?info`` and as
    the unaddressed fallback."""
    return "/".join([lookup(cache_id), check_part(worker, "worker")])


def alive(service: str, worker: str) -> str:
    """``@nabrt/alive/<service>/<worker>``: a worker's liveliness token."""
    return "/".join(["@" + PREFIX, "alive", *_parts(service=service, worker=worker)])


def alive_all(service: str = ANY) -> str:
    """Liveliness pattern for every worker of ``service`` (or of every service)."""
    return "/".join(["@" + PREFIX, "alive", *_parts(service=service), "*"])


def stats(service: str, worker: str) -> str:
    """``@nabrt/svc/<service>/<worker>/stats``: a worker's stats queryable."""
    return "/".join(["@" + PREFIX, "svc", *_parts(service=service, worker=worker), "stats"])


def stats_all(service: str = ANY) -> str:
    return "/".join(["@" + PREFIX, "svc", *_parts(service=service), "*", "stats"])


_PARAM_NAME = re.compile(r"^[A-Za-z0-9_.:+\-@,~]+$")
_PARAM_VALUE = re.compile(r"^[A-Za-z0-9_.:+\-=@,~]+$")


def selector(key: str, **params: str | int | None) -> str:
    """``key?a=1;b``: a key expression with Zenoh selector parameters (a ``None`` value gives the bare
    name, e.g. ``selector(lookup("*"), info=None)`` = ``@nabrt/brt/*/lookup?info``). Names and values
    are restricted to ``[A-Za-z0-9_.:+-@,~]`` (values may also hold ``=``; no ``; ? &`` or whitespace);
    no parameter gives ``key``."""
    out = []
    for name, value in params.items():
        if not _PARAM_NAME.match(name):
            raise KeyPartError(f"selector parameter name {name!r}")
        if value is None:
            out.append(name)
            continue
        if isinstance(value, bool) or not isinstance(value, (str, int)):
            raise KeyPartError(f"selector parameter {name}: expected a string or integer, got {value!r}")
        text = str(value)
        if not _PARAM_VALUE.match(text):
            raise KeyPartError(f"selector parameter {name}: {text!r} contains a reserved character")
        out.append(f"{name}={text}")
    return f"{key}?{';'.join(out)}" if out else key


def parse_params(text: str | None) -> dict[str, str]:
    """Selector parameters ``a=1;b`` → ``{"a": "1", "b": ""}`` (the inverse of :func:`selector`)."""
    out: dict[str, str] = {}
    for part in str(text or "").split(";"):
        if not part:
            continue
        k, _, v = part.partition("=")
        out[k] = v
    return out


def pair_key(log: str, ego: int, other: int) -> str:
    """Stable text key of an ordered (ego, other) pair of a log: the input to ``shard_of``."""
    return f"{check_part(log, 'log')}/{check_part(ego, 'ego')}/{check_part(other, 'other')}"


def track_key(log: str, track: int) -> str:
    """Stable text key of one track of a log: the input to ``shard_of``."""
    return f"{check_part(log, 'log')}/{check_part(track, 'track')}"


def ego_shard(log: str, ego: int, n_shards: int) -> int:
    """The routing shard of every pair whose ego is ``ego``: ``shard_of(track_key(log, ego))``.

    Why the ego: all pairs of one ego, its plan and the predictions of its others travel in one
    batch per frame, and a busy log still spreads over workers (one shard per ego), while a fleet
    of many logs spreads evenly over the fixed ``n_shards``."""
    return shard_of(track_key(log, ego), n_shards)


def pair_shard(log: str, ego: int, other: int, n_shards: int) -> int:
    """The shard of the pair (ego, other): its ego's (:func:`ego_shard`); ``other`` is checked only."""
    check_part(other, "other")
    return ego_shard(log, ego, n_shards)


def frame_shards(
    log: str, track_ids: Iterable[int], pairs: Iterable[tuple[int, int]], n_shards: int
) -> frozenset[int]:
    """The *active* shards of a frame: those of the pairs with their ego or their other present.

    Every such shard gets a copy of the frame, so that a worker owning it has the history of every
    track of its pairs (the predictor and the negotiation need the samples before a pair starts)."""
    ids = set(track_ids)
    return frozenset(ego_shard(log, e, n_shards) for e, o in pairs if e in ids or o in ids)


def shard_of(key: str, n_shards: int) -> int:
    """Virtual shard of ``key`` in ``[0, n_shards)``: crc32 of its UTF-8 bytes (stable everywhere)."""
    if isinstance(n_shards, bool) or not isinstance(n_shards, int) or n_shards < 1:
        raise ValueError(f"n_shards must be a positive integer, got {n_shards!r}")
    if not isinstance(key, str):
        raise TypeError(f"key must be a string, got {type(key).__name__}")
    return zlib.crc32(key.encode("utf-8")) % n_shards


def _weight(worker: str, shard: int) -> int:
    h = hashlib.blake2b(f"{worker}\x00{shard}".encode(), digest_size=8).digest()
    return int.from_bytes(h, "big")


def owner(shard: int, workers: Iterable[str], n_shards: int) -> str:
    """The worker that owns ``shard`` of ``n_shards`` among ``workers`` (:func:`assignment`).

    Raises ValueError when ``workers`` is empty (nobody is alive to own it) or ``shard`` is out of range.
    """
    if not 0 <= int(shard) < int(n_shards):
        raise ValueError(f"shard {shard} is not in [0, {n_shards})")
    return assignment(workers, n_shards)[int(shard)]


def assignment(workers: Iterable[str], n_shards: int) -> tuple[str, ...]:
    """The owner of every shard in ``[0, n_shards)``: rendezvous hashing with bounded loads.

    Each shard goes to the first worker in its rendezvous ranking (blake2b weight of (worker, shard),
    ties by name) that holds fewer than ``ceil(n_shards / len(workers))`` shards, shards taken in
    index order, so every live worker computes the same assignment and no worker holds more than one
    shard above an even split (plain rendezvous put 12–23 of 64 shards on each of 4 workers, 2–13 on
    each of 8). When a worker leaves, its shards move, and a few others (measured: at most 4 of 64
    with 4 workers, 8 with 8) move to keep the bound.
    """
    return _assignment(frozenset(workers), int(n_shards))


@functools.lru_cache(maxsize=256)
def _assignment(workers: frozenset[str], n_shards: int) -> tuple[str, ...]:
    if isinstance(n_shards, bool) or n_shards < 1:
        raise ValueError(f"n_shards must be a positive integer, got {n_shards!r}")
    if not workers:
        raise ValueError("no live workers to own the shards")
    names = sorted(workers)
    cap = -(-n_shards // len(names))
    load = dict.fromkeys(names, 0)
    out: list[str] = []
    for s in range(n_shards):
        ranked = sorted(names, key=lambda w: (_weight(w, s), w), reverse=True)
        w = next(w for w in ranked if load[w] < cap)
        load[w] += 1
        out.append(w)
    return tuple(out)


def owned_shards(worker: str, workers: Iterable[str], n_shards: int) -> frozenset[int]:
    """All shards in ``[0, n_shards)`` that ``worker`` owns among ``workers`` (it is added if missing)."""
    owners = assignment(set(workers) | {worker}, n_shards)
    return frozenset(s for s, w in enumerate(owners) if w == worker)


@dataclass(frozen=True)
class ParsedKey:
    """The parts of a stage key; fields a kind does not have are None."""

    kind: str
    run: str
    shard: int | None = None
    log: str | None = None
    track: int | None = None
    ego: int | None = None
    other: int | None = None
    seq: int | None = None


def _int(text: str, key: str) -> int:
    if not text.isdigit():
        raise KeyPartError(f"{key!r}: {text!r} is not a non-negative integer")
    return int(text)


def parse(key: str) -> ParsedKey:
    """Split a concrete frames/control/plan/pred/nego/verdict key (e.g. a sample's key). Keys of three
    parts after the kind are the routed ones (shard, log, seq); ``nego``/``verdict`` keys of four
    parts the old per-pair ones (shard, log, ego, other)."""
    parts = str(key).split("/")
    if len(parts) < 3 or parts[0] != PREFIX:
        raise KeyPartError(f"{key!r}: not a nabrt stage key")
    run, kind, rest = parts[1], parts[2], parts[3:]
    if kind == "frames" and len(rest) == 1:
        return ParsedKey(kind, run, log=rest[0])
    if kind == "control" and not rest:
        return ParsedKey(kind, run)
    if (kind == "frames" or kind in BATCH_KINDS) and len(rest) == 3:  # routed copies and batches
        return ParsedKey(kind, run, shard=_int(rest[0], key), log=rest[1], seq=_int(rest[2], key))
    if kind in ("nego", "verdict") and len(rest) == 4:
        return ParsedKey(
            kind, run, shard=_int(rest[0], key), log=rest[1], ego=_int(rest[2], key), other=_int(rest[3], key)
        )
    raise KeyPartError(f"{key!r}: not a nabrt stage key")


@dataclass(frozen=True)
class StoreQuery:
    """A concrete verdict store query key ``nabrt/<run>/verdicts/<what>[/<rest>...]``."""

    run: str
    what: str
    rest: tuple[str, ...]


def parse_store_query(key: str) -> StoreQuery | None:
    """Split a verdict store query key; ``None`` when ``key`` is not one (too short, another kind, or
    a wildcard over several runs' stores such as ``nabrt/*/verdicts/**``)."""
    parts = str(key).split("/")
    if len(parts) < 4 or parts[0] != PREFIX or parts[2] != "verdicts" or ANY in str(key):
        return None
    return StoreQuery(parts[1], parts[3], tuple(parts[4:]))
