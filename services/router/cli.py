"""``nabrt router``: run the Zenoh router (a Python session in router mode; no zenohd needed).

``nabrt router --listen tcp/127.0.0.1:7447`` listens on loopback until SIGINT/SIGTERM; give
``--connect`` with another host's router to join several routers. Services and tools reach it
with ``--connect`` (or ``NABRT_ZENOH_CONNECT``).
"""

from __future__ import annotations

import argparse

from nabrt.common.cli_args import add_config_args, add_zenoh_args, config_from_args


def register(sub) -> None:
    p = sub.add_parser(
        "router",
        help="Run a Zenoh router (embedded, no zenohd needed)",
        description="Run a Zenoh router on the zenoh.listen endpoints (default "
        "tcp/127.0.0.1:7447) until SIGINT/SIGTERM.",
    )
    add_config_args(p)
    add_zenoh_args(p)
    p.set_defaults(func=_run)


def _run(args: argparse.Namespace) -> int:
    cfg = config_from_args(args)
    from nabrt.common.zenoh_runtime import RouterUnreachable, run_router

    try:
        return run_router(cfg)
    except RouterUnreachable as exc:
        import sys

        print(f"nabrt router: {exc}", file=sys.stderr)
        return 1
