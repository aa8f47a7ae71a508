"""``datasets_tools build --dry-run``: what a build would fetch and write, computed without doing it.

The plan is the build's own: the frames it keeps (sorted, ``every``), the grid points (:func:`make_grid`),
one crop per frame or grid point and map type, and the source requests the crops need, deduplicated across
all crops of a map type (:meth:`TileSource.plan`, on arrays for XYZ and local sources). Against the folder
and the cache as they are, it counts the crops whose tile file is already in ``--out`` (a rerun keeps
those whose provenance matches; a dry run does not open them), the distinct requests of the other crops
and how many of them are already in the tile cache (present, not decoded), and estimates the download
from the mean size of the cached tiles of this source when there are any.

Nothing is written (no folder, no lock, no cache) and no request is sent: sources are only asked for
their requests' keys and paths.
"""

from __future__ import annotations

import math
import os
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from agplace.common.schema import GRID_DIR

from . import derived as derived_files
from .build import (
    RATIO_SPLIT,
    BuildConfig,
    BuildError,
    Grid,
    build_params,
    check_derived,
    check_folders,
    check_source,
    frame_splits,
    make_grid,
    param_changes,
    selected_frames,
)
from .fetch import Fetcher
from .frames import FrameRecord, ReadResult
from .sources.base import TileSource
from .sources.crop_requests import TileGridRequests

SIZE_SAMPLE = 200  # cached (or pyramid) files whose mean size estimates the download


@dataclass
class MaptypePlan:
    """One map type: ``crops`` (frames + grid points), ``on_disk`` of them already written in ``--out``,
    ``requests`` distinct requests of the others, ``available`` of those already at hand (in the tile
    cache; for a source read in place, present in its folder), ``to_fetch`` the ones to send, ``missing``
    those a source read in place does not have; the estimated bytes to download when there is a basis."""

    maptype: str
    crops: int
    on_disk: int
    requests: int
    available: int
    to_fetch: int
    missing: int
    est_bytes: float | None = None
    est_basis: str = ""


@dataclass
class BuildPlan:
    """What ``build`` would do with a configuration, a reader's result and a source."""

    out: Path
    frames: int
    sequences: int
    train: int
    test: int
    skipped: int
    grid_shape: tuple[int, int] | None
    zoom: int
    source: str
    cacheable: bool
    maptypes: list[MaptypePlan] = field(default_factory=list)
    param_changes: list[str] = field(default_factory=list)
    derived: list[dict] = field(default_factory=list)  # per derived column: column, folder, files, on_disk, conflict
    seconds: float = 0.0
    unit: str = "requests"  # "tiles" when the source's requests are XYZ tiles

    @property
    def grid_points(self) -> int:
        return self.grid_shape[0] * self.grid_shape[1] if self.grid_shape else 0

    @property
    def crops(self) -> int:
        return sum(m.crops for m in self.maptypes)

    @property
    def requests(self) -> int:
        return sum(m.requests for m in self.maptypes)

    @property
    def to_fetch(self) -> int:
        return sum(m.to_fetch for m in self.maptypes)

    @property
    def missing(self) -> int:
        return sum(m.missing for m in self.maptypes)

    def as_dict(self) -> dict:
        return {"out": str(self.out), "frames": self.frames, "sequences": self.sequences, "train": self.train,
                "test": self.test, "skipped_by_reader": self.skipped, "grid_points": self.grid_points,
                "grid_shape": list(self.grid_shape) if self.grid_shape else None, "zoom": self.zoom,
                "source": self.source, "unit": self.unit, "crops": self.crops, "requests": self.requests,
                "to_fetch": self.to_fetch, "missing": self.missing, "maptypes": [dict(vars(m)) for m in self.maptypes],
                "param_changes": self.param_changes, "derived": self.derived, "seconds": self.seconds}

    def summary(self) -> str:
        what = self.unit
        lines = [f"dry run: nothing fetched, nothing written to {self.out}",
                 f"frames: {self.frames} in {self.sequences} sequences ({self.train} train, {self.test} test), "
                 f"{self.skipped} skipped by the reader"
                 + (f"; grid: {self.grid_shape[0]} x {self.grid_shape[1]} = {self.grid_points} points"
                    if self.grid_shape else "")]
        for d in self.derived:
            lines.append(f"ground files ({d['column']}, ground/{d['folder']}): {d['files']}, {d['on_disk']} already "
                         f"in --out, {d['files'] - d['on_disk']} to make from the raw log"
                         + (f"; {d['conflict']}: the build would be refused without --force" if d["conflict"] else ""))
        for m in self.maptypes:
            line = (f"{m.maptype}: {m.crops} crops, {m.on_disk} already in --out; the other {m.crops - m.on_disk} "
                    f"need {m.requests} distinct {what} (zoom {self.zoom}), ")
            if self.cacheable:
                line += f"{m.available} in the cache, {m.to_fetch} to fetch"
                if m.est_bytes is not None:
                    line += f" (~{_size(m.est_bytes)}, {m.est_basis})"
                elif m.to_fetch:
                    line += " (no size estimate: no tile of this source in the cache yet)"
            else:
                line += f"{m.available} present in the source's folder, {m.missing} missing"
            lines.append(line)
        tail = f"{self.to_fetch} to fetch" if self.cacheable else f"{self.missing} missing from the source's folder"
        lines.append(f"total: {self.crops} crops, {self.requests} distinct {what}, {tail}; "
                     f"planned in {self.seconds:.1f} s")
        if self.param_changes:
            lines.append(f"note: {self.out} holds a dataset built with other parameters ("
                         + "; ".join(self.param_changes) + "): the build would be refused without --force")
        return "\n".join(lines)


def _size(n: float) -> str:
    for unit in ("B", "KiB", "MiB", "GiB"):
        if n < 1024 or unit == "GiB":
            return f"{n:.0f} {unit}" if unit == "B" else f"{n:.1f} {unit}"
        n /= 1024
    return f"{n:.1f} TiB"


def split_counts(frames: list[FrameRecord], train_ratio: float) -> tuple[int, int]:
    """(train, test) frame counts of :func:`datasets_tools.build.split_frames`'s rule, without the table."""
    if not 0.0 <= train_ratio <= 1.0:
        raise BuildError(f"--train-ratio must lie in [0, 1], got {train_ratio}")
    train = sum(int(math.floor(n * train_ratio + 1e-9)) for n in Counter(f.seq for f in frames).values())
    return train, len(frames) - train


def _names_present(folder: Path) -> set[str]:
    try:
        return set(os.listdir(folder))
    except OSError:
        return set()


def _on_disk(out: Path, maptype: str, frames: list[FrameRecord], grid: Grid | None) -> np.ndarray:
    """bool [frames + grid points]: whether the crop's tile file exists in ``out`` (one listing per folder)."""
    present = []
    listings: dict[str, set[str]] = {}
    for f in frames:
        if f.seq not in listings:
            listings[f.seq] = _names_present(out / "aerial" / maptype / f.seq)
        names = listings[f.seq]
        present.append(bool(names) and f"{f.frame:010d}.png" in names)
    if grid is not None:
        names = _names_present(out / "aerial" / maptype / GRID_DIR)
        present += [f"{i}.png" in names for i in grid.ids()] if names else [False] * len(grid)
    return np.array(present, dtype=bool)


def _available(source: TileSource, requests, cache_dir: Path | None) -> tuple[int, list[int]]:
    """How many of the distinct ``requests`` are at hand (cached, or present where read in place), and the
    sizes of up to :data:`SIZE_SAMPLE` of those files."""
    if source.cacheable:
        if cache_dir is None or not (Path(cache_dir) / source.name).is_dir():
            return 0, []
        paths = Fetcher(source, cache_dir, progress=False).cache_path
    else:
        paths = None
    n, sizes = 0, []
    for r in requests:
        p = paths(r) if paths is not None else Path(r.url)
        try:
            size = p.stat().st_size
        except OSError:
            continue
        n += 1
        if len(sizes) < SIZE_SAMPLE:
            sizes.append(size)
    return n, sizes


def plan_build(cfg: BuildConfig, result: ReadResult, source: TileSource, cache_dir: Path | None) -> BuildPlan:
    """Plan the build of ``cfg`` from the reader's ``result`` without fetching or writing anything; raises
    :class:`BuildError` for the input ``build`` would refuse."""
    t0 = time.perf_counter()
    out = Path(cfg.out)
    check_source(cfg, source)
    check_folders(cfg, source)
    frames = selected_frames(cfg, result)
    if cfg.split == RATIO_SPLIT:
        train, test = split_counts(frames, cfg.train_ratio)
    else:
        splits = frame_splits(cfg, frames, result)
        train = sum(v == "train" for v in splits.values())
        test = len(splits) - train
    check_derived(result, frames)
    grid = make_grid(frames, cfg.grid_stride, cfg.grid_margin) if cfg.grid_stride else None
    lat = np.fromiter((f.lat for f in frames), dtype=np.float64, count=len(frames))
    lon = np.fromiter((f.lon for f in frames), dtype=np.float64, count=len(frames))
    if grid is not None:
        lat, lon = np.concatenate([lat, grid.lat]), np.concatenate([lon, grid.lon])
    plan = BuildPlan(out=out, frames=len(frames), sequences=len({f.seq for f in frames}), train=train, test=test,
                     skipped=len(result.skipped), grid_shape=grid.shape if grid is not None else None,
                     zoom=cfg.zoom, source=source.name, cacheable=source.cacheable,
                     param_changes=param_changes(out / "meta.json", build_params(cfg, source, result)))
    for column, d in sorted(result.derived.items()):
        names = {}
        for f in frames:
            if f.seq not in names:
                names[f.seq] = _names_present(derived_files.folder_of(out, d) / f.seq)
        on_disk = sum(Path(d.relpath(f.seq, f.frame)).name in names[f.seq] for f in frames)
        plan.derived.append({"column": column, "folder": d.folder, "files": len(frames), "on_disk": on_disk,
                             "conflict": derived_files.conflict(out, d, cfg.root)})
    for maptype in cfg.maptypes:
        done = _on_disk(out, maptype, frames, grid)
        todo = source.plan(lat[~done], lon[~done], maptype)
        if isinstance(todo, TileGridRequests):
            plan.unit = "tiles"
        available, sizes = _available(source, todo.iter_requests(), cache_dir)
        rest = todo.n_requests - available
        m = MaptypePlan(maptype, crops=len(lat), on_disk=int(done.sum()), requests=todo.n_requests,
                        available=available, to_fetch=rest if source.cacheable else 0,
                        missing=0 if source.cacheable else rest)
        if source.cacheable and sizes and m.to_fetch:
            m.est_bytes = float(np.mean(sizes)) * m.to_fetch
            m.est_basis = f"mean size of {len(sizes)} cached files of this source"
        plan.maptypes.append(m)
    plan.seconds = time.perf_counter() - t0
    return plan
