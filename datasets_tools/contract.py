"""The dataset tools' contracts, as Protocols: a frame reader and a tile source.

They speak of the tools' own types (:class:`~datasets_tools.frames.ReadResult`, the requests of
:mod:`datasets_tools.sources.crop_requests`), which agplace never imports, so they live here beside the
model-side contracts' counterpart, ``agplace/contract.py``. A shipped source subclasses
:class:`datasets_tools.sources.base.TileSource`, the base class that meets :class:`Source` and gives the
defaults (``plan``, ``identity``, the command-line hooks); :func:`datasets_tools.readers.register_reader`
and :func:`datasets_tools.sources.register_source` refuse what does not meet these.
"""

from __future__ import annotations

import argparse
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any, Protocol, runtime_checkable

import numpy as np
import requests

from .frames import ReadResult
from .sources.crop_requests import CropRequests, TileRequest


@runtime_checkable
class Reader(Protocol):
    """``read(root, sequences=None, **options) -> ReadResult``: one FrameRecord per usable frame of the raw
    log under ``root`` (sorted by sequence and frame, paths relative to ``root``), every frame it could
    not use in ``skipped`` with the reason (docs/extending.md, "A dataset reader")."""

    def __call__(self, root: Path, sequences: Sequence[str] | None = None, **options: Any) -> ReadResult: ...


@runtime_checkable
class Source(Protocol):
    """An aerial tile source built for one ``zoom`` and crop ``size`` (docs/extending.md, "A tile source").

    Attributes:
        name: the name ``build --source`` takes.
        cacheable: whether fetched bytes go to the disk cache (a local pyramid is read in place).
        zoom, size: the zoom level and the crop side in pixels it serves.
    """

    name: str
    cacheable: bool
    zoom: int
    size: int

    def requests_for(self, lat: float, lon: float, maptype: str) -> list[TileRequest]:
        """The requests one crop centred on (lat, lon) needs."""
        ...

    def plan(self, lat: np.ndarray, lon: np.ndarray, maptype: str) -> CropRequests:
        """The requests of the crops centred on ``(lat[i], lon[i])``, deduplicated across crops."""
        ...

    def send(self, session: requests.Session, request: TileRequest, timeout: float) -> bytes:
        """Perform one request: the image bytes, or a ``FetchError``."""
        ...

    def assemble(self, lat: float, lon: float, maptype: str, images: Mapping[str, np.ndarray]) -> np.ndarray:
        """The [size, size, 3] uint8 RGB crop from the decoded images of its requests (by key)."""
        ...

    def describe(self) -> dict:
        """Source name and parameters for meta.json (never a secret)."""
        ...

    def identity(self) -> dict:
        """What decides the imagery this source returns (part of every tile's fingerprint)."""
        ...

    def local_folders(self) -> dict[str, Path]:
        """The folders it reads in place, by option (``build`` refuses an ``--out`` among them)."""
        ...

    @classmethod
    def add_arguments(cls, group: argparse._ArgumentGroup) -> None:
        """Add its ``build`` options to its argument group."""
        ...

    @classmethod
    def from_args(cls, args: argparse.Namespace, zoom: int, size: int) -> Source:
        """The source for ``build``'s parsed ``args``, made for ``zoom`` and ``size``."""
        ...
