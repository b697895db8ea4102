"""Fuzz: >= 10,000 random and mutated inputs per message type; only MessageError may escape."""

from __future__ import annotations

import random
import time

import msgpack
import numpy as np
import pytest

from nabrt.common import messages as m

try:
    from tests.messages_helpers import examples
except ImportError:  # tests/ itself on sys.path (pytest's default rootdir-less import)
    from messages_helpers import examples

N_PER_TYPE = 10_000


def _random_value(rng: random.Random, depth: int = 0):
    r = rng.random()
    if depth > 3 or r < 0.5:
        return rng.choice(
            [
                None,
                True,
                False,
                0,
                -1,
                2**63 - 1,
                -(2**63),
                2**64 - 1,
                rng.randint(-(10**6), 10**6),
                rng.uniform(-1e9, 1e9),
                float("nan"),
                float("inf"),
                -float("inf"),
                1e308,
                "",
                "x",
                "a/b*",
                "full",
                "start",
                "\u00e9" * rng.randint(0, 5),
                b"",
                rng.randbytes(rng.randint(0, 40)),
                "f4",
                "i4",
                "b1",
                [],
                {},
                rng.randint(0, 10),
            ]
        )
    if r < 0.75:
        return [_random_value(rng, depth + 1) for _ in range(rng.randint(0, 4))]
    keys = ["t", "v", "dtype", "shape", "bytes", "x_m", "seq", "run", "agents", "kind", "code"]
    return {
        rng.choice(keys) if rng.random() < 0.7 else str(rng.random()): _random_value(rng, depth + 1)
        for _ in range(rng.randint(0, 4))
    }


def _mutate_obj(rng: random.Random, obj):
    """Replace, drop or add one entry somewhere inside a decoded valid message."""
    if isinstance(obj, dict) and obj:
        key = rng.choice(list(obj))
        op = rng.random()
        out = dict(obj)
        if op < 0.15:
            del out[key]
        elif op < 0.25:
            out[rng.choice(["extra", "t", "v", key])] = _random_value(rng)
        elif op < 0.6 and isinstance(obj[key], (dict, list)):
            out[key] = _mutate_obj(rng, obj[key])
        else:
            out[key] = _random_value(rng)
        return out
    if isinstance(obj, list) and obj:
        out = list(obj)
        i = rng.randrange(len(out))
        op = rng.random()
        if op < 0.2:
            del out[i]
        elif op < 0.35:
            out.insert(i, _random_value(rng))
        elif op < 0.7 and isinstance(out[i], (dict, list)):
            out[i] = _mutate_obj(rng, out[i])
        else:
            out[i] = _random_value(rng)
        return out
    if isinstance(obj, bytes) and obj:
        b = bytearray(obj)
        b[rng.randrange(len(b))] = rng.randrange(256)
        return bytes(b) if rng.random() < 0.7 else bytes(b[: rng.randrange(len(b))])
    return _random_value(rng)


def _mutate_bytes(rng: random.Random, data: bytes) -> bytes:
    b = bytearray(data)
    for _ in range(rng.randint(1, 4)):
        op = rng.random()
        if op < 0.4 and b:
            b[rng.randrange(len(b))] = rng.randrange(256)
        elif op < 0.6 and b:
            del b[rng.randrange(len(b)) :]
        elif op < 0.8:
            b.insert(rng.randrange(len(b) + 1), rng.randrange(256))
        elif b:
            i = rng.randrange(len(b))
            b[i] ^= 1 << rng.randrange(8)
    return bytes(b)


def _inputs(rng: random.Random, msg: m.Message, n: int):
    wire = msg.to_wire()
    raw = msgpack.unpackb(wire, raw=False)
    for i in range(n):
        k = i % 4
        if k == 0:
            yield _mutate_bytes(rng, wire)
        elif k == 1:
            obj = _mutate_obj(rng, raw)
            for _ in range(rng.randint(0, 2)):
                obj = _mutate_obj(rng, obj)
            try:
                yield msgpack.packb(obj, use_bin_type=True)
            except (OverflowError, ValueError, TypeError):
                yield wire[: i % len(wire)]
        elif k == 2:
            try:
                yield msgpack.packb(
                    {"t": msg.TYPE, "v": 1, **(_random_value(rng) if rng.random() < 0.5 else {})},
                    use_bin_type=True,
                )
            except (OverflowError, ValueError, TypeError):
                yield rng.randbytes(8)
        else:
            yield (
                rng.randbytes(rng.randint(0, 64))
                if rng.random() < 0.5
                else _mutate_bytes(rng, _mutate_bytes(rng, wire))
            )


@pytest.mark.parametrize("name", sorted(m.MESSAGE_TYPES))
def test_fuzz_only_message_error(name):
    rng = random.Random(f"nabrt-{name}")
    msg = examples()[name]
    cls = type(msg)
    started = time.perf_counter()
    n_ok = n_err = 0
    for data in _inputs(rng, msg, N_PER_TYPE):
        try:
            out = cls.from_wire(data)
        except m.MessageError:
            n_err += 1
            continue
        n_ok += 1
        # whatever is accepted is a fully valid message that re-encodes and re-decodes equal
        assert type(out) is cls
        assert cls.from_wire(out.to_wire()) == out
        for v in vars(out).values():
            if isinstance(v, np.ndarray) and v.dtype.kind == "f":
                assert np.isfinite(v).all()
    assert n_ok + n_err == N_PER_TYPE
    assert n_err > N_PER_TYPE // 2  # the mutations really produce bad inputs
    assert time.perf_counter() - started < 10.0
