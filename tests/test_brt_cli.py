"""`nabrt brt solve|build|info` end to end on tiny grids."""

from __future__ import annotations

import numpy as np
import pytest

from nabrt.services.cli import main

TINY_CFG = [
    "--cfg",
    "grid.shape=9,9,8,5,5",
    "--cfg",
    "cache.a_lattice_step_mps2=4",
    "--cfg",
    "solver.accuracy=low",
    "--cfg",
    "solver.compile=off",
    "--cfg",
    "solver.threads=1",
]


@pytest.mark.slow
def test_brt_solve_writes_the_value_array(tmp_path, capsys):
    out = tmp_path / "V.npy"
    rc = main(
        [
            "brt",
            "solve",
            "--shape",
            "9,9,7,5,5",
            "--horizon",
            "0.5",
            "--extent-xy",
            "15",
            "--v-max",
            "18",
            "--radius",
            "3",
            "--a-r=-4,2",
            "--delta-f=-0.3,0.3",
            "--a-h=-4,2",
            "--omega-h=-0.4,0.4",
            "--accuracy",
            "low",
            "--device",
            "cpu",
            "--compile",
            "off",
            "--out",
            str(out),
        ]
    )
    assert rc == 0
    V = np.load(out)
    assert V.shape == (9, 9, 7, 5, 5) and V.dtype == np.float32 and (V < 0).any()
    text = capsys.readouterr().out
    assert "ns per node-step" in text and "peak RSS" in text


def test_brt_solve_refuses_bad_flags(tmp_path, capsys):
    rc = main(
        ["brt", "solve", "--shape", "9,9,7,5,5", "--delta-f=-0.1,0.3", "--out", str(tmp_path / "V.npy")]
    )
    assert rc == 2 and "symmetric" in capsys.readouterr().err
    rc = main(["brt", "solve", "--shape", "9,9,7,5,5", "--horizon", "-1", "--out", str(tmp_path / "V.npy")])
    assert rc == 2


def test_brt_build_then_info(tmp_path, capsys):
    cfg = TINY_CFG + ["--cfg", f"cache.dir={tmp_path}"]
    assert main(["brt", "build", "--no-progress", *cfg]) == 0
    assert "entries" in capsys.readouterr().out
    assert main(["brt", "info", "--verify", *cfg]) == 0
    text = capsys.readouterr().out
    assert "complete: True" in text and "checksums verified" in text and "full" in text
    assert main(["brt", "info", "--path", str(tmp_path / "nothing")]) == 1


def test_cfg_wins_over_the_profile_on_brt_commands_as_on_the_stack_commands(tmp_path, capsys):
    """`nabrt brt info --profile demo --cfg k=v` reads the cache that `nabrt eval --profile demo
    --cfg k=v` uses: a ``--cfg`` beats the profile everywhere (it used to lose on the brt commands)."""
    from nabrt.brt_cache.cache import cache_dir
    from nabrt.brt_cache.profiles import demo_overrides, profile_overrides
    from nabrt.common.config import load_config

    key = "cache.a_lattice_step_mps2"
    assert key in demo_overrides() and demo_overrides()[key] != 2.0
    assert profile_overrides("demo", [f"{key}=2"]) == {k: v for k, v in demo_overrides().items() if k != key}
    assert profile_overrides("default") == {} and profile_overrides(None) == {}
    with pytest.raises(ValueError, match="unknown cache profile"):
        profile_overrides("huge")
    mine = load_config(env={}, overrides={"cache.dir": str(tmp_path), key: 2.0}, profile=demo_overrides())
    rc = main(
        ["brt", "info", "--profile", "demo", "--cfg", f"cache.dir={tmp_path}", "--cfg", f"{key}=2", "--json"]
    )
    err = capsys.readouterr().err
    assert rc == 1 and str(cache_dir(mine)) in err, err  # no cache there: the error names the path
    plain = load_config(env={}, overrides={"cache.dir": str(tmp_path)}, profile=demo_overrides())
    assert cache_dir(plain) != cache_dir(mine)
