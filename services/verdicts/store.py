"""The verdict store's runs: :class:`VerdictStore` keeps a :class:`~common.run_store.RunStore` per
run id (the bookkeeping and summary live in ``common/run_store.py``), at most ``max_runs`` in memory.

With a database (:class:`services.verdicts.db.VerdictDB`) every input is also written to the run's
file, a run that is not in memory (evicted, or held by an earlier store process) is read back from
its file when asked for, and nothing is forgotten; without one, the oldest run beyond ``max_runs``
is forgotten. The queryable around it is ``services/verdicts/service.py``.
"""

from __future__ import annotations

import logging
from collections import OrderedDict

from nabrt.common.run_store import RunStore
from nabrt.services.verdicts.db import RunDB, VerdictDB

__all__ = ["RunStore", "VerdictStore"]

_log = logging.getLogger("nabrt.verdicts")


class VerdictStore:
    """Runs by id, at most ``max_runs`` in memory; written through to ``db`` when given."""

    def __init__(self, max_runs: int = 64, max_history: int = 100_000, db: VerdictDB | None = None) -> None:
        self.max_runs = max_runs
        self.max_history = max_history
        self.db = db
        self.runs: OrderedDict[str, RunStore] = OrderedDict()
        self._files: dict[str, RunDB] = {}

    def run(self, run: str, create: bool = True) -> RunStore | None:
        """The run (read back from its file when it has one), created when ``create``; else None."""
        st = self.runs.get(run)
        if st is not None:
            self.runs.move_to_end(run)
            return st
        if self.db is not None and self.db.exists(run):
            f = self.db.open(run)
            st = RunStore(run, self.max_history)
            try:
                n = f.load_into(st)
            except BaseException:
                f.close()
                raise
            _log.info("run %s: %d verdicts read back from %s", run, n, f.path)
            self._files[run] = f
        elif create:
            st = RunStore(run, self.max_history)
            if self.db is not None:
                self._files[run] = self.db.open(run)
        else:
            return None
        self.runs[run] = st
        while len(self.runs) > self.max_runs:
            old, _ = self.runs.popitem(last=False)
            f_old = self._files.pop(old, None)
            if f_old is not None:
                f_old.close()
        return st

    def file(self, run: str) -> RunDB | None:
        """The open database file of a run in memory (None without a database)."""
        return self._files.get(run)

    def reset(self, run: str) -> RunStore:
        """Drop everything of ``run`` (memory and file) and start it empty."""
        st = RunStore(run, self.max_history)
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
        return sum(f.flush() for f in self._files.values())

    def close(self) -> None:
        for f in self._files.values():
            f.close()
        self._files.clear()
