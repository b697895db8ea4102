"""Visible caches (issue 16): a command that needs a missing BRT cache says what it will build or,
with ``--no-build``, refuses with the command that builds it; ``--profile`` chooses the cache; the
reachability worker is alive only once its cache is open."""

from __future__ import annotations

import subprocess

import pytest
from wait_helpers import wait_until

from services_helpers import CLI_ENV, LOG_007, run_nabrt, write_config


def nabrt(*args: str, timeout: float = 120) -> subprocess.CompletedProcess[str]:
    return run_nabrt(*args, timeout=timeout)


def _entries(profile: str = "demo") -> int:
    """How many entries a profile's cache holds (lattice, profile bands, full)."""
    from nabrt.brt_cache.cache import cache_params, entry_ids
    from nabrt.brt_cache.profiles import PROFILES
    from nabrt.common.config import load_config

    overrides = PROFILES[profile]() if profile != "default" else {}
    return len(entry_ids(cache_params(load_config(overrides=overrides))))


def test_no_build_refuses_with_the_build_command(tmp_path):
    empty = tmp_path / "nocache"
    up = nabrt(
        "up",
        "--no-build",
        "--profile",
        "demo",
        "--state-dir",
        str(tmp_path / "s"),
        "--cfg",
        f"cache.dir={empty}",
    )
    assert up.returncode == 1
    lines = up.stderr.strip().splitlines()
    assert len(lines) == 1, up.stderr
    assert f"profile demo: {_entries()} entries" in lines[0] and "MiB" in lines[0]
    assert f"nabrt brt build --profile demo --cfg cache.dir={empty}" in lines[0]
    assert not (tmp_path / "s" / "processes.json").exists()
    ev = nabrt(
        "eval",
        "--tracks",
        str(LOG_007),
        "--out",
        str(tmp_path / "ev"),
        "--no-build",
        "--profile",
        "small",
        "--cfg",
        f"cache.dir={empty}",
    )
    assert ev.returncode == 1 and f"profile small: {_entries('small')} entries" in ev.stderr, ev.stderr
    assert not (tmp_path / "ev").exists()
    serve = nabrt("serve", "reachability", "--no-build", "--cfg", f"cache.dir={empty}")
    assert serve.returncode == 1 and f"profile default: {_entries('default')} entries" in serve.stderr, (
        serve.stderr
    )


@pytest.mark.integration
def test_reachability_is_alive_only_once_its_cache_is_open(tmp_path, loopback_cfg):
    """A worker whose (tiny) cache is missing says it builds it, and its liveliness token appears only
    after the cache is complete."""
    from nabrt.brt_cache.cache import cache_dir, cache_params, entry_ids, manifest_is_complete
    from nabrt.common import zenoh_runtime as zr
    from nabrt.common.config import load_config
    from nabrt.services.launcher import Stack

    base = loopback_cfg()
    ep = base.zenoh.listen[0]
    path = write_config(tmp_path / "c.toml", tmp_path / "brt", [ep], [ep])
    cfg = load_config(path, env={})
    d = cache_dir(cfg)
    assert not manifest_is_complete(d, cache_params(cfg))
    complete_when_alive: list[bool] = []
    with (
        zr.EmbeddedRouter(cfg),
        zr.open_session(cfg) as session,
        Stack(tmp_path / "logs", env=CLI_ENV) as stack,
    ):
        tracker = zr.LivenessTracker(
            session,
            "reachability",
            on_change=lambda ws: complete_when_alive.append(manifest_is_complete(d, cache_params(cfg))),
        )
        try:
            stack.worker("reachability", "reachability-0", [ep], ["--config", str(path)])
            wait_until(
                lambda: "reachability-0" in tracker.workers() or bool(stack.exited()),
                300,
                "the reachability worker to come up",
            )
            assert not stack.exited(), stack.tail("reachability-0", 20)
        finally:
            tracker.close()
        log = stack.log_text("reachability-0")
    assert complete_when_alive and complete_when_alive[0] is True
    assert "is not built; building it now" in log and f"{len(entry_ids(cache_params(cfg)))} entries" in log, (
        log[-2000:]
    )
