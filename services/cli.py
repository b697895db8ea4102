"""``nabrt``: one console script, subcommands grouped by area.

Each area registers its own subcommands (``register(subparsers)``) in a light module that
imports heavy dependencies (torch, zenoh) only inside its handlers, so ``nabrt --help`` is fast.
A handler takes the parsed arguments and returns the process exit code.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import sys
from typing import Sequence

from nabrt.common.config import ConfigError
from nabrt.common.version import __version__

__all__ = ["main", "build_parser"]

# (module, what it registers) in the order ``nabrt --help`` lists them.
_AREAS: tuple[tuple[str, str], ...] = (
    ("nabrt.services.router.cli", "router"),
    ("nabrt.common.security_cli", "security"),
    ("nabrt.brt_cache.cli", "brt"),
    ("nabrt.services.predictor.cli", "predictor"),
    ("nabrt.services.negotiation.cli", "negotiation"),
    ("nabrt.services.stack_cli", "serve, up, down, replay, verdicts"),
    ("nabrt.services.evaluation.cli", "eval, demo"),
    ("nabrt.services.scenarios.cli", "scenarios"),
)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="nabrt",
        description="Negotiation-aware backward-reachability safety verification (HJ BRTs, a learned "
                    "predictor and a game-theoretic negotiation model) as Zenoh microservices.",
    )
    parser.add_argument("--version", action="version", version=f"nabrt {__version__}")
    parser.add_argument("--log-level", default="INFO", choices=("DEBUG", "INFO", "WARNING", "ERROR"),
                        help="logging level (default INFO)")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    for module_name, _ in _AREAS:
        importlib.import_module(module_name).register(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(level=getattr(logging, args.log_level),
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    try:
        return int(args.func(args) or 0)
    except ConfigError as exc:
        print(f"nabrt: configuration error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
