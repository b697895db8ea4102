"""The `nabrt` console script: every subcommand is listed and answers --help."""

from __future__ import annotations

import subprocess
import sys

import pytest

from nabrt.services.cli import build_parser

SUBCOMMANDS = [
    "router",
    "brt",
    "predictor",
    "negotiation",
    "serve",
    "up",
    "supervise",
    "down",
    "status",
    "replay",
    "verdicts",
    "eval",
    "demo",
]


def test_help_lists_every_subcommand():
    out = subprocess.run(
        [sys.executable, "-m", "nabrt", "--help"], capture_output=True, text=True, timeout=60, check=True
    ).stdout
    for name in SUBCOMMANDS:
        assert name in out


@pytest.mark.parametrize("name", SUBCOMMANDS)
def test_subcommand_help(name, capsys):
    with pytest.raises(SystemExit) as exc:
        build_parser().parse_args([name, "--help"])
    assert exc.value.code == 0
    assert name in capsys.readouterr().out
