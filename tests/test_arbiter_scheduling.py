"""The arbiter's scheduling without Zenoh or a BRT: plain messages, a fake clock, a recording arbiter.

Deadlines (prediction from the frame's arrival, negotiation from the prediction's, extended while a
stage is behind but progressing, none for a stage without workers), handover of lost shards and
their reclaim after the grace, takeover of gained shards, early frames, pruning, bad input; offline
pacing (no deadlines while a stage is alive, bounded lookup retries).
"""

from __future__ import annotations

import subprocess
import sys
from types import SimpleNamespace

import numpy as np
import pytest

from nabrt.common import keys
from nabrt.common.config import load_config
from nabrt.common.identity import MONITORS
from nabrt.common.messages import AgentState, Frame, MessageError, RunControl
from nabrt.services.arbiter.logic import Decision, MonitorDecision, to_verdict
from nabrt.services.arbiter.scheduling import ArbiterCore, Rejected

PRED_MS, NEGO_MS, LOOKUP_MS = 100, 200, 300


class Clock:
    def __init__(self) -> None:
        self.t = 1000.0

    def __call__(self) -> float:
        return self.t

    def advance(self, dt_s: float) -> None:
        self.t += dt_s


class Stats:
    def __init__(self) -> None:
        self.c: dict[str, float] = {}

    def incr(self, name: str, n: float = 1) -> None:
        self.c[name] = self.c.get(name, 0) + n

    def set(self, name: str, value: float) -> None:
        self.c[name] = value

    def record(self, endpoint: str, elapsed_s: float, error: str | None = None) -> None:
        if error:
            self.incr(f"{endpoint}_errors")

    def get(self, name: str, default: float = 0) -> float:
        return self.c.get(name, default)


class RecordingArbiter:
    """Decides every step safe, after one lookup call per batch; keeps the steps it saw."""

    def __init__(self) -> None:
        self.steps: list = []
        self.batches = 0

    def decide(self, steps, lookup):
        self.batches += 1
        lookup(np.zeros((len(steps), 5), np.float32), [("full",)], np.zeros(len(steps), np.int32))
        self.steps.extend(steps)
        return [
            Decision(
                s, tuple(MonitorDecision(m, 1.0, False, ("full",), False, "", (0.0, 0.0)) for m in MONITORS)
            )
            for s in steps
        ]


def _cfg(**over):
    return load_config(
        env={},
        overrides={
            "service.n_shards": 16,
            "timeouts.prediction_ms": PRED_MS,
            "timeouts.negotiation_ms": NEGO_MS,
            "timeouts.lookup_ms": LOOKUP_MS,
            "service.frame_buffer_s": 1.0,
            **over,
        },
    )


def _core(worker="w", alive=True, cfg=None):
    clock = Clock()
    out: list = []
    arb = RecordingArbiter()
    lookups: list = []
    probe = (lambda: True) if alive else (lambda: False)
    core = ArbiterCore(
        cfg or _cfg(),
        worker,
        lambda *a: lookups.append(a),
        lambda run, shard, v: out.append((shard, v)),
        Stats(),
        arbiter=arb,
        stage_alive={"predictor": probe, "negotiation": probe},
        clock=clock,
    )
    return SimpleNamespace(core=core, clock=clock, out=out, arb=arb, lookups=lookups)


def _agent(tid, x=0.0):
    return AgentState(
        track_id=tid, x_m=x, y_m=0.0, psi_rad=0.0, v_mps=5.0, length_m=4.0, width_m=2.0, agent_type="car"
    )


def _frame(seq, ids=(1, 2), t_ms=None, run="r", log="L"):
    return Frame(
        run=run,
        log=log,
        seq=seq,
        timestamp_ms=seq * 100 if t_ms is None else t_ms,
        agents=tuple(_agent(t, 10.0 * t) for t in ids),
    )


def _start(pairs=((1, 2),), run="r", log="L"):
    return RunControl(run=run, log=log, kind="start", pairs=tuple(pairs), n_frames=0, last_seq=-1)


def _pred(track, seq, run="r", log="L"):
    return SimpleNamespace(run=run, log=log, track_id=track, seq=seq)


def _nego(ego, other, seq, run="r", log="L"):
    return SimpleNamespace(run=run, log=log, ego=ego, other=other, seq=seq)


def _decided(h):
    return [(v.ego, v.other, v.seq) for _, v in h.out]


def test_scheduling_imports_without_zenoh():
    code = (
        "import sys, nabrt.services.arbiter.scheduling; "
        "bad = [m for m in sys.modules if m.split('.')[0] == 'zenoh' or "
        "m.startswith('nabrt.common.zenoh_runtime')]; assert not bad, bad"
    )
    subprocess.run([sys.executable, "-c", code], check=True, timeout=120)


def test_a_step_with_both_inputs_is_decided_at_once_and_published_on_its_shard():
    h = _core()
    h.core.on_control(_start())
    h.core.on_frame(_frame(0))
    h.core.on_prediction(_pred(2, 0))
    h.core.on_negotiation(_nego(1, 2, 0))
    assert h.core.step_once() == 1
    ((shard, v),) = h.out
    assert shard == keys.pair_shard("L", 1, 2, 16) and (v.ego, v.other, v.seq) == (1, 2, 0)
    step = h.arb.steps[0]
    assert step.prediction is not None and step.negotiation is not None
    assert step.ego_state == (10.0, 0.0, 0.0, 5.0) and step.other_state == (20.0, 0.0, 0.0, 5.0)
    assert v.latency_ms["total"] == 0.0 and len(h.lookups) == 1
    assert h.core.step_once() == 0 and not h.core.pending


def test_a_missing_prediction_is_waited_for_until_its_deadline():
    h = _core()
    h.core.on_control(_start())
    h.core.on_frame(_frame(0))
    assert h.core.step_once() == 0
    h.clock.advance(PRED_MS / 1000 - 0.001)
    assert h.core.step_once() == 0
    h.clock.advance(0.002)
    assert h.core.step_once() == 1
    step = h.arb.steps[0]
    assert step.prediction is None and step.negotiation is None
    assert step.prediction_note == f"not received within {PRED_MS} ms"
    assert h.out[0][1].latency_ms["total"] == pytest.approx(PRED_MS + 1.0)


def test_the_negotiation_deadline_runs_from_the_predictions_arrival():
    h = _core()
    h.core.on_control(_start())
    h.core.on_frame(_frame(0))
    h.clock.advance(0.08)
    h.core.on_prediction(_pred(2, 0))
    h.clock.advance(NEGO_MS / 1000 - 0.001)  # past the prediction deadline, not the negotiation's
    assert h.core.step_once() == 0
    h.clock.advance(0.002)
    assert h.core.step_once() == 1
    step = h.arb.steps[0]
    assert step.prediction is not None and step.negotiation is None
    assert step.negotiation_note == f"not received within {NEGO_MS} ms"
    lat = h.out[0][1].latency_ms
    assert lat["prediction"] == pytest.approx(80.0) and "negotiation" not in lat


def test_a_stage_without_live_workers_is_not_waited_for():
    h = _core(alive=False)
    h.core.on_control(_start())
    h.core.on_frame(_frame(0))
    assert h.core.step_once() == 1
    step = h.arb.steps[0]
    assert step.prediction_note == "predictor not running"
    assert step.negotiation_note == "negotiation not running"


def test_a_stage_behind_but_progressing_extends_the_deadline():
    h = _core()
    h.core.on_control(_start())
    h.core.on_frame(_frame(0))
    h.core.on_frame(_frame(1))
    h.clock.advance(0.09)
    h.core.on_prediction(_pred(2, 0))  # the predictor is at seq 0: seq 1 waits until 0.09 + 0.1
    h.clock.advance(0.06)  # 0.15: seq 1's own deadline (0.1) has passed
    assert h.core.step_once() == 0
    h.clock.advance(0.05)  # 0.20
    assert h.core.step_once() == 1 and _decided(h) == [(1, 2, 1)]
    h.core.on_negotiation(_nego(1, 2, 0))
    assert h.core.step_once() == 1 and _decided(h)[-1] == (1, 2, 0)


def test_someone_elses_verdict_ends_a_pending_step():
    h = _core()
    h.core.on_control(_start())
    h.core.on_frame(_frame(0))
    h.core.on_verdict(_verdict(_steps_of(h, 0)[0], "w2"))
    assert not h.core.pending
    h.clock.advance(10.0)
    assert h.core.step_once() == 0 and not h.out


def _steps_of(h, seq):
    from nabrt.services.arbiter.logic import step_inputs

    rs = h.core.runs["r"]
    frame = rs.frames["L"][seq]
    return step_inputs(frame, rs.present("L", {a.track_id for a in frame.agents}), {}, {})


def _verdict(step, worker):
    """Another worker's verdict on ``step`` (as it comes off the wire)."""
    return to_verdict(RecordingArbiter().decide([step], lambda *a: None)[0], "r", {}, worker)


def _many_pairs():
    ids = tuple(range(1, 7))
    return ids, [(a, b) for a in ids for b in ids if a != b]


def test_lost_shards_are_watched_and_reclaimed_after_the_grace():
    ids, pairs = _many_pairs()
    h = _core("wa")
    h.core.on_control(_start(pairs))
    h.core.on_frame(_frame(0, ids))
    assert len(h.core.pending) == len(pairs)  # alone: wa owns every shard
    h.core.on_workers(frozenset({"wa", "wb"}))  # wb joins: its shards leave wa while pending
    watched = set(h.core.handed_over)
    assert watched and len(h.core.pending) == len(pairs) - len(watched)
    assert h.core.stats.get("pending_handed_over") == len(watched)
    # wb decides one of them: that one's watch ends
    first = sorted(watched)[0]
    step = next(s for s in _steps_of(h, 0) if (s.log, s.ego, s.other, s.seq) == first[1:])
    h.core.on_verdict(_verdict(step, "wb"))
    assert first not in h.core.handed_over
    h.clock.advance(PRED_MS / 1000 + 0.01)
    assert h.core.step_once() == len(pairs) - len(watched)  # wa's own steps, at their deadline
    assert h.core.step_once() == 0  # the watched ones wait for the grace
    h.clock.advance(h.core.handover_s)
    assert h.core.step_once() == len(watched) - 1
    assert h.core.stats.get("handover_reclaimed") == len(watched) - 1 and not h.core.handed_over
    assert sorted(_decided(h)) == sorted((e, o, 0) for e, o in pairs if ("r", "L", e, o, 0) != first)
    assert h.core.handover_s == pytest.approx((PRED_MS + NEGO_MS + LOOKUP_MS) / 1000)


def test_gained_shards_recompute_the_buffered_unverified_steps():
    ids, pairs = _many_pairs()
    h = _core("wa")
    h.core.on_workers(frozenset({"wa", "wb"}))
    h.core.on_control(_start(pairs))
    for seq in range(3):
        h.core.on_frame(_frame(seq, ids))
    mine = len(h.core.pending)
    assert 0 < mine < 3 * len(pairs)
    h.core.on_workers(frozenset({"wa"}))  # wb is gone: its shards come to wa
    assert h.core.stats.get("takeover_steps") == 3 * len(pairs) - mine
    h.clock.advance(PRED_MS / 1000 + 0.01)
    while h.core.step_once():
        pass
    assert sorted(_decided(h)) == sorted((e, o, s) for s in range(3) for e, o in pairs)


def test_frames_before_the_pair_list_wait_for_it():
    h = _core(alive=False)
    h.core.on_frame(_frame(0))
    assert not h.core.pending and h.core.stats.get("frames_before_pairs") == 1
    h.core.on_control(_start())
    assert h.core.step_once() == 1 and _decided(h) == [(1, 2, 0)]


def test_bad_input_is_rejected_and_counted():
    h = _core()
    h.core.on_control(_start())
    h.core.on_frame(_frame(0, t_ms=1000))
    with pytest.raises(Rejected) as err:
        h.core.on_frame(_frame(1, t_ms=900))
    assert isinstance(err.value, MessageError) and "time goes backwards" in str(err.value)
    assert h.core.stats.get("frames_time_backwards") == 1
    with pytest.raises(Rejected):
        h.core.on_prediction(_pred(1, 0))  # track 1 is no pair's other car
    with pytest.raises(Rejected):
        h.core.on_negotiation(_nego(2, 1, 0))  # (2, 1) is not a pair of the run
    assert h.core.stats.get("predictions_unknown_track") == 1
    assert h.core.stats.get("negotiations_unknown_pair") == 1
    assert len(h.core.pending) == 1  # the good step is untouched


def test_pruning_keeps_unverified_frames_and_drops_old_verified_ones():
    n = 600
    # wa owns nothing of this pair (wb does): its steps stay unverified until wb's verdicts come
    pair = (1, 2)
    shard = keys.pair_shard("L", *pair, 16)
    workers = frozenset({"wa", "wb"})
    owner = keys.owner(shard, workers, 16)
    me = ({"wa", "wb"} - {owner}).pop()
    h = _core(me, alive=False)
    h.core.on_workers(workers)
    h.core.on_control(_start([pair]))
    for seq in range(n):
        h.core.on_frame(_frame(seq))
    rs = h.core.runs["r"]
    assert len(rs.frames["L"]) == n  # nothing verified: every frame is kept
    for seq in range(n):
        step = _steps_of(h, seq)[0]
        h.core.on_verdict(_verdict(step, owner))
    h.core.on_frame(_frame(n))
    frames = rs.frames["L"]
    assert len(frames) == 512 and next(iter(frames)) == n + 1 - 512
    assert all(k[3] >= n + 1 - 512 for k in rs.verified)
    # a resend of a pruned frame whose time does not fit the sequence is stale
    with pytest.raises(Rejected):
        h.core.on_frame(_frame(3, t_ms=(n + 1) * 100))
    assert h.core.stats.get("frames_stale") == 1
    assert not h.out  # wa never owned the pair


# -- offline pacing (RunControl.pacing = "offline": a replay at --speed max) ---------------------


def _offline_start(pairs=((1, 2),), run="r", log="L"):
    return RunControl(
        run=run, log=log, kind="start", pairs=tuple(pairs), n_frames=0, last_seq=-1, pacing="offline"
    )


def test_offline_pacing_waits_for_a_live_stage_past_every_deadline():
    h = _core()
    h.core.on_control(_offline_start())
    h.core.on_frame(_frame(0))
    h.clock.advance(100 * (PRED_MS + NEGO_MS) / 1000)  # far past both deadlines and the handover grace
    assert h.core.step_once() == 0 and h.core.pending
    h.core.on_prediction(_pred(2, 0))
    h.clock.advance(100 * NEGO_MS / 1000)
    assert h.core.step_once() == 0
    h.core.on_negotiation(_nego(1, 2, 0))
    assert h.core.step_once() == 1
    step = h.arb.steps[0]
    assert step.prediction is not None and step.negotiation is not None
    # a realtime log beside it still times out
    h.core.on_control(_start(log="RT"))
    h.core.on_frame(_frame(0, log="RT"))
    h.clock.advance(PRED_MS / 1000 + 0.001)
    assert h.core.step_once() == 1 and h.arb.steps[-1].prediction is None


def test_offline_pacing_still_degrades_at_once_when_a_stage_has_no_live_worker():
    h = _core(alive=False)
    h.core.on_control(_offline_start())
    h.core.on_frame(_frame(0))
    assert h.core.step_once() == 1
    assert h.arb.steps[0].prediction_note == "predictor not running"


def test_offline_pacing_applies_to_steps_already_pending_when_the_marker_comes():
    h = _core()
    h.core.on_control(_start())
    h.core.on_frame(_frame(0))
    h.core.on_control(_offline_start())  # e.g. a late-joining arbiter asked for the marker
    h.clock.advance(10 * PRED_MS / 1000)
    assert h.core.step_once() == 0


class FlakyLookup:
    """Fails the first ``n`` calls (as a timed-out query would), then answers."""

    def __init__(self, n: int) -> None:
        self.n = n
        self.calls = 0

    def __call__(self, states, entry_sets, set_index):
        self.calls += 1
        if self.calls <= self.n:
            raise TimeoutError("query timed out")
        return None


class FailSafeArbiter(RecordingArbiter):
    """Like ``logic.Arbiter``: a lookup that raises makes every monitor of the batch a breach."""

    def decide(self, steps, lookup):
        try:
            return super().decide(steps, lookup)
        except TimeoutError:
            self.steps.extend(steps)
            return [
                Decision(
                    s,
                    tuple(
                        MonitorDecision(m, -1e9, True, ("full",), True, "lookup failed", (0.0, 0.0))
                        for m in MONITORS
                    ),
                )
                for s in steps
            ]


def _flaky_core(fails: int):
    h = _core()
    h.core.lookup = FlakyLookup(fails)
    h.core.arbiter = FailSafeArbiter()
    return h


def test_offline_pacing_retries_a_failed_lookup_instead_of_failing_safe():
    from nabrt.services.arbiter.scheduling import OFFLINE_LOOKUP_RETRY_S

    h = _flaky_core(2)
    h.core.on_control(_offline_start())
    h.core.on_frame(_frame(0))
    h.core.on_prediction(_pred(2, 0))
    h.core.on_negotiation(_nego(1, 2, 0))
    assert h.core.step_once() == 1 and not h.out  # decided, but the lookup failed: not published
    assert h.core.stats.get("offline_lookup_retries") == 1
    assert h.core.step_once() == 0  # not before the retry time
    h.clock.advance(OFFLINE_LOOKUP_RETRY_S)
    assert h.core.step_once() == 1 and not h.out
    h.clock.advance(OFFLINE_LOOKUP_RETRY_S)
    assert h.core.step_once() == 1 and len(h.out) == 1 and not h.core.pending
    assert h.core.lookup.calls == 3 and not h.out[0][1].monitors[0].breach


def test_offline_pacing_fails_safe_after_the_last_lookup_try():
    from nabrt.services.arbiter.scheduling import OFFLINE_LOOKUP_RETRY_S, OFFLINE_LOOKUP_TRIES

    h = _flaky_core(10**6)
    h.core.on_control(_offline_start())
    h.core.on_frame(_frame(0))
    h.core.on_prediction(_pred(2, 0))
    h.core.on_negotiation(_nego(1, 2, 0))
    for _ in range(OFFLINE_LOOKUP_TRIES):
        h.core.step_once()
        h.clock.advance(OFFLINE_LOOKUP_RETRY_S)
    assert len(h.out) == 1 and h.core.lookup.calls == OFFLINE_LOOKUP_TRIES and not h.core.pending
    assert all(m.breach and m.degraded for m in h.out[0][1].monitors)


def test_realtime_pacing_does_not_retry_a_failed_lookup():
    h = _flaky_core(1)
    h.core.on_control(_start())
    h.core.on_frame(_frame(0))
    h.core.on_prediction(_pred(2, 0))
    h.core.on_negotiation(_nego(1, 2, 0))
    assert h.core.step_once() == 1 and len(h.out) == 1 and h.out[0][1].monitors[0].breach


def _plan_batches(seq, pairs, n_shards=16, t_ms=None, run="r", log="L"):
    """The replay's plan batches of one frame (no history, no plans: the arbiter reads neither)."""
    from nabrt.common.messages import PlanBatch

    by: dict[int, list] = {}
    for e, o in pairs:
        by.setdefault(keys.ego_shard(log, e, n_shards), []).append((e, o))
    out = []
    for sh, ps in sorted(by.items()):
        cars = sorted({t for p in ps for t in p})
        out.append(
            PlanBatch(
                run=run,
                log=log,
                seq=seq,
                timestamp_ms=seq * 100 if t_ms is None else t_ms,
                shard=sh,
                n_shards=n_shards,
                plans=(),
                pairs=tuple(sorted(ps)),
                agents=tuple(_agent(t, 10.0 * t) for t in cars),
                history_ms=0,
                hist_len=np.zeros(len(cars), np.int32),
                hist_dt_ms=np.zeros(0, np.int32),
                hist_state=np.zeros((0, 4)),
            )
        )
    return out


def test_plan_batches_make_the_steps_of_their_shards_and_merge_into_one_frame():
    """Fed plan batches instead of frames (what the service receives): each batch's pairs become
    steps, the batches of one frame merge into one kept frame, a resent batch recomputes its steps,
    and a batch before the start marker waits for it."""
    ids, pairs = _many_pairs()
    h = _core("wa", alive=False)  # no live stage: steps are decided at once (fail-safe)
    bs = _plan_batches(0, pairs)
    assert len(bs) > 1
    h.core.on_plan_batch(bs[0])
    assert not h.core.pending and h.core.stats.get("frames_before_pairs") == 1
    h.core.on_control(_start(pairs))  # the early batch is taken now
    for b in bs[1:]:
        h.core.on_plan_batch(b)
    while h.core.step_once():
        pass
    assert sorted(_decided(h)) == sorted((e, o, 0) for e, o in pairs)
    rs = h.core.runs["r"]
    kept = rs.frame("L", 0)
    assert sorted(a.track_id for a in kept.agents) == sorted(ids)  # one frame of every batch's cars
    assert rs.unverified[("L", 0)] == 0
    # each step's states come from its batch
    assert all(s.ego_state[0] == 10.0 * s.ego for s in h.arb.steps)
    # a resent batch: its steps are recomputed, the other shards' are not
    h.out.clear()
    h.core.on_plan_batch(bs[1])
    while h.core.step_once():
        pass
    assert sorted(_decided(h)) == sorted((e, o, 0) for e, o in bs[1].pairs)
    assert h.core.stats.get("repeated_batches") == 1
    # time going backwards is refused and counted
    with pytest.raises(Rejected, match="time goes backwards"):
        h.core.on_plan_batch(_plan_batches(5, pairs, t_ms=-100)[0])


def test_a_gained_shard_makes_no_steps_from_the_other_shards_batches():
    """With plan batches, a worker holds only its shards' pairs: a takeover recomputes nothing from
    them (the replay resends the steps that got no verdict), and never invents steps of a gained
    shard from cars another shard's batch carried."""
    ids, pairs = _many_pairs()
    h = _core("wa")
    h.core.on_workers(frozenset({"wa", "wb"}))
    h.core.on_control(_start(pairs))
    for b in _plan_batches(0, pairs):
        if b.shard in h.core.owned:
            h.core.on_plan_batch(b)
    mine = len(h.core.pending)
    assert 0 < mine < len(pairs)
    h.core.on_workers(frozenset({"wa"}))
    assert len(h.core.pending) == mine and not h.core.stats.get("takeover_steps")


def test_pruning_one_log_drops_exactly_its_old_inputs_and_marks():
    """``RunState.drop_upto`` (the prune's index by seq) removes what the full scan did: the log's
    predictions, negotiation results and verified marks at seqs <= the cut, every one of them
    (late arrivals for old seqs included, at the next prune), and nothing of another log."""
    from nabrt.services.arbiter.scheduling import RunState

    rs = RunState()
    for log in ("A", "B"):
        for seq in (5, 1, 3, 2, 4, 9):  # out of order on purpose
            rs.add_pred(SimpleNamespace(log=log, track_id=7, seq=seq))
            rs.add_nego(SimpleNamespace(log=log, ego=1, other=7, seq=seq))
            rs.add_verified((log, 1, 7, seq))
    rs.add_verified(("A", 1, 7, 3))  # marked twice (a resend): still dropped
    rs.drop_upto("A", 4)

    def scan(keys_, pos):
        return sorted(k for k in keys_ if not (k[0] == "A" and k[pos] <= 4))

    full = [(log, 1, 7, s) for log in ("A", "B") for s in (1, 2, 3, 4, 5, 9)]
    assert sorted(rs.verified) == scan(full, 3)
    assert sorted(rs.negos) == scan(full, 3)
    assert sorted(rs.preds) == scan([(log, 7, s) for log in ("A", "B") for s in (1, 2, 3, 4, 5, 9)], 2)
    rs.add_pred(SimpleNamespace(log="A", track_id=8, seq=2))  # late, for a pruned seq
    rs.drop_upto("A", 5)
    assert sorted(k for k in rs.preds if k[0] == "A") == [("A", 7, 9)]
    assert len([k for k in rs.preds if k[0] == "B"]) == 6
