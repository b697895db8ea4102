"""Training the trajectory model (``nabrt predictor train``): seeded, reproducible, minutes on CPU.

Loss (MultiPath-style, winner takes all): for each window the mode with the smallest mean
displacement is regressed (Huber on the agent-frame coordinates), and the mode logits learn which
one that was (cross-entropy). Augmentation: mirror y with probability 1/2 (left/right turns are
the same physics), and with a map, its features are dropped for a third of the windows so that one
model serves both with and without a map (the ``map_flag`` input says which).

After training: metrics on both splits, the validation errors in acceleration and heading rate are
stored in the weights file (so the margins can be re-taken at any percentile without retraining),
and the margins at the configured percentile go into the card.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import logging
import os
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from nabrt.common.config import Config
from nabrt.common.logs import shipped_logs
from nabrt.services.predictor.dataset import Windows, concat_windows, windows_from_log
from nabrt.services.predictor.features import Inputs, subset_inputs

__all__ = [
    "train",
    "load_maps",
    "build_windows",
    "TrainSettings",
    "crossval",
    "fit_net",
    "prepare",
    "loro_summary",
    "default_logs",
    "is_simulated",
]

log = logging.getLogger(__name__)


class TrainSettings:
    """Hyper-parameters (recorded in the card)."""

    def __init__(
        self,
        *,
        epochs: int = 16,
        batch: int = 256,
        lr: float = 2e-3,
        weight_decay: float = 1e-4,
        n_modes: int = 3,
        hidden: int = 128,
        lane_hidden: int = 64,
        n_knots: int = 7,
        seed: int = 0,
        map_dropout: float = 0.33,
        mirror: float = 0.5,
        noise_m: float = 0.0,
        hist_noise_m: float = 0.12,
        noisy_fraction: float = 0.5,
        threads: int = 1,
        max_windows: int | None = None,
        stride: int = 1,
        sim_stride: int = 6,
        min_history_s: float = 0.2,
        ml_weight: float = 1.0,
    ) -> None:
        self.epochs, self.batch, self.lr, self.weight_decay = epochs, batch, lr, weight_decay
        self.n_modes, self.hidden, self.lane_hidden, self.seed = n_modes, hidden, lane_hidden, seed
        self.n_knots = n_knots
        self.map_dropout, self.mirror, self.noise_m, self.threads = map_dropout, mirror, noise_m, threads
        self.max_windows, self.stride, self.sim_stride, self.ml_weight = (
            max_windows,
            stride,
            sim_stride,
            ml_weight,
        )
        self.min_history_s = min_history_s
        self.hist_noise_m, self.noisy_fraction = hist_noise_m, noisy_fraction

    def to_dict(self) -> dict[str, Any]:
        return dict(vars(self))


def is_simulated(path: str | Path) -> bool:
    """A log whose meta_data.csv row says ``simulated: yes`` (its file kinematics are exact)."""
    from nabrt.common.logs import LogError, read_meta

    try:
        meta = read_meta(path)
    except (LogError, OSError):
        return False
    return bool(meta and meta.extra.get("simulated", "").strip().lower() == "yes")


def load_maps(paths: Sequence[str | Path], logs: Sequence[Any]) -> dict[str, Any]:
    """``{log.name: LaneMap}`` for the logs whose map is found beside them (``common.logs.find_map``)."""
    try:
        from nabrt.common.maps import load_map
    except ImportError:
        log.warning("common.maps is not available: training without map features")
        return {}
    from nabrt.common.logs import find_map, map_origin

    out: dict[str, Any] = {}
    cache: dict[str, Any] = {}
    for p, lg in zip(paths, logs):
        osm = find_map(p)
        if osm is None:
            continue
        origin = map_origin(p)
        key = f"{osm}:{origin}"
        if key not in cache:
            try:
                cache[key] = load_map(osm, origin=origin)
            except Exception as exc:  # a broken map means no map features, not no training
                log.warning("map %s could not be loaded (%s): no map features for it", osm, exc)
                cache[key] = None
        if cache[key] is not None:
            out[lg.name] = cache[key]
    return out


def build_windows(
    paths: Sequence[str | Path],
    cfg: Config,
    stride: int = 1,
    *,
    sim_stride: int = 1,
    min_history_s: float | None = None,
) -> tuple[Windows, list[Any]]:
    """All windows of the given logs and the loaded logs. Simulated logs (``is_simulated``) are read
    with their file kinematics and cut every ``stride * sim_stride`` steps (they are long, smooth and
    many: without thinning they would outweigh the recorded data ten to one)."""
    from nabrt.common.logs import load_log

    p = cfg.predictor
    logs, parts = [], []
    for path in paths:
        sim = is_simulated(path)
        lg = load_log(path, kinematics="file" if sim else "auto")
        logs.append(lg)
        st = stride * (sim_stride if sim else 1)
        parts.append(
            windows_from_log(lg, p.history_s, p.horizon_s, p.dt_s, stride=st, min_history_s=min_history_s)
        )
    return concat_windows(parts), logs


def _to_agent_targets(inputs: Inputs, future_xy: np.ndarray) -> np.ndarray:
    from nabrt.services.predictor.features import to_agent_frame

    u, w = to_agent_frame(
        future_xy[..., 0], future_xy[..., 1], inputs.anchor[:, 0], inputs.anchor[:, 1], inputs.anchor[:, 2]
    )
    return np.stack([u, w], -1).astype(np.float32)


def _fit(
    net: Any,
    inputs: Inputs,
    targets: np.ndarray,
    settings: TrainSettings,
    progress: bool,
    noisy: tuple[Inputs, np.ndarray] | None = None,
) -> list[float]:
    """Winner-takes-all training with mirror and map-dropout augmentation; with ``noisy`` (the same
    windows encoded from jittered positions, and their targets) a ``noisy_fraction`` of each batch
    is taken from those instead."""
    import torch
    from tqdm import tqdm

    g = torch.Generator().manual_seed(settings.seed)
    hist = torch.from_numpy(inputs.hist)
    lanes = torch.from_numpy(inputs.lanes)
    lane_valid = torch.from_numpy(inputs.lane_valid)
    map_flag = torch.from_numpy(inputs.map_flag)
    tgt = torch.from_numpy(targets)
    n = hist.shape[0]
    if noisy is not None:
        if noisy[0].hist.shape != inputs.hist.shape:
            raise ValueError("noisy inputs must be the same windows as the clean ones")
        hist_n, tgt_n = torch.from_numpy(noisy[0].hist), torch.from_numpy(noisy[1])
        lanes_n, lv_n = torch.from_numpy(noisy[0].lanes), torch.from_numpy(noisy[0].lane_valid)
        mf_n = torch.from_numpy(noisy[0].map_flag)
    opt = torch.optim.AdamW(net.parameters(), lr=settings.lr, weight_decay=settings.weight_decay)
    steps = settings.epochs * max(1, (n + settings.batch - 1) // settings.batch)
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=settings.lr, total_steps=steps)
    losses: list[float] = []
    bar = tqdm(range(settings.epochs), desc="predictor train", unit="epoch", disable=not progress)
    for _ in bar:
        perm = torch.randperm(n, generator=g)
        total, count = 0.0, 0
        for start in range(0, n, settings.batch):
            idx = perm[start : start + settings.batch]
            h, ln, lv, mf, y = (
                hist[idx].clone(),
                lanes[idx].clone(),
                lane_valid[idx].clone(),
                map_flag[idx].clone(),
                tgt[idx].clone(),
            )
            b = idx.shape[0]
            if noisy is not None:
                use = torch.rand(b, generator=g) < settings.noisy_fraction
                h = torch.where(use[:, None, None], hist_n[idx], h)
                y = torch.where(use[:, None, None], tgt_n[idx], y)
                ln = torch.where(use[:, None, None, None], lanes_n[idx], ln)
                lv = torch.where(use[:, None], lv_n[idx], lv)
                mf = torch.where(use, mf_n[idx], mf)
            flip = torch.rand(b, generator=g) < settings.mirror
            sign = torch.where(flip, -1.0, 1.0)
            h[..., 1] *= sign[:, None]
            h[..., 3] *= sign[:, None]
            ln[..., 1] *= sign[:, None, None]
            y[..., 1] *= sign[:, None]
            if settings.noise_m > 0:
                # tracking noise of another recording: jitter the past positions (not the origin)
                sigma = torch.rand(b, 1, 1, generator=g) * settings.noise_m
                jitter = torch.randn(b, h.shape[1], 2, generator=g) * sigma
                jitter[:, -1] = 0.0
                h[..., 0:2] += jitter
            drop = (torch.rand(b, generator=g) < settings.map_dropout) & (mf > 0)
            keep = (~drop).float()
            ln = ln * keep[:, None, None, None]
            lv = lv * keep[:, None]
            mf = mf * keep
            modes, logits = net(h, ln, lv, mf)
            dist = torch.linalg.norm(modes - y[:, None], dim=-1).mean(-1)  # (B, K)
            best = dist.argmin(dim=1)
            chosen = modes[torch.arange(b), best]
            reg = torch.nn.functional.smooth_l1_loss(chosen, y, beta=1.0)
            cls = torch.nn.functional.cross_entropy(logits, best)
            loss = reg + 0.5 * cls
            if settings.ml_weight > 0 and modes.shape[1] > 1:
                # the most probable mode feeds the bound: make it accurate too, not only the best one
                ml = modes[torch.arange(b), logits.detach().argmax(dim=1)]
                loss = loss + settings.ml_weight * torch.nn.functional.smooth_l1_loss(ml, y, beta=1.0)
            opt.zero_grad()
            loss.backward()
            torch.nn.utils.clip_grad_norm_(net.parameters(), 5.0)
            opt.step()
            sched.step()
            total += float(loss.detach()) * b
            count += b
        losses.append(total / max(count, 1))
        bar.set_postfix(loss=f"{losses[-1]:.3f}")
    return losses


def _spec_of(cfg: Config, settings: TrainSettings) -> Any:
    from nabrt.services.predictor.model import ModelSpec

    p = cfg.predictor
    return ModelSpec(
        history_steps=int(round(p.history_s / p.dt_s)) + 1,
        horizon_steps=int(round(p.horizon_s / p.dt_s)),
        dt_s=p.dt_s,
        n_modes=settings.n_modes,
        hidden=settings.hidden,
        lane_hidden=settings.lane_hidden,
        n_knots=settings.n_knots,
    )


def fit_net(
    cfg: Config,
    windows: Windows,
    inputs: Inputs,
    mask: np.ndarray,
    settings: TrainSettings,
    progress: bool,
    noisy: Inputs | None = None,
) -> tuple[Any, list[float]]:
    """A freshly seeded net trained on the windows where ``mask`` is true (``noisy``: the same windows
    encoded from jittered positions, see :func:`jitter_windows`); returns (net, losses)."""
    import torch

    from nabrt.services.predictor.model import TrajectoryNet

    torch.manual_seed(settings.seed)
    torch.set_num_threads(max(1, settings.threads))
    net = TrajectoryNet(_spec_of(cfg, settings))
    tr_in = subset_inputs(inputs, mask)
    targets = _to_agent_targets(tr_in, windows.future_xy[mask])
    noisy_pair = None
    if noisy is not None:
        nz = subset_inputs(noisy, mask)
        noisy_pair = (nz, _to_agent_targets(nz, windows.future_xy[mask]))
    losses = _fit(net, tr_in, targets, settings, progress, noisy_pair)
    net.eval()
    return net, losses


def jitter_windows(windows: Windows, sigma_max_m: float, seed: int) -> Windows:
    """The same windows with every history's positions jittered by white noise of a standard
    deviation drawn per window from [0, sigma_max_m]: the tracking noise of another recording
    (k733's positions measured about 0.06 m, k729's and the simulated ones under 0.01 m), seen
    by every derived input feature the way the service would see it."""
    from nabrt.services.predictor.features import History

    rng = np.random.default_rng(seed)
    hs = []
    for h in windows.histories:
        sd = rng.uniform(0.0, sigma_max_m)
        k = h.x.shape[0]
        hs.append(
            History(
                h.t_now_ms,
                h.dt_s,
                h.x + rng.normal(0.0, sd, k),
                h.y + rng.normal(0.0, sd, k),
                h.psi,
                h.v,
                h.track_id,
                h.agent_type,
                h.note,
            )
        )
    return dataclasses.replace(windows, histories=hs)


def zero_predictor(net: Any, cfg: Config, version: str) -> Any:
    """A Predictor around ``net`` with zero margins: its errors, not its bounds, are wanted."""
    from nabrt.services.predictor.logic import Predictor
    from nabrt.services.predictor.margins import Margins

    zero = Margins(cfg.predictor.margin_percentile, 0.0, 0.0, 0.0, 0, 0)
    return Predictor(net, {"model_version": version}, zero, cfg)


def prepare(
    cfg: Config, paths: Sequence[str | Path], settings: TrainSettings, use_map: bool = True
) -> tuple[Windows, Inputs, dict[str, Any], Inputs | None]:
    """Windows (short histories included), their encoded inputs (each with its log's map), the maps,
    and the inputs of the same windows from jittered positions (None when ``hist_noise_m`` is 0)."""
    from nabrt.services.predictor.evaluate import encode_windows

    windows, loaded = build_windows(
        paths,
        cfg,
        stride=settings.stride,
        sim_stride=settings.sim_stride,
        min_history_s=settings.min_history_s,
    )
    maps = load_maps(paths, loaded) if use_map else {}
    if settings.max_windows is not None and len(windows) > settings.max_windows:
        rng = np.random.default_rng(settings.seed)
        keep = np.zeros(len(windows), bool)
        keep[rng.choice(len(windows), settings.max_windows, replace=False)] = True
        windows = windows.subset(keep)
    noisy = None
    if settings.hist_noise_m > 0:
        noisy = encode_windows(jitter_windows(windows, settings.hist_noise_m, settings.seed + 1), maps)
    return windows, encode_windows(windows, maps), maps, noisy


def crossval(
    cfg: Config,
    windows: Windows,
    inputs: Inputs,
    settings: TrainSettings,
    *,
    folds: Sequence[tuple[str, Sequence[str]]] | None = None,
    progress: bool = False,
    with_map: bool = True,
    noisy: Inputs | None = None,
    shrink_grid: Sequence[float] | None = None,
) -> dict[str, Any]:
    """Leave-recordings-out cross-validation: per fold, a model trained on every other recording
    predicts the held-out ones. Returns ``{"folds", "per_recording", "calibration"
    (CalibrationSet), "errors" (flat held-out margin errors: a, omega, map_a, map_omega)}``."""
    from nabrt.services.predictor.calibration import CalibrationSet, collect_calibration
    from nabrt.services.predictor.dataset import loro_folds
    from nabrt.services.predictor.evaluate import evaluate_windows, per_recording_table

    recordings = list(dict.fromkeys(windows.log_name))
    folds = list(folds) if folds is not None else loro_folds(recordings)
    names = np.array(windows.log_name, dtype=object)
    seen: set[str] = set()
    plan: list[tuple[str, list[str], np.ndarray]] = []
    for fold, held_in in folds:
        held = [h for h in held_in if h in recordings]
        if not held:
            continue
        if seen & set(held):
            raise ValueError(f"fold {fold}: recordings held out twice: {sorted(seen & set(held))}")
        seen |= set(held)
        test = np.isin(names, held)
        if test.all():
            raise ValueError(f"fold {fold} leaves nothing to train on")
        plan.append((fold, held, test))
    fitted: list[tuple[str, list[str], Any, np.ndarray, float, list[float]]] = []
    for fold, held, test in plan:
        t0 = time.time()
        net, losses = fit_net(cfg, windows, inputs, ~test, settings, progress, noisy)
        fitted.append((fold, held, net, test, time.time() - t0, losses))
        log.info(
            "fold %s: %d train / %d test windows, %.0f s",
            fold,
            int((~test).sum()),
            int(test.sum()),
            fitted[-1][4],
        )
    shrink = select_shrink(cfg, windows, inputs, [(f[2], f[3]) for f in fitted], grid=shrink_grid)
    fold_rows, calib, table = [], [], {}
    errs: dict[str, list[np.ndarray]] = {"a": [], "omega": [], "map_a": [], "map_omega": []}
    for fold, held, net, test, fit_s, losses in fitted:
        net.spec = dataclasses.replace(
            net.spec, shrink_a=shrink["shrink_a"], shrink_omega=shrink["shrink_omega"]
        )
        pred = zero_predictor(net, cfg, f"loro-{fold}")
        w_te, in_te = windows.subset(test), subset_inputs(inputs, test)
        future, _, _ = pred.most_likely_xy(in_te)
        table.update(per_recording_table(pred, w_te, in_te, future))
        calib.append(collect_calibration(pred, w_te, None, recordings, inputs=in_te))
        plain = evaluate_windows(pred, w_te, inputs=_without_map(in_te))["detail"]
        errs["a"].append(plain["_e_a"])
        errs["omega"].append(plain["_e_omega"])
        if with_map:
            used = in_te.map_flag > 0
            if used.any():
                det = evaluate_windows(pred, w_te.subset(used), inputs=subset_inputs(in_te, used))["detail"]
                errs["map_a"].append(det["_e_a"])
                errs["map_omega"].append(det["_e_omega"])
        fold_rows.append(
            {
                "fold": fold,
                "held_out": held,
                "train_windows": int((~test).sum()),
                "test_windows": int(test.sum()),
                "fit_s": round(fit_s, 1),
                "final_loss": round(losses[-1], 5) if losses else None,
            }
        )
    return {
        "folds": fold_rows,
        "per_recording": table,
        "shrink": shrink,
        "calibration": CalibrationSet.concat(calib) if calib else None,
        "errors": {k: np.concatenate(v) if v else np.zeros(0) for k, v in errs.items()},
    }


#: Shrink factors tried for the acceleration and the heading-rate profiles.
SHRINK_GRID = (0.0, 0.25, 0.5, 0.75, 1.0)
#: Recordings with fewer moving windows than this do not steer the shrink (their ratio is noise).
SHRINK_MIN_WINDOWS = 30


def select_shrink(
    cfg: Config,
    windows: Windows,
    inputs: Inputs,
    fold_nets: Sequence[tuple[Any, np.ndarray]],
    grid: Sequence[float] | None = None,
) -> dict[str, Any]:
    """The (shrink_a, shrink_omega) on ``grid`` x ``grid`` that the held-out recordings favour: each
    fold's net predicts its held-out moving windows with every pair, FDE@2s per recording is compared
    with constant velocity, and the pair with the smallest worst ratio (over recordings with at least
    SHRINK_MIN_WINDOWS moving windows) wins, ties broken by the mean log ratio. This is selection on
    held-out data with two parameters; the card says so."""
    import torch

    from nabrt.services.predictor.evaluate import window_groups

    grid = tuple(grid) if grid is not None else SHRINK_GRID
    k2 = int(round(2.0 / cfg.predictor.dt_s)) - 1
    names = np.array(windows.log_name, dtype=object)
    moving = window_groups(inputs)["moving"]
    err: dict[tuple[float, float], dict[str, list[float]]] = {(a, o): {} for a in grid for o in grid}
    cv_err: dict[str, list[float]] = {}
    for net, test in fold_nets:
        m = test & moving
        if not m.any():
            continue
        sub = subset_inputs(inputs, m)
        tgt = _to_agent_targets(sub, windows.future_xy[m])[:, k2]
        cv = np.stack([sub.v0 * (k2 + 1) * cfg.predictor.dt_s, np.zeros(len(sub.v0))], -1)
        recs = names[m]
        for r, e in zip(recs, np.linalg.norm(cv - tgt, axis=-1)):
            cv_err.setdefault(r, []).append(float(e))
        with torch.inference_mode():
            t_in = [torch.from_numpy(a) for a in (sub.hist, sub.lanes, sub.lane_valid, sub.map_flag)]
            raw, logits = net.raw_profiles(*t_in)
            best = logits.argmax(dim=1)
            v0 = t_in[0][:, -1, 4]
            for a in grid:
                for o in grid:
                    acc, om = net.scale_profiles(raw, a, o)
                    xy = net.integrate(v0, acc, om)[torch.arange(len(best)), best, k2].numpy()
                    d = err[(a, o)]
                    for r, e in zip(recs, np.linalg.norm(xy - tgt, axis=-1)):
                        d.setdefault(r, []).append(float(e))
    scored = []
    for key, per in err.items():
        ratios = {
            r: float(np.mean(v)) / max(float(np.mean(cv_err[r])), 1e-9)
            for r, v in per.items()
            if len(v) >= SHRINK_MIN_WINDOWS
        }
        if not ratios:
            continue
        worst = max(ratios.values())
        mean_log = float(np.mean(np.log(list(ratios.values()))))
        scored.append((round(worst, 4), mean_log, key, ratios))
    if not scored:
        return {"shrink_a": 1.0, "shrink_omega": 1.0, "why": "no held-out recording large enough: no shrink"}
    scored.sort(key=lambda t: (t[0], t[1]))
    worst, mean_log, (a, o), _ = scored[0]
    return {
        "shrink_a": a,
        "shrink_omega": o,
        "worst_ratio_fde_2s": worst,
        "mean_log_ratio": round(mean_log, 4),
        "grid": {
            f"{k[0]:g},{k[1]:g}": {
                "worst": w,
                "mean_log": round(ml, 4),
                "per_recording": {r: round(v, 4) for r, v in sorted(rs.items())},
            }
            for w, ml, k, rs in scored
        },
        "why": f"smallest worst held-out FDE@2s ratio to CV over recordings with >= {SHRINK_MIN_WINDOWS} "
        "moving windows (ties: mean log ratio)",
    }


def loro_summary(table: dict[str, dict[str, Any]]) -> dict[str, Any]:
    """Worst and mean per-recording ratio (model / CV FDE@2s) over moving cars, and pooled FDE@2s
    per location (weighted by windows)."""
    from nabrt.services.predictor.dataset import recording_of

    ratios = {r: rows["moving"]["ratio_fde_2s"] for r, rows in table.items() if "moving" in rows}
    pooled: dict[str, dict[str, float]] = {}
    for r, rows in table.items():
        if "moving" not in rows:
            continue
        loc = recording_of(r)
        d = pooled.setdefault(loc, {"n": 0, "model": 0.0, "cv": 0.0})
        n = rows["moving"]["n"]
        d["n"] += n
        d["model"] += rows["moving"]["fde_2s"]["model"] * n
        d["cv"] += rows["moving"]["fde_2s"]["cv"] * n
    for d in pooled.values():
        d["model"] /= max(d["n"], 1)
        d["cv"] /= max(d["n"], 1)
        d["ratio"] = d["model"] / d["cv"] if d["cv"] > 0 else float("nan")
    finite = [v for v in ratios.values() if np.isfinite(v)]
    return {
        "worst_ratio_fde_2s": max(finite) if finite else float("nan"),
        "mean_ratio_fde_2s": float(np.mean(finite)) if finite else float("nan"),
        "recordings_worse_than_cv": sorted(r for r, v in ratios.items() if v > 1.0),
        "recordings_not_15pct_better": sorted(r for r, v in ratios.items() if v > 0.85),
        "pooled_by_location": pooled,
    }


def _repo_relative(path: Path) -> str:
    """A path relative to the repository root when it lies inside it (the card stays portable)."""
    root = Path(__file__).resolve().parents[2]
    p = Path(path).resolve()
    return str(p.relative_to(root)) if p.is_relative_to(root) else str(path)


def _without_map(inp: Inputs) -> Inputs:
    """The same windows encoded as if no map were given (off-map reasons come from the map: dropped)."""
    reasons = [
        "; ".join(x.strip() for x in r.split(";") if x.strip() and "off map" not in x) for r in inp.reasons
    ]
    return Inputs(
        inp.hist,
        np.zeros_like(inp.lanes),
        np.zeros_like(inp.lane_valid),
        np.zeros_like(inp.map_flag),
        inp.anchor,
        inp.v0,
        inp.hist_xy_map,
        reasons,
        inp.omega0,
    )


def _jsonable(report: dict[str, Any]) -> dict[str, Any]:
    d = dict(report)
    det = dict(d.pop("detail", {}))
    det.pop("_e_a", None)
    det.pop("_e_omega", None)
    d["detail"] = det
    return d


def train(
    cfg: Config,
    *,
    logs: Sequence[str | Path] | None = None,
    out: str | Path | None = None,
    settings: TrainSettings | None = None,
    progress: bool = True,
    use_map: bool = True,
    loro: bool = True,
) -> dict[str, Any]:
    """Train on ``logs`` (default: the repository's TAF-BW and simulated files), write ``out``
    (safetensors with the card in its metadata, plus ``<out>.json``), return the card.

    With ``loro`` (default) a leave-recordings-out cross-validation runs first: its per-recording
    table goes into the card (``loro``), its held-out errors give the margins (``margin_errors.*``)
    and the calibration set (``calib.*``). Without it (smoke runs) the margins come from the
    training windows, which the card says (``margins_from``)."""
    import torch
    from safetensors.torch import save_file

    from nabrt.services.predictor.calibration import collect_calibration
    from nabrt.services.predictor.evaluate import evaluate_windows
    from nabrt.services.predictor.logic import DEFAULT_WEIGHTS, Predictor
    from nabrt.services.predictor.margins import margins_from_errors

    settings = settings or TrainSettings()
    torch.manual_seed(settings.seed)
    np.random.seed(settings.seed)
    torch.set_num_threads(max(1, settings.threads))
    t_start = time.process_time()
    wall_start = time.time()
    paths = [Path(p) for p in (logs or default_logs())]
    if not paths:
        raise FileNotFoundError("no track files to train on")
    windows, inputs_all, maps, noisy = prepare(cfg, paths, settings, use_map)
    recordings = list(dict.fromkeys(windows.log_name))
    cv_res = None
    if loro:
        if len(recordings) < 2:
            raise ValueError("leave-recordings-out needs at least two recordings (or loro=False)")
        cv_res = crossval(
            cfg, windows, inputs_all, settings, progress=False, with_map=bool(maps), noisy=noisy
        )
    cv_wall = time.time() - wall_start
    all_m = np.ones(len(windows), bool)
    log.info(
        "training on %d windows of %d recordings, map features for %d logs",
        len(windows),
        len(recordings),
        len(maps),
    )
    net, losses = fit_net(cfg, windows, inputs_all, all_m, settings, progress, noisy)
    if cv_res is not None:
        sh = cv_res["shrink"]
        net.spec = dataclasses.replace(net.spec, shrink_a=sh["shrink_a"], shrink_omega=sh["shrink_omega"])
    spec = net.spec
    state = {k: v.detach().clone().contiguous() for k, v in net.state_dict().items()}
    model_version = (
        "traj-kin-" + hashlib.sha256(b"".join(v.numpy().tobytes() for v in state.values())).hexdigest()[:10]
    )
    pred0 = zero_predictor(net, cfg, model_version)
    if cv_res is not None:
        errs = cv_res["errors"]
        margins_from = "held-out recordings (leave-recordings-out cross-validation)"
        calib = cv_res["calibration"]
    else:
        det = evaluate_windows(pred0, windows, inputs=_without_map(inputs_all))["detail"]
        errs = {"a": det["_e_a"], "omega": det["_e_omega"], "map_a": np.zeros(0), "map_omega": np.zeros(0)}
        if maps:
            used = inputs_all.map_flag > 0
            if used.any():
                dm = evaluate_windows(pred0, windows.subset(used), inputs=subset_inputs(inputs_all, used))[
                    "detail"
                ]
                errs["map_a"], errs["map_omega"] = dm["_e_a"], dm["_e_omega"]
        margins_from = "training windows (in-sample: no cross-validation was run)"
        calib = collect_calibration(pred0, windows, None, recordings, inputs=inputs_all)
    p = cfg.predictor
    margins = margins_from_errors(errs["a"], errs["omega"], p.margin_percentile)
    margins_map = None
    if len(errs["map_a"]) and len(errs["map_omega"]):
        margins_map = margins_from_errors(errs["map_a"], errs["map_omega"], p.margin_percentile)
    pred = Predictor(net, {"model_version": model_version}, margins, cfg, margins_map)
    reports: dict[str, Any] = {"train": _jsonable(evaluate_windows(pred, windows, inputs=inputs_all))}
    if maps:
        reports["train_no_map"] = _jsonable(evaluate_windows(pred, windows, inputs=_without_map(inputs_all)))
    pct = [50.0, 80.0, 90.0, 95.0, 99.0]
    loro_card: dict[str, Any] | None = None
    if cv_res is not None:
        loro_card = {
            "folds": cv_res["folds"],
            "shrink": cv_res["shrink"],
            "per_recording": cv_res["per_recording"],
            "summary": loro_summary(cv_res["per_recording"]),
            "groups": "moving: full history, not stationary; stopped: stationary (median speed < 0.5 m/s "
            "over 0.5 s); short: a new track (part of the 1 s history unobserved)",
            "wall_time_s": round(cv_wall, 1),
        }
    card = {
        "model_version": model_version,
        "spec": spec.to_dict(),
        "data": {
            "logs": [_repo_relative(pp) for pp in paths],
            "maps": sorted({_repo_relative(Path(getattr(m, "path", k))) for k, m in maps.items()}),
            "windows": {
                "train": len(windows),
                "short_history": int((inputs_all.hist[:, :, 5].min(1) < 0.5).sum()),
            },
            "simulated_stride": settings.sim_stride,
            "licence": "TAF-BW, CC BY-NC-SA 4.0 (data/taf-bw/ATTRIBUTION.md); simulated logs: the project's own "
            "(data/sumo-scenarios/README.md)",
        },
        "split": {
            "unit": "recording",
            "rule": "leave recordings out (dataset.loro_folds): a location with <= 7 track files held out "
            "whole, a larger one split round-robin into groups of about 7 files; the shipped model is "
            "trained on every recording",
            "why": "a split by vehicle inside a recording measured memory of that recording's tracking "
            "noise (40.8% better than CV on its validation vehicles, 15% worse on an unseen recording)",
        },
        "hyper_parameters": settings.to_dict(),
        "loss_per_epoch": [round(x, 5) for x in losses],
        "metrics": reports,
        "loro": loro_card,
        "margins_from": margins_from,
        "margins": margins.to_dict(),
        "margin_version": margins.version,
        "margins_by_percentile": {
            f"{q:g}": margins_from_errors(errs["a"], errs["omega"], q).to_dict() for q in pct
        },
        "margins_map": margins_map.to_dict() if margins_map else None,
        "margin_version_map": margins_map.version if margins_map else None,
        "margins_map_by_percentile": {
            f"{q:g}": margins_from_errors(errs["map_a"], errs["map_omega"], q).to_dict() for q in pct
        }
        if margins_map
        else None,
        "calibration": {
            "windows": len(calib) if calib is not None else 0,
            "recordings": list(calib.recordings) if calib is not None else [],
            "cross_fitted": cv_res is not None,
        },
        "cpu_time_s": round(time.process_time() - t_start, 1),
        "wall_time_s": round(time.time() - wall_start, 1),
        "torch": torch.__version__,
    }
    out_path = Path(out) if out else DEFAULT_WEIGHTS
    out_path.parent.mkdir(parents=True, exist_ok=True)
    tensors = dict(state)
    tensors["margin_errors.a"] = torch.from_numpy(np.asarray(errs["a"], np.float32))
    tensors["margin_errors.omega"] = torch.from_numpy(np.asarray(errs["omega"], np.float32))
    if margins_map is not None:
        tensors["margin_errors.map_a"] = torch.from_numpy(np.asarray(errs["map_a"], np.float32))
        tensors["margin_errors.map_omega"] = torch.from_numpy(np.asarray(errs["map_omega"], np.float32))
    metadata = {"card": json.dumps(card, sort_keys=True)}
    if calib is not None:
        tensors.update({k: torch.from_numpy(v) for k, v in calib.to_tensors().items()})
        metadata.update(calib.meta())
    tmp = out_path.with_name(out_path.name + f".tmp{os.getpid()}")
    save_file(tensors, str(tmp), metadata=metadata)
    os.chmod(tmp, 0o644)
    os.replace(tmp, out_path)
    out_path.with_suffix(".json").write_text(json.dumps(card, indent=2, sort_keys=True) + "\n")
    return card


def default_logs() -> list[Path]:
    """The repository's recordings: TAF-BW (both intersections) and the simulated scenarios."""
    from nabrt.common.paths import DATA_ROOT

    sim = DATA_ROOT / "sumo-scenarios"
    return list(shipped_logs()) + (list(shipped_logs(sim)) if sim.is_dir() else [])
