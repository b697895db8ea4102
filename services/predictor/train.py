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
from nabrt.services.predictor.features import Inputs

__all__ = ["train", "load_maps", "build_windows", "TrainSettings"]

log = logging.getLogger(__name__)


class TrainSettings:
    """Hyper-parameters (recorded in the card)."""

    def __init__(
        self,
        *,
        epochs: int = 60,
        batch: int = 256,
        lr: float = 2e-3,
        weight_decay: float = 1e-5,
        n_modes: int = 3,
        hidden: int = 192,
        lane_hidden: int = 64,
        seed: int = 0,
        map_dropout: float = 0.33,
        mirror: float = 0.5,
        threads: int = 1,
        max_windows: int | None = None,
        stride: int = 1,
        ml_weight: float = 1.0,
    ) -> None:
        self.epochs, self.batch, self.lr, self.weight_decay = epochs, batch, lr, weight_decay
        self.n_modes, self.hidden, self.lane_hidden, self.seed = n_modes, hidden, lane_hidden, seed
        self.map_dropout, self.mirror, self.threads = map_dropout, mirror, threads
        self.max_windows, self.stride, self.ml_weight = max_windows, stride, ml_weight

    def to_dict(self) -> dict[str, Any]:
        return dict(vars(self))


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


def build_windows(paths: Sequence[str | Path], cfg: Config, stride: int = 1) -> tuple[Windows, list[Any]]:
    """All windows of the given logs and the loaded logs."""
    from nabrt.common.logs import load_log

    logs = [load_log(p) for p in paths]
    p = cfg.predictor
    parts = [windows_from_log(lg, p.history_s, p.horizon_s, p.dt_s, stride=stride) for lg in logs]
    return concat_windows(parts), logs


def _to_agent_targets(inputs: Inputs, future_xy: np.ndarray) -> np.ndarray:
    from nabrt.services.predictor.features import to_agent_frame

    u, w = to_agent_frame(
        future_xy[..., 0], future_xy[..., 1], inputs.anchor[:, 0], inputs.anchor[:, 1], inputs.anchor[:, 2]
    )
    return np.stack([u, w], -1).astype(np.float32)


def _fit(
    net: Any, inputs: Inputs, targets: np.ndarray, settings: TrainSettings, progress: bool
) -> list[float]:
    import torch
    from tqdm import tqdm

    g = torch.Generator().manual_seed(settings.seed)
    hist = torch.from_numpy(inputs.hist)
    lanes = torch.from_numpy(inputs.lanes)
    lane_valid = torch.from_numpy(inputs.lane_valid)
    map_flag = torch.from_numpy(inputs.map_flag)
    tgt = torch.from_numpy(targets)
    n = hist.shape[0]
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
            flip = torch.rand(b, generator=g) < settings.mirror
            sign = torch.where(flip, -1.0, 1.0)
            h[..., 1] *= sign[:, None]
            h[..., 3] *= sign[:, None]
            ln[..., 1] *= sign[:, None, None]
            y[..., 1] *= sign[:, None]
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


def _crossfit_coverage(
    net: Any, model_version: str, cfg: Config, val_w: Windows, val_in: Inputs, sub: Any
) -> dict[str, Any]:
    """Held-out coverage of the margins (no map): the validation vehicles are halved by crc32, the
    margins fit on one half and the coverage measured on the other, both ways. The coverage on the
    whole validation split is in-sample for the margins; this is the honest estimate."""
    import zlib

    from nabrt.services.predictor.dataset import recording_of
    from nabrt.services.predictor.evaluate import evaluate_windows
    from nabrt.services.predictor.logic import Predictor
    from nabrt.services.predictor.margins import Margins, margins_from_errors

    half = np.array(
        [
            zlib.crc32(f"{recording_of(n)}:{int(t)}:half".encode()) % 2
            for n, t in zip(val_w.log_name, val_w.track_id)
        ]
    )
    p = cfg.predictor
    zero = Margins(p.margin_percentile, 0.0, 0.0, 0.0, 0, 0)
    out: dict[str, Any] = {"percentile": p.margin_percentile}
    for fit, test in ((0, 1), (1, 0)):
        mf, mt = half == fit, half == test
        if not mf.any() or not mt.any():
            continue
        det = evaluate_windows(
            Predictor(net, {"model_version": model_version}, zero, cfg),
            val_w.subset(mf),
            inputs=sub(val_in, mf),
        )["detail"]
        try:
            m = margins_from_errors(det["_e_a"], det["_e_omega"], p.margin_percentile)
        except ValueError:
            continue
        rep = evaluate_windows(
            Predictor(net, {"model_version": model_version}, m, cfg), val_w.subset(mt), inputs=sub(val_in, mt)
        )
        out[f"fit_{fit}_test_{test}"] = {
            "windows_fit": int(mf.sum()),
            "windows_test": int(mt.sum()),
            "bound_coverage": rep["bound_coverage"],
            "coverage_non_degraded": rep["detail"]["coverage_non_degraded"],
            "margins": m.to_dict(),
        }
    return out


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
) -> dict[str, Any]:
    """Train on ``logs`` (default: the repository's TAF-BW files), write ``out`` (safetensors with
    the card in its metadata, plus ``<out>.json``), return the card."""
    import torch
    from safetensors.torch import save_file

    from nabrt.services.predictor.evaluate import encode_windows, evaluate_windows
    from nabrt.services.predictor.logic import DEFAULT_WEIGHTS, Predictor
    from nabrt.services.predictor.margins import margins_from_errors
    from nabrt.services.predictor.model import ModelSpec, TrajectoryNet

    settings = settings or TrainSettings()
    torch.manual_seed(settings.seed)
    np.random.seed(settings.seed)
    torch.set_num_threads(max(1, settings.threads))
    t_start = time.process_time()
    wall_start = time.time()
    paths = [Path(p) for p in (logs or shipped_logs())]
    if not paths:
        raise FileNotFoundError("no track files to train on")
    windows, loaded = build_windows(paths, cfg, stride=settings.stride)
    maps = load_maps(paths, loaded) if use_map else {}
    if settings.max_windows is not None and len(windows) > settings.max_windows:
        rng = np.random.default_rng(settings.seed)
        keep = np.zeros(len(windows), bool)
        keep[rng.choice(len(windows), settings.max_windows, replace=False)] = True
        windows = windows.subset(keep)
    inputs_all = encode_windows(windows, maps)
    is_train = windows.split == "train"
    is_val = ~is_train
    if not is_train.any() or not is_val.any():
        raise ValueError("the split left one side empty: give more tracks")
    p = cfg.predictor
    spec = ModelSpec(
        history_steps=int(round(p.history_s / p.dt_s)) + 1,
        horizon_steps=int(round(p.horizon_s / p.dt_s)),
        dt_s=p.dt_s,
        n_modes=settings.n_modes,
        hidden=settings.hidden,
        lane_hidden=settings.lane_hidden,
    )
    net = TrajectoryNet(spec)

    def sub(inp: Inputs, m: np.ndarray) -> Inputs:
        idx = np.nonzero(m)[0]
        return Inputs(
            inp.hist[idx],
            inp.lanes[idx],
            inp.lane_valid[idx],
            inp.map_flag[idx],
            inp.anchor[idx],
            inp.v0[idx],
            inp.hist_xy_map[idx],
            [inp.reasons[i] for i in idx],
            None if inp.omega0 is None else inp.omega0[idx],
        )

    tr_in = sub(inputs_all, is_train)
    targets = _to_agent_targets(tr_in, windows.future_xy[is_train])
    log.info(
        "training on %d windows (%d validation), map features for %d logs",
        int(is_train.sum()),
        int(is_val.sum()),
        len(maps),
    )
    losses = _fit(net, tr_in, targets, settings, progress)
    net.eval()

    state = {k: v.detach().clone().contiguous() for k, v in net.state_dict().items()}
    model_version = (
        "traj-mlp-" + hashlib.sha256(b"".join(v.numpy().tobytes() for v in state.values())).hexdigest()[:10]
    )
    # provisional predictor (no margins yet) to measure errors on the validation split
    from nabrt.services.predictor.margins import Margins

    zero = Margins(p.margin_percentile, 0.0, 0.0, 0.0, 0, 0)
    pred = Predictor(net, {"model_version": model_version}, zero, cfg)
    val_w = windows.subset(is_val)
    val_in = sub(inputs_all, is_val)
    # errors without map features (what a map-less service sees) and with them (where a map is used)
    val_plain = _without_map(val_in)
    det = evaluate_windows(pred, val_w, inputs=val_plain)["detail"]
    e_a, e_om = det["_e_a"], det["_e_omega"]
    margins = margins_from_errors(e_a, e_om, p.margin_percentile)
    margins_map = None
    e_a_map = e_om_map = None
    if maps:
        used = val_in.map_flag > 0
        det_m = evaluate_windows(pred, val_w.subset(used), inputs=sub(val_in, used))["detail"]
        e_a_map, e_om_map = det_m["_e_a"], det_m["_e_omega"]
        margins_map = margins_from_errors(e_a_map, e_om_map, p.margin_percentile)
    pred = Predictor(net, {"model_version": model_version}, margins, cfg, margins_map)
    crossfit = _crossfit_coverage(net, model_version, cfg, val_w, val_plain, sub)
    reports: dict[str, Any] = {}
    for name, mask in (("train", is_train), ("val", is_val)):
        w = windows.subset(mask)
        reports[name] = _jsonable(evaluate_windows(pred, w, inputs=sub(inputs_all, mask)))
        if maps:
            reports[name + "_no_map"] = _jsonable(
                evaluate_windows(pred, w, inputs=_without_map(sub(inputs_all, mask)))
            )
    pct = [50.0, 80.0, 90.0, 95.0, 99.0]
    card = {
        "model_version": model_version,
        "spec": spec.to_dict(),
        "data": {
            "logs": [_repo_relative(pp) for pp in paths],
            "maps": sorted({_repo_relative(Path(getattr(m, "path", k))) for k, m in maps.items()}),
            "windows": {"train": int(is_train.sum()), "val": int(is_val.sum())},
            "licence": "TAF-BW, CC BY-NC-SA 4.0 (data/taf-bw/ATTRIBUTION.md)",
        },
        "split": {
            "unit": "vehicle",
            "rule": "crc32('<recording>:<track_id>') % 5 == 0 -> val",
            "why": "two intersections, one of them a single file: a recording split would leave one "
            "intersection out or give a tiny validation set; hashing vehicles keeps each "
            "track on one side and both intersections on both sides",
        },
        "hyper_parameters": settings.to_dict(),
        "loss_per_epoch": [round(x, 5) for x in losses],
        "metrics": reports,
        "margins": margins.to_dict(),
        "margin_version": margins.version,
        "margins_by_percentile": {f"{q:g}": margins_from_errors(e_a, e_om, q).to_dict() for q in pct},
        "margin_crossfit": crossfit,
        "margins_map": margins_map.to_dict() if margins_map else None,
        "margin_version_map": margins_map.version if margins_map else None,
        "margins_map_by_percentile": {
            f"{q:g}": margins_from_errors(e_a_map, e_om_map, q).to_dict() for q in pct
        }
        if margins_map and e_a_map is not None and e_om_map is not None
        else None,
        "cpu_time_s": round(time.process_time() - t_start, 1),
        "wall_time_s": round(time.time() - wall_start, 1),
        "torch": torch.__version__,
    }
    out_path = Path(out) if out else DEFAULT_WEIGHTS
    out_path.parent.mkdir(parents=True, exist_ok=True)
    tensors = dict(state)
    tensors["margin_errors.a"] = torch.from_numpy(np.asarray(e_a, np.float32))
    tensors["margin_errors.omega"] = torch.from_numpy(np.asarray(e_om, np.float32))
    if margins_map is not None:
        tensors["margin_errors.map_a"] = torch.from_numpy(np.asarray(e_a_map, np.float32))
        tensors["margin_errors.map_omega"] = torch.from_numpy(np.asarray(e_om_map, np.float32))
    tmp = out_path.with_name(out_path.name + f".tmp{os.getpid()}")
    save_file(tensors, str(tmp), metadata={"card": json.dumps(card, sort_keys=True)})
    os.chmod(tmp, 0o644)
    os.replace(tmp, out_path)
    out_path.with_suffix(".json").write_text(json.dumps(card, indent=2, sort_keys=True) + "\n")
    return card
