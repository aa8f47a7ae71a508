"""synthtown's world and meshes give the arrays of their plain formulation, bit for bit.

The mesh builder (per-call attributes expanded once, walls and car boxes built as arrays), the building
placement (boxes filter the footprints a candidate's buffer is tested against) and the tree spacing (points
kept in one array) were rewritten for speed on the promise that the town stays byte for byte the same. The
references below are the code before that rewrite (commit 2b114b7), verbatim but for names.
"""

from __future__ import annotations

import importlib
import itertools

import numpy as np
import pytest
import shapely
import shapely.prepared
from shapely.geometry import Polygon, box

from datasets_tools.synthtown import PRESETS
from datasets_tools.synthtown.materials import MATERIAL_ID, MATERIALS
from datasets_tools.synthtown.mesh import MeshArrays, MeshBuilder, cars_mesh, map_mesh, static_mesh
from datasets_tools.synthtown.world import _Footprints, _Points, generate_world, parked_cars

mesh_mod = importlib.import_module("datasets_tools.synthtown.mesh")
world_mod = importlib.import_module("datasets_tools.synthtown.world")


# ---------------------------------------------------------------- reference: the code at 2b114b7
class RefMeshBuilder:
    def __init__(self) -> None:
        self._v, self._t, self._m, self._c, self._g = [], [], [], [], []
        self._nv = 0

    def add(self, vertices, triangles, material, colour=None, tangent=(0.0, 0.0)):
        vertices = np.asarray(vertices, dtype=np.float64)
        triangles = np.asarray(triangles, dtype=np.int64).reshape(-1, 3)
        n = len(triangles)
        mid = MATERIAL_ID[material]
        self._v.append(vertices)
        self._t.append(triangles + self._nv)
        self._m.append(np.full(n, mid, dtype=np.int32))
        self._c.append(np.tile(np.asarray(colour or MATERIALS[mid].colour, dtype=np.float32), (n, 1)))
        self._g.append(np.tile(np.asarray(tangent, dtype=np.float32), (n, 1)))
        self._nv += len(vertices)

    add_polygon = MeshBuilder.add_polygon  # unchanged since 2b114b7 (it calls this class's add)

    def add_walls(self, ring, z0, z1, material, colour=None):
        for p, q in itertools.pairwise(ring):
            d = q - p
            length = np.hypot(*d)
            if length < 1e-6:
                continue
            v = np.array([[*p, z0], [*q, z0], [*q, z1], [*p, z1]])
            self.add(v, [[0, 1, 2], [0, 2, 3]], material, colour, tangent=d / length)

    def add_extrusion(self, poly, z0, z1, wall, top, wall_colour=None, top_colour=None):
        for ring in [poly.exterior, *poly.interiors]:
            self.add_walls(np.asarray(ring.coords), z0, z1, wall, wall_colour)
        self.add_polygon(poly, z1, top, top_colour)

    def add_box(self, cx, cy, yaw, length, width, z0, z1, material, colour=None):
        c, s = np.cos(yaw), np.sin(yaw)
        corners = np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]]) * [length / 2, width / 2]
        xy = corners @ np.array([[c, s], [-s, c]]) + [cx, cy]
        self.add_extrusion(Polygon(xy), z0, z1, material, material, colour, colour)
        self.add_polygon(Polygon(xy), z0, material, colour)

    def build(self):
        if not self._v:
            z = np.zeros((0, 3))
            return MeshArrays(z, z.astype(np.int64), np.zeros(0, np.int32), z.astype(np.float32),
                              np.zeros((0, 2), np.float32))
        return MeshArrays(np.concatenate(self._v), np.concatenate(self._t), np.concatenate(self._m),
                          np.concatenate(self._c), np.concatenate(self._g))


def ref_near_any(fp, taken):
    grown = shapely.prepared.prep(fp.buffer(0.5))
    return any(grown.intersects(o) for o in taken)


class RefFootprints:
    """The list of placed footprints, each candidate's buffer tested against all of them."""

    def __init__(self) -> None:
        self.polygons = []

    def append(self, fp) -> None:
        self.polygons.append(fp)

    def near(self, fp) -> bool:
        return ref_near_any(fp, self.polygons)


class RefPoints:
    """Points in a list, turned into an array for every distance test."""

    def __init__(self) -> None:
        self.points = []

    def append(self, p) -> None:
        self.points.append(p)

    def distances(self, p):
        if not self.points:
            return np.zeros(0)
        d = p - np.asarray(self.points)
        return np.hypot(d[:, 0], d[:, 1])


# ---------------------------------------------------------------- comparisons
def _same_mesh(a: MeshArrays, b: MeshArrays) -> None:
    for name in ("vertices", "triangles", "material", "colour", "tangent"):
        x, y = getattr(a, name), getattr(b, name)
        assert x.dtype == y.dtype and x.shape == y.shape, name
        assert x.tobytes() == y.tobytes(), f"{name} differs"


def _with_reference_builder(monkeypatch, fn, *args):
    with monkeypatch.context() as m:
        m.setattr(mesh_mod, "MeshBuilder", RefMeshBuilder)
        return fn(*args)


def _world_digest(world) -> tuple:
    return (tuple(shapely.to_wkb(b.footprint) for b in world.buildings),
            tuple((b.height, b.kind, b.roof_colour, b.facade_colour) for b in world.buildings),
            tuple((t.x, t.y, t.canopy_radius, t.canopy_centre_z, t.colour) for t in world.trees),
            tuple(m.tobytes() for m in world.markings), shapely.to_wkb(world.sidewalk_area))


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_world_and_meshes_match_reference_on_tiny_towns(monkeypatch, seed):
    world = generate_world(PRESETS["tiny"], seed)
    with monkeypatch.context() as m:
        m.setattr(world_mod, "_Footprints", RefFootprints)
        m.setattr(world_mod, "_Points", RefPoints)
        ref_world = generate_world(PRESETS["tiny"], seed)
    assert len(world.buildings) > 5 and len(world.trees) > 5
    assert _world_digest(world) == _world_digest(ref_world)
    _same_mesh(static_mesh(world, seed), _with_reference_builder(monkeypatch, static_mesh, world, seed))
    _same_mesh(map_mesh(world), _with_reference_builder(monkeypatch, map_mesh, world))
    cars = parked_cars(world, seed * 1000 + 999)
    assert len(cars) > 5
    _same_mesh(cars_mesh(cars), _with_reference_builder(monkeypatch, cars_mesh, cars))


def test_demo_town_cars_match_reference(monkeypatch):
    """The demo town's 800-odd parked cars of one condition: every box as the reference builds it."""
    world = generate_world(PRESETS["demo"], 0)
    cars = parked_cars(world, 999)
    assert len(cars) > 500
    _same_mesh(cars_mesh(cars), _with_reference_builder(monkeypatch, cars_mesh, cars))


def test_builder_edge_cases_match_reference():
    """A ring with a repeated point (its zero-length wall skipped), a flat box (the general path), no
    triangles at all, and a hole."""
    ring = np.array([[0.0, 0.0], [4.0, 0.0], [4.0, 0.0], [4.0, 3.0], [0.0, 3.0], [0.0, 0.0]])
    poly = box(0, 0, 10, 8).difference(box(2, 2, 5, 5))
    for build in (MeshBuilder, RefMeshBuilder):
        assert build().build().vertices.shape == (0, 3)
    out = []
    for build in (MeshBuilder, RefMeshBuilder):
        mb = build()
        mb.add_walls(ring, 0.0, 2.5, "facade", (0.5, 0.4, 0.3))
        mb.add_walls(ring[:1], 0.0, 2.5, "facade")  # one point: no wall
        mb.add_box(3.0, -2.0, 0.7, 4.4, 0.0, 0.25, 1.0, "car_body", (0.1, 0.2, 0.3))
        mb.add_box(-3.0, 2.0, -2.1, 4.4, 1.8, 0.25, 1.0, "car_glass")
        mb.add_extrusion(poly, 0.15, 9.0, "facade", "roof", (0.6, 0.6, 0.5), (0.3, 0.3, 0.3))
        out.append(mb.build())
    assert len(out[0].triangles) > 20
    _same_mesh(*out)


def test_footprints_near_is_the_buffer_test_against_every_footprint():
    """Random turned rectangles and courtyards, and upright boxes set 0.5 m +- 1 mm beside an earlier
    upright box (or its corner), where the answer turns on the buffer."""
    rng = np.random.default_rng(7)
    placed, ref = _Footprints(), RefFootprints()
    upright: list[Polygon] = []
    answers = []
    for k in range(400):
        x, y = rng.uniform(0, 150, 2)
        w, h = rng.uniform(3, 15, 2)
        if k % 3 == 0 and upright:
            o = upright[int(rng.integers(len(upright)))].bounds
            gap = 0.5 + rng.choice([-1e-3, 1e-3])
            if k % 2:  # beside it
                fp = box(o[2] + gap, o[1], o[2] + gap + w, o[1] + h)
            else:  # off its corner, diagonally: within 0.5 m on each axis, farther along the diagonal
                d = gap / np.sqrt(2.0) * rng.choice([0.9, 1.1])
                fp = box(o[2] + d, o[3] + d, o[2] + d + w, o[3] + d + h)
        elif k % 3 == 1:
            fp = box(x, y, x + w, y + h)
        else:
            fp = shapely.affinity.rotate(box(x, y, x + w, y + h), rng.uniform(0, 90), origin=(x, y))
            if k % 5 == 0:
                fp = fp.difference(box(x + 1, y + 1, x + w / 2, y + h / 2))
        got, want = placed.near(fp), ref.near(fp)
        assert got == want, k
        answers.append(got)
        if not got:
            placed.append(fp)
            ref.append(fp)
            if k % 3 != 2:
                upright.append(fp)
    assert 20 < sum(answers) < 380 and len(placed.polygons) > 64  # both answers, and the arrays grew


def test_points_distances_match_the_list():
    rng = np.random.default_rng(3)
    pts, ref = _Points(), RefPoints()
    for _ in range(150):
        p = rng.uniform(-50, 50, 2)
        assert pts.distances(p).tobytes() == ref.distances(p).tobytes()
        pts.append(p)
        ref.append(p)
    assert len(pts.distances(np.zeros(2))) == 150
