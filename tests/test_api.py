"""The public API (``import nabrt``) and its page: docs/API.md's examples run as written.

Each example runs in a fresh interpreter whose configuration comes from the environment, as a
user's would: the tiny test grid (so the cache builds in seconds) under a private ``NABRT_HOME``,
and for the stack example a router on a free loopback port started by ``nabrt up``.
"""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

from nabrt.common.zenoh_runtime import free_endpoint

from brt_helpers import TINY

REPO = Path(__file__).resolve().parents[1]
API_PAGE = REPO / "docs" / "API.md"


def _examples() -> list[str]:
    blocks = re.findall(r"```python\n(.*?)```", API_PAGE.read_text(), flags=re.S)
    assert len(blocks) == 2, "docs/API.md should hold the in-process and the stack example"
    return blocks


def _env(home: Path, **extra: str) -> dict[str, str]:
    """Our environment with no user configuration, the tiny grid and a private cache home."""
    env = {k: v for k, v in os.environ.items() if not k.startswith("NABRT_")}
    env["NABRT_HOME"] = str(home)
    for key, value in TINY.items():
        env["NABRT_" + key.upper().replace(".", "_")] = json.dumps(value)
    env.update(extra)
    return env


def _run_python(code: str, env: dict[str, str], timeout_s: float) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-c", code], env=env, cwd=REPO, capture_output=True, text=True, timeout=timeout_s
    )


def test_import_is_light_and_versioned() -> None:
    code = (
        "import sys, nabrt; print(nabrt.__version__); "
        "print(any(m in sys.modules for m in ('torch', 'zenoh')))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    version, heavy = out.stdout.split()
    assert re.fullmatch(r"\d+\.\d+\.\d+.*", version) and heavy == "False"


def test_public_names_resolve_and_unknown_names_fail() -> None:
    import nabrt

    for name in nabrt.__all__:
        assert getattr(nabrt, name) is not None
    with pytest.raises(AttributeError, match="no attribute 'verify_logs'"):
        nabrt.verify_logs  # noqa: B018 - the attribute access is the test


def test_load_config_profile_env_and_overrides_layer_in_order(monkeypatch: pytest.MonkeyPatch) -> None:
    import nabrt

    monkeypatch.delenv("NABRT_CONFIG", raising=False)
    monkeypatch.setenv("NABRT_CACHE_A_LATTICE_STEP_MPS2", "2.0")
    cfg = nabrt.load_config(profile="demo")
    assert cfg.cache.a_lattice_step_mps2 == 2.0  # the environment overrides the profile
    cfg = nabrt.load_config(overrides={"cache.a_lattice_step_mps2": 1.0}, profile="demo")
    assert cfg.cache.a_lattice_step_mps2 == 1.0  # explicit overrides win
    monkeypatch.delenv("NABRT_CACHE_A_LATTICE_STEP_MPS2")
    assert nabrt.load_config(profile="demo").cache.a_lattice_step_mps2 == 4.0
    with pytest.raises(nabrt.ConfigError, match="unknown profile 'huge'"):
        nabrt.load_config(profile="huge")


def test_open_cache_without_build_refuses_a_missing_cache(tmp_path: Path) -> None:
    import nabrt
    from nabrt.brt_cache.cache import CacheError

    cfg = nabrt.load_config(overrides={**TINY, "cache.dir": str(tmp_path)})
    with pytest.raises(CacheError, match="nabrt brt build"):
        nabrt.open_cache(cfg, build=False)


@pytest.mark.slow
def test_in_process_example_runs_as_written(tmp_path: Path) -> None:
    out = _run_python(_examples()[0], _env(tmp_path), timeout_s=900)
    assert out.returncode == 0, out.stderr[-3000:]
    lines = [ln for ln in out.stdout.splitlines() if " flagged " in ln]
    assert [ln.split()[0] for ln in lines] == ["full", "prediction", "negotiation"]


@pytest.mark.slow
@pytest.mark.integration
def test_stack_example_runs_as_written_against_nabrt_up(tmp_path: Path) -> None:
    endpoint = free_endpoint()
    env = _env(
        tmp_path, NABRT_ZENOH_CONNECT=json.dumps([endpoint]), NABRT_ZENOH_LISTEN=json.dumps([endpoint])
    )
    state = tmp_path / "stack"
    nabrt_cli = [sys.executable, "-m", "nabrt"]
    build = subprocess.run(
        [*nabrt_cli, "brt", "build"], env=env, cwd=REPO, capture_output=True, text=True, timeout=900
    )
    assert build.returncode == 0, build.stderr[-3000:]
    up = subprocess.run(
        [*nabrt_cli, "up", "--state-dir", str(state)],
        env=env,
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert up.returncode == 0, up.stderr
    try:
        out = _run_python(_examples()[1], env, timeout_s=600)
        assert out.returncode == 0, out.stderr[-3000:] + "\n" + out.stdout[-2000:]
        assert "complete: True" in out.stdout and "missing: 0" in out.stdout
    finally:
        down = subprocess.run(
            [*nabrt_cli, "down", "--state-dir", str(state)],
            env=env,
            cwd=REPO,
            capture_output=True,
            text=True,
            timeout=120,
        )
    assert down.returncode == 0, down.stderr
