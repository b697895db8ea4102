"""Whether the soak's per-round memory growth follows the replay's Zenoh session, not the runs.

The 30-minute soak (``bench_fleet.py --soak``) replays the fleet once a round, each round by a new
``nabrt replay`` process, and every process carrying run traffic (the router included) grew about
19.5 MB a round although the workers' Python heaps stayed flat. This replays the same fleet
(every shipped log, its first ``--seconds``) into a one-worker-per-service stack ``--rounds`` times,
two ways, each on a fresh stack:

- ``process``: each round a new ``nabrt replay ... --wait`` process (a new client session);
- ``session``: every round through one ``FleetReplay`` on one session of this process;

and prints each process's RSS after every round and its least-squares slope (MB a round) from
round 2 on, and writes them as JSON.

    nice .venv/bin/python benchmarks/soak_sessions.py --cache-dir ~/.cache/nabrt/brt [--rounds 6]
"""

from __future__ import annotations

import argparse
import contextlib
import json
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import bench_fleet as fleet  # the stack, the dataset and the RSS probe of the soak

REPO = Path(__file__).resolve().parents[1]


def _rss(st: Any) -> dict[str, float | None]:
    return {w: (fleet.proc_rss_mb(p) or {}).get("rss_mb") for w, p in sorted(st.pids.items())}


def _slopes(rounds: list[dict[str, Any]]) -> dict[str, float]:
    """MB a round from round 2 on (least squares), per process."""
    later = rounds[2:]
    if len(later) < 2:
        return {}
    x = np.arange(len(later), dtype=float)
    out = {}
    for w in later[0]["rss_mb"]:
        y = [r["rss_mb"][w] for r in later]
        if all(v is not None for v in y):
            out[w] = round(float(np.polyfit(x, np.asarray(y, float), 1)[0]), 2)
    return out


def one_way(way: str, cache_dir: Path, seconds: float, rounds: int) -> dict[str, Any]:
    from nabrt.common import zenoh_runtime as zr
    from nabrt.common.config import load_config
    from nabrt.common.logs import load_log
    from nabrt.services.replay.logic import load_pairs
    from nabrt.services.replay.service import FleetReplay

    with tempfile.TemporaryDirectory(prefix=f"soak_sessions_{way}_") as t:
        tmp = Path(t)
        cfg_path = fleet.write_config(tmp / "c.toml", cache_dir, zr.free_endpoint(), tmp / "verdicts")
        paths = fleet.truncated_dataset(fleet.shipped(), seconds, tmp / "fleet")
        cfg = load_config(cfg_path, env={})
        out: dict[str, Any] = {"way": way, "logs": len(paths), "seconds_per_log": seconds, "rounds": []}
        with fleet.Stack(tmp, cfg_path, 1) as st:
            out["rss_start_mb"] = _rss(st)
            logs = [(lg, load_pairs(lg, "auto", cfg)) for lg in (load_log(p) for p in paths)]
            with zr.open_session(cfg) if way == "session" else contextlib.nullcontext() as session:
                for i in range(rounds):
                    t0 = time.monotonic()
                    if session is not None:
                        res = FleetReplay(session, cfg, logs, f"{way}{i}").run_fleet(
                            wait=True, wait_timeout_s=600
                        )
                        steps, complete = res.summary.get("steps"), res.complete
                    else:
                        r = st.replay(f"{way}{i}", [str(tmp / "fleet")])
                        steps, complete = r["summary"].get("steps"), r["returncode"] == 0
                    time.sleep(2.0)  # the last verdicts reach the store
                    row = {"round": i, "wall_s": round(time.monotonic() - t0, 2), "steps": steps}
                    row |= {"complete": complete, "rss_mb": _rss(st), "uptime": fleet.uptime()}
                    out["rounds"].append(row)
                    print(
                        f"{way} round {i}: {row['wall_s']} s, steps {steps}, RSS MB {row['rss_mb']}",
                        flush=True,
                    )
        out["slope_mb_per_round"] = _slopes(out["rounds"])
        print(f"{way}: MB a round from round 2 on: {out['slope_mb_per_round']}", flush=True)
        return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--cache-dir", required=True, help="the demo-profile BRT cache (built if missing)")
    ap.add_argument("--rounds", type=int, default=6, help="rounds per way (>= 4 for a slope)")
    ap.add_argument("--seconds", type=float, default=3.0, help="seconds of each shipped log per round")
    ap.add_argument("--ways", default="process,session", help="comma-separated: process, session")
    ap.add_argument("--json", default=None, help="output (default benchmarks/results/soak_sessions.json)")
    args = ap.parse_args(argv)
    doc: dict[str, Any] = {"machine": fleet.machine(), "args": vars(args), "uptime_start": fleet.uptime()}
    doc["ways"] = {
        w: one_way(w, Path(args.cache_dir).expanduser(), args.seconds, args.rounds)
        for w in args.ways.split(",")
    }
    doc["uptime_end"] = fleet.uptime()
    path = Path(args.json or REPO / "benchmarks" / "results" / "soak_sessions.json")
    path.write_text(json.dumps(doc, indent=2) + "\n")
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
