"""``datasets_tools build``: a raw driving log + a tile source -> an aerial-ground (AG) dataset.

Writes (docs/architecture.md section 2) ``manifest.csv``, ``meta.json`` and ``aerial/<maptype>/<seq>/<frame>.png``;
with ``grid`` also ``aerial_grid.csv`` and ``aerial/<maptype>/_grid/<id>.png``; ``failures.csv`` when
something could not be fetched and ``skipped_frames.csv`` for frames the reader rejected. Tiles already
written are kept (a rerun resumes); fetched source tiles live in a cache keyed by the request.

Ground files the reader asks for (``ReadResult.derived``: nuScenes-AG's six-camera panoramas, LiDAR
sweeps accumulated into one cloud) are written first, into ``ground/<folder>/<seq>/<frame>``
(:mod:`datasets_tools.derived`), resumably too. The split is the per-sequence ratio (``split="ratio"``)
or one of the log's own named scene splits (``ReadResult.splits``, e.g. nuScenes' ``official``).

Every tile records what it was made from (:mod:`agplace.common.provenance`) and meta.json the build's
parameters and fingerprints. A rebuild into a folder that holds another build's dataset (other source,
map types, zoom, size, scale, ``every``, frames, split or grid) is refused, unless ``force``, which rewrites
the tiles that differ and removes the ones the new build does not list. Only what a build wrote is ever
removed: a PNG under ``aerial/`` without a provenance record, or a file under ``ground/`` outside what a
build makes there (:func:`datasets_tools.derived.built_files`), is someone else's, left in place and
counted in one log line. An ``--out`` that is, lies inside or holds the raw log or a local tile folder is
refused before anything is written (:func:`check_folders`). One build writes into a folder at a time
(:class:`agplace.common.files.OutputLock`); a rerun first removes the temporary files a killed run left
behind.
"""

from __future__ import annotations

import csv
import io
import json
import math
import os
from collections import OrderedDict
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path

import cv2
import numpy as np
import utm
from tqdm import tqdm

from agplace.common import provenance
from agplace.common.files import OutputLock, atomic_write_bytes, atomic_write_text, clean_stale_temporaries
from agplace.common.schema import (
    DERIVED_DIR,
    DERIVED_KEY,
    GRID_COLUMNS,
    GRID_DIR,
    GRID_FILE,
    LIDAR_TO_VEHICLE_KEY,
    MANIFEST_COLUMNS,
    SCHEMA_VERSION,
    aerial_column,
)
from agplace.data.io import decode_image

from . import __version__
from . import derived as derived_files
from .fetch import Failure, Fetcher, FetchPolicy
from .frames import FrameRecord, ReadResult, SkippedFrame
from .sources.base import TileSource
from .tiles import metres_per_pixel

RATIO_SPLIT = "ratio"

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
    split: str = RATIO_SPLIT  # "ratio": per sequence train_ratio; else a split the reader offers (ReadResult.splits)
    every: int = 1
    grid_stride: float | None = None  # metres; None = no grid database
    grid_margin: float = 50.0  # metres around the drives' bounding box
    allow_missing: bool = False
    recommended_crop: int = 256  # what agplace.data centre-crops from each tile
    force: bool = False  # rebuild a folder holding a dataset built with other parameters, rewriting what differs
    workers: int = 0  # threads making the reader's ground files (0: one per core, up to 8)
    # the per-frame offsets the positions were moved by (datasets_tools.position_offsets: file, sha256, frames)
    position_offsets: dict | None = None


@dataclass
class BuildReport:
    frames: int = 0
    train: int = 0
    test: int = 0
    skipped_frames: int = 0
    written: int = 0
    reused: int = 0
    removed: int = 0  # tiles (and ground files) of another build that the new one does not list (force)
    derived_written: int = 0  # ground files made by this run (panoramas, accumulated clouds)
    derived_reused: int = 0
    derived_failed: int = 0  # frames left out because their ground file could not be made
    temporaries: int = 0  # stale temporary files of an interrupted run, removed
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


def frame_splits(cfg: BuildConfig, frames: list[FrameRecord], result: ReadResult) -> dict[tuple[str, int], str]:
    """Each frame's split: the per-sequence ratio (``cfg.split == "ratio"``), or the reader's named sequence
    split ``cfg.split``, which must place every sequence and leave both splits non-empty."""
    if cfg.split == RATIO_SPLIT:
        return split_frames(frames, cfg.train_ratio)
    if cfg.split not in result.splits:
        offered = ", ".join([RATIO_SPLIT, *sorted(result.splits)])
        raise BuildError(f"--split {cfg.split}: the {cfg.dataset} reader offers {offered}")
    named = result.splits[cfg.split]
    unplaced = sorted({f.seq for f in frames} - set(named.of))
    if unplaced:
        shown = ", ".join(unplaced[:5]) + (f" and {len(unplaced) - 5} more" if len(unplaced) > 5 else "")
        raise BuildError(f"--split {cfg.split} ({named.description}) does not place {shown}")
    out = {(f.seq, f.frame): named.of[f.seq] for f in frames}
    for want in ("train", "test"):
        if want not in out.values():
            raise BuildError(f"--split {cfg.split} leaves no {want} frame among the {len(frames)} read "
                             f"({named.description})")
    return out


def split_record(cfg: BuildConfig, result: ReadResult) -> dict:
    """meta.json's ``split``: the rule in words and its parameters."""
    if cfg.split == RATIO_SPLIT:
        return {"rule": "per sequence, in frame order: the first train_ratio of its frames are train, the rest test",
                "train_ratio": cfg.train_ratio}
    named = result.splits[cfg.split]
    return {"rule": f"by sequence: {named.description}", "name": named.name,
            "train_sequences": sorted(s for s, v in named.of.items() if v == "train"),
            "test_sequences": sorted(s for s, v in named.of.items() if v == "test")}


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


@dataclass(frozen=True)
class Grid:
    """A regular UTM grid, row-major from the north-west: ``ns`` northings (rows, north to south) x ``es``
    eastings (columns, west to east) in ``zone``; ``lat``, ``lon`` [rows * cols] the points' positions."""

    es: np.ndarray
    ns: np.ndarray
    zone: str
    lat: np.ndarray
    lon: np.ndarray

    def __len__(self) -> int:
        return len(self.es) * len(self.ns)

    @property
    def shape(self) -> tuple[int, int]:
        return len(self.ns), len(self.es)

    def ids(self) -> list[str]:
        """Point ids, ``000000`` onwards in row-major order."""
        return [f"{k:06d}" for k in range(len(self))]

    def records(self) -> list[dict]:
        """One dict per point (the rows of ``aerial_grid.csv``, before the tile columns)."""
        cols = len(self.es)
        es, ns, lat, lon = self.es.tolist(), self.ns.tolist(), self.lat.tolist(), self.lon.tolist()
        return [{"id": f"{k:06d}", "row": k // cols, "col": k % cols, "lat": lat[k], "lon": lon[k],
                 "utm_e": es[k % cols], "utm_n": ns[k // cols], "utm_zone": self.zone} for k in range(len(self))]


def selected_frames(cfg: BuildConfig, result: ReadResult) -> list[FrameRecord]:
    """The reader's frames in (seq, frame) order, every ``cfg.every``-th kept; raises :class:`BuildError`
    when none is left or no map type is asked for (what ``build`` and its dry-run plan both refuse)."""
    frames = subsample(sorted(result.frames, key=lambda f: (f.seq, f.frame)), cfg.every)
    if not frames:
        raise BuildError(f"{cfg.root}: the {cfg.dataset} reader found no usable frames "
                         f"({len(result.skipped)} skipped)")
    if not cfg.maptypes:
        raise BuildError("no map types given (--maptypes)")
    return frames


def check_source(cfg: BuildConfig, source: TileSource) -> None:
    """Raise :class:`BuildError` unless ``source`` was made for ``cfg``'s zoom and crop size: the source
    fetches and crops at its own, while meta.json, the tiles' provenance and the check of tiles already
    written take ``cfg``'s (what ``build`` and its dry-run plan both refuse, before anything is fetched)."""
    name = source.name or type(source).__name__
    differ = [f"{what} {mine} in the build config, {theirs} in the {name} source"
              for what, mine, theirs in (("zoom", cfg.zoom, source.zoom), ("size", cfg.size, source.size))
              if int(mine) != int(theirs)]
    if differ:
        raise BuildError(f"tile source and build disagree: {'; '.join(differ)} (make both with the same zoom "
                         "and size)")


def check_folders(cfg: BuildConfig, source: TileSource) -> None:
    """Raise :class:`BuildError` when ``cfg.out`` is the raw log's folder or a folder the source reads in
    place (a local pyramid), lies inside one or holds one: a build there would write among its own input,
    and a forced rebuild remove it (what ``build`` and its dry-run plan both refuse, before anything is
    written)."""
    out = Path(cfg.out).resolve()
    inputs = {"--root": (Path(cfg.root), "the raw log"),
              **{flag: (folder, "a tile folder read in place") for flag, folder in source.local_folders().items()}}
    for flag, (folder, what) in inputs.items():
        given = folder.resolve()
        if out == given:
            where = f"--out {cfg.out} and {flag} {folder} ({what}) are the same folder"
        elif out.is_relative_to(given):
            where = f"--out {cfg.out} lies inside {flag} {folder} ({what})"
        elif given.is_relative_to(out):
            where = f"{flag} {folder} ({what}) lies inside --out {cfg.out}"
        else:
            continue
        raise BuildError(f"{where}: a build writes outside what it reads; choose another --out")


def make_grid(frames: list[FrameRecord], stride: float, margin: float) -> Grid:
    """A regular UTM grid over the drives' bounding box plus ``margin``, row-major from the north-west,
    in the first frame's zone; positions by ``utm.to_latlon`` on arrays (the same values as point by point)."""
    if stride <= 0:
        raise BuildError(f"--grid must be a positive stride in metres, got {stride}")
    zones = sorted({f.utm_zone for f in frames})
    if len(zones) > 1:
        raise BuildError(f"--grid: the frames lie in several UTM zones ({', '.join(zones)}: regions far apart); "
                         "build one dataset per region (nuscenes: --reader-opt locations=...) for a grid database")
    zone = frames[0].utm_zone
    num, letter = int(zone[:-1]), zone[-1]
    e = np.fromiter((f.utm_e for f in frames), dtype=np.float64, count=len(frames))
    n = np.fromiter((f.utm_n for f in frames), dtype=np.float64, count=len(frames))
    es = np.arange(e.min() - margin, e.max() + margin + 1e-6, stride)
    ns = np.arange(n.max() + margin, n.min() - margin - 1e-6, -stride)
    ee, nn = np.meshgrid(es, ns)
    lat, lon = utm.to_latlon(ee.ravel(), nn.ravel(), num, letter)
    return Grid(es, ns, zone, np.asarray(lat, dtype=np.float64), np.asarray(lon, dtype=np.float64))


def grid_points(frames: list[FrameRecord], stride: float, margin: float) -> list[dict]:
    """A regular UTM grid over the drives' bounding box plus ``margin``, row-major from the north-west
    (:func:`make_grid`, one dict per point)."""
    return make_grid(frames, stride, margin).records()


def _reusable(path: Path, size: int, expected: dict) -> bool:
    """A tile already written by this very build: its provenance matches and it decodes at ``size``."""
    if not path.is_file():
        return False
    data = path.read_bytes()
    if not provenance.matches(provenance.read_bytes(data), expected):
        return False
    img = decode_image(data)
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
                  size: int, params: dict, progress: bool, report: BuildReport) -> tuple[set[str], list[Failure]]:
    """Fetch and write the tiles of ``items`` = [(name, lat, lon, out path)], each with its provenance
    (``params``: :func:`provenance.tile_params`); returns (names missing, failures)."""
    todo = []
    for name, lat, lon, path in items:
        if _reusable(path, size, provenance.record(params, lat, lon)):
            report.reused += 1
        else:
            todo.append((name, lat, lon, path))
    if not todo:
        return set(), []
    plan = source.plan(np.array([t[1] for t in todo]), np.array([t[2] for t in todo]), maptype)
    files, failures = fetcher.fetch(plan.requests(), desc=f"fetch {maptype}")
    complete = plan.complete(files)
    cache = _TileCache(files)
    missing = set()
    for k, (name, lat, lon, path) in enumerate(tqdm(todo, desc=f"write {maptype}", disable=not progress,
                                                     leave=False)):
        if not complete[k]:
            missing.add(name)
            continue
        crop = source.assemble(lat, lon, maptype, cache)
        atomic_write_bytes(path, provenance.embed(_png(crop), provenance.record(params, lat, lon)))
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
    t = datetime.fromtimestamp(int(epoch), UTC) if epoch else datetime.now(UTC)
    return t.replace(microsecond=0).isoformat()


def build_params(cfg: BuildConfig, source: TileSource, result: ReadResult | None = None) -> dict:
    """What a dataset is made from, besides the raw frames themselves: recorded in meta.json
    (``fingerprint.params``) and compared on a rebuild. A named split (``split``) and the reader's ground
    files (``derived``) appear only when used, so the parameters of a build without them are unchanged."""
    params = {"dataset": cfg.dataset, "source_root": str(Path(cfg.root).resolve()), "tile_source": source.identity(),
              "maptypes": list(cfg.maptypes), "zoom": int(cfg.zoom), "size_px": int(cfg.size),
              "scale": int(source.scale), "every": int(cfg.every), "train_ratio": float(cfg.train_ratio),
              "grid": {"stride_m": cfg.grid_stride, "margin_m": cfg.grid_margin} if cfg.grid_stride else None}
    if cfg.split != RATIO_SPLIT:
        params["split"] = cfg.split
    if result is not None and result.derived:
        params["derived"] = {c: d.describe() for c, d in sorted(result.derived.items())}
    if cfg.position_offsets:
        params["position_offsets"] = dict(cfg.position_offsets)
    return params


def param_changes(meta_path: Path, params: dict) -> list[str]:
    """How ``params`` differ from those of the dataset already in the folder (meta.json), in words; empty
    when there is no meta.json or it predates fingerprints (its tiles, having no provenance, are rewritten)."""
    try:
        old = json.loads(meta_path.read_text()).get("fingerprint", {}).get("params")
    except (OSError, ValueError, AttributeError):
        return []
    if not isinstance(old, dict):
        return []
    return [f"{k} {json.dumps(old.get(k))} -> {json.dumps(params.get(k))}" for k in dict.fromkeys([*params, *old])
            if old.get(k) != params.get(k)]


def _check_folder(out: Path, params: dict, planned: dict[Path, dict], force: bool, report: BuildReport,
                  log, result: ReadResult | None = None, ground: set[Path] | None = None,
                  source_root: Path | None = None) -> None:
    """Refuse (unless ``force``) a folder holding another build's dataset: other parameters in meta.json,
    tiles recorded as made from other parameters or centres, tiles this build does not list, ground files
    (``ground/``) made with other parameters or not listed (``ground``: the ones this build makes). With
    ``force`` the tiles and ground files not listed are removed, and the files a build made in a ground
    folder made with other parameters (the differing tiles are rewritten as the build goes). Files no build
    wrote are neither a reason to refuse nor removed: they are left, and one log line counts them."""
    changes = param_changes(out / "meta.json", params)
    conflicts = []
    for path, expected in planned.items():
        if path.is_file():
            found = provenance.read(path)
            if found is not None and not provenance.matches(found, expected):
                conflicts.append((path, provenance.differences(found, expected)))
    aerial = out / "aerial"
    unlisted, foreign = _unlisted_tiles(aerial, planned)
    derived = list(result.derived.values()) if result is not None else []
    stale = [(d, why) for d in derived if (why := derived_files.conflict(out, d, source_root or out))]
    stale_folders = {derived_files.folder_of(out, d) for d, _ in stale}
    current = {derived_files.folder_of(out, d) for d in derived}
    ground_dir, ground = out / DERIVED_DIR, ground or set()
    made, foreign_ground = derived_files.built_files(ground_dir) if ground_dir.is_dir() else ([], [])
    # ground files this build does not make (other frames, a column it no longer derives, that column's marker)
    unlisted_ground = [p for p in made if p not in ground
                       and not (p.name == derived_files.MARKER and p.parent in current)
                       and not any(f in p.parents for f in stale_folders)]
    if not (changes or conflicts or unlisted or stale or unlisted_ground):
        _note_foreign(out, foreign + foreign_ground, log)
        return
    what = []
    if changes:
        what.append("meta.json's parameters differ (" + "; ".join(changes) + ")")
    if conflicts:
        path, diff = conflicts[0]
        what.append(f"{len(conflicts)} tiles were made from other parameters (e.g. {path}: {', '.join(diff)})")
    if unlisted:
        what.append(f"{len(unlisted)} tiles are not part of this build (e.g. {unlisted[0]})")
    what += [why for _, why in stale]
    if unlisted_ground:
        what.append(f"{len(unlisted_ground)} ground files are not part of this build (e.g. {unlisted_ground[0]})")
    if not force:
        raise BuildError(f"{out} holds a dataset built with other parameters: " + "; ".join(what)
                         + ". Choose another --out, or pass --force to rewrite what differs")
    log(f"--force: rebuilding {out}: " + "; ".join(what))
    _note_foreign(out, foreign + foreign_ground, log)
    for name in ("meta.json", "manifest.csv"):  # until the rebuild ends, the folder is no dataset at all
        (out / name).unlink(missing_ok=True)
    for p in unlisted + unlisted_ground:
        p.unlink(missing_ok=True)
    report.removed = len(unlisted) + len(unlisted_ground) + sum(derived_files.clear(out, d) for d, _ in stale)
    for top in (aerial, ground_dir):
        for d in sorted((d for d in top.rglob("*") if d.is_dir()), key=lambda d: len(d.parts), reverse=True):
            if not any(d.iterdir()):
                d.rmdir()


def _unlisted_tiles(aerial: Path, planned: dict[Path, dict]) -> tuple[list[Path], list[Path]]:
    """The PNGs under ``aerial`` this build does not list, sorted, as (another build's: they carry a
    provenance record; someone else's: they do not)."""
    built, foreign = [], []
    for p in sorted(aerial.rglob("*.png")) if aerial.is_dir() else []:
        if p not in planned:
            (built if provenance.is_record(provenance.read(p)) else foreign).append(p)
    return built, foreign


def _note_foreign(out: Path, foreign: list[Path], log) -> None:
    """One log line for the files in ``out`` that no build wrote, which it leaves where they are."""
    if foreign:
        files = "1 file" if len(foreign) == 1 else f"{len(foreign)} files"
        log(f"{out}: kept {files} that no build wrote (PNGs under aerial/ without an agplace "
            f"provenance record, files under {DERIVED_DIR}/ outside what a build makes there), e.g. {foreign[0]}")


def build(cfg: BuildConfig, result: ReadResult, source: TileSource, policy: FetchPolicy, cache_dir: Path | None,
          progress: bool = True, log=print) -> BuildReport:
    """Build the dataset in ``cfg.out`` from the reader's ``result``; see the module docstring.

    Raises :class:`BuildError` for bad input or a folder holding another build's dataset (without
    ``cfg.force``), :class:`agplace.common.files.FolderLocked` while another build writes into it."""
    out = Path(cfg.out)
    check_source(cfg, source)
    check_folders(cfg, source)
    frames = selected_frames(cfg, result)
    splits = frame_splits(cfg, frames, result)
    check_derived(result, frames)
    out.mkdir(parents=True, exist_ok=True)
    with OutputLock(out, "build") as lock:
        if lock.stale:
            log(f"{lock.path}: taking over the lock of an earlier build that is no longer running ({lock.stale})")
        report = BuildReport(skipped_frames=len(result.skipped), temporaries=clean_stale_temporaries(out))
        if report.temporaries:
            log(f"{out}: removed {report.temporaries} temporary files left by an interrupted run")
        return _build_locked(cfg, result, frames, splits, source, policy, cache_dir, progress, log, report)


def check_derived(result: ReadResult, frames: list[FrameRecord]) -> None:
    """Every selected frame's path in a derived column is its ground file, and has a recipe."""
    for column, d in result.derived.items():
        for f in frames:
            if getattr(f, column) != d.relpath(f.seq, f.frame) or (f.seq, f.frame) not in d.recipes:
                raise BuildError(f"the reader's {column} of {f.seq}/{f.frame} ({getattr(f, column)}) is not a ground "
                                 f"file it gave a recipe for")


def _make_derived(cfg: BuildConfig, result: ReadResult, frames: list[FrameRecord], progress: bool, log,
                  report: BuildReport) -> tuple[list[FrameRecord], list[SkippedFrame]]:
    """Write the reader's ground files of ``frames``; returns the frames that have all of theirs and the
    ones left out, with the reason."""
    failed: dict[tuple[str, int], str] = {}
    for column, d in sorted(result.derived.items()):
        keys = [(f.seq, f.frame) for f in frames if (f.seq, f.frame) not in failed]
        made = derived_files.make_files(cfg.out, cfg.root, d, keys, cfg.workers, progress)
        report.derived_written += made.written
        report.derived_reused += made.reused
        failed.update({k: f"{column} ({d.folder}) not made: {why}" for k, why in made.failed.items()})
    report.derived_failed = len(failed)
    if failed:
        log(f"{len(failed)} frames left out: their ground files could not be made (see skipped_frames.csv)")
    return ([f for f in frames if (f.seq, f.frame) not in failed],
            [SkippedFrame(seq, frame, why) for (seq, frame), why in sorted(failed.items())])


def _build_locked(cfg: BuildConfig, result: ReadResult, frames: list[FrameRecord], splits: dict[tuple[str, int], str],
                  source: TileSource, policy: FetchPolicy, cache_dir: Path | None, progress: bool, log,
                  report: BuildReport) -> BuildReport:
    out = Path(cfg.out)
    params = build_params(cfg, source, result)
    tparams = {m: provenance.tile_params(source.identity(), m, cfg.zoom, cfg.size, source.scale) for m in cfg.maptypes}
    pts = make_grid(frames, cfg.grid_stride, cfg.grid_margin).records() if cfg.grid_stride else []
    planned = {out / tile_relpath(m, f.seq, f.frame): provenance.record(tparams[m], f.lat, f.lon)
               for m in cfg.maptypes for f in frames}
    planned.update({out / tile_relpath(m, GRID_DIR, p["id"]): provenance.record(tparams[m], p["lat"], p["lon"])
                    for m in cfg.maptypes for p in pts})
    ground = {out / d.relpath(f.seq, f.frame) for d in result.derived.values() for f in frames}
    _check_folder(out, params, planned, cfg.force, report, log, result, ground, Path(cfg.root))
    frames, left_out = _make_derived(cfg, result, frames, progress, log, report)
    skipped = sorted([*result.skipped, *left_out], key=lambda s: (s.seq, isinstance(s.frame, str),
                                                                   s.frame if isinstance(s.frame, int) else 0,
                                                                   str(s.frame)))
    report.skipped_frames = len(skipped)
    if skipped:
        atomic_write_text(out / "skipped_frames.csv", _csv_text(
            ("seq", "frame", "reason"), [{"seq": s.seq, "frame": s.frame, "reason": s.reason} for s in skipped]))
        if result.skipped:
            log(f"{len(result.skipped)} frames skipped by the reader: see {out / 'skipped_frames.csv'}")
    else:
        (out / "skipped_frames.csv").unlink(missing_ok=True)
    if not frames:
        raise BuildError(f"{out}: no frame left: the ground files of all {len(left_out)} could not be made (see "
                         f"{out / 'skipped_frames.csv'})")
    fetcher = Fetcher(source, cache_dir, policy, progress)
    missing_frames: set[tuple[str, int]] = set()
    failure_rows = []
    for maptype in cfg.maptypes:
        items = [(f"{f.seq}/{f.frame}", f.lat, f.lon, out / tile_relpath(maptype, f.seq, f.frame)) for f in frames]
        missing, failures = _render_tiles(items, maptype, source, fetcher, cfg.size, tparams[maptype], progress,
                                          report)
        for name in sorted(missing):
            seq, frame = name.rsplit("/", 1)
            missing_frames.add((seq, int(frame)))
            report.missing.append((maptype, seq, frame))
        failure_rows += [{"maptype": maptype, "request": f.label, "status": f.status or "", "error": f.error,
                          "attempts": f.attempts} for f in failures]

    grid_rows = []
    if cfg.grid_stride:
        report.grid_points = len(pts)
        for maptype in cfg.maptypes:
            items = [(p["id"], p["lat"], p["lon"], out / tile_relpath(maptype, GRID_DIR, p["id"])) for p in pts]
            missing, failures = _render_tiles(items, maptype, source, fetcher, cfg.size, tparams[maptype], progress,
                                              report)
            report.missing += [(maptype, GRID_DIR, m) for m in sorted(missing)]
            failure_rows += [{"maptype": maptype, "request": f.label, "status": f.status or "", "error": f.error,
                              "attempts": f.attempts} for f in failures]
            for p in pts:
                p[aerial_column(maptype)] = ("" if p["id"] in missing
                                             else tile_relpath(maptype, GRID_DIR, p["id"]))
        grid_rows = pts
        cols = GRID_COLUMNS + tuple(
            aerial_column(m) for m in cfg.maptypes)
        atomic_write_text(out / GRID_FILE, _csv_text(cols, grid_rows))
    else:
        (out / GRID_FILE).unlink(missing_ok=True)

    rows = []
    for f in frames:
        if (f.seq, f.frame) in missing_frames:
            continue
        row = {k: getattr(f, k) for k in MANIFEST_COLUMNS if k != "split"}
        row["split"] = splits[(f.seq, f.frame)]
        for m in cfg.maptypes:
            row[aerial_column(m)] = tile_relpath(m, f.seq, f.frame)
        rows.append(row)
    report.frames = len(rows)
    report.train = sum(r["split"] == "train" for r in rows)
    report.test = report.frames - report.train
    atomic_write_text(out / "manifest.csv",
                      _csv_text(MANIFEST_COLUMNS + tuple(aerial_column(m) for m in cfg.maptypes), rows))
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
        "split": split_record(cfg, result),
        "every": cfg.every,
        "counts": {"frames": report.frames, "train": report.train, "test": report.test,
                   "frames_missing_tiles": len(missing_frames), "skipped_by_reader": len(result.skipped),
                   "grid_points": report.grid_points}
        | ({"frames_without_ground_files": report.derived_failed} if result.derived else {}),
        "grid": {"stride_m": cfg.grid_stride, "margin_m": cfg.grid_margin, "file": GRID_FILE}
        if cfg.grid_stride else None,
        **({DERIVED_KEY: {c: d.describe() for c, d in sorted(result.derived.items())}} if result.derived else {}),
        **({LIDAR_TO_VEHICLE_KEY: {seq: result.lidar_to_vehicle[seq] for seq in sorted({r["seq"] for r in rows})}}
           if result.lidar_to_vehicle else {}),
        "created": _created(),
        "tool_version": __version__,
        "attribution": source.attribution,
        "fingerprint": {"params": params, "tiles": {m: provenance.fingerprint(tparams[m]) for m in cfg.maptypes}},
    }
    atomic_write_text(out / "meta.json", json.dumps(meta, indent=2) + "\n")
    report.fetch_stats = dict(fetcher.stats)
    return report
