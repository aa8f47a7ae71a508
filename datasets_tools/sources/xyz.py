"""XYZ tile sources: a ``{z}/{x}/{y}`` URL template over HTTP, or a local ``{z}/{x}/{y}.png`` folder.

A crop is mosaicked from the 256 px tiles around its centre (:func:`datasets_tools.tiles.crop_centered`);
:meth:`plan` finds the tiles of many crops with the same arithmetic on arrays.
"""

from __future__ import annotations

import json
import math
import string
from abc import abstractmethod
from collections.abc import Mapping
from pathlib import Path

import mercantile
import numpy as np
import requests

from ..tiles import TILE_SIZE, crop_centered, crop_origins, crop_tile_ranges, global_pixel
from .base import (
    FetchError,
    TileRequest,
    TileSource,
    add_attribution,
    add_user_agent,
    check_http_url,
    http_get,
)
from .crop_requests import TileGridRequests


def _tiles_for_crop(lat: float, lon: float, zoom: int, size: int) -> list[mercantile.Tile]:
    """The tiles :func:`crop_centered` reads for this crop (same arithmetic)."""
    px, py = global_pixel(lat, lon, zoom)
    x0, y0 = int(round(px - size / 2)), int(round(py - size / 2))
    return [mercantile.Tile(tx, ty, zoom)
            for ty in range(math.floor(y0 / TILE_SIZE), math.floor((y0 + size - 1) / TILE_SIZE) + 1)
            for tx in range(math.floor(x0 / TILE_SIZE), math.floor((x0 + size - 1) / TILE_SIZE) + 1)]


PLACEHOLDERS = ("z", "x", "y", "maptype")


def check_template(url: str) -> None:
    """Raise ValueError, in one line, unless ``url`` is an http(s) URL template with ``{z}``, ``{x}``,
    ``{y}`` and no placeholder but those and ``{maptype}``: checked before the first request, so a typo does
    not fail every tile."""
    try:
        fields = [f for _, f, _, _ in string.Formatter().parse(url) if f is not None]
    except ValueError as e:
        raise ValueError(f"--url {url!r}: not a valid template ({e}); placeholders are {{z}} {{x}} {{y}} "
                         "{maptype}") from None
    unknown = sorted({f for f in fields if f not in PLACEHOLDERS})
    if unknown:
        raise ValueError(f"--url {url!r}: unknown placeholder(s) {', '.join('{' + f + '}' for f in unknown)} "
                         "(use {z} {x} {y} and optionally {maptype})")
    absent = [f"{{{f}}}" for f in ("z", "x", "y") if f not in fields]
    if absent:
        raise ValueError(f"XYZ URL template {url!r} lacks {', '.join(absent)}")
    try:
        sample = url.format(z=20, x=1, y=2, maptype="satellite")
    except (ValueError, IndexError, KeyError) as e:
        raise ValueError(f"--url {url!r}: not a valid template ({e})") from None
    check_http_url(sample, f"--url {url!r} gives")


class _MosaicSource(TileSource):
    @abstractmethod
    def _key(self, maptype: str, t: mercantile.Tile) -> str:
        """Cache key of one tile of one map type."""

    @abstractmethod
    def _request(self, maptype: str, t: mercantile.Tile) -> TileRequest:
        """The request of one tile of one map type."""

    def requests_for(self, lat: float, lon: float, maptype: str) -> list[TileRequest]:
        return [self._request(maptype, t) for t in _tiles_for_crop(lat, lon, self.zoom, self.size)]

    def plan(self, lat, lon, maptype: str) -> TileGridRequests:
        """The tiles of the crops centred on ``(lat[i], lon[i])``, on arrays (:func:`crop_origins`)."""
        x0, y0 = crop_origins(np.ravel(lat), np.ravel(lon), self.zoom, self.size)
        tx0, ty0, tx1, ty1 = crop_tile_ranges(x0, y0, self.size)
        return TileGridRequests(self.zoom, tx0, ty0, tx1, ty1, lambda t: self._request(maptype, t),
                                lambda t: self._key(maptype, t))

    def assemble(self, lat: float, lon: float, maptype: str, images: Mapping[str, np.ndarray]) -> np.ndarray:
        return crop_centered(lat, lon, self.zoom, self.size, lambda t: images[self._key(maptype, t)])


class XYZSource(_MosaicSource):
    """Tiles from ``url`` with ``{z}``, ``{x}``, ``{y}`` (and optionally ``{maptype}``) placeholders.

    ``user_agent`` is required: tile servers' usage policies ask for an identifying User-Agent. The
    provider's terms must allow the use (bulk download is forbidden by many public tile servers).
    """

    name = "xyz"
    cli_help = """TEMPLATE holds {z} {x} {y} and may hold {maptype}. The provider's terms of use must allow
this use: many public tile servers forbid bulk downloads. Identify yourself in --user-agent."""

    @classmethod
    def add_arguments(cls, group) -> None:
        group.add_argument("--url", metavar="TEMPLATE", help="URL template")
        add_user_agent(group, "identifying User-Agent (required)")
        add_attribution(group)

    @classmethod
    def from_args(cls, args, zoom: int, size: int) -> XYZSource:
        if not args.url:
            raise ValueError("--source xyz needs --url TEMPLATE")
        return cls(zoom, size, args.url, args.user_agent or "", attribution=args.attribution)

    def __init__(self, zoom: int, size: int, url: str, user_agent: str, attribution: str = "",
                 maptype_names: Mapping[str, str] | None = None) -> None:
        super().__init__(zoom, size)
        check_template(url)
        if not user_agent or not user_agent.strip():
            raise ValueError("the xyz source needs an identifying --user-agent (e.g. 'myproject/1.0 you@lab.org')")
        self.url = url
        self.user_agent = user_agent
        self._attribution = attribution
        self.maptype_names = dict(maptype_names or {})

    def _key(self, maptype: str, t: mercantile.Tile) -> str:
        return f"xyz|{self.url}|{maptype}|{t.z}/{t.x}/{t.y}"

    def _request(self, maptype: str, t: mercantile.Tile) -> TileRequest:
        url = self.url.format(z=t.z, x=t.x, y=t.y, maptype=self.maptype_names.get(maptype, maptype))
        return TileRequest(self._key(maptype, t), f"xyz {maptype} {t.z}/{t.x}/{t.y}", url)

    def send(self, session: requests.Session, request: TileRequest, timeout: float) -> bytes:
        return http_get(session, request.url, None, {"User-Agent": self.user_agent}, timeout, request.label)

    def describe(self) -> dict:
        return {"name": self.name, "url": self.url, "user_agent": self.user_agent, "zoom": self.zoom,
                "tile_size": TILE_SIZE, "maptype_names": self.maptype_names}

    @property
    def attribution(self) -> str:
        return self._attribution


def _synthtown_summary(tiles: Path) -> dict:
    """The synthtown.json of the town whose pyramid ``tiles`` is, or {} for another pyramid."""
    try:
        summary = json.loads((Path(tiles).parent / "synthtown.json").read_text())
    except (OSError, ValueError):
        return {}
    return summary if isinstance(summary, dict) else {}


def _synthtown_attribution(tiles: Path) -> str:
    """A synthtown's attribution when the pyramid ``tiles`` is a synthtown's, else empty."""
    return _synthtown_summary(tiles).get("attribution", "")


def synthtown_nuisances(tiles: Path) -> dict:
    """The nuisances of real data the synthtown of pyramid ``tiles`` was made with (its synthtown.json's
    ``params.nuisances``; datasets_tools.synthtown.nuisances), {} for a clean town or another pyramid."""
    params = _synthtown_summary(tiles).get("params")
    return dict(params.get("nuisances") or {}) if isinstance(params, dict) else {}


class LocalSource(_MosaicSource):
    """A local pyramid ``<tiles>/<maptype>/{z}/{x}/{y}.png`` (synthtown's, or your own), read in place."""

    name = "local"
    cacheable = False
    cli_help = """DIR holds a <maptype>/{z}/{x}/{y}.png pyramid per map type (synthtown's tiles/), read in place."""

    @classmethod
    def add_arguments(cls, group) -> None:
        group.add_argument("--tiles", type=Path, metavar="DIR", help="the pyramid folder")
        add_attribution(group, "attribution text recorded in meta.json (default: a synthtown's own)")

    @classmethod
    def from_args(cls, args, zoom: int, size: int) -> LocalSource:
        if not args.tiles:
            raise ValueError("--source local needs --tiles DIR")
        return cls(zoom, size, args.tiles, attribution=args.attribution or _synthtown_attribution(args.tiles))

    def __init__(self, zoom: int, size: int, tiles: Path | str, attribution: str = "") -> None:
        super().__init__(zoom, size)
        self.tiles = Path(tiles)
        if not self.tiles.is_dir():
            raise FileNotFoundError(f"{self.tiles}: tile folder not found")
        self._attribution = attribution

    def _key(self, maptype: str, t: mercantile.Tile) -> str:
        return f"local|{maptype}|{t.z}/{t.x}/{t.y}"

    def path(self, maptype: str, t: mercantile.Tile) -> Path:
        return self.tiles / maptype / str(t.z) / str(t.x) / f"{t.y}.png"

    def _request(self, maptype: str, t: mercantile.Tile) -> TileRequest:
        return TileRequest(self._key(maptype, t), f"local {maptype} {t.z}/{t.x}/{t.y}", str(self.path(maptype, t)))

    def send(self, session: requests.Session, request: TileRequest, timeout: float) -> bytes:
        path = Path(request.url)
        if not path.is_file():
            raise FetchError(f"{path}: tile missing", retryable=False, status=404)
        return path.read_bytes()

    def describe(self) -> dict:
        """Name, folder, zoom and tile size; for a synthtown's pyramid with nuisances, those too (a
        misregistered or JPEG-compressed town's tiles are other imagery than the clean town's)."""
        out = {"name": self.name, "tiles": str(self.tiles), "zoom": self.zoom, "tile_size": TILE_SIZE}
        nuisances = synthtown_nuisances(self.tiles)
        return dict(out, synthtown_nuisances=nuisances) if nuisances else out

    def identity(self) -> dict:
        return dict(super().identity(), tiles=str(self.tiles.resolve()))

    def local_folders(self) -> dict[str, Path]:
        return {"--tiles": self.tiles}

    @property
    def attribution(self) -> str:
        return self._attribution
