"""``world.geojson``: the town's ground truth (buildings, roads, trees, parks, plazas) in lon/lat."""

from __future__ import annotations

import json
from collections.abc import Callable

import numpy as np
from shapely.geometry import Polygon, box

from .world import ROAD_WIDTH, World

ToLonLat = Callable[[np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray]]


def _ring(coords, to_lonlat: ToLonLat) -> list[list[float]]:
    xy = np.asarray(coords)
    lon, lat = to_lonlat(xy[:, 0], xy[:, 1])
    return [[round(float(a), 10), round(float(b), 10)] for a, b in zip(lon, lat)]


def _polygon(p: Polygon, to_lonlat: ToLonLat) -> dict:
    return {"type": "Polygon",
            "coordinates": [_ring(p.exterior.coords, to_lonlat)] + [_ring(r.coords, to_lonlat) for r in p.interiors]}


def _hex(c) -> str:
    return "#" + "".join(f"{int(round(v * 255)):02x}" for v in c)


def world_geojson(world: World, to_lonlat: ToLonLat) -> str:
    """GeoJSON text (RFC 7946: [lon, lat], WGS84). Heights are metres above the road surface."""
    feats = []
    half = world.extent / 2
    feats.append({"type": "Feature", "geometry": _polygon(box(-half, -half, half, half), to_lonlat),
                  "properties": {"kind": "town"}})
    for i, b in enumerate(world.buildings):
        feats.append({"type": "Feature", "id": f"building-{i}", "geometry": _polygon(b.footprint, to_lonlat),
                      "properties": {"kind": "building", "shape": b.kind, "height": round(b.height, 3),
                                     "roof_colour": _hex(b.roof_colour), "facade_colour": _hex(b.facade_colour)}})
    for i, e in enumerate(world.edges):
        feats.append({"type": "Feature", "id": f"road-{i}",
                      "geometry": {"type": "LineString", "coordinates": _ring(e.points, to_lonlat)},
                      "properties": {"kind": "road", "road": e.kind, "width": ROAD_WIDTH,
                                     "from_node": e.a, "to_node": e.b}})
    for i, t in enumerate(world.trees):
        feats.append({"type": "Feature", "id": f"tree-{i}",
                      "geometry": {"type": "Point", "coordinates": _ring([[t.x, t.y]], to_lonlat)[0]},
                      "properties": {"kind": "tree", "canopy_radius": round(t.canopy_radius, 3),
                                     "trunk_height": round(t.trunk_height, 3), "height": round(t.height, 3)}})
    for i, (p, use) in enumerate(world.blocks):
        if use in ("park", "plaza"):
            feats.append({"type": "Feature", "id": f"{use}-{i}", "geometry": _polygon(p, to_lonlat),
                          "properties": {"kind": use}})
    return json.dumps({"type": "FeatureCollection", "features": feats}, indent=None, separators=(",", ":")) + "\n"
