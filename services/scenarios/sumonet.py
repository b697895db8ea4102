"""SUMO network files (``*.net.xml``) as lanes and lane-to-lane links: what the map writer needs.

A lane is its centre polyline (``shape``), its width (SUMO's default 3.2 m when absent) and whether it
lies inside a junction (SUMO's internal lanes, ids starting with ``:``). Links follow SUMO's
``<connection>`` elements: ``from_lane -> via`` when the connection has an internal lane, else
``from_lane -> to_lane``; the internal lanes' own connections continue the chain (an internal lane
split at an internal junction gives two links), so the links are the lane graph that vehicles
drive along.
"""

from __future__ import annotations

import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path

import numpy as np

__all__ = ["SumoLane", "SumoNet", "NetError", "parse_net", "DEFAULT_WIDTH_M"]

DEFAULT_WIDTH_M = 3.2
MAX_NET_BYTES = 64 * 1024 * 1024


class NetError(ValueError):
    """A SUMO network file cannot be read; the message names the file."""


@dataclass(frozen=True)
class SumoLane:
    id: str
    shape: np.ndarray  # (N, 2) centre line, metres
    width_m: float
    internal: bool
    speed_mps: float


@dataclass(frozen=True)
class SumoNet:
    lanes: dict[str, SumoLane]
    links: tuple[tuple[str, str], ...]  # (from lane, to lane), sorted, unique


def _shape(text: str, where: str) -> np.ndarray:
    try:
        pts = np.array([[float(c) for c in p.split(",")[:2]] for p in text.split()], dtype=np.float64)
    except ValueError:
        raise NetError(f"{where}: bad shape {text[:60]!r}") from None
    if pts.ndim != 2 or pts.shape[0] < 2 or not np.isfinite(pts).all():
        raise NetError(f"{where}: a lane shape needs >= 2 finite points")
    return pts


def parse_net(path: str | Path) -> SumoNet:
    """Lanes and links of a SUMO network file (``NetError`` for anything malformed)."""
    path = Path(path)
    if not path.is_file():
        raise NetError(f"{path}: no such network file")
    if path.stat().st_size > MAX_NET_BYTES:
        raise NetError(f"{path}: larger than {MAX_NET_BYTES} bytes")
    try:
        root = ET.parse(path).getroot()
    except ET.ParseError as e:
        raise NetError(f"{path}: not valid XML: {e}") from None
    if root.tag != "net":
        raise NetError(f"{path}: root element is <{root.tag}>, expected <net>")
    lanes: dict[str, SumoLane] = {}
    for edge in root.iter("edge"):
        internal = edge.attrib.get("function") == "internal"
        if edge.attrib.get("function") not in (None, "internal", "normal"):
            continue  # walking areas, crossings
        for lane in edge.iter("lane"):
            lid = lane.attrib.get("id")
            if not lid or "shape" not in lane.attrib:
                raise NetError(f"{path}: edge {edge.attrib.get('id')} has a lane without id or shape")
            try:
                width = float(lane.attrib.get("width", DEFAULT_WIDTH_M))
                speed = float(lane.attrib.get("speed", "13.89"))
            except ValueError:
                raise NetError(f"{path}: lane {lid}: bad width or speed") from None
            if not width > 0:
                raise NetError(f"{path}: lane {lid}: width must be > 0")
            lanes[lid] = SumoLane(
                lid, _shape(lane.attrib["shape"], f"{path}: lane {lid}"), width, internal, speed
            )
    links = set()
    for c in root.iter("connection"):
        try:
            src = f"{c.attrib['from']}_{int(c.attrib['fromLane'])}"
            dst = f"{c.attrib['to']}_{int(c.attrib['toLane'])}"
        except (KeyError, ValueError):
            raise NetError(f"{path}: malformed <connection> {c.attrib}") from None
        nxt = c.attrib.get("via") or dst
        if src in lanes and nxt in lanes:
            links.add((src, nxt))
    if not lanes:
        raise NetError(f"{path}: no lanes")
    return SumoNet(lanes, tuple(sorted(links)))
