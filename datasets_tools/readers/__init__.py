"""GNSS readers: raw driving logs -> the frames table (``datasets_tools.frames``).

Every reader is ``read(root, sequences=None, **options) -> ReadResult``: records sorted by (seq, frame),
paths relative to ``root``, yaw in ENU radians, one UTM zone per dataset (per region, for a log spanning
continents), and every frame it could not use listed in ``ReadResult.skipped`` with the reason (missing or
invalid GNSS is never turned into zeros). A reader may also ask the build for ground files of its own
(``ReadResult.derived``, :mod:`datasets_tools.derived`: nuScenes' six-camera panorama) and offer named
sequence splits (``ReadResult.splits``: nuScenes' official scene split) for ``build --split``.

Readers are found by name in :data:`READERS` (a :class:`~datasets_tools.registry.Registry`), which is
also where ``build --dataset`` takes its choices from. Adding a format is one new module with its
``read`` plus one :func:`register_reader` line below (or, for a reader of your own, that call in a script
that then runs ``datasets_tools.cli.main``).
"""

from __future__ import annotations

import inspect
from pathlib import Path

from ..contract import Reader
from ..frames import ReadResult
from ..registry import Registry
from . import kitti360, nuscenes, robotcar

READERS: Registry[Reader] = Registry("dataset")


def register_reader(name: str, reader: Reader) -> Reader:
    """Make ``reader`` (``read(root, sequences=None, **options) -> ReadResult``) the reader of ``name``:
    :func:`read_frames` and ``build --dataset name`` find it; returns it. A TypeError for a reader that is not
    callable (:class:`datasets_tools.contract.Reader`)."""
    if not isinstance(reader, Reader):
        raise TypeError(f"a dataset reader must be callable as read(root, sequences=None, **options), got "
                        f"{reader!r}")
    return READERS.register(name, reader)


register_reader("kitti360", kitti360.read)
register_reader("synthtown", kitti360.read)  # synthtown writes the KITTI-360 raw layout
register_reader("nuscenes", nuscenes.read)
register_reader("robotcar", robotcar.read)


def read_frames(dataset: str, root: Path | str, sequences: list[str] | None = None, **options) -> ReadResult:
    """Read ``root`` with the reader registered for ``dataset``; ``options`` go to that reader (an option it
    does not take is a ``ValueError`` listing the ones it does)."""
    reader = READERS.lookup(dataset)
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


__all__ = ["READERS", "Reader", "kitti360", "nuscenes", "read_frames", "reader_options", "register_reader",
           "robotcar"]
