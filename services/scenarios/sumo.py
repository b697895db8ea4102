"""Running SUMO's tools (``netconvert``, ``sumo``) from the ``eclipse-sumo`` package.

The only module of the scenarios package that needs the ``sim`` extra; it imports ``sumo`` lazily
(``pip install -e '.[sim]'``). Every run is single-threaded with a fixed ``--seed``, so a run's
outputs depend only on its inputs and the SUMO version.
"""

from __future__ import annotations

import os
import subprocess
from pathlib import Path

__all__ = [
    "SumoError",
    "sumo_home",
    "sumo_version",
    "binary",
    "netconvert",
    "simulate",
    "STEP_S",
    "SUMO_OPTIONS",
]

STEP_S = 0.1  # 10 Hz, the INTERACTION frame rate

#: the simulation options every run uses (collisions are kept in the log: ``warn`` leaves both
#: vehicles in the simulation, ``stoptime`` holds them at the contact for 3 s; a vehicle blocked for
#: 40 s, a deadlock, is removed rather than teleported)
SUMO_OPTIONS: tuple[str, ...] = (
    "--step-length",
    f"{STEP_S}",
    "--collision.action",
    "warn",
    "--collision.check-junctions",
    "true",
    "--collision.stoptime",
    "3",
    "--collision.mingap-factor",
    "0",
    "--time-to-teleport",
    "40",
    "--time-to-teleport.remove",
    "true",
    "--default.action-step-length",
    f"{STEP_S}",
    "--threads",
    "1",
    "--no-step-log",
    "true",
    "--no-warnings",
    "true",
    "--xml-validation",
    "never",
    "--precision",
    "3",
    "--step-method.ballistic",
    "true",
)


class SumoError(RuntimeError):
    """SUMO is not installed or one of its tools failed (the message says which and why)."""


def sumo_home() -> Path:
    """SUMO_HOME of the installed ``eclipse-sumo`` package."""
    try:
        import sumo  # the eclipse-sumo wheel
    except ImportError:
        raise SumoError(
            "Eclipse SUMO is not installed: pip install -e '.[sim]' (eclipse-sumo==1.28.0)"
        ) from None
    return Path(sumo.SUMO_HOME)


def binary(name: str) -> Path:
    path = sumo_home() / "bin" / name
    if not path.is_file():
        raise SumoError(f"SUMO tool {name!r} not found at {path}")
    return path


def _run(args: list[str], cwd: Path) -> str:
    env = dict(os.environ, SUMO_HOME=str(sumo_home()))
    try:
        res = subprocess.run(args, cwd=cwd, env=env, capture_output=True, text=True, timeout=600)
    except subprocess.TimeoutExpired:
        raise SumoError(f"{Path(args[0]).name} did not finish within 600 s") from None
    if res.returncode != 0:
        tail = (res.stderr or res.stdout).strip().splitlines()[-5:]
        raise SumoError(f"{Path(args[0]).name} failed (exit {res.returncode}): " + " | ".join(tail))
    return res.stdout


def sumo_version() -> str:
    """E.g. ``"1.28.0"`` (from ``sumo --version``)."""
    out = _run([str(binary("sumo")), "--version"], Path.cwd())
    first = out.strip().splitlines()[0] if out.strip() else ""
    return first.rsplit(" ", 1)[-1] if first else "unknown"


def netconvert(nodes: Path, edges: Path, out: Path) -> Path:
    """``netconvert`` of plain nodes/edges files into ``out`` (coordinates kept as given)."""
    _run(
        [
            str(binary("netconvert")),
            "--node-files",
            str(nodes),
            "--edge-files",
            str(edges),
            "--output-file",
            str(out),
            "--offset.disable-normalization",
            "true",
            "--no-turnarounds",
            "true",
            "--xml-validation",
            "never",
            "--no-warnings",
            "true",
        ],
        out.parent,
    )
    return out


def simulate(net: Path, routes: Path, end_s: float, seed: int, fcd: Path, collisions: Path) -> None:
    """One SUMO run from 0 to ``end_s`` writing floating-car data (10 Hz) and the collision report."""
    _run(
        [
            str(binary("sumo")),
            "--net-file",
            str(net),
            "--route-files",
            str(routes),
            "--begin",
            "0",
            "--end",
            f"{end_s:.1f}",
            "--seed",
            str(int(seed)),
            "--fcd-output",
            str(fcd),
            "--fcd-output.attributes",
            "x,y,angle,speed,lane",
            "--collision-output",
            str(collisions),
            *SUMO_OPTIONS,
        ],
        fcd.parent,
    )
