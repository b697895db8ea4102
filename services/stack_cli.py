"""``nabrt serve|up|down|replay|verdicts``: run the distributed stack and talk to it.

- ``nabrt serve <service> [--worker ID]`` runs one worker of reachability, arbiter, verdicts,
  predictor, negotiation (or ``router``: the embedded Zenoh router).
- ``nabrt up [--workers N] [--router ENDPOINT] [--state-dir DIR]`` starts the router (unless one is
  given) and N workers of every service, each its own process and log; ``nabrt down`` stops them.
- ``nabrt replay LOG.csv [--map OSM] --run ID [--speed real|max|<factor>]
  [--pairs auto|interacting|FILE] [--wait]`` publishes a log; ``--wait`` prints the summary.
- ``nabrt verdicts --run ID [--pair LOG/EGO/OTHER] [--follow] [--summary] [--export FILE.csv|.parquet]``
  queries the store; ``nabrt verdicts --list`` lists the runs it holds.

Zenoh and torch are imported inside the handlers only.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import TYPE_CHECKING

from nabrt.common.cli_args import add_config_args, add_zenoh_args, config_from_args

if TYPE_CHECKING:
    from nabrt.common.config import Config
    from nabrt.common.messages import Verdict
from nabrt.common.identity import pair_id

__all__ = ["register", "SERVE_CHOICES"]

SERVE_CHOICES = ("reachability", "arbiter", "verdicts", "predictor", "negotiation", "router")


def register(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser("serve", help="Run one service worker",
                       description="Run one worker of a service until SIGINT/SIGTERM.")
    p.add_argument("service", choices=SERVE_CHOICES, help="which service")
    p.add_argument("--worker", metavar="ID", default=None,
                   help="worker id (default <service>-<host>-<pid>); shards are spread over live ids")
    add_config_args(p)
    add_zenoh_args(p)
    p.set_defaults(func=_serve)

    p = sub.add_parser("up", help="Start the router and every service",
                       description="Start the router (unless --router is given) and N workers of every "
                                   "service, each its own process with its own log; writes DIR/processes.json.")
    p.add_argument("--workers", type=int, default=1, metavar="N", help="workers per service (default 1)")
    p.add_argument("--router", metavar="ENDPOINT", default=None,
                   help="connect to this router instead of starting one (e.g. tcp/10.0.0.5:7447)")
    p.add_argument("--state-dir", metavar="DIR", default=None,
                   help="where processes.json and the logs go (default $NABRT_HOME/stack or ~/.cache/nabrt/stack)")
    add_config_args(p)
    p.set_defaults(func=_up)

    p = sub.add_parser("down", help="Stop a stack started by nabrt up",
                       description="Stop every process listed in DIR/processes.json (SIGTERM, then SIGKILL).")
    p.add_argument("--state-dir", metavar="DIR", default=None, help="as given to nabrt up")
    add_config_args(p)
    p.set_defaults(func=_down)

    p = sub.add_parser("replay", help="Publish a log as a stream of frames",
                       description="Publish a log's frames, the ego plans and the pair list into a run.")
    p.add_argument("log", metavar="LOG.csv", help="INTERACTION-format track file")
    p.add_argument("--map", metavar="OSM", default=None, help="Lanelet2 map of the log (checked; services use their own)")
    p.add_argument("--run", required=True, metavar="ID", help="run id (key part)")
    p.add_argument("--speed", default="real", metavar="real|max|FACTOR", help="replay speed (default real)")
    p.add_argument("--pairs", default="auto", metavar="auto|interacting|FILE",
                   help="which pairs to verify (default auto: every pair that comes within pairs.range_m)")
    p.add_argument("--wait", action="store_true", help="return when every step has its verdicts; print the summary")
    add_config_args(p)
    add_zenoh_args(p)
    p.set_defaults(func=_replay)

    p = sub.add_parser("verdicts", help="Query verdicts of a run",
                       description="Query the verdict store from any process.")
    p.add_argument("--run", default=None, metavar="ID", help="the run (required unless --list)")
    p.add_argument("--list", action="store_true", help="list the runs the store holds, with counts")
    p.add_argument("--export", metavar="FILE.csv|FILE.parquet", default=None,
                   help="write the run's verdicts, one row per (log, ego, other, seq) with every monitor's "
                        "value, breach, degraded and reason (parquet needs pyarrow)")
    p.add_argument("--pair", metavar="LOG/EGO/OTHER", default=None, help="one pair's verdict history")
    p.add_argument("--follow", action="store_true", help="keep printing new verdicts until interrupted")
    p.add_argument("--summary", action="store_true", help="print the run's summary as JSON")
    add_config_args(p)
    add_zenoh_args(p)
    p.set_defaults(func=_verdicts)


def _err(msg: str, code: int = 2) -> int:
    print(f"nabrt: {msg}", file=sys.stderr)
    return code


# -- serve ------------------------------------------------------------------------------------

def _serve(args: argparse.Namespace) -> int:
    cfg = config_from_args(args)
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
    if name == "reachability":
        from nabrt.services.reachability.service import serve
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


def _up(args: argparse.Namespace) -> int:
    from nabrt.services.launcher import start_stack

    cfg = config_from_args(args)
    if args.workers < 1 or args.workers > 64:
        return _err(f"--workers must be in [1, 64], got {args.workers}")
    if args.router is not None and not args.router.startswith(("tcp/", "udp/", "quic/", "tls/", "unixsock-stream/")):
        return _err(f"--router must be a zenoh endpoint like tcp/HOST:PORT, got {args.router!r}")
    state_dir = _state_dir(args, cfg)
    listen = cfg.zenoh.listen[0] if cfg.zenoh.listen else cfg.zenoh.connect[0]
    try:
        state = start_stack(state_dir, args.workers, args.router, listen, _passthrough(args))
    except (RuntimeError, OSError) as exc:
        return _err(str(exc), 1)
    n = sum(len(v) for v in state["services"].values())
    where = args.router or f"router pid {state['router']} on {listen}"
    print(f"nabrt up: {n} workers ({args.workers} per service) connected to {where}")
    print(f"  processes: {state_dir / 'processes.json'}")
    print(f"  logs:      {state_dir / 'logs'}")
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
    print(f"nabrt down: stopped {n} workers" + (f" ({len(killed)} needed SIGKILL)" if killed else "")
          + (" and the router" if "router" in out else ""))
    return 0


# -- replay -----------------------------------------------------------------------------------

def _replay(args: argparse.Namespace) -> int:
    from nabrt.common.logs import LogError, load_log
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
    try:
        log = load_log(args.log)
    except (LogError, OSError) as exc:
        return _err(f"cannot read {args.log}: {exc}", 1)
    if args.map is not None:
        try:
            from nabrt.common.maps import load_map

            load_map(args.map)
        except Exception as exc:
            return _err(f"cannot read map {args.map}: {exc}", 1)
    try:
        pairs = load_pairs(log, args.pairs, cfg)
    except (ReplayError, OSError) as exc:
        return _err(str(exc))
    import zenoh

    from nabrt.common import zenoh_runtime as zr
    from nabrt.services.replay.service import Replayer

    try:
        session = zenoh.open(zr.zenoh_config(cfg, "client" if cfg.zenoh.mode == "router" else None, wait_s=10.0))
    except zenoh.ZError as exc:
        return _err(f"cannot reach a router at {', '.join(cfg.zenoh.connect)}: {exc}", 1)
    bar = None
    try:
        from tqdm import tqdm

        bar = tqdm(total=0, unit="frame", desc=f"replay {args.run}", file=sys.stderr, disable=None)
    except Exception:
        bar = None

    def progress(i: int, total: int, verified: int) -> None:
        if bar is not None:
            bar.total = total
            bar.n = i
            bar.set_postfix(verified=verified, refresh=False)
            bar.refresh()

    try:
        rep = Replayer(session, cfg, log, args.run, pairs, speed=speed, progress=progress)
        result = rep.run_replay(wait=args.wait)
    finally:
        if bar is not None:
            bar.close()
    summary = result.summary
    if args.wait:
        store_summary = None
        try:
            from nabrt.services.verdicts.client import VerdictClient

            with VerdictClient(cfg, session=session) as c:
                import time as _t

                # the store receives the verdicts over the same bus, possibly later (much later on a busy
                # machine): one generous deadline, not a fixed number of tries
                store_deadline = _t.monotonic() + 60.0
                while True:
                    store_summary = c.summary(args.run)
                    if store_summary.get("missing", 1) == 0 and store_summary.get("ended"):
                        break
                    if _t.monotonic() > store_deadline:
                        break
                    _t.sleep(0.1)
        except Exception as exc:
            print(f"nabrt replay: verdict store not reachable ({exc}); printing the replay's own count",
                  file=sys.stderr)
        if store_summary is not None:
            store_summary["frame_to_verdict_ms"] = summary.get("frame_to_verdict_ms", {})
            store_summary["resent_frames"] = summary.get("resent_frames", 0)
            summary = store_summary
        print(json.dumps(summary, indent=2))
        if result.missing:
            print(f"nabrt replay: {len(result.missing)} pair-steps still without verdicts, e.g. "
                  + ", ".join(f"{pair_id(lg, e, o)}@{s}" for lg, e, o, s in result.missing[:10]),
                  file=sys.stderr)
    else:
        print(f"nabrt replay: published {len(rep.frames)} frames of {rep.log_name} into run {args.run} "
              f"({len(pairs)} pairs, {summary['steps']} pair-steps)")
    try:
        session.close()
    except Exception:
        pass
    return 0 if (not args.wait or result.complete) else 1


# -- verdicts ---------------------------------------------------------------------------------

def _verdict_line(v: Verdict) -> str:
    mons = " ".join(f"{m.monitor}={'BREACH' if m.breach else 'safe'}({m.value:+.3f}"
                    f"{', degraded: ' + m.reason if m.degraded else ''})" for m in v.monitors)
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
    try:
        client = VerdictClient(cfg)
    except zr.RouterUnreachable as exc:
        return _err(str(exc), 1)
    with client:
        try:
            if args.list:
                runs = client.runs()
                for r in runs:
                    print(f"{r['run']}: {len(r['logs'])} log(s), {r.get('verdicts', 0)} verdicts"
                          f"{', ended' if r.get('ended') else ''}"
                          f"{', ' + str(r['rejected_untrusted']) + ' rejected' if r.get('rejected_untrusted') else ''}"
                          f" ({', '.join(r['logs'][:3])}{', ...' if len(r['logs']) > 3 else ''})")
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
