"""``--pairs interacting`` never drops a pair whose boxes touch (issue 19): on every shipped real log
(data/taf-bw) and every simulated one (data/sumo-scenarios), geometry only (no BRT)."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from nabrt.common.logs import load_log
from nabrt.common.pairs import _runs, extract_pairs
from nabrt.services.evaluation.metrics import pair_ground_truth

DATA = Path(__file__).resolve().parents[1] / "data"
LOGS = sorted(DATA.glob("taf-bw/recorded_trackfiles/*/vehicle_tracks_*.csv")) + sorted(
    DATA.glob("sumo-scenarios/recorded_trackfiles/*/vehicle_tracks_*.csv")
)


def _touching(log) -> set[tuple[int, int]]:
    """Ordered pairs whose boxes overlap at a shared timestamp while within 30 m (any overlap time)."""
    out = set()
    for p in extract_pairs(log, interacting=False, min_overlap_s=0.0):
        if pair_ground_truth(log.tracks[p.ego], log.tracks[p.other], p.t_start_ms, p.t_end_ms).collided:
            out.add((p.ego, p.other))
    return out


def test_the_data_is_there():
    # the shipped sets: 26 TAF-BW files and 11 simulated ones (a missing folder must not pass silently)
    assert sum("taf-bw" in str(p) for p in LOGS) >= 26
    assert sum("sumo-scenarios" in str(p) for p in LOGS) >= 11


@pytest.mark.parametrize("path", LOGS, ids=lambda p: f"{p.parent.name}/{p.stem}")
def test_every_touching_pair_is_interacting(path):
    log = load_log(path)
    touching = _touching(log)
    kept = {(p.ego, p.other) for p in extract_pairs(log, interacting=True)}
    missing = sorted(touching - kept)
    assert not missing, f"{path.name}: touching pairs dropped by --pairs interacting: {missing}"


def test_the_contact_rule_is_what_keeps_them(monkeypatch):
    # not vacuous: this roundabout log has touching pairs that the crossing/merge rule alone drops
    # (rear-ends and same-path conflicts); without the contact rule the check above fails here
    import nabrt.common.pairs as pairs

    log = load_log(DATA / "sumo-scenarios/recorded_trackfiles/sumo_roundabout/vehicle_tracks_000.csv")
    touching = _touching(log)
    assert len(touching) >= 4
    assert touching <= {(p.ego, p.other) for p in extract_pairs(log, interacting=True)}
    monkeypatch.setattr(pairs, "_come_close", lambda *a, **k: False)
    without = {(p.ego, p.other) for p in extract_pairs(log, interacting=True)}
    assert touching - without
    with pytest.raises(ValueError):
        extract_pairs(log, contact_m=math.nan)


def test_runs_match_a_plain_loop():
    rng = np.random.default_rng(3)

    def reference(mask, t, gap):
        out, start = [], None
        for i in range(len(mask)):
            if mask[i] and start is not None and t[i] - t[i - 1] > gap:
                out.append((start, i))
                start = i
            elif mask[i] and start is None:
                start = i
            elif not mask[i] and start is not None:
                out.append((start, i))
                start = None
        if start is not None:
            out.append((start, len(mask)))
        return out

    for _ in range(200):
        n = int(rng.integers(0, 40))
        mask = rng.random(n) < 0.6
        t = np.cumsum(rng.choice([100, 100, 100, 400], size=n)).astype(float)
        assert _runs(mask, t, 250.0) == reference(mask, t, 250.0)
