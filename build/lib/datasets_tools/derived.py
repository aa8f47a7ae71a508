"""Ground files a build makes from the raw log: one file per frame, written into the dataset.

A reader that offers them returns, in ``ReadResult.derived``, one :class:`DerivedFiles` per manifest column
(``image``, ``lidar``): the nuScenes reader's six-camera panorama (``camera=panorama``) and its LIDAR_TOP
sweeps accumulated into the keyframe's cloud (``lidar_sweeps=N``). Those frames' paths in that column are
``ground/<folder>/<seq>/<frame:010d><suffix>``, relative to the dataset root (meta.json's ``derived`` names
the column; :func:`agplace.common.schema.column_root`), and ``build`` writes each file from the frame's
recipe (:func:`make_files`) before it fetches a tile: training then reads one ready file per frame, as for
any other log.

Resuming and rebuilds: every file is written atomically, so a file that exists is whole. What decides the
files besides the raw data (the column's parameters and the raw root) is written to
``ground/<folder>/derivation.json`` before the first file; a rebuild that finds other parameters there is
refused unless ``force``, which removes the folder's files first (:func:`conflict`, :func:`clear`). Only
what a build makes is ever removed: a folder's marker and the ``<seq>/<frame:010d><suffix>`` files of a
folder that has one (:func:`built_files`); anything else under ``ground/`` is someone else's and is left
in place. A frame whose file cannot be made (an undecodable camera image, a scan that is not whole points)
is left out of the dataset and listed in ``skipped_frames.csv`` with the reason.
"""

from __future__ import annotations

import json
import os
import re
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from tqdm import tqdm

from agplace.common.files import atomic_write_bytes, atomic_write_text
from agplace.common.schema import DERIVABLE_COLUMNS, DERIVED_DIR

MARKER = "derivation.json"
_MADE = re.compile(r"\d{10}\.[A-Za-z0-9.]+")  # <frame:010d><suffix>, the name of every file a build makes


class DerivedError(ValueError):
    """A derived file could not be made from its raw files (the message says which file and why)."""


@dataclass
class DerivedFiles:
    """How the files of one manifest column are made.

    ``params``: what decides the files besides the raw data (a ``kind`` and its parameters, JSON values),
    recorded in meta.json's ``derived`` and in the folder's :data:`MARKER`; ``recipes``: per (seq, frame),
    what ``make`` needs; ``make(raw root, recipe) -> bytes``: the file's content, or :class:`DerivedError`.
    """

    column: str
    folder: str
    suffix: str
    params: dict
    recipes: dict[tuple[str, int], Any] = field(repr=False)
    make: Callable[[Path, Any], bytes] = field(repr=False)

    def __post_init__(self) -> None:
        if self.column not in DERIVABLE_COLUMNS:
            raise ValueError(f"derived files for column {self.column!r}: only {DERIVABLE_COLUMNS} can be derived")

    def relpath(self, seq: str, frame: int) -> str:
        """The file of (seq, frame), relative to the dataset root."""
        return f"{DERIVED_DIR}/{self.folder}/{seq}/{frame:010d}{self.suffix}"

    def describe(self) -> dict:
        """meta.json's ``derived[column]``: the folder and the parameters."""
        return {"folder": self.folder, **self.params}


def marker_record(d: DerivedFiles, source_root: Path | str) -> dict:
    return {"column": d.column, "params": d.describe(), "source_root": str(Path(source_root).resolve())}


def folder_of(out: Path, d: DerivedFiles) -> Path:
    return Path(out) / DERIVED_DIR / d.folder


def conflict(out: Path, d: DerivedFiles, source_root: Path | str) -> str | None:
    """Why ``ground/<folder>`` of ``out`` holds files made from something else, in words (None when it
    holds none or this build's)."""
    path = folder_of(out, d) / MARKER
    if not path.is_file():
        return None
    try:
        found = json.loads(path.read_text())
    except (OSError, ValueError) as e:
        return f"{path}: unreadable ({e})"
    want = marker_record(d, source_root)
    if not isinstance(found, dict):
        return f"{path}: not a derivation record"
    if found == want:
        return None
    diffs = []
    old, new = found.get("params") or {}, want["params"]
    diffs += [f"{k} {json.dumps(old.get(k))} -> {json.dumps(new.get(k))}"
              for k in dict.fromkeys([*new, *old]) if old.get(k) != new.get(k)]
    if found.get("source_root") != want["source_root"]:
        diffs.append(f"source_root {found.get('source_root')} -> {want['source_root']}")
    return f"{path}: its {d.column} files were made with other parameters ({'; '.join(diffs) or 'column'})"


def built_files(ground: Path) -> tuple[list[Path], list[Path]]:
    """The files under ``ground`` (a dataset's ``ground/``), sorted, as (made by a build, someone else's): a
    build makes a folder's :data:`MARKER` and, in a folder holding one, ``<seq>/<frame:010d><suffix>``."""
    made, foreign = [], []
    claimed = {p.parent for p in Path(ground).glob(f"*/{MARKER}") if p.is_file()}
    for p in sorted(Path(ground).rglob("*")):
        if not p.is_file():
            continue
        rel = p.relative_to(ground).parts
        by_build = (len(rel) == 2 and rel[1] == MARKER) or (len(rel) == 3 and _MADE.fullmatch(rel[2]) is not None)
        (made if by_build and p.parents[len(rel) - 2] in claimed else foreign).append(p)
    return made, foreign


def clear(out: Path, d: DerivedFiles) -> int:
    """Remove the files a build made in the column's folder, its marker last (a ``force`` rebuild with other
    parameters); returns how many, the marker not counted. Anything else there is left."""
    folder = folder_of(out, d)
    if not folder.is_dir():
        return 0
    made = [p for p in built_files(folder.parent)[0] if folder in p.parents and p.name != MARKER]
    for p in made:
        p.unlink()
    (folder / MARKER).unlink(missing_ok=True)
    return len(made)


@dataclass
class MadeReport:
    written: int = 0
    reused: int = 0
    failed: dict[tuple[str, int], str] = field(default_factory=dict)  # (seq, frame) -> reason


def default_workers() -> int:
    return max(1, min(8, os.cpu_count() or 1))


def make_files(out: Path, source_root: Path, d: DerivedFiles, keys: list[tuple[str, int]], workers: int = 0,
               progress: bool = False) -> MadeReport:
    """Write the files of ``keys`` (seq, frame) that are not in ``out`` yet, ``workers`` threads at a time
    (0: up to 8, one per core; decoding, resizing and encoding release the GIL); the folder's marker first."""
    out, source_root = Path(out), Path(source_root)
    atomic_write_text(folder_of(out, d) / MARKER, json.dumps(marker_record(d, source_root), indent=2) + "\n")
    report = MadeReport()
    todo = []
    for key in keys:
        if (out / d.relpath(*key)).is_file():
            report.reused += 1
        else:
            todo.append(key)

    def one(key):
        try:
            atomic_write_bytes(out / d.relpath(*key), d.make(source_root, d.recipes[key]))
        except (DerivedError, OSError) as e:
            return key, str(e)
        return key, None

    with ThreadPoolExecutor(max_workers=workers or default_workers()) as pool:
        for key, reason in tqdm(pool.map(one, todo), total=len(todo), desc=f"make {d.folder}",
                                disable=not progress, leave=False):
            if reason is None:
                report.written += 1
            else:
                report.failed[key] = reason
    return report


__all__ = ["MARKER", "DerivedError", "DerivedFiles", "MadeReport", "built_files", "clear", "conflict", "make_files",
           "marker_record"]
