"""Failures a user meets end in one line, not a traceback (issue 16): an unreachable --connect (at
once, not after zenoh's connect timeout), a closed output pipe, a bad BRT cache."""

from __future__ import annotations

import subprocess
import sys
import time

from services_helpers import REPO, free_endpoint


def run(code: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, timeout=120)


def test_unreachable_connect_is_one_line_at_once():
    ep = free_endpoint()  # nothing listens there
    for argv in (
        ["verdicts", "--list"],
        ["replay", "data/taf-bw/recorded_trackfiles/k729_2022-03-16/vehicle_tracks_007.csv", "--run", "x"],
    ):
        t0 = time.monotonic()
        out = subprocess.run(
            [sys.executable, "-m", "nabrt", *argv, "--connect", ep],
            cwd=REPO,
            capture_output=True,
            text=True,
            timeout=120,
        )
        took = time.monotonic() - t0
        assert out.returncode == 1, out.stderr
        lines = out.stderr.strip().splitlines()
        assert len(lines) == 1 and ep in lines[0] and "connection refused" in lines[0], out.stderr
        assert took < 8.0, took  # zenoh's own connect timeout alone is 10 s


def test_broken_pipe_ends_in_one_line():
    # a handler whose output pipe closed (`nabrt verdicts ... | head`): main() turns it into one line
    code = (
        "import os, sys\n"
        "from nabrt.services import cli, stack_cli\n"
        "def closed(args):\n"
        "    raise BrokenPipeError(32, 'Broken pipe')\n"
        "stack_cli._down = closed\n"
        "sys.exit(cli.main(['down', '--state-dir', '/nonexistent']))\n"
    )
    out = run(code)
    assert out.returncode == 141
    assert out.stderr.strip().splitlines() == ["nabrt: output closed by the reader (broken pipe)"], out.stderr


def test_cache_error_and_unreachable_router_end_in_one_line():
    for exc, expect in (
        ("CacheError('entry full.npy: sha256 mismatch')", "BRT cache: entry full.npy"),
        (
            "RouterUnreachable('cannot open a zenoh client session\\nmore')",
            "cannot open a zenoh client session",
        ),
    ):
        code = (
            "import sys\n"
            "from nabrt.brt_cache.cache import CacheError\n"
            "from nabrt.common.zenoh_runtime.session import RouterUnreachable\n"
            "from nabrt.services import cli, stack_cli\n"
            "def fails(args):\n"
            f"    raise {exc}\n"
            "stack_cli._down = fails\n"
            "sys.exit(cli.main(['down', '--state-dir', '/nonexistent']))\n"
        )
        out = run(code)
        assert out.returncode == 1, out.stderr
        lines = out.stderr.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith("nabrt: ") and expect in lines[0], out.stderr


def test_a_bug_still_shows_its_traceback():
    code = (
        "import sys\n"
        "from nabrt.services import cli, stack_cli\n"
        "def fails(args):\n"
        "    raise ZeroDivisionError('a bug')\n"
        "stack_cli._down = fails\n"
        "sys.exit(cli.main(['down', '--state-dir', '/nonexistent']))\n"
    )
    out = run(code)
    assert out.returncode == 1 and "Traceback" in out.stderr and "ZeroDivisionError" in out.stderr


def test_eval_services_failure_is_a_headline(tmp_path):
    """``eval --mode services``: a StackError (a dead service, an incomplete replay) is a FAILED headline
    and exit 1, the details after it (here run_evaluation is replaced by one that fails that way)."""
    code = (
        "import sys\n"
        "from nabrt.services import cli\n"
        "from nabrt.services.evaluation import evaluate\n"
        "from nabrt.services.launcher import StackError\n"
        "def fails(*a, **k):\n"
        "    raise StackError('replay of x incomplete: 3 pair-steps without verdicts; no live worker of: "
        "arbiter\\n--- arbiter-0 log ends')\n"
        "evaluate.run_evaluation = fails\n"
        f"sys.exit(cli.main(['eval', '--tracks', 'x.csv', '--out', {str(tmp_path / 'ev')!r}, '--mode', 'services',"
        f" '--cfg', 'cache.dir={tmp_path / 'none'}']))\n"
    )
    out = run(code)
    assert out.returncode == 1, out.stderr
    lines = [ln for ln in out.stderr.splitlines() if "FAILED" in ln]
    assert lines == [
        "nabrt eval: FAILED: replay of x incomplete: 3 pair-steps without verdicts; no live worker of: "
        "arbiter"
    ], out.stderr
    assert "--- arbiter-0 log ends" in out.stderr
