"""The dataset's files checked before training starts, not when a bad frame is first drawn.

:func:`check_dataset` runs ``datasets_tools verify``'s checks (every tile and raw file present and
decodable, LiDAR scans whole and with finite points, manifest fields numeric and plausible, tiles made
from what meta.json says) and raises one :class:`DatasetError` line on a problem. A dataset that passed is
remembered (in ``<root>/.agplace-verified.json``, or under ``~/.cache/agplace`` when the dataset folder is
read-only) by what it vouches for: the check's version, a hash of the dataset's tables, and the size and
modification time of every file the check opened, which must include every file the tables name. The
next start only hashes the tables and stats the files; a record that differs in anything is ignored.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
from pathlib import Path

from agplace import __version__
from agplace.common.files import atomic_write_text
from agplace.common.schema import GRID_FILE

from .manifest import DatasetError, load_ag_dataset, load_grid
from .verify import verify

log = logging.getLogger(__name__)
CACHE_NAME = ".agplace-verified.json"
_ALWAYS = ("meta.json", "manifest.csv", GRID_FILE)
CACHE_VERSION = 2
"""Raised when what the check checks changes, so that no earlier record vouches for a dataset it would
now refuse."""


def _stamp(paths: list[Path]) -> str:
    """SHA-256 over each path with its size and mtime (missing files count as such)."""
    h = hashlib.sha256()
    for p in paths:
        try:
            st = os.stat(p)
            h.update(f"{p}\0{st.st_size}\0{st.st_mtime_ns}\n".encode())
        except OSError:
            h.update(f"{p}\0missing\n".encode())
    return h.hexdigest()


def _cache_files(root: Path) -> list[Path]:
    digest = hashlib.sha256(str(root.resolve()).encode()).hexdigest()[:16]
    user = Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "agplace" / "verified" / f"{digest}.json"
    return [root / CACHE_NAME, user]


def _content(root: Path) -> str:
    """SHA-256 of the tables that say what the dataset holds (meta.json, manifest.csv, the grid file)."""
    h = hashlib.sha256()
    for name in _ALWAYS:
        try:
            h.update(name.encode() + b"\0" + (root / name).read_bytes() + b"\0")
        except OSError:
            h.update(name.encode() + b"\0missing\0")
    return h.hexdigest()


def _named_files(root: Path, source_root: str | None) -> set[Path]:
    """Every file the dataset's tables name (frames' camera, LiDAR and tiles; the grid's tiles), which a
    passing check must have opened; empty when the tables do not load (the check then runs and says why)."""
    try:
        ds = load_ag_dataset(root, None, 0.0, source_root)
        grid = load_grid(ds) if ds.meta.get("grid") else []
    except (DatasetError, OSError):
        return set()
    files = {p for f in ds.frames for p in (f.image, f.lidar, *f.tiles.values()) if p is not None}
    return files | {p for g in grid for p in g.tiles.values()}


def _version() -> str:
    return f"{CACHE_VERSION}:{__version__}"


def _cached_ok(root: Path, source_root: str | None) -> bool:
    """Whether a cache record vouches for the dataset as it is now: the same check (version), the same
    tables (content hash), the same source root, every file the tables name among the files it checked,
    and none of those changed since (size and modification time). A stale or forged record is ignored."""
    content, named = _content(root), None
    for f in _cache_files(root):
        try:
            rec = json.loads(f.read_text())
            files = [Path(p) for p in rec["files"]]
        except (OSError, ValueError, KeyError, TypeError):
            continue
        if (rec.get("version") != _version() or rec.get("content") != content
                or rec.get("source_root") != source_root or rec.get("stamp") != _stamp(files)):
            continue
        named = _named_files(root, source_root) if named is None else named
        if named and named <= set(files):
            return True
    return False


def _remember(root: Path, source_root: str | None, files: list[Path]) -> None:
    text = json.dumps({"version": _version(), "content": _content(root), "source_root": source_root,
                       "stamp": _stamp(files), "files": [str(p) for p in files]})
    for f in _cache_files(root):
        try:
            atomic_write_text(f, text)
            return
        except OSError:
            continue


def check_dataset(root: Path | str, source_root: Path | str | None = None, progress: bool = False) -> bool:
    """Check the AG dataset at ``root`` (see the module docstring); returns False when an earlier check of
    the same files was reused, True when it ran.

    Raises:
        DatasetError: one line: how many problems, the first one (it names the file, and the manifest line
            for a bad field), and the command that lists them all.
    """
    root = Path(root)
    src = str(source_root) if source_root else None
    if _cached_ok(root, src):
        return False
    log.info("%s: checking every file of the dataset (once: a passing check is remembered)", root)
    rep = verify(root, check_raw=True, progress=progress, require_provenance=False, source_root=source_root)
    for w in rep.warnings:
        log.warning(w)
    if rep.problems:
        more = f" (and {len(rep.problems) - 1} more)" if len(rep.problems) > 1 else ""
        raise DatasetError(f"{rep.problems[0]}{more}: found by the dataset check before training; "
                           f"`python -m datasets_tools verify {root}` lists every problem")
    _remember(root, src, [root / n for n in _ALWAYS] + rep.checked)
    return True
