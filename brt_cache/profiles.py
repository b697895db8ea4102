"""Named configuration profiles of the BRT cache.

Both keep the default grid and scheme (41x29x16x9x9 over ±30 x ±20 m, WENO3/RK3); a first-order coarse
grid builds faster but its tube is far too small (a stopped car 8 m ahead of an ego at 10 m/s came out
safe), so no profile trades the scheme away. They differ in the lattice (docs/DESIGN.md §1.6):

``small`` (evaluations): a 2 m/s^2 acceleration lattice (10 intervals) at two omega levels, 0.25 and
0.5 rad/s, plus full — 21 entries. ``demo`` (``nabrt demo``, the end-to-end tests): a 4 m/s^2 lattice
([-5, -1], [-1, 3], [-5, 3]) at the same two omega levels plus full — 7 entries.

Why these omega levels: on the simulated scenarios (held out from the shipped model's training) the
conditional heading-rate margins over the 2 s BRT horizon are 0.05–0.21 rad/s for stopped cars (their
start-up), 0.08–0.29 for new tracks and mostly 0.3–1.0 for moving cars (the 0.5 level or the full
bound); 0.25 is the level the stopped and new cars reach, 0.5 the old single margin. A 0.1 level (in
the default lattice) serves only a few cells there, and every level adds a full set of intervals.

Measured builds on the shared 2-core VM (fused CPU kernel, no profile-band families, no accuracy
check): at load 1.5–2.8 about 12 s of solve per entry (single-level demo, 4 entries, 37–77 s; small,
11, 138 s; a three-level demo, 10 entries, 392 s at a higher load); on 17 Dec at load 15–19 the
single-level demo took 472 s and this two-level demo (7 entries, 20.6 MiB) 584 s — per-entry time
follows the load, so about 85 s for the demo at the low load. The profile-band families
(``cache.profile_families``, 8 by default) add their entries to both profiles. The default lattice
(1 m/s^2, three omega levels: 36 x 3 + 1 = 109 entries) is about 22 minutes at the low load
(estimated from the per-entry time, not built).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

__all__ = ["PROFILES", "demo_overrides", "profile_overrides", "small_overrides"]


def small_overrides() -> dict[str, Any]:
    """Config overrides of the small cache profile (evaluations on a 2-core machine)."""
    return {
        "cache.a_lattice_step_mps2": 2.0,
        "cache.omega_levels_radps": [0.25, 0.5],
        "solver.accuracy": "high",
        "solver.compile": "auto",
    }


def demo_overrides() -> dict[str, Any]:
    """Config overrides of the demo cache profile (``nabrt demo``, end-to-end tests)."""
    return {**small_overrides(), "cache.a_lattice_step_mps2": 4.0}


PROFILES = {"small": small_overrides, "demo": demo_overrides}


def profile_overrides(name: str | None, cli_overrides: Sequence[str] = ()) -> dict[str, Any]:
    """The named profile's config values less the keys that ``--cfg key=value`` sets
    (``cli_overrides``): on every command a ``--cfg`` wins over the profile, as it wins over the file
    and the environment. ``None`` or ``"default"`` is the empty profile; an unknown name is a
    ValueError."""
    from nabrt.common.config import parse_overrides

    if name in (None, "", "default"):
        return {}
    make = PROFILES.get(name)
    if make is None:
        raise ValueError(f"unknown cache profile {name!r} (known: default, {', '.join(sorted(PROFILES))})")
    mine = parse_overrides(list(cli_overrides))
    return {k: v for k, v in make().items() if k not in mine}
