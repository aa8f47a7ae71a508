"""OGC WMS 1.3.0 GetMap in EPSG:3857: one request per crop, the crop's Web Mercator box at the zoom's
pixel size, so WMS crops line up with XYZ crops of the same zoom."""

from __future__ import annotations

import math
from collections.abc import Mapping

import cv2
import mercantile
import numpy as np
import requests

from ..tiles import TILE_SIZE
from .base import TileSource, add_attribution, add_user_agent, check_http_url, http_get
from .crop_requests import TileRequest


class WMSSource(TileSource):
    name = "wms"
    cli_help = """OGC WMS 1.3.0 GetMap in EPSG:3857 (open orthophoto services); {maptype} allowed in --layers."""

    @classmethod
    def add_arguments(cls, group) -> None:
        group.add_argument("--wms-url", metavar="URL", help="the service's GetMap URL")
        group.add_argument("--layers", metavar="L", help="LAYERS, may hold {maptype}")
        group.add_argument("--wms-styles", default="", metavar="S", help="STYLES (default: the layers' own)")
        group.add_argument("--wms-format", default="image/png", metavar="FMT", help="FORMAT (default: %(default)s)")
        add_user_agent(group, "identifying User-Agent (default: agplace)")
        add_attribution(group)

    @classmethod
    def from_args(cls, args, zoom: int, size: int) -> WMSSource:
        if not args.wms_url:
            raise ValueError("--source wms needs --wms-url URL and --layers L")
        return cls(zoom, size, args.wms_url, args.layers or "", styles=args.wms_styles, fmt=args.wms_format,
                   user_agent=args.user_agent or "agplace", attribution=args.attribution)

    def __init__(self, zoom: int, size: int, url: str, layers: str, styles: str = "", fmt: str = "image/png",
                 user_agent: str = "agplace", attribution: str = "") -> None:
        super().__init__(zoom, size)
        if not layers:
            raise ValueError("the wms source needs --layers")
        check_http_url(url, "--wms-url")
        try:
            layers.format(maptype="satellite")
        except (ValueError, IndexError, KeyError) as e:
            raise ValueError(f"--layers {layers!r}: not a valid template ({type(e).__name__}: {e}); the only "
                             "placeholder is {maptype}") from None
        self.url = url
        self.layers = layers
        self.styles = styles
        self.fmt = fmt
        self.user_agent = user_agent
        self._attribution = attribution

    def bbox(self, lat: float, lon: float) -> tuple[float, float, float, float]:
        """EPSG:3857 (minx, miny, maxx, maxy) of the crop centred on (lat, lon)."""
        wx, wy = mercantile.xy(lon, lat)
        half = self.size / 2 * (2 * math.pi * 6378137.0) / (TILE_SIZE * 2**self.zoom)
        return wx - half, wy - half, wx + half, wy + half

    def requests_for(self, lat: float, lon: float, maptype: str) -> list[TileRequest]:
        layers = self.layers.format(maptype=maptype)
        bbox = ",".join(f"{v:.3f}" for v in self.bbox(lat, lon))
        params = (("SERVICE", "WMS"), ("VERSION", "1.3.0"), ("REQUEST", "GetMap"), ("LAYERS", layers),
                  ("STYLES", self.styles), ("CRS", "EPSG:3857"), ("BBOX", bbox), ("WIDTH", str(self.size)),
                  ("HEIGHT", str(self.size)), ("FORMAT", self.fmt))
        key = "wms|" + self.url + "|" + "&".join(f"{k}={v}" for k, v in params)
        return [TileRequest(key, f"wms {layers} {lat:.6f},{lon:.6f} z{self.zoom}", self.url, params)]

    def send(self, session: requests.Session, request: TileRequest, timeout: float) -> bytes:
        return http_get(session, request.url, list(request.params), {"User-Agent": self.user_agent}, timeout,
                        request.label)

    def assemble(self, lat: float, lon: float, maptype: str, images: Mapping[str, np.ndarray]) -> np.ndarray:
        img = images[self.requests_for(lat, lon, maptype)[0].key]
        if img.shape[:2] != (self.size, self.size):
            img = cv2.resize(img, (self.size, self.size), interpolation=cv2.INTER_AREA)
        return img

    def describe(self) -> dict:
        return {"name": self.name, "url": self.url, "layers": self.layers, "styles": self.styles,
                "format": self.fmt, "crs": "EPSG:3857", "version": "1.3.0", "zoom": self.zoom}

    @property
    def attribution(self) -> str:
        return self._attribution
