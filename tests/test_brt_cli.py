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
