"""Recorded traffic logs in the INTERACTION dataset's track format (the pairs we verify are in
``common.pairs``).

A log file is a CSV with one row per agent and timestamp. Columns are found by name, in any order
(the TAF-BW k729 files use ``vx,vy,psi_rad,length,width,time,x,y`` order and add a ``time`` column);
unknown columns are ignored. Required: ``track_id, timestamp_ms, agent_type, x, y``. Optional:
``frame_id, vx, vy, psi_rad, length, width`` (INTERACTION pedestrian files have no heading or size).

What the reader does, and why:

- Every present value must be a finite number (integers for ids and timestamps); a bad row raises
  :class:`LogError` naming the file and the line, never a half-loaded log.
- ``agent_type`` is compared case-insensitively and stored lower-case (``"Car"`` -> ``"car"``).
- Rows are sorted by time per track. Two rows of one track with the same timestamp (k733 has a few)
  are merged by averaging their positions; the merge is reported in :attr:`Log.issues`.
- Gaps: a step in a track longer than ``gap_factor`` times the log's nominal frame interval splits the
  track into segments (:attr:`Track.segments`); speeds are never differenced across a gap, and
  pair windows never span one. Gaps in the whole log (no agent at all) are in :attr:`Log.gaps_ms`.
- Kinematics: speed and heading are derived from the positions by a local linear fit over
  ``+-half_window_s`` (1 s: a smoothed derivative that does not lag), per segment. A car slower than
  ``stationary_mps`` keeps the heading it last had while moving (or the first one it will have), since
  the direction of position jitter means nothing. With ``kinematics="auto"`` (default) a log keeps
  the file's ``vx, vy, psi_rad`` only when they agree with the positions for every vehicle track:
  the 90th percentile of ``|hypot(vx, vy) - v_derived|`` is at most ``max_speed_mismatch_mps``
  (1.0), the 90th percentile of the heading difference while moving faster than 2 m/s at most
  ``max_heading_mismatch_rad`` (0.3), and no file speed exceeds ``max_plausible_mps`` (45);
  otherwise, or when a column is missing, every track of the log uses the derived values (one
  source per log, so all its tracks are smoothed alike). ``"file"`` / ``"derive"`` force either.
  :attr:`Track.kinematics` says which was used. Measured on the shipped data: k733's file
  velocities fail (file speeds up to 40.9 m/s; 129 of 132 tracks disagree), and 55 of the 150 k729
  vehicle tracks disagree (so 15 of the 25 k729 files, 127 of 150 tracks, are derived); the
  INTERACTION sample keeps its file values. With the 1 s window the derived accelerations of k733 have 1st/99th percentiles of
  -4.6/5.0 m/s^2 (-9.6/10.3 with 0.5 s: the positions are noisy) and its speeds stay below 20 m/s.
"""

from __future__ import annotations

import csv
import math
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Protocol, overload

import numpy as np

from nabrt.common.identity import log_name_of
from nabrt.common.messages import AgentState
from nabrt.common.paths import TAF_BW

__all__ = [
    "LogError",
    "Track",
    "TrackLike",
    "Log",
    "RecordingMeta",
    "VEHICLE_TYPES",
    "load_log",
    "read_meta",
    "find_map",
    "map_origin",
    "wrap_angle",
    "shipped_logs",
    "track_files",
]

#: the repository's copy of the TAF-BW recordings (training, tests, the demo)
SHIPPED_DATA = TAF_BW


def shipped_logs(root: str | Path | None = None) -> list[Path]:
    """Every ``recorded_trackfiles/*/vehicle_tracks_*.csv`` under ``root`` (default: the repository's
    TAF-BW copy); for another layout, every CSV under it except ``meta_data.csv``."""
    base = Path(root) if root else SHIPPED_DATA
    files = sorted(base.glob("recorded_trackfiles/*/vehicle_tracks_*.csv"))
    if not files:
        files = [f for f in sorted(base.glob("**/*.csv")) if f.name != "meta_data.csv"]
    return files


def track_files(tracks: Sequence[str | Path] | None, root: str | Path | None = None) -> list[Path]:
    """The track files a command works on: ``tracks`` if given, else :func:`shipped_logs` of ``root``;
    ``LogError`` naming what is missing."""
    paths = [Path(p) for p in tracks] if tracks else shipped_logs(root)
    missing = [p for p in paths if not p.is_file()]
    if missing or not paths:
        raise LogError(f"no such track file(s): {', '.join(map(str, missing)) or (root or SHIPPED_DATA)}")
    return paths


#: agent types (lower case) that count as vehicles for pair extraction
VEHICLE_TYPES = frozenset({"car", "truck", "bus", "van", "vehicle", "motorcycle", "trailer"})

REQUIRED_COLUMNS = ("track_id", "timestamp_ms", "agent_type", "x", "y")
OPTIONAL_COLUMNS = ("frame_id", "vx", "vy", "psi_rad", "length", "width")
INT_COLUMNS = frozenset({"track_id", "frame_id", "timestamp_ms"})

#: default footprint (length_m, width_m) when a file has no size columns
DEFAULT_SIZE_M = {"car": (4.5, 1.8), "pedestrian": (0.8, 0.8), "bicycle": (1.8, 0.6)}
MAX_ROWS = 5_000_000
MAX_TYPE_LEN = 32


class LogError(ValueError):
    """A log or its metadata cannot be read; the message names the file (and line)."""


@overload
def wrap_angle(a: np.ndarray) -> np.ndarray: ...
@overload
def wrap_angle(a: float) -> float: ...
def wrap_angle(a: np.ndarray | float) -> np.ndarray | float:
    """Wrap angles (rad) to [-pi, pi)."""
    return (
        (np.asarray(a) + np.pi) % (2.0 * np.pi) - np.pi
        if isinstance(a, np.ndarray)
        else (a + math.pi) % (2.0 * math.pi) - math.pi
    )


class TrackLike(Protocol):
    """The per-step arrays of a track that measurements need (``Track`` has them; so do hand-built
    tracks in tests and the scenario truth). Read-only members, so frozen dataclasses have them too."""

    @property
    def t_ms(self) -> np.ndarray: ...
    @property
    def x(self) -> np.ndarray: ...
    @property
    def y(self) -> np.ndarray: ...
    @property
    def psi(self) -> np.ndarray: ...
    @property
    def v(self) -> np.ndarray: ...
    @property
    def length(self) -> np.ndarray: ...
    @property
    def width(self) -> np.ndarray: ...


@dataclass(frozen=True)
class Track:
    """One agent's trajectory: per-sample arrays sorted by time (ms, m, rad, m/s)."""

    track_id: int
    agent_type: str
    t_ms: np.ndarray
    x: np.ndarray
    y: np.ndarray
    psi: np.ndarray
    v: np.ndarray
    length: np.ndarray
    width: np.ndarray
    kinematics: str  # "file" or "derived"
    segments: tuple[tuple[int, int], ...]  # [start, stop) index ranges without gaps

    @property
    def is_vehicle(self) -> bool:
        return self.agent_type in VEHICLE_TYPES

    @property
    def t_start_ms(self) -> int:
        return int(self.t_ms[0])

    @property
    def t_end_ms(self) -> int:
        return int(self.t_ms[-1])

    def __len__(self) -> int:
        return int(self.t_ms.shape[0])


@dataclass(frozen=True)
class RecordingMeta:
    """The meta_data.csv row of one log file (TAF-BW layout)."""

    id: str
    origin_lat: float
    origin_lon: float
    frame_rate_hz: float | None
    location: str
    extra: dict[str, str] = field(default_factory=dict)


@dataclass(frozen=True)
class Log:
    """All tracks of one log file; frames are every timestamp at which any agent is present."""

    name: str
    path: Path
    tracks: dict[int, Track]
    timestamps_ms: np.ndarray
    frame_interval_ms: int
    gaps_ms: tuple[tuple[int, int], ...]
    issues: tuple[str, ...]
    _flat: dict[str, np.ndarray] = field(repr=False, compare=False)

    def vehicles(self) -> list[Track]:
        """Vehicle tracks (see VEHICLE_TYPES), in track-id order."""
        return [self.tracks[k] for k in sorted(self.tracks) if self.tracks[k].is_vehicle]

    def frame(self, t_ms: int) -> list[AgentState]:
        """All agents present at log timestamp ``t_ms``, in track-id order."""
        f = self._flat
        lo = int(np.searchsorted(f["t"], t_ms, side="left"))
        hi = int(np.searchsorted(f["t"], t_ms, side="right"))
        if lo == hi:
            raise LogError(f"{self.path}: no frame at t={t_ms} ms")
        return [self._agent(i) for i in range(lo, hi)]

    def frames(self) -> Iterator[tuple[int, int, list[AgentState]]]:
        """Yield ``(seq, t_ms, agents)`` for every frame in time order (seq counts from 0)."""
        f = self._flat
        bounds = np.searchsorted(f["t"], self.timestamps_ms, side="left")
        ends = np.append(bounds[1:], f["t"].shape[0])
        for seq, (t, lo, hi) in enumerate(zip(self.timestamps_ms, bounds, ends)):
            yield seq, int(t), [self._agent(i) for i in range(int(lo), int(hi))]

    @property
    def duration_s(self) -> float:
        return float(self.timestamps_ms[-1] - self.timestamps_ms[0]) / 1000.0

    def _agent(self, i: int) -> AgentState:
        f = self._flat
        return AgentState(
            track_id=int(f["id"][i]),
            x_m=float(f["x"][i]),
            y_m=float(f["y"][i]),
            psi_rad=float(f["psi"][i]),
            v_mps=float(f["v"][i]),
            length_m=float(f["length"][i]),
            width_m=float(f["width"][i]),
            agent_type=str(f["type"][i]),
        )


# --------------------------------------------------------------------------------------------
# reading


def _parse_number(text: str, col: str, where: str) -> float:
    try:
        val = float(text)
    except ValueError:
        raise LogError(f"{where}: column {col!r}: not a number: {text!r}") from None
    if not math.isfinite(val):
        raise LogError(f"{where}: column {col!r}: not finite: {text!r}")
    if col in INT_COLUMNS and val != int(val):
        raise LogError(f"{where}: column {col!r}: not an integer: {text!r}")
    return val


def _read_rows(path: Path) -> tuple[dict[str, np.ndarray], list[str], set[str]]:
    """Parse and validate every row; return column arrays, agent types per row, columns present."""
    try:
        fh = path.open("r", encoding="utf-8-sig", newline="")
    except OSError as e:
        raise LogError(f"{path}: cannot open: {e.strerror or e}") from None
    with fh:
        reader = csv.reader(fh)
        try:
            header = next(reader)
        except StopIteration:
            raise LogError(f"{path}:1: empty file, expected a header") from None
        except (csv.Error, UnicodeDecodeError) as e:
            raise LogError(f"{path}:1: unreadable header: {e}") from None
        names = [h.strip().lower() for h in header]
        if len(set(names)) != len(names):
            raise LogError(f"{path}:1: duplicate column names in header {header}")
        missing = [c for c in REQUIRED_COLUMNS if c not in names]
        if missing:
            raise LogError(f"{path}:1: missing required column(s) {missing}; header is {header}")
        wanted = [c for c in REQUIRED_COLUMNS + OPTIONAL_COLUMNS if c in names]
        numeric = [c for c in wanted if c != "agent_type"]
        idx = {c: names.index(c) for c in wanted}
        cols: dict[str, list[float]] = {c: [] for c in numeric}
        sizes = [c for c in ("length", "width") if c in cols]
        types: list[str] = []
        try:
            for row in reader:
                line = reader.line_num
                if not row or all(not cell.strip() for cell in row):
                    continue  # blank line
                where = f"{path}:{line}"
                if len(row) != len(names):
                    raise LogError(f"{where}: {len(row)} fields, header has {len(names)}")
                for c in numeric:
                    cols[c].append(_parse_number(row[idx[c]].strip(), c, where))
                kind = row[idx["agent_type"]].strip().lower()
                if not kind or len(kind) > MAX_TYPE_LEN:
                    raise LogError(f"{where}: column 'agent_type' must have 1..{MAX_TYPE_LEN} characters")
                if cols["track_id"][-1] < 0:
                    raise LogError(f"{where}: column 'track_id' must be >= 0")
                for c in sizes:
                    if cols[c][-1] <= 0:
                        raise LogError(f"{where}: column {c!r} must be > 0")
                types.append(kind)
                if len(types) > MAX_ROWS:
                    raise LogError(f"{path}: more than {MAX_ROWS} rows")
        except (csv.Error, UnicodeDecodeError) as e:
            raise LogError(f"{path}:{reader.line_num}: unreadable row: {e}") from None
    if not types:
        raise LogError(f"{path}: no data rows")
    arrays = {c: np.asarray(v, dtype=np.float64) for c, v in cols.items()}
    return arrays, types, set(wanted)


def _local_slope(t_s: np.ndarray, z: np.ndarray, half_window_s: float) -> np.ndarray:
    """Slope of a least-squares line through the samples within +-half_window_s of each sample."""
    n = t_s.shape[0]
    if n < 2:
        return np.zeros(n)
    tc = t_s - t_s[0]
    lo = np.searchsorted(tc, tc - half_window_s - 1e-9, side="left")
    hi = np.searchsorted(tc, tc + half_window_s + 1e-9, side="right")

    # cumulative sums with a leading zero: sum over [lo, hi) = c[hi] - c[lo]
    def csum(a: np.ndarray) -> np.ndarray:
        return np.concatenate(([0.0], np.cumsum(a)))

    c1, ct, ctt, cz, ctz = csum(np.ones(n)), csum(tc), csum(tc * tc), csum(z), csum(tc * z)
    k = c1[hi] - c1[lo]
    st, stt, sz, stz = ct[hi] - ct[lo], ctt[hi] - ctt[lo], cz[hi] - cz[lo], ctz[hi] - ctz[lo]
    den = k * stt - st * st
    with np.errstate(invalid="ignore", divide="ignore"):
        slope = np.where((k >= 2) & (den > 1e-12), (k * stz - st * sz) / den, 0.0)
    return slope


def _hold_heading(psi: np.ndarray, moving: np.ndarray, fallback: float) -> np.ndarray:
    """Heading where moving; elsewhere the last moving heading (the first one before any motion)."""
    if not moving.any():
        return np.full(psi.shape, fallback)
    idx = np.where(moving, np.arange(psi.shape[0]), -1)
    idx = np.maximum.accumulate(idx)
    idx[idx < 0] = int(np.argmax(moving))
    return psi[idx]


def _segments(t_ms: np.ndarray, gap_ms: float) -> tuple[tuple[int, int], ...]:
    cuts = np.nonzero(np.diff(t_ms) > gap_ms)[0] + 1
    edges = [0, *cuts.tolist(), int(t_ms.shape[0])]
    return tuple((edges[i], edges[i + 1]) for i in range(len(edges) - 1))


def _derive(
    t_ms: np.ndarray,
    x: np.ndarray,
    y: np.ndarray,
    segs: Sequence[tuple[int, int]],
    half_window_s: float,
    stationary_mps: float,
    fallback_psi: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """Speed and heading from positions, per gap-free segment."""
    v = np.zeros_like(x)
    psi = np.zeros_like(x)
    for a, b in segs:
        t_s = t_ms[a:b] / 1000.0
        vx = _local_slope(t_s, x[a:b], half_window_s)
        vy = _local_slope(t_s, y[a:b], half_window_s)
        v[a:b] = np.hypot(vx, vy)
        moving = v[a:b] >= stationary_mps
        psi[a:b] = _hold_heading(np.arctan2(vy, vx), moving, float(fallback_psi[a]))
    return v, wrap_angle(psi)


def _per_timestamp(
    values: np.ndarray, first: np.ndarray, counts: np.ndarray, average: bool = False
) -> np.ndarray:
    """One value per unique timestamp: the first row's, or (``average``) the mean of the rows sharing it."""
    if not average or bool(np.all(counts == 1)):
        return values[first]
    return np.bincount(np.repeat(np.arange(counts.size), counts), weights=values) / counts


def load_log(
    path: str | Path,
    *,
    kinematics: str = "auto",
    half_window_s: float = 1.0,
    stationary_mps: float = 0.5,
    gap_factor: float = 2.5,
    max_speed_mismatch_mps: float = 1.0,
    max_heading_mismatch_rad: float = 0.3,
    max_plausible_mps: float = 45.0,
) -> Log:
    """Read one INTERACTION-format track file (see the module docstring for every rule)."""
    if kinematics not in ("auto", "file", "derive"):
        raise ValueError(f"kinematics must be 'auto', 'file' or 'derive', not {kinematics!r}")
    path = Path(path)
    cols, types, present = _read_rows(path)
    ids = cols["track_id"].astype(np.int64)
    t_all = cols["timestamp_ms"].astype(np.int64)
    issues: list[str] = []

    # nominal frame interval: the most common positive step within tracks
    order = np.lexsort((t_all, ids))
    steps = np.diff(t_all[order])[np.diff(ids[order]) == 0]
    steps = steps[steps > 0]
    if steps.size:
        vals, counts = np.unique(steps, return_counts=True)
        frame_ms = int(vals[np.argmax(counts)])
    else:
        frame_ms = 100
    gap_ms = gap_factor * frame_ms

    has_vel = {"vx", "vy"} <= present
    has_psi = "psi_rad" in present
    tracks: dict[int, Track] = {}
    pending: dict[int, tuple] = {}
    inconsistent: list[int] = []
    sorted_ids = ids[order]
    bounds = np.flatnonzero(np.diff(sorted_ids)) + 1
    for rows in np.split(order, bounds):  # one block per track, already time-sorted
        tid = ids[rows[0]]
        kinds = {types[i] for i in rows}
        if len(kinds) != 1:
            raise LogError(f"{path}: track {int(tid)} has several agent types {sorted(kinds)}")
        kind = kinds.pop()
        t = t_all[rows]
        uniq, first, cnt = np.unique(t, return_index=True, return_counts=True)
        n_dup = int(np.sum(cnt - 1))

        if n_dup:
            issues.append(f"track {int(tid)}: {n_dup} duplicate timestamp(s) merged (positions averaged)")
        x, y = (
            _per_timestamp(cols["x"][rows], first, cnt, True),
            _per_timestamp(cols["y"][rows], first, cnt, True),
        )
        default_l, default_w = DEFAULT_SIZE_M.get(kind, DEFAULT_SIZE_M["car"])
        length = (
            _per_timestamp(cols["length"][rows], first, cnt)
            if "length" in present
            else np.full(uniq.size, default_l)
        )
        width = (
            _per_timestamp(cols["width"][rows], first, cnt)
            if "width" in present
            else np.full(uniq.size, default_w)
        )
        segs = _segments(uniq, gap_ms)
        if len(segs) > 1:
            longest = float(np.max(np.diff(uniq))) / 1000.0
            issues.append(
                f"track {int(tid)}: {len(segs) - 1} gap(s) in time (longest {longest:.1f} s); split"
            )
        psi_file = (
            wrap_angle(_per_timestamp(cols["psi_rad"][rows], first, cnt)) if has_psi else np.zeros(uniq.size)
        )
        v_d, psi_d = _derive(uniq, x, y, segs, half_window_s, stationary_mps, psi_file)

        file_ok = has_vel and has_psi and kinematics != "derive"
        v_f = (
            np.hypot(
                _per_timestamp(cols["vx"][rows], first, cnt), _per_timestamp(cols["vy"][rows], first, cnt)
            )
            if has_vel
            else v_d
        )
        if file_ok and kinematics == "auto" and kind in VEHICLE_TYPES:
            moving = v_d > 2.0
            speed_bad = np.percentile(np.abs(v_f - v_d), 90) > max_speed_mismatch_mps
            head_bad = (
                moving.any()
                and np.percentile(np.abs(wrap_angle(psi_file[moving] - psi_d[moving])), 90)
                > max_heading_mismatch_rad
            )
            if speed_bad or head_bad or np.max(v_f) > max_plausible_mps:
                inconsistent.append(int(tid))
        pending[int(tid)] = (
            kind,
            segs,
            dict(t_ms=uniq, x=x, y=y, length=length, width=width),
            (v_f, psi_file),
            (v_d, psi_d),
        )

    # one source for the whole log, so that all its tracks are smoothed alike
    use_file = has_vel and has_psi and kinematics != "derive" and not inconsistent
    if inconsistent:
        issues.append(
            f"file vx/vy/psi_rad disagree with the positions for {len(inconsistent)} of "
            f"{sum(k in VEHICLE_TYPES for k, *_ in pending.values())} vehicle tracks "
            f"(e.g. track {inconsistent[0]}); speed and heading derived from positions"
        )
    for tid, (kind, segs, arrays, from_file, derived) in pending.items():
        v, psi = from_file if use_file else derived
        arrays.update(psi=np.asarray(psi, dtype=np.float64), v=np.asarray(v, dtype=np.float64))
        for a in arrays.values():
            a.setflags(write=False)
        tracks[tid] = Track(
            track_id=tid,
            agent_type=kind,
            kinematics="file" if use_file else "derived",
            segments=segs,
            **arrays,
        )

    # flat, time-sorted table for frames
    tids = sorted(tracks)
    flat = {
        "t": np.concatenate([tracks[k].t_ms for k in tids]),
        "id": np.concatenate([np.full(len(tracks[k]), k, dtype=np.int64) for k in tids]),
        "type": np.concatenate([np.full(len(tracks[k]), tracks[k].agent_type, dtype=object) for k in tids]),
    }
    for c in ("x", "y", "psi", "v", "length", "width"):
        flat[c] = np.concatenate([getattr(tracks[k], c) for k in tids])
    o = np.lexsort((flat["id"], flat["t"]))
    flat = {k: v[o] for k, v in flat.items()}
    stamps = np.unique(flat["t"])
    d = np.diff(stamps)
    gaps = tuple((int(stamps[i]), int(stamps[i + 1])) for i in np.nonzero(d > gap_ms)[0])
    for a, b in gaps:
        issues.append(f"no agent between {a} ms and {b} ms ({(b - a) / 1000:.1f} s gap in the log)")
    stamps.setflags(write=False)
    return Log(
        name=log_name_of(path),
        path=path,
        tracks=tracks,
        timestamps_ms=stamps,
        frame_interval_ms=frame_ms,
        gaps_ms=gaps,
        issues=tuple(issues),
        _flat=flat,
    )


# --------------------------------------------------------------------------------------------
# metadata and maps (TAF-BW / INTERACTION layout:
#   <set>/recorded_trackfiles/<recording>/vehicle_tracks_NNN.csv, .../<recording>/meta_data.csv,
#   <set>/maps/<recording>.osm)


def read_meta(log_path: str | Path) -> RecordingMeta | None:
    """The meta_data.csv row of a log file (matched by the file's number), or None if there is none."""
    log_path = Path(log_path)
    meta = log_path.parent / "meta_data.csv"
    if not meta.is_file():
        return None
    num = log_path.stem.rsplit("_", 1)[-1]
    with meta.open("r", encoding="utf-8-sig", newline="") as fh:
        reader = csv.DictReader(fh)
        if not reader.fieldnames or not {"id", "originLat", "originLon"} <= set(reader.fieldnames):
            raise LogError(f"{meta}:1: needs columns id, originLat, originLon")
        for row in reader:
            if (row.get("id") or "").strip() != num:
                continue
            where = f"{meta}:{reader.line_num}"
            lat = _parse_number((row["originLat"] or "").strip(), "originLat", where)
            lon = _parse_number((row["originLon"] or "").strip(), "originLon", where)
            if not (-90 <= lat <= 90 and -180 <= lon <= 180):
                raise LogError(f"{where}: origin ({lat}, {lon}) out of range")
            rate_txt = (row.get("frameRate_hz") or "").strip()
            rate = _parse_number(rate_txt, "frameRate_hz", where) if rate_txt else None
            return RecordingMeta(
                id=num,
                origin_lat=lat,
                origin_lon=lon,
                frame_rate_hz=rate,
                location=(row.get("locationId") or "").strip(),
                extra={k: (v or "") for k, v in row.items() if k},
            )
    return None


def map_origin(log_path: str | Path) -> tuple[float, float]:
    """(lat, lon) origin of the log's metric frame: meta_data.csv, else (0, 0) as in INTERACTION."""
    meta = read_meta(log_path)
    return (meta.origin_lat, meta.origin_lon) if meta else (0.0, 0.0)


def find_map(log_path: str | Path) -> Path | None:
    """The Lanelet2 map of a log file (``<set>/maps/<recording>.osm``), or None."""
    log_path = Path(log_path)
    recording = log_path.parent.name
    cand = log_path.parent.parent.parent / "maps" / f"{recording}.osm"
    return cand if cand.is_file() else None
