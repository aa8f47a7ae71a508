"""Frame positions moved by per-frame offsets before a build (``build --position-offsets FILE``).

``verify --alignment --offsets-csv FILE`` writes, per placed frame, where the vehicle appears in its own
tile, metres east and north of the tile's centre. Adding that offset to the frame's position gives the
tile centre that fits the LiDAR: a GNSS error is taken out, and a misregistered map's frames are moved to
where that map shows them. A rebuild with the file cuts every tile there and writes the moved positions
to manifest.csv (the positions evaluation measures against).

Frames the file does not list (too little structure to place) take the offset interpolated linearly in
frame number between their drive's listed frames (held at the ends): GNSS errors and misregistration
vary slowly along a drive. A drive with no listed frame stays where it was, and the build says so. The
offsets move latitude and longitude in the local tangent plane
(:func:`datasets_tools.geodesy.metres_per_radian`); UTM coordinates are recomputed in each frame's zone.
"""

from __future__ import annotations

import csv
import hashlib
import math
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from .frames import ReadResult, utm_in_zone
from .geodesy import metres_per_radian

COLUMNS = ("seq", "frame", "east_m", "north_m")


@dataclass(frozen=True)
class PositionOffsets:
    """A file of per-frame offsets: per sequence, its listed frames [n] (sorted) and their east and north
    offsets [n] in metres."""

    path: Path
    sha256: str
    by_seq: dict[str, tuple[np.ndarray, np.ndarray, np.ndarray]]

    def describe(self) -> dict:
        """What a build records of it (meta.json's fingerprint parameters: the file's name and content, so
        that moving the file is not a change)."""
        return {"file": self.path.name, "sha256": self.sha256,
                "frames": int(sum(len(f) for f, _, _ in self.by_seq.values()))}


def read_offsets(path: Path | str) -> PositionOffsets:
    """Read a CSV with the columns ``seq,frame,east_m,north_m`` (others are ignored; ``verify --alignment
    --offsets-csv`` writes such a file). A missing column, a value that is not a finite number, or a frame
    listed twice is an error naming the file and the line."""
    path = Path(path)
    try:
        data = path.read_bytes()
    except OSError as e:
        raise ValueError(f"{path}: cannot read the position offsets ({e.strerror or e})") from None
    rows = csv.DictReader(data.decode("utf-8", errors="replace").splitlines())
    missing = [c for c in COLUMNS if c not in (rows.fieldnames or [])]
    if missing:
        raise ValueError(f"{path}: no column {', '.join(missing)} (expected a header with {','.join(COLUMNS)})")
    raw: dict[str, dict[int, tuple[float, float]]] = {}
    for line, row in enumerate(rows, start=2):
        try:
            frame, east, north = int(row["frame"]), float(row["east_m"]), float(row["north_m"])
        except (TypeError, ValueError):
            raise ValueError(f"{path}:{line}: frame, east_m and north_m must be numbers, got "
                             f"{row['frame']!r}, {row['east_m']!r}, {row['north_m']!r}") from None
        if not (math.isfinite(east) and math.isfinite(north)):
            raise ValueError(f"{path}:{line}: offset ({east}, {north}) is not finite")
        seq = raw.setdefault(row["seq"], {})
        if frame in seq:
            raise ValueError(f"{path}:{line}: frame {row['seq']}/{frame} listed twice")
        seq[frame] = (east, north)
    if not raw:
        raise ValueError(f"{path}: no offsets (only a header)")
    by_seq = {}
    for seq, frames in raw.items():
        keys = np.array(sorted(frames))
        en = np.array([frames[k] for k in keys.tolist()], dtype=np.float64)
        by_seq[seq] = (keys, en[:, 0], en[:, 1])
    return PositionOffsets(path, hashlib.sha256(data).hexdigest(), by_seq)


@dataclass(frozen=True)
class OffsetSummary:
    moved: int  # frames moved, listed or interpolated
    listed: int  # of those, frames the file lists
    unmoved_sequences: list[str]  # drives the file does not cover
    unused_sequences: list[str]  # drives the file lists that the log does not hold
    median_m: float  # median length of the applied offsets

    def text(self) -> str:
        out = (f"position offsets: {self.moved} frames moved ({self.listed} listed, the rest interpolated along "
               f"their drive), median {self.median_m:.2f} m")
        if self.unmoved_sequences:
            out += f"; not in the file, left where they were: {', '.join(self.unmoved_sequences)}"
        if self.unused_sequences:
            out += f"; in the file but not in the log: {', '.join(self.unused_sequences)}"
        return out


def apply_offsets(result: ReadResult, offsets: PositionOffsets) -> tuple[ReadResult, OffsetSummary]:
    """``result`` with every frame of a listed drive moved by its (listed or interpolated) offset; the
    offsets are interpolated and the positions converted per drive, on arrays."""
    by_seq: dict[str, list[int]] = {}
    for i, f in enumerate(result.frames):
        by_seq.setdefault(f.seq, []).append(i)
    frames = list(result.frames)
    listed, lengths = 0, []
    for seq, idx in by_seq.items():
        table = offsets.by_seq.get(seq)
        if table is None:
            continue
        keys, east, north = table
        num = np.array([frames[i].frame for i in idx], dtype=np.float64)
        e, n = np.interp(num, keys, east), np.interp(num, keys, north)
        lat = np.array([frames[i].lat for i in idx])
        lon = np.array([frames[i].lon for i in idx])
        per_lon, per_lat = metres_per_radian(lat)
        lat, lon = lat + np.degrees(n / per_lat), lon + np.degrees(e / per_lon)
        for zone in {frames[i].utm_zone for i in idx}:
            sel = [k for k, i in enumerate(idx) if frames[i].utm_zone == zone]
            ue, un = utm_in_zone(lat[sel].tolist(), lon[sel].tolist(), (int(zone[:-1]), zone[-1]))
            for k, x, y in zip(sel, ue, un):
                i = idx[k]
                frames[i] = replace(frames[i], lat=float(lat[k]), lon=float(lon[k]), utm_e=x, utm_n=y)
        listed += int(np.isin(num, keys).sum())
        lengths += np.hypot(e, n).tolist()
    seqs = set(by_seq)
    summary = OffsetSummary(len(lengths), listed, sorted(seqs - offsets.by_seq.keys()),
                            sorted(offsets.by_seq.keys() - seqs), float(np.median(lengths)) if lengths else 0.0)
    return replace(result, frames=frames), summary
