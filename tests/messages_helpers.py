"""Hypothesis strategies and one valid example per wire message type (tests only)."""

from __future__ import annotations

import dataclasses

import numpy as np
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from nabrt.common import messages as m

ident = st.text(alphabet="abcXYZ019_.:+-=@,~", min_size=1, max_size=20)
text = st.text(max_size=50)
finite = st.floats(allow_nan=False, allow_infinity=False, width=64)
nonneg = st.floats(min_value=0.0, max_value=1e6, allow_nan=False)
track = st.integers(0, 2**63 - 1)
seq = st.integers(0, 2**63 - 1)
time_ms = st.integers(-(2**63), 2**63 - 1)
unit = st.floats(0.0, 1.0)


@st.composite
def interval(draw):
    a, b = draw(finite), draw(finite)
    return (min(a, b), max(a, b))


def farray(shape, dtype=np.float64):
    return hnp.arrays(dtype, shape, elements=st.floats(-1e6, 1e6, width=32 if dtype == np.float32 else 64))


agent = st.builds(
    m.AgentState,
    track_id=track,
    x_m=finite,
    y_m=finite,
    psi_rad=finite,
    v_mps=nonneg,
    length_m=nonneg,
    width_m=nonneg,
    agent_type=st.text(min_size=1, max_size=10),
)


@st.composite
def frame(draw):
    agents = draw(st.lists(agent, max_size=6, unique_by=lambda a: a.track_id))
    return m.Frame(
        run=draw(ident), log=draw(ident), seq=draw(seq), timestamp_ms=draw(time_ms), agents=tuple(agents)
    )


@st.composite
def run_control(draw):
    pairs = draw(st.lists(st.tuples(track, track).filter(lambda p: p[0] != p[1]), max_size=8))
    return m.RunControl(
        run=draw(ident),
        log=draw(ident),
        kind=draw(st.sampled_from(["start", "end"])),
        pairs=tuple(pairs),
        n_frames=draw(st.integers(0, 10**9)),
        last_seq=draw(st.integers(-1, 10**9)),
    )


@st.composite
def path(draw):
    n = draw(st.integers(1, 12))
    dtype = draw(st.sampled_from([np.float32, np.float64]))
    times = np.sort(draw(farray((n,), dtype)))
    return times, draw(farray((n, 2), dtype)), np.abs(draw(farray((n,), dtype)))


@st.composite
def plan(draw):
    t, xy, v = draw(path())
    return m.Plan(
        run=draw(ident),
        log=draw(ident),
        track_id=draw(track),
        seq=draw(seq),
        timestamp_ms=draw(time_ms),
        times_s=t,
        path_xy=xy,
        speed_mps=v,
    )


@st.composite
def prediction(draw):
    t, xy, v = draw(path())
    return m.Prediction(
        run=draw(ident),
        log=draw(ident),
        track_id=draw(track),
        seq=draw(seq),
        timestamp_ms=draw(time_ms),
        times_s=t,
        path_xy=xy,
        speed_mps=v,
        a_bound_mps2=draw(interval()),
        omega_bound_radps=draw(interval()),
        model_version=draw(text),
        margin_version=draw(text),
        used_map=draw(st.booleans()),
        degraded=draw(text),
    )


@st.composite
def negotiation(draw):
    ego = draw(track)
    other = draw(track.filter(lambda o: o != ego))
    k = draw(st.integers(0, 6))
    a = np.sort(draw(farray((k, 2))), axis=1)
    return m.NegotiationResult(
        run=draw(ident),
        log=draw(ident),
        ego=ego,
        other=other,
        seq=draw(seq),
        timestamp_ms=draw(time_ms),
        belief_leader=draw(unit),
        kept=tuple(draw(st.lists(st.integers(0, 5000), max_size=6))),
        kept_mass=draw(unit),
        entries=tuple(draw(st.lists(ident, max_size=4))),
        a_intervals=a,
        degraded=draw(text),
    )


@st.composite
def lookup_request(draw):
    n = draw(st.integers(0, 10))
    sets = draw(st.lists(st.lists(ident, min_size=1, max_size=3).map(tuple), min_size=1, max_size=4))
    idx = draw(hnp.arrays(np.int32, (n,), elements=st.integers(0, len(sets) - 1)))
    return m.LookupRequest(
        cache_id=draw(ident), states=draw(farray((n, 5), np.float32)), entry_sets=tuple(sets), set_index=idx
    )


@st.composite
def lookup_reply(draw):
    n = draw(st.integers(0, 10))
    dtype = draw(st.sampled_from([np.float32, np.float64]))
    return m.LookupReply(
        cache_id=draw(ident),
        values=draw(farray((n,), dtype)),
        gradients=draw(farray((n, 5), dtype)),
        in_grid=draw(hnp.arrays(np.bool_, (n,))),
        entry_used=draw(hnp.arrays(np.int32, (n,), elements=st.integers(0, 100))),
    )


monitor_verdict = st.builds(
    m.MonitorVerdict,
    monitor=st.sampled_from(m.MONITORS),
    value=finite,
    breach=st.booleans(),
    entries=st.lists(ident, max_size=3).map(tuple),
    degraded=st.booleans(),
    reason=text,
    control=st.tuples(finite, finite),
)


@st.composite
def verdict(draw):
    ego = draw(track)
    other = draw(track.filter(lambda o: o != ego))
    mons = draw(st.lists(monitor_verdict, max_size=3, unique_by=lambda v: v.monitor))
    lat = draw(st.dictionaries(st.text(min_size=1, max_size=8), nonneg, max_size=4))
    return m.Verdict(
        run=draw(ident),
        log=draw(ident),
        ego=ego,
        other=other,
        seq=draw(seq),
        timestamp_ms=draw(time_ms),
        monitors=tuple(mons),
        latency_ms=lat,
        worker=draw(ident),
    )


def _in_batch(item: m.Message, head: dict) -> m.Message:
    """``item`` moved into a batch's (run, log, seq, timestamp_ms)."""
    return dataclasses.replace(item, **{k: head[k] for k in ("run", "log", "seq", "timestamp_ms")})


@st.composite
def batch(draw, cls, item, ego_field):
    """A valid ``cls`` batch: items of ``item`` moved into one header, egos in the batch's shard."""
    n_shards = draw(st.sampled_from([1, 4, 64]))
    head = dict(
        run=draw(ident), log=draw(ident), seq=draw(seq), timestamp_ms=draw(time_ms), n_shards=n_shards
    )
    items = [_in_batch(x, head) for x in draw(st.lists(item, max_size=4))]
    if ego_field is None:
        head["shard"] = draw(st.integers(0, n_shards - 1))
    else:
        shards = [m._ego_shard(head["log"], getattr(x, ego_field), n_shards) for x in items]
        head["shard"] = shards[0] if shards else 0
        items = [x for x, sh in zip(items, shards) if sh == head["shard"]]
    ident_of = (
        (lambda x: x.track_id)
        if hasattr(items[0] if items else None, "track_id")
        else (lambda x: (x.ego, x.other))
    )
    uniq = {ident_of(x): x for x in items}
    return cls(**head, **{cls._ITEMS: tuple(uniq.values())})


@st.composite
def plan_batch(draw):
    """A valid ``PlanBatch`` (version 2): sorted pairs of one shard's egos, their cars' states and
    histories, plans of some of the egos."""
    n_shards = draw(st.sampled_from([1, 4, 64]))
    head = dict(
        run=draw(ident), log=draw(ident), seq=draw(seq), timestamp_ms=draw(time_ms), n_shards=n_shards
    )
    small = st.integers(0, 50)
    raw = draw(st.lists(st.tuples(small, small).filter(lambda p: p[0] != p[1]), max_size=5))
    shard = m._ego_shard(head["log"], raw[0][0], n_shards) if raw else 0
    pairs = sorted({p for p in raw if m._ego_shard(head["log"], p[0], n_shards) == shard})
    cars = sorted({t for p in pairs for t in p})
    agents = tuple(dataclasses.replace(draw(agent), track_id=t) for t in cars)
    egos = sorted({e for e, _ in pairs})
    plans = tuple(
        dataclasses.replace(_in_batch(draw(plan()), head), track_id=e) for e in egos if draw(st.booleans())
    )
    history_ms = draw(st.integers(0, 3000))
    lens, dts = [], []
    for _ in cars:
        ts = sorted(draw(st.sets(st.integers(-history_ms, -1), max_size=4))) if history_ms else []
        lens.append(len(ts))
        dts.extend(ts)
    states = draw(farray((len(dts), 4)))
    states[:, 3] = np.abs(states[:, 3])
    return m.PlanBatch(
        **head,
        shard=shard,
        plans=plans,
        pairs=tuple(pairs),
        agents=agents,
        history_ms=history_ms,
        hist_len=np.asarray(lens, np.int32),
        hist_dt_ms=np.asarray(dts, np.int32),
        hist_state=states,
    )


error_reply = st.builds(m.ErrorReply, code=st.sampled_from(list(m.ErrorCode)), message=text, request=text)

STRATEGIES = {
    "AgentState": agent,
    "Frame": frame(),
    "RunControl": run_control(),
    "Plan": plan(),
    "Prediction": prediction(),
    "NegotiationResult": negotiation(),
    "LookupRequest": lookup_request(),
    "LookupReply": lookup_reply(),
    "MonitorVerdict": monitor_verdict,
    "Verdict": verdict(),
    "ErrorReply": error_reply,
    "PlanBatch": plan_batch(),
    "PredictionBatch": batch(m.PredictionBatch, prediction(), None),
    "NegotiationBatch": batch(m.NegotiationBatch, negotiation(), "ego"),
    "VerdictBatch": batch(m.VerdictBatch, verdict(), "ego"),
}


def examples() -> dict[str, m.Message]:
    """One fixed, valid instance of every message type."""
    return {**examples_single(), **_batch_examples()}


def examples_single() -> dict[str, m.Message]:
    """One fixed, valid instance of every non-batch message type."""
    a1 = m.AgentState(
        track_id=1, x_m=1.0, y_m=2.0, psi_rad=0.5, v_mps=3.0, length_m=4.5, width_m=1.8, agent_type="car"
    )
    a2 = m.AgentState(
        track_id=2, x_m=-1.0, y_m=5.0, psi_rad=-0.5, v_mps=0.0, length_m=4.0, width_m=1.7, agent_type="truck"
    )
    t = np.linspace(0.0, 2.0, 5)
    xy = np.stack([t * 3.0, t * 0.5], axis=1)
    v = np.full(5, 3.0)
    mv = m.MonitorVerdict(
        monitor="negotiation",
        value=-0.2,
        breach=True,
        entries=("a-1.00:+1.00",),
        degraded=False,
        reason="",
        control=(-5.0, 0.1),
    )
    return {
        "AgentState": a1,
        "Frame": m.Frame(run="r1", log="k733_2018", seq=7, timestamp_ms=700, agents=(a1, a2)),
        "RunControl": m.RunControl(
            run="r1", log="k733_2018", kind="start", pairs=((1, 2), (2, 1)), n_frames=100, last_seq=-1
        ),
        "Plan": m.Plan(
            run="r1", log="k733_2018", track_id=1, seq=7, timestamp_ms=700, times_s=t, path_xy=xy, speed_mps=v
        ),
        "Prediction": m.Prediction(
            run="r1",
            log="k733_2018",
            track_id=2,
            seq=7,
            timestamp_ms=700,
            times_s=t,
            path_xy=xy,
            speed_mps=v,
            a_bound_mps2=(-1.0, 0.5),
            omega_bound_radps=(0.0, 0.0),
            model_version="m1",
            margin_version="q95",
            used_map=True,
            degraded="",
        ),
        "NegotiationResult": m.NegotiationResult(
            run="r1",
            log="k733_2018",
            ego=1,
            other=2,
            seq=7,
            timestamp_ms=700,
            belief_leader=0.3,
            kept=(3, 9),
            kept_mass=0.92,
            entries=("a-1.00:+1.00",),
            a_intervals=np.array([[-1.0, 0.2], [-0.5, 1.0]]),
            degraded="",
        ),
        "LookupRequest": m.LookupRequest(
            cache_id="c0ffee",
            states=np.ones((3, 5), np.float32),
            entry_sets=(("full",), ("a-1.00:+1.00", "full")),
            set_index=np.array([0, 1, 1], np.int32),
        ),
        "LookupReply": m.LookupReply(
            cache_id="c0ffee",
            values=np.array([0.5, -0.1, 2.0], np.float32),
            gradients=np.ones((3, 5), np.float32),
            in_grid=np.array([True, True, False]),
            entry_used=np.array([0, 1, 0], np.int32),
        ),
        "MonitorVerdict": mv,
        "Verdict": m.Verdict(
            run="r1",
            log="k733_2018",
            ego=1,
            other=2,
            seq=7,
            timestamp_ms=700,
            monitors=(mv,),
            latency_ms={"total": 3.5},
            worker="arbiter-1",
        ),
        "ErrorReply": m.ErrorReply(code=m.ErrorCode.NOT_FOUND, message="no such cache", request="lookup"),
    }


def _batch_examples() -> dict[str, m.Message]:
    """One batch of each kind around the single examples (shard of ego 1 of k733_2018 over 64)."""
    ex = {k: v for k, v in examples_single().items()}
    head = dict(run="r1", log="k733_2018", seq=7, timestamp_ms=700, n_shards=64)
    shard = m._ego_shard("k733_2018", 1, 64)
    return {
        "PlanBatch": m.PlanBatch(
            **head,
            shard=shard,
            plans=(ex["Plan"],),
            pairs=((1, 2),),
            agents=(ex["AgentState"], dataclasses.replace(ex["AgentState"], track_id=2, x_m=5.0)),
            history_ms=2250,
            hist_len=np.array([2, 1], np.int32),
            hist_dt_ms=np.array([-200, -100, -100], np.int32),
            hist_state=np.array([[0.0, 1.0, 0.1, 5.0], [0.5, 1.0, 0.1, 5.1], [4.5, 1.0, 0.0, 3.0]]),
        ),
        "PredictionBatch": m.PredictionBatch(**head, shard=shard, predictions=(ex["Prediction"],)),
        "NegotiationBatch": m.NegotiationBatch(**head, shard=shard, results=(ex["NegotiationResult"],)),
        "VerdictBatch": m.VerdictBatch(**head, shard=shard, verdicts=(ex["Verdict"],)),
    }
