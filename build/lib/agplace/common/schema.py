"""The AG dataset's schema: what ``datasets_tools build`` writes, ``datasets_tools verify`` checks and
:mod:`agplace.data.manifest` reads (``meta.json`` + ``manifest.csv``).

One row of ``manifest.csv`` per ground frame: :data:`MANIFEST_COLUMNS`, in this order, then one
:func:`aerial_column` per map type. Paths are relative (raw files to the source root, tiles to the dataset
root). The frames table of the GNSS readers (:class:`datasets_tools.frames.FrameRecord`) is the manifest
without ``split``.

``image_format`` and ``lidar_format`` say how the row's camera image and LiDAR scan are stored
(:mod:`agplace.common.camera`, :mod:`agplace.common.lidar`), as the reader that found them knows it; empty
means what it meant before the columns existed (an ordinary image; a scan laid out as its file name says),
and a manifest written before them loads and verifies as it did.

Ground files the build made itself (nuScenes-AG's six-camera panoramas, LiDAR sweeps accumulated into one
cloud) live in the dataset, under :data:`DERIVED_DIR`; meta.json's :data:`DERIVED_KEY` names the manifest
columns holding such paths, and :func:`column_root` says which root a column's paths are relative to.
"""

from __future__ import annotations

from .vehicle_frame import rigid_transform

SCHEMA_VERSION = 1  # meta.json "schema_version"
META_KEYS = ("schema_version", "dataset", "source_root", "tile_source", "maptypes", "zoom", "size_px",
             "metres_per_pixel", "split", "created", "tool_version", "attribution")  # what meta.json must hold
MANIFEST_COLUMNS = ("seq", "frame", "split", "timestamp", "lat", "lon", "alt", "yaw", "utm_e", "utm_n", "utm_zone",
                    "image", "lidar", "image_format", "lidar_format")
# columns a manifest written before them lacks (read as empty: the old behaviour) by load and verify alike
FORMAT_COLUMNS = ("image_format", "lidar_format")
# what agplace.data loads without: yaw is read when present (NaN otherwise), alt is not read
OPTIONAL_ON_LOAD = ("alt", "yaw", *FORMAT_COLUMNS)

# the grid database (build --grid): one row per lattice point, GRID_COLUMNS then one aerial_column per map
# type; its tiles are aerial/<maptype>/GRID_DIR/<id>.png; meta.json "grid" names the file
GRID_FILE = "aerial_grid.csv"
GRID_DIR = "_grid"
GRID_COLUMNS = ("id", "row", "col", "lat", "lon", "utm_e", "utm_n", "utm_zone")


# ground files made by the build (``datasets_tools.derived``): ``ground/<folder>/<seq>/<frame:010d><suffix>``;
# meta.json "derived" = {column: {"folder": ..., "kind": ..., parameters}} for each such manifest column
DERIVED_DIR = "ground"
DERIVED_KEY = "derived"
DERIVABLE_COLUMNS = ("image", "lidar")


# the LiDAR's mounting, per sequence, for a log whose calibration is per sequence (nuScenes' calibrated_sensor):
# meta.json "lidar_to_vehicle" = {seq: 4 x 4 LiDAR -> vehicle frame (x forward, y left, z up)}. A dataset of
# a reader in PER_SEQUENCE_MOUNTING has one for every sequence; without the key (a build from before it)
# such a dataset is refused, as its LiDAR's axes are not the vehicle's.
LIDAR_TO_VEHICLE_KEY = "lidar_to_vehicle"
PER_SEQUENCE_MOUNTING = ("nuscenes",)


def lidar_mountings(meta: dict) -> dict[str, tuple]:
    """meta.json's per-sequence LiDAR mountings (:data:`LIDAR_TO_VEHICLE_KEY`): {seq: [4, 4] as nested
    tuples}, each checked to be a rigid transform; {} for a dataset without them. ValueError for a bad one,
    and for a dataset of a reader that records them (:data:`PER_SEQUENCE_MOUNTING`) but has none: it was
    built before they were recorded and its LiDAR's axes are not the vehicle's (an error, not a guess)."""
    value = meta.get(LIDAR_TO_VEHICLE_KEY)
    if value is None:
        if meta.get("dataset") in PER_SEQUENCE_MOUNTING:
            raise ValueError(f"a {meta['dataset']} dataset without {LIDAR_TO_VEHICLE_KEY!r} (built before the "
                             "LiDAR's calibration was recorded; its scans are in the LiDAR's axes, not the "
                             "vehicle's): rebuild it with `datasets_tools build`")
        return {}
    if not isinstance(value, dict) or not value:
        raise ValueError(f"{LIDAR_TO_VEHICLE_KEY!r} must map each sequence to a 4 x 4 matrix")
    return {str(seq): tuple(map(tuple, rigid_transform(t, f"{LIDAR_TO_VEHICLE_KEY}[{seq!r}]").tolist()))
            for seq, t in value.items()}


def column_root(meta: dict, column: str, dataset_root, source_root):
    """The root the ``column`` paths of a manifest are relative to: the dataset folder for a column whose
    files the build made (named in meta.json's ``derived``), else the raw log's root."""
    return dataset_root if column in (meta.get(DERIVED_KEY) or {}) else source_root


def aerial_column(maptype: str) -> str:
    """The column holding a map type's tile paths (in ``manifest.csv`` and in the grid database)."""
    return f"aerial_{maptype}"
