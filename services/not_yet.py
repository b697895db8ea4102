"""Placeholder handlers for subcommands whose issue has not landed: they say so and exit 2."""

from __future__ import annotations

import argparse
import sys


def not_implemented(issue: int, what: str):
    def handler(args: argparse.Namespace) -> int:
        print(f"nabrt {what}: not implemented yet (tracked in issue #{issue})", file=sys.stderr)
        return 2
    return handler


def register_placeholder(sub, name: str, issue: int, help_text: str) -> argparse.ArgumentParser:
    p = sub.add_parser(name, help=f"{help_text} [not implemented yet: issue #{issue}]",
                       description=f"{help_text}. Not implemented yet (issue #{issue}).")
    p.add_argument("rest", nargs=argparse.REMAINDER)
    p.set_defaults(func=not_implemented(issue, name))
    return p
