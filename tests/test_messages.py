"""Wire messages: round trips (hypothesis) and the validation of each rule."""

from __future__ import annotations

import math

import msgpack
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings

from nabrt.common import messages as m

try:
    from tests.messages_helpers import STRATEGIES, examples
except ImportError:  # tests/ itself on sys.path (pytest's default rootdir-less import)
    from messages_helpers import STRATEGIES, examples

FAST = settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])


def _raw(msg: m.Message) -> dict:
    return msgpack.unpackb(msg.to_wire(), raw=False)


def _pack(obj) -> bytes:
    return msgpack.packb(obj, use_bin_type=True)


def test_every_type_has_a_strategy_and_an_example():
    assert set(STRATEGIES) == set(m.MESSAGE_TYPES) == set(examples())
    for name in (
        "AgentState",
        "Frame",
        "RunControl",
        "Plan",
        "Prediction",
        "NegotiationResult",
        "LookupRequest",
        "LookupReply",
        "MonitorVerdict",
        "Verdict",
        "ErrorReply",
    ):
        assert name in m.MESSAGE_TYPES


@pytest.mark.parametrize("name", sorted(STRATEGIES))
def test_round_trip(name):
    cls = m.MESSAGE_TYPES[name]

    @FAST
    @given(STRATEGIES[name])
    def check(msg):
        wire = msg.to_wire()
        back = cls.from_wire(wire)
        assert back == msg
        assert m.decode(wire) == msg
        assert back.to_wire() == wire  # canonical encoding
        assert m.peek_type(wire) == name

    check()


def test_wire_layout_is_tagged_and_arrays_are_typed_maps():
    raw = _raw(examples()["LookupRequest"])
    assert raw["t"] == "LookupRequest" and raw["v"] == 1
    assert raw["states"]["dtype"] == "f4" and raw["states"]["shape"] == [3, 5]
    assert isinstance(raw["states"]["bytes"], bytes) and len(raw["states"]["bytes"]) == 60


def test_decoded_arrays_are_read_only_and_constructed_ones_copied():
    states = np.zeros((2, 5), np.float32)
    req = m.LookupRequest(cache_id="c", states=states, entry_sets=(("full",),), set_index=[0, 0])
    states[0, 0] = 9.0
    assert req.states[0, 0] == 0.0
    assert not req.states.flags.writeable
    back = m.LookupRequest.from_wire(req.to_wire())
    assert not back.states.flags.writeable
    with pytest.raises(dataclass_frozen_error()):
        back.cache_id = "x"  # type: ignore[misc]


def dataclass_frozen_error():
    import dataclasses

    return dataclasses.FrozenInstanceError


def test_python_side_casts_and_refusals():
    req = m.LookupRequest(cache_id="c", states=[[0, 1, 2, 3, 4]], entry_sets=(("full",),), set_index=[0.0])
    assert req.states.dtype == np.float32 and req.set_index.dtype == np.int32
    with pytest.raises(m.MessageError, match="set_index"):
        m.LookupRequest(cache_id="c", states=np.zeros((1, 5)), entry_sets=(("full",),), set_index=[0.5])
    with pytest.raises(m.MessageError, match=r"set_index: values must lie"):
        m.LookupRequest(cache_id="c", states=np.zeros((1, 5)), entry_sets=(("full",),), set_index=[1])
    with pytest.raises(m.MessageError, match="row counts"):
        m.LookupRequest(cache_id="c", states=np.zeros((2, 5)), entry_sets=(("full",),), set_index=[0])
    with pytest.raises(m.MessageError, match="shape"):
        m.LookupRequest(cache_id="c", states=np.zeros((2, 4)), entry_sets=(("full",),), set_index=[0, 0])
    with pytest.raises(m.MessageError, match="NaN"):
        m.LookupRequest(cache_id="c", states=np.full((1, 5), np.nan), entry_sets=(("full",),), set_index=[0])
    with pytest.raises(m.MessageError, match="booleans"):
        m.LookupReply(cache_id="c", values=[0.0], gradients=np.zeros((1, 5)), in_grid=[1], entry_used=[0])


@pytest.mark.parametrize(
    "field,value,match",
    [
        ("x_m", math.nan, "finite"),
        ("x_m", math.inf, "finite"),
        ("v_mps", -1.0, "outside"),
        ("track_id", -3, "outside"),
        ("track_id", True, "integer"),
        ("track_id", 1.0, "integer"),
        ("agent_type", "", "length"),
        ("agent_type", 5, "string"),
        ("x_m", "1.0", "number"),
    ],
)
def test_agent_state_field_rules(field, value, match):
    kw = dict(
        track_id=1, x_m=0.0, y_m=0.0, psi_rad=0.0, v_mps=1.0, length_m=4.0, width_m=2.0, agent_type="car"
    )
    kw[field] = value
    with pytest.raises(m.MessageError, match=match):
        m.AgentState(**kw)


def test_cross_field_rules():
    ex = examples()
    with pytest.raises(m.MessageError, match="duplicate track_id"):
        m.Frame(run="r", log="l", seq=0, timestamp_ms=0, agents=(ex["AgentState"], ex["AgentState"]))
    t = np.array([0.0, 1.0, 0.5])
    with pytest.raises(m.MessageError, match="backwards"):
        m.Plan(
            run="r",
            log="l",
            track_id=1,
            seq=0,
            timestamp_ms=0,
            times_s=t,
            path_xy=np.zeros((3, 2)),
            speed_mps=np.zeros(3),
        )
    with pytest.raises(m.MessageError, match="lower bound"):
        m.Prediction(**{**_fields(ex["Prediction"]), "a_bound_mps2": (1.0, -1.0)})
    with pytest.raises(m.MessageError, match="same track"):
        m.Verdict(**{**_fields(ex["Verdict"]), "other": 1})
    mv = ex["MonitorVerdict"]
    with pytest.raises(m.MessageError, match="twice"):
        m.Verdict(**{**_fields(ex["Verdict"]), "monitors": (mv, mv)})
    with pytest.raises(m.MessageError, match="monitor"):
        m.MonitorVerdict(**{**_fields(mv), "monitor": "other"})
    with pytest.raises(m.MessageError, match="identifier"):
        m.Frame(run="a/b", log="l", seq=0, timestamp_ms=0, agents=())
    with pytest.raises(m.MessageError, match="ErrorReply.code"):
        m.ErrorReply(code=418, message="", request="")


def _fields(msg: m.Message) -> dict:
    return {name: getattr(msg, name) for name in msg._kinds}


def test_wire_refusals_name_the_problem():
    ex = examples()
    frame = _raw(ex["Frame"])
    cases = [
        (b"", "empty"),
        (b"\xc1", "msgpack"),
        (_pack([1, 2]), "map"),
        (_pack({**frame, "t": "Nope"}), "unknown message type"),
        (_pack({**frame, "v": 2}), "version"),
        (_pack({k: v for k, v in frame.items() if k != "seq"}), "missing field"),
        (_pack({**frame, "extra": 1}), "unknown field"),
        (_pack({**frame, "seq": "7"}), "Frame.seq"),
        (_pack({**frame, "agents": [{**frame["agents"][0], "x_m": float("nan")}]}), r"Frame.agents\[0\].x_m"),
        (ex["Frame"].to_wire() + b"\x00", "msgpack"),
        (msgpack.packb(msgpack.ExtType(5, b"x")), "msgpack"),
        (_pack({1: 2}), "msgpack"),  # strict_map_key
    ]
    req = _raw(ex["LookupRequest"])
    bad_arrays = [
        ({**req["states"], "dtype": "f8"}, "dtype"),
        ({**req["states"], "dtype": "O"}, "dtype"),
        ({**req["states"], "shape": [3, 4]}, "do not match|shape"),
        ({**req["states"], "shape": [5, 3]}, "shape"),
        ({**req["states"], "shape": [-1, 5]}, "shape"),
        ({**req["states"], "bytes": req["states"]["bytes"][:-1]}, "do not match"),
        ({**req["states"], "bytes": "text"}, "binary"),
        (np.ones((3, 5)).tolist(), "array map"),
    ]
    for arr, match in bad_arrays:
        cases.append((_pack({**req, "states": arr}), match))
    rep = _raw(ex["LookupReply"])
    cases.append(
        (_pack({**rep, "in_grid": {**rep["in_grid"], "bytes": b"\x01\x02\x00"}}), "other than 0 and 1")
    )
    nan = np.array([np.nan] * 3, np.float32)
    cases.append((_pack({**rep, "values": {"dtype": "f4", "shape": [3], "bytes": nan.tobytes()}}), "NaN"))
    for data, match in cases:
        with pytest.raises(m.MessageError, match=match):
            m.decode(data)
    with pytest.raises(m.MessageError, match="expected a Frame"):
        m.Frame.from_wire(ex["Verdict"].to_wire())
    for not_bytes in ("not bytes", 300, 5, None, [1], 1.5):
        with pytest.raises(m.MessageError, match="expected bytes"):
            m.decode(not_bytes)  # type: ignore[arg-type]
    assert m.decode(memoryview(ex["Frame"].to_wire())) == ex["Frame"]
    for deep in (b"\x91" * 100_000, b"\x81\xa1a" * 50_000, b"\xdd\xff\xff\xff\xff", b"\xc6\xff\xff\xff\xff"):
        with pytest.raises(m.MessageError):
            m.decode(deep)


def test_size_limit(monkeypatch):
    big = m.LookupRequest(
        cache_id="c",
        states=np.zeros((2000, 5), np.float32),
        entry_sets=(("full",),),
        set_index=np.zeros(2000, np.int32),
    )
    wire = big.to_wire()
    monkeypatch.setattr(m, "MAX_MESSAGE_BYTES", 1000)
    with pytest.raises(m.MessageError, match="exceeds"):
        m.decode(wire)
    with pytest.raises(m.MessageError, match="exceeds"):
        big.to_wire()


def test_error_code_values_match_interfaces():
    assert {c.name: int(c) for c in m.ErrorCode} == {
        "BAD_REQUEST": 400,
        "NOT_FOUND": 404,
        "TIMEOUT": 408,
        "INTERNAL": 500,
        "UNAVAILABLE": 503,
    }
    e = m.ErrorReply.from_wire(
        _pack({"t": "ErrorReply", "v": 1, "code": 503, "message": "m", "request": "r"})
    )
    assert e.code is m.ErrorCode.UNAVAILABLE


def test_batches_round_trip_and_iterate():
    ex = examples()
    for name in ("PlanBatch", "PredictionBatch", "NegotiationBatch", "VerdictBatch"):
        b = ex[name]
        back = m.decode(b.to_wire())
        assert back == b and len(back.items) == 1 and m.unbatch(back) == b.items
    v = ex["Verdict"]
    assert m.verdicts_of(ex["VerdictBatch"].to_wire()) == [v]
    assert m.verdicts_of(v.to_wire()) == [v]
    assert m.unbatch(v) == (v,)
    with pytest.raises(m.MessageError, match="Verdict or VerdictBatch"):
        m.verdicts_of(ex["PlanBatch"].to_wire())


def test_batches_reject_items_that_do_not_belong():
    import dataclasses

    ex = examples()
    b = ex["VerdictBatch"]
    v = ex["Verdict"]
    head = {k: getattr(b, k) for k in ("run", "log", "seq", "timestamp_ms", "shard", "n_shards")}
    with pytest.raises(m.MessageError, match="differ from the batch"):
        m.VerdictBatch(**head, verdicts=(dataclasses.replace(v, seq=8),))
    with pytest.raises(m.MessageError, match="appears twice"):
        m.VerdictBatch(**head, verdicts=(v, v))
    with pytest.raises(m.MessageError, match="not in shard"):
        m.VerdictBatch(**{**head, "shard": (b.shard + 1) % 64}, verdicts=(v,))
    with pytest.raises(m.MessageError, match="not below n_shards"):
        m.PredictionBatch(**{**head, "shard": 64}, predictions=())
    # on the wire: an item moved to another frame, and a wrong item type, are refused
    raw = _raw(b)
    raw["verdicts"][0]["seq"] = 99
    with pytest.raises(m.MessageError, match="differ from the batch"):
        m.decode(_pack(raw))
    raw = _raw(ex["NegotiationBatch"])
    raw["results"] = [_raw(ex["Plan"])]
    with pytest.raises(m.MessageError):
        m.decode(_pack(raw))


def test_plan_batch_carries_pairs_agents_and_histories():
    import dataclasses

    b = examples()["PlanBatch"]
    assert m.PlanBatch.VERSION == 2 and _raw(b)["v"] == 2
    back = m.decode(b.to_wire())
    assert back == b and back.pairs == ((1, 2),) and [a.track_id for a in back.agents] == [1, 2]
    t, s = back.history_of(0)
    assert t.tolist() == [500, 600] and s.shape == (2, 4)
    t, s = back.history_of(1)
    assert t.tolist() == [600] and s[0, 0] == 4.5
    # a version-1 PlanBatch (plans only) is refused with the version named
    raw = _raw(b)
    raw["v"] = 1
    with pytest.raises(m.MessageError, match="version"):
        m.decode(_pack(raw))
    rep = lambda **kw: dataclasses.replace(b, **kw)  # noqa: E731
    a1, a2 = b.agents
    with pytest.raises(m.MessageError, match="same track"):
        rep(pairs=((1, 1),))
    with pytest.raises(m.MessageError, match="sorted and distinct"):
        rep(pairs=((1, 2), (1, 2)))
    with pytest.raises(m.MessageError, match="not in shard"):
        rep(pairs=((1, 2), (3, 1)), agents=(a1, a2, dataclasses.replace(a1, track_id=3)))
    with pytest.raises(m.MessageError, match="exactly those of pairs"):
        rep(agents=(a1,), hist_len=np.array([3], np.int32))
    with pytest.raises(m.MessageError, match="sorted by track_id"):
        rep(agents=(a2, a1))
    with pytest.raises(m.MessageError, match="not an ego"):
        rep(plans=(dataclasses.replace(b.plans[0], track_id=10),))  # shard of 1, but no pair of it
    with pytest.raises(m.MessageError, match="entries for 2 agents"):
        rep(hist_len=np.array([3], np.int32))
    with pytest.raises(m.MessageError, match="add up"):
        rep(hist_len=np.array([2, 2], np.int32))
    with pytest.raises(m.MessageError, match="add up"):
        rep(hist_len=np.array([4, -1], np.int32))
    with pytest.raises(m.MessageError, match="must increase"):
        rep(hist_dt_ms=np.array([-100, -200, -100], np.int32))
    with pytest.raises(m.MessageError, match="must increase"):
        rep(hist_dt_ms=np.array([-100, -100, -100], np.int32))
    with pytest.raises(m.MessageError, match="lie in"):
        rep(hist_dt_ms=np.array([-200, 0, -100], np.int32))
    with pytest.raises(m.MessageError, match="lie in"):
        rep(history_ms=150)
    with pytest.raises(m.MessageError, match="negative speed"):
        rep(hist_state=b.hist_state * np.array([1.0, 1.0, 1.0, -1.0]))
    with pytest.raises(m.MessageError, match="row counts differ"):
        rep(hist_state=b.hist_state[:2])
    with pytest.raises(m.MessageError, match="NaN"):
        rep(hist_state=b.hist_state + np.array([np.nan, 0, 0, 0]))
    with pytest.raises(m.MessageError, match="dtype"):  # f4 would change the histories
        raw = _raw(b)
        raw["hist_state"]["dtype"] = "f4"
        raw["hist_state"]["bytes"] = b.hist_state.astype("<f4").tobytes()
        m.decode(_pack(raw))
    # a shard with one pair and no history is valid; an empty batch too
    ok = rep(hist_len=np.zeros(2, np.int32), hist_dt_ms=np.zeros(0, np.int32), hist_state=np.zeros((0, 4)))
    assert m.decode(ok.to_wire()) == ok
