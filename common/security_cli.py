"""``nabrt security``: certificates and Zenoh configuration files for a secured stack.

``nabrt security init --state-dir DIR --identities router-a replay arbiter-0 reader`` creates
(or completes) the CA and one certificate per identity, then writes one zenoh configuration file
per identity (``DIR/zenoh/<identity>.json5``) to pass to that process with ``-c``.
``nabrt security config --state-dir DIR --identity arbiter-0`` (re)writes and prints one file's
path. :mod:`nabrt.common.security` has the layout and the access rules.
"""

from __future__ import annotations

import argparse
import sys
from typing import Any


def register(sub: Any) -> None:
    p = sub.add_parser(
        "security",
        help="Certificates, TLS and access control for a secured stack",
        description="Create a CA and per-identity certificates in a state dir and the "
        "zenoh configuration (TLS with client certificates, access control) "
        "for each identity; see compose/MULTI_HOST.md.",
    )
    ss = p.add_subparsers(dest="security_command", metavar="ACTION")
    ss.required = True
    i = ss.add_parser(
        "init",
        help="create or complete the CA, certificates and zenoh config files",
        description="Idempotent: valid existing keys and certificates are kept. Identity "
        "names start with their role (router, replay, predictor, negotiation, "
        "arbiter, reachability, verdicts, reader), e.g. arbiter-0, router-hosta.",
    )
    i.add_argument("--state-dir", required=True, metavar="DIR", help="where the CA, keys and files go")
    i.add_argument("--identities", nargs="+", required=True, metavar="NAME", help="identities to issue")
    i.add_argument(
        "--host",
        action="append",
        default=[],
        metavar="HOST",
        help="extra host name or IP address for router certificates (besides localhost and "
        "127.0.0.1; repeatable), e.g. the name other hosts connect to",
    )
    i.set_defaults(func=_init)
    c = ss.add_parser("config", help="write one identity's zenoh config file and print its path")
    c.add_argument("--state-dir", required=True, metavar="DIR")
    c.add_argument("--identity", required=True, metavar="NAME")
    c.set_defaults(func=_config)


def _init(args: argparse.Namespace) -> int:
    from nabrt.common import security

    try:
        state = security.init_state(args.state_dir, args.identities, hosts=args.host)
        for name in sorted(state.identities):
            path = security.write_zenoh_config(state.root, name)
            print(f"{name:24s} {state.identities[name].role:12s} {path}")
    except security.SecurityError as exc:
        print(f"nabrt security: {exc}", file=sys.stderr)
        return 2
    print(
        f"CA: {state.ca_cert}  (restart the routers after issuing identities: their access "
        f"control lists every identity issued)"
    )
    return 0


def _config(args: argparse.Namespace) -> int:
    from nabrt.common import security

    try:
        print(security.write_zenoh_config(args.state_dir, args.identity))
    except security.SecurityError as exc:
        print(f"nabrt security: {exc}", file=sys.stderr)
        return 2
    return 0
