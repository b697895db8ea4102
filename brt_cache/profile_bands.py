"""Profile bands: BRTs whose human acceleration follows a family of controllers in time (issue 19).

An interval BRT lets the human hold a controller's largest acceleration for the whole horizon;
a controller that brakes and then goes again is, to it, a car that accelerates throughout. Here
the human's acceleration at time t from now lies in a band [lo(t), hi(t)] that follows the
controllers' profiles a_i(t) +- m (``systems.AccelBand``, solved with the time-varying
Hamiltonian), so the BRT's worst case is the follower's actual braking, not its maximum held.

The controller set Pi is *fixed* (the paper's offline BRT per controller implies one set): the
seeded unit quadratics of the negotiation layer (``unit_coefficients``; values in [0, 1] over
[0, T]) mapped once onto the full human bound ``limits.a_h_mps2``. The predictor's bound filters
Pi online (``services.negotiation.logic.NegotiationModel.human_set``); it does not reshape it.

Pi is grouped offline into ``cache.profile_families`` families (complete linkage under the
largest pointwise profile difference, deterministic). A family's band over each of ``cache.profile_pieces`` equal time pieces is
the exact envelope of its members' quadratics over the piece, widened by
``cache.profile_margin_mps2`` (the human's deviation from its best-matching controller) and
clipped to the limits: every member's whole profile +- m lies inside its family's band, so a
kept controller maps *outward* onto its family, as an interval rounds outward onto the lattice.
The omega bound of every family entry is the physical limit ``limits.omega_h_max_radps``, the
largest bound a prediction can carry (the predictor clips its calibrated heading-rate margin to it):
a family's BRT covers every |omega_h| a fresh prediction allows, and only the acceleration is
narrowed. (Families at the lattice's default level, 0.5 rad/s, sent every car of a condition cell
whose calibrated omega margin is above 0.5, e.g. 3-8 m/s at 0.555 -> pi/6, to ``"full"``.)

Entry ids ``pb<k>.<digest>``: ``digest`` (8 hex) hashes the family set's content (bands, members,
omega), so an id made by a negotiation worker with another family set is unknown to the cache and
the arbiter falls back (docs/DESIGN.md §2). The manifest records the whole family set under
``params["profile_bands"]``. Anything the families cannot cover — a controller outside Pi, a
horizon other than the BRT's, an omega bound above the families' — maps to ``"full"``.
"""

from __future__ import annotations

import functools
import hashlib
import json
import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from nabrt.brt_cache.systems import AccelBand

if TYPE_CHECKING:
    from nabrt.common.config import Config

__all__ = [
    "PREFIX",
    "ProfileFamilies",
    "coef_from_values",
    "families_from_config",
    "fixed_coefficients",
    "group_profiles",
    "quadratic_range_on",
    "unit_coefficients",
]

PREFIX = "pb"
_SAMPLES_PER_PIECE = 4
_LATE_WEIGHT = 0.1  # the clustering's weight of an acceleration difference at the horizon (1.1 at t = 0)


# ------------------------------------------------------------------------------------------------
# the quadratic controllers (shared with services.negotiation.controllers, which re-exports them)


@functools.lru_cache(maxsize=16)
def unit_coefficients(n: int, horizon_s: float, seed: int) -> np.ndarray:
    """(n, 3) coefficients of unit profiles u(tau) in [0, 1] on [0, horizon_s] (cached, read-only).

    The first 8 are canonical (constants at the ends, the middle and 5/8, ramps, parabolas); the
    rest are drawn by rejection: values at 0, T/2, T uniform in [0, 1], kept only if the quadratic
    through them stays within [0, 1] over the whole horizon."""
    if n < 2:
        raise ValueError(f"a controller set needs at least 2 controllers, got {n}")
    if not (horizon_s > 0 and math.isfinite(horizon_s)):
        raise ValueError(f"horizon_s must be a positive number, got {horizon_s}")
    T = float(horizon_s)
    canon = [
        (0.0, 0.0, 0.0),
        (1.0, 1.0, 1.0),
        (0.5, 0.5, 0.5),
        (0.0, 0.5, 1.0),
        (1.0, 0.5, 0.0),
        (1.0, 0.0, 1.0),
        (0.0, 1.0, 0.0),
        (0.625, 0.625, 0.625),
    ]
    rng = np.random.default_rng(seed)
    vals = list(canon[:n])
    while len(vals) < n:
        cand = rng.uniform(0.0, 1.0, size=(4 * n, 3))
        coef = coef_from_values(cand, T)
        lo, hi = quadratic_range_on(coef, np.zeros(len(coef)), np.full(len(coef), T))
        ok = (lo >= -1e-12) & (hi <= 1.0 + 1e-12)
        vals.extend(map(tuple, cand[ok][: n - len(vals)]))
    coef = coef_from_values(np.asarray(vals, dtype=np.float64), T)
    coef.setflags(write=False)
    return coef


def coef_from_values(v: np.ndarray, T: float) -> np.ndarray:
    """Quadratic through (0, v0), (T/2, v1), (T, v2) -> (c0, c1, c2)."""
    v0, v1, v2 = v[:, 0], v[:, 1], v[:, 2]
    c2 = 2.0 * (v0 - 2.0 * v1 + v2) / T**2
    c1 = (v2 - v0) / T - c2 * T
    return np.stack([v0, c1, c2], axis=1)


def quadratic_range_on(coef: np.ndarray, t0: np.ndarray, t1: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Exact (min, max) of each quadratic over its own [t0, t1] (ends and, when inside, the vertex)."""
    c0, c1, c2 = coef[:, 0], coef[:, 1], coef[:, 2]
    a0 = c0 + c1 * t0 + c2 * t0 * t0
    a1 = c0 + c1 * t1 + c2 * t1 * t1
    with np.errstate(divide="ignore", invalid="ignore"):
        tv = np.where(np.abs(c2) > 1e-15, -c1 / (2.0 * np.where(c2 == 0, 1.0, c2)), t0)
    inside = (tv > t0) & (tv < t1)
    av = np.where(inside, c0 + c1 * tv + c2 * tv * tv, a0)
    return np.minimum(np.minimum(a0, a1), av), np.maximum(np.maximum(a0, a1), av)


def fixed_coefficients(n: int, horizon_s: float, seed: int, limits_mps2: tuple[float, float]) -> np.ndarray:
    """(n, 3) the fixed set Pi in m/s^2: the unit set mapped once onto the full human bound."""
    lo, hi = float(limits_mps2[0]), float(limits_mps2[1])
    coef = unit_coefficients(int(n), float(horizon_s), int(seed)) * (hi - lo)
    coef[:, 0] += lo
    return coef


# ------------------------------------------------------------------------------------------------
# families


def _piece_ranges(coef: np.ndarray, edges: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(n, P) exact min and max of each quadratic over each piece [edges[k], edges[k+1]]."""
    n, P = len(coef), len(edges) - 1
    lo = np.empty((n, P))
    hi = np.empty((n, P))
    for k in range(P):
        lo[:, k], hi[:, k] = quadratic_range_on(coef, np.full(n, edges[k]), np.full(n, edges[k + 1]))
    return lo, hi


def group_profiles(coef: np.ndarray, horizon_s: float, n_families: int, n_pieces: int) -> np.ndarray:
    """(n,) family of each controller: complete-linkage clustering under the largest pointwise
    difference of the profiles (sampled over the horizon), weighted by (T - t) / T + 0.1, so two
    members of a family differ by at most the family's diameter at every time, least where it moves
    the car most. Deterministic (ties to the lowest index). Families are numbered by their mean
    acceleration (ascending): 0 brakes hardest. Measured on the default Pi (200, [-5, 3], m = 0.5):
    the band's position spread at the horizon, integral of (T - t) (hi - lo) dt, averages 8.5 m over
    8 families (10.0 unweighted, 16 for the full bound) and 6.8 m over 16 (7.5); k-means on the
    profiles left the widest envelope of a family at 5.8 m/s^2 for 8 (complete linkage 4.75)."""
    n = len(coef)
    k = max(1, min(int(n_families), n))
    t = np.linspace(0.0, horizon_s, _SAMPLES_PER_PIECE * n_pieces + 1)
    X = coef[:, :1] + coef[:, 1:2] * t[None, :] + coef[:, 2:3] * (t * t)[None, :]
    # an acceleration difference at time t moves the car by (T - t) per unit of time by the horizon:
    # weigh the difference by it (plus a floor, so late differences still count)
    w = (horizon_s - t) / horizon_s + _LATE_WEIGHT
    C = (np.abs(X[:, None, :] - X[None, :, :]) * w[None, None, :]).max(axis=2)
    np.fill_diagonal(C, np.inf)
    members: list[list[int]] = [[i] for i in range(n)]
    active = list(range(n))
    while len(active) > k:
        sub = C[np.ix_(active, active)]
        a, b = np.unravel_index(int(np.argmin(sub)), sub.shape)
        i, j = active[min(a, b)], active[max(a, b)]
        members[i] += members[j]
        members[j] = []
        C[i, :] = np.maximum(C[i, :], C[j, :])
        C[:, i] = C[i, :]
        C[i, i] = np.inf
        active.remove(j)
    order = sorted(active, key=lambda i: (float(X[members[i]].mean()), i))
    label = np.empty(n, dtype=np.int64)
    for r, i in enumerate(order):
        label[members[i]] = r
    return label


@dataclass(frozen=True)
class ProfileFamilies:
    """A finite family of profile bands covering the fixed controller set Pi.

    ``edges_s`` (P + 1) the pieces over [0, T]; ``lo``/``hi`` (F, P) each family's band;
    ``family_of`` (n,) the family of each controller of Pi; ``omega_radps`` the entries' |omega|
    bound; ``margin_mps2`` the m each member's profile was widened by; ``limits_mps2`` the full
    human bound the bands are clipped to.
    """

    edges_s: tuple[float, ...]
    lo: np.ndarray
    hi: np.ndarray
    family_of: np.ndarray
    omega_radps: float
    margin_mps2: float
    limits_mps2: tuple[float, float]

    @functools.cached_property
    def digest(self) -> str:
        """8 hex digits over the content: what makes an id unambiguous across workers."""
        text = json.dumps(self._content(), sort_keys=True, separators=(",", ":"))
        return hashlib.sha256(text.encode()).hexdigest()[:8]

    @property
    def n_families(self) -> int:
        return int(self.lo.shape[0])

    @property
    def horizon_s(self) -> float:
        return float(self.edges_s[-1])

    def _content(self) -> dict[str, Any]:
        return {
            "edges_s": [round(float(e), 9) for e in self.edges_s],
            "lo_mps2": np.round(self.lo, 6).tolist(),
            "hi_mps2": np.round(self.hi, 6).tolist(),
            "family_of": [int(f) for f in self.family_of],
            "omega_radps": float(self.omega_radps),
            "margin_mps2": float(self.margin_mps2),
            "limits_mps2": [float(v) for v in self.limits_mps2],
        }

    def to_params(self) -> dict[str, Any]:
        """The manifest record (hashed into the cache id): the whole family set and its digest."""
        return {**self._content(), "digest": self.digest}

    @classmethod
    def from_params(cls, p: dict[str, Any]) -> ProfileFamilies:
        fam = cls(
            tuple(float(e) for e in p["edges_s"]),
            np.asarray(p["lo_mps2"], dtype=np.float64),
            np.asarray(p["hi_mps2"], dtype=np.float64),
            np.asarray(p["family_of"], dtype=np.int64),
            float(p["omega_radps"]),
            float(p["margin_mps2"]),
            (float(p["limits_mps2"][0]), float(p["limits_mps2"][1])),
        )
        if "digest" in p and p["digest"] != fam.digest:
            raise ValueError(
                f"profile-band record digest {p['digest']} does not match its content {fam.digest}"
            )
        return fam

    def entry_id(self, k: int) -> str:
        if not 0 <= int(k) < self.n_families:
            raise ValueError(f"no profile family {k} (of {self.n_families})")
        return f"{PREFIX}{int(k)}.{self.digest}"

    def entries(self) -> list[str]:
        return [self.entry_id(k) for k in range(self.n_families)]

    def parse(self, entry: str) -> int:
        """The family index of one of this set's ids; ``ValueError`` for anything else (another digest,
        an index out of range, not a band id)."""
        if not isinstance(entry, str) or not entry.startswith(PREFIX) or "." not in entry:
            raise ValueError(f"not a profile-band entry id: {entry!r}")
        k_text, digest = entry[len(PREFIX) :].split(".", 1)
        if digest != self.digest:
            raise ValueError(
                f"profile-band entry {entry!r} is of another family set (this one: {self.digest})"
            )
        if not k_text.isdigit() or not 0 <= int(k_text) < self.n_families:
            raise ValueError(f"profile-band entry {entry!r} has no family here ({self.n_families} families)")
        return int(k_text)

    def band(self, k: int) -> AccelBand:
        return AccelBand(self.edges_s, tuple(self.lo[k].tolist()), tuple(self.hi[k].tolist()))

    def hull(self, entry: str) -> tuple[float, float]:
        """(min lo, max hi) of a family's band: the interval the outside-grid bound may assume."""
        k = self.parse(entry)
        return float(self.lo[k].min()), float(self.hi[k].max())

    def entries_for(self, controllers: np.ndarray, omega_max_radps: float) -> tuple[str, ...]:
        """The families of some controllers of Pi (indices), deduplicated in first-use order; ``("full",)``
        when the omega bound is above the families' or an index is not in Pi (fail-safe)."""
        from nabrt.brt_cache.lattice import FULL

        idx = np.asarray(controllers, dtype=np.int64).reshape(-1)
        if (
            not math.isfinite(omega_max_radps)
            or omega_max_radps > self.omega_radps + 1e-9
            or idx.size == 0
            or np.any((idx < 0) | (idx >= len(self.family_of)))
        ):
            return (FULL,)
        ids = self._entry_ids
        fams = dict.fromkeys(self.family_of[idx].tolist())  # first-use order
        return tuple(ids[f] if 0 <= f < len(ids) else self.entry_id(f) for f in fams)

    @functools.cached_property
    def _entry_ids(self) -> tuple[str, ...]:
        return tuple(self.entry_id(k) for k in range(self.n_families))


def build_families(
    coef: np.ndarray,
    horizon_s: float,
    n_families: int,
    n_pieces: int,
    margin_mps2: float,
    limits_mps2: tuple[float, float],
    omega_radps: float,
) -> ProfileFamilies:
    """Group Pi (``coef`` (n, 3), m/s^2) into families and take each family's band: the exact envelope
    of its members over each piece, +- ``margin_mps2``, clipped to the limits."""
    if n_pieces < 1 or n_families < 1:
        raise ValueError("need at least one piece and one family")
    if not (margin_mps2 >= 0 and math.isfinite(margin_mps2)):
        raise ValueError(f"band margin must be finite and >= 0, got {margin_mps2}")
    edges = np.linspace(0.0, float(horizon_s), int(n_pieces) + 1)
    fam = group_profiles(coef, horizon_s, n_families, n_pieces)
    plo, phi = _piece_ranges(coef, edges)
    F = int(fam.max()) + 1
    lo = np.empty((F, n_pieces))
    hi = np.empty((F, n_pieces))
    a_lo, a_hi = float(limits_mps2[0]), float(limits_mps2[1])
    for j in range(F):
        members = fam == j
        lo[j] = np.clip(plo[members].min(axis=0) - margin_mps2, a_lo, a_hi)
        hi[j] = np.clip(phi[members].max(axis=0) + margin_mps2, a_lo, a_hi)
    return ProfileFamilies(
        tuple(float(e) for e in edges),
        lo,
        hi,
        fam,
        float(omega_radps),
        float(margin_mps2),
        (a_lo, a_hi),
    )


@functools.lru_cache(maxsize=8)
def _families_cached(
    n: int,
    horizon_s: float,
    seed: int,
    limits: tuple[float, float],
    n_families: int,
    n_pieces: int,
    margin: float,
    omega: float,
) -> ProfileFamilies:
    coef = fixed_coefficients(n, horizon_s, seed, limits)
    return build_families(coef, horizon_s, n_families, n_pieces, margin, limits, omega)


def families_from_config(cfg: Config) -> ProfileFamilies | None:
    """The configured family set, or ``None`` when there is none: ``cache.profile_families`` = 0, or
    a controller horizon other than the BRT's (a band over T cannot be solved over another horizon)."""
    c = cfg.cache
    neg = cfg.negotiation
    if int(c.profile_families) <= 0 or abs(float(neg.horizon_s) - float(cfg.grid.horizon_s)) > 1e-9:
        return None
    lim = cfg.limits.a_h_mps2
    return _families_cached(
        int(neg.n_controllers),
        float(neg.horizon_s),
        int(neg.seed),
        (float(lim[0]), float(lim[1])),
        int(c.profile_families),
        int(c.profile_pieces),
        float(c.profile_margin_mps2),
        float(cfg.limits.omega_h_max_radps),  # covers every prediction's |omega| (module docstring)
    )
