"""`nabrt brt`: solve one BRT to a file, build the configured BRT cache, show what a cache holds."""

from __future__ import annotations

import argparse
import sys

from nabrt.common.cli_args import add_config_args, config_from_args

__all__ = ["register"]


def _pair(text: str) -> tuple[float, float]:
    try:
        lo, hi = (float(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected LO,HI (two numbers), got {text!r}") from None
    if not lo <= hi:
        raise argparse.ArgumentTypeError(f"expected LO <= HI, got {text!r}")
    return lo, hi


def _shape(text: str) -> tuple[int, ...]:
    try:
        shape = tuple(int(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected 5 comma-separated integers, got {text!r}") from None
    if len(shape) != 5 or min(shape) < 3:
        raise argparse.ArgumentTypeError(f"expected 5 integers >= 3, got {text!r}")
    return shape


def _profile_overrides(args) -> dict:
    """The ``--profile``'s values less those ``--cfg`` sets (``brt_cache.profiles.profile_overrides``)."""
    from nabrt.brt_cache.profiles import profile_overrides

    return profile_overrides(getattr(args, "profile", None), getattr(args, "cfg", None) or [])


def register(sub) -> None:
    p = sub.add_parser(
        "brt",
        help="Solve, build and inspect BRT caches",
        description="The offline HJ reachability layer: solve BRTs (torch level-set solver), "
        "build the on-disk BRT set, and inspect it.",
    )
    bsub = p.add_subparsers(dest="brt_command", metavar="SUBCOMMAND")
    bsub.required = True

    s = bsub.add_parser(
        "solve",
        help="solve one BRT and write V at tau = -horizon as float32 .npy",
        description="Solve one BRT of the relative car dynamics. Omitted flags come from the "
        "configuration (docs/DESIGN.md §1.1 defaults). Nodes are placed as "
        "hj_reachability places them (both ends on x, y, speeds; psi in [-pi, pi) periodic).",
    )
    s.add_argument("--shape", type=_shape, help="grid nodes, e.g. 31,31,15,9,9 (default grid.shape)")
    s.add_argument("--horizon", type=float, help="horizon in seconds (default grid.horizon_s)")
    s.add_argument(
        "--extent-xy", type=float, help="x_rel and y_rel in [-E, E] (default grid.extent_x_m/extent_y_m)"
    )
    s.add_argument("--v-max", type=float, help="speeds in [0, V] (default limits.v_max_mps)")
    s.add_argument("--radius", type=float, help="disc target of this radius (default: the configured target)")
    s.add_argument("--a-r", type=_pair, help="robot acceleration LO,HI m/s^2")
    s.add_argument("--delta-f", type=_pair, help="robot steering LO,HI rad (symmetric)")
    s.add_argument("--a-h", type=_pair, help="human acceleration LO,HI m/s^2")
    s.add_argument("--omega-h", type=_pair, help="human yaw rate LO,HI rad/s")
    s.add_argument(
        "--a-lat-max",
        type=float,
        help="robot lateral-acceleration limit m/s^2, 0 = none (default limits.a_lat_max_mps2)",
    )
    s.add_argument(
        "--accuracy",
        choices=("low", "medium", "high"),
        help="low: first order/RK1; medium: ENO2/RK2; high: WENO3/RK3 (default solver.accuracy)",
    )
    s.add_argument("--device", choices=("auto", "cpu", "cuda"), help="default solver.device")
    s.add_argument(
        "--compile",
        choices=("auto", "on", "off"),
        help="torch.compile the step of the torch path (CUDA; systems without a fused kernel); the CPU "
        "default is the fused compiled kernel, which this does not change (default solver.compile)",
    )
    s.add_argument("--out", required=True, help="output .npy file")
    add_config_args(s)
    s.set_defaults(func=_solve)

    b = bsub.add_parser(
        "build",
        help="build (or finish) the configured BRT cache, with a progress bar",
        description="Build every lattice entry and the full-bound BRT of the configured cache; "
        "valid entries are skipped, so a killed build resumes.",
    )
    b.add_argument("--device", choices=("auto", "cpu", "cuda"), help="default solver.device")
    b.add_argument(
        "--profile",
        choices=("default", "small", "demo"),
        default="default",
        help="small: 2 m/s^2 lattice (29 entries); demo: 4 m/s^2 (15 entries) — brt_cache.profiles",
    )
    b.add_argument("--no-progress", action="store_true", help="no progress bar")
    b.add_argument(
        "--no-accuracy-check",
        action="store_true",
        help="skip the exact-solution check after the build (same as --cfg cache.accuracy_check=false)",
    )
    add_config_args(b)
    b.set_defaults(func=_build)

    i = bsub.add_parser(
        "info",
        help="show what a BRT cache holds",
        description="Print the cache directory, its parameters and entries. Without --path, "
        "the configured cache.",
    )
    i.add_argument("--path", help="a cache directory (default: the configured cache)")
    i.add_argument("--profile", choices=("default", "small", "demo"), default="default")
    i.add_argument("--verify", action="store_true", help="also verify every checksum")
    i.add_argument("--json", action="store_true", help="print the manifest as JSON")
    add_config_args(i)
    i.set_defaults(func=_info)


def _solve(args) -> int:
    import resource
    import time

    import numpy as np

    from nabrt.brt_cache.grid import relative_grid
    from nabrt.brt_cache.solver import (
        ACCURACY,
        RelativeSystem,
        solve_brt,
        target_spec,
        target_values,
    )
    from nabrt.common.dynamics import HumanBounds, RobotLimits

    cfg = config_from_args(args)
    shape = args.shape or cfg.grid.shape
    horizon = cfg.grid.horizon_s if args.horizon is None else args.horizon
    ex = cfg.grid.extent_x_m if args.extent_xy is None else args.extent_xy
    ey = cfg.grid.extent_y_m if args.extent_xy is None else args.extent_xy
    v_max = cfg.limits.v_max_mps if args.v_max is None else args.v_max
    a_r = args.a_r or cfg.limits.a_r_mps2
    a_h = args.a_h or cfg.limits.a_h_mps2
    if args.delta_f is not None:
        if abs(args.delta_f[0] + args.delta_f[1]) > 1e-12:
            print("nabrt brt solve: --delta-f must be symmetric (LO = -HI)", file=sys.stderr)
            return 2
        delta_max = args.delta_f[1]
    else:
        delta_max = cfg.limits.delta_f_max_rad
    om = args.omega_h or (-cfg.limits.omega_h_max_radps, cfg.limits.omega_h_max_radps)
    for name, val in (("--horizon", horizon), ("--extent-xy", ex), ("--v-max", v_max)):
        if not (val > 0 and np.isfinite(val)):
            print(f"nabrt brt solve: {name} must be a positive number, got {val}", file=sys.stderr)
            return 2
    if args.radius is not None and not args.radius > 0:
        print("nabrt brt solve: --radius must be positive", file=sys.stderr)
        return 2
    try:
        a_lat = cfg.limits.a_lat_max_mps2 if args.a_lat_max is None else args.a_lat_max
        robot = RobotLimits(a_r[0], a_r[1], delta_max, a_lat)
        human = HumanBounds(a_h[0], a_h[1], om[0], om[1])
        grid = relative_grid(shape, ex, ey, v_max)
    except ValueError as exc:
        print(f"nabrt brt solve: {exc}", file=sys.stderr)
        return 2
    if args.radius is not None:
        l_target = target_values(grid, "disc", radius_m=args.radius)
    else:
        l_target = target_values(grid, **target_spec(cfg.car))
    accuracy = args.accuracy or cfg.solver.accuracy
    system = RelativeSystem(grid, cfg.car, robot, [human], v_max)
    try:
        V, stats = solve_brt(
            system,
            l_target,
            horizon,
            ACCURACY[accuracy],
            cfl=cfg.solver.cfl,
            device=args.device or cfg.solver.device,
            compile=args.compile or cfg.solver.compile,
            threads=cfg.solver.threads,
            memory_budget_bytes=int(cfg.solver.memory_budget_gb * 2**30),
        )
    except RuntimeError as exc:
        print(f"nabrt brt solve: {exc}", file=sys.stderr)
        return 2
    assert V is not None  # no on_chunk: the values are returned
    t0 = time.perf_counter()
    np.save(args.out, V[0].astype(np.float32), allow_pickle=False)
    rss_gb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20
    print(
        f"grid {'x'.join(map(str, grid.shape))} ({grid.n_nodes} nodes), accuracy {accuracy}, device {stats.device}"
    )
    print(
        f"backend {stats.backend}{f' ({stats.threads} threads)' if stats.threads else ''}, "
        f"steps {stats.steps} (dt {stats.dt_s:.5f} s), wall {stats.wall_s:.2f} s, "
        f"{stats.ns_per_node_step:.1f} ns per node-step, peak RSS {rss_gb:.2f} GB"
    )
    print(
        f"unsafe fraction {(V[0] < 0).mean():.4f}, min V {V[0].min():.3f}; wrote {args.out} "
        f"({time.perf_counter() - t0:.2f} s)"
    )
    return 0


def _build(args) -> int:
    import time

    from nabrt.brt_cache.cache import build_cache, cache_size_bytes, read_manifest

    extra = _profile_overrides(args)
    if args.no_accuracy_check:
        extra["cache.accuracy_check"] = False
    cfg = config_from_args(args, **extra)
    t0 = time.perf_counter()
    try:
        d = build_cache(cfg, progress=not args.no_progress, device=args.device)
    except RuntimeError as exc:
        print(f"nabrt brt build: {exc}", file=sys.stderr)
        return 2
    m = read_manifest(d)
    print(
        f"cache {m['cache_id']} at {d}: {len(m['entries'])} entries, "
        f"{cache_size_bytes(d) / 2**20:.1f} MiB, {time.perf_counter() - t0:.1f} s"
    )
    return 0


def _info(args) -> int:
    import json
    from pathlib import Path

    from nabrt.brt_cache.cache import (
        CacheError,
        cache_dir,
        cache_size_bytes,
        read_manifest,
        verify_cache,
    )

    cfg = config_from_args(args, **_profile_overrides(args))
    d = Path(args.path) if args.path else cache_dir(cfg)
    try:
        m = verify_cache(d) if args.verify else read_manifest(d)
    except CacheError as exc:
        print(f"nabrt brt info: {exc}", file=sys.stderr)
        return 1
    if args.json:
        print(json.dumps(m, indent=1, sort_keys=True))
        return 0
    p = m["params"]
    g = p["grid"]
    print(f"cache {m['cache_id']} at {d}")
    print(
        f"  grid {'x'.join(map(str, g['shape']))} over lo {g['lo']} hi {g['hi']} (periodic {g['periodic']})"
    )
    print(
        f"  horizon {p['horizon_s']} s, target {p['target']}, scheme {p['scheme']['accuracy']} "
        f"({p['scheme']['space']}, RK{p['scheme']['rk']}, CFL {p['scheme']['cfl']}), store {p['store_dtype']}"
    )
    print(
        f"  lattice points {p['lattice']['a_points_mps2']}, omega margin {p['lattice']['omega_margin_radps']}"
    )
    print(
        f"  complete: {bool(m.get('complete'))}; {len(m['entries'])} entries, "
        f"{cache_size_bytes(d) / 2**20:.1f} MiB{'; checksums verified' if args.verify else ''}"
    )
    for e in sorted(m["entries"]):
        r = m["entries"][e]
        print(
            f"    {e:16s} {r['file']:22s} unsafe {r.get('unsafe_fraction', float('nan')):.4f}  "
            f"built {r['built_at']} in {r['build_s']:.1f} s"
        )
    return 0
