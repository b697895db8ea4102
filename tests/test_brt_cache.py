"""The on-disk BRT cache: manifest, reuse, refusal of corrupt or mismatched files, resume after a kill."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from nabrt.brt_cache.cache import (
    CacheError,
    build_cache,
    cache_dir,
    cache_params,
    ensure_cache,
    entry_ids,
    manifest_is_complete,
    read_manifest,
    store_array,
    verify_cache,
)
from nabrt.brt_cache.lattice import Lattice
from nabrt.brt_cache.lookup import BRTSet
from nabrt.brt_cache.profiles import small_overrides

from brt_helpers import TINY, tiny_config

REPO = Path(__file__).resolve().parents[1]


def test_manifest_records_everything(tiny_cache):
    cfg, d = tiny_cache
    m = read_manifest(d)
    assert m["cache_id"] == d.name and m["complete"] is True
    assert m["params"] == cache_params(cfg)
    entries = entry_ids(cache_params(cfg))  # the lattice's, then the profile-band families'
    assert entries[: len(Lattice.from_config(cfg).entries())] == Lattice.from_config(cfg).entries()
    assert sorted(m["entries"]) == sorted(entries) and "full" in entries
    for rec in m["entries"].values():
        arr = np.load(d / rec["file"], mmap_mode="r")
        assert list(arr.shape) == rec["shape"] == list(cfg.grid.shape)
        assert rec["dtype"] == str(arr.dtype) == "float32"
        assert len(rec["sha256"]) == 64 and rec["build_s"] >= 0
    assert m["solve"]["steps"] > 0 and "accuracy_check" in m


def test_ensure_cache_reuses_a_complete_cache(tiny_cache):
    cfg, d = tiny_cache
    before = {p.name: p.stat().st_mtime_ns for p in d.glob("*.npy")}
    t0 = time.perf_counter()
    assert ensure_cache(cfg, progress=False) == d
    assert time.perf_counter() - t0 < 0.5
    assert {p.name: p.stat().st_mtime_ns for p in d.glob("*.npy")} == before


def test_cache_id_changes_with_parameters(tmp_path):
    a = tiny_config(tmp_path)
    assert cache_dir(a) != cache_dir(tiny_config(tmp_path, **{"grid.horizon_s": 1.5}))
    assert cache_dir(a) != cache_dir(tiny_config(tmp_path, **{"limits.a_r_mps2": [-4.0, 2.0]}))
    assert cache_dir(a) != cache_dir(tiny_config(tmp_path, **{"solver.accuracy": "high"}))
    assert cache_dir(a) == cache_dir(tiny_config(tmp_path, **{"solver.threads": 2}))  # not a value parameter


def _copy_cache(src: Path, dst: Path) -> Path:
    dst.mkdir(parents=True)
    for p in src.iterdir():
        if p.is_file():
            (dst / p.name).write_bytes(p.read_bytes())
    return dst


def test_corrupted_file_is_refused(tiny_cache, tmp_path):
    _, d = tiny_cache
    c = _copy_cache(d, tmp_path / d.name)
    BRTSet.open(c)  # intact copy opens
    f = c / read_manifest(c)["entries"]["full"]["file"]
    raw = bytearray(f.read_bytes())
    raw[-7] ^= 0xFF
    f.write_bytes(bytes(raw))
    with pytest.raises(CacheError, match="checksum"):
        BRTSet.open(c)
    assert not manifest_is_complete(c, read_manifest(c)["params"], check_sha=True)


def test_missing_and_truncated_files_are_refused(tiny_cache, tmp_path):
    _, d = tiny_cache
    c = _copy_cache(d, tmp_path / d.name)
    m = read_manifest(c)
    (c / m["entries"]["full"]["file"]).unlink()
    with pytest.raises(CacheError, match="missing"):
        BRTSet.open(c)
    (c / "manifest.json").write_text("{not json")
    with pytest.raises(CacheError, match="not valid JSON"):
        BRTSet.open(c)
    with pytest.raises(CacheError, match="no BRT cache"):
        BRTSet.open(tmp_path / "nowhere")


def test_mismatched_parameters_are_refused(tiny_cache, tmp_path):
    cfg, d = tiny_cache
    c = _copy_cache(d, tmp_path / d.name)
    m = read_manifest(c)
    m["params"]["horizon_s"] = 3.0
    (c / "manifest.json").write_text(json.dumps(m))
    with pytest.raises(CacheError, match="cache id"):
        BRTSet.open(c)
    # A config asking for other parameters than the directory holds is refused too.
    with pytest.raises(CacheError, match="other parameters"):
        verify_cache(d, cache_params(tiny_config(d.parent, **{"grid.horizon_s": 1.0})))


def test_float16_storage_rounds_down(tmp_path):
    v = np.random.default_rng(0).normal(size=(1000,)).astype(np.float32) * 10
    store_array(tmp_path / "x.npy", v, "float16")
    h = np.load(tmp_path / "x.npy")
    assert h.dtype == np.float16 and np.all(h.astype(np.float32) <= v)
    assert np.all(v - h.astype(np.float32) <= np.abs(v) * 2.0**-10 + 1e-7)  # at most one ulp
    assert not np.any((v < 0) & (h >= 0))  # never safe where the solve said unsafe


def test_interrupted_build_resumes(tmp_path):
    cfg = tiny_config(tmp_path)
    n = len(entry_ids(cache_params(cfg)))  # lattice and profile-band entries
    seen = []

    class Stop(Exception):
        pass

    def stop_after_two(e):
        seen.append(e)
        if len(seen) == 2:
            raise Stop

    with pytest.raises(Stop):
        build_cache(cfg, progress=False, device="cpu", on_entry=stop_after_two)
    d = cache_dir(cfg)
    m = read_manifest(d)
    assert len(m["entries"]) == 2 and not m.get("complete")
    assert not manifest_is_complete(d, cache_params(cfg))
    rebuilt = []
    build_cache(cfg, progress=False, on_entry=rebuilt.append)
    assert len(rebuilt) == n - 2 and not set(rebuilt) & set(seen)
    BRTSet.open(cfg)


def test_killed_build_process_resumes(tmp_path):
    """SIGKILL a real build process mid-way; the next build keeps its finished entries and completes."""
    cfg = tiny_config(tmp_path, **{"grid.shape": [11, 9, 8, 5, 5]})
    d = cache_dir(cfg)
    over = {**TINY, "grid.shape": [11, 9, 8, 5, 5], "cache.dir": str(tmp_path)}
    code = (
        "import sys, json; from nabrt.common.config import load_config;"
        "import nabrt.brt_cache.cache as c;"
        f"cfg = load_config(env={{}}, overrides=json.loads({json.dumps(json.dumps(over))}));"
        # the solve streams one entry per chunk; slow it down so the kill lands mid-build
        "import time; orig = c._write_manifest\n"
        "def slow(d, m):\n    orig(d, m); time.sleep(0.3 if m.get('entries') else 0)\n"
        "c._write_manifest = slow\n"
        "c.build_cache(cfg, progress=False)"
    )
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    p = subprocess.Popen([sys.executable, "-c", code], env=env, cwd=REPO)
    try:
        deadline = time.time() + 60
        while time.time() < deadline:
            try:
                if len(read_manifest(d)["entries"]) >= 1:
                    break
            except CacheError:
                pass
            time.sleep(0.05)
        os.kill(p.pid, signal.SIGKILL)
    finally:
        p.wait(timeout=30)
    done = set(read_manifest(d)["entries"])
    assert done and len(done) < len(Lattice.from_config(cfg).entries())
    referenced = {rec["file"] for rec in read_manifest(d)["entries"].values()}
    assert all(not name.startswith(".") for name in referenced)  # temporaries are never referenced
    rebuilt = []
    build_cache(cfg, progress=False, on_entry=rebuilt.append)
    assert not set(rebuilt) & done
    BRTSet.open(cfg)


def test_small_profile_is_a_valid_configuration():
    from nabrt.common.config import load_config

    cfg = load_config(env={}, overrides=small_overrides())
    assert cfg.solver.accuracy in ("low", "medium", "high")
    assert len(Lattice.from_config(cfg).entries()) <= 21  # 10 intervals x 2 omega levels + full


def test_accuracy_check_keeps_the_spacing_on_a_smaller_domain():
    from nabrt.brt_cache.cache import _check_grid

    shape, ex, ey = _check_grid((41, 29, 16, 9, 9), 30.0, 20.0)
    assert shape == (21, 15, 16, 9, 9) and (ex, ey) == (15.0, 10.0)  # 1.5 m x 1.43 m, as the cache
    assert _check_grid((21, 15, 16, 9, 9), 15.0, 10.0) == ((21, 15, 16, 9, 9), 15.0, 10.0)  # small: itself
    shape, ex, ey = _check_grid((61, 41, 8, 5, 5), 30.0, 20.0)
    assert 2 * ex / (shape[0] - 1) == pytest.approx(1.0) and 2 * ey / (shape[1] - 1) == pytest.approx(1.0)


def test_a_build_killed_after_its_last_entry_finishes_its_manifest(tmp_path):
    """Entries all written, manifest not yet complete (killed during the accuracy check): the next
    ensure_cache adds the check and the flag without solving any entry again."""
    from nabrt.brt_cache.cache import _write_manifest

    cfg = tiny_config(tmp_path)
    d = ensure_cache(cfg, progress=False)
    m = read_manifest(d)
    check = m["accuracy_check"]["this_grid"]
    assert check["target"] == "disc" and "error" not in check  # the closed form the check needs
    del m["complete"], m["accuracy_check"]
    _write_manifest(d, m)
    before = {p.name: p.stat().st_mtime_ns for p in d.glob("*.npy")}
    assert ensure_cache(cfg, progress=False) == d
    m = read_manifest(d)
    assert m["complete"] is True and "accuracy_check" in m
    assert {p.name: p.stat().st_mtime_ns for p in d.glob("*.npy")} == before


def test_accuracy_check_is_announced_and_can_be_skipped(tmp_path, capsys):
    """The check after the last entry says what it does on stderr; ``cache.accuracy_check=false``
    records it as skipped (the cache id is the same: the check is no cache parameter)."""
    cfg = tiny_config(tmp_path / "a")
    skipped = tiny_config(tmp_path / "b", **{"cache.accuracy_check": False})
    assert cache_params(cfg) == cache_params(skipped)
    build_cache(skipped, progress=True)
    assert "checking the scheme" not in capsys.readouterr().err
    m = read_manifest(cache_dir(skipped))
    assert m["complete"] is True and "this_grid" not in m["accuracy_check"]
    assert m["accuracy_check"]["skipped"] == "cache.accuracy_check=false"
    build_cache(cfg, progress=True)
    err = capsys.readouterr().err
    assert "checking the scheme against the exact advection solution" in err
    assert "error" not in read_manifest(cache_dir(cfg))["accuracy_check"]["this_grid"]
