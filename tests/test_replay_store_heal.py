"""A verdict store that lost verdicts the replay saw is healed by the replay (issue 15's soak: a store
whose session dropped for a moment missed what was published meanwhile, and ``nabrt replay --wait``
exited 0 on its own complete view). The replay resends those steps' frames, the stages recompute
them, and the store gets their verdicts; what stays missing makes the CLI fail."""

from __future__ import annotations

import signal
import sqlite3

import pytest
from wait_helpers import wait_until

from services_helpers import LOG_001, Stack, start_stack, wait_workers

pytestmark = [pytest.mark.integration, pytest.mark.slow]

START_S = 300
#: no predictor or negotiation worker: the arbiter degrades those monitors at once (fail-safe), so
#: the stack starts fast and every pair-step still gets its three verdicts
WORKERS = {"reachability": 1, "arbiter": 1, "verdicts": 1}


def test_replay_resends_the_frames_of_steps_the_store_lost(tmp_path, services_brt):
    from nabrt.common.logs import load_log
    from nabrt.services.replay.logic import load_pairs
    from nabrt.services.replay.service import FleetReplay
    from nabrt.services.verdicts.client import VerdictClient

    vdir = tmp_path / "verdicts"
    st = Stack(tmp_path, services_brt)
    try:
        cfg_path, cfg, session, _ep = start_stack(st, WORKERS, START_S, **{"verdicts.dir": str(vdir)})
    except BaseException:
        st.close()
        raise
    try:
        log = load_log(LOG_001)
        fleet = FleetReplay(session, cfg, [(log, load_pairs(log, "auto", cfg))], "heal1")
        result = fleet.run_fleet(wait=True, wait_timeout_s=300)
        assert result.complete, result.missing[:5]
        with VerdictClient(cfg, session=session) as c:
            full = wait_until(lambda: (s := c.summary("heal1"))["missing"] == 0 and s["ended"] and s, 60)
        assert full["steps"] > 0

        # what a store whose session dropped ends up with: verdicts the replay saw, not in the store
        st.kill("verdicts-0", signal.SIGTERM)
        with sqlite3.connect(vdir / "heal1.sqlite") as db:
            seqs = [r[0] for r in db.execute("SELECT DISTINCT seq FROM verdicts ORDER BY seq LIMIT 3")]
            lost = db.execute(
                f"SELECT COUNT(*) FROM verdicts WHERE seq IN ({','.join('?' * len(seqs))})", seqs
            ).fetchone()[0]
            db.execute(f"DELETE FROM verdicts WHERE seq IN ({','.join('?' * len(seqs))})", seqs)
        assert len(seqs) == 3 and lost > 0
        st.worker("verdicts", "verdicts-0", cfg_path)
        wait_workers(session, {"verdicts": {"verdicts-0"}}, START_S, st)

        with VerdictClient(cfg, session=session) as c:
            missing = wait_until(lambda: (m := c.missing("heal1"))["count"] > 0 and m, 60)
            assert missing["count"] == lost
            assert {step[3] for step in missing["steps"]} == set(seqs)
            assert fleet.resend_steps(missing["steps"]) == 3  # the three frames, nothing else
            healed = wait_until(lambda: (s := c.summary("heal1"))["missing"] == 0 and s["ended"] and s, 120)
        for k in ("steps", "verified", "pairs"):
            assert healed[k] == full[k], k
        for monitor, counts in full["monitors"].items():
            assert healed["monitors"][monitor]["verdicts"] == counts["verdicts"], monitor
        # steps of a log the fleet does not hold: nothing to resend
        assert fleet.resend_steps([["another-log", 1, 2, seqs[0]]]) == 0
    finally:
        try:
            session.close()
        finally:
            st.close()
