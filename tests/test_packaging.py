"""The wheel: one ``nabrt`` namespace in site-packages, the demo's data inside, and it runs from there."""

from __future__ import annotations

import shutil
import subprocess
import sys
import tomllib
import zipfile
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
FOLDER_OF = {
    "nabrt": "nabrt",
    "nabrt.common": "common",
    "nabrt.brt_cache": "brt_cache",
    "nabrt.services": "services",
    "nabrt.data": "data",
}


def test_packages_list_matches_the_tree() -> None:
    """Every folder with an ``__init__.py`` is in pyproject's package list (else the wheel lacks it)."""
    setup = tomllib.loads((REPO / "pyproject.toml").read_text())["tool"]["setuptools"]
    assert setup["package-dir"] == FOLDER_OF
    found = set()
    for package, folder in FOLDER_OF.items():
        for init in (REPO / folder).rglob("__init__.py"):
            rel = init.parent.relative_to(REPO / folder)
            if "__pycache__" not in rel.parts:
                found.add(".".join([package, *rel.parts]))
    assert sorted(setup["packages"]) == sorted(found)


@pytest.fixture(scope="module")
def wheel(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The wheel built from a copy of the files git knows (as a fresh clone has them): a checkout's
    leftover ``*.egg-info/SOURCES.txt`` would otherwise add files the package-data rules miss."""
    out = tmp_path_factory.mktemp("wheel")
    listed = subprocess.run(
        ["git", "ls-files", "--cached", "--others", "--exclude-standard"],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=60,
    )
    source = REPO
    if listed.returncode == 0:
        source = tmp_path_factory.mktemp("source")
        for rel in listed.stdout.splitlines():
            if (REPO / rel).is_file():
                (source / rel).parent.mkdir(parents=True, exist_ok=True)
                shutil.copy2(REPO / rel, source / rel)
    built = subprocess.run(
        [sys.executable, "-m", "pip", "wheel", "--no-deps", "-q", "-w", str(out), str(source)],
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert built.returncode == 0, built.stderr[-3000:]
    (path,) = out.glob("nabrt-*.whl")
    return path


@pytest.mark.slow
def test_wheel_installs_one_namespace_with_the_demo_data(wheel: Path) -> None:
    names = zipfile.ZipFile(wheel).namelist()
    top = {n.split("/")[0] for n in names}
    assert {t for t in top if not t.endswith(".dist-info")} == {"nabrt"}
    for needed in (
        "nabrt/data/taf-bw/recorded_trackfiles/k729_2022-03-16/vehicle_tracks_011.csv",
        "nabrt/data/taf-bw/maps/k729_2022-03-16.osm",
        "nabrt/data/taf-bw/ATTRIBUTION.md",
        "nabrt/services/predictor/weights/model.safetensors",
        "nabrt/services/predictor/weights/model.json",
        "nabrt/services/negotiation/weights/taf_bw_maxent.json",
    ):
        assert needed in names, needed
    scripts = zipfile.ZipFile(wheel).read(next(n for n in names if n.endswith("entry_points.txt"))).decode()
    assert "nabrt = nabrt.services.cli:main" in scripts


@pytest.mark.slow
def test_installed_wheel_runs_from_site_packages(wheel: Path, tmp_path: Path) -> None:
    """Installed without the source tree (another cwd, the wheel's files first on the path): the
    package, its data, the predictor's weights and the CLI resolve inside the install."""
    target = tmp_path / "site"
    inst = subprocess.run(
        [sys.executable, "-m", "pip", "install", "--no-deps", "-q", "--target", str(target), str(wheel)],
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert inst.returncode == 0, inst.stderr[-3000:]
    assert not any((target / n).exists() for n in ("common", "services", "brt_cache", "data"))
    code = (
        "import nabrt, pathlib; from nabrt.services.predictor.logic import Predictor; "
        "t, m = nabrt.demo_log(); Predictor.load(cfg=nabrt.load_config()); "
        "print(pathlib.Path(nabrt.__file__).parent, t.is_file() and m.is_file())"
    )
    env = {"PYTHONPATH": str(target), "PATH": "/usr/bin:/bin", "HOME": str(tmp_path)}
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, cwd=tmp_path, env=env, timeout=300
    )
    assert out.returncode == 0, out.stderr[-3000:]
    where, ok = out.stdout.split()
    assert Path(where) == target / "nabrt" and ok == "True"
    cli = subprocess.run(
        [sys.executable, "-m", "nabrt", "--version"],
        capture_output=True,
        text=True,
        cwd=tmp_path,
        env=env,
        timeout=120,
    )
    assert cli.returncode == 0 and cli.stdout.startswith("nabrt "), cli.stderr
