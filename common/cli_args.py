"""The flags every ``nabrt`` command shares, turned into one :class:`~common.config.Config`.

Like zenoh's own tools, every command that talks to Zenoh takes ``--connect``/``--listen``/
``--mode`` and ``-c/--zenoh-config FILE`` (zenoh's own JSON5 configuration: the base under
nabrt's zenoh keys); every command takes ``--config FILE`` and repeated ``--cfg key=value``.
"""

from __future__ import annotations

import argparse
import os
from typing import Any

from nabrt.common.config import Config, load_config, parse_overrides

__all__ = ["add_config_args", "add_zenoh_args", "config_from_args"]


def add_config_args(parser: argparse.ArgumentParser) -> None:
    """``--config FILE`` and ``--cfg key=value`` (repeatable)."""
    group = parser.add_argument_group("configuration")
    group.add_argument(
        "--config",
        metavar="FILE",
        default=None,
        help="TOML configuration file (default: $NABRT_CONFIG, else built-in defaults)",
    )
    group.add_argument(
        "--cfg",
        metavar="KEY=VALUE",
        action="append",
        default=[],
        help="override one configuration key, e.g. --cfg grid.horizon_s=2.5 (repeatable)",
    )


def add_zenoh_args(parser: argparse.ArgumentParser) -> None:
    """``--connect``, ``--listen`` and ``--mode``, as in zenoh-python's examples."""
    group = parser.add_argument_group("zenoh")
    group.add_argument(
        "--connect",
        "-e",
        metavar="ENDPOINT",
        action="append",
        default=None,
        help="endpoint to connect to, e.g. tcp/127.0.0.1:7447 (repeatable; env NABRT_ZENOH_CONNECT)",
    )
    group.add_argument(
        "--listen",
        "-l",
        metavar="ENDPOINT",
        action="append",
        default=None,
        help="endpoint to listen on (repeatable; env NABRT_ZENOH_LISTEN)",
    )
    group.add_argument(
        "--mode",
        "-m",
        choices=("client", "peer", "router"),
        default=None,
        help="zenoh session mode (env NABRT_ZENOH_MODE)",
    )
    group.add_argument(
        "--zenoh-config",
        "-c",
        metavar="FILE",
        default=None,
        help="zenoh's own configuration file (JSON5, as zenoh's tools take it; e.g. TLS "
        "certificates and access control): the base, with nabrt's zenoh keys (mode, "
        "endpoints, timeouts, scouting, lease) inserted on top (config key "
        "zenoh.config_file; env NABRT_ZENOH_CONFIG_FILE)",
    )


def config_from_args(args: argparse.Namespace, **extra: Any) -> Config:
    """Defaults ← file ← environment ← ``--cfg`` ← the dedicated flags (``--connect`` …) ← ``extra``.

    A zenoh configuration file (``-c`` or ``zenoh.config_file``) is checked here: a missing or
    malformed one raises :class:`~common.config.ConfigError` naming it."""
    overrides: dict[str, Any] = parse_overrides(getattr(args, "cfg", None) or [])
    if getattr(args, "connect", None):
        overrides["zenoh.connect"] = list(args.connect)
    if getattr(args, "listen", None):
        overrides["zenoh.listen"] = list(args.listen)
    if getattr(args, "mode", None):
        overrides["zenoh.mode"] = args.mode
    if getattr(args, "zenoh_config", None):
        # absolute, so that workers started from another directory find it too
        overrides["zenoh.config_file"] = os.path.abspath(args.zenoh_config)
    overrides.update(extra)
    cfg = load_config(getattr(args, "config", None), overrides)
    if cfg.zenoh.config_file:
        from nabrt.common.zenoh_runtime.session import load_zenoh_file  # zenoh only when it is used

        load_zenoh_file(cfg.zenoh.config_file)  # a bad file fails here, in one line, naming it
    return cfg
