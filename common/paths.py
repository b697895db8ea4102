"""Where the shipped data lives: ``data/`` beside the packages in a source checkout, the package
data ``nabrt/data`` in an installed wheel (the same relative place in both layouts)."""

from __future__ import annotations

from pathlib import Path

__all__ = ["DATA_ROOT", "TAF_BW"]

#: the shipped data sets (TAF-BW recordings and maps, the INTERACTION format sample, ...)
DATA_ROOT: Path = Path(__file__).resolve().parents[1] / "data"
#: the TAF-BW recordings and maps
TAF_BW: Path = DATA_ROOT / "taf-bw"
