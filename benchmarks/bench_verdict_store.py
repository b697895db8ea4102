"""Verdicts per second the verdict store's core takes in (no Zenoh): in memory (the store before the
database), with the SQLite file committed once per verdict, and batched as the service does
(``verdicts.commit_ms``). Same messages for all three; decoding is not counted (the service decodes
before storing in every case).

    .venv/bin/python benchmarks/bench_verdict_store.py [--verdicts 40000] [--commit-ms 200]
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))

from verdicts_helpers import PAIRS, control, frame, verdict

from nabrt.common import messages as m
from nabrt.services.verdicts.db import VerdictDB
from nabrt.services.verdicts.service import StoreCore


def messages(n_verdicts: int) -> list[m.Message]:
    out: list[m.Message] = [control("b", "L")]
    for s in range(n_verdicts // len(PAIRS)):
        out.append(frame("b", "L", s))
        out.extend(verdict("b", "L", e, o, s, breach=s % 7 == 0) for e, o in PAIRS)
    return out


def run(
    core: StoreCore, msgs: list[m.Message], wires: dict[int, bytes], commit: str, commit_ms: float
) -> float:
    t0 = time.perf_counter()
    for i, msg in enumerate(msgs):
        if isinstance(msg, m.Verdict):
            core.on_verdict(msg, wires[i])
        elif isinstance(msg, m.Frame):
            core.on_frame(msg)
        else:
            core.on_control(msg)
        if commit == "each":
            core.flush()
        elif commit == "batched":
            core.flush_if_due(commit_ms)
    core.flush()
    return time.perf_counter() - t0


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--verdicts", type=int, default=40_000)
    ap.add_argument("--commit-ms", type=float, default=200.0)
    args = ap.parse_args()
    msgs = messages(args.verdicts)
    wires = {i: msg.to_wire() for i, msg in enumerate(msgs) if isinstance(msg, m.Verdict)}
    n = len(wires)
    out = {}
    for name, commit in (("memory", "none"), ("sqlite_commit_each", "each"), ("sqlite_batched", "batched")):
        with tempfile.TemporaryDirectory() as tmp:
            core = StoreCore(db=None if name == "memory" else VerdictDB(tmp))
            wall = run(core, msgs, wires, commit, args.commit_ms)
            size = sum(p.stat().st_size for p in Path(tmp).iterdir())
            core.close()
        out[name] = {
            "verdicts": n,
            "wall_s": round(wall, 3),
            "verdicts_per_s": round(n / wall),
            "bytes_on_disk": size,
        }
        print(f"{name:20s} {n / wall:10.0f} verdicts/s  ({wall:.2f} s, {size / 1e6:.1f} MB on disk)")
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
