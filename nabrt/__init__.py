"""nabrt: negotiation-aware backward-reachability safety verification for self-driving cars.

The package face. The CLI (``nabrt ...``) and these functions run the same code::

    import nabrt

    cfg = nabrt.load_config(profile="demo")
    tracks, lanelet_map = nabrt.demo_log()
    summary = nabrt.verify_log(tracks, cfg, map_path=lanelet_map, pairs="auto")
    print(summary["monitors"]["negotiation"]["flagged"])

See docs/API.md. The heavy modules (torch, zenoh) load on first use, not on ``import nabrt``.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

from nabrt.common.version import __version__

if TYPE_CHECKING:
    from nabrt.api import (
        Config,
        ConfigError,
        VerdictClient,
        connect,
        demo_log,
        load_config,
        open_cache,
        replay_log,
        verify_log,
    )

__all__ = [
    "__version__",
    "Config",
    "ConfigError",
    "VerdictClient",
    "connect",
    "demo_log",
    "load_config",
    "open_cache",
    "replay_log",
    "verify_log",
]


def __getattr__(name: str) -> Any:
    """The public API, imported from :mod:`nabrt.api` on first use (keeps ``import nabrt`` light)."""
    if name in __all__ and name != "__version__":
        return getattr(importlib.import_module("nabrt.api"), name)
    raise AttributeError(f"module 'nabrt' has no attribute {name!r}")
