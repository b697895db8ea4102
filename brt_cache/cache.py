"""The on-disk BRT set: one directory per cache id, a manifest, one memory-mappable ``.npy`` per entry.

Layout::

    <cache root>/<cache id>/manifest.json
    <cache root>/<cache id>/<entry file>.npy     (float16 or float32, C order, grid shape)

The cache id is a hash of everything that determines the values (grid, car, limits, lattice,
target, horizon, scheme, CFL, store dtype, solver version), so a changed parameter gives a new
directory instead of silently reusing stale arrays. Every write is atomic (temporary file in the
same directory, fsync, rename), and the manifest is rewritten after every finished entry, so a
killed build leaves only complete, checksummed entries behind and the next build resumes.
Loading verifies the parameters and each file's sha256 and refuses a mismatch (docs/DESIGN.md §2).

float16 storage rounds every value *down* (towards -inf), so the stored tube is never smaller
than the solved one.
"""

from __future__ import annotations

import contextlib
import fcntl
import hashlib
import json
import logging
import os
import sys
import time
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from nabrt.brt_cache.grid import Grid, grid_from_config
from nabrt.brt_cache.lattice import Lattice
from nabrt.brt_cache.profile_bands import ProfileFamilies, families_from_config

if TYPE_CHECKING:
    from nabrt.common.config import Config

__all__ = [
    "FORMAT_VERSION",
    "MANIFEST",
    "CacheError",
    "atomic_write_bytes",
    "build_cache",
    "cache_dir",
    "cache_id",
    "cache_params",
    "ensure_cache",
    "entry_file",
    "entry_ids",
    "families_from_params",
    "manifest_is_complete",
    "read_manifest",
    "store_array",
    "verify_cache",
]

log = logging.getLogger(__name__)

MANIFEST = "manifest.json"
FORMAT_VERSION = 1


class CacheError(RuntimeError):
    """A BRT cache is missing, incomplete, corrupt or built for other parameters."""


def cache_params(cfg: Config) -> dict[str, Any]:
    """Every parameter the values depend on (what the cache id hashes and the manifest records)."""
    from nabrt.brt_cache.solver import ACCURACY, SOLVER_VERSION, target_spec

    grid = grid_from_config(cfg)
    lat = Lattice.from_config(cfg)
    scheme = ACCURACY[cfg.solver.accuracy]
    c = cfg.car
    target = target_spec(c)
    return {
        "format": FORMAT_VERSION,
        "solver_version": SOLVER_VERSION,
        "grid": grid.to_dict(),
        "horizon_s": cfg.grid.horizon_s,
        "car": {"l_r_m": c.l_r_m, "l_f_m": c.l_f_m},
        "target": target,
        "limits": {
            "a_r_mps2": list(cfg.limits.a_r_mps2),
            "delta_f_max_rad": cfg.limits.delta_f_max_rad,
            "a_h_mps2": list(cfg.limits.a_h_mps2),
            "omega_h_max_radps": cfg.limits.omega_h_max_radps,
            "v_max_mps": cfg.limits.v_max_mps,
            "a_lat_max_mps2": cfg.limits.a_lat_max_mps2,
        },
        "lattice": lat.to_params(),
        "scheme": {
            "accuracy": cfg.solver.accuracy,
            **scheme.to_dict(),
            "cfl": cfg.solver.cfl,
            "dissipation": "local Lax-Friedrichs, shared by all entries (widest bound)",
            "boundary": "psi periodic, others extrapolate away from zero",
            "speed_saturation": True,
        },
        "store_dtype": cfg.cache.store_dtype,
        # only with families configured, so a cache without them keeps the id it had before them
        **({"profile_bands": fam.to_params()} if (fam := families_from_config(cfg)) is not None else {}),
    }


def cache_id(params: dict[str, Any]) -> str:
    text = json.dumps(params, sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def cache_dir(cfg: Config) -> Path:
    """Where the configured cache lives (whether or not it is built)."""
    return cfg.cache_root() / cache_id(cache_params(cfg))


def entry_file(entry: str) -> str:
    """File name of an entry: ids like ``a-5.00:+3.00`` become ``a-5.00_+3.00.npy``."""
    return entry.replace(":", "_") + ".npy"


def atomic_write_bytes(path: Path, data: bytes) -> None:
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    with open(tmp, "wb") as fh:
        fh.write(data)
        fh.flush()
        os.fsync(fh.fileno())
    os.replace(tmp, path)
    _fsync_dir(path.parent)


def _fsync_dir(d: Path) -> None:
    with contextlib.suppress(OSError):
        fd = os.open(d, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)


def _round_down_f16(v: np.ndarray) -> np.ndarray:
    h = v.astype(np.float16)
    up = h.astype(np.float32) > v
    if np.any(up):
        h[up] = np.nextafter(h[up], np.float16(-np.inf))
    return h


def store_array(path: Path, values: np.ndarray, dtype: str) -> tuple[str, list[int], str]:
    """Write ``values`` as ``.npy`` atomically; returns (sha256, shape, dtype)."""
    arr = _round_down_f16(values.astype(np.float32)) if dtype == "float16" else values.astype(np.float32)
    arr = np.ascontiguousarray(arr)
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    with open(tmp, "wb") as fh:
        np.lib.format.write_array(fh, arr, allow_pickle=False)
        fh.flush()
        os.fsync(fh.fileno())
    digest = _sha256(tmp)
    os.replace(tmp, path)
    _fsync_dir(path.parent)
    return digest, list(arr.shape), str(arr.dtype)


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 22), b""):
            h.update(block)
    return h.hexdigest()


def read_manifest(directory: Path) -> dict[str, Any]:
    p = Path(directory) / MANIFEST
    try:
        data = json.loads(p.read_text())
    except FileNotFoundError:
        raise CacheError(
            f"no BRT cache at {directory} (no {MANIFEST}); build it with `nabrt brt build`"
        ) from None
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise CacheError(f"BRT cache manifest {p} is not valid JSON: {exc}") from None
    if not isinstance(data, dict) or data.get("format") != FORMAT_VERSION or "params" not in data:
        raise CacheError(f"BRT cache manifest {p} has an unknown format (expected format {FORMAT_VERSION})")
    return data


def _write_manifest(directory: Path, manifest: dict[str, Any]) -> None:
    atomic_write_bytes(directory / MANIFEST, json.dumps(manifest, indent=1, sort_keys=True).encode())


def _entry_valid(
    directory: Path, rec: dict[str, Any] | None, shape: tuple[int, ...], dtype: str, check_sha: bool
) -> bool:
    if not rec:
        return False
    p = directory / rec.get("file", "")
    if not p.is_file() or list(rec.get("shape", [])) != list(shape) or rec.get("dtype") != dtype:
        return False
    itemsize = np.dtype(dtype).itemsize
    if p.stat().st_size < int(np.prod(shape)) * itemsize:
        return False
    return not check_sha or _sha256(p) == rec.get("sha256")


def manifest_is_complete(directory: Path, params: dict[str, Any], check_sha: bool = False) -> bool:
    """Whether ``directory`` holds every entry for ``params`` (cheap unless ``check_sha``)."""
    try:
        m = read_manifest(directory)
    except CacheError:
        return False
    if m.get("params") != params or not m.get("complete"):
        return False
    shape = tuple(params["grid"]["shape"])
    return all(
        _entry_valid(directory, m.get("entries", {}).get(e), shape, params["store_dtype"], check_sha)
        for e in entry_ids(params)
    )


@contextlib.contextmanager
def _locked(directory: Path) -> Iterator[None]:
    directory.mkdir(parents=True, exist_ok=True)
    with open(directory / ".lock", "a+") as fh:
        fcntl.flock(fh.fileno(), fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(fh.fileno(), fcntl.LOCK_UN)


def _lattice_from_params(params: dict[str, Any]) -> Lattice:
    return Lattice.from_params(params["lattice"])


def families_from_params(params: dict[str, Any]) -> ProfileFamilies | None:
    """The profile-band family set a manifest records (``None``: a cache without one)."""
    p = params.get("profile_bands")
    return None if p is None else ProfileFamilies.from_params(p)


def entry_ids(params: dict[str, Any]) -> list[str]:
    """Every entry a cache with these parameters holds: the lattice's (``"full"`` among them), then the
    profile-band families' (``brt_cache.profile_bands``)."""
    fam = families_from_params(params)
    return _lattice_from_params(params).entries() + ([] if fam is None else fam.entries())


def build_cache(
    cfg,
    progress: bool = True,
    device: str | None = None,
    on_entry: Callable[[str], None] | None = None,
    backend: str = "auto",
) -> Path:
    """Build (or finish) the configured cache; entries already valid are skipped. ``backend`` is
    ``solve_brt``'s (``auto``: the fused CPU kernel on the CPU); the values do not depend on it beyond
    float32 rounding, so it is not a cache parameter."""
    from nabrt.brt_cache.solver import (
        ACCURACY,
        RelativeSystem,
        SolveStats,
        device_kind,
        estimate_bytes_per_entry,
        solve_brt,
        target_values,
    )
    from nabrt.common.dynamics import HumanBounds, robot_limits_from_config

    params = cache_params(cfg)
    cid = cache_id(params)
    directory = cfg.cache_root() / cid
    with _locked(directory):
        try:
            manifest = read_manifest(directory)
            if manifest.get("params") != params:
                raise CacheError(
                    f"{directory}: manifest parameters differ from its cache id; delete the directory"
                )
        except CacheError as exc:
            if (directory / MANIFEST).exists():
                raise
            del exc
            manifest = {
                "format": FORMAT_VERSION,
                "cache_id": cid,
                "params": params,
                "entries": {},
                "created": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
            }
            _write_manifest(directory, manifest)
        grid = Grid.from_dict(params["grid"])
        lat = _lattice_from_params(params)
        fam = families_from_params(params)
        dtype = params["store_dtype"]
        todo = [
            e
            for e in entry_ids(params)
            if not _entry_valid(directory, manifest["entries"].get(e), grid.shape, dtype, check_sha=True)
        ]
        if not todo:
            if not manifest.get("complete"):  # killed after its last entry: finish the manifest
                _finish_manifest(
                    directory, manifest, cfg, params, device or cfg.solver.device, backend, progress
                )
            return directory
        robot = robot_limits_from_config(cfg)
        bounds = {e: lat.bounds(e) for e in lat.entries()}
        bands = {}  # profile-band entries: the band's hull as the bound, the band itself in time
        if fam is not None:
            for e in fam.entries():
                bounds[e] = (fam.hull(e), fam.omega_radps)
                bands[e] = fam.band(fam.parse(e))
        humans_all = [HumanBounds.symmetric(lo, hi, om) for (lo, hi), om in bounds.values()]
        widest = HumanBounds(
            min(h.a_lo_mps2 for h in humans_all),
            max(h.a_hi_mps2 for h in humans_all),
            min(h.omega_lo_radps for h in humans_all),
            max(h.omega_hi_radps for h in humans_all),
        )
        humans = [HumanBounds.symmetric(bounds[e][0][0], bounds[e][0][1], bounds[e][1]) for e in todo]
        system = RelativeSystem(
            grid,
            cfg.car,
            robot,
            humans,
            cfg.limits.v_max_mps,
            dissipation_bounds=widest,
            bands=[bands.get(e) for e in todo],
        )
        c = params["target"]
        l_target = target_values(grid, **c)
        bar = None
        if progress:
            from tqdm import tqdm

            # entries as the unit, advanced by fractions of an entry at every step: tqdm's rate and
            # remaining time are then per entry and for the whole build
            bar = tqdm(
                total=len(todo),
                unit="entry",
                desc=f"BRT cache {cid}",
                dynamic_ncols=True,
                bar_format="{l_bar}{bar}| {n:.2f}/{total} entries [{elapsed}<{remaining}, {rate_fmt}{postfix}]",
            )
        t_chunk = [time.perf_counter()]
        written = [0]

        def step_progress(done: int, total: int) -> None:
            if bar is not None:
                bar.update(len(todo) * done / total - bar.n)
                bar.set_postfix_str(f"step {done}/{total}, {written[0]} written", refresh=False)

        def on_chunk(idx: list[int], arr: np.ndarray) -> None:
            now = time.perf_counter()
            build_s = (now - t_chunk[0]) / len(idx)
            t_chunk[0] = now
            for k, i in enumerate(idx):
                e = todo[i]
                fname = entry_file(e)
                digest, shape, dt = store_array(directory / fname, arr[k], dtype)
                (lo, hi), om = bounds[e]
                manifest["entries"][e] = {
                    "file": fname,
                    "sha256": digest,
                    "shape": shape,
                    "dtype": dt,
                    "build_s": round(build_s, 3),
                    "a_h_mps2": [lo, hi],
                    "omega_max_radps": om,
                    **({"profile_band": fam.parse(e)} if fam is not None and e in bands else {}),
                    "built_at": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
                    "min": float(arr[k].min()),
                    "unsafe_fraction": float((arr[k] < 0).mean()),
                }
                _write_manifest(directory, manifest)
                written[0] += 1
                if bar is not None:
                    bar.set_postfix_str(f"{written[0]} written")
                if on_entry is not None:
                    on_entry(e)

        dev = device or cfg.solver.device
        budget = int(cfg.solver.memory_budget_gb * 2**30)
        scheme = ACCURACY[cfg.solver.accuracy]
        # Chunks of at most _BUILD_CHUNK entries: a killed build keeps every finished chunk. All chunks
        # share the widest bound's dissipation, so chunking does not change any value.
        chunk = min(
            _BUILD_CHUNK, max(1, budget // max(1, estimate_bytes_per_entry(grid, scheme, backend="fused")))
        )
        _, stats = solve_brt(
            system,
            l_target,
            cfg.grid.horizon_s,
            scheme,
            cfl=cfg.solver.cfl,
            device=dev,
            memory_budget_bytes=budget,
            progress=step_progress,
            on_chunk=on_chunk,
            compile=cfg.solver.compile,
            threads=cfg.solver.threads,
            backend=backend,
            batch_size=chunk if device_kind(dev) == "cpu" else None,
        )
        if bar is not None:
            bar.close()
        assert isinstance(stats, SolveStats)
        manifest["solve"] = {
            "steps": stats.steps,
            "dt_s": stats.dt_s,
            "device": stats.device,
            "ns_per_node_step": round(stats.ns_per_node_step, 2),
            "last_build_wall_s": round(stats.wall_s, 2),
            "chunks": stats.batch_chunks,
            "backend": stats.backend,
            "threads": stats.threads,
        }
        _finish_manifest(directory, manifest, cfg, params, dev, backend, progress)
    return directory


#: entries solved together at most by a CPU build: the fused kernel gains nothing from a batch (4 entries of
#: 25x25x13x9x9 at first order: 13.0 s batched, 2.5 s each alone; benchmarks/bench_solver.py, load ~2), and
#: one entry per chunk makes a killed build lose at most one entry. The dissipation stays the lattice's.
_BUILD_CHUNK = 1


def _finish_manifest(
    directory: Path,
    manifest: dict[str, Any],
    cfg,
    params: dict[str, Any],
    device,
    backend: str = "auto",
    progress: bool = True,
) -> None:
    """Every entry is written: add the accuracy check (once, announced; ``cache.accuracy_check=false``
    records it as skipped) and mark the manifest complete."""
    if "accuracy_check" not in manifest:
        if not cfg.cache.accuracy_check:
            manifest["accuracy_check"] = {
                "skipped": "cache.accuracy_check=false",
                "reference_table": EXACT_TABLE,
            }
        else:
            if progress:
                print(
                    f"BRT cache {directory.name}: every entry written; checking the scheme against the exact "
                    "advection solution at this spacing (one zero-bound solve; "
                    "--cfg cache.accuracy_check=false skips it)",
                    file=sys.stderr,
                    flush=True,
                )
            manifest["accuracy_check"] = _accuracy_check(cfg, params, device, backend)
    manifest["complete"] = True
    _write_manifest(directory, manifest)


# What benchmarks/bench_solver_exact.py measured (zero bounds, disc r = 3 m, x, y in [-15, 15],
# psi 8 and speeds 5 nodes, horizon 2 s; this 2-core CPU, December 2026). "clear" leaves out
# nodes on the exact zero level set (|V_exact| < 1% of the spacing), where a sign is meaningless.
# Every manifest carries this table beside the check run on its own grid.
EXACT_TABLE: dict[str, Any] = {
    "command": "benchmarks/bench_solver_exact.py --shapes '21,21,8,5,5;31,31,8,5,5;41,41,8,5,5' --accuracies low,high",
    "columns": ["spacing_xy_m", "sign_disagreement", "tube_size_ratio_clear", "missed_clear_unsafe_fraction"],
    "low": [[1.5, 0.0205, 0.829, 0.1707], [1.0, 0.0119, 0.917, 0.0828], [0.75, 0.0068, 0.959, 0.0405]],
    "high": [[1.5, 0.0144, 0.994, 0.0084], [1.0, 0.0095, 1.000, 0.0023], [0.75, 0.0074, 1.004, 0.0002]],
    "order_mean_interior_error": {"low": 0.93, "high": 1.45},
    "hj_reachability_0.7.0_31x31x15x9x9": {
        "low_sign_disagreement": 0.018,
        "very_high_sign_disagreement": 0.003,
        "low_tube_shrink_at_1m": 0.16,
    },
}


#: the accuracy check's x, y half-extents at most: its error depends on the spacing and scheme, not on
#: how far the domain reaches, and a smaller domain keeps the check a fraction of the build
_CHECK_EXTENT_M = (15.0, 10.0)


def _check_grid(
    shape: Sequence[int], extent_x_m: float, extent_y_m: float
) -> tuple[tuple[int, ...], float, float]:
    """(shape, extent_x, extent_y) of the accuracy check: the cache's spacing on at most ±15 m x ±10 m."""
    out = list(shape)
    ext = []
    for k, (e, cap) in enumerate(zip((extent_x_m, extent_y_m), _CHECK_EXTENT_M)):
        dx = 2.0 * e / (shape[k] - 1)
        if e > cap + 1e-9:
            out[k] = max(3, round(2.0 * cap / dx) + 1)
            e = 0.5 * dx * (out[k] - 1)
        ext.append(e)
    return tuple(out), ext[0], ext[1]


def _accuracy_check(cfg, params: dict[str, Any], device, backend: str = "auto") -> dict[str, Any]:
    """The exact-solution check with this cache's spacing and scheme (one zero-bound solve)."""
    from nabrt.brt_cache.exact import exact_check

    g = params["grid"]
    t = params["target"]
    shape, ex, ey = _check_grid(tuple(g["shape"]), cfg.grid.extent_x_m, cfg.grid.extent_y_m)
    # the closed form exists for the disc and the box; the two-car target (psi-dependent octagon)
    # is checked as the disc of the reference table: the check measures the scheme at this spacing
    kind = t["kind"] if t["kind"] in ("disc", "box") else "disc"
    try:
        own = exact_check(
            shape,
            cfg.solver.accuracy,
            horizon_s=cfg.grid.horizon_s,
            extent_m=ex,
            extent_y_m=ey,
            v_max_mps=cfg.limits.v_max_mps,
            target=kind,
            radius_m=t.get("radius_m", 3.0),
            half_length_m=t.get("half_length_m", 3.5),
            half_width_m=t.get("half_width_m", 1.5),
            compile=cfg.solver.compile,
            threads=cfg.solver.threads,
            device=str(device),
            backend=backend,
            car=(cfg.car.l_r_m, cfg.car.l_f_m),
            cfl=cfg.solver.cfl,
        )
        own["extent_xy_m"] = [ex, ey]
    except Exception as exc:
        own = {"error": f"{type(exc).__name__}: {exc}"}
    return {"this_grid": own, "reference_table": EXACT_TABLE}


def ensure_cache(cfg: Config, progress: bool = True) -> Path:
    """The configured cache's directory, building it on first use; cheap when it is already complete."""
    directory = cache_dir(cfg)
    params = cache_params(cfg)
    if manifest_is_complete(directory, params):
        return directory
    return build_cache(cfg, progress=progress)


def verify_cache(directory: Path, params: dict[str, Any] | None = None) -> dict[str, Any]:
    """The manifest of a complete, uncorrupted cache; :class:`CacheError` naming what is wrong otherwise."""
    directory = Path(directory)
    m = read_manifest(directory)
    if params is not None and m["params"] != params:
        diff = [k for k in set(params) | set(m["params"]) if params.get(k) != m["params"].get(k)]
        raise CacheError(
            f"BRT cache {directory} was built for other parameters (differs in: "
            f"{', '.join(sorted(diff))}); rebuild with `nabrt brt build`"
        )
    if m.get("cache_id") != cache_id(m["params"]):
        raise CacheError(f"BRT cache {directory}: manifest cache id does not match its parameters")
    try:
        ids = entry_ids(m["params"])
    except (ValueError, KeyError, TypeError) as exc:
        raise CacheError(f"BRT cache {directory}: bad profile-band record ({exc})") from None
    shape = tuple(m["params"]["grid"]["shape"])
    for e in ids:
        rec = m.get("entries", {}).get(e)
        if rec is None:
            raise CacheError(
                f"BRT cache {directory} is incomplete: entry {e!r} missing; run `nabrt brt build`"
            )
        p = directory / rec["file"]
        if not p.is_file():
            raise CacheError(f"BRT cache {directory}: file {rec['file']} of entry {e!r} is missing")
        if list(rec["shape"]) != list(shape) or rec["dtype"] != m["params"]["store_dtype"]:
            raise CacheError(
                f"BRT cache {directory}: entry {e!r} has shape/dtype {rec['shape']}/{rec['dtype']}, "
                f"expected {list(shape)}/{m['params']['store_dtype']}"
            )
        if _sha256(p) != rec["sha256"]:
            raise CacheError(
                f"BRT cache {directory}: checksum of {rec['file']} (entry {e!r}) does not match "
                "the manifest; the file is corrupt — delete it and run `nabrt brt build`"
            )
    return m


def cache_size_bytes(directory: Path) -> int:
    return sum(p.stat().st_size for p in Path(directory).glob("*.npy"))
