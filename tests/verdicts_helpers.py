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


def feed(core, msgs: list[m.Message]) -> None:
    """Feed a verdict store's ``StoreCore`` as the service does with whole frames (every shard held)."""
    for msg in msgs:
        if isinstance(msg, m.RunControl):
            core.on_control(msg)
        elif isinstance(msg, m.Frame):
            core.on_frame(msg)
        elif isinstance(msg, m.Verdict):
            core.on_verdict(msg, msg.to_wire())


def plan_mode() -> bool:
    """Whether PlanBatch carries ``pairs`` (version 2): the verdict store then takes its expected
    pair-steps from the shards' plan batches, not from frames."""
    import dataclasses

    return "pairs" in {f.name for f in dataclasses.fields(m.PlanBatch)}


def plan_batches(
    run: str, log: str, seq: int, tracks: tuple[int, ...] = (1, 2), pairs=PAIRS, n_shards: int = 64
) -> list[m.Message]:
    """What the replay publishes for a frame with ``tracks``, as far as the verdict store reads it: one
    PlanBatch per shard with present pairs (``pairs``, the cars' states; no plans, no history)."""
    import numpy as np

    from nabrt.common import keys
    from nabrt.common.identity import pair_steps_of_frame

    fr = frame(run, log, seq, tracks)
    by: dict[int, list[tuple[int, int]]] = {}
    for e, o in pair_steps_of_frame(tracks, pairs):
        by.setdefault(keys.ego_shard(log, e, n_shards), []).append((e, o))
    out: list[m.Message] = []
    for shard, ps in sorted(by.items()):
        cars = sorted({t for p in ps for t in p})
        out.append(
            m.PlanBatch(
                run=run,
                log=log,
                seq=seq,
                timestamp_ms=fr.timestamp_ms,
                shard=shard,
                n_shards=n_shards,
                plans=(),
                pairs=tuple(sorted(ps)),
                agents=tuple(a for a in fr.agents if a.track_id in cars),
                history_ms=0,
                hist_len=np.zeros(len(cars), np.int32),
                hist_dt_ms=np.zeros(0, np.int32),
                hist_state=np.zeros((0, 4)),
            )
        )
    return out


def put_routed(session, msg: m.Message, n_shards: int = 64, pairs=PAIRS) -> None:
    """Publish ``msg`` where the stack does: a Verdict on its pair's shard, a Frame as the shards'
    plan batches of the run's ``pairs`` (and the frame itself), a RunControl on the run's control key."""
    from nabrt.common import keys
    from nabrt.common import zenoh_runtime as zr

    if isinstance(msg, m.Verdict):
        shard = keys.pair_shard(msg.log, msg.ego, msg.other, n_shards)
        zr.put(session, keys.verdict(msg.run, shard, msg.log, msg.ego, msg.other), msg, zr.QOS_CONTROL)
    elif isinstance(msg, m.Frame):
        if plan_mode():
            ids = tuple(a.track_id for a in msg.agents)
            for b in plan_batches(msg.run, msg.log, msg.seq, ids, pairs, n_shards):
                assert isinstance(b, m.PlanBatch)
                zr.put(session, keys.batch("plan", msg.run, b.shard, b.log, b.seq), b, zr.QOS_CONTROL)
        zr.put(session, keys.frames(msg.run, msg.log), msg, zr.QOS_CONTROL)
    else:
        assert isinstance(msg, m.RunControl)
        zr.put(session, keys.control(msg.run), msg, zr.QOS_CONTROL)
