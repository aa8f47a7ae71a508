"""What each aerial tile was made from, recorded in the tile itself and in meta.json.

Every tile ``build`` writes carries a PNG text chunk (``agplace-provenance``, JSON): the fingerprint of
the parameters that decide its pixels (the tile source's identity, map type, zoom, crop size, scale), the
same parameters in words, and the centre it was cut around. ``meta.json``'s ``fingerprint`` holds the
source identity and each map type's fingerprint. So a rebuild can tell which tiles another build made
(and refuse, or with ``--force`` rewrite them), and ``verify`` can tell a tile that its meta.json does not
describe, whatever its size. The chunk sits before the image data; decoders ignore it.
"""

from __future__ import annotations

import hashlib
import json
import re
import struct
import zlib
from pathlib import Path

KEYWORD = b"agplace-provenance"
_SIG = b"\x89PNG\r\n\x1a\n"
CENTRE_TOL_DEG = 1e-9  # ~0.1 mm: a centre that moved by more is another tile
_FINGERPRINT = re.compile(r"[0-9a-f]{16}")
_FIELDS = ("source", "maptype", "zoom", "size", "scale", "lat", "lon")


def tile_params(identity: dict, maptype: str, zoom: int, size: int, scale: int) -> dict:
    """The parameters that decide a tile's pixels, besides its centre."""
    return {"source": identity, "maptype": maptype, "zoom": int(zoom), "size": int(size), "scale": int(scale)}


def fingerprint(params: dict) -> str:
    """A short stable hash of ``params`` (canonical JSON, SHA-256, 16 hex digits)."""
    blob = json.dumps(params, sort_keys=True, separators=(",", ":")).encode()
    return hashlib.sha256(blob).hexdigest()[:16]


def record(params: dict, lat: float, lon: float) -> dict:
    """The provenance of one tile: the fingerprint of ``params``, the readable parameters, the centre."""
    return {"fingerprint": fingerprint(params), "source": params["source"].get("name", ""),
            "maptype": params["maptype"], "zoom": params["zoom"], "size": params["size"], "scale": params["scale"],
            "lat": float(lat), "lon": float(lon)}


def is_record(found: object) -> bool:
    """Whether ``found`` is a record as :func:`record` writes it: the mark of a tile a build wrote (what
    ``build --force`` may remove), as opposed to a PNG someone else put there."""
    return (isinstance(found, dict) and isinstance(found.get("fingerprint"), str)
            and _FINGERPRINT.fullmatch(found["fingerprint"]) is not None and all(k in found for k in _FIELDS))


def matches(found: dict | None, expected: dict) -> bool:
    """Whether a tile's recorded provenance is ``expected``'s (same fingerprint, same centre)."""
    if not found:
        return False
    try:
        return (found.get("fingerprint") == expected["fingerprint"]
                and abs(float(found["lat"]) - expected["lat"]) <= CENTRE_TOL_DEG
                and abs(float(found["lon"]) - expected["lon"]) <= CENTRE_TOL_DEG)
    except (KeyError, TypeError, ValueError):
        return False


def differences(found: dict | None, expected: dict) -> list[str]:
    """What differs between a tile's recorded provenance and ``expected``, in words."""
    if not found:
        return ["no provenance recorded"]
    out = [f"{k} {found.get(k)} -> {expected[k]}" for k in ("source", "maptype", "zoom", "size", "scale")
           if found.get(k) != expected[k]]
    for k in ("lat", "lon"):
        try:
            if abs(float(found.get(k)) - expected[k]) > CENTRE_TOL_DEG:
                out.append(f"centre {k} {found.get(k)} -> {expected[k]}")
        except (TypeError, ValueError):
            out.append(f"centre {k} {found.get(k)!r} unreadable")
    if not out and found.get("fingerprint") != expected["fingerprint"]:
        out.append("tile source parameters")
    return out


def embed(png: bytes, rec: dict) -> bytes:
    """``png`` with ``rec`` as a text chunk right after its header chunk."""
    if not png.startswith(_SIG):
        raise ValueError("not PNG data")
    data = KEYWORD + b"\0" + json.dumps(rec, sort_keys=True, separators=(",", ":")).encode("latin-1")
    chunk = struct.pack(">I", len(data)) + b"tEXt" + data + struct.pack(">I", zlib.crc32(b"tEXt" + data))
    ihdr_end = 8 + 8 + struct.unpack(">I", png[8:12])[0] + 4
    return png[:ihdr_end] + chunk + png[ihdr_end:]


def read_bytes(png: bytes) -> dict | None:
    """The provenance chunk of PNG data, or None when there is none (or it is unreadable)."""
    if not png.startswith(_SIG):
        return None
    pos = 8
    while pos + 8 <= len(png):
        length, kind = struct.unpack(">I4s", png[pos:pos + 8])
        if kind in (b"IDAT", b"IEND"):
            return None
        body = png[pos + 8:pos + 8 + length]
        if kind == b"tEXt" and body.startswith(KEYWORD + b"\0"):
            try:
                rec = json.loads(body[len(KEYWORD) + 1:].decode("latin-1"))
            except ValueError:
                return None
            return rec if isinstance(rec, dict) else None
        pos += 12 + length
    return None


def read(path: Path | str, head: int = 8192) -> dict | None:
    """The provenance of a tile file (only its first ``head`` bytes are read), or None."""
    try:
        with open(path, "rb") as f:
            return read_bytes(f.read(head))
    except OSError:
        return None
