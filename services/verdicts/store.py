"""The verdict store's runs: :class:`VerdictStore` keeps a :class:`~common.run_store.RunStore` per
run id (the bookkeeping and summary live in ``common/run_store.py``), the oldest forgotten beyond
``max_runs``. The queryable around it is ``services/verdicts/service.py``.
"""

from __future__ import annotations

from collections import OrderedDict

from nabrt.common.run_store import RunStore

__all__ = ["RunStore", "VerdictStore"]


class VerdictStore:
    """Runs by id, the oldest forgotten beyond ``max_runs``."""

    def __init__(self, max_runs: int = 64, max_history: int = 100_000) -> None:
        self.max_runs = max_runs
        self.max_history = max_history
        self.runs: OrderedDict[str, RunStore] = OrderedDict()

    def run(self, run: str, create: bool = True) -> RunStore | None:
        st = self.runs.get(run)
        if st is None and create:
            st = self.runs[run] = RunStore(run, self.max_history)
            while len(self.runs) > self.max_runs:
                self.runs.popitem(last=False)
        return st
