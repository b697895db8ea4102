"""Waiting in tests: poll a condition until a deadline, never sleep a fixed time for it.

A deadline here guards against a hang, not against a busy machine: make it generous (the suite must
pass at a load of 11-13 on two cores), because a condition that holds returns at once anyway.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import TYPE_CHECKING, TypeVar

if TYPE_CHECKING:
    import zenoh

T = TypeVar("T")

#: how long a test waits for something that takes milliseconds on an idle machine (s)
GENEROUS_S = 60.0


def wait_until(
    predicate: Callable[[], T],
    timeout_s: float = GENEROUS_S,
    what: str = "the condition",
    interval_s: float = 0.02,
) -> T:
    """Poll ``predicate()`` until it returns a truthy value (returned) or ``timeout_s`` passes
    (``AssertionError`` naming ``what``). The predicate is always tried once more at the deadline."""
    deadline = time.monotonic() + timeout_s
    while True:
        value = predicate()
        if value:
            return value
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout_s:.0f} s waiting for {what}")
        time.sleep(interval_s)


def _matching(entity: zenoh.Publisher | zenoh.Querier) -> bool:
    # zenoh 1.10 returns a MatchingStatus (``.matching``), its stubs say bool (NOTES.md)
    status = entity.matching_status
    return bool(getattr(status, "matching", status))


def wait_subscribed(session: zenoh.Session, key: str, timeout_s: float = GENEROUS_S) -> None:
    """Until a subscriber matching ``key`` is known to ``session`` (a put from it reaches one)."""
    pub = session.declare_publisher(key)
    try:
        wait_until(lambda: _matching(pub), timeout_s, f"a subscriber on {key}")
    finally:
        pub.undeclare()


def wait_queryable(session: zenoh.Session, key: str, timeout_s: float = GENEROUS_S) -> None:
    """Until a queryable matching ``key`` is known to ``session`` (a get from it reaches one)."""
    querier = session.declare_querier(key)
    try:
        wait_until(lambda: _matching(querier), timeout_s, f"a queryable on {key}")
    finally:
        querier.undeclare()
