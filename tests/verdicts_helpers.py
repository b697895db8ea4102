"""Real messages of a small run for the verdict store tests (no Zenoh): markers, frames, verdicts."""

from __future__ import annotations

from nabrt.common import messages as m
from nabrt.common.identity import MONITORS

PAIRS = ((1, 2), (2, 1))


def control(run: str, log: str, kind: str = "start", n_frames: int = 0) -> m.RunControl:
    return m.RunControl(
        run=run,
        log=log,
        kind=kind,
        pairs=PAIRS,
        n_frames=n_frames,
        last_seq=n_frames - 1 if kind == "end" else -1,
    )


def frame(run: str, log: str, seq: int, tracks: tuple[int, ...] = (1, 2)) -> m.Frame:
    agents = tuple(
        m.AgentState(
            track_id=t,
            x_m=float(t),
            y_m=0.0,
            psi_rad=0.0,
            v_mps=5.0,
            length_m=4.5,
            width_m=1.8,
            agent_type="car",
        )
        for t in tracks
    )
    return m.Frame(run=run, log=log, seq=seq, timestamp_ms=100 * seq, agents=agents)


def verdict(
    run: str,
    log: str,
    ego: int,
    other: int,
    seq: int,
    *,
    breach: bool = False,
    worker: str = "arbiter-0",
    value: float = 1.0,
    total_ms: float = 2.0,
) -> m.Verdict:
    mons = tuple(
        m.MonitorVerdict(
            monitor=name,
            value=-value if breach else value,
            breach=breach,
            entries=("full",),
            degraded=name == "prediction",
            reason="no prediction" if name == "prediction" else "",
            control=(0.0, 0.0),
        )
        for name in MONITORS
    )
    return m.Verdict(
        run=run,
        log=log,
        ego=ego,
        other=other,
        seq=seq,
        timestamp_ms=100 * seq,
        monitors=mons,
        latency_ms={"total": total_ms},
        worker=worker,
    )


def run_messages(run: str, log: str, n_frames: int = 5, breach_every: int = 2) -> list[m.Message]:
    """Start marker, n frames with both tracks, both pairs' verdicts, end marker (in that order)."""
    out: list[m.Message] = [control(run, log)]
    for s in range(n_frames):
        out.append(frame(run, log, s))
        for e, o in PAIRS:
            out.append(verdict(run, log, e, o, s, breach=(s % breach_every == 0)))
    out.append(control(run, log, "end", n_frames))
    return out
