"""One run's bookkeeping: what was expected, what arrived, and the per-run summary.

Shared by the verdict store (``services/verdicts``), ``nabrt replay --wait`` (which counts what it
sees on its own when the store cannot be reached) and the in-process pipeline, so all three count
and summarise a run the same way. A pair-step is *expected* when a frame of the run contains both tracks of a
pair of the run's pair list (``RunControl`` start); it is *verified* when a ``Verdict`` for it
arrived. ``missing`` = expected − verified; nothing is inferred from a verdict alone, so a step that
was published but never verified always shows up as missing.

Summary keys (``nabrt verdicts --summary``): ``run``, ``logs``, ``pairs``, ``steps`` (expected
pair-steps), ``verified``, ``missing``, ``ended`` (every log's end marker seen), ``degraded`` (pair-
steps with any degraded monitor), ``monitors`` = {name: {``verdicts``, ``breaches``, ``degraded``,
``outside_grid``}}, ``latency_ms`` = {stage: {``p50``, ``p99``, ``max``}}, and
``rejected_untrusted`` (verdicts the verdict store ignored: their worker was not a live arbiter).
"""

from __future__ import annotations

from collections import deque
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np

from nabrt.common.identity import MONITORS, pair_steps_of_frame

if TYPE_CHECKING:
    from nabrt.common.messages import Verdict

__all__ = ["RunStore"]


@dataclass
class _LogState:
    pairs: tuple[tuple[int, int], ...] = ()
    pairset: frozenset[tuple[int, int]] = frozenset()
    expected: dict[tuple[int, int], set[int]] = field(default_factory=dict)  # pair → seqs
    verified: dict[tuple[int, int], dict[int, Any]] = field(default_factory=dict)  # pair → seq → Verdict
    ended: bool = False
    n_frames: int = 0
    last_seq: int = -1
    frames_seen: dict[int, tuple[int, ...]] = field(default_factory=dict)  # seq → track ids
    # seq → pairs present (``on_steps``: a PlanBatch's ``pairs``; the sharded verdict store's input)
    steps_seen: dict[int, set[tuple[int, int]]] = field(default_factory=dict)
    # kept as the inputs come, so that summaries and the replay's wait never scan every step
    missing: set[tuple[int, int, int]] = field(default_factory=set)  # (ego, other, seq) expected, unverified
    n_expected: int = 0
    n_verified: int = 0  # distinct (pair, seq) with a verdict, expected or not

    def expect(self, pair: tuple[int, int], seq: int) -> bool:
        """Mark the pair-step expected; False if it already was."""
        seqs = self.expected.setdefault(pair, set())
        if seq in seqs:
            return False
        seqs.add(seq)
        self.n_expected += 1
        if seq not in self.verified.get(pair, {}):
            self.missing.add((pair[0], pair[1], seq))
        return True


class RunStore:
    """Everything known about one run: expectations from frames and pairs, verdicts as they arrive.

    ``history`` keeps at most ``max_history`` verdicts per pair (oldest dropped from memory, but
    counted): counts never depend on what is kept.
    """

    def __init__(self, run: str, max_history: int = 100_000) -> None:
        self.run = run
        self.max_history = max_history
        self.logs: dict[str, _LogState] = {}
        self.counts = {m: {"verdicts": 0, "breaches": 0, "degraded": 0, "outside_grid": 0} for m in MONITORS}
        self.degraded_steps = 0
        self.duplicates = 0
        self.latencies: dict[str, deque] = {}
        self.latest: dict[tuple[str, int, int], Verdict] = {}
        self._history: dict[tuple[str, int, int], deque] = {}
        self.claims: dict[str, str] = {}  # log -> id of the replay that claimed it (verdict store)
        self.rejected_untrusted = 0

    # -- inputs -------------------------------------------------------------------------------
    def _log(self, log: str) -> _LogState:
        return self.logs.setdefault(log, _LogState())

    def add_log(self, log: str) -> None:
        """Know ``log`` as part of the run before any marker or frame of it (a verdict store claim)."""
        self._log(log)

    def on_control(
        self, log: str, kind: str, pairs: Sequence[tuple[int, int]], n_frames: int = 0, last_seq: int = -1
    ) -> None:
        """A RunControl: ``start`` sets the pair list, ``end`` marks the log as complete."""
        st = self._log(log)
        new_pairs = tuple((int(e), int(o)) for e, o in pairs) if (kind == "start" or pairs) else None
        if kind == "end":
            st.ended = True
            st.n_frames, st.last_seq = int(n_frames), int(last_seq)
        if new_pairs is not None and new_pairs != st.pairs:
            # frames may have arrived before the marker (separate subscriber threads): count them now
            st.pairs = new_pairs
            st.pairset = frozenset(new_pairs)
            st.expected, st.missing, st.n_expected = {}, set(), 0
            for seq, ids in st.frames_seen.items():
                for pair in pair_steps_of_frame(ids, st.pairs):
                    st.expect(pair, seq)
            for seq, present in st.steps_seen.items():
                for pair in sorted(present):
                    if pair in st.pairset:
                        st.expect(pair, seq)

    def on_frame(self, log: str, seq: int, track_ids: Iterable[int]) -> int:
        """Record the pair-steps a frame makes expected; returns how many (0 for a repeated frame)."""
        st = self._log(log)
        if seq in st.frames_seen:
            return 0
        ids = tuple(int(t) for t in track_ids)
        st.frames_seen[int(seq)] = ids
        track_ids = ids
        n = 0
        for pair in pair_steps_of_frame(track_ids, st.pairs):
            n += int(st.expect(pair, int(seq)))
        return n

    def on_steps(self, log: str, seq: int, pairs: Iterable[tuple[int, int]]) -> int:
        """Record pair-steps known to be expected at ``seq`` (both cars in the frame), e.g. a shard's
        ``PlanBatch.pairs``, instead of deriving them from the frame; repeats and resends add only
        what is new. Pairs outside a known pair list are a ValueError (nothing recorded). Returns how
        many steps became expected (0 while the pair list is not known: counted when it comes)."""
        st = self._log(log)
        ps = [(int(e), int(o)) for e, o in pairs]
        if st.pairs:
            bad = [p for p in ps if p not in st.pairset]
            if bad:
                raise ValueError(f"log {log!r} seq {seq}: pairs {bad[:3]} are not in the run's pair list")
        seq = int(seq)
        seen = st.steps_seen.setdefault(seq, set())
        n = 0
        for pair in ps:
            if pair in seen:
                continue
            seen.add(pair)
            if st.pairs:
                n += int(st.expect(pair, seq))
        return n

    def on_verdict(self, verdict: Verdict) -> bool:
        """Store one Verdict; a repeated (pair, seq) replaces the earlier one without recounting."""
        st = self._log(verdict.log)
        pair = (int(verdict.ego), int(verdict.other))
        seqs = st.verified.setdefault(pair, {})
        key = (verdict.log, pair[0], pair[1])
        repeated = verdict.seq in seqs
        seqs[verdict.seq] = _Slim.of(verdict)
        prev = self.latest.get(key)
        if prev is None or verdict.seq >= prev.seq:
            self.latest[key] = verdict
        hist = self._history.setdefault(key, deque(maxlen=self.max_history))
        hist.append(verdict)
        if repeated:
            self.duplicates += 1
            return False
        st.n_verified += 1
        st.missing.discard((pair[0], pair[1], int(verdict.seq)))
        any_degraded = False
        for m in verdict.monitors:
            c = self.counts.get(m.monitor)
            if c is None:
                continue
            c["verdicts"] += 1
            c["breaches"] += int(bool(m.breach))
            c["degraded"] += int(bool(m.degraded))
            c["outside_grid"] += int("outside grid" in m.reason)
            any_degraded |= bool(m.degraded)
        self.degraded_steps += int(any_degraded)
        for stage, ms in dict(verdict.latency_ms).items():
            self.latencies.setdefault(stage, deque(maxlen=200_000)).append(float(ms))
        return True

    # -- queries ------------------------------------------------------------------------------
    def expected_steps(self) -> int:
        return sum(st.n_expected for st in self.logs.values())

    def missing(self, limit: int | None = None) -> list[tuple[str, int, int, int]]:
        """(log, ego, other, seq) of every expected pair-step without a verdict (logs in arrival order,
        then by pair and seq; the first ``limit``). Costs what is missing, not what was expected."""
        out: list[tuple[str, int, int, int]] = []
        for log, st in self.logs.items():
            out.extend((log, e, o, s) for e, o, s in sorted(st.missing))
            if limit is not None and len(out) >= limit:
                return out[:limit]
        return out

    def missing_count(self) -> int:
        """How many expected pair-steps lack a verdict (kept as inputs come: O(logs))."""
        return sum(len(st.missing) for st in self.logs.values())

    def complete(self) -> bool:
        """Every log ended, and every expected pair-step has its verdict."""
        return bool(self.logs) and all(st.ended for st in self.logs.values()) and self.missing_count() == 0

    def history(self, log: str, ego: int, other: int) -> list[Verdict]:
        return list(self._history.get((log, int(ego), int(other)), ()))

    def knows_pair(self, log: str, ego: int, other: int) -> bool:
        """Whether (ego, other) is a pair of ``log``'s pair list (True while the list is not known)."""
        st = self.logs.get(log)
        return st is None or not st.pairs or (int(ego), int(other)) in st.pairset

    def pairs(self) -> list[tuple[str, int, int]]:
        return [(log, e, o) for log, st in self.logs.items() for e, o in st.pairs]

    def summary(self) -> dict[str, Any]:
        lat = {}
        for stage, xs in self.latencies.items():
            a = np.asarray(xs, dtype=np.float64)
            if a.size:
                lat[stage] = {
                    "p50": float(np.percentile(a, 50)),
                    "p99": float(np.percentile(a, 99)),
                    "max": float(a.max()),
                    "n": int(a.size),
                }
        verified = sum(st.n_verified for st in self.logs.values())
        return {
            "run": self.run,
            "logs": sorted(self.logs),
            "pairs": sum(len(st.pairs) for st in self.logs.values()),
            "steps": self.expected_steps(),
            "verified": verified,
            "missing": self.missing_count(),
            "ended": bool(self.logs) and all(st.ended for st in self.logs.values()),
            "degraded": self.degraded_steps,
            "duplicates": self.duplicates,
            "rejected_untrusted": self.rejected_untrusted,
            "monitors": {m: dict(c) for m, c in self.counts.items()},
            "latency_ms": lat,
        }


class _Slim:
    """What the store keeps per verified step beyond the history (seq only, to test presence)."""

    __slots__ = ("seq",)

    def __init__(self, seq: int) -> None:
        self.seq = seq

    @classmethod
    def of(cls, verdict: Verdict) -> _Slim:
        return cls(int(verdict.seq))
