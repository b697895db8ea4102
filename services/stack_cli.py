"""``nabrt serve|up|down|replay|verdicts``: run the distributed stack and talk to it.

- ``nabrt serve <service> [--worker ID]`` runs one worker of reachability, arbiter, verdicts,
  predictor, negotiation (or ``router``: the embedded Zenoh router).
- ``nabrt up [--workers N] [--router ENDPOINT] [--state-dir DIR]`` starts the router (unless one is
  given) and N workers of every service, each its own process and log; ``nabrt down`` stops them.
- ``nabrt replay LOG.csv|DIR [LOG.csv|DIR ...] [--map OSM] --run ID [--speed real|max|<factor>]
  [--pairs auto|interacting|FILE] [--concurrency N] [--wait]`` publishes logs into one run (a DIR:
  every track file under it), all in flight at once with one progress view; ``--wait`` prints the
  run's summary. ``--speed max`` is offline pacing (flow control, no deadlines: the verdicts do not
  depend on load); any other speed is real-time pacing with the arbiter's deadlines.
- ``nabrt verdicts --run ID [--pair LOG/EGO/OTHER] [--follow] [--summary] [--export FILE.csv|.parquet]``
  queries the store; ``nabrt verdicts --list`` lists the runs it holds.

Zenoh and torch are imported inside the handlers only.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import TYPE_CHECKING, Any

from nabrt.common.cli_args import add_config_args, add_zenoh_args, config_from_args

if TYPE_CHECKING:
    from collections.abc import Callable

    from nabrt.common.config import Config
    from nabrt.common.messages import Verdict
    from nabrt.services.verdicts.client import VerdictClient
from nabrt.common.identity import pair_id

__all__ = [
    "register",
    "SERVE_CHOICES",
    "add_cache_args",
    "cache_notice",
    "profile_cli_args",
    "profile_overrides",
]

SERVE_CHOICES = ("reachability", "arbiter", "verdicts", "predictor", "negotiation", "router")


def register(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser(
        "serve",
        help="Run one service worker",
        description="Run one worker of a service until SIGINT/SIGTERM.",
    )
    p.add_argument("service", choices=SERVE_CHOICES, help="which service")
    p.add_argument(
        "--worker",
        metavar="ID",
        default=None,
        help="worker id (default <service>-<host>-<pid>); shards are spread over live ids",
    )
    add_cache_args(p)
    add_config_args(p)
    add_zenoh_args(p)
    p.set_defaults(func=_serve)

    p = sub.add_parser(
        "up",
        help="Start the router and every service",
        description="Start the router (unless --router is given) and N workers of every "
        "service, each its own process with its own log; writes DIR/processes.json "
        "and waits until every worker is alive. The global --log-level reaches "
        "the workers.",
    )
    p.add_argument("--workers", type=int, default=1, metavar="N", help="workers per service (default 1)")
    p.add_argument(
        "--router",
        metavar="ENDPOINT",
        default=None,
        help="connect to this router instead of starting one (e.g. tcp/10.0.0.5:7447)",
    )
    p.add_argument(
        "--state-dir",
        metavar="DIR",
        default=None,
        help="where processes.json and the logs go (default $NABRT_HOME/stack or ~/.cache/nabrt/stack)",
    )
    p.add_argument(
        "--restart",
        action="store_true",
        help="supervise the workers: a detached `nabrt supervise` restarts one that exits, with "
        "back-off (1 s doubling to 30 s); restarts show in `nabrt status`",
    )
    p.add_argument(
        "--secure",
        action="store_true",
        help="TLS with client certificates and access control: a CA and one certificate per process "
        "in DIR (router, replay, reader, every worker); replay/verdicts/status then take "
        "--state-dir DIR",
    )
    p.add_argument(
        "--verdicts-dir",
        metavar="DIR",
        default=None,
        help="the verdict store's databases (default DIR/verdicts of the state dir, unless "
        "verdicts.dir is configured): kept across down/up",
    )
    p.add_argument("--log-json", action="store_true", help="workers log JSON lines")
    p.add_argument(
        "--start-timeout",
        type=float,
        default=600.0,
        metavar="S",
        help="how long to wait for every worker to be alive (default 600; 0: do not wait)",
    )
    add_cache_args(p)
    add_config_args(p)
    p.set_defaults(func=_up)

    p = sub.add_parser(
        "supervise",
        help="Run a stack in the foreground, restarting workers that exit",
        description="Start the stack described by DIR/stack.json (written by nabrt up) and "
        "restart every worker that exits, with back-off, until SIGTERM/SIGINT; "
        "`nabrt up --restart` runs it detached.",
    )
    p.add_argument("--state-dir", metavar="DIR", required=True, help="as given to nabrt up")
    p.set_defaults(func=_supervise)

    p = sub.add_parser(
        "down",
        help="Stop a stack started by nabrt up",
        description="Stop every process listed in DIR/processes.json (SIGTERM, then SIGKILL).",
    )
    p.add_argument("--state-dir", metavar="DIR", default=None, help="as given to nabrt up")
    add_config_args(p)
    p.set_defaults(func=_down)

    p = sub.add_parser(
        "stats",
        help="Traffic per worker: messages received / processed / dropped, errors, busy time, shards",
        description="Ask every live worker's stats queryable (@nabrt/svc/<service>/<worker>/stats) "
        "and print, per service and worker, where the load goes.",
    )
    p.add_argument("--json", action="store_true", help="print one JSON document")
    p.add_argument("--timeout", type=float, default=3.0, metavar="S", help="seconds to wait for replies")
    p.add_argument(
        "--service", action="append", default=None, metavar="NAME", help="only this service (repeatable)"
    )
    add_config_args(p)
    add_zenoh_args(p)
    p.set_defaults(func=_stats)

    p = sub.add_parser(
        "status",
        help="What a stack runs: router, workers, shards, restarts, cache, runs",
        description="Ask the router (liveliness, the workers' stats queryables) and the verdict "
        "store; with --state-dir also the processes nabrt up started and their restarts.",
    )
    p.add_argument(
        "--state-dir",
        metavar="DIR",
        default=None,
        help="a nabrt up state dir: its router endpoint and (if secured) the replay identity",
    )
    p.add_argument("--secure", action="store_true", help="use the state dir's certificates (also detected)")
    p.add_argument("--json", action="store_true", help="print one JSON document")
    add_config_args(p)
    add_zenoh_args(p)
    p.set_defaults(func=_status)

    p = sub.add_parser(
        "replay",
        help="Publish a log as a stream of frames",
        description="Publish logs' frames, the ego plans and the pair lists into one run. Several "
        "logs (or every track file under a dataset folder) are replayed at once. --speed max is "
        "offline pacing: flow control only, the arbiter waits for every live stage, so the verdicts "
        "do not depend on the machine's load; other speeds are real time with the deadlines.",
    )
    p.add_argument(
        "log",
        metavar="LOG.csv|DIR",
        nargs="+",
        help="INTERACTION-format track files, or dataset folders (every recorded_trackfiles/*/"
        "vehicle_tracks_*.csv under one; else every CSV but meta_data.csv)",
    )
    p.add_argument(
        "--map",
        metavar="OSM",
        default=None,
        help="Lanelet2 map of a single log (checked; services use their own)",
    )
    p.add_argument("--run", required=True, metavar="ID", help="run id (key part)")
    p.add_argument(
        "--speed",
        default="real",
        metavar="real|max|FACTOR",
        help="replay speed (default real); max = offline pacing (no deadlines)",
    )
    p.add_argument(
        "--concurrency",
        type=int,
        default=0,
        metavar="N",
        help="logs in flight at once (default 0: all of them; the pair-steps in flight are bounded "
        "by one window over all logs either way)",
    )
    p.add_argument(
        "--pairs",
        default="auto",
        metavar="auto|interacting|FILE",
        help="which pairs to verify (default auto: every pair that comes within pairs.range_m)",
    )
    p.add_argument(
        "--wait", action="store_true", help="return when every step has its verdicts; print the summary"
    )
    p.add_argument(
        "--timeout",
        type=float,
        default=None,
        metavar="S",
        help="with --wait: give up after S seconds of waiting (exit 1, naming services without workers)",
    )
    claim = p.add_mutually_exclusive_group()
    claim.add_argument(
        "--overwrite", action="store_true", help="replace a run id the verdict store already holds"
    )
    claim.add_argument("--append", action="store_true", help="add this log to a run the verdict store holds")
    _add_state_args(p)
    add_config_args(p)
    add_zenoh_args(p)
    p.set_defaults(func=_replay)

    p = sub.add_parser(
        "verdicts", help="Query verdicts of a run", description="Query the verdict store from any process."
    )
    p.add_argument("--run", default=None, metavar="ID", help="the run (required unless --list)")
    p.add_argument("--list", action="store_true", help="list the runs the store holds, with counts")
    p.add_argument(
        "--export",
        metavar="FILE.csv|FILE.parquet",
        default=None,
        help="write the run's verdicts, one row per (log, ego, other, seq) with every monitor's "
        "value, breach, degraded and reason (parquet needs pyarrow)",
    )
    p.add_argument("--pair", metavar="LOG/EGO/OTHER", default=None, help="one pair's verdict history")
    p.add_argument("--follow", action="store_true", help="keep printing new verdicts until interrupted")
    p.add_argument("--summary", action="store_true", help="print the run's summary as JSON")
    _add_state_args(p)
    add_config_args(p)
    add_zenoh_args(p)
    p.set_defaults(func=_verdicts)


def add_cache_args(p: argparse.ArgumentParser) -> None:
    """``--profile`` and ``--no-build`` of a command that opens (or has a worker open) the BRT cache."""
    p.add_argument(
        "--profile",
        choices=("default", "small", "demo"),
        default="default",
        help="BRT cache profile (brt_cache.profiles): default 117 entries, small 29, demo 15 (acceleration "
        "intervals x omega levels, profile-band families and full); "
        "--cfg keys win over it",
    )
    p.add_argument(
        "--no-build",
        action="store_true",
        help="refuse to start when the cache is not built (and print the command that builds it)",
    )


def profile_overrides(args: argparse.Namespace) -> dict[str, object]:
    """The ``--profile``'s config values, less those the command line sets with ``--cfg``."""
    from nabrt.brt_cache.profiles import profile_overrides as values

    return values(getattr(args, "profile", None), getattr(args, "cfg", None) or [])


def profile_cli_args(args: argparse.Namespace) -> list[str]:
    """:func:`profile_overrides` as ``--cfg key=value`` for the workers."""
    out: list[str] = []
    for k, v in profile_overrides(args).items():
        out += ["--cfg", f"{k}={v if isinstance(v, str) else json.dumps(v)}"]
    return out


#: build time of one entry of the default grid (WENO3/RK3) on the 2-core development VM: the small
#: profile's 11 entries took 138 s (benchmarks/results/, README "The BRT cache")
BUILD_S_PER_ENTRY = 12.5


def cache_notice(cfg: Config, args: argparse.Namespace) -> tuple[bool, str] | None:
    """None when the configured BRT cache is complete; else ``(refuse, text)``: what will be built
    (profile, entries, estimated disk) or, with ``--no-build``, a refusal with the command to build it."""
    from math import prod

    from nabrt.brt_cache.cache import cache_dir, cache_params, entry_ids, manifest_is_complete

    d = cache_dir(cfg)
    params = cache_params(cfg)
    if manifest_is_complete(d, params):
        return None
    profile = getattr(args, "profile", None) or "default"
    entries = len(entry_ids(params))  # lattice and profile-band entries
    per = 2 if cfg.cache.store_dtype == "float16" else 4
    mib = prod(cfg.grid.shape) * entries * per / 2**20
    what = (
        f"the BRT cache {d.name} (profile {profile}: {entries} entries, grid "
        f"{'x'.join(map(str, cfg.grid.shape))}, about {mib:.1f} MiB in {d.parent}) is not built"
    )
    build = "nabrt brt build" + (f" --profile {profile}" if profile != "default" else "")
    if getattr(args, "config", None):
        build += f" --config {args.config}"
    for c in getattr(args, "cfg", None) or []:
        build += f" --cfg {c}"
    if getattr(args, "no_build", False):
        return True, f"{what}; build it first with `{build}`"
    from nabrt.common.config import Config

    minutes = entries * BUILD_S_PER_ENTRY * prod(cfg.grid.shape) / prod(Config().grid.shape) / 60.0
    return False, (
        f"{what}; building it now (about {max(1.0, minutes):.0f} min on a 2-core CPU at "
        f"{BUILD_S_PER_ENTRY:.0f} s per entry of the default grid; --no-build refuses instead, "
        f"`{build}` builds it alone)"
    )


def _add_state_args(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--state-dir",
        metavar="DIR",
        default=None,
        help="a nabrt up state dir: connect to its router (unless --connect) and, when it holds "
        "certificates (nabrt up --secure), present this command's identity",
    )
    p.add_argument(
        "--secure",
        action="store_true",
        help="require the state dir's certificates (default: used when the state dir has them)",
    )


def _clean(msg: str) -> str:
    """``msg`` without zenoh's Rust source location ("... Timeout! at /root/.cargo/.../x.rs:388.")."""
    import re

    return re.sub(r"\s+at \S+\.rs:\d+\.?", "", msg)


def _refused(cfg: Config) -> str | None:
    """One line when nothing listens on any of the client's connect endpoints (checked in ~ms, instead
    of zenoh's connect timeout), else None."""
    from nabrt.services.launcher import refused_endpoints

    eps = list(cfg.zenoh.connect)
    if cfg.zenoh.mode != "peer" and eps and len(refused_endpoints(eps)) == len(eps):
        return (
            f"no router at {', '.join(eps)} (connection refused): is the stack up (`nabrt up`), or give "
            "--connect / --state-dir"
        )
    return None


def _err(msg: str, code: int = 2) -> int:
    msg = _clean(msg)
    print(f"nabrt: {msg}", file=sys.stderr)
    return code


# -- serve ------------------------------------------------------------------------------------


def _serve(args: argparse.Namespace) -> int:
    cfg = config_from_args(args, **profile_overrides(args))
    if args.worker is not None:
        from nabrt.common import keys

        try:
            keys.check_part(args.worker, "worker")
        except ValueError as exc:
            return _err(str(exc))
    name = args.service
    if name == "router":
        from nabrt.common.zenoh_runtime import RouterUnreachable, run_router

        try:
            return run_router(cfg)
        except RouterUnreachable as exc:
            return _err(str(exc), 1)
    serve: Callable[..., int]
    if name == "reachability":
        from nabrt.services.reachability.service import serve

        notice = cache_notice(cfg, args)
        if notice is not None:
            refuse, text = notice
            print(
                f"nabrt serve reachability: {text}"
                + ("" if refuse else "; the worker shows up alive once it is open"),
                file=sys.stderr,
                flush=True,
            )
            if refuse:
                return 1
    elif name == "arbiter":
        from nabrt.services.arbiter.service import serve
    elif name == "verdicts":
        from nabrt.services.verdicts.service import serve
    elif name == "predictor":
        try:
            from nabrt.services.predictor.service import serve
        except ImportError as exc:
            return _err(f"the predictor service is not available: {exc}", 1)
    else:
        try:
            from nabrt.services.negotiation.service import serve
        except ImportError as exc:
            return _err(f"the negotiation service is not available: {exc}", 1)
    return int(serve(cfg, args.worker) or 0)


# -- up / down --------------------------------------------------------------------------------


def _passthrough(args: argparse.Namespace) -> list[str]:
    out = []
    if getattr(args, "config", None):
        out += ["--config", str(Path(args.config).resolve())]
    for c in getattr(args, "cfg", None) or []:
        out += ["--cfg", c]
    return out


def _state_dir(args: argparse.Namespace, cfg: Config) -> Path:
    from nabrt.services.launcher import default_state_dir

    return Path(args.state_dir).expanduser() if args.state_dir else default_state_dir(cfg)


def _stack_cfg(args: argparse.Namespace, cfg: Config, identity: str) -> Config:
    """``cfg`` for a command talking to a ``nabrt up`` stack: its router endpoint from
    ``--state-dir``'s processes.json (unless ``--connect`` was given) and, when the state dir holds
    certificates (or ``--secure``), the TLS configuration of ``identity``. Raises ConfigError."""
    from nabrt.common.config import ConfigError

    if getattr(args, "state_dir", None) is None and not getattr(args, "secure", False):
        return cfg
    state_dir = _state_dir(args, cfg)
    procs = state_dir / "processes.json"
    if not getattr(args, "connect", None) and procs.exists():
        from nabrt.services.launcher import read_state

        try:
            ep = read_state(state_dir).get("router_endpoint")
        except ValueError as exc:
            raise ConfigError(str(exc)) from None
        if ep:
            cfg = cfg.replace({"zenoh.connect": [str(ep)]})
    if (state_dir / "ca.pem").exists():
        from nabrt.common.security import SecurityError, secure_config

        try:
            return secure_config(cfg, state_dir, identity)
        except SecurityError as exc:
            raise ConfigError(f"--state-dir {state_dir}: {exc}") from None
    if getattr(args, "secure", False):
        raise ConfigError(
            f"--secure: {state_dir} holds no certificates (ca.pem); was it started with `nabrt up --secure`?"
        )
    return cfg


def _default_verdicts_dir(args: argparse.Namespace, cfg: Config, state_dir: Path) -> list[str]:
    if args.verdicts_dir:
        return ["--cfg", f"verdicts.dir={Path(args.verdicts_dir).expanduser().resolve()}"]
    if cfg.verdicts.dir:
        return []  # configured: the workers read the same configuration
    return ["--cfg", f"verdicts.dir={(state_dir / 'verdicts').resolve()}"]


def _up(args: argparse.Namespace) -> int:
    from nabrt.services.launcher import StackSpec, start_stack, start_supervised_stack

    cfg = config_from_args(args, **profile_overrides(args))
    if args.workers < 1 or args.workers > 64:
        return _err(f"--workers must be in [1, 64], got {args.workers}")
    if args.router is not None and not args.router.startswith(
        ("tcp/", "udp/", "quic/", "tls/", "unixsock-stream/")
    ):
        return _err(f"--router must be a zenoh endpoint like tcp/HOST:PORT, got {args.router!r}")
    if args.secure and args.router is not None and not args.router.startswith(("tcp/", "tls/")):
        return _err(f"--secure needs a tcp/ or tls/ --router endpoint, got {args.router!r}")
    state_dir = _state_dir(args, cfg).resolve()
    listen = cfg.zenoh.listen[0] if cfg.zenoh.listen else cfg.zenoh.connect[0]
    global_args = ["--log-level", str(getattr(args, "log_level", "INFO") or "INFO")]
    if args.log_json or getattr(args, "log_json_global", False):
        global_args.append("--log-json")
    notice = cache_notice(cfg, args) if "reachability" in StackSpec(state_dir).services else None
    if notice is not None:
        refuse, text = notice
        print(
            f"nabrt up: {text}"
            + ("" if refuse else "; the reachability worker builds it and shows up alive once it is open"),
            file=sys.stderr,
            flush=True,
        )
        if refuse:
            return 1
    spec = StackSpec(
        state_dir,
        args.workers,
        args.router,
        listen,
        profile_cli_args(args) + _passthrough(args) + _default_verdicts_dir(args, cfg, state_dir),
        global_args,
        secure=args.secure,
        restart=args.restart,
    )
    try:
        if args.restart:
            state = start_supervised_stack(spec)
        else:
            state = start_stack(spec)
    except (RuntimeError, OSError, ValueError) as exc:
        return _err(str(exc).splitlines()[0] if str(exc) else repr(exc), 1)
    n = sum(len(v) for v in state["services"].values())
    where = args.router or f"router pid {state['router']} on {spec.endpoint}"
    print(
        f"nabrt up: {n} workers ({args.workers} per service) connected to {where}"
        + (" (TLS, client certificates, access control)" if args.secure else "")
        + (f"; supervisor pid {state['supervisor']} restarts workers" if state.get("supervisor") else "")
    )
    print(f"  processes: {state_dir / 'processes.json'}")
    print(f"  logs:      {state_dir / 'logs'}")
    if args.start_timeout > 0:
        why = _wait_stack_alive(cfg, spec, args.start_timeout)
        if why is not None:
            from nabrt.services.launcher import stop_stack

            print(f"nabrt up: {why}", file=sys.stderr)
            stop_stack(state_dir)
            print("nabrt up: stopped what was started", file=sys.stderr)
            return 1
    return 0


#: services whose absence the arbiter survives (its monitors degrade): ``nabrt up`` warns, not fails
_OPTIONAL = frozenset({"predictor", "negotiation"})


def _wait_stack_alive(cfg: Config, spec: object, timeout_s: float) -> str | None:
    """None once every worker of ``spec`` is alive, else one line naming what did not come up. A service
    whose workers all exited (and no supervisor restarts them) fails at once; an optional one warns."""
    import time

    from nabrt.common import zenoh_runtime as zr
    from nabrt.services.launcher import StackSpec, _tail_of, pid_alive, read_state

    assert isinstance(spec, StackSpec)
    ccfg = cfg.replace({"zenoh.connect": [spec.endpoint]})
    if spec.secure:
        from nabrt.common.security import secure_config

        ccfg = secure_config(ccfg, spec.state_dir, "replay")
    want = {s: set(ids) for s, ids in spec.worker_ids().items()}
    t0 = time.monotonic()
    try:
        with zr.open_session(ccfg, "client", wait_s=30.0) as session:
            trackers = {s: zr.LivenessTracker(session, s) for s in want}
            try:
                while True:
                    pending = {s: ids - trackers[s].workers() for s, ids in want.items()}
                    pending = {s: ids for s, ids in pending.items() if ids}
                    for s in [s for s in want if s not in pending]:
                        print(f"  {s} up ({time.monotonic() - t0:.1f} s)", flush=True)
                        del want[s]
                    if not pending:
                        return None
                    try:
                        state = read_state(spec.state_dir)
                    except (FileNotFoundError, ValueError):
                        state = {}
                    pids = {
                        str(w["worker"]): int(w["pid"])
                        for ws in state.get("services", {}).values()
                        for w in ws
                    }
                    for s, ids in pending.items():
                        if state.get("supervisor") or not all(
                            w in pids and not pid_alive(pids[w]) for w in ids
                        ):
                            continue
                        w = sorted(ids)[0]
                        tail = _tail_of(Path(spec.state_dir) / "logs" / f"{w}.log", 1)
                        if s in _OPTIONAL:
                            print(
                                f"nabrt up: warning: {s} did not come up ({w} exited: {tail}); its monitors "
                                "degrade (fail-safe)",
                                file=sys.stderr,
                            )
                            del want[s]
                            continue
                        return f"service {s} did not come up: {w} exited; its log ends: {tail}"
                    if time.monotonic() - t0 > timeout_s:
                        return f"not alive within {timeout_s:.0f} s: " + ", ".join(
                            f"{s} ({', '.join(sorted(ids))})" for s, ids in pending.items() if s in want
                        )
                    time.sleep(0.25)
            finally:
                for tr in trackers.values():
                    tr.close()
    except zr.RouterUnreachable as exc:
        return f"the router does not answer: {(str(exc).splitlines() or [''])[0]}"


def _supervise(args: argparse.Namespace) -> int:
    import os
    import threading

    from nabrt.common.zenoh_runtime.router import install_stop_signals, restore_signals
    from nabrt.services.launcher import Supervisor, _launch, read_spec

    try:
        spec = read_spec(Path(args.state_dir).expanduser())
    except (FileNotFoundError, ValueError) as exc:
        return _err(str(exc), 1)
    stop = threading.Event()
    previous = install_stop_signals(stop)
    try:
        stack = _launch(spec, None)
        sup = Supervisor(stack, spec)
        print(f"nabrt supervise: pid {os.getpid()} supervising {len(stack.procs)} processes", flush=True)
        sup.run(stop)
    except (RuntimeError, OSError) as exc:
        return _err(str(exc), 1)
    finally:
        restore_signals(previous)
    return 0


def _down(args: argparse.Namespace) -> int:
    from nabrt.services.launcher import stop_stack

    cfg = config_from_args(args)
    state_dir = _state_dir(args, cfg)
    try:
        out = stop_stack(state_dir)
    except (FileNotFoundError, ValueError) as exc:
        return _err(str(exc), 1)
    n = len(out.get("services", {}))
    killed = [p for p, s in out.get("services", {}).items() if s == "killed"]
    print(
        f"nabrt down: stopped {n} workers"
        + (f" ({len(killed)} needed SIGKILL)" if killed else "")
        + (" and the router" if "router" in out else "")
        + (" and the supervisor" if "supervisor" in out else "")
    )
    return 0


# -- status -----------------------------------------------------------------------------------


def _stats(args: argparse.Namespace) -> int:
    """``nabrt stats``: the traffic figures of every live worker (transport, issue 15)."""
    from nabrt.common import zenoh_runtime as zr
    from nabrt.services.launcher import SERVICES

    cfg = config_from_args(args)
    try:
        with zr.open_session(cfg, "client", wait_s=5.0) as session:
            doc = zr.collect_traffic(session, args.service or SERVICES, args.timeout)
    except zr.RouterUnreachable as exc:
        print(f"nabrt stats: no router: {str(exc).splitlines()[0]}", file=sys.stderr)
        return 1
    if args.json:
        print(json.dumps(doc, indent=2))
        return 0
    print(
        f"{'service':<13} {'worker':<32} {'recv':>9} {'proc':>9} {'drop':>8} {'err':>5} {'busy_s':>8} {'cpu_s':>8} shards"
    )
    for svc, d in doc.items():
        for w, t in d["workers"].items():
            print(
                f"{svc:<13} {w:<32} {t['received']:>9} {t['processed']:>9} {t['dropped']:>8} {t['errors']:>5} "
                f"{t['busy_s']:>8.2f} {t['cpu_s']:>8.2f} {t['owned_shards']}"
            )
    return 0


def _status(args: argparse.Namespace) -> int:
    from nabrt.common import keys
    from nabrt.common import zenoh_runtime as zr
    from nabrt.services.launcher import SERVICES, pid_alive, read_state

    cfg = _stack_cfg(args, config_from_args(args), "replay")
    doc: dict[str, object] = {"router": {"endpoints": list(cfg.zenoh.connect), "reachable": False}}
    restarts: dict[str, int] = {}
    pids: dict[str, int] = {}
    if args.state_dir is not None:
        state_dir = _state_dir(args, cfg)
        try:
            state = read_state(state_dir)
        except (FileNotFoundError, ValueError) as exc:
            state = {}
            doc["state_dir_error"] = str(exc)
        restarts = {str(k): int(v) for k, v in (state.get("restarts") or {}).items()}
        pids = {str(w["worker"]): int(w["pid"]) for ws in state.get("services", {}).values() for w in ws}
        doc["supervisor"] = state.get("supervisor")
        doc["secure"] = (state_dir / "ca.pem").exists()
    doc["cache"] = _cache_state(cfg)
    services: dict[str, dict[str, object]] = {}
    try:
        if (why := _refused(cfg)) is not None:
            raise zr.RouterUnreachable(why)
        with zr.open_session(cfg, "client", wait_s=5.0) as session:
            doc["router"] = {
                "endpoints": list(cfg.zenoh.connect),
                "reachable": zr.wait_for_router(session, 3.0),
            }
            from nabrt.common.zenoh_runtime import LivenessTracker

            for svc in SERVICES:
                tr = LivenessTracker(session, svc)
                tr.wait_for(bool, 0.5)
                live = sorted(tr.workers())
                tr.close()
                stats: dict[str, dict[str, object]] = {}
                ok, _ = zr.get_all(session, keys.stats_all(svc), None, 3.0)
                for k, payload in ok:
                    try:
                        stats[k.split("/")[3]] = json.loads(payload)
                    except (ValueError, IndexError):
                        continue
                workers = {}
                for w in sorted(set(live) | {n for n in pids if n.startswith(f"{svc}-")}):
                    st = stats.get(w, {})
                    counters = st.get("counters")
                    shards = counters.get("owned_shards") if isinstance(counters, dict) else None
                    entry: dict[str, object] = {
                        "alive": w in live,
                        "owned_shards": shards,
                        "restarts": restarts.get(w, 0),
                    }
                    if w in pids:
                        entry["pid"] = pids[w]
                        entry["running"] = pid_alive(pids[w])
                    if svc == "reachability" and st.get("cache_id"):
                        entry["cache_id"] = st.get("cache_id")
                    workers[w] = entry
                services[svc] = {"live": len(live), "workers": workers}
            try:
                from nabrt.services.verdicts.client import VerdictClient

                with VerdictClient(cfg, session=session) as client:
                    doc["runs"] = client.runs()
            except zr.QueryError as exc:
                doc["runs_error"] = str(exc)
    except zr.RouterUnreachable as exc:
        doc["router"] = {
            "endpoints": list(cfg.zenoh.connect),
            "reachable": False,
            "error": _clean(str(exc).splitlines()[0]),
        }
    doc["services"] = services
    if args.json:
        print(json.dumps(doc, indent=2, default=str))
    else:
        _print_status(doc)
    return 0 if isinstance(doc["router"], dict) and doc["router"].get("reachable") else 1


def _cache_state(cfg: Config) -> dict[str, object]:
    from nabrt.brt_cache.cache import CacheError, cache_dir, cache_params, manifest_is_complete

    try:
        d = cache_dir(cfg)
        return {"id": d.name, "dir": str(d), "complete": manifest_is_complete(d, cache_params(cfg))}
    except (CacheError, OSError, ValueError) as exc:
        return {"error": str(exc)}


def _print_status(doc: dict[str, object]) -> None:
    r = doc["router"]
    assert isinstance(r, dict)
    print(
        f"router {', '.join(r['endpoints'])}: {'reachable' if r.get('reachable') else 'NOT reachable'}"
        + (f" ({r['error']})" if r.get("error") else "")
    )
    if doc.get("state_dir_error"):
        print(f"state dir: {doc['state_dir_error']}")
    if doc.get("supervisor"):
        print(f"supervisor pid {doc['supervisor']}")
    services = doc.get("services") or {}
    assert isinstance(services, dict)
    for svc, info in services.items():
        workers = info["workers"]
        parts = []
        for w, e in workers.items():
            bits = ["alive" if e["alive"] else "NOT alive"]
            if e.get("owned_shards") is not None:
                bits.append(f"{e['owned_shards']} shards")
            if e.get("restarts"):
                bits.append(f"{e['restarts']} restarts")
            parts.append(f"{w} ({', '.join(bits)})")
        print(f"{svc}: {info['live']} live" + (": " + "; ".join(parts) if parts else ""))
    c = doc.get("cache")
    if isinstance(c, dict):
        print(
            f"cache {c.get('id')}: {'complete' if c.get('complete') else 'NOT complete'} ({c.get('dir')})"
            if "id" in c
            else f"cache: {c.get('error')}"
        )
    runs = doc.get("runs")
    if isinstance(runs, list):
        print(
            f"runs: {len(runs)}"
            + "".join(
                f"\n  {x['run']}: {x.get('verdicts', 0)} verdicts{', ended' if x.get('ended') else ''}"
                for x in runs
            )
        )
    elif doc.get("runs_error"):
        print(f"runs: no verdict store answers ({doc['runs_error']})")


# -- replay -----------------------------------------------------------------------------------


def replay_paths(specs: list[str]) -> list[Path]:
    """The track files of ``nabrt replay``'s arguments: files as given, every track file under a folder
    (``common.logs.shipped_logs``), duplicates dropped in order; ``LogError`` naming what is missing."""
    from nabrt.common.logs import LogError, shipped_logs

    out: list[Path] = []
    for spec in specs:
        p = Path(spec)
        if p.is_dir():
            found = shipped_logs(p)
            if not found:
                raise LogError(f"{spec}: no track files under this folder")
            out.extend(found)
        elif p.is_file():
            out.append(p)
        else:
            raise LogError(f"{spec}: no such file or folder")
    seen: set[Path] = set()
    uniq = []
    for p in out:
        r = p.resolve()
        if r not in seen:
            seen.add(r)
            uniq.append(p)
    return uniq


#: resends of the frames of pair-steps the verdict store misses after a replay saw them verified
STORE_HEALS = 3


def _store_summary_when_complete(client: VerdictClient, run: str, timeout_s: float) -> dict[str, Any]:
    """The store's summary of ``run`` once it misses nothing and the run has ended, or at
    ``timeout_s``: the store receives the verdicts over the same bus as the replay, possibly later
    (much later on a busy machine), so one generous deadline rather than a number of tries."""
    import time as _t

    deadline = _t.monotonic() + timeout_s
    while True:
        summary: dict[str, Any] = client.summary(run)
        if (summary.get("missing", 1) == 0 and summary.get("ended")) or _t.monotonic() > deadline:
            return summary
        _t.sleep(0.1)


def _replay(args: argparse.Namespace) -> int:
    from nabrt.common.logs import LogError, find_map, load_log
    from nabrt.services.replay.logic import ReplayError, load_pairs, parse_speed

    cfg = config_from_args(args)
    try:
        speed = parse_speed(args.speed)
    except ReplayError as exc:
        return _err(str(exc))
    from nabrt.common import keys

    try:
        keys.check_part(args.run, "run")
    except ValueError as exc:
        return _err(f"--run: {exc}")
    if args.concurrency < 0:
        return _err("--concurrency N must be >= 0 (0: every log at once)")
    try:
        paths = replay_paths(list(args.log))
    except LogError as exc:
        return _err(str(exc), 1)
    fleet = len(paths) > 1
    if fleet and args.map is not None:
        return _err("--map checks a single log's map; with several logs the maps beside them are used")
    if fleet and args.pairs not in ("auto", "interacting"):
        return _err("--pairs FILE names one log's tracks: give a single log, or auto|interacting")
    logs = []
    for path in paths:
        try:
            logs.append(load_log(path))
        except (LogError, OSError) as exc:
            return _err(f"cannot read {path}: {exc}", 1)
    if args.map is not None:
        from nabrt.common.maps import map_warnings

        try:
            for warning in map_warnings(paths[0], args.map):
                print(f"nabrt replay: warning: {warning}", file=sys.stderr)
        except Exception as exc:
            return _err(f"cannot read map {args.map}: {exc}", 1)
    try:
        pair_lists = [load_pairs(log, args.pairs, cfg) for log in logs]
    except (ReplayError, OSError) as exc:
        return _err(str(exc))
    if args.timeout is not None and (not args.wait or args.timeout <= 0):
        return _err("--timeout S needs --wait and S > 0")
    cfg = _stack_cfg(args, cfg, "replay")
    if (why := _refused(cfg)) is not None:
        return _err(why, 1)
    import zenoh

    from nabrt.common import zenoh_runtime as zr
    from nabrt.services.launcher import services_without_workers
    from nabrt.services.replay.service import FleetProgress, FleetReplay
    from nabrt.services.verdicts.client import RunClaimRefused

    try:
        session = zenoh.open(
            zr.zenoh_config(cfg, "client" if cfg.zenoh.mode == "router" else None, wait_s=10.0)
        )
    except zenoh.ZError as exc:
        return _err(
            f"cannot reach a router at {', '.join(cfg.zenoh.connect)}: {(str(exc).splitlines() or [''])[0]}",
            1,
        )
    mode = "overwrite" if args.overwrite else "append" if args.append else "new"
    absent = services_without_workers(session, wait_s=1.0)
    if absent:
        print(
            f"nabrt replay: warning: no live worker of {', '.join(absent)}: its monitors degrade or get no "
            "verdicts",
            file=sys.stderr,
        )
    if fleet:
        with_map = sum(1 for p in paths if find_map(p) is not None)
        print(
            f"nabrt replay: {len(paths)} logs into run {args.run} ({with_map} with a map beside them)",
            file=sys.stderr,
        )
    bar = None
    failed = False
    try:
        from tqdm import tqdm

        bar = tqdm(total=0, unit="frame", desc=f"replay {args.run}", file=sys.stderr, disable=None)
    except Exception:
        bar = None

    import threading
    import time as _time

    seen = {"t": _time.monotonic(), "i": 0, "total": 1}

    def progress(p: FleetProgress) -> None:
        if p.frames != seen["i"]:
            seen["t"] = _time.monotonic()
        seen.update(i=p.frames, total=p.total_frames)
        if bar is not None:
            bar.total = p.total_frames
            bar.n = p.frames
            post = {"verified": f"{p.verified}/{p.total_steps}"}
            if p.logs > 1:
                post["logs"] = f"{p.logs_done}/{p.logs}"
            bar.set_postfix(post, refresh=False)
            bar.refresh()

    try:
        rep = FleetReplay(
            session,
            cfg,
            list(zip(logs, pair_lists)),
            args.run,
            speed=speed,
            window=4096 if fleet else 2048,
            concurrency=args.concurrency,
            progress=progress,
            mode=mode,
        )
    except ValueError as exc:
        session.close()
        return _err(str(exc))
    box: dict[str, object] = {}

    def run() -> None:
        try:
            box["result"] = rep.run_fleet(wait=args.wait, wait_timeout_s=args.timeout)
        except BaseException as exc:
            box["error"] = exc

    # --timeout bounds each wait: S seconds without a frame going out (the replay's window is full of
    # frames nobody verifies), then S seconds for the last verdicts (run_replay's own wait)
    worker = threading.Thread(target=run, name="replay", daemon=True)
    worker.start()
    try:
        while worker.is_alive():
            worker.join(0.2)
            if (
                args.timeout is not None
                and worker.is_alive()
                and seen["i"] < seen["total"]
                and _time.monotonic() - seen["t"] > args.timeout
            ):
                dead = services_without_workers(session, wait_s=1.0)
                print(
                    f"nabrt replay: FAILED run {args.run}: no frame could go out for {args.timeout:g} s "
                    f"({seen['i']} of {seen['total']} frames published, their pair-steps unverified); "
                    + (
                        f"no live worker of: {', '.join(dead)}" if dead else "every service has a live worker"
                    ),
                    file=sys.stderr,
                    flush=True,
                )
                return 1
    finally:
        if bar is not None:
            bar.close()
    refused = box.get("error")
    if isinstance(refused, RunClaimRefused):
        session.close()
        flags = (
            ""
            if "--overwrite" in refused.reason
            else "; --overwrite replaces the run, --append adds this log to it"
        )
        return _err(f"replay refused: run {refused.run!r}, log {refused.log}: {refused.reason}{flags}", 1)
    if "error" in box:
        err = box["error"]
        assert isinstance(err, BaseException)
        raise err
    result = box["result"]
    from nabrt.services.replay.service import FleetResult

    assert isinstance(result, FleetResult)
    summary = result.summary
    if args.wait:
        store_summary = None
        store_heals = 0
        try:
            from nabrt.services.verdicts.client import VerdictClient

            with VerdictClient(cfg, session=session) as c:
                store_summary = _store_summary_when_complete(c, args.run, 60.0 if result.complete else 0.0)
                # the replay saw every verdict but the store misses some (its session dropped for a
                # moment: what was published meanwhile never reached it, and nobody else resends it):
                # resend those steps' frames, so the stages recompute them and the store gets them
                for _ in range(STORE_HEALS if result.complete else 0):
                    short = int(store_summary.get("missing", 0) or 0)
                    if short <= 0:
                        break
                    sent = rep.resend_steps(c.missing(args.run).get("steps", []))
                    if not sent:
                        break
                    store_heals += 1
                    print(
                        f"nabrt replay: the verdict store misses {short} pair-steps the replay saw verified: "
                        f"resent their {sent} frames",
                        file=sys.stderr,
                    )
                    store_summary = _store_summary_when_complete(c, args.run, 60.0)
        except Exception as exc:
            print(
                f"nabrt replay: verdict store not reachable ({exc}); printing the replay's own count",
                file=sys.stderr,
            )
        store_short = 0
        if store_summary is not None:
            store_summary["frame_to_verdict_ms"] = summary.get("frame_to_verdict_ms", {})
            store_summary["resent_frames"] = summary.get("resent_frames", 0)
            store_summary["store_heals"] = store_heals
            summary = store_summary
            store_short = int(store_summary.get("missing", 0) or 0)
        summary["wall_s"] = round(result.wall_s, 3)
        print(json.dumps(summary, indent=2))
        dead = services_without_workers(session, wait_s=1.0)
        degraded_dead = bool(dead) and int(summary.get("degraded", 0) or 0) > 0
        failed = not result.complete or store_short > 0 or degraded_dead
        if failed:
            steps = int(result.summary.get("steps", 0) or 0)
            if not result.complete:
                what = f"{len(result.missing)} of {steps} pair-steps without verdicts" + (
                    f" ({result.reason})" if result.reason else ""
                )
            elif store_short > 0:
                what = (
                    f"the verdict store misses {store_short} of {steps} pair-steps "
                    f"(after {store_heals} resends of their frames)"
                )
            else:
                what = f"{summary.get('degraded')} of {steps} pair-steps degraded"
            print(
                f"nabrt replay: FAILED run {args.run}: {what}; "
                + (f"no live worker of: {', '.join(dead)}" if dead else "every service has a live worker"),
                file=sys.stderr,
            )
        if result.missing:
            print(
                f"nabrt replay: {len(result.missing)} pair-steps still without verdicts, e.g. "
                + ", ".join(f"{pair_id(lg, e, o)}@{s}" for lg, e, o, s in result.missing[:10]),
                file=sys.stderr,
            )
    else:
        names = [r.log_name for r in rep.replayers]
        print(
            f"nabrt replay: published {rep.total_frames} frames of "
            + (names[0] if len(names) == 1 else f"{len(names)} logs")
            + f" into run {args.run} ({sum(len(r.pairs) for r in rep.replayers)} pairs, "
            f"{summary['steps']} pair-steps)"
        )
    try:
        session.close()
    except Exception:
        pass
    return 0 if (not args.wait or not failed) else 1


# -- verdicts ---------------------------------------------------------------------------------


def _verdict_line(v: Verdict) -> str:
    mons = " ".join(
        f"{m.monitor}={'BREACH' if m.breach else 'safe'}({m.value:+.3f}"
        f"{', degraded: ' + m.reason if m.degraded else ''})"
        for m in v.monitors
    )
    return f"{pair_id(v.log, v.ego, v.other)} seq={v.seq} t={v.timestamp_ms}ms {mons}"


def _verdicts(args: argparse.Namespace) -> int:
    import time

    from nabrt.common import zenoh_runtime as zr
    from nabrt.common.identity import parse_pair_id
    from nabrt.services.verdicts.client import ExportError, VerdictClient, check_export_path

    cfg = config_from_args(args)
    if args.run is None and not args.list:
        return _err("verdicts: --run ID is required (or --list)")
    if args.pair is not None:
        try:
            parse_pair_id(args.pair)
        except ValueError as exc:
            return _err(str(exc))
    if args.export is not None:
        if args.run is None:
            return _err("verdicts: --export needs --run ID")
        try:
            check_export_path(args.export)
        except ExportError as exc:
            return _err(str(exc))
    cfg = _stack_cfg(args, cfg, "reader")
    if (why := _refused(cfg)) is not None:
        return _err(why, 1)
    try:
        client = VerdictClient(cfg)
    except zr.RouterUnreachable as exc:
        return _err(str(exc), 1)
    with client:
        try:
            if args.list:
                runs = client.runs()
                for r in runs:
                    print(
                        f"{r['run']}: {len(r['logs'])} log(s), {r.get('verdicts', 0)} verdicts"
                        f"{', ended' if r.get('ended') else ''}"
                        f"{', ' + str(r['rejected_untrusted']) + ' rejected' if r.get('rejected_untrusted') else ''}"
                        f" ({', '.join(r['logs'][:3])}{', ...' if len(r['logs']) > 3 else ''})"
                    )
                if not runs:
                    print("no runs")
                if args.run is None:
                    return 0
            assert args.run is not None
            if args.export is not None:
                n = client.export(args.run, args.export)
                print(f"nabrt verdicts: {n} rows of run {args.run} written to {args.export}", file=sys.stderr)
                return 0
            if args.summary:
                print(json.dumps(client.summary(args.run), indent=2))
                if not args.follow:
                    return 0
            if args.pair is not None and not args.summary:
                for v in client.history(args.run, args.pair):
                    print(_verdict_line(v))
            elif not args.summary and not args.follow:
                for p in client.pairs(args.run):
                    try:
                        print(_verdict_line(client.latest(args.run, p)))
                    except zr.RemoteError:
                        print(f"{p}: no verdict yet")
        except zr.NoWorker as exc:
            return _err(f"no verdict store answers ({exc}); is `nabrt serve verdicts` running?", 1)
        except zr.RemoteError as exc:
            return _err(f"the verdict store says: {exc.message}", 1)
        except zr.QueryError as exc:
            return _err(str(exc), 1)
        except ExportError as exc:
            return _err(str(exc), 1)
        if args.follow:
            client.follow(args.run, lambda v: print(_verdict_line(v), flush=True), pair=args.pair)
            try:
                while True:
                    time.sleep(0.5)
            except KeyboardInterrupt:
                return 0
    return 0
