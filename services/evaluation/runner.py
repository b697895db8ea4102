"""The paper's experiment on any log: verify every pair with the three monitors, then measure.

Both cars execute their logged motion (paper Sec. IV); each monitor's verdicts per pair-step come
from the in-process pipeline (``services.pipeline.run_inprocess``) or from the distributed stack
(``services.evaluation.stack``), and are turned into the per-pair results of
``services.evaluation.metrics``. The stages are wrapped in :class:`Recorder` so that the
predictions and negotiation results of the run are kept for the figures (BRT projections, belief)
and for the closed-loop counterfactual, which must reuse exactly what the monitors saw.
"""

from __future__ import annotations

import logging
import time
from collections import defaultdict
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

from nabrt.common.config import Config
from nabrt.services.evaluation.metrics import PairResult, evaluate_pair

if TYPE_CHECKING:
    from nabrt.brt_cache.lookup import BRTSet
    from nabrt.common.logs import Log
    from nabrt.common.messages import Verdict

__all__ = ["Recorder", "LogRun", "results_from_verdicts", "evaluate_log_inprocess", "group_verdicts"]

_log = logging.getLogger("nabrt.eval")


class Recorder:
    """A pipeline stage that passes through to ``stage`` and keeps its outputs by timestamp (ms)."""

    def __init__(self, stage: Any) -> None:
        self.stage = stage
        self.out: dict[int, dict[Any, Any]] = {}

    def step(self, frame: Any, *args: Any) -> Mapping[Any, Any]:
        res = self.stage.step(frame, *args)
        self._keep(frame, res)
        return res

    def step_many(self, items: list[tuple[Any, ...]]) -> list[Mapping[Any, Any]]:
        """The stage's ``step_many`` (``step`` per item without it), every item's outputs kept."""
        many = getattr(self.stage, "step_many", None)
        out = list(many(items)) if many is not None else [self.stage.step(*it) for it in items]
        for it, res in zip(items, out):
            self._keep(it[0], res)
        return out

    def _keep(self, frame: Any, res: Mapping[Any, Any]) -> None:
        self.out.setdefault(int(frame.timestamp_ms), {}).update(dict(res))

    def __getattr__(self, name: str) -> Any:  # anything else the pipeline asks of the stage
        return getattr(self.stage, name)


@dataclass
class LogRun:
    """One log's verification: verdicts per pair, the recorded stage outputs, the per-pair results."""

    log: Log
    name: str
    pairs: list[tuple[int, int]]
    verdicts: dict[tuple[int, int], list[Verdict]]
    results: list[PairResult]
    predictions: dict[int, dict[int, Any]] = field(default_factory=dict)
    negotiations: dict[int, dict[tuple[int, int], Any]] = field(default_factory=dict)
    wall_s: float = 0.0
    pipeline_summary: dict[str, Any] = field(default_factory=dict)

    @classmethod
    def from_verdicts(
        cls,
        log: Log,
        name: str,
        pairs: list[tuple[int, int]],
        verdicts: dict[tuple[int, int], list[Verdict]],
        *,
        predictions: dict[int, dict[int, Any]],
        negotiations: dict[int, dict[tuple[int, int], Any]],
        wall_s: float,
        pipeline_summary: dict[str, Any],
    ) -> LogRun:
        """The run with its per-pair results (:func:`results_from_verdicts`) beside the recorded
        stage outputs, the wall time and the pipeline's summary."""
        return cls(
            log=log,
            name=name,
            pairs=pairs,
            verdicts=verdicts,
            results=results_from_verdicts(log, name, pairs, verdicts),
            predictions=predictions,
            negotiations=negotiations,
            wall_s=wall_s,
            pipeline_summary=pipeline_summary,
        )


def group_verdicts(verdicts: Sequence[Verdict]) -> dict[tuple[int, int], list[Verdict]]:
    """Verdicts per (ego, other), each list in timestamp order."""
    out: dict[tuple[int, int], list[Verdict]] = defaultdict(list)
    for v in verdicts:
        out[(int(v.ego), int(v.other))].append(v)
    for k in out:
        out[k].sort(key=lambda v: (int(v.timestamp_ms), int(v.seq)))
    return dict(out)


def results_from_verdicts(
    log: Log,
    name: str,
    pairs: Sequence[tuple[int, int]],
    by_pair: Mapping[tuple[int, int], Sequence[Verdict]],
) -> list[PairResult]:
    """Per-pair results; the ground-truth window is the span of the pair's verified steps.

    A pair with no verdict at all (never co-present in the replayed window) is left out: there is
    nothing to measure.
    """
    out = []
    for ego, other in pairs:
        vs = by_pair.get((ego, other), [])
        if not vs:
            continue
        t0, t1 = int(vs[0].timestamp_ms), int(vs[-1].timestamp_ms)
        out.append(evaluate_pair(name, ego, other, log.tracks[ego], log.tracks[other], vs, t0, t1))
    return out


def evaluate_log_inprocess(
    log: Log,
    pairs: str | Sequence[tuple[int, int]],
    cfg: Config,
    *,
    brt: BRTSet,
    predictor: Any,
    negotiator: Any,
    t_range_ms: tuple[int, int] | None = None,
    progress: bool = False,
    run: str = "eval",
) -> LogRun:
    """Verify one log in this process (``services.pipeline.run_inprocess``) and measure it."""
    from nabrt.common.identity import safe_log_name
    from nabrt.services.pipeline import run_inprocess
    from nabrt.services.replay.logic import load_pairs

    pair_list = (
        load_pairs(log, pairs, cfg) if isinstance(pairs, str) else [(int(e), int(o)) for e, o in pairs]
    )
    rec_p = Recorder(predictor) if predictor is not None else None
    rec_n = Recorder(negotiator) if negotiator is not None else None
    t0 = time.perf_counter()
    res = run_inprocess(
        log,
        pair_list,
        cfg,
        run=run,
        predictor=rec_p,
        negotiator=rec_n,
        brt=brt,
        t_range_ms=t_range_ms,
        progress=progress,
    )
    wall = time.perf_counter() - t0
    name = safe_log_name(log.name)
    return LogRun.from_verdicts(
        log,
        name,
        pair_list,
        group_verdicts(res.verdicts),
        predictions=rec_p.out if rec_p else {},
        negotiations=rec_n.out if rec_n else {},
        wall_s=wall,
        pipeline_summary=res.summary,
    )
