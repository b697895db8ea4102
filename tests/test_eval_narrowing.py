"""metrics.negotiation_narrowing reads the union of the kept entries (the recorded negotiation
result), not the verdict's ``entries``, which holds only the entry that gave the minimum."""

from __future__ import annotations

from dataclasses import dataclass, field

import pytest

from nabrt.brt_cache.lattice import Lattice
from nabrt.services.evaluation.metrics import negotiation_narrowing


@dataclass
class MV:
    monitor: str
    entries: tuple
    reason: str = ""
    breach: bool = False


@dataclass
class V:
    timestamp_ms: int
    monitors: tuple


@dataclass
class Nego:
    entries: tuple
    kept: tuple = (1, 2, 3)
    degraded: str = ""


@dataclass
class Run:
    verdicts: dict
    negotiations: dict = field(default_factory=dict)


LAT = Lattice((-5.0, -3.0, -1.0, 1.0, 3.0), 0.5, (-5.0, 3.0), 0.52)


def _step(t, pred, nego_min, union):
    v = V(t, (MV("full", ("full",)), MV("prediction", pred), MV("negotiation", nego_min)))
    return v, {(1, 2): Nego(union)}


def test_the_union_decides_not_the_minimising_entry():
    # the verdict's negotiation entry is the minimising one, [-5, -3]; the union reaches +3 like the
    # prediction: the union's upper end is NOT below the prediction's
    v1, n1 = _step(100, ("a-5.00:+3.00",), ("a-5.00:-3.00",), ("a-5.00:-3.00", "a-1.00:+3.00"))
    # here the whole union stays below +1: narrower and below
    v2, n2 = _step(200, ("a-5.00:+3.00",), ("a-5.00:-3.00",), ("a-5.00:-3.00", "a-3.00:+1.00"))
    run = Run({(1, 2): [v1, v2]}, {100: n1, 200: n2})
    out = negotiation_narrowing([run], LAT)
    assert out["steps_compared"] == 2
    assert out["upper_end_below_prediction"] == 1
    assert out["narrower"] == 1 and out["not_narrower"] == 1
    assert out["union_upper_end_mps2"]["median"] == pytest.approx(2.0)


def test_unrecorded_degraded_or_unknown_steps_are_not_compared():
    v1, _ = _step(100, ("a-5.00:+3.00",), ("a-5.00:-3.00",), ())
    v2, n2 = _step(200, ("a-5.00:+3.00",), ("a-5.00:-3.00",), ("a-5.00:-3.00",))
    n2[(1, 2)].degraded = "no prediction"
    v3, n3 = _step(300, ("a-5.00:+3.00",), ("pb0.deadbeef",), ("pb0.deadbeef",))
    run = Run({(1, 2): [v1, v2, v3]}, {200: n2, 300: n3})
    out = negotiation_narrowing([run], LAT)
    assert out["steps_compared"] == 0 and out["steps_not_compared"] == 3
    assert out["steps_unknown_entry"] == 1

    class Families:  # a profile-band family read by its acceleration hull
        def hull(self, e):
            if not e.startswith("pb"):
                raise ValueError(e)
            return (-5.0, 0.5)

    out = negotiation_narrowing([run], LAT, Families())
    assert out["steps_compared"] == 1 and out["upper_end_below_prediction"] == 1
