"""The public Python API: the CLI's main jobs without argparse.

Every function here is a thin, documented entry point over the modules that the CLI uses too, so a
script and ``nabrt ...`` give the same results. See docs/API.md for a runnable example.
"""

from __future__ import annotations

import contextlib
import math
import tempfile
from collections.abc import Iterator, Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

from nabrt.brt_cache.profiles import PROFILES
from nabrt.common.config import Config, ConfigError
from nabrt.common.config import load_config as _load_config
from nabrt.services.verdicts.client import VerdictClient

if TYPE_CHECKING:
    import zenoh

    from nabrt.brt_cache.lookup import BRTSet
    from nabrt.services.replay.service import ReplayResult

__all__ = [
    "Config",
    "ConfigError",
    "VerdictClient",
    "load_config",
    "open_cache",
    "verify_log",
    "connect",
    "replay_log",
    "demo_log",
]


def load_config(
    path: str | Path | None = None,
    overrides: Mapping[str, Any] | Sequence[str] = (),
    *,
    profile: str | None = None,
) -> Config:
    """The configuration the CLI would use: defaults <- TOML ``path`` (or ``$NABRT_CONFIG``) <- the
    cache ``profile`` (``demo``: 4 BRTs, minutes to build; ``small``: 11) <- ``NABRT_*`` environment
    <- ``overrides`` (``{"negotiation.delta": 0.8}`` or ``["negotiation.delta=0.8"]``)."""
    values: dict[str, Any] | None = None
    if profile is not None and profile != "default":
        if profile not in PROFILES:
            raise ConfigError(f"unknown profile {profile!r} (default, {', '.join(sorted(PROFILES))})")
        values = PROFILES[profile]()
    return _load_config(
        path, overrides if isinstance(overrides, Mapping) else list(overrides), profile=values
    )


def open_cache(cfg: Config, *, build: bool = True, progress: bool = False) -> BRTSet:
    """The BRT set of ``cfg``'s grid, bounds and lattice, memory-mapped; built first when missing
    and ``build`` is true (else :class:`~nabrt.brt_cache.cache.CacheError`)."""
    from nabrt.brt_cache.cache import CacheError, cache_dir, cache_params, ensure_cache, manifest_is_complete
    from nabrt.brt_cache.lookup import BRTSet

    directory = cache_dir(cfg)
    if not build and not manifest_is_complete(directory, cache_params(cfg)):
        raise CacheError(f"no complete BRT cache at {directory}; build it with `nabrt brt build`")
    return BRTSet.open(ensure_cache(cfg, progress=progress))


def demo_log() -> tuple[Path, Path]:
    """(track file, Lanelet2 map) of the shipped real log that ``nabrt demo`` verifies."""
    from nabrt.services.evaluation.demo import demo_log_path, demo_map_path

    return demo_log_path(), demo_map_path()


def verify_log(
    tracks: str | Path | Sequence[str | Path],
    cfg: Config | None = None,
    *,
    out_dir: str | Path | None = None,
    map_path: str | Path | None = None,
    pairs: str = "interacting",
    mode: str = "inprocess",
    closed_loop: bool = False,
    t_range_ms: tuple[int, int] | None = None,
    figures: bool = False,
    progress: bool = False,
    brt: BRTSet | None = None,
) -> dict[str, Any]:
    """Verify every (ego, other) pair of one or more logs with the three monitors, as ``nabrt eval``
    does, and return the same summary (``summary.json``'s content).

    ``mode="services"`` starts an embedded router and the services and verifies through them;
    ``out_dir`` receives summary.json, pairs.csv, report.md (and figures when ``figures``); without
    it they go to a temporary folder that is removed afterwards.
    """
    from nabrt.services.evaluation.evaluate import run_evaluation

    cfg = cfg if cfg is not None else load_config()
    paths = [tracks] if isinstance(tracks, (str, Path)) else list(tracks)
    with contextlib.ExitStack() as stack:
        out = (
            Path(out_dir) if out_dir is not None else Path(stack.enter_context(tempfile.TemporaryDirectory()))
        )
        return run_evaluation(
            paths,
            cfg,
            out,
            map_path=str(map_path) if map_path is not None else None,
            pairs=pairs,
            mode=mode,
            closed_loop=closed_loop,
            progress=progress,
            t_range_ms=t_range_ms,
            figures=figures,
            brt=brt,
        )


@contextlib.contextmanager
def connect(
    cfg: Config | None = None, *, endpoints: Sequence[str] | None = None, wait_s: float = 10.0
) -> Iterator[zenoh.Session]:
    """A Zenoh client session to a running stack (``nabrt up``), closed on exit. ``endpoints``
    default to ``cfg.zenoh.connect``; :class:`~nabrt.common.zenoh_runtime.RouterUnreachable` after
    ``wait_s`` seconds without a router."""
    from nabrt.common.zenoh_runtime import open_session

    cfg = cfg if cfg is not None else load_config()
    with open_session(cfg, "client", connect=endpoints, wait_s=wait_s) as session:
        yield session


def replay_log(
    session: zenoh.Session,
    cfg: Config,
    tracks: str | Path,
    run: str,
    *,
    pairs: str | Sequence[tuple[int, int]] = "auto",
    speed: float = math.inf,
    wait: bool = True,
    t_range_ms: tuple[int, int] | None = None,
) -> ReplayResult:
    """Publish one log into ``run`` of the stack behind ``session``, as ``nabrt replay`` does.

    ``pairs`` is ``auto``, ``interacting``, a pairs file or explicit (ego, other) tuples; ``speed`` a
    multiple of real time (``math.inf``: as fast as the stages take it). With ``wait`` the call
    returns once every pair-step has its verdict (or the replay gave up: ``result.complete``).
    """
    from nabrt.common.logs import load_log
    from nabrt.services.replay.logic import load_pairs
    from nabrt.services.replay.service import Replayer

    log = load_log(tracks)
    pair_list = (
        load_pairs(log, pairs, cfg) if isinstance(pairs, str) else [(int(e), int(o)) for e, o in pairs]
    )
    replayer = Replayer(session, cfg, log, run, pair_list, speed=speed, t_range_ms=t_range_ms)
    return replayer.run_replay(wait=wait)
