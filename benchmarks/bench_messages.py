"""Message construction and decode cost, side by side: ``common/messages.py`` of a git revision vs the tree's.

Both modules are loaded into one process (the old one from ``git show REV:common/messages.py``) and
timed in interleaved rounds on the hot message types (a Prediction and a Plan of 31 samples, a
NegotiationResult, a Verdict of three monitors, an AgentState, a Frame of 20 agents, a PlanBatch of
6 cars with 22-sample histories). The machine is shared: the figure per case is the minimum over
``--rounds`` rounds of ``--n`` calls (the least disturbed), in microseconds per message.

Usage::

    .venv/bin/python benchmarks/bench_messages.py [--base ea27278] [--out FILE.json]
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import os
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from types import ModuleType
from typing import Any

import numpy as np

REPO = Path(__file__).resolve().parents[1]


def load_old(rev: str) -> ModuleType:
    src = subprocess.run(
        ["git", "show", f"{rev}:common/messages.py"], cwd=REPO, capture_output=True, text=True, check=True
    ).stdout
    path = Path(tempfile.mkdtemp()) / "old_messages.py"
    path.write_text(src)
    spec = importlib.util.spec_from_file_location("old_messages", path)
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    sys.modules["old_messages"] = mod
    spec.loader.exec_module(mod)
    return mod


def cases(m: ModuleType) -> dict[str, Callable[[], Any]]:
    t = np.linspace(0, 3, 31)
    xy = np.stack([t, t], 1)
    v = np.full(31, 3.0)

    def mv(name: str) -> Any:
        return m.MonitorVerdict(
            monitor=name,
            value=1.0,
            breach=False,
            entries=("full",),
            degraded=False,
            reason="",
            control=(0.0, 0.1),
        )

    mvs = (mv("full"), mv("prediction"), mv("negotiation"))
    agents = tuple(
        m.AgentState(
            track_id=i, x_m=1.0, y_m=2.0, psi_rad=0.1, v_mps=5.0, length_m=4.5, width_m=1.8, agent_type="car"
        )
        for i in range(20)
    )
    out: dict[str, Callable[[], Any]] = {
        "Prediction": lambda: m.Prediction(
            run="r1",
            log="k729_004",
            track_id=5,
            seq=7,
            timestamp_ms=700,
            times_s=t,
            path_xy=xy,
            speed_mps=v,
            a_bound_mps2=(-3.0, 2.0),
            omega_bound_radps=(-0.2, 0.2),
            model_version="abc",
            margin_version="def",
            used_map=True,
            degraded="",
        ),
        "Plan": lambda: m.Plan(
            run="r1", log="k729_004", track_id=5, seq=7, timestamp_ms=700, times_s=t, path_xy=xy, speed_mps=v
        ),
        "NegotiationResult": lambda: m.NegotiationResult(
            run="r1",
            log="k729_004",
            ego=1,
            other=2,
            seq=7,
            timestamp_ms=700,
            belief_leader=0.5,
            kept=(1, 2, 3),
            kept_mass=0.9,
            entries=("a-1.00:+1.00", "b"),
            a_intervals=np.zeros((3, 2)),
            degraded="",
        ),
        "Verdict": lambda: m.Verdict(
            run="r1",
            log="k729_004",
            ego=1,
            other=2,
            seq=7,
            timestamp_ms=700,
            monitors=mvs,
            latency_ms={"total": 3.0, "lookup": 1.0},
            worker="arb-1",
        ),
        "AgentState": lambda: m.AgentState(
            track_id=3, x_m=1.0, y_m=2.0, psi_rad=0.1, v_mps=5.0, length_m=4.5, width_m=1.8, agent_type="car"
        ),
        "Frame(20 agents)": lambda: m.Frame(run="r1", log="k729_004", seq=1, timestamp_ms=100, agents=agents),
    }
    if "hist_state" in getattr(m.PlanBatch, "_kinds", {}):  # version 2 only (the tree's)
        cars = agents[:6]
        out["PlanBatch(6 cars)"] = lambda: m.PlanBatch(
            run="r1",
            log="k729_004",
            seq=7,
            timestamp_ms=700,
            shard=m._ego_shard("k729_004", 0, 1),
            n_shards=1,
            plans=(),
            pairs=tuple((a, b) for a in range(6) for b in range(6) if a != b),
            agents=cars,
            history_ms=2250,
            hist_len=np.full(6, 22, np.int32),
            hist_dt_ms=np.tile(np.arange(-2200, 0, 100, dtype=np.int32), 6),
            hist_state=np.ones((132, 4)),
        )
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--base", default="ea27278", help="git revision of the old common/messages.py")
    ap.add_argument("--rounds", type=int, default=40)
    ap.add_argument("--n", type=int, default=200)
    ap.add_argument("--out", default=None, help="JSON file")
    args = ap.parse_args()
    import nabrt.common.messages as new

    old = load_old(args.base)
    mods = {"base": old, "tree": new}
    cs = {k: cases(m) for k, m in mods.items()}
    res: dict[str, dict[str, float]] = {"base": {}, "tree": {}}
    load0 = os.getloadavg()

    def timed(f: Callable[[], Any]) -> float:
        t0 = time.perf_counter()
        for _ in range(args.n):
            f()
        return (time.perf_counter() - t0) / args.n * 1e6

    for name in cs["tree"]:
        for op in ("build", "decode"):
            best = {k: float("inf") for k in mods}
            for r in range(args.rounds):
                order = list(mods) if r % 2 else list(mods)[::-1]
                for ver in order:
                    f = cs[ver].get(name)
                    if f is None:
                        continue
                    if op == "build":
                        best[ver] = min(best[ver], timed(f))
                    else:
                        wire = f().to_wire()
                        dec = mods[ver].decode
                        best[ver] = min(best[ver], timed(lambda dec=dec, wire=wire: dec(wire)))
            for ver in mods:
                if best[ver] != float("inf"):
                    res[ver][f"{op} {name}"] = best[ver]
    print(f"us per message, min of {args.rounds} rounds of {args.n}; load {load0} -> {os.getloadavg()}")
    print(f"{'':30s} {args.base:>10s} {'tree':>10s}  ratio")
    for k, x in res["tree"].items():
        b = res["base"].get(k)
        print(
            f"{k:30s} {b if b is not None else float('nan'):10.2f} {x:10.2f}  "
            + (f"{b / x:5.2f}x" if b else "  new")
        )
    if args.out:
        doc = {"unit": "us per message", "base": args.base, "load": [load0, os.getloadavg()], **res}
        Path(args.out).write_text(json.dumps(doc, indent=1))
        print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
