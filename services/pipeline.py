"""The in-process pipeline: replay → predictor → negotiation → arbiter in one process, no Zenoh.

The same logic modules as the services (``services/replay/logic.py``, the predictor and negotiation
stages, ``services/arbiter/logic.py``, ``common/run_store.py``) with a local BRT lookup, so a
log gives the same verdicts here as through the distributed stack. ``nabrt eval`` calls
:func:`run_inprocess`.

Stages are pluggable objects (``PredictionStage``/``NegotiationStage`` protocols below). A stage
that is ``None`` or fails is *absent*, and the arbiter degrades per docs/DESIGN.md §2 (no prediction →
full BRT; no negotiation → prediction-based BRT) with the reason in every verdict — nothing is
ever made up in their place.

Example::

    from nabrt.common.config import load_config
    from nabrt.common.logs import load_log
    from nabrt.services.pipeline import run_inprocess, default_stages
    cfg = load_config()
    log = load_log("data/taf-bw/recorded_trackfiles/k733_2018-05-02/vehicle_tracks_000.csv")
    pred, nego = default_stages(cfg)
    result = run_inprocess(log, "auto", cfg, predictor=pred, negotiator=nego)
    print(result.summary["monitors"]["negotiation"]["breaches"])
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Protocol

from nabrt.common.config import Config
from nabrt.common.identity import pair_steps_of_frame
from nabrt.common.run_store import RunStore
from nabrt.services.arbiter.logic import Arbiter, PairStep, step_inputs, to_verdict
from nabrt.services.replay.logic import frames_of, load_pairs, plans_for_frame

if TYPE_CHECKING:
    from nabrt.brt_cache.lookup import BRTSet
    from nabrt.common.logs import Log
    from nabrt.common.messages import Verdict

__all__ = [
    "PredictionStage",
    "NegotiationStage",
    "PipelineResult",
    "run_inprocess",
    "run_fleet_inprocess",
    "default_stages",
    "LocalLookup",
    "step_inputs",
]

_log = logging.getLogger("nabrt.pipeline")


class PredictionStage(Protocol):
    """Per frame: the ``Prediction`` of every requested track it can predict (others absent)."""

    def step(self, frame: Any, tracks: Sequence[int]) -> Mapping[int, Any]: ...


class NegotiationStage(Protocol):
    """Per frame: the ``NegotiationResult`` of each present pair it can negotiate (others absent)."""

    def step(
        self,
        frame: Any,
        pairs: Sequence[tuple[int, int]],
        predictions: Mapping[int, Any],
        plans: Mapping[int, Any],
    ) -> Mapping[tuple[int, int], Any]: ...


@dataclass
class PipelineResult:
    """Verdicts in (seq, ego, other) order, the store (summary, history) and the summary dict."""

    verdicts: list[Verdict]
    store: RunStore
    summary: dict[str, Any]


class LocalLookup:
    """``BRTSet.lookup`` as the arbiter's lookup callable (same contract as the remote queryable)."""

    def __init__(self, brt: BRTSet) -> None:
        self.brt = brt

    def __call__(self, states, entry_sets, set_index):
        return self.brt.lookup(states, entry_sets, set_index)


def open_local_brt(cfg: Config) -> BRTSet:
    """The configured BRT set, built on first use (``ensure_cache``) and memory-mapped."""
    from nabrt.brt_cache.cache import ensure_cache
    from nabrt.brt_cache.lookup import BRTSet

    return BRTSet.open(ensure_cache(cfg, progress=False))


def default_stages(cfg: Config) -> tuple[PredictionStage | None, NegotiationStage | None]:
    """The shipped predictor and negotiation stages, or ``None`` for one that cannot be loaded."""
    pred = nego = None
    try:
        from nabrt.services.predictor.logic import PredictionStage as _P

        pred = _P.from_config(cfg)
    except Exception as exc:  # absent → the arbiter degrades, never fakes
        _log.warning(
            "predictor stage unavailable (%s: %s): prediction monitors fall back to the full BRT",
            type(exc).__name__,
            exc,
        )
    try:
        from nabrt.services.negotiation.logic import NegotiationStage as _N

        nego = _N.from_config(cfg)
    except Exception as exc:
        _log.warning(
            "negotiation stage unavailable (%s: %s): negotiation monitors fall back to the "
            "prediction-based BRT",
            type(exc).__name__,
            exc,
        )
    return pred, nego


def run_inprocess(
    log: Log,
    pairs: str | Sequence[tuple[int, int]],
    cfg: Config,
    *,
    run: str = "inprocess",
    predictor: PredictionStage | None = None,
    negotiator: NegotiationStage | None = None,
    brt: BRTSet | None = None,
    lookup: Callable | None = None,
    t_range_ms: tuple[int, int] | None = None,
    log_name: str | None = None,
    batch_frames: int = 1,
    progress: bool = False,
    on_verdict: Callable[[Verdict], None] | None = None,
) -> PipelineResult:
    """Verify every pair-step of ``log`` in this process.

    ``pairs``: ``"auto"``, ``"interacting"``, a pairs file, or a list of (ego, other).
    ``brt``: an open ``BRTSet`` (default: the configured cache, built if missing); ``lookup``
    overrides the lookup callable. ``t_range_ms`` keeps only frames in [t0, t1]. A stage that
    raises on a frame is treated as absent for that frame (logged, verdicts degraded).
    ``batch_frames``: consecutive frames per stage call (the same verdicts; see
    :func:`run_fleet_inprocess`, which this is for a fleet of one log).
    """
    pair_list = pairs if isinstance(pairs, str) else [[(int(e), int(o)) for e, o in pairs]]
    (result,) = run_fleet_inprocess(
        [log],
        pair_list,
        cfg,
        run=run,
        predictor=predictor,
        negotiator=negotiator,
        brt=brt,
        lookup=lookup,
        log_names=None if log_name is None else [log_name],
        t_range_ms=t_range_ms,
        progress=progress,
        on_verdict=on_verdict,
        frames_per_batch=batch_frames,
    )
    return result


def _many(stage: Any, items: list[tuple[Any, ...]]) -> list[Any]:
    """``stage.step_many(items)`` where the stage has it, else ``step`` per item, in order."""
    many = getattr(stage, "step_many", None)
    if many is not None:
        out = list(many(items))
        if len(out) != len(items):
            raise ValueError(f"step_many returned {len(out)} results for {len(items)} items")
        return out
    return [stage.step(*it) for it in items]


def run_fleet_inprocess(
    logs: Sequence[Log],
    pairs: str | Sequence[Sequence[tuple[int, int]]],
    cfg: Config,
    *,
    run: str = "inprocess",
    predictor: PredictionStage | None = None,
    negotiator: NegotiationStage | None = None,
    brt: BRTSet | None = None,
    lookup: Callable | None = None,
    log_names: Sequence[str] | None = None,
    t_range_ms: tuple[int, int] | None = None,
    progress: bool = False,
    on_verdict: Callable[[Verdict], None] | None = None,
    frames_per_batch: int = 1,
) -> list[PipelineResult]:
    """Verify every pair-step of many logs in this process, stepping them in lockstep.

    Frame ``i`` of every log that has one forms one batch: one ``step_many`` of each stage (``step``
    per item for a stage without it) and one ``Arbiter.decide`` (one lookup) for all the batch's
    pair-steps, so the per-call costs of the model forward, the negotiation kernel and the lookup
    are shared by the fleet. The stages keep their state per (run, log), so the logs do not mix,
    and each log's verdicts are those of :func:`run_inprocess` on it alone (the predictor's and the
    arbiter's rows do not depend on the batch they are in); only ``latency_ms`` differs (here per
    pair-step of the batch). ``pairs``: ``"auto"``, ``"interacting"`` or a pairs file for every log,
    or one pair list per log. ``log_names``: one name per log (default: each log's own). Returns one
    :class:`PipelineResult` per log, in the order of ``logs``.

    ``frames_per_batch`` > 1 puts that many consecutive frames of every log in one batch (the
    stages' ``step_many`` take consecutive frames of a log in order, so the verdicts are the same):
    a small fleet then still fills the batches, at the cost of latency (in-process, offline).

    A stage whose ``step_many`` raises is absent for the whole batch (every log's frames in it:
    logged, those verdicts degraded, as ``run_inprocess`` does for the one frame).
    """
    if int(frames_per_batch) < 1:
        raise ValueError(f"frames_per_batch must be >= 1, got {frames_per_batch}")
    frames_per_batch = int(frames_per_batch)
    logs = list(logs)
    if log_names is not None and len(log_names) != len(logs):
        raise ValueError(f"log_names has {len(log_names)} names for {len(logs)} logs")
    if isinstance(pairs, str):
        pair_lists = [load_pairs(lg, pairs, cfg) for lg in logs]
    else:
        pair_lists = [[(int(e), int(o)) for e, o in pl] for pl in pairs]
        if len(pair_lists) != len(logs):
            raise ValueError(f"pairs has {len(pair_lists)} pair lists for {len(logs)} logs")
    if lookup is None:
        brt = brt if brt is not None else open_local_brt(cfg)
        lookup = LocalLookup(brt)
    lattice = getattr(brt, "lattice", None) if brt is not None else None
    known = list(getattr(brt, "entries", None) or []) or None if brt is not None else None
    arbiter = Arbiter(cfg, lattice=lattice, known_entries=known)
    frames = [
        frames_of(lg, run, log_name=None if log_names is None else log_names[k], t_range_ms=t_range_ms)
        for k, lg in enumerate(logs)
    ]
    names = [
        fr[0].log
        if fr
        else ((log_names[k] if log_names is not None else None) or str(getattr(lg, "name", "log")))
        for k, (lg, fr) in enumerate(zip(logs, frames))
    ]
    if len(set(names)) != len(names):
        dup = sorted({nm for nm in names if names.count(nm) > 1})
        raise ValueError(f"two logs of one fleet run have the same name (their states would mix): {dup}")
    stores = [RunStore(run) for _ in logs]
    for store, name, pl in zip(stores, names, pair_lists):
        store.on_control(name, "start", pl)
    verdicts: list[list[Verdict]] = [[] for _ in logs]
    n_max = max((len(fr) for fr in frames), default=0)
    it: Any = range(0, n_max, frames_per_batch)
    if progress:
        from tqdm import tqdm

        it = tqdm(it, desc="verify fleet", unit="batch")
    for b in it:
        # the batch: frames b … b + frames_per_batch - 1 of every log, each log's in order
        active = [
            (k, i) for k in range(len(logs)) for i in range(b, min(b + frames_per_batch, len(frames[k])))
        ]
        present: dict[tuple[int, int], list[tuple[int, int]]] = {}
        for k, i in active:
            frame = frames[k][i]
            present[k, i] = pair_steps_of_frame((a.track_id for a in frame.agents), pair_lists[k])
            stores[k].on_frame(frame.log, frame.seq, (a.track_id for a in frame.agents))
        t0 = time.perf_counter()
        preds: dict[tuple[int, int], Mapping[int, Any]] = {ki: {} for ki in active}
        pred_note = "predictor not running"
        if predictor is not None:
            items = [(frames[k][i], sorted({o for _, o in present[k, i]})) for k, i in active]
            try:
                for ki, p in zip(active, _many(predictor, items)):
                    preds[ki] = p if present[ki] else {}
                pred_note = ""
            except Exception as exc:
                _log.warning("predictor failed on batch %d of the fleet: %s", b, exc)
                preds = {ki: {} for ki in active}
                pred_note = f"predictor failed: {type(exc).__name__}"
        t1 = time.perf_counter()
        negos: dict[tuple[int, int], Mapping[tuple[int, int], Any]] = {ki: {} for ki in active}
        nego_note = "negotiation not running"
        if negotiator is not None:
            try:
                n_items = []
                for k, i in active:
                    frame, pres = frames[k][i], present[k, i]
                    if pres:
                        plans = {p.track_id: p for p in plans_for_frame(logs[k], frame, pres, cfg)}
                        n_items.append((frame, pres, preds[k, i], plans))
                    else:
                        n_items.append((frame, [], {}, {}))
                for ki, r in zip(active, _many(negotiator, n_items)):
                    negos[ki] = r if present[ki] else {}
                nego_note = ""
            except Exception as exc:
                _log.warning("negotiation failed on batch %d of the fleet: %s", b, exc)
                negos = {ki: {} for ki in active}
                nego_note = f"negotiation failed: {type(exc).__name__}"
        t2 = time.perf_counter()
        steps: list[PairStep] = []
        owner: list[int] = []
        for k, i in active:
            if present[k, i]:
                st = step_inputs(frames[k][i], present[k, i], preds[k, i], negos[k, i], pred_note, nego_note)
                steps.extend(st)
                owner.extend([k] * len(st))
        if not steps:
            continue
        decisions = arbiter.decide(steps, lookup)
        t3 = time.perf_counter()
        per = 1000.0 / len(steps)
        lat = {
            "prediction": (t1 - t0) * per,
            "negotiation": (t2 - t1) * per,
            "arbiter": (t3 - t2) * per,
            "total": (t3 - t0) * per,
        }
        for k, d in zip(owner, decisions):
            v = to_verdict(d, run, lat, "inprocess")
            stores[k].on_verdict(v)
            verdicts[k].append(v)
            if on_verdict is not None:
                on_verdict(v)
    out = []
    for k in range(len(logs)):
        nf = len(frames[k])
        stores[k].on_control(names[k], "end", pair_lists[k], n_frames=nf, last_seq=nf - 1)
        verdicts[k].sort(key=lambda v: (v.seq, v.ego, v.other))
        out.append(PipelineResult(verdicts=verdicts[k], store=stores[k], summary=stores[k].summary()))
    return out
