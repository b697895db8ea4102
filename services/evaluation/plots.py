"""The report's figures (matplotlib, Agg backend): the paper's Fig. 1 (left, right) and Fig. 2.

- :func:`plot_breach_scatter` — relative speed against relative distance at each monitor's first
  breach (Fig. 1-right);
- :func:`plot_controllers` — the sampled human acceleration controllers (Fig. 1-left);
- :func:`plot_scene` — a pair at a few timestamps with each monitor's BRT zero level in the
  Cartesian frame (Fig. 2): the set of positions of the other car (its heading and speed kept) at
  which V < 0 for the ego, found by evaluating V on a grid of candidate positions — through the
  plain relative state for the full BRT, through the human's predicted-path Frenet frame for the
  prediction-based and negotiation-aware BRTs, with the entries each monitor used at that step;
- :func:`plot_belief` — the belief in the leader role and the kept probability mass over time.

matplotlib is imported inside the functions, so the evaluation works (without figures) when it is
not installed; :func:`available` says whether it is.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from nabrt.common.config import Config
from nabrt.common.identity import MONITORS

if TYPE_CHECKING:
    from nabrt.brt_cache.lookup import BRTSet
    from nabrt.common.logs import Log
    from nabrt.common.messages import Verdict

__all__ = [
    "available",
    "plot_breach_scatter",
    "plot_controllers",
    "plot_scene",
    "plot_belief",
    "brt_projection",
    "monitor_entries",
]

_COLORS = {"full": "tab:red", "prediction": "tab:orange", "negotiation": "tab:green"}
_MARKERS = {"full": "s", "prediction": "^", "negotiation": "o"}
_SIZES = {"full": 70, "prediction": 40, "negotiation": 16}  # nested sizes: coinciding points stay visible


def available() -> bool:
    """Whether matplotlib can be imported."""
    try:
        import matplotlib  # noqa: F401
    except ImportError:
        return False
    return True


def _pyplot():
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    return plt


def plot_breach_scatter(summary: Mapping[str, Any], path: Path) -> Path:
    """Fig. 1-right: each flagged pair at its first breach, one marker style per monitor."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(5.5, 4.2))
    for name in MONITORS:
        pts = [
            (p["monitors"][name]["rel_distance_m"], p["monitors"][name]["rel_speed_mps"])
            for p in summary["pairs"]
            if p["monitors"][name]["flagged"] and p["monitors"][name]["rel_distance_m"] is not None
        ]
        n = summary["monitors"][name]["flagged"]
        label = f"{name} ({n} flagged)"
        if pts:
            d, s = zip(*pts)
            ax.scatter(d, s, c=_COLORS[name], marker=_MARKERS[name], s=_SIZES[name], alpha=0.8, label=label)
        else:
            ax.scatter([], [], c=_COLORS[name], marker=_MARKERS[name], label=label)
    ax.set_xlabel("relative distance at first breach (m)")
    ax.set_ylabel("relative speed at first breach (m/s)")
    ax.set_title(f"First breach per monitor ({len(summary['pairs'])} pairs)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def plot_controllers(cfg: Config, path: Path, bound_mps2: tuple[float, float] | None = None) -> Path:
    """Fig. 1-left: the sampled acceleration controllers a(tau) = c0 + c1 tau + c2 tau^2."""
    from nabrt.services.negotiation.controllers import figure1_data

    data = figure1_data(cfg, bound_mps2)
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(5.5, 4.2))
    tau = np.asarray(data["times_s"])
    acc = np.asarray(data["accel_mps2"])
    for row in acc:
        ax.plot(tau, row, lw=0.6, alpha=0.5, color="tab:blue")
    lo, hi = data["bound_mps2"]
    ax.axhline(lo, color="k", lw=0.8, ls="--")
    ax.axhline(hi, color="k", lw=0.8, ls="--")
    ax.set_xlabel("tau (s)")
    ax.set_ylabel("acceleration (m/s^2)")
    ax.set_title(f"{data['n_controllers']} sampled controllers in [{lo:g}, {hi:g}] m/s^2")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def monitor_entries(
    monitor: str, prediction: Any, negotiation: Any, lattice: Any, union: Sequence[str] = ()
) -> tuple[tuple[str, ...], bool]:
    """The BRT entries a monitor uses and whether it is in the Frenet frame (the arbiter's rule).

    Missing prediction: every monitor uses the full BRT in the Cartesian frame; missing
    negotiation: the negotiation monitor uses the prediction-based entry (docs/DESIGN.md §2). A
    negotiation with entry masses (``negotiation.union = "value"``) uses the credible union the
    arbiter formed at the pair's state, ``union`` (the verdict's entries), when given.
    """
    from nabrt.services.arbiter.logic import lookup_entries, prediction_entries

    if monitor == "full" or prediction is None:
        return ("full",), False
    if monitor == "prediction" or negotiation is None or not tuple(negotiation.entries):
        return lookup_entries(prediction_entries(prediction, lattice))
    if getattr(negotiation, "entry_mass", ()) and union:
        return lookup_entries(tuple(union))
    return lookup_entries(negotiation.entries)


def brt_projection(
    brt: BRTSet,
    monitor: str,
    ego_state: Sequence[float],
    other_state: Sequence[float],
    prediction: Any,
    negotiation: Any,
    half_width_m: float = 16.0,
    n: int = 81,
    union: Sequence[str] = (),
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """World-frame grid (X, Y) of candidate other-car positions and V there (NaN outside the grid);
    ``union``: :func:`monitor_entries`'."""
    from nabrt.common.frenet import prediction_frame, relative_state_cartesian, relative_state_frenet

    ex, ey = float(ego_state[0]), float(ego_state[1])
    xs = np.linspace(ex - half_width_m, ex + half_width_m, n)
    ys = np.linspace(ey - half_width_m, ey + half_width_m, n)
    X, Y = np.meshgrid(xs, ys)
    m = X.size
    others = np.stack(
        [X.ravel(), Y.ravel(), np.full(m, float(other_state[2])), np.full(m, float(other_state[3]))], axis=1
    )
    egos = np.broadcast_to(np.asarray(ego_state[:4], dtype=np.float64), (m, 4)).copy()
    entries, frenet = monitor_entries(monitor, prediction, negotiation, brt.lattice, union)
    if frenet:
        path = prediction_frame(np.asarray(prediction.path_xy, dtype=np.float64), float(other_state[2]))
        states = np.asarray(relative_state_frenet(egos, others, path), dtype=np.float64)
    else:
        states = np.asarray(relative_state_cartesian(egos, others), dtype=np.float64)
    states = states.reshape(m, 5)
    res = brt.lookup(states.astype(np.float32), [entries], np.zeros(m, dtype=np.int32))
    v = np.asarray(res.values, dtype=np.float64).reshape(-1)
    v = np.where(np.asarray(res.in_grid, dtype=bool).reshape(-1) & np.isfinite(v), v, np.nan)
    return X, Y, v.reshape(X.shape)


def _box(ax, x, y, psi, length, width, color, label=None):
    from nabrt.common.boxes import box_corners

    c = box_corners(x, y, psi, length, width)[0]
    c = np.vstack([c, c[:1]])
    ax.fill(c[:, 0], c[:, 1], color=color, alpha=0.6, label=label)


def plot_scene(
    log: Log,
    ego: int,
    other: int,
    timestamps_ms: Sequence[int],
    brt: BRTSet,
    verdicts: Sequence[Verdict],
    predictions: Mapping[int, Mapping[int, Any]],
    negotiations: Mapping[int, Mapping[tuple[int, int], Any]],
    path: Path,
    monitors: Sequence[str] = MONITORS,
) -> Path:
    """Fig. 2: rows are monitors, columns timestamps; the BRT (V < 0) shaded, its zero level drawn."""
    plt = _pyplot()
    te, to = log.tracks[ego], log.tracks[other]
    by_t = {int(v.timestamp_ms): v for v in verdicts}
    fig, axes = plt.subplots(
        len(monitors),
        len(timestamps_ms),
        figsize=(3.6 * len(timestamps_ms), 3.4 * len(monitors)),
        squeeze=False,
    )
    for col, t in enumerate(timestamps_ms):
        ie = int(np.searchsorted(te.t_ms, t))
        io = int(np.searchsorted(to.t_ms, t))
        es = (te.x[ie], te.y[ie], te.psi[ie], te.v[ie])
        os_ = (to.x[io], to.y[io], to.psi[io], to.v[io])
        pred = predictions.get(int(t), {}).get(other)
        nego = negotiations.get(int(t), {}).get((ego, other))
        for row, name in enumerate(monitors):
            ax = axes[row][col]
            try:
                at_t = {m.monitor: m for m in by_t[int(t)].monitors} if int(t) in by_t else {}
                union = tuple(at_t[name].entries) if name in at_t else ()
                X, Y, V = brt_projection(brt, name, es, os_, pred, nego, union=union)
                if np.isfinite(V).any() and np.nanmin(V) < 0:
                    ax.contourf(
                        X,
                        Y,
                        np.where(np.isnan(V), 1.0, V),
                        levels=[-1e9, 0.0],
                        colors=[_COLORS[name]],
                        alpha=0.25,
                    )
                    ax.contour(
                        X,
                        Y,
                        np.where(np.isnan(V), 1.0, V),
                        levels=[0.0],
                        colors=[_COLORS[name]],
                        linewidths=1.2,
                    )
            except Exception as exc:  # a figure must not take the evaluation down
                ax.text(0.02, 0.02, f"no BRT: {type(exc).__name__}", transform=ax.transAxes, fontsize=7)
            ax.plot(te.x, te.y, color="tab:blue", lw=0.6, alpha=0.5)
            ax.plot(to.x, to.y, color="tab:purple", lw=0.6, alpha=0.5)
            _box(ax, es[0], es[1], es[2], te.length[ie], te.width[ie], "tab:blue", "ego")
            _box(ax, os_[0], os_[1], os_[2], to.length[io], to.width[io], "tab:purple", "other")
            if pred is not None and name != "full":
                p = np.asarray(pred.path_xy)
                ax.plot(p[:, 0], p[:, 1], color="k", lw=0.8, ls=":", label="predicted path")
            v = by_t.get(int(t))
            mv = next((m for m in v.monitors if m.monitor == name), None) if v is not None else None
            status = "breach" if mv is not None and mv.breach else "safe" if mv is not None else "?"
            ax.set_title(f"{name} t={t / 1000:.1f}s: {status}", fontsize=9)
            ax.set_xlim(es[0] - 16, es[0] + 16)
            ax.set_ylim(es[1] - 16, es[1] + 16)
            ax.set_aspect("equal")
            ax.set_xlabel("x (m)")
            ax.set_ylabel("y (m)")
            if row == 0 and col == 0:
                ax.legend(fontsize=7, loc="upper right")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path


def plot_belief(
    ego: int,
    other: int,
    negotiations: Mapping[int, Mapping[tuple[int, int], Any]],
    path: Path,
    first_breach_ms: Mapping[str, int | None] | None = None,
) -> Path:
    """The belief b(leader) and the kept probability mass per step of one pair."""
    plt = _pyplot()
    ts, bel, kept = [], [], []
    for t in sorted(negotiations):
        r = negotiations[t].get((ego, other))
        if r is None:
            continue
        ts.append(t / 1000.0)
        bel.append(float(r.belief_leader))
        kept.append(float(r.kept_mass))
    fig, ax = plt.subplots(figsize=(5.5, 3.6))
    ax.plot(ts, bel, color="tab:green", label="b(leader)")
    ax.plot(ts, kept, color="tab:gray", ls="--", label="kept mass")
    for name, t_breach in (first_breach_ms or {}).items():
        if t_breach is not None:
            ax.axvline(
                t_breach / 1000.0, color=_COLORS.get(name, "k"), lw=0.8, ls=":", label=f"{name} first breach"
            )
    ax.set_ylim(-0.02, 1.02)
    ax.set_xlabel("time (s)")
    ax.set_ylabel("probability")
    ax.set_title(f"ego {ego}, other {other}: role belief and kept mass")
    ax.legend(fontsize=7)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
