"""``datasets_tools verify``: check an AG dataset against the contract of ARCHITECTURE.md §4.

Every listed file present and decodable, the schema complete, coordinates plausible (finite, in range,
UTM consistent with lat/lon, one UTM zone). Returns the problems found; the CLI exits non-zero on any.
"""

from __future__ import annotations

import csv
import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import utm
from tqdm import tqdm

from .build import MANIFEST_BASE, SCHEMA_VERSION
from .fetch import decode_image

META_KEYS = ("schema_version", "dataset", "source_root", "tile_source", "maptypes", "zoom", "size_px",
             "metres_per_pixel", "split", "created", "tool_version", "attribution")


@dataclass
class VerifyReport:
    rows: int = 0
    files_checked: int = 0
    problems: list[str] = field(default_factory=list)

    def add(self, msg: str) -> None:
        self.problems.append(msg)


def _check_image(path: Path, size: int | None, report: VerifyReport, what: str) -> None:
    report.files_checked += 1
    if not path.is_file():
        report.add(f"{path}: {what} missing")
        return
    img = decode_image(path.read_bytes())
    if img is None:
        report.add(f"{path}: {what} not decodable (truncated or corrupt)")
    elif size is not None and img.shape[:2] != (size, size):
        report.add(f"{path}: {what} is {img.shape[1]}x{img.shape[0]}, meta.json says {size}x{size}")


def _check_lidar(path: Path, report: VerifyReport) -> None:
    report.files_checked += 1
    if not path.is_file():
        report.add(f"{path}: LiDAR file missing")
        return
    n = path.stat().st_size
    per_point = 20 if path.name.endswith(".pcd.bin") else 16 if path.suffix == ".bin" else 4
    if n == 0 or n % per_point:
        report.add(f"{path}: {n} bytes is not a whole number of {per_point}-byte points")


def verify(out: Path | str, check_raw: bool = True, progress: bool = True) -> VerifyReport:
    out = Path(out)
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
    root = Path(meta.get("source_root", "."))

    man_path = out / "manifest.csv"
    if not man_path.is_file():
        report.add(f"{man_path}: missing")
        return report
    with man_path.open(newline="") as f:
        reader = csv.DictReader(f)
        cols = reader.fieldnames or []
        rows = list(reader)
    need = list(MANIFEST_BASE) + [f"aerial_{m}" for m in maptypes]
    absent = [c for c in need if c not in cols]
    if absent:
        report.add(f"{man_path}: columns missing: {', '.join(absent)}")
        return report
    if not rows:
        report.add(f"{man_path}: no rows")
    report.rows = len(rows)
    zones = set()
    for i, r in enumerate(tqdm(rows, desc="verify", disable=not progress, leave=False), start=2):
        where = f"{man_path}:{i} ({r['seq']}/{r['frame']})"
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
        try:
            e2, n2, _, _ = utm.from_latlon(lat, lon, force_zone_number=int(zone[:-1]), force_zone_letter=zone[-1])
            if math.hypot(e2 - e, n2 - n) > 1.0:
                report.add(f"{where}: UTM ({e:.1f}, {n:.1f}) disagrees with lat/lon by {math.hypot(e2 - e, n2 - n):.1f} m")
        except (ValueError, IndexError) as ex:
            report.add(f"{where}: bad UTM zone {zone!r} ({ex})")
        if r["split"] not in ("train", "test"):
            report.add(f"{where}: split {r['split']!r} is neither train nor test")
        for m in maptypes:
            _check_image(out / r[f"aerial_{m}"], size, report, f"{m} tile")
        if check_raw:
            _check_image(root / r["image"], None, report, "camera image")
            if r["lidar"]:
                _check_lidar(root / r["lidar"], report)
    if len(zones) > 1:
        report.add(f"{man_path}: several UTM zones {sorted(zones)}: metric positives need one")
    grid = meta.get("grid")
    if grid:
        gpath = out / grid.get("file", "aerial_grid.csv")
        if not gpath.is_file():
            report.add(f"{gpath}: listed in meta.json but missing")
        else:
            with gpath.open(newline="") as f:
                for r in csv.DictReader(f):
                    for m in maptypes:
                        if r.get(f"aerial_{m}"):
                            _check_image(out / r[f"aerial_{m}"], size, report, f"grid {m} tile")
    return report
