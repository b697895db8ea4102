"""SUMO outputs (floating-car data, collision report) to INTERACTION-format track files.

Rules (also in ``SCENARIOS.md``):

- SUMO's ``x, y`` is the middle of a vehicle's front bumper and ``angle`` its heading in degrees
  clockwise from north; a track's ``x, y`` is the middle of the vehicle, ``L/2`` behind the front
  along the heading, and ``psi_rad = pi/2 - angle`` (wrapped to [-pi, pi)); ``vx, vy`` are the speed
  along the heading; ``length, width`` the vehicle's vType.
- The log keeps the frames in ``[warmup_s, warmup_s + seconds)``, with ``timestamp_ms`` counted from
  the first of them (so a network filled during the warm-up starts the log) and ``frame_id`` =
  ``timestamp_ms / 100 + 1``.
- Track ids are 1, 2, ... in the order vehicles first appear in the log (ties by SUMO id).
"""

from __future__ import annotations

import math
import xml.etree.ElementTree as ET
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

__all__ = [
    "Trajectory",
    "Collision",
    "read_fcd",
    "read_collisions",
    "to_trajectories",
    "write_tracks_csv",
    "write_meta_csv",
    "CSV_HEADER",
    "ConvertError",
]

CSV_HEADER = "track_id,frame_id,timestamp_ms,agent_type,x,y,vx,vy,psi_rad,length,width"


class ConvertError(ValueError):
    """A SUMO output file cannot be read; the message names the file."""


@dataclass(frozen=True)
class Trajectory:
    """One vehicle at 10 Hz in the log's frame (the same attribute names as ``common.logs.Track``)."""

    track_id: int
    sumo_id: str
    t_ms: np.ndarray
    x: np.ndarray
    y: np.ndarray
    psi: np.ndarray
    v: np.ndarray
    length: np.ndarray
    width: np.ndarray
    lanes: tuple[str, ...] = ()  # SUMO lane per sample (empty for hand-built tracks)
    agent_type: str = "car"


@dataclass(frozen=True)
class Collision:
    """One row of SUMO's collision output."""

    time_s: float
    collider: str
    victim: str
    kind: str  # SUMO's type: "collision" (on a lane), "junction", "frontal", ...
    lane: str


def read_fcd(path: str | Path) -> dict[str, dict[str, list]]:
    """Per SUMO vehicle id: lists ``t, x, y, angle, speed, lane`` from an FCD file."""
    path = Path(path)
    out: dict[str, dict[str, list]] = {}
    t = None
    try:
        for event, el in ET.iterparse(path, events=("start", "end")):
            if event == "start" and el.tag == "timestep":
                t = float(el.attrib["time"])
            elif event == "end" and el.tag == "vehicle":
                a = el.attrib
                rec = out.setdefault(
                    a["id"], {"t": [], "x": [], "y": [], "angle": [], "speed": [], "lane": []}
                )
                rec["t"].append(t)
                rec["x"].append(float(a["x"]))
                rec["y"].append(float(a["y"]))
                rec["angle"].append(float(a["angle"]))
                rec["speed"].append(float(a["speed"]))
                rec["lane"].append(a.get("lane", ""))
                el.clear()
            elif event == "end" and el.tag == "timestep":
                el.clear()
    except (ET.ParseError, KeyError, ValueError, TypeError) as e:
        raise ConvertError(f"{path}: not a SUMO FCD file: {e}") from None
    return out


def read_collisions(path: str | Path) -> list[Collision]:
    path = Path(path)
    try:
        root = ET.parse(path).getroot()
        return [
            Collision(
                float(c.attrib["time"]),
                c.attrib["collider"],
                c.attrib["victim"],
                c.attrib.get("type", ""),
                c.attrib.get("lane", ""),
            )
            for c in root.iter("collision")
        ]
    except (ET.ParseError, KeyError, ValueError) as e:
        raise ConvertError(f"{path}: not a SUMO collision file: {e}") from None


def to_trajectories(
    fcd: dict[str, dict[str, list]],
    sizes: dict[str, tuple[float, float]],
    warmup_s: float,
    seconds: float,
    step_s: float = 0.1,
) -> list[Trajectory]:
    """Tracks of the log window (rules in the module docstring); ``sizes``: SUMO id -> (length, width)."""
    lo, hi = round(warmup_s / step_s), round((warmup_s + seconds) / step_s)
    step_ms = round(step_s * 1000)
    firsts = []
    pieces = {}
    for sid, rec in fcd.items():
        k = np.rint(np.asarray(rec["t"]) / step_s).astype(np.int64)
        sel = (k >= lo) & (k < hi)
        if not sel.any():
            continue
        if sid not in sizes:
            raise ConvertError(f"vehicle {sid!r} has no size")
        pieces[sid] = (k, sel)
        firsts.append((int(k[sel][0]), sid))
    out = []
    for n, (_, sid) in enumerate(sorted(firsts), start=1):
        k, sel = pieces[sid]
        rec = fcd[sid]
        length, width = sizes[sid]
        ang = np.radians(np.asarray(rec["angle"], dtype=np.float64)[sel])
        fx, fy = np.asarray(rec["x"], dtype=np.float64)[sel], np.asarray(rec["y"], dtype=np.float64)[sel]
        x, y = fx - 0.5 * length * np.sin(ang), fy - 0.5 * length * np.cos(ang)
        psi = (0.5 * math.pi - ang + math.pi) % (2.0 * math.pi) - math.pi
        m = int(sel.sum())
        # at the track file's precision, so that the truth is a function of the file
        x, y, psi = np.round(x, 2), np.round(y, 2), np.round(psi, 3)
        out.append(
            Trajectory(
                n,
                sid,
                (k[sel] - lo) * step_ms,
                x,
                y,
                psi,
                np.round(np.asarray(rec["speed"], dtype=np.float64)[sel], 2),
                np.full(m, length),
                np.full(m, width),
                tuple(np.asarray(rec["lane"], dtype=object)[sel].tolist()),
            )
        )
    return out


def _num(v: float, digits: int) -> str:
    """Fixed decimals without a negative zero."""
    text = f"{v:.{digits}f}"
    return text[1:] if text.startswith("-") and not text.strip("-0.") else text


def write_tracks_csv(path: str | Path, tracks: list[Trajectory]) -> Path:
    """The INTERACTION track file (rows sorted by time, then track id; fixed decimals)."""
    path = Path(path)
    rows = []
    for tr in tracks:
        vx, vy = tr.v * np.cos(tr.psi), tr.v * np.sin(tr.psi)
        for i in range(tr.t_ms.shape[0]):
            t = int(tr.t_ms[i])
            rows.append(
                (
                    t,
                    tr.track_id,
                    f"{tr.track_id},{t // 100 + 1},{t},{tr.agent_type},{_num(tr.x[i], 2)},{_num(tr.y[i], 2)},"
                    f"{_num(vx[i], 2)},{_num(vy[i], 2)},{_num(tr.psi[i], 3)},{tr.length[i]:.2f},{tr.width[i]:.2f}",
                )
            )
    rows.sort(key=lambda r: (r[0], r[1]))
    path.parent.mkdir(parents=True, exist_ok=True)
    text = CSV_HEADER + "\n" + "".join(r[2] + "\n" for r in rows)
    path.write_text(text)
    return path


def write_meta_csv(path: str | Path, rows: Sequence[Mapping[str, object]]) -> Path:
    """``meta_data.csv`` in the TAF-BW layout (``id, frameRate_hz, locationId, ..., originLat, originLon``)."""
    cols = [
        "id",
        "frameRate_hz",
        "locationId",
        "speedLimit_kmh",
        "duration",
        "originLat",
        "originLon",
        "simulated",
        "simulator",
        "seed",
    ]
    path = Path(path)
    lines = [",".join(cols)] + [",".join(str(r.get(c, "")) for c in cols) for r in rows]
    path.write_text("\n".join(lines) + "\n")
    return path
