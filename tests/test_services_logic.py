"""Pure logic of the services: arbiter fail-safe decisions, verdict store, replay helpers."""

from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np
import pytest

from nabrt.brt_cache.lattice import FULL, Lattice
from nabrt.common.config import load_config
from nabrt.common.identity import pair_id, pair_steps_of_frame, parse_pair_id
from nabrt.common.run_store import RunStore
from nabrt.services.arbiter.logic import MONITORS, NO_LOOKUP_VALUE, Arbiter, PairStep, to_verdict
from nabrt.services.replay.logic import ReplayError, Window, load_pairs, parse_speed, plan_for

CFG = load_config(env={})


class DiscLookup:
    """A test double of the lookup contract: V = |(x, y)| - r(entry), grid |x| <= 15, |y| <= 10.

    Each entry has its own radius so the test can see which entry set a monitor used.
    """

    def __init__(self, radius: dict[str, float], fail: Exception | None = None, nan: bool = False):
        self.radius, self.fail, self.nan, self.calls = radius, fail, nan, []

    def __call__(self, states, entry_sets, set_index):
        self.calls.append((np.array(states), [tuple(e) for e in entry_sets], np.array(set_index)))
        if self.fail is not None:
            raise self.fail
        d = np.hypot(states[:, 0], states[:, 1]).astype(np.float64)
        vals, used = [], []
        for i, si in enumerate(set_index):
            rs = [self.radius.get(e, 0.0) for e in entry_sets[si]]
            k = int(np.argmax(rs))
            vals.append(d[i] - rs[k])
            used.append(k)
        vals = np.asarray(vals)
        if self.nan:
            vals[:] = np.nan
        return SimpleNamespace(
            values=vals,
            gradients=np.tile([1.0, 0, 0, 0, 0], (len(vals), 1)),
            in_grid=(np.abs(states[:, 0]) <= 15) & (np.abs(states[:, 1]) <= 10),
            entry_used=np.asarray(used),
        )


def never_safe(states, cfg, a_h_max):
    return np.zeros(len(states), dtype=bool)


def always_safe(states, cfg, a_h_max):
    return np.ones(len(states), dtype=bool)


def zero_control(states, grads, cfg):
    return np.tile([1.0, 0.0], (len(states), 1))


def make_arbiter(outside=never_safe, known=None):
    return Arbiter(
        CFG,
        Lattice.from_config(CFG),
        known_entries=known,
        outside_grid_safe=outside,
        safety_control=zero_control,
    )


def prediction(t_ms=1000, a=(-1.0, 0.5), w=(0.0, 0.0), degraded=""):
    path = np.stack([np.linspace(0, 40, 30), np.zeros(30)], axis=1)
    return SimpleNamespace(
        timestamp_ms=t_ms, path_xy=path, a_bound_mps2=a, omega_bound_radps=w, degraded=degraded
    )


def negotiation(t_ms=1000, entries=("a-1.00:+0.00",), degraded=""):
    return SimpleNamespace(timestamp_ms=t_ms, entries=entries, degraded=degraded)


def step(ego=(0.0, 0.0, 0.0, 5.0), other=(8.0, 0.5, 0.0, 4.0), pred=None, nego=None, t_ms=1000):
    return PairStep(
        log="L",
        ego=1,
        other=2,
        seq=3,
        timestamp_ms=t_ms,
        ego_state=ego,
        other_state=other,
        prediction=pred,
        negotiation=nego,
    )


#: the prediction's entry: its bound a in [-1, 0.5] rounds outward onto the 1 m/s^2 lattice and its omega
#: bound 0 onto the smallest omega level of the default configuration's lattice (0.1 rad/s)
PRED = "a-1.00:+1.00w0.10"
RADII = {FULL: 10.0, PRED: 6.0, "a-1.00:+0.00": 4.0}


def by_name(decision):
    return {m.monitor: m for m in decision.monitors}


def test_all_inputs_present_uses_each_monitors_own_entries():
    lk = DiscLookup(RADII)
    d = by_name(make_arbiter().decide([step(pred=prediction(), nego=negotiation())], lk)[0])
    assert d["full"].entries == (FULL,)
    # prediction bound a in [-1, 0.5], omega 0 rounds outward onto the lattice (PRED)
    assert CFG.cache.omega_levels_radps[0] == 0.1 and CFG.cache.omega_margin_radps == 0.5
    assert d["prediction"].entries == (PRED,)
    assert d["negotiation"].entries == ("a-1.00:+0.00",)
    assert not any(m.degraded for m in d.values())
    assert d["full"].breach and d["full"].value < 0  # inside the radius-10 disc
    assert not d["negotiation"].breach and d["negotiation"].value > 0
    assert len(lk.calls) == 1  # one batched lookup per decide


def test_missing_negotiation_falls_back_to_prediction_brt_and_says_so():
    d = by_name(make_arbiter().decide([step(pred=prediction(), nego=None)], DiscLookup(RADII))[0])
    assert d["negotiation"].entries == d["prediction"].entries == (PRED,)
    assert d["negotiation"].degraded and "prediction-based" in d["negotiation"].reason
    assert d["negotiation"].value == pytest.approx(d["prediction"].value)
    assert not d["prediction"].degraded


def test_missing_prediction_falls_back_to_full_brt():
    d = by_name(make_arbiter().decide([step(pred=None, nego=negotiation())], DiscLookup(RADII))[0])
    for name in ("prediction", "negotiation"):
        assert d[name].entries == (FULL,) and d[name].degraded and "full BRT" in d[name].reason
        assert d[name].breach  # the full disc covers the other car


@pytest.mark.parametrize(
    "bad_pred",
    [
        prediction(t_ms=900),  # stale
        prediction(a=(float("nan"), 1.0)),  # NaN bound
        SimpleNamespace(timestamp_ms=1000),  # malformed
        prediction(t_ms=1000, a=(1.0, -1.0)),  # inverted
    ],
)
def test_unusable_prediction_is_treated_as_missing(bad_pred):
    d = by_name(make_arbiter().decide([step(pred=bad_pred, nego=negotiation())], DiscLookup(RADII))[0])
    assert d["prediction"].entries == (FULL,) and d["prediction"].degraded


def test_unknown_or_stale_negotiation_entries_fall_back():
    arb = make_arbiter(known=list(RADII))
    for nego in (negotiation(entries=("a+9.00:+9.50",)), negotiation(t_ms=1), negotiation(entries=())):
        d = by_name(arb.decide([step(pred=prediction(), nego=nego)], DiscLookup(RADII))[0])
        assert d["negotiation"].entries == (PRED,) and d["negotiation"].degraded


def test_failed_lookup_is_unsafe_everywhere():
    d = make_arbiter().decide(
        [step(pred=prediction(), nego=negotiation())], DiscLookup(RADII, fail=TimeoutError("no reply"))
    )[0]
    for m in d.monitors:
        assert m.breach and m.degraded and m.value == NO_LOOKUP_VALUE and "lookup failed" in m.reason


def test_nan_lookup_value_is_unsafe():
    d = make_arbiter().decide([step(pred=prediction(), nego=negotiation())], DiscLookup(RADII, nan=True))[0]
    assert all(m.breach and "invalid lookup" in m.reason for m in d.monitors)


def _query_state(lk, entries):
    """The state row the lookup saw for an entry set (the first query that used it)."""
    states, sets, index = lk.calls[0]
    return states[list(index).index(sets.index(tuple(entries)))]


def test_monitor_whose_entries_come_to_full_is_the_full_monitor():
    """A prediction whose omega bound exceeds the lattice margin maps to the full BRT, and a negotiation
    union holding "full" is the full tube: both take the Cartesian state, whatever the path's frame."""
    arc = np.linspace(0.0, 1.2, 40)  # a curved predicted path: its frame differs from the Cartesian one
    curved = np.stack([20.0 * np.sin(arc), 20.0 * (1.0 - np.cos(arc))], axis=1)
    pred = prediction(w=(-1.0, 1.0))
    pred.path_xy = curved
    lk = DiscLookup(RADII)
    d = by_name(
        make_arbiter().decide(
            [step(other=(3.0, 0.5, 0.3, 4.0), pred=pred, nego=negotiation(entries=("a-1.00:+0.00", FULL)))],
            lk,
        )[0]
    )
    for name in ("prediction", "negotiation"):
        assert d[name].entries == (FULL,)
        assert d[name].value == d["full"].value and d[name].breach == d["full"].breach
    assert len(lk.calls[0][0]) == 1  # the three monitors made one query


def test_a_stopping_cars_jittery_prediction_gives_its_cartesian_state():
    """Measured (benchmarks/yield_scan.py): a car stopping 4.85 m south of the ego's lane, predicted as
    centimetre steps that wiggle, once put the ego 1.7 m off its place in the path's frame (a false
    breach). The lookup's frame now merges such steps, so a straight scene keeps its geometry."""
    y = np.arange(-4.85, -3.05, 0.04)
    x = -0.05 * (y - y[0]) / (y[-1] - y[0]) + 0.02 * np.sin(np.arange(y.size) * 2.1)
    pred = prediction(a=(-4.1, 2.6), w=(-0.3, 0.3))
    pred.path_xy = np.stack([x, y], axis=1)
    ego, other = (-5.75, 0.0, 0.0, 3.5), (0.0, -4.85, math.pi / 2, 0.98)
    lk = DiscLookup(RADII)
    d = by_name(make_arbiter().decide([step(ego=ego, other=other, pred=pred)], lk)[0])
    from nabrt.common.frenet import relative_state_cartesian

    cart = relative_state_cartesian(np.asarray(ego), np.asarray(other))
    frenet = _query_state(lk, d["prediction"].entries)
    assert d["prediction"].entries != (FULL,)
    np.testing.assert_allclose(frenet[:3], cart[:3], atol=0.05)


def test_outside_grid_safe_only_with_proof():
    far = step(other=(80.0, 0.0, 0.0, 4.0), pred=prediction(), nego=negotiation())
    d = make_arbiter(outside=never_safe).decide([far], DiscLookup(RADII))[0]
    assert all(m.breach and "outside grid" in m.reason for m in d.monitors)
    d = make_arbiter(outside=always_safe).decide([far], DiscLookup(RADII))[0]
    assert not any(m.breach for m in d.monitors)


def test_outside_grid_bound_uses_each_monitors_human_bound():
    """The real bound: a human 22 m ahead, driving head-on at the ego at 7 m/s, cannot be proven
    harmless under the full bound (it may accelerate; even the ego's hardest braking does not keep
    it clear), but it can under a negotiation entry that says it brakes (a_h <= -2)."""
    from nabrt.brt_cache.fallback import outside_grid_safe
    from nabrt.common.frenet import relative_state_cartesian

    seen = []

    def record(states, cfg, a_h_max):
        seen.append(np.array(a_h_max))
        return outside_grid_safe(states, cfg, a_h_max)

    ego = (0.0, 0.0, 0.0, 6.0)  # heading east at 6 m/s
    human = (22.0, 0.5, math.pi, 7.0)  # east of the ego, heading west at 7 m/s
    # the state is one where the human's bound decides: unprovable up to a_h <= 0, provable at -2
    cart = relative_state_cartesian(np.asarray(ego), np.asarray(human))[None]
    assert [bool(outside_grid_safe(cart, CFG, a)[0]) for a in (3.0, 0.0, -2.0)] == [False, False, True]
    pred = prediction(a=(-4.5, 2.5))
    pred.path_xy = np.stack([np.linspace(22.0, -18.0, 30), np.full(30, 0.5)], axis=1)  # its way west
    st = step(ego=ego, other=human, pred=pred, nego=negotiation(entries=("a-5.00:-2.00",)))
    d = by_name(make_arbiter(outside=record).decide([st], DiscLookup(RADII))[0])
    assert d["full"].breach and "outside grid" in d["full"].reason
    assert d["prediction"].breach and "outside grid" in d["prediction"].reason
    assert not d["negotiation"].breach and "proven safe" in d["negotiation"].reason
    tops = sorted(set(np.concatenate(seen).round(6)))
    assert tops == [-2.0, 3.0]  # the negotiation entry's top and the physical limit (prediction → full)


def test_non_finite_state_fails_unsafe_without_poisoning_the_batch():
    good = step(other=(12.0, 0.0, 0.0, 4.0), pred=prediction(), nego=negotiation())
    bad = step(other=(float("nan"), 0.0, 0.0, 4.0))
    out = make_arbiter().decide([bad, good], DiscLookup(RADII))
    assert all(m.breach for m in out[0].monitors)
    assert not by_name(out[1])["negotiation"].breach


def test_to_verdict_is_a_valid_wire_message():
    from nabrt.common.messages import Verdict

    d = make_arbiter().decide([step(pred=None, nego=None)], DiscLookup(RADII, fail=RuntimeError("x")))[0]
    v = to_verdict(d, "run1", {"total": 1.5}, "w0")
    back = Verdict.from_wire(v.to_wire())
    assert [m.monitor for m in back.monitors] == list(MONITORS)
    assert all(m.breach for m in back.monitors)


# -- verdict store ------------------------------------------------------------------------------


def _verdict(seq, ego=1, other=2, breach=False, degraded=False, log="L"):
    mons = tuple(SimpleNamespace(monitor=m, breach=breach, degraded=degraded, reason="") for m in MONITORS)
    return SimpleNamespace(log=log, ego=ego, other=other, seq=seq, monitors=mons, latency_ms={"total": 2.0})


def test_store_counts_expected_missing_and_duplicates():
    st = RunStore("r")
    st.on_control("L", "start", [(1, 2), (2, 1), (1, 3)])
    assert st.on_frame("L", 0, [1, 2]) == 2
    assert st.on_frame("L", 0, [1, 2]) == 0  # a repeated frame adds nothing
    st.on_frame("L", 1, [1, 2, 3])
    for seq, (e, o) in [(0, (1, 2)), (0, (2, 1)), (1, (1, 2))]:
        st.on_verdict(_verdict(seq, e, o, breach=(seq == 1)))
    st.on_verdict(_verdict(1, 1, 2, breach=True))  # duplicate
    s = st.summary()
    assert s["steps"] == 5 and s["missing"] == 2 and s["verified"] == 3 and s["duplicates"] == 1
    assert s["monitors"]["full"] == {"verdicts": 3, "breaches": 1, "degraded": 0, "outside_grid": 0}
    assert sorted(st.missing()) == [("L", 1, 3, 1), ("L", 2, 1, 1)]
    assert not st.complete()
    st.on_control("L", "end", [], n_frames=2, last_seq=1)
    st.on_verdict(_verdict(1, 2, 1))
    st.on_verdict(_verdict(1, 1, 3))
    assert st.complete() and st.summary()["ended"]
    assert [v.seq for v in st.history("L", 1, 2)] == [0, 1, 1]
    assert st.latest[("L", 1, 2)].seq == 1


def test_store_counts_frames_that_arrive_before_the_start_marker():
    st = RunStore("r")
    st.on_frame("L", 0, [1, 2])
    st.on_frame("L", 1, [1, 2])
    assert st.expected_steps() == 0
    st.on_control("L", "start", [(1, 2)])
    assert st.expected_steps() == 2 and st.missing_count() == 2


def test_pair_ids_round_trip_and_reject_garbage():
    assert parse_pair_id(pair_id("k729", 3, 4)) == ("k729", 3, 4)
    for bad in ("k729/3", "k729/a/4", "/3/4", "k/3/3", "k/-1/2"):
        with pytest.raises(ValueError):
            parse_pair_id(bad)
    assert pair_steps_of_frame([1, 2, 5], [(1, 2), (2, 5), (3, 1)]) == [(1, 2), (2, 5)]


def test_log_names_are_key_parts_and_run_keys_keep_runs_apart():
    import re

    from nabrt.common import keys
    from nabrt.common.identity import ID_CHARS, MAX_ID_LEN, log_name_of, run_log_key, safe_log_name

    for raw in ("vehicle tracks/000.csv", "k733*", "", "a" * 300, "ok_name-1.csv", "ü;x?y#z"):
        name = safe_log_name(raw)
        assert keys.check_part(name, "log") == name  # a key part
        assert re.fullmatch(rf"[{ID_CHARS}]{{1,{MAX_ID_LEN}}}", name)  # and a message identifier
    assert safe_log_name("ok_name-1.csv") == "ok_name-1.csv"
    assert safe_log_name("a b/c") == "a_b_c" and safe_log_name("") == "log"
    assert len({run_log_key("r1", "L"), run_log_key("r2", "L"), run_log_key("r1", "L2")}) == 3
    assert run_log_key("", "L") != run_log_key("r", "L")
    assert (
        log_name_of("data/taf-bw/recorded_trackfiles/k733_2018-05-02/vehicle_tracks_000.csv")
        == "k733_2018-05-02/vehicle_tracks_000"
    )


# -- replay -------------------------------------------------------------------------------------


def test_parse_speed():
    assert parse_speed("real") == 1.0 and math.isinf(parse_speed("max")) and parse_speed("4") == 4.0
    for bad in ("fast", "0", "-2", "nan", "inf"):
        with pytest.raises(ReplayError):
            parse_speed(bad)


def test_window_blocks_until_done():
    import threading
    import time

    w = Window(4)
    assert w.add(3)
    assert not w.add(2, timeout_s=0.05)  # 5 > 4: would block
    threading.Timer(0.05, w.done, args=(3,)).start()
    t0 = time.monotonic()
    assert w.add(2, timeout_s=2.0)
    assert time.monotonic() - t0 >= 0.04
    assert Window(1).add(10)  # one oversized frame goes through alone


def test_pairs_file_parsing(tmp_path):
    log = SimpleNamespace(tracks={1: None, 2: None, 3: None})
    f = tmp_path / "p.txt"
    f.write_text("# ego,other\n1,2\n2 3\n\n")
    assert load_pairs(log, str(f), CFG) == [(1, 2), (2, 3)]
    f.write_text("[[3, 1]]")
    assert load_pairs(log, str(f), CFG) == [(3, 1)]
    for bad in ("1,1\n", "1,9\n", "1,2,3\n", "x,y\n", "[[1]]"):
        f.write_text(bad)
        with pytest.raises(ReplayError):
            load_pairs(log, str(f), CFG)
    with pytest.raises(ReplayError):
        load_pairs(log, str(tmp_path / "none.txt"), CFG)


def test_plan_is_the_logged_future_and_stops_at_track_end():
    t = np.arange(0, 3100, 100)
    tr = SimpleNamespace(t_ms=t, x=t / 100.0, y=np.zeros_like(t, dtype=float), v=np.full(len(t), 10.0))
    log = SimpleNamespace(tracks={7: tr})
    times, xy, v = plan_for(log, 7, 1000, 2.0, 0.1)
    assert len(times) == 21 and xy[0, 0] == pytest.approx(10.0) and xy[-1, 0] == pytest.approx(30.0)
    times, xy, v = plan_for(log, 7, 2500, 2.0, 0.1)
    assert times[-1] == pytest.approx(0.5)  # track ends at 3000 ms
    assert plan_for(log, 7, 1050, 2.0, 0.1) is None  # no sample at that time
    assert plan_for(log, 8, 1000, 2.0, 0.1) is None


def test_frenet_states_once_per_other_equal_one_by_one():
    """Real k729 file 004 frames (auto pairs, the others' logged futures as predictions): the
    arbiter's grouped Frenet states (one frame per other car and step, every ego projected in one
    call) are exactly the per-pair computation; a bad prediction only fails its own pairs."""
    from nabrt.common.frenet import prediction_frame, relative_state_frenet
    from nabrt.services.arbiter.logic import step_inputs

    from negotiation_helpers import K729_004, log_stream

    pairs, stream = log_stream(CFG, K729_004, "auto")
    arb = make_arbiter()
    n = grouped = 0
    for frame, preds, _plans in stream[::3]:
        present = pair_steps_of_frame((a.track_id for a in frame.agents), pairs)
        if not present:
            continue
        steps = step_inputs(frame, present, preds, {})
        got = arb._frenet_states(steps, [True] * len(steps))
        grouped += len(steps) - len({s.other for s in steps})
        for st, (state, reason) in zip(steps, got):
            if st.prediction is None:
                assert state is None and reason.startswith("no prediction")
                continue
            path = prediction_frame(np.asarray(st.prediction.path_xy, dtype=np.float64), st.other_state[2])
            ref = relative_state_frenet(np.asarray(st.ego_state), np.asarray(st.other_state), path)
            assert reason == "" and np.array_equal(state, ref)
            n += 1
    assert n > 300 and grouped > 0
    # one broken prediction: its pairs say why, the others are untouched
    frame, preds, _ = next(
        f for f in stream if len(pair_steps_of_frame((a.track_id for a in f[0].agents), pairs)) > 2
    )
    present = pair_steps_of_frame((a.track_id for a in frame.agents), pairs)
    bad_other = present[0][1]
    bad = dict(preds)
    bad[bad_other] = SimpleNamespace(**{**vars(preds[bad_other]), "path_xy": np.full((5, 2), np.nan)})
    steps = step_inputs(frame, present, bad, {})
    for st, (state, reason) in zip(steps, arb._frenet_states(steps, [True] * len(steps))):
        if st.other == bad_other:
            assert state is None and reason == "invalid prediction path"
        elif st.prediction is not None:
            assert state is not None and reason == ""


def test_negotiation_with_entry_masses_takes_the_least_conservative_credible_union():
    """``negotiation.union = "value"``: each entry's own value is looked up and the union is the
    safest set of mass >= delta (0.9): the 5% entry that alone breaches is left out, as long as the
    others hold 90%; outside the grid the same rule reads each entry's proof."""
    hold, brake, go = "a-1.00:+0.00", "a-5.00:-2.00", "a+0.00:+3.00"
    lk = DiscLookup({FULL: 10.0, PRED: 6.0, hold: 4.0, brake: 7.0, go: 9.5})
    nego = SimpleNamespace(
        timestamp_ms=1000, entries=(hold, brake, go), degraded="", entry_mass=(0.5, 0.45, 0.05)
    )
    # the prediction frame puts the human 8.0 m ahead: hold +4.0, brake +1.0, go -1.5
    d = by_name(make_arbiter().decide([step(pred=prediction(), nego=nego)], lk)[0])
    assert not d["negotiation"].breach and d["negotiation"].entries == (brake, hold)  # decider first
    assert d["negotiation"].value == pytest.approx(d["prediction"].value + 6.0 - 7.0)
    assert not d["negotiation"].degraded
    sets = lk.calls[0][1]
    assert (hold,) in sets and (brake,) in sets and (go,) in sets  # one query per entry
    needs_go = SimpleNamespace(**{**vars(nego), "entry_mass": (0.5, 0.3, 0.2)})
    d = by_name(make_arbiter().decide([step(pred=prediction(), nego=needs_go)], lk)[0])
    assert d["negotiation"].breach and d["negotiation"].entries == (go, hold, brake)
    union_of_all = SimpleNamespace(**{**vars(nego), "entry_mass": ()})
    d = by_name(make_arbiter().decide([step(pred=prediction(), nego=union_of_all)], lk)[0])
    assert d["negotiation"].breach and d["negotiation"].entries == (go,)

    def proven_up_to_half(states, cfg, a_h_max):  # outside the grid: proven while a_h <= 0.5
        return np.asarray(a_h_max) <= 0.5

    far = (30.0, 0.5, 0.0, 4.0)
    arb = make_arbiter(outside=proven_up_to_half)
    d = by_name(arb.decide([step(other=far, pred=prediction(), nego=nego)], lk)[0])
    assert not d["negotiation"].breach and "proven safe" in d["negotiation"].reason
    assert d["full"].breach  # the full bound's top (+3) is not proven
    d = by_name(arb.decide([step(other=far, pred=prediction(), nego=needs_go)], lk)[0])
    assert d["negotiation"].breach and d["negotiation"].entries[0] == go


def test_outside_the_grid_a_profile_band_bounds_the_human_by_its_top_over_time():
    """A union holding profile bands goes to the certificate with each band's upper end per piece
    (and the pieces' edges), the other monitors with their constant tops; a certificate that fails
    on the band call leaves those rows unproven (fail-safe)."""
    from nabrt.brt_cache.profile_bands import families_from_config

    fam = families_from_config(CFG)
    assert fam is not None
    brake, go = fam.entry_id(0), fam.entry_id(fam.n_families - 1)
    calls = []

    def recording(states, cfg, a_h_max, band_edges_s=None):
        calls.append((np.asarray(a_h_max), band_edges_s))
        return np.ones(len(states), dtype=bool)

    lk = DiscLookup({FULL: 10.0, PRED: 6.0, brake: 4.0, go: 9.5})
    nego = SimpleNamespace(timestamp_ms=1000, entries=(brake, go), degraded="", entry_mass=(0.95, 0.05))
    far = step(other=(30.0, 0.5, 0.0, 4.0), pred=prediction(), nego=nego)
    d = by_name(make_arbiter(outside=recording, known=None).decide([far], lk)[0])
    assert not d["negotiation"].breach and d["negotiation"].entries == (brake,)
    (scalars, none), (tops, edges) = calls
    assert none is None and scalars.ndim == 1  # full and prediction: their constant tops
    assert tuple(edges) == tuple(fam.edges_s) and tops.shape == (2, fam.hi.shape[1])
    assert {tuple(r) for r in tops} == {tuple(fam.hi[0]), tuple(fam.hi[-1])}

    def no_bands(states, cfg, a_h_max, band_edges_s=None):
        if band_edges_s is not None:
            raise RuntimeError("no band support")
        return np.ones(len(states), dtype=bool)

    d = by_name(make_arbiter(outside=no_bands).decide([far], lk)[0])
    assert d["negotiation"].breach and "outside grid" in d["negotiation"].reason
    assert not d["full"].breach
