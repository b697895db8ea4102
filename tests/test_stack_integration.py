"""The distributed stack as real processes on loopback: nothing lost, takeover, router restart,
bad input, fail-safe fallbacks, and the same verdicts as the in-process pipeline."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time

import msgpack
import numpy as np
import pytest
from wait_helpers import wait_until

from services_helpers import (
    LOG_001,
    LOG_007,
    REPO,
    STAGES_AVAILABLE,
    Stack,
    client_session,
    free_endpoint,
    load_cfg,
    replay_inprocess,
    start_stack,
    stats_of,
    wait_workers,
)

# slow: a stack of a dozen processes and replays of real logs (each test 3-15 s, the stack ~10 s to start).
# The per-test limit (pyproject: 600 s) is a hang guard; the waits below poll with their own deadlines.
pytestmark = [pytest.mark.integration, pytest.mark.slow]

#: deadline of a wait for processes to start (fresh interpreters: long on a loaded machine); a wait
#: ends at once, with the process's log, when the process exits
START_S = 300

N_PRED = 2 if STAGES_AVAILABLE["predictor"] else 0
N_NEGO = 1 if STAGES_AVAILABLE["negotiation"] else 0
WORKERS = {"reachability": 2, "arbiter": 2, "verdicts": 1, "predictor": N_PRED, "negotiation": N_NEGO}


def expected_steps(cfg, log_path, pairs="auto") -> int:
    from nabrt.common.identity import pair_steps_of_frame
    from nabrt.common.logs import load_log
    from nabrt.services.replay.logic import frames_of, load_pairs

    log = load_log(log_path)
    pl = load_pairs(log, pairs, cfg)
    return sum(len(pair_steps_of_frame([a.track_id for a in f.agents], pl)) for f in frames_of(log, "x"))


@pytest.fixture(scope="module")
def stack(tmp_path_factory, services_brt):
    tmp = tmp_path_factory.mktemp("stack")
    st = Stack(tmp, services_brt)
    try:
        cfg_path, cfg, session, ep = start_stack(st, WORKERS, START_S)
    except BaseException:
        st.close()
        raise
    try:
        yield st, cfg, cfg_path, session, ep
    finally:
        try:
            session.close()
        finally:
            st.close()


def respawn(st, session, svc, worker, cfg_path):
    st.worker(svc, worker, cfg_path)
    wait_workers(session, {svc: {worker}}, START_S, st)


def wait_gone(session, service: str, workers: list[str]) -> None:
    """Until none of ``workers`` shows a liveliness token (the arbiter then treats the stage as absent).

    A fresh tracker's view once kept a stopped worker for good (CI); the tracker's reconciliation
    with the router's token table sets that right within two of its periods."""
    from nabrt.common.zenoh_runtime import LivenessTracker, live_workers

    tracker = LivenessTracker(session, service)
    try:
        ok = tracker.wait_for(lambda ws: not set(workers) & ws, 120)
        assert ok, (sorted(tracker.workers()), live_workers(session, service))
    finally:
        tracker.close()


def check_complete(summary, steps):
    assert summary["steps"] == steps, summary
    assert summary["missing"] == 0, summary
    for m in ("full", "prediction", "negotiation"):
        assert summary["monitors"][m]["verdicts"] == steps, (m, summary)


@pytest.fixture(scope="module")
def cli_run(stack):
    """LOG_007 replayed into run "cli1" by ``nabrt replay --wait`` (once for the tests that read it)."""
    st, cfg, cfg_path, session, ep = stack
    return subprocess.run(
        [
            sys.executable,
            "-m",
            "nabrt",
            "replay",
            str(LOG_007),
            "--run",
            "cli1",
            "--speed",
            "max",
            "--pairs",
            "auto",
            "--wait",
            "--config",
            str(cfg_path),
        ],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=600,
    )


def test_replay_cli_nothing_lost_and_query_from_another_process(stack, cli_run):
    st, cfg, cfg_path, session, ep = stack
    steps = expected_steps(cfg, LOG_007)
    assert steps > 50
    out = cli_run
    assert out.returncode == 0, out.stderr[-3000:]
    summary = json.loads(out.stdout[out.stdout.index("{") :])
    check_complete(summary, steps)
    assert summary["pairs"] > 0 and summary["ended"]
    # a second process asks the store
    out = subprocess.run(
        [sys.executable, "-m", "nabrt", "verdicts", "--run", "cli1", "--summary", "--config", str(cfg_path)],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert out.returncode == 0, out.stderr
    s2 = json.loads(out.stdout)
    check_complete(s2, steps)
    from nabrt.services.verdicts.client import VerdictClient

    with VerdictClient(cfg, session=session) as c:
        pair = c.pairs("cli1")[0]
        hist = c.history("cli1", pair)
        assert hist and [v.seq for v in hist] == sorted(v.seq for v in hist)
        assert c.latest("cli1", pair).seq == hist[-1].seq
    out = subprocess.run(
        [
            sys.executable,
            "-m",
            "nabrt",
            "verdicts",
            "--run",
            "cli1",
            "--pair",
            pair,
            "--config",
            str(cfg_path),
        ],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert out.returncode == 0 and len(out.stdout.strip().splitlines()) == len(hist)
    out = subprocess.run(
        [
            sys.executable,
            "-m",
            "nabrt",
            "verdicts",
            "--run",
            "nosuchrun",
            "--summary",
            "--config",
            str(cfg_path),
        ],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert out.returncode == 1 and "not known" in out.stderr


def test_inprocess_pipeline_gives_the_same_verdicts(stack, cli_run):
    """One logic, two shells: run_inprocess on the same log equals what the services published."""
    st, cfg, cfg_path, session, ep = stack
    assert cli_run.returncode == 0, cli_run.stderr[-3000:]
    from nabrt.brt_cache.cache import ensure_cache
    from nabrt.brt_cache.lookup import BRTSet
    from nabrt.common.logs import load_log
    from nabrt.services.pipeline import run_inprocess
    from nabrt.services.verdicts.client import VerdictClient

    pred = None
    if STAGES_AVAILABLE["predictor"]:
        from nabrt.services.predictor.logic import PredictionStage

        pred = PredictionStage.from_config(cfg)
    nego = None
    if STAGES_AVAILABLE["negotiation"]:
        from nabrt.services.negotiation.logic import NegotiationStage

        nego = NegotiationStage.from_config(cfg)
    log = load_log(LOG_007)
    res = run_inprocess(
        log,
        "auto",
        cfg,
        run="inproc",
        predictor=pred,
        negotiator=nego,
        brt=BRTSet.open(ensure_cache(cfg, progress=False)),
    )
    with VerdictClient(cfg, session=session) as c:
        dist = {}
        for p in c.pairs("cli1"):
            for v in c.history("cli1", p):
                dist[(v.ego, v.other, v.seq)] = v
    assert len(dist) == len(res.verdicts)
    if os.environ.get("NABRT_DEBUG_EQ"):
        for v in res.verdicts:
            d = dist[(v.ego, v.other, v.seq)]
            for a, b in zip(v.monitors, d.monitors):
                if a.reason != b.reason or a.breach != b.breach:
                    print(
                        "MISMATCH",
                        v.ego,
                        v.other,
                        v.seq,
                        a.monitor,
                        "|",
                        a.reason,
                        "|",
                        b.reason,
                        "|",
                        d.worker,
                    )
    # A negotiation result the distributed negotiation service did not deliver in time makes that
    # monitor fall back (fail-safe); such steps are compared on the other two monitors only, and
    # must stay rare.
    late = [k for k, d in dist.items() if "no negotiation result" in d.monitor("negotiation").reason]
    if nego is not None:
        assert len(late) <= 0.05 * len(dist), late
    for v in res.verdicts:
        d = dist[(v.ego, v.other, v.seq)]
        for a, b in zip(v.monitors, d.monitors):
            if a.monitor == "negotiation" and nego is not None and (v.ego, v.other, v.seq) in late:
                continue
            assert (a.monitor, a.breach, a.entries) == (b.monitor, b.breach, b.entries), (v.seq, a, b)
            assert a.degraded == b.degraded
            assert a.value == pytest.approx(b.value, abs=1e-4)
            # the reasons agree up to the wording of "why the stage is missing"
            assert a.reason.split(" (")[0] == b.reason.split(" (")[0]


def test_worker_killed_mid_replay_loses_nothing(stack):
    st, cfg, cfg_path, session, ep = stack
    steps = expected_steps(cfg, LOG_007)
    progress = {"i": 0}
    killed = threading.Event()
    victims = ["arbiter-1", "reachability-1"] + (["predictor-1"] if N_PRED > 1 else [])

    def on_progress(i, total, verified):
        progress["i"] = i
        if not killed.is_set() and verified > 10:
            killed.set()
            for v in victims:
                st.kill(v, signal.SIGKILL)

    res = replay_inprocess(session, cfg, LOG_007, "kill1", speed=4.0, progress=on_progress)
    assert killed.is_set(), "the replay finished before any worker was killed"
    assert res.complete, res.missing[:10]
    check_complete(res.summary, steps)
    arb = stats_of(session, "arbiter")
    assert arb["arbiter-0"]["counters"]["owned_shards"] == cfg.service.n_shards  # it took every shard
    for v in victims:
        respawn(st, session, v.rsplit("-", 1)[0], v, cfg_path)


def test_router_killed_and_restarted_mid_replay(stack):
    st, cfg, cfg_path, session, ep = stack
    steps = expected_steps(cfg, LOG_007)
    done = threading.Event()

    def on_progress(i, total, verified):
        if not done.is_set() and verified > 10:
            done.set()
            st.kill("router", signal.SIGKILL)
            time.sleep(1.0)  # the scenario itself: an outage of the router, then a restart on its port
            st.router("router", cfg_path, ep)

    res = replay_inprocess(session, cfg, LOG_007, "router1", speed=4.0, progress=on_progress, stall_s=4.0)
    assert done.is_set()
    assert res.complete, res.missing[:10]
    check_complete(res.summary, steps)
    st.check_running()


def test_bad_input_is_rejected_counted_and_harmless(stack):
    st, cfg, cfg_path, session, ep = stack
    from nabrt.common import keys
    from nabrt.common import zenoh_runtime as zr
    from nabrt.common.messages import (
        AgentState,
        Frame,
        LookupRequest,
        MessageError,
        NegotiationResult,
        RunControl,
    )

    rng = np.random.default_rng(7)
    before = {s: sum(w["errors"] for w in stats_of(session, s).values()) for s in ("arbiter", "verdicts")}
    garbage = [
        b"",
        b"\xc1",
        rng.bytes(64),
        msgpack.packb({"t": "Frame", "v": 1, "run": "x"}),
        msgpack.packb({"t": "Frame", "v": 99}),
        msgpack.packb([1, 2, 3]),
    ]
    for g in garbage:
        for key in (
            "nabrt/bad1/frames/L",
            "nabrt/bad1/control",
            "nabrt/bad1/pred/0/L/1",
            "nabrt/bad1/nego/0/L/1/2",
            "nabrt/bad1/verdict/0/L/1/2",
        ):
            zr.put(session, key, g)
    # NaN cannot even be encoded: the message layer refuses it before the wire
    with pytest.raises(MessageError):
        AgentState(
            track_id=1,
            x_m=float("nan"),
            y_m=0.0,
            psi_rad=0.0,
            v_mps=1.0,
            length_m=4,
            width_m=2,
            agent_type="car",
        )
    # a NaN smuggled in raw msgpack is rejected by the services
    a = AgentState(
        track_id=1, x_m=0.0, y_m=0.0, psi_rad=0.0, v_mps=1.0, length_m=4, width_m=2, agent_type="car"
    )
    raw = msgpack.unpackb(Frame(run="bad1", log="L", seq=0, timestamp_ms=0, agents=(a,)).to_wire())
    raw["agents"][0]["x_m"] = float("nan")
    zr.put(session, "nabrt/bad1/frames/L", msgpack.packb(raw))
    # a valid run whose frames then go backwards in time, and stale steps
    zr.put(
        session,
        keys.control("bad2"),
        RunControl(run="bad2", log="L", kind="start", pairs=((1, 2),), n_frames=3, last_seq=2),
    )

    def store_knows_bad2() -> bool:
        try:
            zr.get_one(session, keys.verdict_store_key("bad2", "summary"), None, 3.0)
            return True
        except zr.RemoteError:  # 404 until the store has the run's start
            return False

    wait_until(store_knows_bad2, what="the verdict store to know run bad2")
    b = AgentState(
        track_id=2, x_m=5.0, y_m=0.0, psi_rad=0.0, v_mps=1.0, length_m=4, width_m=2, agent_type="car"
    )
    for seq, t in ((600, 60_000), (601, 59_000)):
        # published as the replay publishes it (zenoh_runtime.publish_frame)
        zr.publish_frame(
            session,
            "bad2",
            Frame(run="bad2", log="L", seq=seq, timestamp_ms=t, agents=(a, b)),
            [],
            ((1, 2),),
            cfg.service.n_shards,
        )
    # a negotiation result for a pair the run does not have
    zr.put(
        session,
        keys.nego("bad2", 0, "L", 7, 8),
        NegotiationResult(
            run="bad2",
            log="L",
            ego=7,
            other=8,
            seq=0,
            timestamp_ms=0,
            belief_leader=0.5,
            kept=(),
            kept_mass=1.0,
            entries=("full",),
            a_intervals=np.zeros((0, 2)),
            degraded="",
        ),
    )

    def errors_counted() -> dict[str, int] | None:
        now = {s: sum(w["errors"] for w in stats_of(session, s).values()) for s in ("arbiter", "verdicts")}
        enough = (
            now["arbiter"] >= before["arbiter"] + 2 * len(garbage) and now["verdicts"] > before["verdicts"]
        )
        return now if enough else None

    try:
        after = wait_until(errors_counted, what="the services to count the bad input")
    except AssertionError:
        after = {s: sum(w["errors"] for w in stats_of(session, s).values()) for s in ("arbiter", "verdicts")}
    assert after["arbiter"] >= before["arbiter"] + 2 * len(garbage)
    assert after["verdicts"] > before["verdicts"]
    # queryables: bad lookups get error replies with codes
    info, _ = zr.get_all(session, keys.lookup("*") + "?info", None, 3.0)
    cache_id = json.loads(info[0][1])["cache_id"]
    lk = keys.lookup(cache_id)
    for payload, code in ((rng.bytes(100), 400), (b"", 400), (None, 400)):
        with pytest.raises(zr.RemoteError) as e:
            zr.get_one(session, lk, payload, 3.0)
        assert e.value.code == code
    good_states = np.zeros((3, 5), np.float32)
    bad_cases = [
        (
            LookupRequest(
                cache_id=cache_id,
                states=good_states,
                entry_sets=(("nosuch",),),
                set_index=np.zeros(3, np.int32),
            ),
            400,
        ),
        (
            LookupRequest(
                cache_id="other0",
                states=good_states,
                entry_sets=(("full",),),
                set_index=np.zeros(3, np.int32),
            ),
            404,
        ),
        (
            LookupRequest(
                cache_id=cache_id,
                states=np.zeros((cfg.service.max_batch + 1, 5), np.float32),
                entry_sets=(("full",),),
                set_index=np.zeros(cfg.service.max_batch + 1, np.int32),
            ),
            400,
        ),
    ]
    for req, code in bad_cases:
        with pytest.raises(zr.RemoteError) as e:
            zr.get_one(session, lk, req, 3.0)
        assert e.value.code == code, (req, e.value)
    raw = msgpack.unpackb(
        LookupRequest(
            cache_id=cache_id, states=good_states, entry_sets=(("full",),), set_index=np.zeros(3, np.int32)
        ).to_wire()
    )
    raw["states"]["bytes"] = np.full((3, 5), np.nan, np.float32).tobytes()
    with pytest.raises(zr.RemoteError) as e:
        zr.get_one(session, lk, msgpack.packb(raw), 3.0)
    assert e.value.code == 400
    for key, code in (
        (keys.verdict_store_key("bad2", "latest", "L", "x", "2"), 400),
        (keys.verdict_store_key("bad2", "nonsense"), 400),
        (keys.verdict_store_key("nosuch", "summary"), 404),
        (keys.verdict_store_key("bad2", "latest", "L", 2, 1), 404),
    ):
        with pytest.raises(zr.RemoteError) as e:
            zr.get_one(session, key, None, 3.0)
        assert e.value.code == code, key
    st.check_running()
    # and the stack still verifies a real log completely
    steps = expected_steps(cfg, LOG_001)
    res = replay_inprocess(session, cfg, LOG_001, "afterbad", speed=float("inf"))
    assert res.complete
    check_complete(res.summary, steps)


def test_failsafe_predictor_stopped_falls_back_to_full_brt(stack):
    st, cfg, cfg_path, session, ep = stack
    steps = expected_steps(cfg, LOG_001)
    preds = [f"predictor-{i}" for i in range(N_PRED)]
    for p in preds:
        st.kill(p, signal.SIGTERM)
    try:
        wait_gone(session, "predictor", preds)
        res = replay_inprocess(session, cfg, LOG_001, "nopred", speed=float("inf"))
        assert res.complete
        check_complete(res.summary, steps)
        from nabrt.services.verdicts.client import VerdictClient

        with VerdictClient(cfg, session=session) as c:
            for pair in c.pairs("nopred"):
                for v in c.history("nopred", pair):
                    full = v.monitor("full")
                    for name in ("prediction", "negotiation"):
                        m = v.monitor(name)
                        assert m.degraded and "no prediction" in m.reason and "full BRT" in m.reason
                        assert m.entries == ("full",) and m.value == pytest.approx(full.value)
                        assert m.breach == full.breach
                    # never "safe" without a lookup: safe verdicts carry a real value
                    for m in v.monitors:
                        assert m.breach or m.value > -1e8
    finally:
        for p in preds:
            respawn(st, session, "predictor", p, cfg_path)


def test_failsafe_negotiation_missing_falls_back_to_prediction_brt(stack):
    st, cfg, cfg_path, session, ep = stack
    negos = [f"negotiation-{i}" for i in range(N_NEGO)]
    for n in negos:
        st.kill(n, signal.SIGTERM)
    try:
        wait_gone(session, "negotiation", negos)
        res = replay_inprocess(session, cfg, LOG_001, "nonego", speed=float("inf"))
        assert res.complete
        from nabrt.services.verdicts.client import VerdictClient

        n_pred_used = 0
        with VerdictClient(cfg, session=session) as c:
            for pair in c.pairs("nonego"):
                for v in c.history("nonego", pair):
                    p, n = v.monitor("prediction"), v.monitor("negotiation")
                    assert n.degraded and ("prediction-based BRT" in n.reason or "full BRT" in n.reason)
                    assert n.entries == p.entries and n.breach == p.breach
                    n_pred_used += "prediction-based BRT" in n.reason
        if N_PRED:
            assert n_pred_used > 0
    finally:
        for n in negos:
            respawn(st, session, "negotiation", n, cfg_path)


def test_two_routers_replay_on_one_side_verified_on_the_other(tmp_path, services_brt):
    ep_a, ep_b = free_endpoint(), free_endpoint()
    st = Stack(tmp_path, services_brt)
    try:
        cfg_a = st.config("a", [ep_a], [ep_a])
        cfg_b = st.config("b", [ep_b], [ep_b])
        st.router("router-a", cfg_a, ep_a)
        st.router("router-b", cfg_b, ep_b, connect=[ep_a])
        for svc in ("reachability", "arbiter", "verdicts"):
            st.worker(svc, f"{svc}-b", cfg_b)
        st.worker("arbiter", "arbiter-a", cfg_a)
        cfg = load_cfg(cfg_a)
        session = client_session(cfg)
        try:
            wait_workers(
                session,
                {
                    "reachability": {"reachability-b"},
                    "arbiter": {"arbiter-a", "arbiter-b"},
                    "verdicts": {"verdicts-b"},
                },
                START_S,
                st,
            )
            steps = expected_steps(cfg, LOG_001)
            res = replay_inprocess(session, cfg, LOG_001, "tworouters", speed=float("inf"))
            assert res.complete
            check_complete(res.summary, steps)
            workers = set()
            from nabrt.services.verdicts.client import VerdictClient

            with VerdictClient(cfg, session=session) as c:
                for pair in c.pairs("tworouters"):
                    workers |= {v.worker for v in c.history("tworouters", pair)}
            assert workers <= {"arbiter-a", "arbiter-b"} and workers
        finally:
            session.close()
    finally:
        st.close()


def test_up_and_down(tmp_path, services_brt):
    from services_helpers import write_config

    ep = free_endpoint()
    cfg_path = write_config(tmp_path / "c.toml", services_brt, [ep], [ep])
    state = tmp_path / "state"
    env = {k: v for k, v in os.environ.items() if k != "NABRT_CONFIG"}
    out = subprocess.run(
        [
            sys.executable,
            "-m",
            "nabrt",
            "up",
            "--workers",
            "1",
            "--state-dir",
            str(state),
            "--config",
            str(cfg_path),
        ],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=300,
        env=env,
    )
    assert out.returncode == 0, out.stderr
    doc = json.loads((state / "processes.json").read_text())
    pids = [doc["router"]] + [w["pid"] for ws in doc["services"].values() for w in ws]
    try:
        assert set(doc["services"]) == {"reachability", "arbiter", "verdicts", "predictor", "negotiation"}
        for ws in doc["services"].values():
            assert [set(w) >= {"worker", "pid"} for w in ws] == [True]
        cfg = load_cfg(cfg_path)
        session = client_session(cfg)
        try:
            wait_workers(
                session,
                {"reachability": {"reachability-0"}, "arbiter": {"arbiter-0"}, "verdicts": {"verdicts-0"}},
                START_S,
            )
        finally:
            session.close()
        out2 = subprocess.run(
            [sys.executable, "-m", "nabrt", "up", "--state-dir", str(state), "--config", str(cfg_path)],
            cwd=REPO,
            capture_output=True,
            text=True,
            timeout=300,
        )
        assert out2.returncode == 1 and "nabrt down" in out2.stderr
    finally:
        out = subprocess.run(
            [sys.executable, "-m", "nabrt", "down", "--state-dir", str(state)],
            cwd=REPO,
            capture_output=True,
            text=True,
            timeout=300,
            env=env,
        )
    assert out.returncode == 0, out.stderr
    from nabrt.services.launcher import pid_alive

    # down waited for every process to exit; init may take a moment to reap them
    wait_until(lambda: not any(pid_alive(p) for p in pids), 60, f"the stack's processes {pids} to be gone")
    assert not (state / "processes.json").exists()


def test_forced_reshard_during_replay_loses_nothing(tmp_path, services_brt):
    """An arbiter worker hangs past its lease (SIGSTOP) mid-replay and comes back: its shards move to
    the other worker and back while frames it never received are still pending there. Every pair-step
    must still get its verdicts without the replay resending anything (max_resends=0, long stall_s):
    before the handover watch, the survivor dropped those pending steps when the shards moved back."""
    from nabrt.common import zenoh_runtime as zr
    from nabrt.common.logs import load_log

    ep = free_endpoint()
    st = Stack(tmp_path, services_brt)
    try:
        # stages that are alive but never answer keep each step pending for prediction_ms
        cfg_path = st.config(
            "main",
            [ep],
            [ep],
            **{
                "timeouts.prediction_ms": 1500,
                "timeouts.negotiation_ms": 300,
                "timeouts.lookup_ms": 2000,
                "zenoh.lease_ms": 1000,
            },
        )
        st.router("router", cfg_path, ep)
        for svc, name in (
            ("reachability", "reachability-0"),
            ("verdicts", "verdicts-0"),
            ("arbiter", "arbiter-0"),
            ("arbiter", "arbiter-1"),
        ):
            st.worker(svc, name, cfg_path)
        cfg = load_cfg(cfg_path)
        session = client_session(cfg)
        tokens = [
            zr.declare_alive(session, "predictor", "silent"),
            zr.declare_alive(session, "negotiation", "silent"),
        ]
        try:
            wait_workers(
                session,
                {
                    "reachability": {"reachability-0"},
                    "verdicts": {"verdicts-0"},
                    "arbiter": {"arbiter-0", "arbiter-1"},
                },
                START_S,
                st,
            )
            log = load_log(LOG_007)
            vehicles = [t.track_id for t in log.vehicles()]
            pairs = [(a, b) for a in vehicles for b in vehicles if a != b]
            stopped = threading.Event()

            def on_progress(i, total, verified):
                if i == 30 and not stopped.is_set():
                    stopped.set()

                    def hang() -> None:
                        os.killpg(st.procs["arbiter-1"].pid, signal.SIGSTOP)
                        time.sleep(2.5)  # the scenario itself: a hang past the 1 s lease
                        os.killpg(st.procs["arbiter-1"].pid, signal.SIGCONT)

                    threading.Thread(target=hang, daemon=True).start()

            res = replay_inprocess(
                session,
                cfg,
                LOG_007,
                "reshard1",
                pairs=pairs,
                speed=1.0,
                progress=on_progress,
                wait_timeout_s=120.0,
                stall_s=15.0,
                max_resends=0,
            )
            assert stopped.is_set()
            # routed inputs only: the arbiter that takes over has no frames of its own; the replay follows
            # the stages' liveliness and resends the frames with unverified steps (not stall resends:
            # max_resends=0 still holds), so the takeover loses nothing
            arb = stats_of(session, "arbiter")
            counters = {w: s.get("counters", {}) for w, s in arb.items()}
            assert res.complete and not res.missing, (res.reason, res.missing[:10], counters)
            assert res.summary["missing"] == 0 and res.summary["steps"] > 100, res.summary
            for m in ("full", "prediction", "negotiation"):
                assert res.summary["monitors"][m]["verdicts"] == res.summary["steps"]
            assert arb["arbiter-0"]["counters"].get("pending_handed_over", 0) > 0, (
                arb
            )  # the re-shard happened
            assert arb["arbiter-0"]["counters"].get("workers_changes", 0) >= 2, arb
        finally:
            for t in tokens:
                t.undeclare()
            session.close()
    finally:
        st.close()
