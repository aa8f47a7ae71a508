"""Where synthtown put each frame's vehicle in its own tile: the offsets its nuisances injected.

A dataset built from a synthtown town centres each frame's tile on the frame's GNSS (OXTS) position. The
vehicle really is at its ``poses.txt`` position (exact), and a misregistered map type shows the world
displaced by its field (:class:`~datasets_tools.synthtown.nuisances.MisregistrationField`: the pixel at
q shows the world at q - d(q), so a place appears moved by d). So the vehicle appears in its tile at

    (true position - GNSS position) + d(true position)    metres east, north of the tile's centre,

which is what ``verify --alignment`` should recover (``benchmarks/alignment_recovery.py`` compares them).
A clean town's offsets are 0. The GNSS error is measured in a local tangent plane at the true position
(:func:`~datasets_tools.geodesy.metres_per_radian`): exact to well under a millimetre for errors of metres.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from ..geodesy import MercatorFrame, metres_per_radian
from ..readers import kitti360
from .aerial import STYLES
from .nuisances import MisregistrationField


def injected_offsets(town: Path | str, maptype: str = "roadmap") -> dict[tuple[str, int], tuple[float, float]]:
    """{(seq, frame): (east, north)} metres: where each frame's vehicle appears in its own ``maptype`` tile
    relative to the tile's centre, by construction of the town at ``town`` (its synthtown.json, OXTS
    packets and poses.txt). Frames the reader skips are absent."""
    town = Path(town)
    summary_path = town / "synthtown.json"
    try:
        summary = json.loads(summary_path.read_text())
        params, world = summary["params"], summary["world_frame"]
        centre = np.asarray(world["town_centre_xy"], dtype=np.float64)
        per_unit = float(world["metres_per_unit_at_anchor"])
    except (OSError, ValueError, KeyError, TypeError) as e:
        raise ValueError(f"{summary_path}: not a synthtown summary with a world frame ({e})") from None
    if maptype not in STYLES:
        raise ValueError(f"maptype {maptype!r}: synthtown renders {STYLES}")
    amp = float(params.get("nuisances", {}).get("misregistration_m", 0.0))
    field = MisregistrationField(amp, int(params["seed"]), STYLES.index(maptype)) if amp else None
    truth = {(r.seq, r.frame): r for r in kitti360.read(town, prefer="poses", check_files=False).frames}
    gnss = {(r.seq, r.frame): r for r in kitti360.read(town, prefer="oxts", check_files=False).frames}
    keys = sorted(truth.keys() & gnss.keys())
    if not keys:
        return {}
    lat_t = np.array([truth[k].lat for k in keys])
    lon_t = np.array([truth[k].lon for k in keys])
    lat_g = np.array([gnss[k].lat for k in keys])
    lon_g = np.array([gnss[k].lon for k in keys])
    per_lon, per_lat = metres_per_radian(lat_t)
    east = np.radians(lon_t - lon_g) * per_lon
    north = np.radians(lat_t - lat_g) * per_lat
    if field is not None:  # the field takes the town's local frame: the world frame less the town's centre
        wx, wy = MercatorFrame(float(world["origin_lat"]), float(world["origin_lon"])).to_xy(lat_t, lon_t)
        dx, dy = field(wx - centre[0], wy - centre[1])
        east, north = east + dx * per_unit, north + dy * per_unit
    return {k: (float(e), float(n)) for k, e, n in zip(keys, east, north)}

