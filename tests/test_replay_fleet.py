"""Fleet replay: ``nabrt replay DIR`` / ``LOG LOG ...`` verifies every log of a dataset folder in one
run, with nothing missing; the arguments' expansion, the merged summary and name clashes."""

from __future__ import annotations

import json
import shutil
import subprocess
from pathlib import Path

import pytest

from services_helpers import LOG_001, LOG_007, free_endpoint, run_nabrt, write_config


def nabrt(*args: str, timeout: float = 600) -> subprocess.CompletedProcess[str]:
    return run_nabrt(*args, timeout=timeout)


def dataset(root: Path) -> Path:
    """A dataset folder of three logs: two recordings, one of them holding a copy of the other's file."""
    for rec, src in (("recA", LOG_001), ("recA", LOG_007), ("recB", LOG_001)):
        d = root / "recorded_trackfiles" / rec
        d.mkdir(parents=True, exist_ok=True)
        shutil.copy(src, d / src.name)
        shutil.copy(src.parent / "meta_data.csv", d / "meta_data.csv")
    return root


def test_replay_paths_expands_folders_keeps_files_and_drops_duplicates(tmp_path: Path) -> None:
    from nabrt.common.logs import LogError
    from nabrt.services.stack_cli import replay_paths

    ds = dataset(tmp_path / "ds")
    a = ds / "recorded_trackfiles/recA"
    got = replay_paths([str(ds), str(a / LOG_001.name)])
    assert [(p.parent.name, p.name) for p in got] == [
        ("recA", LOG_001.name),
        ("recA", LOG_007.name),
        ("recB", LOG_001.name),
    ]
    with pytest.raises(LogError, match="no such file or folder"):
        replay_paths([str(tmp_path / "nope.csv")])
    (tmp_path / "empty").mkdir()
    with pytest.raises(LogError, match="no track files"):
        replay_paths([str(tmp_path / "empty")])


def test_merge_summaries_adds_counts_and_joins_logs() -> None:
    from nabrt.services.replay.service import merge_summaries

    def one(log: str, steps: int, verified: int, ended: bool) -> dict:
        mon = {"verdicts": verified, "breaches": 1, "degraded": 0, "outside_grid": 2}
        return {
            "logs": [log],
            "pairs": 2,
            "steps": steps,
            "verified": verified,
            "missing": steps - verified,
            "ended": ended,
            "degraded": 0,
            "duplicates": 1,
            "rejected_untrusted": 0,
            "monitors": {"full": dict(mon), "negotiation": dict(mon)},
        }

    s = merge_summaries([one("b", 10, 10, True), one("a", 5, 4, True)], "r")
    assert s["run"] == "r" and s["logs"] == ["a", "b"] and s["ended"]
    assert (s["pairs"], s["steps"], s["verified"], s["missing"], s["duplicates"]) == (4, 15, 14, 1, 2)
    assert s["monitors"]["full"] == {"verdicts": 14, "breaches": 2, "degraded": 0, "outside_grid": 4}
    assert not merge_summaries([one("a", 1, 1, True), one("b", 1, 0, False)], "r")["ended"]


def test_a_fleet_refuses_two_logs_of_the_same_name(tmp_path: Path) -> None:
    from nabrt.common.config import load_config
    from nabrt.common.logs import load_log
    from nabrt.services.replay.service import FleetReplay

    for d in ("x/rec", "y/rec"):
        (tmp_path / d).mkdir(parents=True)
        shutil.copy(LOG_001, tmp_path / d / LOG_001.name)
    logs = [load_log(tmp_path / d / LOG_001.name) for d in ("x/rec", "y/rec")]
    with pytest.raises(ValueError, match="same name"):
        FleetReplay(None, load_config(env={}), [(lg, [(1, 2)]) for lg in logs], "r")  # type: ignore[arg-type]


@pytest.mark.integration
@pytest.mark.slow
def test_replay_dir_verifies_every_log_with_nothing_missing(tmp_path: Path, services_brt: Path) -> None:
    from nabrt.common.config import load_config
    from nabrt.common.identity import pair_steps_of_frame
    from nabrt.common.logs import load_log, shipped_logs
    from nabrt.services.replay.logic import frames_of, load_pairs
    from nabrt.services.verdicts.client import VerdictClient

    ds = dataset(tmp_path / "ds")
    ep = free_endpoint()
    cfg_path = write_config(tmp_path / "c.toml", services_brt, [ep], [ep])
    cfg = load_config(cfg_path, env={})
    expected = {}
    for p in shipped_logs(ds):
        log = load_log(p)
        pl = load_pairs(log, "auto", cfg)
        fr = frames_of(log, "fleet1")
        expected[fr[0].log] = sum(len(pair_steps_of_frame([a.track_id for a in f.agents], pl)) for f in fr)
    state, c = tmp_path / "state", str(cfg_path)
    up = nabrt("up", "--state-dir", str(state), "--config", c)
    assert up.returncode == 0, up.stderr
    try:
        out = nabrt(
            "replay", str(ds), "--run", "fleet1", "--speed", "max", "--wait",
            "--state-dir", str(state), "--config", c,
        )  # fmt: skip
        assert out.returncode == 0, out.stderr[-3000:]
        assert "3 logs into run fleet1" in out.stderr, out.stderr[-2000:]
        s = json.loads(out.stdout[out.stdout.index("{") :])
        by_log: dict[str, dict[tuple[int, int, int], tuple]] = {}
        with VerdictClient(cfg) as client:
            for p in client.pairs("fleet1"):
                for v in client.history("fleet1", p):
                    by_log.setdefault(v.log, {})[(v.ego, v.other, v.seq)] = tuple(
                        (m.monitor, m.value, m.breach, m.degraded, m.reason) for m in v.monitors
                    )
    finally:
        down = nabrt("down", "--state-dir", str(state))
    assert down.returncode == 0, down.stderr
    assert sorted(s["logs"]) == sorted(expected) and s["ended"], s
    assert s["missing"] == 0 and s["steps"] == s["verified"] == sum(expected.values()), s
    for m in ("full", "prediction", "negotiation"):
        assert s["monitors"][m]["verdicts"] == s["steps"], s
    assert {lg: len(v) for lg, v in by_log.items()} == expected
    # the same file under two recording names, replayed at the same time, gets the same verdicts
    a, b = by_log[f"recA_{LOG_001.stem}"], by_log[f"recB_{LOG_001.stem}"]
    assert a == b
