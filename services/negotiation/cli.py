"""``nabrt negotiation fit|info|controllers|demo``: fit, inspect and try the negotiation model.

* ``fit`` — maximum-entropy IRL of the reward weights and beta on the TAF-BW recordings and the
  SUMO scenarios (interacting pairs), held-out log-likelihood by recording (leave one out), written
  as a JSON card (default: the shipped one);
* ``info`` — the weights in use, their card (data, log-likelihoods), the controller sets;
* ``controllers`` — the sampled human controller set on a time grid (the paper's Fig. 1, left) as
  JSON, optionally plotted to PNG;
* ``demo`` — one synthetic merge: both roles' policies, and Algorithm 1's kept set and entries.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from nabrt.common.cli_args import add_config_args, config_from_args

__all__ = ["register"]


def register(sub) -> None:
    p = sub.add_parser(
        "negotiation",
        help="Fit and inspect the game-theoretic negotiation model",
        description="The negotiation model (paper Sec. III-B): reward fit by maximum-"
        "entropy IRL, controller sets, a demo step.",
    )
    nsub = p.add_subparsers(dest="negotiation_command", metavar="ACTION")
    nsub.required = True

    f = nsub.add_parser(
        "fit",
        help="learn reward weights and beta from recorded interacting pairs",
        description="Maximum-entropy IRL on windows of interacting pairs (both orders) of the "
        "TAF-BW recordings and the SUMO scenarios; held out by recording (leave one out, against "
        "the card in use, the defaults and the uniform policy); writes the weights card.",
    )
    f.add_argument(
        "--data",
        metavar="DIR",
        action="append",
        default=None,
        help="dataset root with recorded_trackfiles/*/vehicle_tracks_*.csv (repeatable; default: "
        "data/taf-bw and data/sumo-scenarios)",
    )
    f.add_argument(
        "--tracks",
        metavar="CSV",
        action="append",
        default=None,
        help="fit on these track files instead (repeatable)",
    )
    f.add_argument(
        "--out",
        metavar="FILE",
        default=None,
        help="card to write (default: services/negotiation/weights/taf_bw_maxent.json)",
    )
    f.add_argument("--stride-s", type=float, default=0.5, help="window start spacing (default 0.5 s)")
    f.add_argument(
        "--smooth-s",
        type=float,
        default=1.0,
        help="half-window of the speed smoothing used to derive accelerations (default 1.0 s)",
    )
    f.add_argument(
        "--all-pairs",
        action="store_true",
        help="use every co-present vehicle pair, not only interacting ones",
    )
    f.add_argument(
        "--no-cv",
        action="store_true",
        help="skip the leave-one-recording-out evaluation (the card then has no held-out figures)",
    )
    f.add_argument("--l2", type=float, default=1e-3, help="ridge on standardised features (default 1e-3)")
    f.add_argument(
        "--collision-theta",
        type=float,
        default=None,
        metavar="THETA",
        help="hold the collision feature's theta at this value instead of learning it (the SUMO "
        "scenarios' collisions identify it; TAF-BW alone cannot: then use irl.COLLISION_THETA, -50)",
    )
    add_config_args(f)
    f.set_defaults(func=_fit)

    i = nsub.add_parser("info", help="the weights in use and the controller sets")
    add_config_args(i)
    i.set_defaults(func=_info)

    c = nsub.add_parser("controllers", help="the human controller set on a time grid (Fig. 1, left)")
    c.add_argument("--out", metavar="JSON", required=True, help="write the profiles here")
    c.add_argument("--png", metavar="PNG", default=None, help="also plot them (needs matplotlib)")
    c.add_argument(
        "--bound",
        metavar="LO,HI",
        default=None,
        help="acceleration bound in m/s^2 (default: limits.a_h_mps2)",
    )
    add_config_args(c)
    c.set_defaults(func=_controllers)

    d = nsub.add_parser("demo", help="one synthetic merge: policies, kept controllers, BRT entries")
    d.add_argument("--dx-m", type=float, default=3.0, help="robot starts this far ahead (default 3 m)")
    d.add_argument("--speed-mps", type=float, default=10.0, help="both cars' speed (default 10 m/s)")
    add_config_args(d)
    d.set_defaults(func=_demo)


def _fit(args: argparse.Namespace) -> int:
    cfg = config_from_args(args)
    from nabrt.common.logs import SHIPPED_DATA, LogError, track_files
    from nabrt.services.negotiation.irl import fit_card
    from nabrt.services.negotiation.rewards import SHIPPED_WEIGHTS, WeightsError, load_weights

    try:
        if args.tracks:
            paths = track_files(args.tracks)
        else:
            roots = args.data or [SHIPPED_DATA, SHIPPED_DATA.parent / "sumo-scenarios"]
            paths = [p for r in roots for p in track_files(None, r)]
    except LogError as exc:
        print(f"nabrt negotiation fit: {exc}", file=sys.stderr)
        return 2
    out = Path(args.out) if args.out else SHIPPED_WEIGHTS
    try:
        current = load_weights(cfg)
    except WeightsError as exc:
        print(
            f"nabrt negotiation fit: the card in use cannot be read ({exc}); compared with none",
            file=sys.stderr,
        )
        current = None
    try:
        card = fit_card(
            cfg,
            paths,
            out,
            stride_s=args.stride_s,
            l2=args.l2,
            smooth_s=args.smooth_s,
            interacting=not args.all_pairs,
            collision_theta=args.collision_theta,
            baseline=current,
            cv=not args.no_cv,
        )
    except (ValueError, OSError) as exc:
        print(f"nabrt negotiation fit: {exc}", file=sys.stderr)
        return 2
    held = card["log_likelihood"]["held_out"]
    print(
        json.dumps(
            {
                "out": str(out),
                "human": card["human"],
                "beta": card["beta"],
                "desired_speed_mps": card["fit"]["desired_speed_mps"],
                "n_demos": card["data"]["n_demos"],
                "demos_per_recording": card["data"]["demos_per_recording"],
                "held_out_pooled": None if held is None else held["pooled"],
                "held_out_per_recording": None
                if held is None
                else {
                    r: {k: v["per_demo"] for k, v in row.items() if isinstance(v, dict)}
                    for r, row in held["per_recording"].items()
                },
            },
            indent=2,
        )
    )
    return 0


def _info(args: argparse.Namespace) -> int:
    cfg = config_from_args(args)
    from nabrt.services.negotiation.controllers import controller_set
    from nabrt.services.negotiation.rewards import WeightsError, load_weights

    try:
        w = load_weights(cfg)
    except WeightsError as exc:
        print(f"nabrt negotiation info: {exc}", file=sys.stderr)
        return 2
    neg = cfg.negotiation
    rs = controller_set(cfg.limits.a_r_mps2, neg.n_controllers, neg.horizon_s, neg.dt_s, neg.seed + 1)
    out = {
        "weights_source": w.source,
        "weights": w.to_dict(),
        "card": {k: v for k, v in w.card.items() if k in ("data", "fit", "log_likelihood")},
        "controllers": {
            "n": neg.n_controllers,
            "horizon_s": neg.horizon_s,
            "dt_s": neg.dt_s,
            "seed": neg.seed,
            "human": "unit set mapped onto the predicted bound ∩ "
            f"limits.a_h_mps2 {list(cfg.limits.a_h_mps2)}",
            "robot_bound_mps2": list(rs.bound_mps2),
        },
        "delta": neg.delta,
        "belief_floor": neg.belief_floor,
    }
    print(json.dumps(out, indent=2))
    return 0


def _controllers(args: argparse.Namespace) -> int:
    cfg = config_from_args(args)
    from nabrt.services.negotiation.controllers import BoundError, figure1_data

    bound = None
    if args.bound:
        try:
            lo, hi = (float(v) for v in args.bound.split(","))
            bound = (lo, hi)
        except ValueError:
            print(
                f"nabrt negotiation controllers: --bound expects LO,HI, got {args.bound!r}", file=sys.stderr
            )
            return 2
    try:
        data = figure1_data(cfg, bound)
    except BoundError as exc:
        print(f"nabrt negotiation controllers: {exc}", file=sys.stderr)
        return 2
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(data) + "\n")
    if args.png:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig, ax = plt.subplots(figsize=(4.5, 3.2), dpi=150)
        for prof in data["accel_mps2"]:
            ax.plot(data["times_s"], prof, lw=0.6, alpha=0.6)
        ax.set_xlabel("tau [s]")
        ax.set_ylabel("a [m/s^2]")
        ax.set_title(f"{data['n_controllers']} sampled acceleration controllers")
        fig.tight_layout()
        fig.savefig(args.png)
        plt.close(fig)
    print(f"wrote {out}" + (f" and {args.png}" if args.png else ""))
    return 0


def _demo(args: argparse.Namespace) -> int:
    cfg = config_from_args(args)
    import numpy as np

    from nabrt.services.negotiation.logic import HumanInput, NegotiationModel, RobotPlan

    model = NegotiationModel(cfg)
    v = args.speed_mps
    xs = np.linspace(0.0, 40.0, 41)
    human = HumanInput(
        np.stack([xs, np.zeros_like(xs)], axis=1), np.full(41, v), (-5.0, 3.0), (-0.1, 0.1), v0_mps=v
    )
    tau = np.arange(model.n_steps + 1) * model.dt_s
    plan = RobotPlan(
        tau, np.stack([args.dx_m + v * tau, 3.5 * np.clip(1 - tau / 1.5, 0, 1)], axis=1), np.full(tau.size, v)
    )
    out = model.step(model.new_pair(), 0, human, plan)
    if out.degraded:
        print(f"nabrt negotiation demo: degraded: {out.degraded}", file=sys.stderr)
        return 1
    g = out.game
    if g is None:  # not degraded, so the game was played
        print("nabrt negotiation demo: no game output", file=sys.stderr)
        return 1
    mean_a = g.controllers.profiles().mean(axis=1)
    print(
        json.dumps(
            {
                "weights": model.weights.source,
                "expected_mean_accel_mps2": {
                    "follower": float(g.p_follower @ mean_a),
                    "leader": float(g.p_leader @ mean_a),
                },
                "belief_leader": out.belief_leader,
                "kept": len(out.kept),
                "kept_mass": out.kept_mass,
                "entries": list(out.entries),
            },
            indent=2,
        )
    )
    return 0
