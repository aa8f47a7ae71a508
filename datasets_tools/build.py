"""``datasets_tools build``: a raw driving log + a tile source -> an aerial-ground (AG) dataset.

Writes (ARCHITECTURE.md §4) ``manifest.csv``, ``meta.json`` and ``aerial/<maptype>/<seq>/<frame>.png``;
with ``grid`` also ``aerial_grid.csv`` and ``aerial/<maptype>/_grid/<id>.png``; ``failures.csv`` when
something could not be fetched and ``skipped_frames.csv`` for frames the reader rejected. Tiles already
written are kept (a rerun resumes); fetched source tiles live in a cache keyed by the request.
"""

from __future__ import annotations

import csv
import io
import json
import math
import os
from collections import OrderedDict
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path

import cv2
import numpy as np
import utm
from tqdm import tqdm

from . import __version__
from .fetch import Failure, Fetcher, FetchPolicy, decode_image
from .frames import FrameRecord, ReadResult
from .kitti360_format import atomic_write_bytes, atomic_write_text
from .sources.base import TileSource
from .tiles import metres_per_pixel

SCHEMA_VERSION = 1
MANIFEST_BASE = ("seq", "frame", "split", "timestamp", "lat", "lon", "alt", "yaw", "utm_e", "utm_n", "utm_zone",
                 "image", "lidar")
GRID_DIR = "_grid"


class BuildError(RuntimeError):
    pass


@dataclass
class BuildConfig:
    dataset: str
    root: Path
    out: Path
    maptypes: list[str]
    zoom: int = 20
    size: int = 320
    train_ratio: float = 0.85
    every: int = 1
    grid_stride: float | None = None  # metres; None = no grid database
    grid_margin: float = 50.0  # metres around the drives' bounding box
    allow_missing: bool = False
    recommended_crop: int = 256  # what agplace.data centre-crops from each tile


@dataclass
class BuildReport:
    frames: int = 0
    train: int = 0
    test: int = 0
    skipped_frames: int = 0
    written: int = 0
    reused: int = 0
    missing: list[tuple[str, str, str]] = field(default_factory=list)  # (maptype, seq, frame or grid id)
    grid_points: int = 0
    fetch_stats: dict = field(default_factory=dict)


def tile_relpath(maptype: str, seq: str, frame: int | str) -> str:
    name = f"{frame:010d}" if isinstance(frame, int) else str(frame)
    return f"aerial/{maptype}/{seq}/{name}.png"


def split_frames(frames: list[FrameRecord], train_ratio: float) -> dict[tuple[str, int], str]:
    """Per sequence, the first ``train_ratio`` of its frames (in frame order) are train, the rest test."""
    if not 0.0 <= train_ratio <= 1.0:
        raise BuildError(f"--train-ratio must lie in [0, 1], got {train_ratio}")
    by_seq: dict[str, list[FrameRecord]] = {}
    for f in frames:
        by_seq.setdefault(f.seq, []).append(f)
    out = {}
    for seq, fs in by_seq.items():
        fs = sorted(fs, key=lambda f: f.frame)
        n_train = int(math.floor(len(fs) * train_ratio + 1e-9))
        for i, f in enumerate(fs):
            out[(seq, f.frame)] = "train" if i < n_train else "test"
    return out


def subsample(frames: list[FrameRecord], every: int) -> list[FrameRecord]:
    """Every ``every``-th frame of each sequence (by position, starting with the first)."""
    if every < 1:
        raise BuildError(f"--every must be >= 1, got {every}")
    out, count = [], {}
    for f in frames:
        k = count.get(f.seq, 0)
        count[f.seq] = k + 1
        if k % every == 0:
            out.append(f)
    return out


def grid_points(frames: list[FrameRecord], stride: float, margin: float) -> list[dict]:
    """A regular UTM grid over the drives' bounding box plus ``margin``, row-major from the north-west."""
    if stride <= 0:
        raise BuildError(f"--grid must be a positive stride in metres, got {stride}")
    zone = frames[0].utm_zone
    num, letter = int(zone[:-1]), zone[-1]
    e = np.array([f.utm_e for f in frames])
    n = np.array([f.utm_n for f in frames])
    es = np.arange(e.min() - margin, e.max() + margin + 1e-6, stride)
    ns = np.arange(n.max() + margin, n.min() - margin - 1e-6, -stride)
    pts = []
    for r, nn in enumerate(ns):
        for c, ee in enumerate(es):
            lat, lon = utm.to_latlon(ee, nn, num, letter)
            pts.append({"id": f"{len(pts):06d}", "row": r, "col": c, "lat": float(lat), "lon": float(lon),
                        "utm_e": float(ee), "utm_n": float(nn), "utm_zone": zone})
    return pts


def _valid_tile(path: Path, size: int) -> bool:
    if not path.is_file():
        return False
    img = decode_image(path.read_bytes())
    return img is not None and img.shape[:2] == (size, size)


def _png(rgb: np.ndarray) -> bytes:
    ok, buf = cv2.imencode(".png", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
    if not ok:
        raise BuildError("PNG encoding failed")
    return buf.tobytes()


class _TileCache:
    """Decoded source images by key, least recently used dropped first (consecutive frames share tiles)."""

    def __init__(self, files: dict[str, Path], capacity: int = 512) -> None:
        self.files = files
        self.capacity = capacity
        self._d: OrderedDict[str, np.ndarray] = OrderedDict()

    def __getitem__(self, key: str) -> np.ndarray:
        if key in self._d:
            self._d.move_to_end(key)
            return self._d[key]
        img = decode_image(self.files[key].read_bytes())
        if img is None:
            raise BuildError(f"{self.files[key]}: source tile became undecodable")
        self._d[key] = img
        if len(self._d) > self.capacity:
            self._d.popitem(last=False)
        return img


def _render_tiles(items: list[tuple[str, float, float, Path]], maptype: str, source: TileSource, fetcher: Fetcher,
                  size: int, progress: bool, report: BuildReport) -> tuple[set[str], list[Failure]]:
    """Fetch and write the tiles of ``items`` = [(name, lat, lon, out path)]; returns (names missing, failures)."""
    todo = []
    for name, lat, lon, path in items:
        if _valid_tile(path, size):
            report.reused += 1
        else:
            todo.append((name, lat, lon, path))
    if not todo:
        return set(), []
    reqs = {name: source.requests_for(lat, lon, maptype) for name, lat, lon, _ in todo}
    files, failures = fetcher.fetch([r for rs in reqs.values() for r in rs], desc=f"fetch {maptype}")
    cache = _TileCache(files)
    missing = set()
    for name, lat, lon, path in tqdm(todo, desc=f"write {maptype}", disable=not progress, leave=False):
        if any(r.key not in files for r in reqs[name]):
            missing.add(name)
            continue
        crop = source.assemble(lat, lon, maptype, cache)
        atomic_write_bytes(path, _png(crop))
        report.written += 1
    return missing, failures


def _csv_text(columns, rows) -> str:
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=list(columns), lineterminator="\n")
    w.writeheader()
    for r in rows:
        w.writerow(r)
    return buf.getvalue()


def _created() -> str:
    """Creation time, or SOURCE_DATE_EPOCH's when set (reproducible builds)."""
    epoch = os.environ.get("SOURCE_DATE_EPOCH")
    t = datetime.fromtimestamp(int(epoch), timezone.utc) if epoch else datetime.now(timezone.utc)
    return t.replace(microsecond=0).isoformat()


def build(cfg: BuildConfig, result: ReadResult, source: TileSource, policy: FetchPolicy, cache_dir: Path | None,
          progress: bool = True, log=print) -> BuildReport:
    """Build the dataset in ``cfg.out`` from the reader's ``result``; see the module docstring."""
    out = Path(cfg.out)
    report = BuildReport(skipped_frames=len(result.skipped))
    frames = subsample(sorted(result.frames, key=lambda f: (f.seq, f.frame)), cfg.every)
    if not frames:
        raise BuildError(f"{cfg.root}: the {cfg.dataset} reader found no usable frames "
                         f"({len(result.skipped)} skipped)")
    if not cfg.maptypes:
        raise BuildError("no map types given (--maptypes)")
    out.mkdir(parents=True, exist_ok=True)
    if result.skipped:
        atomic_write_text(out / "skipped_frames.csv", _csv_text(
            ("seq", "frame", "reason"), [{"seq": s.seq, "frame": s.frame, "reason": s.reason} for s in result.skipped]))
        log(f"{len(result.skipped)} frames skipped by the reader: see {out / 'skipped_frames.csv'}")
    splits = split_frames(frames, cfg.train_ratio)
    fetcher = Fetcher(source, cache_dir, policy, progress)
    missing_frames: set[tuple[str, int]] = set()
    failure_rows = []
    for maptype in cfg.maptypes:
        items = [(f"{f.seq}/{f.frame}", f.lat, f.lon, out / tile_relpath(maptype, f.seq, f.frame)) for f in frames]
        missing, failures = _render_tiles(items, maptype, source, fetcher, cfg.size, progress, report)
        for name in sorted(missing):
            seq, frame = name.rsplit("/", 1)
            missing_frames.add((seq, int(frame)))
            report.missing.append((maptype, seq, frame))
        failure_rows += [{"maptype": maptype, "request": f.label, "status": f.status or "", "error": f.error,
                          "attempts": f.attempts} for f in failures]

    grid_rows = []
    if cfg.grid_stride:
        pts = grid_points(frames, cfg.grid_stride, cfg.grid_margin)
        report.grid_points = len(pts)
        for maptype in cfg.maptypes:
            items = [(p["id"], p["lat"], p["lon"], out / tile_relpath(maptype, GRID_DIR, p["id"])) for p in pts]
            missing, failures = _render_tiles(items, maptype, source, fetcher, cfg.size, progress, report)
            report.missing += [(maptype, GRID_DIR, m) for m in sorted(missing)]
            failure_rows += [{"maptype": maptype, "request": f.label, "status": f.status or "", "error": f.error,
                              "attempts": f.attempts} for f in failures]
            for p in pts:
                p[f"aerial_{maptype}"] = "" if p["id"] in missing else tile_relpath(maptype, GRID_DIR, p["id"])
        grid_rows = pts
        cols = ("id", "row", "col", "lat", "lon", "utm_e", "utm_n", "utm_zone") + tuple(
            f"aerial_{m}" for m in cfg.maptypes)
        atomic_write_text(out / "aerial_grid.csv", _csv_text(cols, grid_rows))

    rows = []
    for f in frames:
        if (f.seq, f.frame) in missing_frames:
            continue
        row = {k: getattr(f, k) for k in MANIFEST_BASE if k != "split"}
        row["split"] = splits[(f.seq, f.frame)]
        for m in cfg.maptypes:
            row[f"aerial_{m}"] = tile_relpath(m, f.seq, f.frame)
        rows.append(row)
    report.frames = len(rows)
    report.train = sum(r["split"] == "train" for r in rows)
    report.test = report.frames - report.train
    atomic_write_text(out / "manifest.csv", _csv_text(MANIFEST_BASE + tuple(f"aerial_{m}" for m in cfg.maptypes),
                                                      rows))
    if failure_rows:
        atomic_write_text(out / "failures.csv", _csv_text(("maptype", "request", "status", "error", "attempts"),
                                                          failure_rows))
    else:
        (out / "failures.csv").unlink(missing_ok=True)
    mean_lat = float(np.mean([f.lat for f in frames]))
    meta = {
        "schema_version": SCHEMA_VERSION,
        "dataset": cfg.dataset,
        "source_root": str(Path(cfg.root).resolve()),
        "tile_source": source.describe(),
        "maptypes": list(cfg.maptypes),
        "zoom": cfg.zoom,
        "scale": source.scale,
        "size_px": cfg.size,
        "metres_per_pixel": metres_per_pixel(mean_lat, cfg.zoom, source.scale),
        "recommended_crop_px": cfg.recommended_crop,
        "split": {"rule": "per sequence, in frame order: the first train_ratio of its frames are train, "
                          "the rest test", "train_ratio": cfg.train_ratio},
        "every": cfg.every,
        "counts": {"frames": report.frames, "train": report.train, "test": report.test,
                   "frames_missing_tiles": len(missing_frames), "skipped_by_reader": len(result.skipped),
                   "grid_points": report.grid_points},
        "grid": {"stride_m": cfg.grid_stride, "margin_m": cfg.grid_margin, "file": "aerial_grid.csv"}
        if cfg.grid_stride else None,
        "created": _created(),
        "tool_version": __version__,
        "attribution": source.attribution,
    }
    atomic_write_text(out / "meta.json", json.dumps(meta, indent=2) + "\n")
    report.fetch_stats = dict(fetcher.stats)
    return report
