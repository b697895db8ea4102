"""One typed, frozen configuration for every nabrt tool and service.

Sources, later ones winning: built-in defaults (docs/DESIGN.md §1), a TOML file, ``NABRT_*``
environment variables, ``--cfg key=value`` overrides. A key is ``section.field`` (for
example ``grid.shape`` or ``zenoh.connect``); its environment variable is ``NABRT_`` followed
by the key upper-cased with the dot replaced by ``_`` (``NABRT_ZENOH_CONNECT``).

Values from the environment and from ``--cfg`` are parsed as TOML values when they parse
(``3``, ``[-4.0, 2.0]``, ``"client"``), else taken as plain strings; lists may also be
written comma-separated (``41,41,21,11,11``). Every value is checked against its allowed
range, and a bad value raises :class:`ConfigError` naming the key and what is allowed.
"""

from __future__ import annotations

import dataclasses
import math
import os
import tomllib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

__all__ = [
    "ConfigError",
    "CarConfig",
    "LimitsConfig",
    "GridConfig",
    "SolverConfig",
    "CacheConfig",
    "PredictorConfig",
    "NegotiationConfig",
    "PairsConfig",
    "ZenohConfig",
    "TimeoutsConfig",
    "ServiceConfig",
    "VerdictsConfig",
    "Config",
    "load_config",
    "config_keys",
]

ENV_PREFIX = "NABRT_"
DEFAULT_ROUTER_ENDPOINT = "tcp/127.0.0.1:7447"


class ConfigError(ValueError):
    """A configuration value is missing, malformed or out of range."""


def _spec(
    default: Any,
    *,
    lo: float | None = None,
    hi: float | None = None,
    choices: Sequence[Any] | None = None,
    doc: str = "",
    length: int | None = None,
    ordered: bool = False,
) -> Any:
    """A dataclass field carrying its allowed range for validation and ``--help`` text."""
    meta = {
        "lo": lo,
        "hi": hi,
        "choices": tuple(choices) if choices else None,
        "doc": doc,
        "length": length,
        "ordered": ordered,
    }
    if isinstance(default, (list, tuple)):
        return field(default=tuple(default), metadata=meta)
    return field(default=default, metadata=meta)


def _allowed(meta: Mapping[str, Any]) -> str:
    parts = []
    if meta.get("choices"):
        parts.append("one of " + ", ".join(repr(c) for c in meta["choices"]))
    if meta.get("lo") is not None or meta.get("hi") is not None:
        lo = meta.get("lo")
        hi = meta.get("hi")
        parts.append(f"in [{'-inf' if lo is None else lo}, {'inf' if hi is None else hi}]")
    if meta.get("length"):
        parts.append(f"{meta['length']} values")
    if meta.get("ordered"):
        parts.append("ascending")
    return "; ".join(parts) or "any value of the default's type"


class _Section:
    """Validation shared by every section: types coerced, ranges checked in ``__post_init__``."""

    _section: str = ""

    def __post_init__(self) -> None:
        for f in fields(self):  # type: ignore[arg-type]
            value = getattr(self, f.name)
            key = f"{self._section}.{f.name}"
            object.__setattr__(self, f.name, _coerce(key, value, f.default, f.metadata))


def _coerce(key: str, value: Any, default: Any, meta: Mapping[str, Any]) -> Any:
    allowed = _allowed(meta)
    if isinstance(default, bool):
        if isinstance(value, str) and value.lower() in ("true", "false", "1", "0", "yes", "no"):
            value = value.lower() in ("true", "1", "yes")
        if not isinstance(value, bool):
            raise ConfigError(f"config key {key!r}: expected true or false, got {value!r}")
        return value
    if isinstance(default, tuple):
        if isinstance(value, str):
            value = [v.strip() for v in value.split(",") if v.strip()]
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"config key {key!r}: expected a list ({allowed}), got {value!r}")
        item_default = default[0] if default else ""
        items = tuple(_coerce_scalar(key, v, item_default, meta, allowed) for v in value)
        if meta.get("length") and len(items) != meta["length"]:
            raise ConfigError(f"config key {key!r}: expected {meta['length']} values, got {len(items)}")
        if meta.get("ordered") and any(b < a for a, b in zip(items, items[1:])):
            raise ConfigError(f"config key {key!r}: values must be ascending, got {list(items)}")
        return items
    return _coerce_scalar(key, value, default, meta, allowed)


def _coerce_scalar(key: str, value: Any, default: Any, meta: Mapping[str, Any], allowed: str) -> Any:
    if isinstance(default, bool):
        return _coerce(key, value, default, {})
    if isinstance(default, int):
        if isinstance(value, str):
            try:
                value = int(value)
            except ValueError:
                raise ConfigError(
                    f"config key {key!r}: expected an integer ({allowed}), got {value!r}"
                ) from None
        if isinstance(value, bool) or not isinstance(value, int):
            if isinstance(value, float) and value.is_integer():
                value = int(value)
            else:
                raise ConfigError(f"config key {key!r}: expected an integer ({allowed}), got {value!r}")
    elif isinstance(default, float):
        if isinstance(value, str):
            try:
                value = float(value)
            except ValueError:
                raise ConfigError(
                    f"config key {key!r}: expected a number ({allowed}), got {value!r}"
                ) from None
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"config key {key!r}: expected a number ({allowed}), got {value!r}")
        value = float(value)
        if not math.isfinite(value):
            raise ConfigError(f"config key {key!r}: expected a finite number ({allowed}), got {value!r}")
    elif isinstance(default, str):
        if not isinstance(value, str):
            raise ConfigError(f"config key {key!r}: expected a string ({allowed}), got {value!r}")
    if meta.get("choices") and value not in meta["choices"]:
        raise ConfigError(f"config key {key!r}: {value!r} is not allowed ({allowed})")
    lo, hi = meta.get("lo"), meta.get("hi")
    if isinstance(value, (int, float)) and not isinstance(value, bool):
        if (lo is not None and value < lo) or (hi is not None and value > hi):
            raise ConfigError(f"config key {key!r}: {value!r} is out of range ({allowed})")
    return value


@dataclass(frozen=True)
class CarConfig(_Section):
    """Ego-car geometry and the collision set (Li et al. 2021 defaults)."""

    _section = "car"
    l_r_m: float = _spec(1.738, lo=0.1, hi=10.0, doc="rear axle to centre of mass")
    l_f_m: float = _spec(1.058, lo=0.1, hi=10.0, doc="front axle to centre of mass")
    collision_half_length_m: float = _spec(3.5, lo=0.1, hi=20.0, doc="collision box half-extent along ego x")
    collision_half_width_m: float = _spec(1.5, lo=0.1, hi=20.0, doc="collision box half-extent along ego y")
    collision_radius_m: float = _spec(3.0, lo=0.1, hi=20.0, doc="radius of the disc target (cross-checks)")
    length_m: float = _spec(4.6, lo=0.5, hi=30.0, doc="ego box length (cars target)")
    width_m: float = _spec(2.1, lo=0.5, hi=5.0, doc="ego box width (cars target)")
    other_length_m: float = _spec(4.6, lo=0.5, hi=30.0, doc="other car's box length (cars target)")
    other_width_m: float = _spec(2.1, lo=0.5, hi=5.0, doc="other car's box width (cars target)")
    target: str = _spec(
        "cars",
        choices=("cars", "box", "disc"),
        doc="collision set: cars = the two boxes touch (exact, psi-dependent); "
        "box = Li et al.'s |x|<=3.5, |y|<=1.5; disc = cross-checks",
    )


@dataclass(frozen=True)
class LimitsConfig(_Section):
    """Control and speed limits: robot controls u = (a_r, delta_f), human d = (a_h, omega_h)."""

    _section = "limits"
    a_r_mps2: tuple[float, float] = _spec((-5.0, 3.0), lo=-20.0, hi=20.0, length=2, ordered=True)
    delta_f_max_rad: float = _spec(0.497, lo=0.0, hi=1.2)
    a_h_mps2: tuple[float, float] = _spec((-5.0, 3.0), lo=-20.0, hi=20.0, length=2, ordered=True)
    omega_h_max_radps: float = _spec(math.pi / 6, lo=0.0, hi=3.0)
    # 20 m/s, not Li et al.'s 18: TAF-BW humans reach 19.2-19.5 m/s (0.09% of k733/k729 pair-steps in
    # range, 0.06% of the simulated set's), which fell outside the grid's speed axis (issue 19;
    # benchmarks/grid_coverage.py); none is above 20
    v_max_mps: float = _spec(20.0, lo=1.0, hi=60.0, doc="speeds are saturated to [0, v_max]")
    a_lat_max_mps2: float = _spec(
        5.0, lo=0.0, hi=50.0, doc="robot lateral-acceleration (friction) limit; 0 = none (paper's model)"
    )


@dataclass(frozen=True)
class GridConfig(_Section):
    """The BRT grid over s = (x_rel, y_rel, psi_rel, v_r, v_h) and its horizon."""

    _section = "grid"
    # 1.5 m x 1.43 m spacing with WENO3/RK3 ("high"): the exact-solution test puts that tube within 1%
    # of the exact one (first order at 1 m is 8% smaller); see brt_cache/cache.py EXACT_TABLE.
    # ±30 m x ±20 m: on the shipped k733 log 99.2% of the interacting pair-steps (96.1% of all pairs
    # within 30 m) fall inside, against 66% (48%) for ±15 x ±10, so the outside-grid fail-safe is rare
    # (docs/DESIGN.md §2, §1.8); same spacing as before, 3.8x the nodes.
    shape: tuple[int, int, int, int, int] = _spec((41, 29, 16, 9, 9), lo=3, hi=1024, length=5)
    extent_x_m: float = _spec(30.0, lo=1.0, hi=200.0, doc="x_rel in [-extent, extent]")
    extent_y_m: float = _spec(20.0, lo=1.0, hi=200.0, doc="y_rel in [-extent, extent]")
    horizon_s: float = _spec(2.0, lo=0.1, hi=10.0)


@dataclass(frozen=True)
class SolverConfig(_Section):
    """Level-set scheme of the HJ solver."""

    _section = "solver"
    accuracy: str = _spec("high", choices=("low", "medium", "high"), doc="low: 1st order, RK1")
    cfl: float = _spec(0.75, lo=0.05, hi=1.0)
    device: str = _spec("auto", choices=("auto", "cpu", "cuda"))
    threads: int = _spec(
        0,
        lo=0,
        hi=1024,
        doc="CPU threads of a solve; 0 = chosen by timing the solve's own steps (fused CPU kernel) "
        "or torch's default (torch path)",
    )
    compile: str = _spec(
        "auto",
        choices=("auto", "on", "off"),
        doc="torch path only (CUDA, Air3D cross-checks): torch.compile its step (auto: on for large "
        "solves; falls back to eager); the CPU default is the fused numba kernel",
    )
    memory_budget_gb: float = _spec(
        4.0, lo=0.1, hi=1024.0, doc="working memory of one solve; sets the batch chunk"
    )


@dataclass(frozen=True)
class CacheConfig(_Section):
    """The on-disk BRT set: a lattice of human acceleration intervals plus the full bound."""

    _section = "cache"
    dir: str = _spec("", doc="cache root; empty = $NABRT_HOME/brt or ~/.cache/nabrt/brt")
    a_lattice_step_mps2: float = _spec(1.0, lo=0.05, hi=10.0, doc="spacing of interval ends")
    omega_margin_radps: float = _spec(
        0.5,
        lo=0.0,
        hi=3.0,
        doc="|omega_h| bound of the default omega level (entry ids without a 'w' suffix, the "
        "form older caches and callers use)",
    )
    omega_levels_radps: tuple[float, ...] = _spec(
        (0.1, 0.25, 0.5),
        lo=0.0,
        hi=3.0,
        ordered=True,
        doc="the lattice's omega axis: |omega_h| bounds an entry can have; a prediction's heading-rate "
        "margin rounds up to the next level (above the top: the full BRT); cache.omega_margin_radps "
        "is always one of them",
    )
    profile_families: int = _spec(
        8,
        lo=0,
        hi=256,
        doc="profile-band families covering the fixed controller set (issue 19: BRTs that follow the "
        "kept controllers in time); 0 = none (the negotiation monitor uses the interval lattice)",
    )
    profile_pieces: int = _spec(10, lo=1, hi=200, doc="time pieces of a profile band over the horizon")
    profile_margin_mps2: float = _spec(
        0.5,
        lo=0.0,
        hi=8.0,
        doc="+- m around each controller's profile in its band and the predictor-bound filter's "
        "tolerance: the human's deviation from its best-matching controller (issue 19's prototype: "
        "0.5; the 95th percentile of the demonstration-match error is 1.5)",
    )
    store_dtype: str = _spec("float16", choices=("float16", "float32"))
    accuracy_check: bool = _spec(
        True,
        doc="after a build, solve the exact advection test at the cache's spacing and scheme once "
        "(announced; a fraction of the build) and store the result in the manifest; false skips it",
    )


@dataclass(frozen=True)
class PredictorConfig(_Section):
    """The learned first layer (paper Sec. III-A)."""

    _section = "predictor"
    history_s: float = _spec(1.0, lo=0.2, hi=10.0)
    horizon_s: float = _spec(3.0, lo=0.5, hi=10.0)
    dt_s: float = _spec(0.1, lo=0.01, hi=1.0)
    margin_percentile: float = _spec(
        95.0, lo=50.0, hi=100.0, doc="global margins (weights without a calibration set) only"
    )
    coverage_target: float = _spec(
        0.95,
        lo=0.5,
        hi=0.999,
        doc="conditional margins: the share of held-out samples inside the bound (acceleration and, "
        "separately, heading rate; see predictor.coverage_over)",
    )
    coverage_over: str = _spec(
        "step",
        choices=("step", "profile"),
        doc="what the coverage target counts: 'step' = true acceleration (heading rate) samples of every "
        "step of the BRT horizon inside the bound; 'profile' = windows whose whole profile is inside (wider)",
    )
    margin_min_samples: int = _spec(
        200, lo=20, hi=100000, doc="calibration windows a condition cell needs, else its coarser parent"
    )
    speed_bands_mps: tuple[float, ...] = _spec(
        (0.5, 3.0, 8.0, 14.0),
        lo=0.01,
        hi=60.0,
        ordered=True,
        doc="speed band edges of the conditional margins; below the first a car is stopped",
    )
    weights: str = _spec("", doc="safetensors file; empty = the shipped model")
    maps_from: str = _spec(
        "",
        doc="dataset root: the predictor service uses the map of every log under "
        "it (maps/<recording>.osm, origin from meta_data.csv); empty = no map "
        "features",
    )


@dataclass(frozen=True)
class NegotiationConfig(_Section):
    """The game-theoretic second layer (paper Sec. III-B, Algorithm 1)."""

    _section = "negotiation"
    n_controllers: int = _spec(200, lo=2, hi=5000)
    horizon_s: float = _spec(2.0, lo=0.2, hi=10.0, doc="controller horizon T")
    dt_s: float = _spec(0.1, lo=0.01, hi=1.0)
    delta: float = _spec(0.9, lo=0.0, hi=1.0, doc="probability mass kept by Algorithm 1")
    union: str = _spec(
        "value",
        choices=("value", "probability"),
        doc="which profile-band families of probability >= delta form the union: 'value' = the "
        "least conservative such union at the pair's state (the arbiter takes the families safest "
        "first, by their BRT value, until their mass reaches delta); 'probability' = the paper's "
        "Algorithm 1 (the most probable controllers first). Both hold the human's controller with "
        "probability >= delta under the model; the interval lattice always uses Algorithm 1",
    )
    beta: float = _spec(1.0, lo=0.0, hi=1000.0, doc="rationality when no fitted weights are given")
    belief_floor: float = _spec(0.02, lo=0.0, hi=0.5)
    seed: int = _spec(0, lo=0, hi=2**31 - 1)
    weights: str = _spec("", doc="reward weights JSON; empty = the shipped fit")


@dataclass(frozen=True)
class PairsConfig(_Section):
    """Which (ego, other) pairs of a log are verified."""

    _section = "pairs"
    range_m: float = _spec(30.0, lo=1.0, hi=500.0)
    min_overlap_s: float = _spec(2.0, lo=0.0, hi=600.0)
    contact_m: float = _spec(
        0.0,
        lo=0.0,
        hi=10.0,
        doc="a pair whose boxes come this close (0 = touch) is always verified, whatever the "
        "interacting rule says (rear-ends, same-path conflicts) and however short the window",
    )


@dataclass(frozen=True)
class ZenohConfig(_Section):
    """How processes reach each other."""

    _section = "zenoh"
    mode: str = _spec("client", choices=("client", "peer", "router"))
    connect: tuple[str, ...] = _spec((DEFAULT_ROUTER_ENDPOINT,), doc="endpoints to connect to")
    listen: tuple[str, ...] = _spec((DEFAULT_ROUTER_ENDPOINT,), doc="router listen endpoints")
    retry_period_ms: int = _spec(100, lo=10, hi=60000)
    lease_ms: int = _spec(2000, lo=500, hi=60000)
    shared_memory: bool = _spec(
        False,
        doc="zenoh's shared-memory transport (payloads over 3 KB copied into a 16 MiB pool per session, "
        "mapped by every process on the host that receives them). Off by default: with zenoh 1.10 "
        "each session that sent such payloads and closed left its pool mapped in the router and in "
        "every receiver, about 16-19 MB each (benchmarks/zenoh_shm_leak.py)",
    )
    config_file: str = _spec(
        "",
        doc="zenoh's own configuration file (JSON5/JSON/YAML, as zenoh's tools take "
        "it, e.g. TLS and access control): the base under nabrt's own zenoh keys "
        "(mode, endpoints, connect/listen timeouts and retry, scouting, lease); "
        "empty = none",
    )


@dataclass(frozen=True)
class TimeoutsConfig(_Section):
    """Deadlines, in milliseconds."""

    _section = "timeouts"
    lookup_ms: int = _spec(2000, lo=1, hi=600000)
    prediction_ms: int = _spec(1000, lo=1, hi=600000, doc="arbiter waits this long for a prediction")
    negotiation_ms: int = _spec(1000, lo=1, hi=600000)
    query_ms: int = _spec(5000, lo=1, hi=600000)


@dataclass(frozen=True)
class ServiceConfig(_Section):
    """Sharding and buffering of the services."""

    _section = "service"
    n_shards: int = _spec(64, lo=1, hi=65536)
    frame_buffer_s: float = _spec(30.0, lo=1.0, hi=3600.0, doc="frames kept for takeover")
    max_batch: int = _spec(4096, lo=1, hi=1_000_000)


@dataclass(frozen=True)
class VerdictsConfig(_Section):
    """The verdict store's database and its trust rule (services/verdicts)."""

    _section = "verdicts"
    dir: str = _spec(
        "",
        doc="one SQLite file per run (<run>.sqlite, WAL); empty = $NABRT_HOME/verdicts or "
        "~/.cache/nabrt/verdicts (beside the cache root)",
    )
    durable: bool = _spec(True, doc="false = keep verdicts in memory only (lost when the store stops)")
    commit_ms: int = _spec(
        200,
        lo=0,
        hi=60000,
        doc="at most this long between a verdict's arrival and its "
        "commit (a kill -9 loses at most that much)",
    )
    trust: str = _spec(
        "live_arbiter",
        choices=("live_arbiter", "any"),
        doc="live_arbiter: a verdict whose worker is not a live arbiter (liveliness) is "
        "rejected (rejected_untrusted); any = every verdict is kept",
    )
    trust_grace_s: float = _spec(
        10.0,
        lo=0.0,
        hi=3600.0,
        doc="an arbiter stays trusted this long after its liveliness token went "
        "(its last verdicts may still be on the way)",
    )
    hold_s: float = _spec(
        3.0, lo=0.0, hi=600.0, doc="a verdict of a worker not (yet) seen alive waits this long for its token"
    )
    replicas: int = _spec(
        1,
        lo=1,
        hi=16,
        doc="store workers keeping each shard (its top-R rendezvous workers): 1 = each worker takes "
        "1/W of the verdicts and a takeover reads the shard back from the shared verdicts.dir (a kill -9 "
        "loses at most commit_ms of it); 2 = survives the loss of one worker with nothing lost, at 2/W",
    )


_SECTIONS: dict[str, type] = {
    "car": CarConfig,
    "limits": LimitsConfig,
    "grid": GridConfig,
    "solver": SolverConfig,
    "cache": CacheConfig,
    "predictor": PredictorConfig,
    "negotiation": NegotiationConfig,
    "pairs": PairsConfig,
    "zenoh": ZenohConfig,
    "timeouts": TimeoutsConfig,
    "service": ServiceConfig,
    "verdicts": VerdictsConfig,
}


@dataclass(frozen=True)
class Config:
    """The whole configuration; sections are frozen dataclasses."""

    car: CarConfig = field(default_factory=CarConfig)
    limits: LimitsConfig = field(default_factory=LimitsConfig)
    grid: GridConfig = field(default_factory=GridConfig)
    solver: SolverConfig = field(default_factory=SolverConfig)
    cache: CacheConfig = field(default_factory=CacheConfig)
    predictor: PredictorConfig = field(default_factory=PredictorConfig)
    negotiation: NegotiationConfig = field(default_factory=NegotiationConfig)
    pairs: PairsConfig = field(default_factory=PairsConfig)
    zenoh: ZenohConfig = field(default_factory=ZenohConfig)
    timeouts: TimeoutsConfig = field(default_factory=TimeoutsConfig)
    service: ServiceConfig = field(default_factory=ServiceConfig)
    verdicts: VerdictsConfig = field(default_factory=VerdictsConfig)

    def to_dict(self) -> dict[str, dict[str, Any]]:
        """Plain nested dict (tuples as lists), e.g. for manifests."""
        out: dict[str, dict[str, Any]] = {}
        for name in _SECTIONS:
            section = getattr(self, name)
            out[name] = {
                f.name: (list(v) if isinstance(v := getattr(section, f.name), tuple) else v)
                for f in fields(section)
            }
        return out

    def replace(self, overrides: Mapping[str, Any]) -> Config:
        """A copy with ``{"section.field": value}`` overrides applied and validated."""
        return _apply(self, overrides, source="override")

    def cache_root(self) -> Path:
        """Where BRT caches live (``cache.dir``, else ``$NABRT_HOME/brt``, else ``~/.cache/nabrt/brt``)."""
        if self.cache.dir:
            return Path(self.cache.dir).expanduser()
        home = os.environ.get("NABRT_HOME")
        if home:
            return Path(home).expanduser() / "brt"
        return Path.home() / ".cache" / "nabrt" / "brt"

    def verdicts_root(self) -> Path:
        """Where the verdict store's databases live (``verdicts.dir``, else ``<cache root>/../verdicts``:
        ``$NABRT_HOME/verdicts`` or ``~/.cache/nabrt/verdicts``)."""
        if self.verdicts.dir:
            return Path(self.verdicts.dir).expanduser()
        return self.cache_root().parent / "verdicts"


def config_keys() -> dict[str, tuple[type, Any, Mapping[str, Any]]]:
    """Every ``section.field`` key with its section class, default and allowed-range metadata."""
    keys: dict[str, tuple[type, Any, Mapping[str, Any]]] = {}
    for name, cls in _SECTIONS.items():
        for f in fields(cls):
            keys[f"{name}.{f.name}"] = (cls, f.default, f.metadata)
    return keys


def _env_name(key: str) -> str:
    return ENV_PREFIX + key.upper().replace(".", "_")


def _parse_text_value(text: str) -> Any:
    """A TOML value if ``text`` parses as one, else the text itself."""
    try:
        return tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        return text


def _apply(cfg: Config, overrides: Mapping[str, Any], *, source: str) -> Config:
    known = config_keys()
    per_section: dict[str, dict[str, Any]] = {}
    for key, value in overrides.items():
        if key not in known:
            close = [k for k in known if k.split(".")[-1] == key.split(".")[-1]]
            hint = f" (did you mean {', '.join(close)}?)" if close else ""
            raise ConfigError(f"unknown config key {key!r} from {source}{hint}")
        section, name = key.split(".", 1)
        per_section.setdefault(section, {})[name] = value
    changes = {}
    for section, values in per_section.items():
        changes[section] = dataclasses.replace(getattr(cfg, section), **values)
    return dataclasses.replace(cfg, **changes)


def _flatten_toml(data: Mapping[str, Any], path: str) -> dict[str, Any]:
    flat: dict[str, Any] = {}
    for section, values in data.items():
        if section not in _SECTIONS:
            raise ConfigError(f"{path}: unknown config section [{section}] (known: {', '.join(_SECTIONS)})")
        if not isinstance(values, Mapping):
            raise ConfigError(f"{path}: [{section}] must be a table")
        for name, value in values.items():
            flat[f"{section}.{name}"] = value
    return flat


def parse_overrides(items: Sequence[str]) -> dict[str, Any]:
    """``["grid.shape=21,21,11,7,7", "solver.accuracy=low"]`` → a dict of parsed values."""
    out: dict[str, Any] = {}
    for item in items:
        if "=" not in item:
            raise ConfigError(f"--cfg expects key=value, got {item!r}")
        key, text = item.split("=", 1)
        out[key.strip()] = _parse_text_value(text.strip())
    return out


def load_config(
    path: str | os.PathLike[str] | None = None,
    overrides: Sequence[str] | Mapping[str, Any] = (),
    env: Mapping[str, str] | None = None,
    *,
    profile: Mapping[str, Any] | None = None,
) -> Config:
    """Defaults ← TOML file (``path`` or ``$NABRT_CONFIG``) ← ``profile`` (a named cache profile's
    values, ``brt_cache.profiles``) ← ``NABRT_*`` environment ← overrides."""
    env = os.environ if env is None else env
    cfg = Config()
    path = path or env.get("NABRT_CONFIG") or None
    if path:
        p = Path(path)
        try:
            data = tomllib.loads(p.read_text())
        except FileNotFoundError:
            raise ConfigError(f"config file {p} does not exist") from None
        except tomllib.TOMLDecodeError as exc:
            raise ConfigError(f"config file {p}: {exc}") from None
        cfg = _apply(cfg, _flatten_toml(data, str(p)), source=str(p))
    if profile:
        cfg = _apply(cfg, profile, source="profile")
    env_values = {}
    for key in config_keys():
        name = _env_name(key)
        if name in env:
            env_values[key] = _parse_text_value(env[name])
    if env_values:
        cfg = _apply(cfg, env_values, source="environment")
    if overrides:
        values = dict(overrides) if isinstance(overrides, Mapping) else parse_overrides(overrides)
        cfg = _apply(cfg, values, source="--cfg")
    return cfg
