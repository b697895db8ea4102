"""The inline hot paths of message construction (``Message._make_py_init``, ``_Seq``'s scalar fast
path) accept exactly what the kinds' own checks accept, and normalise the rest the same way."""

from __future__ import annotations

import math

import numpy as np
import pytest

from nabrt.common.messages import MessageError, MonitorVerdict, NegotiationResult, Verdict, decode


def _mv(**kw):
    base = dict(
        monitor="full",
        value=1.5,
        breach=False,
        entries=("full",),
        degraded=False,
        reason="",
        control=(0.1, 0.2),
    )
    base.update(kw)
    return MonitorVerdict(**base)


def _verdict(**kw):
    mons = tuple(_mv(monitor=m) for m in ("full", "prediction", "negotiation"))
    base = dict(
        run="r1", log="k729_004", ego=1, other=2, seq=3, timestamp_ms=100, monitors=mons,
        latency_ms={"total": 1.0}, worker="w0",
    )  # fmt: skip
    base.update(kw)
    return Verdict(**base)


def test_values_off_the_hot_path_are_normalised_as_before():
    m = _mv(
        value=np.float64(2.5), control=[np.float64(0.25), 1], entries=["a-1.00:+0.00"], breach=np.bool_(True)
    )
    assert type(m.value) is float and m.value == 2.5
    assert m.control == (0.25, 1.0) and all(type(c) is float for c in m.control)
    assert m.entries == ("a-1.00:+0.00",) and type(m.entries) is tuple
    assert m.breach is True
    v = _verdict(ego=np.int64(7), seq=np.int32(4))
    assert type(v.ego) is int and v.ego == 7 and type(v.seq) is int and v.seq == 4


@pytest.mark.parametrize(
    "kw",
    [
        {"value": math.nan},
        {"value": math.inf},
        {"value": -math.inf},
        {"value": "1.0"},
        {"breach": 1},
        {"degraded": None},
        {"monitor": "fully"},
        {"monitor": 3},
        {"entries": ("",)},
        {"entries": ("x" * 200,)},
        {"entries": (1,)},
        {"control": (0.1,)},
        {"control": (0.1, 0.2, 0.3)},
        {"control": (True, 0.0)},
        {"control": (math.nan, 0.0)},
        {"reason": "x" * 5000},
    ],
)
def test_monitor_verdict_rejects_what_the_kinds_reject(kw):
    with pytest.raises(MessageError):
        _mv(**kw)


@pytest.mark.parametrize(
    "kw",
    [
        {"ego": True},
        {"ego": -1},
        {"ego": 2**63},
        {"seq": 1.0},
        {"run": "bad id!"},
        {"run": ""},
        {"worker": "x" * 500},
        {"latency_ms": {"total": -1.0}},
        {"ego": 2, "other": 2},
    ],
)
def test_verdict_rejects_what_the_kinds_reject(kw):
    with pytest.raises(MessageError):
        _verdict(**kw)


def test_identifier_cache_does_not_admit_a_bad_identifier():
    good = _verdict(run="run_ok-1")
    assert good.run == "run_ok-1"
    with pytest.raises(MessageError):
        _verdict(run="run ok")  # a space is not an identifier character, seen or not


def test_negotiation_result_bounds_and_round_trip():
    kw = dict(
        run="r1", log="L", ego=1, other=2, seq=0, timestamp_ms=0, belief_leader=0.5, kept=(0, 3),
        kept_mass=1.0, entries=("a-1.00:+0.00", "full"), a_intervals=np.zeros((0, 2)), degraded="",
    )  # fmt: skip
    r = NegotiationResult(**kw)
    back = decode(r.to_wire())
    assert back == r and type(back.kept) is tuple and type(back.entries) is tuple
    for bad in (
        {"belief_leader": 1.5},
        {"kept_mass": -0.1},
        {"kept": (-1,)},
        {"kept": (2**31,)},
        {"kept": (True,)},
    ):
        with pytest.raises(MessageError):
            NegotiationResult(**{**kw, **bad})


def test_decoded_sequences_of_scalars_are_checked():
    v = _verdict()
    assert decode(v.to_wire()) == v
    import msgpack

    obj = msgpack.unpackb(v.to_wire(), raw=False)
    obj["monitors"][0]["control"] = [0.1, float("nan")]
    with pytest.raises(MessageError):
        decode(msgpack.packb(obj, use_bin_type=True))
    obj["monitors"][0]["control"] = [0.1, 2]  # an integer where a float is due: accepted as before
    assert decode(msgpack.packb(obj, use_bin_type=True)).monitors[0].control == (0.1, 2.0)


@pytest.mark.parametrize(
    "path, bad",
    [
        (("ego",), True),
        (("ego",), -1),
        (("seq",), 1.5),
        (("run",), "bad id!"),
        (("worker",), ""),
        (("monitors", 0, "monitor"), "fully"),
        (("monitors", 1, "value"), float("nan")),
        (("monitors", 1, "value"), float("inf")),
        (("monitors", 2, "breach"), 1),
        (("monitors", 2, "entries"), ["ok", 3]),
        (("monitors", 2, "entries"), [""]),
        (("monitors", 0, "control"), [0.1]),
        (("monitors", 0, "reason"), "x" * 5000),
    ],
)
def test_decoding_rejects_what_the_kinds_reject(path, bad):
    import msgpack

    obj = msgpack.unpackb(_verdict().to_wire(), raw=False)
    target = obj
    for part in path[:-1]:
        target = target[part]
    target[path[-1]] = bad
    with pytest.raises(MessageError):
        decode(msgpack.packb(obj, use_bin_type=True))


def test_decoded_scalars_are_normalised_as_before():
    import msgpack

    obj = msgpack.unpackb(_verdict().to_wire(), raw=False)
    obj["monitors"][0]["value"] = 3  # an integer where a float is due
    obj["latency_ms"] = {"total": 2}
    v = decode(msgpack.packb(obj, use_bin_type=True))
    assert type(v.monitors[0].value) is float and v.monitors[0].value == 3.0
    assert type(v.latency_ms["total"]) is float
    assert type(v.monitors[0].entries) is tuple and type(v.monitors[0].control) is tuple
