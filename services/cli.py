"""``nabrt``: one console script, subcommands grouped by area.

Each area registers its own subcommands (``register(subparsers)``) in a light module that
imports heavy dependencies (torch, zenoh) only inside its handlers, so ``nabrt --help`` is fast.
A handler takes the parsed arguments and returns the process exit code.
"""

from __future__ import annotations

import argparse
import importlib
import json
import logging
import os
import sys
from collections.abc import Sequence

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
    parser.add_argument(
        "--log-level",
        default="INFO",
        choices=("DEBUG", "INFO", "WARNING", "ERROR"),
        help="logging level (default INFO; nabrt up passes it to the workers)",
    )
    parser.add_argument(
        "--log-json",
        dest="log_json_global",
        action="store_true",
        help="log JSON lines ({time, level, logger, message}) instead of text",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    for module_name, _ in _AREAS:
        importlib.import_module(module_name).register(sub)
    return parser


class JsonLogFormatter(logging.Formatter):
    """One JSON object per record: ``{"time", "level", "logger", "message"}`` (+ ``"exc"``)."""

    def format(self, record: logging.LogRecord) -> str:
        doc = {
            "time": round(record.created, 3),
            "level": record.levelname,
            "logger": record.name,
            "message": record.getMessage(),
            "pid": record.process,
        }
        if record.exc_info:
            doc["exc"] = self.formatException(record.exc_info)
        return json.dumps(doc)


def _setup_logging(level: str, as_json: bool) -> None:
    handler = logging.StreamHandler()
    handler.setFormatter(
        JsonLogFormatter()
        if as_json
        else logging.Formatter("%(asctime)s %(levelname)s %(name)s: %(message)s")
    )
    logging.basicConfig(level=getattr(logging, level), handlers=[handler])


def _first_line(exc: BaseException) -> str:
    lines = str(exc).strip().splitlines()
    return lines[0] if lines else type(exc).__name__


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    _setup_logging(args.log_level, args.log_json_global)
    try:
        return int(args.func(args) or 0)
    except ConfigError as exc:
        print(f"nabrt: configuration error: {exc}", file=sys.stderr)
        return 2
    except BrokenPipeError:
        # the reader went away (`nabrt verdicts ... | head`): no traceback, and none at exit either
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        print("nabrt: output closed by the reader (broken pipe)", file=sys.stderr)
        return 141
    except KeyboardInterrupt:
        return 130
    except Exception as exc:
        line = _known_failure(exc)
        if line is None:
            raise
        print(f"nabrt: {line}", file=sys.stderr)
        return 1


def _known_failure(exc: Exception) -> str | None:
    """One line for the failures a user causes or meets (a bad cache, no router), else None (a bug:
    its traceback is shown). The classes are imported only now: they bring numpy and zenoh."""
    from nabrt.brt_cache.cache import CacheError
    from nabrt.common.zenoh_runtime.session import RouterUnreachable

    if isinstance(exc, CacheError):
        return (
            f"BRT cache: {_first_line(exc)} (check it with `nabrt brt info --verify`, rebuild it with "
            "`nabrt brt build`)"
        )
    if isinstance(exc, RouterUnreachable):
        return _first_line(exc)
    return None


if __name__ == "__main__":
    sys.exit(main())
