"""The check of an AG dataset against the contract of docs/architecture.md section 2: what
``datasets_tools verify`` reports and what training runs once before its first step
(:mod:`agplace.data.check`).

Every listed file present and decodable, the schema (:mod:`agplace.common.schema`) complete, coordinates
plausible (finite, in range, UTM consistent with lat/lon, one UTM zone), every tile made from what
meta.json says (its recorded provenance, :mod:`agplace.common.provenance`: source, map type, zoom, size,
scale and the fingerprint of them, and the centre of its manifest row). Returns the problems found; the
CLI exits non-zero on any.
"""

from __future__ import annotations

import csv
import json
import math
import os
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

import utm
from tqdm import tqdm

from agplace.common import provenance
from agplace.common.camera import check_image_format
from agplace.common.lidar import parse_format
from agplace.common.paths import MAX_SENSOR_BYTES, MAX_TILE_BYTES, confined, file_problem
from agplace.common.schema import (
    DERIVED_KEY,
    FORMAT_COLUMNS,
    GRID_FILE,
    LIDAR_TO_VEHICLE_KEY,
    MANIFEST_COLUMNS,
    META_KEYS,
    SCHEMA_VERSION,
    aerial_column,
    column_root,
    lidar_mountings,
)

from .io import SampleError, decode_image, load_points, load_rgb
from .manifest import DatasetError, zone_offsets


@dataclass
class VerifyReport:
    rows: int = 0
    files_checked: int = 0
    problems: list[str] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)
    checked: list[Path] = field(default_factory=list)  # every file opened, in order

    def add(self, msg: str) -> None:
        self.problems.append(msg)

    def saw(self, path: Path) -> None:
        self.files_checked += 1
        self.checked.append(path)


def _read_and_decode(path: Path) -> tuple[bytes, object] | None:
    """A file's bytes and their decoded image (None when undecodable), or None when it is not a regular file
    of at most MAX_TILE_BYTES (missing, a folder, a FIFO: never opened; :func:`_check_image` says which)."""
    if file_problem(path, MAX_TILE_BYTES):
        return None
    try:
        data = path.read_bytes()
    except OSError:
        return None
    return data, decode_image(data)


_NOT_LOADED = object()


def _check_image(path: Path, size: int | None, report: VerifyReport, what: str, expected: dict | None = None,
                 height: int | None = None, loaded=_NOT_LOADED) -> None:
    """A present, decodable image of ``size``; with ``expected`` (a :func:`provenance.record`), also a tile
    whose recorded provenance is that one; with ``height``, an image that many pixels high. ``loaded``: the
    file already read and decoded (:func:`_read_and_decode`), else it is read here."""
    report.saw(path)
    problem = file_problem(path, MAX_TILE_BYTES)
    got = None if problem else _read_and_decode(path) if loaded is _NOT_LOADED else loaded
    if got is None:
        report.add(f"{path}: {what} {problem or 'missing'}")
        return
    data, img = got
    if img is None:
        report.add(f"{path}: {what} not decodable (truncated or corrupt)")
    elif height is not None and img.shape[0] != height:
        report.add(f"{path}: {what} is {img.shape[0]} px high, meta.json's derived image says {height}")
    elif size is not None and img.shape[:2] != (size, size):
        report.add(f"{path}: {what} is {img.shape[1]}x{img.shape[0]}, meta.json says {size}x{size}")
    elif expected is not None:
        found = provenance.read_bytes(data)
        if not provenance.matches(found, expected):
            report.add(f"{path}: {what} is not what meta.json describes ({', '.join(provenance.differences(found, expected))})")


def _tile_expectations(meta: dict, meta_path: Path, report: VerifyReport, require: bool) -> dict[str, dict] | None:
    """Per map type, the tile parameters meta.json's fingerprint says its tiles were made from (None when
    the dataset has no fingerprint: a problem, or with ``require=False`` a warning)."""
    fp = meta.get("fingerprint")
    if not isinstance(fp, dict) or not isinstance(fp.get("params"), dict):
        msg = (f"{meta_path}: no build fingerprint (built before tiles recorded their provenance), so its tiles "
               "cannot be checked against it; rebuild with `datasets_tools build ... --force` to record it")
        (report.add if require else report.warnings.append)(msg)
        return None
    params = fp["params"]
    for key in ("maptypes", "zoom", "size_px", "scale"):
        if key in meta and meta[key] != params.get(key):
            report.add(f"{meta_path}: {key} {json.dumps(meta[key])} but the build's fingerprint says "
                       f"{json.dumps(params.get(key))} (meta.json edited?)")
    out = {}
    for m in meta.get("maptypes") or []:
        tp = provenance.tile_params(params.get("tile_source", {}), m, params.get("zoom", -1), params.get("size_px", -1),
                                    params.get("scale", 1))
        if (fp.get("tiles") or {}).get(m) != provenance.fingerprint(tp):
            report.add(f"{meta_path}: the {m} fingerprint does not match the build parameters it records (edited?)")
        out[m] = tp
    return out


def _check_sample(path: Path, what: str, load, report: VerifyReport) -> None:
    """A raw sensor file a bounded regular file that ``load(path)`` reads as training reads it; a
    :class:`SampleError` (it names the file) or the file's problem is reported."""
    report.saw(path)
    problem = file_problem(path, MAX_SENSOR_BYTES)
    if problem:
        report.add(f"{path}: {what} {problem}")
        return
    try:
        load(path)
    except SampleError as e:
        report.add(str(e))


def _check_lidar(path: Path, report: VerifyReport, lidar_format: str = "") -> None:
    """The scan loads as training loads it (agplace.data.io.load_points: whole points in the layout its
    manifest row's ``lidar_format`` names, or without one the layout agplace.common.lidar gives its file
    name; at least one finite)."""
    _check_sample(path, "LiDAR scan", lambda p: load_points(p, lidar_format), report)


def _check_camera(path: Path, image_format: str, report: VerifyReport) -> None:
    """The camera image loads as training loads it (agplace.data.io.load_rgb with the row's
    ``image_format``: a Bayer mosaic must be one channel)."""
    if not image_format:
        _check_image(path, None, report, "camera image")
        return
    _check_sample(path, "camera image", lambda p: load_rgb(p, image_format), report)


def _row_paths(r: dict, maptypes: list[str], out: Path, image_root: Path, lidar_root: Path, where: str,
               report: VerifyReport) -> dict[str, Path | None]:
    """The row's camera and LiDAR paths inside their roots (None, with a problem reported, for one that is
    not relative or leaves its root: it is never opened); its tile paths are checked the same way."""
    paths: dict[str, Path | None] = {}
    for column, root in (("image", image_root), ("lidar", lidar_root)):
        rel = r.get(column) or ""
        if not rel and column == "image":
            report.add(f"{where}: no camera image (the image cell is empty)")
        try:
            paths[column] = confined(root, rel) if rel else None
        except ValueError as e:
            report.add(f"{where}: {column} path {e}")
            paths[column] = None
    for m in maptypes:
        rel = r.get(aerial_column(m)) or ""
        if rel:
            try:
                confined(out, rel)
            except ValueError as e:
                report.add(f"{where}: {aerial_column(m)} path {e}")
    return paths


PREFETCH_ROWS = 64  # rows whose tiles are read and decoded ahead of the checks, per block


def _prefetched(rows: list[dict], paths_of, pool: ThreadPoolExecutor):
    """(row, {path: what _read_and_decode gives}) for each row in order, its tiles read and decoded on
    ``pool`` while the previous block of rows is checked (OpenCV releases the GIL while decoding)."""
    def submit(start: int) -> list[tuple[dict, list[tuple[Path, Future]]]]:
        return [(r, [(q, pool.submit(_read_and_decode, q)) for q in paths_of(r)])
                for r in rows[start:start + PREFETCH_ROWS]]

    pending = submit(0)
    for start in range(0, len(rows), PREFETCH_ROWS):
        block, pending = pending, submit(start + PREFETCH_ROWS)
        for r, futures in block:
            yield r, {q: f.result() for q, f in futures}


def verify(out: Path | str, check_raw: bool = True, progress: bool = True,
           require_provenance: bool = True, source_root: Path | str | None = None,
           threads: int | None = None) -> VerifyReport:
    """Check the dataset in ``out`` (see the module docstring). ``check_raw``: open the camera and LiDAR
    files too (under ``source_root`` when the raw data has moved from meta.json's). ``require_provenance=False``:
    a dataset built before tiles recorded their provenance is a warning (its tiles are checked for size
    only), not a problem. ``threads``: how many read and decode the tiles ahead of the checks (default: the
    CPU's cores, at most 4); the report is the same with any number."""
    with ThreadPoolExecutor(max(1, threads or min(4, os.cpu_count() or 1))) as pool:
        return _verify(Path(out), check_raw, progress, require_provenance, source_root, pool)


def _verify(out: Path, check_raw: bool, progress: bool, require_provenance: bool,
            source_root: Path | str | None, pool: ThreadPoolExecutor) -> VerifyReport:
    report = VerifyReport()
    meta_path = out / "meta.json"
    try:
        meta = json.loads(meta_path.read_text())
    except FileNotFoundError:
        report.add(f"{meta_path}: missing")
        return report
    except json.JSONDecodeError as e:
        report.add(f"{meta_path}: not valid JSON ({e})")
        return report
    for k in META_KEYS:
        if k not in meta:
            report.add(f"{meta_path}: key '{k}' missing")
    if meta.get("schema_version") != SCHEMA_VERSION:
        report.add(f"{meta_path}: schema_version {meta.get('schema_version')} (this tool reads {SCHEMA_VERSION})")
    if "key=" in json.dumps(meta):
        report.add(f"{meta_path}: contains what looks like an API key parameter")
    maptypes = list(meta.get("maptypes") or [])
    size = meta.get("size_px")
    expect = _tile_expectations(meta, meta_path, report, require_provenance)
    root = Path(source_root) if source_root else Path(meta.get("source_root", "."))
    derived = meta.get(DERIVED_KEY) or {}
    if not isinstance(derived, dict) or not all(isinstance(v, dict) for v in derived.values()):
        report.add(f"{meta_path}: '{DERIVED_KEY}' must map manifest columns to the parameters of their files")
        derived = {}
    image_root, lidar_root = (column_root(meta, c, out, root) for c in ("image", "lidar"))
    pano_height = (derived.get("image") or {}).get("height_px")
    # ground files the build made are part of the dataset: checked even with check_raw=False
    check_image, check_lidar = check_raw or "image" in derived, check_raw or "lidar" in derived

    man_path = out / "manifest.csv"
    if not man_path.is_file():
        report.add(f"{man_path}: missing")
        return report
    with man_path.open(newline="") as f:
        reader = csv.DictReader(f)
        cols = reader.fieldnames or []
        rows = list(reader)
    # a manifest written before the format columns lacks them: its rows keep the old formats
    need = [c for c in MANIFEST_COLUMNS if c not in FORMAT_COLUMNS] + [aerial_column(m) for m in maptypes]
    absent = [c for c in need if c not in cols]
    if absent:
        report.add(f"{man_path}: columns missing: {', '.join(absent)}")
        return report
    if not rows:
        report.add(f"{man_path}: no rows")
    report.rows = len(rows)
    try:
        mountings = lidar_mountings(meta)
    except ValueError as e:
        report.add(f"{meta_path}: {e}")
        mountings = {}
    if mountings:
        unmounted = sorted({r["seq"] for r in rows} - set(mountings))
        if unmounted:
            report.add(f"{meta_path}: no LiDAR mounting in {LIDAR_TO_VEHICLE_KEY!r} for sequence(s) "
                       f"{', '.join(unmounted)} of the manifest")
    zones = set()
    zone_points: list[tuple[str, float, float]] = []
    seen: dict[tuple[str, str], int] = {}

    def tile_path(r: dict, m: str) -> Path | None:  # an empty cell names the folder itself: "missing"
        rel = r.get(aerial_column(m)) or ""
        try:
            return confined(out, rel) if rel else out
        except ValueError:
            return None  # reported by the row's check, never opened

    tiles_of = lambda r: [t for t in (tile_path(r, m) for m in maptypes) if t is not None]  # noqa: E731
    for i, (r, loaded) in enumerate(tqdm(_prefetched(rows, tiles_of, pool), total=len(rows), desc="verify",
                                         disable=not progress, leave=False), start=2):
        where = f"{man_path}:{i} ({r['seq']}/{r['frame']})"
        first = seen.setdefault((r["seq"], r["frame"]), i)
        if first != i:
            report.add(f"{where}: the same frame as line {first} (a duplicated row)")
            continue
        paths = _row_paths(r, maptypes, out, image_root, lidar_root, where, report)
        try:
            lat, lon = float(r["lat"]), float(r["lon"])
            e, n = float(r["utm_e"]), float(r["utm_n"])
            float(r["timestamp"])
            int(r["frame"])
        except ValueError as ex:
            report.add(f"{where}: non-numeric field ({ex})")
            continue
        if not (math.isfinite(lat) and math.isfinite(lon) and -90 <= lat <= 90 and -180 <= lon <= 180) or (
                lat == 0 and lon == 0):
            report.add(f"{where}: implausible position {lat}, {lon}")
            continue
        zone = r["utm_zone"]
        zones.add(zone)
        zone_points.append((zone, lat, lon))
        try:
            e2, n2, _, _ = utm.from_latlon(lat, lon, force_zone_number=int(zone[:-1]), force_zone_letter=zone[-1])
            if math.hypot(e2 - e, n2 - n) > 1.0:
                report.add(f"{where}: UTM ({e:.1f}, {n:.1f}) disagrees with lat/lon by {math.hypot(e2 - e, n2 - n):.1f} m")
        except (ValueError, IndexError) as ex:
            report.add(f"{where}: bad UTM zone {zone!r} ({ex})")
        if r["split"] not in ("train", "test"):
            report.add(f"{where}: split {r['split']!r} is neither train nor test")
        for m in maptypes:
            tile = tile_path(r, m)
            if tile is not None:
                _check_image(tile, size, report, f"{m} tile",
                             provenance.record(expect[m], lat, lon) if expect else None, loaded=loaded[tile])
        image_format, lidar_format = (r.get("image_format") or "").strip(), (r.get("lidar_format") or "").strip()
        try:
            check_image_format(image_format)
        except ValueError as ex:
            report.add(f"{where}: {ex}")
            image_format = None
        try:
            if lidar_format:
                parse_format(lidar_format)
        except ValueError as ex:
            report.add(f"{where}: {ex}")
            lidar_format = None
        if check_image and image_format is not None and paths["image"] is not None:
            if "image" in derived:
                _check_image(paths["image"], None, report, "panorama", height=pano_height)
            else:
                _check_camera(paths["image"], image_format, report)
        if check_lidar and r["lidar"] and lidar_format is not None and paths["lidar"] is not None:
            _check_lidar(paths["lidar"], report, lidar_format)
    if len(zones) > 1:  # one zone per region (nuScenes: Boston, Singapore); regions apart (agplace.data.manifest)
        try:
            zone_offsets(*zip(*zone_points), man_path)
        except DatasetError as e:
            report.add(str(e))
    grid = meta.get("grid")
    if grid:
        gpath = out / grid.get("file", GRID_FILE)
        if not gpath.is_file():
            report.add(f"{gpath}: listed in meta.json but missing")
        else:
            with gpath.open(newline="") as f:
                grid_rows = list(csv.DictReader(f))
            grid_tiles = lambda r: [t for m in maptypes if r.get(aerial_column(m))  # noqa: E731
                                    for t in [tile_path(r, m)] if t is not None]
            for i, (r, loaded) in enumerate(_prefetched(grid_rows, grid_tiles, pool), start=2):
                try:
                    centre = float(r["lat"]), float(r["lon"])
                except (KeyError, TypeError, ValueError) as ex:
                    report.add(f"{gpath}:{i}: bad lat/lon ({ex})")
                    continue
                for m in maptypes:
                    if r.get(aerial_column(m)):
                        tile = tile_path(r, m)
                        if tile is None:
                            report.add(f"{gpath}:{i}: {aerial_column(m)} path {r[aerial_column(m)]!r} is not "
                                       f"inside the dataset folder {out}")
                            continue
                        _check_image(tile, size, report, f"grid {m} tile",
                                     provenance.record(expect[m], *centre) if expect else None,
                                     loaded=loaded[tile])
    return report
