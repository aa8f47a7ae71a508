"""Where the paths a dataset's tables name may point: inside their root, at a regular file of bounded size.

A manifest row is data, and data can come from anywhere: an absolute path or a ``../..`` in it would make
``verify`` vouch for, and training open, files outside the dataset and its raw log; a FIFO would hang the
check and ``/dev/zero`` fill the memory. Every path of ``manifest.csv`` and ``aerial_grid.csv`` is
therefore relative and, with its ``..`` collapsed, inside its root: the dataset folder for tiles and the
ground files the build made, the recorded source root for the raw sensor files
(:func:`agplace.common.schema.column_root`). The check is lexical: symbolic links *inside* a root are
followed when the file is read, since a raw log spread over several disks by links is common and the
links are the owner's, not the table's. What a path names must then be a regular file no larger than its
bound (:data:`MAX_TILE_BYTES`, :data:`MAX_SENSOR_BYTES`).
"""

from __future__ import annotations

import os
import stat
from pathlib import Path, PurePosixPath

MAX_TILE_BYTES = 64 * 2**20
"""A tile or a panorama: a 4096 x 4096 RGBA image stored without any compression is 64 MiB."""
MAX_SENSOR_BYTES = 2**30
"""A camera image or a LiDAR scan (an accumulation of many sweeps included)."""


def confined(root: Path, rel: str) -> Path:
    """``root / rel`` for a path a dataset table names; ValueError (saying why) unless ``rel`` is relative
    and stays inside ``root`` once its ``..`` are collapsed."""
    if not rel:
        raise ValueError("empty")
    if os.path.isabs(rel) or PurePosixPath(rel).is_absolute() or "\\" in rel or "\0" in rel:
        raise ValueError(f"{rel!r} is not a path relative to {root}")
    norm = os.path.normpath(rel)
    if norm == ".." or norm.startswith("../") or norm == ".":
        raise ValueError(f"{rel!r} leaves {root}")
    return Path(root) / norm


def file_problem(path: Path, max_bytes: int) -> str | None:
    """None for a regular file of at most ``max_bytes`` (symbolic links followed); else what is wrong, in
    words: missing, not a regular file (a folder, a FIFO, a device), or too large."""
    try:
        st = os.stat(path)
    except OSError:
        return "missing"
    if not stat.S_ISREG(st.st_mode):
        kind = ("a folder" if stat.S_ISDIR(st.st_mode) else "a FIFO" if stat.S_ISFIFO(st.st_mode)
                else "a device" if stat.S_ISCHR(st.st_mode) or stat.S_ISBLK(st.st_mode) else "a socket")
        return f"not a regular file ({kind})"
    if st.st_size > max_bytes:
        return f"{st.st_size / 2**20:.0f} MiB, more than the {max_bytes / 2**20:.0f} MiB a dataset file may hold"
    return None
