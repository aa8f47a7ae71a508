"""What every GNSS reader shares: a raw candidate row, validation, one UTM zone, sorting.

Readers collect :class:`RawFrame` candidates (positions not yet checked) and the frames they could not
even build; :func:`finish` checks every candidate (GNSS, finite numbers), gives all rows one UTM zone and
returns the sorted :class:`~datasets_tools.frames.ReadResult`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..frames import ReadResult, SkippedFrame, gnss_problem, make_record, utm_in_zone, utm_zone_of

# A frame may use a UTM zone other than its own if it is this close (degrees of longitude) to that zone's
# central meridian (1.5 zone widths: the projection's scale error stays under ~1.2 %, and far less at
# mid latitudes; invert such forced-zone coordinates with ``utm.to_latlon(..., strict=False)``). Farther
# apart (Boston and Singapore in nuScenes) a shared zone would give meaningless metres, so such frames
# share the zone of the first frame of their own region instead.
MAX_CENTRAL_MERIDIAN_OFFSET_DEG = 9.0


@dataclass(frozen=True, slots=True)
class RawFrame:
    """A frame as read, before validation: seconds, degrees, metres, ENU radians, root-relative paths;
    how the image and scan are stored (``image_format``, ``lidar_format``: see
    :class:`datasets_tools.frames.FrameRecord`)."""

    seq: str
    frame: int
    timestamp: float
    lat: float
    lon: float
    alt: float
    yaw: float
    image: str
    lidar: str
    source: str = ""  # where the position came from (a file, a row), prefixed to a skip reason
    image_format: str = ""
    lidar_format: str = ""


def wrap_angle(a: float) -> float:
    """An angle in radians wrapped to [-pi, pi)."""
    return (a + math.pi) % (2.0 * math.pi) - math.pi


def missing_file(root: Path, relpath: str, what: str) -> str | None:
    """A skip reason when ``root / relpath`` is not a file, else None."""
    return None if (root / relpath).is_file() else f"{what} file missing: {relpath}"


def _problem(raw: RawFrame) -> str | None:
    problem = gnss_problem(raw.lat, raw.lon)
    if problem:
        return problem
    for name in ("timestamp", "alt", "yaw"):
        if not math.isfinite(getattr(raw, name)):
            return f"{name} is not finite"
    return None


def _central_meridian(zone_number: int) -> float:
    return 6.0 * zone_number - 183.0


def _zone_for(lat: float, lon: float, zones: list[tuple[int, str]]) -> tuple[int, str]:
    """The first zone already in use that suits (lat, lon), else a new one (appended to ``zones``)."""
    north = lat >= 0.0
    for num, letter in zones:
        same_hemisphere = (letter >= "N") == north
        offset = abs((lon - _central_meridian(num) + 180.0) % 360.0 - 180.0)
        if same_hemisphere and offset <= MAX_CENTRAL_MERIDIAN_OFFSET_DEG:
            return num, letter
    zones.append(utm_zone_of(lat, lon))
    return zones[-1]


def _skip_key(s: SkippedFrame):
    return (s.seq, isinstance(s.frame, str), s.frame if isinstance(s.frame, int) else 0, str(s.frame))


def finish(raws: list[RawFrame], skipped: list[SkippedFrame]) -> ReadResult:
    """Validate, zone and sort: the common tail of every reader.

    Frames with unusable GNSS (NaN, out of range, the (0, 0) of no fix) or a non-finite timestamp, altitude
    or yaw are moved to ``skipped`` with the reason. All frames share the UTM zone of the first valid frame
    in (seq, frame) order; only a frame too far from that zone (see ``MAX_CENTRAL_MERIDIAN_OFFSET_DEG``)
    opens a zone of its own region.
    """
    skipped = list(skipped)
    valid: list[RawFrame] = []
    zone_of: list[int] = []  # index into zones, per valid frame
    zones: list[tuple[int, str]] = []
    for raw in sorted(raws, key=lambda r: (r.seq, r.frame)):
        problem = _problem(raw)
        if problem:
            reason = f"{raw.source}: {problem}" if raw.source else problem
            skipped.append(SkippedFrame(raw.seq, raw.frame, reason))
            continue
        valid.append(raw)
        zone_of.append(zones.index(_zone_for(raw.lat, raw.lon, zones)))
    # UTM coordinates zone by zone on arrays (the values utm.from_latlon gives frame by frame)
    east, north = np.zeros(len(valid)), np.zeros(len(valid))
    zone_arr = np.asarray(zone_of, dtype=np.int64)
    for z, zone in enumerate(zones):
        idx = np.flatnonzero(zone_arr == z)
        e, n = utm_in_zone([valid[i].lat for i in idx.tolist()], [valid[i].lon for i in idx.tolist()], zone)
        east[idx], north[idx] = e, n
    east_l, north_l = east.tolist(), north.tolist()
    frames = [make_record(raw.seq, raw.frame, raw.timestamp, raw.lat, raw.lon, raw.alt, wrap_angle(raw.yaw),
                          raw.image, raw.lidar, zone=zones[z], utm_en=(e, n), image_format=raw.image_format,
                          lidar_format=raw.lidar_format)
              for raw, z, e, n in zip(valid, zone_of, east_l, north_l)]
    return ReadResult(frames=frames, skipped=sorted(skipped, key=_skip_key))


def pick_sequences(available: list[str], sequences: list[str] | None, root: Path, what: str) -> list[str]:
    """The sequences to read: all ``available`` or the requested ones; an unknown name is an error."""
    if sequences is None:
        return sorted(available)
    unknown = [s for s in sequences if s not in available]
    if unknown:
        shown = ", ".join(sorted(available)[:20]) + (" ..." if len(available) > 20 else "")
        raise ValueError(f"{root}: unknown {what} {', '.join(map(str, unknown))}; "
                         f"available: {shown or 'none'}")
    return list(dict.fromkeys(sequences))
