"""The tile-source interface: what to request for one north-up crop, how to send it, how to assemble it.

A source is built for one zoom and crop size. ``requests_for(lat, lon, maptype)`` lists the requests one
crop needs (neighbouring frames share XYZ tiles, so the fetcher deduplicates them by ``key``);
``plan(lat, lon, maptype)`` does the same for arrays of crop centres at once, deduplicated
(:mod:`datasets_tools.sources.crop_requests`); ``send`` performs one request; ``assemble`` turns the
fetched images into the crop.

A source also says how ``build`` makes it from the command line: :meth:`TileSource.add_arguments` adds its
options to an argument group of its own (``build --help`` lists it under the source's name) and
:meth:`TileSource.from_args` builds it from the parsed options. Sources are found by name in
:data:`datasets_tools.sources.SOURCES`; adding one is one module with its class plus one
``register_source`` line in ``datasets_tools/sources/__init__.py`` (or, for a source of your own, that call
in a script that then runs ``datasets_tools.cli.main``).
"""

from __future__ import annotations

import argparse
import http.client
from abc import ABC, abstractmethod
from collections.abc import Mapping
from datetime import UTC
from pathlib import Path
from urllib.parse import urlsplit, urlunsplit

import numpy as np
import requests
import urllib3

from .crop_requests import CropRequests, PerCropRequests, TileRequest


class FetchError(Exception):
    """A failed request. ``retryable`` for timeouts, connection errors, bodies cut short, 429 and 5xx;
    ``retry_after`` in seconds when the server said so. The message never contains a secret."""

    def __init__(self, message: str, retryable: bool, status: int | None = None,
                 retry_after: float | None = None) -> None:
        super().__init__(message)
        self.retryable = retryable
        self.status = status
        self.retry_after = retry_after


class TileSource(ABC):
    """Base class of every aerial source. Subclasses set ``name`` and implement the three steps."""

    name: str = ""
    #: whether fetched bytes go to the disk cache (a local pyramid is read in place)
    cacheable: bool = True
    #: what ``build --help`` says about this source above its options (kept as written: wrap it yourself)
    cli_help: str = ""

    def __init__(self, zoom: int, size: int) -> None:
        if not 0 <= zoom <= 23:
            raise ValueError(f"zoom {zoom} outside 0..23")
        if size <= 0:
            raise ValueError(f"crop size must be positive, got {size}")
        self.zoom = zoom
        self.size = size

    @classmethod  # noqa: B027 - optional: a source without options of its own keeps this default
    def add_arguments(cls, group) -> None:
        """Add this source's ``build`` options to ``group`` (argparse's ``add_argument``; the group is titled
        with the source's name). A flag that another source declares too (``--user-agent``,
        ``--attribution``) must mean the same and have the same default there: it is parsed once and
        listed once, with each source's help. This default adds none."""

    @classmethod
    def from_args(cls, args: argparse.Namespace, zoom: int, size: int) -> TileSource:
        """The source for ``build``'s parsed ``args`` (they hold the options :meth:`add_arguments` added),
        made for ``zoom`` and crop ``size`` (``--zoom``, ``--size``); a missing or bad option is a one-line
        ``ValueError``. This default is ``cls(zoom, size)``."""
        return cls(zoom, size)

    @abstractmethod
    def requests_for(self, lat: float, lon: float, maptype: str) -> list[TileRequest]:
        """The requests one crop centred on (lat, lon) needs."""

    def plan(self, lat, lon, maptype: str) -> CropRequests:
        """The requests of the crops centred on ``(lat[i], lon[i])`` (arrays), deduplicated across crops:
        the keys :meth:`requests_for` gives crop by crop. This default asks it crop by crop; a source
        whose requests follow from array arithmetic overrides it."""
        return PerCropRequests.ask(lambda a, b: self.requests_for(a, b, maptype), lat, lon)

    @abstractmethod
    def send(self, session: requests.Session, request: TileRequest, timeout: float) -> bytes:
        """Perform one request; return the image bytes or raise :class:`FetchError`."""

    @abstractmethod
    def assemble(self, lat: float, lon: float, maptype: str, images: Mapping[str, np.ndarray]) -> np.ndarray:
        """The [size, size, 3] uint8 RGB crop from the decoded images of its requests (by key)."""

    @abstractmethod
    def describe(self) -> dict:
        """Source name and parameters for meta.json (never a secret)."""

    def identity(self) -> dict:
        """What decides the imagery this source returns: :meth:`describe` without what does not (the
        User-Agent, the API key's origin), and without the port of a server on this machine (``serve-tiles
        --port 0`` picks a new one each time). Part of every tile's fingerprint (agplace.common.provenance)."""
        out = {k: v for k, v in self.describe().items() if k not in ("user_agent", "api_key")}
        for k in ("url", "endpoint"):
            if isinstance(out.get(k), str):
                out[k] = _without_loopback_port(out[k])
        return out

    @property
    def scale(self) -> int:
        return 1

    @property
    def attribution(self) -> str:
        return ""

    def local_folders(self) -> dict[str, Path]:
        """The folders this source reads in place, by the option that names them: ``build`` refuses an
        ``--out`` among them (a forced rebuild would remove what it reads). None for a remote source."""
        return {}


def add_user_agent(group, help: str) -> None:
    """``--user-agent UA``, the option the HTTP sources share (each with its own ``help``)."""
    group.add_argument("--user-agent", metavar="UA", help=help)


def add_attribution(group, help: str = "attribution text recorded in meta.json") -> None:
    """``--attribution TEXT`` (default empty), the option the sources without an attribution of their own
    share."""
    group.add_argument("--attribution", default="", metavar="TEXT", help=help)


#: a body that ended before its Content-Length, a chunked transfer cut off, a body that does not
#: decompress: the connection dropped mid-transfer, as transient as a timeout
BODY_ERRORS = (requests.exceptions.ChunkedEncodingError, requests.exceptions.ContentDecodingError,
               urllib3.exceptions.ProtocolError, urllib3.exceptions.DecodeError, http.client.IncompleteRead)


def check_http_url(url: str, what: str) -> None:
    """Raise ValueError, in one line naming ``what`` (e.g. ``--url``), unless ``url`` is an absolute
    http(s) URL with a host."""
    try:
        parts = urlsplit(url)
        parts.port  # noqa: B018 - raises ValueError on a non-numeric port
    except ValueError as e:
        raise ValueError(f"{what} {url!r} is not a valid URL ({e})") from None
    if parts.scheme not in ("http", "https") or not parts.hostname:
        raise ValueError(f"{what} {url!r} is not an absolute http(s) URL with a host "
                         "(e.g. https://tiles.example.org/...)")
    try:
        requests.Request("GET", url).prepare()
    except requests.RequestException as e:
        raise ValueError(f"{what} {url!r} is not a valid URL ({type(e).__name__})") from None


def http_get(session: requests.Session, url: str, params, headers: dict, timeout: float, label: str) -> bytes:
    """GET with the retry classification of :class:`FetchError`. ``label`` (secret-free) names the request
    in every message: exceptions of ``requests`` quote the full URL, so they are never passed on."""
    try:
        resp = session.get(url, params=params, headers=headers, timeout=timeout)
        status = resp.status_code
        data = resp.content if status == 200 else b""
    except requests.Timeout:
        raise FetchError(f"{label}: timed out after {timeout:g} s", retryable=True) from None
    except requests.ConnectionError as e:
        raise FetchError(f"{label}: connection error ({type(e).__name__})", retryable=True) from None
    except BODY_ERRORS as e:
        raise FetchError(f"{label}: response body incomplete ({type(e).__name__})", retryable=True) from None
    except requests.RequestException as e:
        raise FetchError(f"{label}: request failed ({type(e).__name__})", retryable=False) from None
    if status == 200:
        return data
    retry_after = _retry_after(resp.headers.get("Retry-After"))
    if status == 429 or 500 <= status < 600:
        raise FetchError(f"{label}: HTTP {status}", retryable=True, status=status, retry_after=retry_after)
    raise FetchError(f"{label}: HTTP {status}", retryable=False, status=status)


def _without_loopback_port(url: str) -> str:
    """``url`` with the port removed when its host is this machine (127.x.x.x, ::1, localhost)."""
    parts = urlsplit(url)
    host = parts.hostname or ""
    if parts.port is None or not (host == "localhost" or host == "::1" or host.startswith("127.")):
        return url
    netloc = parts.netloc.rsplit(":", 1)[0]
    return urlunsplit(parts._replace(netloc=netloc))


def _retry_after(value: str | None) -> float | None:
    """Retry-After as seconds (delta-seconds or an HTTP date), None when absent or unreadable."""
    if not value:
        return None
    try:
        return max(0.0, float(value))
    except ValueError:
        pass
    from datetime import datetime
    from email.utils import parsedate_to_datetime

    try:
        when = parsedate_to_datetime(value)
    except (TypeError, ValueError):
        return None
    if when.tzinfo is None:
        when = when.replace(tzinfo=UTC)
    return max(0.0, (when - datetime.now(UTC)).total_seconds())
