"""Quantal response, the observation model (eq. 9), the belief update (eq. 8), Algorithm 1 and the
least conservative credible union.

Pure functions on arrays; :mod:`services.negotiation.logic` strings them together per pair.
"""

from __future__ import annotations

import math

import numpy as np

__all__ = ["quantal_response", "closest_controller", "update_belief", "algorithm1", "credible_union"]


def quantal_response(q: np.ndarray) -> np.ndarray:
    """P(pi) ∝ exp(q) over the last axis (q already includes beta); numerically stable."""
    z = q - q.max(axis=-1, keepdims=True)
    e = np.exp(z)
    return e / e.sum(axis=-1, keepdims=True)


def closest_controller(accel_at_obs: np.ndarray, observed_mps2: np.ndarray) -> int:
    """Eq. 9's argmin_pi d(pi, xi): d = sum of squared differences at the observation times.

    ``accel_at_obs`` (K, J): each controller evaluated at the J observation offsets; ``observed``
    (J,). Ties go to the lowest index (deterministic).
    """
    d = accel_at_obs - observed_mps2[None, :]
    return int(np.argmin((d * d).sum(axis=1)))


def update_belief(b_leader: float, z_leader: float, z_follower: float, floor: float) -> float:
    """Eq. 8: b(theta) ∝ Z(xi | theta) b(theta), then clipped to [floor, 1 - floor].

    The floor keeps the belief able to recover when the human changes role (or a few observations
    were unlucky). If both likelihoods vanish the belief is left as it was.
    """
    bl = z_leader * b_leader
    bf = z_follower * (1.0 - b_leader)
    tot = bl + bf
    if not (tot > 0 and math.isfinite(tot)):
        return b_leader
    b = bl / tot
    return float(min(max(b, floor), 1.0 - floor))


def algorithm1(p: np.ndarray, delta: float) -> tuple[np.ndarray, float]:
    """Algorithm 1: controllers in descending probability until their mass reaches ``delta``.

    Returns (indices kept, in the order added; their mass). The prefix stops at the first index
    where the running mass is >= delta, so dropping any kept controller (the last one added is the
    least likely) falls below delta: the set is minimal. At least one controller is always kept
    (as in the paper's loop, even for delta <= 0: an empty union would verify nothing). With ``delta >= total mass`` (e.g. 1.0
    and float round-off) every controller is kept, as the paper says for Delta = 1.
    """
    p = np.asarray(p, dtype=np.float64)
    order = np.argsort(-p, kind="stable")
    csum = np.cumsum(p[order])
    hit = np.nonzero(csum >= delta)[0]
    n = int(hit[0]) + 1 if hit.size else p.size
    return order[:n], float(csum[n - 1]) if n else 0.0


def credible_union(values: np.ndarray, mass: np.ndarray, delta: float) -> np.ndarray:
    """The least conservative union of probability >= ``delta``: its entries, safest first.

    ``values`` (F,) each entry's BRT value at the pair's state (larger = safer; NaN counts as -inf),
    ``mass`` (F,) the probability that the human's controller lies in each entry (normalised here).
    Algorithm 1 fills the union with the most probable controllers; any set of mass >= delta holds
    the human's controller with that probability, and the union's value is its least member's. So
    the largest union value any such set reaches is got by taking the entries safest first until
    their mass reaches ``delta``: the indices returned (into ``values``), the last of them the entry
    that decides the value, never below the value of Algorithm 1's union of the same entries. Ties
    in value go to the lower index; zero-mass entries are never taken; with ``delta`` above the total
    (round-off) every entry of positive mass is.
    """
    v = np.asarray(values, dtype=np.float64).reshape(-1)
    m = np.asarray(mass, dtype=np.float64).reshape(-1)
    if v.size == 0 or v.shape != m.shape:
        raise ValueError(f"need one mass per value, got {v.shape} and {m.shape}")
    if not (np.isfinite(m).all() and (m >= 0).all() and m.sum() > 0):
        raise ValueError("masses must be finite, >= 0 and not all zero")
    live = np.flatnonzero(m > 0)  # an entry the human cannot be in never decides
    v = np.where(np.isnan(v[live]), -np.inf, v[live])
    order = live[np.lexsort((live, -v))]  # safest first, ties by index
    csum = np.cumsum(m[order]) / m.sum()
    hit = np.nonzero(csum >= delta - 1e-12)[0]
    return order[: int(hit[0]) + 1 if hit.size else order.size]
