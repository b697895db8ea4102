"""Identities, in one place: the monitor names, log names, (run, log) keys, pair ids, pair-steps.

* ``MONITORS``: the three monitors of every verdict, in verdict order.
* ``log_name_of(path)``: a track file's log name (``<recording>/<stem>``, ``Log.name``), and
  ``safe_log_name(name)``: the name a log goes by in frames, keys and the verdict store (replay, the
  in-process pipeline and the predictor's map table all name a log this way).
* ``run_log_key(run, log)``: the key of a log's per-run state (histories, beliefs): two runs of one
  log never mix.
* ``pair_id(log, ego, other)`` / ``parse_pair_id(text)``: ``LOG/EGO/OTHER``, the CLI and query form
  of an ordered pair.
* ``pair_steps_of_frame(track_ids, pairs)``: a *pair-step* is a frame in which both tracks of a pair
  of the run's pair list are present; this gives the pairs of one frame.

Example::

    from nabrt.common.identity import pair_id, pair_steps_of_frame, safe_log_name
    name = safe_log_name("vehicle tracks 000.csv")           # 'vehicle_tracks_000.csv'
    pair_steps_of_frame([1, 2, 5], [(1, 2), (2, 5), (3, 1)])  # [(1, 2), (2, 5)]
    pair_id(name, 1, 2)                                      # 'vehicle_tracks_000.csv/1/2'
"""

from __future__ import annotations

import re
from collections.abc import Iterable, Sequence
from pathlib import PurePath

__all__ = [
    "ID_CHARS",
    "MAX_ID_LEN",
    "MONITORS",
    "log_name_of",
    "pair_id",
    "pair_steps_of_frame",
    "parse_pair_id",
    "run_log_key",
    "safe_log_name",
]

MONITORS: tuple[str, str, str] = ("full", "prediction", "negotiation")

#: The characters of an identifier (run, log, cache id, worker name) as a regex class body, and its
#: longest length: ``common.messages`` checks identifiers against these, ``safe_log_name`` makes one.
ID_CHARS = r"A-Za-z0-9_.:+\-=@,~"
MAX_ID_LEN = 128

_UNSAFE_LOG_CHARS = re.compile(rf"[^{ID_CHARS}]")


def log_name_of(path: str | PurePath) -> str:
    """The name of a track file's log, ``<recording folder>/<file stem>`` (``Log.name``); as a key part
    it is ``safe_log_name(log_name_of(path))``."""
    p = PurePath(path)
    return f"{p.parent.name}/{p.stem}"


def safe_log_name(name: str) -> str:
    """A log name usable as a key part: anything outside [A-Za-z0-9_.:+-=@,~] becomes '_'
    (at most 128 characters; an empty name becomes ``log``)."""
    out = _UNSAFE_LOG_CHARS.sub("_", str(name))[:MAX_ID_LEN]
    return out or "log"


def run_log_key(run: str, log: str) -> str:
    """The key of one log's state within one run (``run`` may be empty: a frame without a run)."""
    return f"{run}\x00{log}"


def pair_id(log: str, ego: int, other: int) -> str:
    """``LOG/EGO/OTHER`` — the CLI and query form of a pair."""
    return f"{log}/{int(ego)}/{int(other)}"


def parse_pair_id(text: str) -> tuple[str, int, int]:
    """Inverse of :func:`pair_id`; ``ValueError`` with a clear message otherwise."""
    parts = text.strip().split("/")
    if len(parts) != 3 or not parts[0]:
        raise ValueError(f"pair must be LOG/EGO/OTHER, got {text!r}")
    try:
        ego, other = int(parts[1]), int(parts[2])
    except ValueError:
        raise ValueError(f"pair must be LOG/EGO/OTHER with integer track ids, got {text!r}") from None
    if ego < 0 or other < 0 or ego == other:
        raise ValueError(f"pair {text!r}: track ids must be distinct and non-negative")
    return parts[0], ego, other


def pair_steps_of_frame(track_ids: Iterable[int], pairs: Sequence[tuple[int, int]]) -> list[tuple[int, int]]:
    """The pairs of ``pairs`` whose two tracks are both present in a frame with ``track_ids``
    (in ``pairs`` order)."""
    present = {int(t) for t in track_ids}
    return [(int(e), int(o)) for e, o in pairs if int(e) in present and int(o) in present]
