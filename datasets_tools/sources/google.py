"""Google Maps Static API: one centred image per crop.

The API key comes from the environment (``GOOGLE_MAPS_API_KEY``) and is added only when the request is
sent: it is not part of the cache key, the request label, meta.json, an error message or a progress bar.
The Google logo and copyright sit in a band at the bottom; the request asks for ``margin`` extra pixels
above and below the crop (keeping the centre) and the band is cut off again.
"""

from __future__ import annotations

import os
from collections.abc import Mapping

import cv2
import numpy as np
import requests

from .base import TileSource, check_http_url, http_get
from .crop_requests import TileRequest

DEFAULT_ENDPOINT = "https://maps.googleapis.com/maps/api/staticmap"
KEY_ENV = "GOOGLE_MAPS_API_KEY"
MAX_SIDE = 640  # the Static API's largest size at scale 1 or 2


class GoogleStaticSource(TileSource):
    name = "google"
    cli_help = f"""Google Maps Static API; the key is read from ${KEY_ENV} and never written anywhere.
The logo band is removed by requesting PX extra rows above and below and cropping them."""

    @classmethod
    def add_arguments(cls, group) -> None:
        group.add_argument("--google-endpoint", metavar="URL", help="Static API endpoint (default: the official one)")
        group.add_argument("--google-scale", type=int, default=1, metavar="1|2",
                           help="image scale, 2 = twice the pixels (default: %(default)s)")
        group.add_argument("--google-margin", type=int, default=30, metavar="PX",
                           help="rows requested above and below and cut off, for the logo (default: %(default)s)")
        group.add_argument("--google-style", default="", metavar="STYLE",
                           help="map style, several joined by '|style=' (default: none)")

    @classmethod
    def from_args(cls, args, zoom: int, size: int) -> GoogleStaticSource:
        return cls(zoom, size, endpoint=args.google_endpoint or DEFAULT_ENDPOINT, scale=args.google_scale,
                   margin=args.google_margin, style=args.google_style)

    def __init__(self, zoom: int, size: int, endpoint: str = DEFAULT_ENDPOINT, scale: int = 1, margin: int = 30,
                 style: str = "", key_env: str = KEY_ENV) -> None:
        super().__init__(zoom, size)
        if scale not in (1, 2):
            raise ValueError(f"Google Static scale must be 1 or 2, got {scale}")
        if size + 2 * margin > MAX_SIDE:
            raise ValueError(f"crop {size} px + 2 x {margin} px logo margin exceeds the API's {MAX_SIDE} px")
        check_http_url(endpoint, "--google-endpoint")
        self.endpoint = endpoint
        self._scale = scale
        self.margin = margin
        self.style = style
        self.key_env = key_env
        if not os.environ.get(key_env):
            raise ValueError(f"the google source needs an API key in the environment variable {key_env}")

    @property
    def scale(self) -> int:
        return self._scale

    def _params(self, lat: float, lon: float, maptype: str) -> tuple[tuple[str, str], ...]:
        params = [("center", f"{lat:.8f},{lon:.8f}"), ("zoom", str(self.zoom)),
                  ("size", f"{self.size}x{self.size + 2 * self.margin}"), ("scale", str(self._scale)),
                  ("maptype", maptype), ("format", "png")]
        if self.style:
            params += [("style", s) for s in self.style.split("|style=")]
        return tuple(params)

    def requests_for(self, lat: float, lon: float, maptype: str) -> list[TileRequest]:
        params = self._params(lat, lon, maptype)
        key = "google|" + self.endpoint + "|" + "&".join(f"{k}={v}" for k, v in params)
        return [TileRequest(key, f"google {maptype} {lat:.6f},{lon:.6f} z{self.zoom}", self.endpoint, params)]

    def send(self, session: requests.Session, request: TileRequest, timeout: float) -> bytes:
        params = list(request.params) + [("key", os.environ.get(self.key_env, ""))]
        return http_get(session, request.url, params, {}, timeout, request.label)

    def assemble(self, lat: float, lon: float, maptype: str, images: Mapping[str, np.ndarray]) -> np.ndarray:
        img = images[self.requests_for(lat, lon, maptype)[0].key]
        s, m, n = self._scale, self.margin, self.size
        if img.shape[:2] != ((n + 2 * m) * s, n * s):
            img = cv2.resize(img, (n * s, (n + 2 * m) * s), interpolation=cv2.INTER_AREA)
        return np.ascontiguousarray(img[m * s:(m + n) * s])

    def describe(self) -> dict:
        return {"name": self.name, "endpoint": self.endpoint, "zoom": self.zoom, "scale": self._scale,
                "logo_margin_px": self.margin, "style": self.style, "api_key": f"from ${self.key_env} (not stored)"}

    @property
    def attribution(self) -> str:
        return "Imagery and map data (c) Google and its data providers; use subject to the Google Maps Platform terms"
