"""Versioned, strictly validated msgpack wire messages (docs/INTERFACES.md).

Every message is a frozen dataclass. ``to_wire()`` gives msgpack bytes of a map
``{"t": <type name>, "v": <version>, <field>: <value>, ...}``; ``Cls.from_wire(b)`` checks
the tag and version and every field (types, finite numbers, array dtype and shape, string and
list lengths, cross-field consistency) and raises :class:`MessageError` — and nothing else —
for any input whatsoever. ``decode(b)`` dispatches on the tag, for services that receive
several types on one key.

Arrays travel as ``{"dtype": "f4"|"f8"|"i4"|"b1", "shape": [...], "bytes": <little-endian
C-order buffer>}``; nothing is ever unpickled. Decoded arrays are read-only views of the
received buffer (messages are immutable); constructing a message copies its arrays.

Example::

    from nabrt.common.messages import Frame, AgentState, decode
    a = AgentState(track_id=3, x_m=1.0, y_m=2.0, psi_rad=0.1, v_mps=5.0,
                   length_m=4.5, width_m=1.8, agent_type="car")
    f = Frame(run="r1", log="k733", seq=0, timestamp_ms=100, agents=(a,))
    assert decode(f.to_wire()) == f
"""

from __future__ import annotations

import enum
import math
import re
import zlib
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, ClassVar, Self, cast

import msgpack
import numpy as np

from nabrt.common.identity import ID_CHARS, MAX_ID_LEN, MONITORS

__all__ = [
    "MessageError",
    "ErrorCode",
    "Message",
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
    "PlanBatch",
    "PredictionBatch",
    "NegotiationBatch",
    "VerdictBatch",
    "BATCH_TYPES",
    "unbatch",
    "verdicts_of",
    "MONITORS",
    "MESSAGE_TYPES",
    "MAX_MESSAGE_BYTES",
    "decode",
    "peek_type",
]

MAX_MESSAGE_BYTES = 64 * 1024 * 1024
"""Largest encoded message accepted or produced (a 1M-state lookup batch is about 20 MB)."""

MAX_TEXT_LEN = 4096
MAX_AGENTS = 10_000
MAX_PAIRS = 200_000
MAX_LIST = 100_000
MAX_ARRAY_ROWS = 4_000_000


_INT64_MIN = -(2**63)
_INT64_MAX = 2**63 - 1
_INT32_MAX = 2**31 - 1
_ID_RE = re.compile(rf"^[{ID_CHARS}]+$")


class MessageError(ValueError):
    """A message could not be built, encoded or decoded; the text says which field and why."""


class ErrorCode(enum.IntEnum):
    """Codes carried by :class:`ErrorReply` (HTTP-like on purpose)."""

    BAD_REQUEST = 400
    NOT_FOUND = 404
    TIMEOUT = 408
    INTERNAL = 500
    UNAVAILABLE = 503


# --------------------------------------------------------------------------------------
# Field kinds: each normalises a Python value (``py``) and checks a decoded wire value
# (``dec``); ``enc`` turns the normalised value into msgpack-able objects.


_Where = Any  # a str, or (parent, field name | list index) formatted only for an error


def _w(where: _Where) -> str:
    """The dotted path of a field, e.g. ``Frame.agents[3].x_m`` (built lazily: decoding is hot)."""
    if isinstance(where, tuple):
        parent, part = where
        return f"{_w(parent)}[{part}]" if isinstance(part, int) else f"{_w(parent)}.{part}"
    return str(where)


class _Kind:
    def py(self, v: Any, where: _Where) -> Any:
        raise NotImplementedError

    def enc(self, v: Any) -> Any:
        return v

    def dec(self, v: Any, where: _Where) -> Any:
        return self.py(v, where)


class _Int(_Kind):
    def __init__(self, lo: int = _INT64_MIN, hi: int = _INT64_MAX) -> None:
        self.lo, self.hi = lo, hi

    def py(self, v: Any, where: _Where) -> int:
        if type(v) is int and self.lo <= v <= self.hi:  # hot path (bool is not int by type)
            return v
        if isinstance(v, (bool, np.bool_)) or not isinstance(v, (int, np.integer)):
            raise MessageError(f"{_w(where)}: expected an integer, got {type(v).__name__}")
        v = int(v)
        if not self.lo <= v <= self.hi:
            raise MessageError(f"{_w(where)}: {v} outside [{self.lo}, {self.hi}]")
        return v

    def dec(self, v: Any, where: _Where) -> int:
        if type(v) is int and self.lo <= v <= self.hi:
            return v
        return self.py(v, where)


class _Float(_Kind):
    def __init__(self, lo: float = -math.inf, hi: float = math.inf) -> None:
        self.lo, self.hi = lo, hi

    def py(self, v: Any, where: _Where) -> float:
        t = type(v)
        if t is float or t is np.float64:  # hot path (building messages): no error text, no isinstance chain
            f = float(v)
            if f - f == 0.0 and self.lo <= f <= self.hi:  # f - f is NaN for inf/NaN
                return f
        if isinstance(v, (bool, np.bool_)) or not isinstance(v, (int, float, np.integer, np.floating)):
            raise MessageError(f"{_w(where)}: expected a number, got {type(v).__name__}")
        try:
            f = float(v)
        except OverflowError:
            raise MessageError(f"{_w(where)}: number too large") from None
        if not math.isfinite(f):
            raise MessageError(f"{_w(where)}: must be finite, got {f}")
        if not self.lo <= f <= self.hi:
            raise MessageError(f"{_w(where)}: {f} outside [{self.lo}, {self.hi}]")
        return f

    def dec(self, v: Any, where: _Where) -> float:
        if type(v) is float and v - v == 0.0 and self.lo <= v <= self.hi:  # v - v is NaN for inf/NaN
            return v
        return self.py(v, where)


class _Bool(_Kind):
    def py(self, v: Any, where: _Where) -> bool:
        if v is True or v is False:  # hot path
            return v
        if not isinstance(v, (bool, np.bool_)):
            raise MessageError(f"{_w(where)}: expected true or false, got {type(v).__name__}")
        return bool(v)


class _Str(_Kind):
    def __init__(
        self,
        max_len: int = MAX_TEXT_LEN,
        *,
        min_len: int = 0,
        ident: bool = False,
        choices: tuple[str, ...] | None = None,
    ) -> None:
        self.max_len, self.min_len, self.ident, self.choices = max_len, min_len, ident, choices

    def py(self, v: Any, where: _Where) -> str:
        if type(v) is str and self.min_len <= len(v) <= self.max_len:  # hot path
            if self.choices is not None:
                if v in self.choices:
                    return v
            elif not self.ident or v in _IDS_SEEN:
                return v
        if not isinstance(v, str):
            raise MessageError(f"{_w(where)}: expected a string, got {type(v).__name__}")
        if self.choices is not None and v not in self.choices:
            raise MessageError(f"{_w(where)}: {v[:40]!r} is not one of {', '.join(self.choices)}")
        if not self.min_len <= len(v) <= self.max_len:
            raise MessageError(f"{_w(where)}: length {len(v)} outside [{self.min_len}, {self.max_len}]")
        if self.ident:
            if not _ID_RE.match(v):
                raise MessageError(
                    f"{_w(where)}: {v[:40]!r} is not an identifier (letters, digits, _.:+-=@,~)"
                )
            if len(_IDS_SEEN) >= _IDS_SEEN_MAX:
                _IDS_SEEN.clear()
            _IDS_SEEN.add(v)
        return v

    def dec(self, v: Any, where: _Where) -> str:
        return self.py(v, where)


# Identifiers (run, log, worker names) repeat in every message: each is checked against _ID_RE once.
_IDS_SEEN: set[str] = set()
_IDS_SEEN_MAX = 100_000


def _items_fast(item: _Kind) -> Any:
    """For a sequence of scalars: ``f(items) -> bool``, true when every item passes its kind's hot
    path unchanged (``py`` and ``dec`` would return each item itself), so the sequence can be kept
    as it is; ``None`` for other kinds (checked item by item)."""
    t = type(item)
    if t is _Str and isinstance(item, _Str) and item.choices is None and not item.ident:
        s_lo, s_hi = item.min_len, item.max_len
        return lambda v: all(type(x) is str and s_lo <= len(x) <= s_hi for x in v)
    if t is _Float and isinstance(item, _Float):
        f_lo, f_hi = item.lo, item.hi
        return lambda v: all(type(x) is float and x - x == 0.0 and f_lo <= x <= f_hi for x in v)
    if t is _Int and isinstance(item, _Int):
        i_lo, i_hi = item.lo, item.hi
        return lambda v: all(type(x) is int and i_lo <= x <= i_hi for x in v)
    return None


class _Seq(_Kind):
    """A tuple of items of one kind (on the wire, a msgpack array)."""

    def __init__(self, item: _Kind, max_len: int = MAX_LIST, min_len: int = 0) -> None:
        self.item, self.max_len, self.min_len = item, max_len, min_len
        self._plain = type(item).enc is _Kind.enc  # items encode as themselves: enc is list(v)
        self._fast = _items_fast(item)  # every item on its kind's hot path (kept as it is), or None

    def _check_len(self, v: Any, where: _Where) -> None:
        if not isinstance(v, (list, tuple)):
            raise MessageError(f"{_w(where)}: expected a list, got {type(v).__name__}")
        if not self.min_len <= len(v) <= self.max_len:
            raise MessageError(f"{_w(where)}: {len(v)} items, allowed [{self.min_len}, {self.max_len}]")

    def py(self, v: Any, where: _Where) -> tuple:
        fast = self._fast
        if fast is not None and type(v) is tuple and self.min_len <= len(v) <= self.max_len and fast(v):
            return v  # hot path: each item is what its kind's py returns for it (the same objects)
        if isinstance(v, np.ndarray):
            v = v.tolist()
        self._check_len(v, where)
        item = self.item
        if type(item) is _Msg:  # hot path: nested messages are validated already, check their type
            cls = item.cls
            for x in v:
                if type(x) is not cls:
                    break
            else:
                return v if type(v) is tuple else tuple(v)
        py = item.py
        return tuple([py(x, (where, i)) for i, x in enumerate(v)])

    def enc(self, v: tuple) -> list:
        if self._plain:
            return list(v)
        return [self.item.enc(x) for x in v]

    def dec(self, v: Any, where: _Where) -> tuple:
        fast = self._fast
        if fast is not None and type(v) is list and self.min_len <= len(v) <= self.max_len and fast(v):
            return tuple(v)  # hot path: each item is what its kind's dec returns for it
        self._check_len(v, where)
        return tuple([self.item.dec(x, (where, i)) for i, x in enumerate(v)])


class _Interval(_Seq):
    """``(lo, hi)`` of finite floats with lo <= hi."""

    def __init__(self) -> None:
        super().__init__(_Float(), max_len=2, min_len=2)

    def _order(self, t: tuple, where: _Where) -> tuple:
        if t[0] > t[1]:
            raise MessageError(f"{_w(where)}: lower bound {t[0]} above upper bound {t[1]}")
        return t

    def py(self, v: Any, where: _Where) -> tuple:
        return self._order(super().py(v, where), where)

    def dec(self, v: Any, where: _Where) -> tuple:
        return self._order(super().dec(v, where), where)


class _FloatMap(_Kind):
    """``dict[str, float]`` with short keys (on the wire, a msgpack map)."""

    def __init__(self, max_len: int = 64, lo: float = -math.inf) -> None:
        self.key, self.val, self.max_len = _Str(MAX_ID_LEN, min_len=1), _Float(lo=lo), max_len

    def py(self, v: Any, where: _Where) -> dict:
        if type(v) is dict and len(v) <= self.max_len:  # hot path: short str keys, finite floats in range
            key, val = self.key, self.val
            out = {}
            for k, x in v.items():
                if type(k) is not str or not key.min_len <= len(k) <= key.max_len:
                    break
                t = type(x)
                if t is not float and t is not np.float64:
                    break
                f = float(x)
                if not (f - f == 0.0 and val.lo <= f <= val.hi):
                    break
                out[k] = f
            else:
                return out
        if not isinstance(v, Mapping):
            raise MessageError(f"{_w(where)}: expected a map, got {type(v).__name__}")
        if len(v) > self.max_len:
            raise MessageError(f"{_w(where)}: {len(v)} entries, at most {self.max_len}")
        return {
            self.key.py(k, f"{_w(where)} key"): self.val.py(x, f"{_w(where)}[{k!r}]") for k, x in v.items()
        }

    def enc(self, v: dict) -> dict:
        return dict(v)


class _Msg(_Kind):
    """A nested message (on the wire, a map of its fields without the tag)."""

    def __init__(self, cls: type[Message]) -> None:
        self.cls = cls

    def py(self, v: Any, where: _Where) -> Any:
        if type(v) is not self.cls:
            raise MessageError(f"{_w(where)}: expected {self.cls.__name__}, got {type(v).__name__}")
        return v

    def enc(self, v: Any) -> dict:
        return v._to_obj()

    def dec(self, v: Any, where: _Where) -> Any:
        return self.cls._from_obj(v, where)


_DTYPES: dict[str, np.dtype] = {
    "f4": np.dtype("<f4"),
    "f8": np.dtype("<f8"),
    "i4": np.dtype("<i4"),
    "b1": np.dtype("|b1"),
}
_DTYPE_CODE = {dt: code for code, dt in _DTYPES.items()}
_ARRAY_KEYS = frozenset(("dtype", "shape", "bytes"))


class _Array(_Kind):
    """A numpy array with allowed dtypes and a shape pattern (``None`` = any length)."""

    def __init__(self, codes: tuple[str, ...], shape: tuple[int | None, ...]) -> None:
        self.codes, self.shape = codes, shape
        self.default = _DTYPES[codes[-1]]  # Python-side values are cast to this unless already allowed
        self._exact = tuple(_DTYPES[c] for c in codes)  # an array of one of these needs no cast

    def _check(self, a: np.ndarray, where: _Where) -> np.ndarray:
        if a.ndim != len(self.shape):
            raise MessageError(f"{_w(where)}: expected {len(self.shape)} dimensions, got shape {a.shape}")
        for dim, want in zip(a.shape, self.shape):
            if want is not None and dim != want:
                raise MessageError(f"{_w(where)}: expected shape {self._pattern()}, got {a.shape}")
        if a.shape and a.shape[0] > MAX_ARRAY_ROWS:
            raise MessageError(f"{_w(where)}: {a.shape[0]} rows, at most {MAX_ARRAY_ROWS}")
        # finite: a finite sum means every element is finite (NaN and infinities propagate); only a
        # sum that overflows needs the element-wise test
        if a.dtype.kind == "f" and a.size and not math.isfinite(a.sum()) and not np.isfinite(a).all():
            raise MessageError(f"{_w(where)}: contains NaN or infinity")
        return a

    def _pattern(self) -> str:
        return "(" + ", ".join("N" if d is None else str(d) for d in self.shape) + ")"

    def py(self, v: Any, where: _Where) -> np.ndarray:
        if type(v) is np.ndarray and v.dtype in self._exact:  # hot path: already an allowed dtype
            a = v.copy(order="C")  # messages are immutable: a copy the caller cannot change
            a.setflags(write=False)
            return self._check(a, where)
        try:
            a = np.asarray(v)
        except Exception as exc:  # ragged lists and the like
            raise MessageError(f"{_w(where)}: not an array: {exc}") from None
        target = next(
            (
                dt
                for dt in (_DTYPES[c] for c in self.codes)
                if dt.kind == a.dtype.kind and dt.itemsize == a.dtype.itemsize
            ),
            self.default,
        )
        kind = a.dtype.kind
        if a.size:
            if kind not in "biuf":
                raise MessageError(f"{_w(where)}: dtype {a.dtype} cannot be used as {target}")
            if target.kind == "b" and kind != "b":
                raise MessageError(f"{_w(where)}: expected booleans, got {a.dtype}")
            if target.kind == "i":
                if kind == "f" and not (np.isfinite(a).all() and (a == np.round(a)).all()):
                    raise MessageError(f"{_w(where)}: expected integers, got non-integral {a.dtype} values")
                info = np.iinfo(target)
                if kind != "b" and (a.min() < info.min or a.max() > info.max):
                    raise MessageError(f"{_w(where)}: values outside the {target} range")
        a = np.array(a, dtype=target, order="C", copy=True)
        a.setflags(write=False)
        return self._check(a, where)

    def enc(self, v: np.ndarray) -> dict:
        a = np.ascontiguousarray(v, dtype=v.dtype.newbyteorder("<") if v.dtype.kind != "b" else v.dtype)
        return {"dtype": _DTYPE_CODE[a.dtype], "shape": list(a.shape), "bytes": a.tobytes()}

    def dec(self, v: Any, where: _Where) -> np.ndarray:
        if type(v) is not dict or v.keys() != _ARRAY_KEYS:
            raise MessageError(f"{_w(where)}: expected an array map with keys dtype, shape, bytes")
        code, shape, buf = v["dtype"], v["shape"], v["bytes"]
        if not isinstance(code, str) or code not in self.codes:
            raise MessageError(f"{_w(where)}: dtype {code!r} not allowed (allowed: {', '.join(self.codes)})")
        if (
            not isinstance(shape, list)
            or len(shape) != len(self.shape)
            or not all(type(d) is int and 0 <= d <= MAX_MESSAGE_BYTES for d in shape)
        ):
            raise MessageError(f"{_w(where)}: bad shape {shape!r}, expected {self._pattern()}")
        if not isinstance(buf, bytes):
            raise MessageError(f"{_w(where)}: bytes must be binary, got {type(buf).__name__}")
        dt = _DTYPES[code]
        n = math.prod(shape)
        if n * dt.itemsize != len(buf):
            raise MessageError(f"{_w(where)}: {len(buf)} bytes do not match shape {tuple(shape)} of {code}")
        if code == "b1" and buf.translate(None, b"\x00\x01"):
            raise MessageError(f"{_w(where)}: boolean array holds values other than 0 and 1")
        a = np.frombuffer(buf, dtype=dt).reshape(shape)  # read-only view; '<' is native here
        return self._check(a, where)


def _inline_hot_path(kind: _Kind, k: int, ns: dict[str, Any]) -> str:
    """The hot-path test of ``kind.py`` as an expression over ``v`` (constants put in ``ns`` under
    names suffixed ``k``): true exactly where ``py`` would return ``v`` itself; '' for kinds whose
    ``py`` is always called."""
    t = type(kind)
    if t is _Int and isinstance(kind, _Int):
        ns[f"L{k}"], ns[f"H{k}"] = kind.lo, kind.hi
        return f"type(v) is int and L{k} <= v <= H{k}"
    if t is _Float and isinstance(kind, _Float):
        ns[f"L{k}"], ns[f"H{k}"] = kind.lo, kind.hi
        return f"type(v) is float and v - v == 0.0 and L{k} <= v <= H{k}"
    if t is _Bool:
        return "v is True or v is False"
    if t is _Str and isinstance(kind, _Str):
        ns[f"L{k}"], ns[f"H{k}"] = kind.min_len, kind.max_len
        cond = f"type(v) is str and L{k} <= len(v) <= H{k}"
        if kind.choices is not None:
            ns[f"C{k}"] = frozenset(kind.choices)
            return cond + f" and v in C{k}"
        if kind.ident:
            return cond + " and v in _IDS_SEEN"
        return cond
    if t is _Seq and isinstance(kind, _Seq) and kind._fast is not None:
        ns[f"L{k}"], ns[f"H{k}"], ns[f"F{k}"] = kind.min_len, kind.max_len, kind._fast
        return f"type(v) is tuple and L{k} <= len(v) <= H{k} and F{k}(v)"
    return ""


def _inline_dec_hot_path(kind: _Kind, k: int, ns: dict[str, Any]) -> tuple[str, str]:
    """``(test, value)``: the hot-path test of ``kind.dec`` over a decoded ``v`` and what it then
    returns (``v``, or ``tuple(v)`` for a list of scalars); ``('', '')`` for kinds always called.
    Only kinds whose ``dec`` is their ``py`` (or ``_Int``/``_Float``'s own, the same test) qualify."""
    t = type(kind)
    if t is _Seq and isinstance(kind, _Seq) and kind._fast is not None:
        ns[f"L{k}"], ns[f"H{k}"], ns[f"F{k}"] = kind.min_len, kind.max_len, kind._fast
        return f"(type(v) is list and L{k} <= len(v) <= H{k} and F{k}(v))", "tuple(v)"
    if t in (_Int, _Float, _Bool, _Str):
        cond = _inline_hot_path(kind, k, ns)
        return (f"({cond})", "v") if cond else ("", "")
    return "", ""


# --------------------------------------------------------------------------------------
# Message base


_REGISTRY: dict[str, type[Message]] = {}

_PACK_LIMITS = dict(
    raw=False,
    strict_map_key=True,
    use_list=True,
    max_bin_len=MAX_MESSAGE_BYTES,
    max_str_len=1024 * 1024,
    max_array_len=MAX_ARRAY_ROWS,
    max_map_len=1024,
    max_ext_len=0,
)


def _unpack(data: Any) -> Any:
    if type(data).__name__ == "ZBytes":  # zenoh payload, without importing zenoh here
        try:
            data = data.to_bytes()
        except Exception as exc:
            raise MessageError(f"cannot read the payload: {exc}") from None
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise MessageError(f"expected bytes, got {type(data).__name__}")
    if isinstance(data, memoryview):
        data = data.tobytes()
    if len(data) > MAX_MESSAGE_BYTES:
        raise MessageError(f"message of {len(data)} bytes exceeds the limit of {MAX_MESSAGE_BYTES}")
    if len(data) == 0:
        raise MessageError("empty message")
    try:
        return msgpack.unpackb(data, **_PACK_LIMITS)
    except Exception as exc:
        raise MessageError(f"not a valid msgpack message: {type(exc).__name__}: {exc}") from None


class Message:
    """Base of all wire messages. Subclasses are frozen dataclasses declaring ``_kinds``."""

    TYPE: ClassVar[str]
    VERSION: ClassVar[int] = 1
    _kinds: ClassVar[dict[str, _Kind]]
    _py_init: ClassVar[Any]  # per class, made on first use (_make_py_init)
    _dec_init: ClassVar[Any]  # per class, made on first use (_make_dec_init)

    def __init_subclass__(cls, **kw: Any) -> None:
        super().__init_subclass__(**kw)
        cls.TYPE = cls.__name__
        if not cls.TYPE.startswith("_"):  # abstract bases (``_Batch``) are not wire types
            _REGISTRY[cls.TYPE] = cls

    def __post_init__(self) -> None:
        init = type(self).__dict__.get("_py_init")
        if init is None:
            init = type(self)._make_py_init()
        init(self.__dict__)  # frozen dataclass without slots: normalise in place (hot path)
        self._validate()

    @classmethod
    def _make_py_init(cls) -> Any:
        """Per class, once: a function that normalises the fields in place, ``d[name] =
        kind.py(d[name], where)`` for each, except that a value on its kind's hot path (one that
        ``py`` returns as it is: an exact int, float, bool or str in range, a tuple of such) is
        recognised inline and left alone, without the call (building messages is hot)."""
        tag = cls.TYPE
        ns: dict[str, Any] = {"_IDS_SEEN": _IDS_SEEN}
        lines = ["def _py_init(d):"]
        for k, (name, kind) in enumerate(cls._kinds.items()):
            ns[f"P{k}"], ns[f"W{k}"] = kind.py, (tag, name)
            cond = _inline_hot_path(kind, k, ns)
            lines.append(f"    v = d[{name!r}]")
            if cond:
                lines.append(f"    if not ({cond}):")
                lines.append(f"        d[{name!r}] = P{k}(v, W{k})")
            else:
                lines.append(f"    d[{name!r}] = P{k}(v, W{k})")
        if len(lines) == 1:
            lines.append("    pass")
        exec("\n".join(lines), ns)  # the source is generated from the class's own field kinds only
        init = ns["_py_init"]
        cls._py_init = init
        return init

    def _validate(self) -> None:
        """Cross-field checks (lengths that must agree, ranges between fields)."""

    def __eq__(self, other: object) -> bool:
        if type(other) is not type(self):
            return NotImplemented
        for name in self._kinds:
            a, b = getattr(self, name), getattr(other, name)
            if isinstance(a, np.ndarray):
                if a.dtype != b.dtype or a.shape != b.shape or not np.array_equal(a, b):
                    return False
            elif a != b:
                return False
        return True

    __hash__ = None  # type: ignore[assignment]  # arrays make messages unhashable

    # -- wire ---------------------------------------------------------------------------
    def _to_obj(self) -> dict:
        return {name: kind.enc(getattr(self, name)) for name, kind in self._kinds.items()}

    @classmethod
    def _from_obj(cls, obj: Any, where: _Where) -> Self:
        if not isinstance(obj, dict):
            raise MessageError(f"{_w(where)}: expected a map, got {type(obj).__name__}")
        kinds = cls._kinds
        if obj.keys() != kinds.keys():
            missing = [n for n in kinds if n not in obj]
            if missing:
                raise MessageError(f"{_w(where)}: missing field(s) {', '.join(missing)}")
            extra = sorted(str(k) for k in obj if k not in kinds)
            raise MessageError(f"{_w(where)}: unknown field(s) {', '.join(extra)[:200]}")
        self = object.__new__(cls)
        dec = cls.__dict__.get("_dec_init")
        if dec is None:
            dec = cls._make_dec_init()
        dec(self.__dict__, obj, where)  # frozen dataclass without slots: fill its dict directly (hot path)
        self._validate()
        return self

    @classmethod
    def _make_dec_init(cls) -> Any:
        """Per class, once: a function that fills an instance's dict from a decoded map, ``d[name] =
        kind.dec(obj[name], (where, name))`` field by field, except that a value on its kind's hot
        path (what ``dec`` returns as it is; a list of such scalars becomes a tuple) is recognised
        inline, without the call and its error path."""
        ns: dict[str, Any] = {"_IDS_SEEN": _IDS_SEEN}
        lines = ["def _dec_init(d, obj, where):"]
        for k, (name, kind) in enumerate(cls._kinds.items()):
            ns[f"D{k}"] = kind.dec
            cond, keep = _inline_dec_hot_path(kind, k, ns)
            lines.append(f"    v = obj[{name!r}]")
            if cond:
                lines.append(f"    d[{name!r}] = {keep} if {cond} else D{k}(v, (where, {name!r}))")
            else:
                lines.append(f"    d[{name!r}] = D{k}(v, (where, {name!r}))")
        if len(lines) == 1:
            lines.append("    pass")
        exec("\n".join(lines), ns)  # the source is generated from the class's own field kinds only
        dec = ns["_dec_init"]
        cls._dec_init = dec
        return dec

    def to_wire(self) -> bytes:
        """msgpack bytes ``{"t": TYPE, "v": VERSION, ...fields}``; raises MessageError if too large."""
        obj = {"t": self.TYPE, "v": self.VERSION}
        obj.update(self._to_obj())
        try:
            data = msgpack.packb(obj, use_bin_type=True)
        except Exception as exc:
            raise MessageError(f"{self.TYPE}: cannot encode: {exc}") from None
        if len(data) > MAX_MESSAGE_BYTES:
            raise MessageError(f"{self.TYPE}: {len(data)} bytes exceeds the limit of {MAX_MESSAGE_BYTES}")
        return data

    @classmethod
    def from_wire(cls, data: Any) -> Self:
        """Decode and validate; any failure is a MessageError naming the field."""
        obj = _unpack(data)
        try:
            msg = _dispatch(obj)
        except MessageError:
            raise
        except Exception as exc:  # belt and braces: nothing but MessageError escapes
            raise MessageError(f"invalid message: {type(exc).__name__}: {exc}") from None
        if cls is not Message and type(msg) is not cls:
            raise MessageError(f"expected a {cls.TYPE} message, got {msg.TYPE}")
        return cast(Self, msg)  # checked just above: msg is a cls (or cls is Message)


def _dispatch(obj: Any) -> Message:
    if not isinstance(obj, dict):
        raise MessageError(f"message must be a map, got {type(obj).__name__}")
    tag, version = obj.get("t"), obj.get("v")
    if not isinstance(tag, str) or tag not in _REGISTRY:
        raise MessageError(f"unknown message type {str(tag)[:40]!r}")
    cls = _REGISTRY[tag]
    if type(version) is not int or version != cls.VERSION:
        raise MessageError(
            f"{tag}: unsupported version {str(version)[:20]!r} (this build reads {cls.VERSION})"
        )
    del obj["t"], obj["v"]  # a fresh map from msgpack: the rest are the fields
    return cls._from_obj(obj, tag)


def decode(data: Any) -> Message:
    """Decode any known message type (dispatch on the tag); raises MessageError."""
    return Message.from_wire(data)


def peek_type(data: Any) -> str:
    """The type tag of an encoded message without validating its fields; raises MessageError."""
    obj = _unpack(data)
    tag = obj.get("t") if isinstance(obj, dict) else None
    if not isinstance(tag, str) or tag not in _REGISTRY:
        raise MessageError(f"unknown message type {str(tag)[:40]!r}")
    return tag


# --------------------------------------------------------------------------------------
# Message types (names and fields: docs/INTERFACES.md)

_ID = _Str(MAX_ID_LEN, min_len=1, ident=True)
_SHORT = _Str(MAX_ID_LEN)
_TEXT = _Str(MAX_TEXT_LEN)
_TRACK = _Int(0, _INT64_MAX)
_SEQ = _Int(0, _INT64_MAX)
_TIME_MS = _Int()
_FLOATS = ("f4", "f8")


def _same_rows(where: str, **arrays: np.ndarray) -> int:
    vals = iter(arrays.values())
    n = next(vals).shape[0]
    if all(a.shape[0] == n for a in vals):  # hot path
        return n
    rows = {name: a.shape[0] for name, a in arrays.items()}
    if len(set(rows.values())) > 1:
        raise MessageError(f"{_w(where)}: row counts differ: {rows}")
    return next(iter(rows.values()))


@dataclass(frozen=True, eq=False)
class AgentState(Message):
    """One agent at one instant: position in the map frame, heading (rad), speed (m/s), size."""

    track_id: int
    x_m: float
    y_m: float
    psi_rad: float
    v_mps: float
    length_m: float
    width_m: float
    agent_type: str

    _kinds = {
        "track_id": _TRACK,
        "x_m": _Float(),
        "y_m": _Float(),
        "psi_rad": _Float(),
        "v_mps": _Float(lo=0.0),
        "length_m": _Float(lo=0.0),
        "width_m": _Float(lo=0.0),
        "agent_type": _Str(32, min_len=1),
    }


@dataclass(frozen=True, eq=False)
class Frame(Message):
    """All agents of one log at one timestamp; ``seq`` counts frames of the log from 0."""

    run: str
    log: str
    seq: int
    timestamp_ms: int
    agents: tuple[AgentState, ...]

    _kinds = {
        "run": _ID,
        "log": _ID,
        "seq": _SEQ,
        "timestamp_ms": _TIME_MS,
        "agents": _Seq(_Msg(AgentState), MAX_AGENTS),
    }

    def _validate(self) -> None:
        ids = [a.track_id for a in self.agents]
        if len(set(ids)) != len(ids):
            raise MessageError("Frame.agents: duplicate track_id")


#: RunControl.pacing values
PACINGS = ("realtime", "offline")


@dataclass(frozen=True, eq=False)
class RunControl(Message):
    """Start (with the pair list) or end marker of one log's replay in a run."""

    run: str
    log: str
    kind: str
    pairs: tuple[tuple[int, int], ...]
    n_frames: int
    last_seq: int
    # "offline" (--speed max): the arbiter waits for every stage that has a live worker instead of
    # timing a step out, so verdicts do not depend on load; "realtime": deadlines apply
    pacing: str = "realtime"

    _kinds = {
        "run": _ID,
        "log": _ID,
        "kind": _Str(choices=("start", "end")),
        "pairs": _Seq(_Seq(_TRACK, 2, 2), MAX_PAIRS),
        "n_frames": _Int(0),
        "last_seq": _Int(-1),
        "pacing": _Str(choices=PACINGS),
    }

    def _validate(self) -> None:
        for i, (ego, other) in enumerate(self.pairs):
            if ego == other:
                raise MessageError(f"RunControl.pairs[{i}]: ego and other are the same track {ego}")


def _check_path(tag: str, times_s: np.ndarray, path_xy: np.ndarray, speed_mps: np.ndarray) -> None:
    n = _same_rows(tag, times_s=times_s, path_xy=path_xy, speed_mps=speed_mps)
    if n == 0:
        raise MessageError(f"{tag}: empty trajectory")
    if n > 1 and (times_s[1:] < times_s[:-1]).any():
        raise MessageError(f"{tag}.times_s: time goes backwards")
    if speed_mps.min() < 0:  # finite already: min is exact
        raise MessageError(f"{tag}.speed_mps: negative speed")


@dataclass(frozen=True, eq=False)
class Plan(Message):
    """The ego's own plan (in replay: its logged motion over the negotiation horizon)."""

    run: str
    log: str
    track_id: int
    seq: int
    timestamp_ms: int
    times_s: np.ndarray
    path_xy: np.ndarray
    speed_mps: np.ndarray

    _kinds = {
        "run": _ID,
        "log": _ID,
        "track_id": _TRACK,
        "seq": _SEQ,
        "timestamp_ms": _TIME_MS,
        "times_s": _Array(_FLOATS, (None,)),
        "path_xy": _Array(_FLOATS, (None, 2)),
        "speed_mps": _Array(_FLOATS, (None,)),
    }

    def _validate(self) -> None:
        _check_path("Plan", self.times_s, self.path_xy, self.speed_mps)


@dataclass(frozen=True, eq=False)
class Prediction(Message):
    """Predicted most-likely trajectory of one track and its widened control bounds."""

    run: str
    log: str
    track_id: int
    seq: int
    timestamp_ms: int
    times_s: np.ndarray
    path_xy: np.ndarray
    speed_mps: np.ndarray
    a_bound_mps2: tuple[float, float]
    omega_bound_radps: tuple[float, float]
    model_version: str
    margin_version: str
    used_map: bool
    degraded: str

    _kinds = {
        "run": _ID,
        "log": _ID,
        "track_id": _TRACK,
        "seq": _SEQ,
        "timestamp_ms": _TIME_MS,
        "times_s": _Array(_FLOATS, (None,)),
        "path_xy": _Array(_FLOATS, (None, 2)),
        "speed_mps": _Array(_FLOATS, (None,)),
        "a_bound_mps2": _Interval(),
        "omega_bound_radps": _Interval(),
        "model_version": _SHORT,
        "margin_version": _SHORT,
        "used_map": _Bool(),
        "degraded": _TEXT,
    }

    def _validate(self) -> None:
        _check_path("Prediction", self.times_s, self.path_xy, self.speed_mps)


@dataclass(frozen=True, eq=False)
class NegotiationResult(Message):
    """Algorithm 1's output for one (ego, other) pair: kept controllers and the BRT entries.

    ``entry_mass`` empty: the union is every entry (Algorithm 1 chose them). Else one probability per
    entry, and the arbiter forms the least conservative union of mass >= delta at the pair's state
    (``negotiation.union = "value"``, ``belief.credible_union``). Version 2 added it."""

    VERSION = 2

    run: str
    log: str
    ego: int
    other: int
    seq: int
    timestamp_ms: int
    belief_leader: float
    kept: tuple[int, ...]
    kept_mass: float
    entries: tuple[str, ...]
    a_intervals: np.ndarray
    degraded: str
    entry_mass: tuple[float, ...] = ()

    _kinds = {
        "run": _ID,
        "log": _ID,
        "ego": _TRACK,
        "other": _TRACK,
        "seq": _SEQ,
        "timestamp_ms": _TIME_MS,
        "belief_leader": _Float(0.0, 1.0),
        "kept": _Seq(_Int(0, _INT32_MAX), MAX_LIST),
        "kept_mass": _Float(0.0, 1.0),
        "entries": _Seq(_Str(MAX_ID_LEN, min_len=1), MAX_LIST),
        "a_intervals": _Array(_FLOATS, (None, 2)),
        "degraded": _TEXT,
        "entry_mass": _Seq(_Float(0.0, 1.0), MAX_LIST),
    }

    def _validate(self) -> None:
        if self.ego == self.other:
            raise MessageError("NegotiationResult: ego and other are the same track")
        if self.entry_mass and (len(self.entry_mass) != len(self.entries) or not sum(self.entry_mass) > 0):
            raise MessageError(
                "NegotiationResult.entry_mass: needs one probability per entry, not all zero "
                f"({len(self.entry_mass)} for {len(self.entries)} entries)"
            )
        if self.a_intervals.size and np.any(self.a_intervals[:, 0] > self.a_intervals[:, 1]):
            raise MessageError("NegotiationResult.a_intervals: a lower bound is above its upper bound")


@dataclass(frozen=True, eq=False)
class LookupRequest(Message):
    """A batch of relative states; state i is looked up in the union of entry_sets[set_index[i]]."""

    cache_id: str
    states: np.ndarray
    entry_sets: tuple[tuple[str, ...], ...]
    set_index: np.ndarray

    _kinds = {
        "cache_id": _ID,
        "states": _Array(("f4",), (None, 5)),
        "entry_sets": _Seq(_Seq(_Str(MAX_ID_LEN, min_len=1), 4096, 1), MAX_LIST),
        "set_index": _Array(("i4",), (None,)),
    }

    def _validate(self) -> None:
        _same_rows("LookupRequest", states=self.states, set_index=self.set_index)
        if self.set_index.size and (self.set_index.min() < 0 or self.set_index.max() >= len(self.entry_sets)):
            raise MessageError(f"LookupRequest.set_index: values must lie in [0, {len(self.entry_sets)})")


@dataclass(frozen=True, eq=False)
class LookupReply(Message):
    """Values, gradients, in-grid flags and the minimising entry (index into its set) per state.

    Rows outside the grid carry finite placeholder values and ``in_grid`` False.
    """

    cache_id: str
    values: np.ndarray
    gradients: np.ndarray
    in_grid: np.ndarray
    entry_used: np.ndarray

    _kinds = {
        "cache_id": _ID,
        "values": _Array(_FLOATS, (None,)),
        "gradients": _Array(_FLOATS, (None, 5)),
        "in_grid": _Array(("b1",), (None,)),
        "entry_used": _Array(("i4",), (None,)),
    }

    def _validate(self) -> None:
        _same_rows(
            "LookupReply",
            values=self.values,
            gradients=self.gradients,
            in_grid=self.in_grid,
            entry_used=self.entry_used,
        )
        if self.entry_used.size and self.entry_used.min() < 0:
            raise MessageError("LookupReply.entry_used: negative index")


@dataclass(frozen=True, eq=False)
class MonitorVerdict(Message):
    """One monitor's judgement: value V(s), breach (V < 0 or unsafe fallback), safety control."""

    monitor: str
    value: float
    breach: bool
    entries: tuple[str, ...]
    degraded: bool
    reason: str
    control: tuple[float, float]

    _kinds = {
        "monitor": _Str(choices=MONITORS),
        "value": _Float(),
        "breach": _Bool(),
        "entries": _Seq(_Str(MAX_ID_LEN, min_len=1), 4096),
        "degraded": _Bool(),
        "reason": _TEXT,
        "control": _Seq(_Float(), 2, 2),
    }


@dataclass(frozen=True, eq=False)
class Verdict(Message):
    """The three monitors' verdicts for one (ego, other) pair at one frame."""

    run: str
    log: str
    ego: int
    other: int
    seq: int
    timestamp_ms: int
    monitors: tuple[MonitorVerdict, ...]
    latency_ms: dict[str, float]
    worker: str

    _kinds = {
        "run": _ID,
        "log": _ID,
        "ego": _TRACK,
        "other": _TRACK,
        "seq": _SEQ,
        "timestamp_ms": _TIME_MS,
        "monitors": _Seq(_Msg(MonitorVerdict), len(MONITORS)),
        "latency_ms": _FloatMap(64, lo=0.0),
        "worker": _ID,
    }

    def _validate(self) -> None:
        if self.ego == self.other:
            raise MessageError("Verdict: ego and other are the same track")
        names = [m.monitor for m in self.monitors]
        if len(set(names)) != len(names):
            raise MessageError("Verdict.monitors: a monitor appears twice")

    def monitor(self, name: str) -> MonitorVerdict | None:
        """The verdict of monitor ``name`` ("full", "prediction", "negotiation"), if present."""
        for m in self.monitors:
            if m.monitor == name:
                return m
        return None


@dataclass(frozen=True, eq=False)
class ErrorReply(Message):
    """A queryable's failure: an :class:`ErrorCode`, a message, and what was asked."""

    code: int
    message: str
    request: str

    _kinds = {"code": _Int(100, 599), "message": _TEXT, "request": _TEXT}

    def _validate(self) -> None:
        try:
            object.__setattr__(self, "code", ErrorCode(self.code))
        except ValueError:
            raise MessageError(
                f"ErrorReply.code: {self.code} is not one of {', '.join(str(int(c)) for c in ErrorCode)}"
            ) from None


# --------------------------------------------------------------------------------------
# Batches: one message per (run, log, frame, shard) and stage (docs/INTERFACES.md, keys.batch)

_SHARD = _Int(0, 65535)
_N_SHARDS = _Int(1, 65536)


def _ego_shard(log: str, ego: int, n_shards: int) -> int:
    # keys.ego_shard without importing keys (keys stays free of messages and the other way round)
    return zlib.crc32(f"{log}/{ego}".encode()) % n_shards


class _Batch(Message):
    """Items of one stage for every pair (or track) of one shard at one frame.

    The header (run, log, seq, timestamp_ms, shard, n_shards) is repeated in every item on purpose:
    an item is a complete message a core can take as it is. ``_EGO`` names the item field whose
    ego shard must be the batch's (None: not checked, e.g. predictions are of the others)."""

    _ITEMS: ClassVar[str]
    _EGO: ClassVar[str | None]
    run: str
    log: str
    seq: int
    timestamp_ms: int
    shard: int
    n_shards: int

    @property
    def items(self) -> tuple[Message, ...]:
        """The batch's items (Plans, Predictions, NegotiationResults or Verdicts)."""
        return cast(tuple[Message, ...], getattr(self, self._ITEMS))

    def _validate(self) -> None:
        tag = self.TYPE
        if self.shard >= self.n_shards:
            raise MessageError(f"{tag}.shard: {self.shard} not below n_shards {self.n_shards}")
        seen: set[Any] = set()
        for i, it in enumerate(self.items):
            d = it.__dict__
            if (d["run"], d["log"], d["seq"], d["timestamp_ms"]) != (
                self.run,
                self.log,
                self.seq,
                self.timestamp_ms,
            ):
                raise MessageError(
                    f"{tag}.{self._ITEMS}[{i}]: run, log, seq or timestamp differ from the batch"
                )
            ident = d.get("track_id", (d.get("ego"), d.get("other")))
            if ident in seen:
                raise MessageError(f"{tag}.{self._ITEMS}[{i}]: {ident} appears twice")
            seen.add(ident)
            if self._EGO is not None and _ego_shard(self.log, d[self._EGO], self.n_shards) != self.shard:
                raise MessageError(
                    f"{tag}.{self._ITEMS}[{i}]: {self._EGO} {d[self._EGO]} is not in shard {self.shard}"
                )


_BATCH_HEAD: dict[str, _Kind] = {
    "run": _ID,
    "log": _ID,
    "seq": _SEQ,
    "timestamp_ms": _TIME_MS,
    "shard": _SHARD,
    "n_shards": _N_SHARDS,
}


#: the longest history window a PlanBatch may carry (ms)
MAX_HISTORY_MS = 600_000


@dataclass(frozen=True, eq=False)
class PlanBatch(_Batch):
    """Everything the stages read of one shard at one frame (the replay's; version 2).

    * ``plans``: the egos' plans (an ego at the end of its log has none);
    * ``pairs``: the shard's pairs whose two cars are in the frame, sorted, each ego in the shard;
    * ``agents``: the state at the frame of every car of ``pairs`` (egos and others), by track id;
    * the recent history of each of those cars, every sample of the log with
      ``timestamp_ms - history_ms <= t < timestamp_ms`` (the frame's own sample is ``agents``):
      ``hist_len[i]`` samples of ``agents[i]`` in order, at times ``timestamp_ms + hist_dt_ms``
      (strictly increasing per car, in [-history_ms, -1]) with states ``hist_state`` rows
      ``(x_m, y_m, psi_rad, v_mps)`` (f8, v >= 0).

    With it a worker needs no frame: its histories come from the batch (a takeover needs no
    buffered frames either)."""

    VERSION = 2

    run: str
    log: str
    seq: int
    timestamp_ms: int
    shard: int
    n_shards: int
    plans: tuple[Plan, ...]
    pairs: tuple[tuple[int, int], ...]
    agents: tuple[AgentState, ...]
    history_ms: int
    hist_len: np.ndarray
    hist_dt_ms: np.ndarray
    hist_state: np.ndarray

    _ITEMS = "plans"
    _EGO = "track_id"
    _kinds = {
        **_BATCH_HEAD,
        "plans": _Seq(_Msg(Plan), MAX_AGENTS),
        "pairs": _Seq(_Seq(_TRACK, 2, 2), MAX_PAIRS),
        "agents": _Seq(_Msg(AgentState), MAX_AGENTS),
        "history_ms": _Int(0, MAX_HISTORY_MS),
        "hist_len": _Array(("i4",), (None,)),
        "hist_dt_ms": _Array(("i4",), (None,)),
        "hist_state": _Array(("f8",), (None, 4)),
    }

    def _validate(self) -> None:
        super()._validate()
        tag = "PlanBatch"
        pairs = self.pairs
        for i in range(1, len(pairs)):
            if pairs[i - 1] >= pairs[i]:
                raise MessageError(f"{tag}.pairs[{i}]: pairs must be sorted and distinct")
        egos: set[int] = set()
        cars: set[int] = set()
        log, n, shard = self.log, self.n_shards, self.shard
        for i, (ego, other) in enumerate(pairs):
            if ego == other:
                raise MessageError(f"{tag}.pairs[{i}]: ego and other are the same track {ego}")
            if ego not in egos:
                if _ego_shard(log, ego, n) != shard:
                    raise MessageError(f"{tag}.pairs[{i}]: ego {ego} is not in shard {shard}")
                egos.add(ego)
            cars.add(ego)
            cars.add(other)
        ids = [a.track_id for a in self.agents]
        for i in range(1, len(ids)):
            if ids[i - 1] >= ids[i]:
                raise MessageError(f"{tag}.agents[{i}]: agents must be sorted by track_id and distinct")
        if len(ids) != len(cars) or not cars.issuperset(ids):
            raise MessageError(f"{tag}.agents: the cars must be exactly those of pairs")
        for i, p in enumerate(self.plans):
            if p.track_id not in egos:
                raise MessageError(f"{tag}.plans[{i}]: track {p.track_id} is not an ego of pairs")
        lens, dts, st = self.hist_len, self.hist_dt_ms, self.hist_state
        if lens.shape[0] != len(ids):
            raise MessageError(f"{tag}.hist_len: {lens.shape[0]} entries for {len(ids)} agents")
        total = _same_rows(tag, hist_dt_ms=dts, hist_state=st)
        if lens.size and (lens.min() < 0 or int(lens.sum(dtype=np.int64)) != total):
            raise MessageError(f"{tag}.hist_len: counts must be >= 0 and add up to {total} samples")
        if not total:
            return
        if lens.size == 0:
            raise MessageError(f"{tag}.hist_len: {total} samples but no agents")
        if dts.min() < -self.history_ms or dts.max() >= 0:
            raise MessageError(
                f"{tag}.hist_dt_ms: times must lie in [-history_ms, -1] = [{-self.history_ms}, -1]"
            )
        if total > 1:
            step = np.diff(dts)
            first = np.cumsum(lens[:-1], dtype=np.int64)  # index of each later agent's first sample
            first = first[(first > 0) & (first < total)]
            ok = step > 0
            ok[first - 1] = True  # a new agent's first sample may be earlier than the last one's
            if not ok.all():
                raise MessageError(f"{tag}.hist_dt_ms: a car's sample times must increase")
        if st[:, 3].min() < 0:
            raise MessageError(f"{tag}.hist_state: negative speed")

    def history_of(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        """``agents[i]``'s window: (absolute times in ms (int64), states (n, 4)), oldest first."""
        lo = int(self.hist_len[:i].sum(dtype=np.int64))
        hi = lo + int(self.hist_len[i])
        return self.timestamp_ms + self.hist_dt_ms[lo:hi].astype(np.int64), self.hist_state[lo:hi]


@dataclass(frozen=True, eq=False)
class PredictionBatch(_Batch):
    """The predictions of the other cars of one shard's pairs at one frame."""

    run: str
    log: str
    seq: int
    timestamp_ms: int
    shard: int
    n_shards: int
    predictions: tuple[Prediction, ...]

    _ITEMS = "predictions"
    _EGO = None
    _kinds = {**_BATCH_HEAD, "predictions": _Seq(_Msg(Prediction), MAX_AGENTS)}


@dataclass(frozen=True, eq=False)
class NegotiationBatch(_Batch):
    """The negotiation results of one shard's pairs at one frame (``a_intervals`` left empty: no
    consumer reads it, and it was most of the bytes)."""

    run: str
    log: str
    seq: int
    timestamp_ms: int
    shard: int
    n_shards: int
    results: tuple[NegotiationResult, ...]

    _ITEMS = "results"
    _EGO = "ego"
    _kinds = {**_BATCH_HEAD, "results": _Seq(_Msg(NegotiationResult), MAX_PAIRS)}


@dataclass(frozen=True, eq=False)
class VerdictBatch(_Batch):
    """The verdicts of one shard's pairs at one frame (one arbiter's decisions)."""

    run: str
    log: str
    seq: int
    timestamp_ms: int
    shard: int
    n_shards: int
    verdicts: tuple[Verdict, ...]

    _ITEMS = "verdicts"
    _EGO = "ego"
    _kinds = {**_BATCH_HEAD, "verdicts": _Seq(_Msg(Verdict), MAX_PAIRS)}


BATCH_TYPES: dict[str, type[_Batch]] = {
    "plan": PlanBatch,
    "pred": PredictionBatch,
    "nego": NegotiationBatch,
    "verdict": VerdictBatch,
}
"""Batch message type of each routed key kind (``keys.BATCH_KINDS``)."""


def unbatch(msg: Message) -> tuple[Message, ...]:
    """The items of a batch, or ``(msg,)`` for a single message."""
    return msg.items if isinstance(msg, _Batch) else (msg,)


def verdicts_of(data: Any) -> list[Verdict]:
    """The verdicts in a payload holding a ``VerdictBatch`` or a single ``Verdict``; MessageError else."""
    msg = decode(data)
    if isinstance(msg, VerdictBatch):
        return list(msg.verdicts)
    if isinstance(msg, Verdict):
        return [msg]
    raise MessageError(f"expected a Verdict or VerdictBatch message, got {msg.TYPE}")


MESSAGE_TYPES: dict[str, type[Message]] = dict(_REGISTRY)
