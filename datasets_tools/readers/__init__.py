"""GNSS readers: raw driving logs -> the frames table (``datasets_tools.frames``).

Every reader is ``read(root, sequences=None, **options) -> ReadResult``: records sorted by (seq, frame),
paths relative to ``root``, yaw in ENU radians, one UTM zone per dataset, and every frame it could not use
listed in ``ReadResult.skipped`` with the reason (missing or invalid GNSS is never turned into zeros).
"""

from __future__ import annotations

import inspect
from collections.abc import Callable
from pathlib import Path

from ..frames import ReadResult
from . import kitti360, nuscenes, robotcar

Reader = Callable[..., ReadResult]

READERS: dict[str, Reader] = {
    "kitti360": kitti360.read,
    "synthtown": kitti360.read,  # synthtown writes the KITTI-360 raw layout
    "nuscenes": nuscenes.read,
    "robotcar": robotcar.read,
}


def read_frames(dataset: str, root: Path | str, sequences: list[str] | None = None, **options) -> ReadResult:
    """Read ``root`` with the reader registered for ``dataset``; ``options`` go to that reader (an option it
    does not take is a ``ValueError`` listing the ones it does)."""
    if dataset not in READERS:
        raise ValueError(f"unknown dataset {dataset!r}; known datasets: {', '.join(sorted(READERS))}")
    reader = READERS[dataset]
    accepted = reader_options(reader)
    unknown = sorted(set(options) - set(accepted))
    if unknown:
        raise ValueError(f"{dataset} reader: unknown option(s) {', '.join(unknown)}; "
                         f"options: {', '.join(f'{k}={v!r}' for k, v in accepted.items())}")
    return reader(Path(root), sequences, **options)


def reader_options(reader: Reader) -> dict[str, object]:
    """The keyword options of a reader and their defaults."""
    return {name: p.default for name, p in inspect.signature(reader).parameters.items()
            if p.kind is inspect.Parameter.KEYWORD_ONLY}


__all__ = ["READERS", "Reader", "kitti360", "nuscenes", "read_frames", "reader_options", "robotcar"]
