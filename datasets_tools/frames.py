"""The frames table: one row per ground frame, the same for every driving log.

Every GNSS reader (KITTI-360 / synthtown, nuScenes, Oxford RobotCar) yields :class:`FrameRecord` rows and
reports the frames it had to skip; the dataset builder turns the rows into ``manifest.csv``. Its columns
(:data:`FRAME_COLUMNS`, the fields of :class:`FrameRecord`) are the manifest's of :mod:`agplace.common.schema`
without ``split``.
"""

from __future__ import annotations

import math
import sys
from dataclasses import asdict, dataclass, field, fields

import numpy as np
import utm

from agplace.common.schema import MANIFEST_COLUMNS

from .derived import DerivedFiles


@dataclass(frozen=True, slots=True)
class FrameRecord:
    """One ground frame.

    ``timestamp`` in seconds (the log's own clock: UNIX time for nuScenes and RobotCar, KITTI-360's
    timestamps files otherwise); ``yaw`` the vehicle heading in radians in ENU (0 = east, counter-clockwise
    positive); ``image`` and ``lidar`` paths relative to the raw dataset root (``lidar`` is ``""`` for a log
    without a LiDAR), except in a column the reader derives (``ReadResult.derived``: the ground file the
    build writes, relative to the dataset root); UTM coordinates in metres in ``utm_zone`` (e.g. ``"32U"``);
    ``image_format`` and ``lidar_format`` how the two files are stored (:mod:`agplace.common.camera`,
    :mod:`agplace.common.lidar`; ``""``: an ordinary image, a scan laid out as its file name says).
    """

    seq: str
    frame: int
    timestamp: float
    lat: float
    lon: float
    alt: float
    yaw: float
    image: str
    lidar: str
    utm_e: float
    utm_n: float
    utm_zone: str
    image_format: str = ""
    lidar_format: str = ""

    def as_row(self) -> dict:
        return asdict(self)


FRAME_COLUMNS = tuple(f.name for f in fields(FrameRecord))
assert set(FRAME_COLUMNS) == set(MANIFEST_COLUMNS) - {"split"}, "the frames table: the manifest without split"


@dataclass(frozen=True)
class SkippedFrame:
    seq: str
    frame: int | str
    reason: str


SPLITS = ("train", "test")


@dataclass(frozen=True)
class SequenceSplit:
    """A split of a log's sequences that the log's own release defines (nuScenes' devkit scene lists):
    ``of`` maps each sequence it places to ``train`` or ``test``; ``description`` says where it comes from."""

    name: str
    description: str
    of: dict[str, str] = field(hash=False)

    def __post_init__(self) -> None:
        bad = sorted({v for v in self.of.values() if v not in SPLITS})
        if bad:
            raise ValueError(f"split {self.name}: values must be train or test, got {bad}")


@dataclass
class ReadResult:
    """What a reader returns: the valid frames (sorted by seq, frame) and every frame it skipped, with why.

    ``derived``: per manifest column whose files the build makes (``image``, ``lidar``), how
    (:class:`datasets_tools.derived.DerivedFiles`); those frames' paths in that column are relative to the
    dataset root. ``splits``: the named sequence splits the log's release defines, which ``build --split
    NAME`` can use instead of the per-sequence ratio. ``lidar_to_vehicle``: per sequence, the LiDAR's 4 x 4
    mounting in the vehicle frame (x forward, y left, z up, origin at the point the frame's lat/lon gives;
    :mod:`agplace.common.vehicle_frame`), for a log whose calibration is per sequence (nuScenes' per-log
    ``calibrated_sensor``); the build records it in meta.json. Empty for a log whose consumers read it from
    the source root's calibration files (KITTI-360, synthtown)."""

    frames: list[FrameRecord] = field(default_factory=list)
    skipped: list[SkippedFrame] = field(default_factory=list)
    derived: dict[str, DerivedFiles] = field(default_factory=dict)
    splits: dict[str, SequenceSplit] = field(default_factory=dict)
    lidar_to_vehicle: dict[str, list[list[float]]] = field(default_factory=dict)

    def summary(self) -> str:
        seqs = sorted({f.seq for f in self.frames})
        return f"{len(self.frames)} frames in {len(seqs)} sequences, {len(self.skipped)} skipped"


def gnss_problem(lat: float, lon: float) -> str | None:
    """Why a GNSS fix is unusable (None when it is fine): NaN, out of range, or the (0, 0) of no fix."""
    if lat is None or lon is None or not (math.isfinite(lat) and math.isfinite(lon)):
        return "GNSS position missing or not finite"
    if not (-90.0 <= lat <= 90.0 and -180.0 <= lon <= 180.0):
        return f"GNSS position out of range ({lat}, {lon})"
    if not (-80.0 <= lat <= 84.0):
        return f"latitude {lat} outside the UTM range"
    if lat == 0.0 and lon == 0.0:
        return "GNSS position is (0, 0): no fix"
    return None


def make_record(seq: str, frame: int, timestamp: float, lat: float, lon: float, alt: float, yaw: float,
                image: str, lidar: str, zone: tuple[int, str] | None = None,
                utm_en: tuple[float, float] | None = None, image_format: str = "",
                lidar_format: str = "") -> FrameRecord:
    """A record with its UTM coordinates; ``zone`` (number, letter) forces one zone for a whole dataset.
    ``utm_en``: the (easting, northing) in that zone when already known (:func:`utm_in_zone`)."""
    if utm_en is not None and zone is not None:
        (e, n), (num, letter) = utm_en, zone
    elif zone is None:
        e, n, num, letter = utm.from_latlon(lat, lon)
    else:
        e, n, num, letter = utm.from_latlon(lat, lon, force_zone_number=zone[0], force_zone_letter=zone[1])
    return FrameRecord(seq, int(frame), float(timestamp), float(lat), float(lon), float(alt), float(yaw),
                       image, lidar, float(e), float(n), sys.intern(f"{num}{letter}"), image_format, lidar_format)


def utm_in_zone(lat: list[float], lon: list[float], zone: tuple[int, str]) -> tuple[list[float], list[float]]:
    """(eastings, northings) of many positions in one forced zone: ``utm.from_latlon`` on arrays, the values
    :func:`make_record` gets position by position."""
    if not lat:
        return [], []
    e, n, _, _ = utm.from_latlon(np.asarray(lat, dtype=np.float64), np.asarray(lon, dtype=np.float64),
                                 force_zone_number=zone[0], force_zone_letter=zone[1])
    return np.asarray(e).tolist(), np.asarray(n).tolist()


def utm_zone_of(lat: float, lon: float) -> tuple[int, str]:
    """The UTM zone (number, letter) of a position; readers use the first frame's zone for all frames so
    that every metric coordinate of a dataset lives in one frame."""
    _, _, num, letter = utm.from_latlon(lat, lon)
    return int(num), str(letter)
