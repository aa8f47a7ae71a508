"""Aerial tile sources behind one interface (:class:`TileSource`): google, xyz, wms, local."""

from .base import FetchError, TileRequest, TileSource
from .google import GoogleStaticSource
from .wms import WMSSource
from .xyz import LocalSource, XYZSource

SOURCES = {"google": GoogleStaticSource, "xyz": XYZSource, "wms": WMSSource, "local": LocalSource}

__all__ = ["SOURCES", "FetchError", "GoogleStaticSource", "LocalSource", "TileRequest", "TileSource",
           "WMSSource", "XYZSource"]
