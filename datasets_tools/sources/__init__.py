"""Aerial tile sources behind one interface (:class:`TileSource`), found by name in :data:`SOURCES`.

The built-in ones are ``local`` (a pyramid on disk), ``xyz`` (a ``{z}/{x}/{y}`` URL template), ``google``
(the Static Maps API) and ``wms`` (OGC WMS 1.3.0). ``build --source`` takes its choices from
:data:`SOURCES` and each source's options from its :meth:`TileSource.add_arguments`; adding a source is
one module with its class plus one :func:`register_source` line here (or, for a source of your own, that
call in a script that then runs ``datasets_tools.cli.main``).
"""

from __future__ import annotations

from ..registry import Registry
from .base import FetchError, TileSource
from .crop_requests import TileRequest
from .google import GoogleStaticSource
from .wms import WMSSource
from .xyz import LocalSource, XYZSource

SOURCES: Registry[type[TileSource]] = Registry("tile source")


def register_source(cls: type[TileSource]) -> type[TileSource]:
    """Register the :class:`TileSource` subclass ``cls`` under its ``name``; returns it (so it also works
    as a class decorator)."""
    if not (isinstance(cls, type) and issubclass(cls, TileSource)):
        raise TypeError(f"a tile source must be a TileSource subclass, got {cls!r}")
    return SOURCES.register(cls.name, cls)


# in the order `build --help` lists them
register_source(LocalSource)
register_source(XYZSource)
register_source(GoogleStaticSource)
register_source(WMSSource)

__all__ = ["SOURCES", "FetchError", "GoogleStaticSource", "LocalSource", "TileRequest", "TileSource",
           "WMSSource", "XYZSource", "register_source"]
