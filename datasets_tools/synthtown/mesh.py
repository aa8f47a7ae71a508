"""The town as one triangle mesh with per-triangle material, colour and wall tangent.

Every sensor (camera, LiDAR, aerial tiles) ray-casts this mesh with open3d's ``RaycastingScene``, so the
views agree by construction. Parked cars differ between conditions, so a scene is the static mesh plus one
condition's cars.
"""

from __future__ import annotations

from dataclasses import dataclass

import mapbox_earcut
import numpy as np
import open3d as o3d
from shapely.geometry import Polygon
from shapely.geometry.polygon import orient

from .materials import MATERIAL_ID, MATERIALS
from .world import CURB_HEIGHT, Car, Tree, World, _polygons


@dataclass
class MeshArrays:
    """Vertices [V, 3] float64; triangles [T, 3] int64; material [T] int; colour [T, 3]; tangent [T, 2]."""

    vertices: np.ndarray
    triangles: np.ndarray
    material: np.ndarray
    colour: np.ndarray
    tangent: np.ndarray

    @staticmethod
    def concat(parts: list[MeshArrays]) -> MeshArrays:
        offsets = np.cumsum([0] + [len(p.vertices) for p in parts[:-1]])
        return MeshArrays(
            np.concatenate([p.vertices for p in parts]),
            np.concatenate([p.triangles + o for p, o in zip(parts, offsets)]),
            np.concatenate([p.material for p in parts]),
            np.concatenate([p.colour for p in parts]),
            np.concatenate([p.tangent for p in parts]),
        )


class MeshBuilder:
    """Accumulates triangles with their attributes.

    Each :meth:`add` keeps its arrays and one material, colour and tangent per call; :meth:`build` expands
    those to one per triangle in one go (a per-call ``np.tile`` cost more than the geometry: 60k calls make
    the demo town's static mesh).
    """

    def __init__(self) -> None:
        self._v: list[np.ndarray] = []
        self._t: list[np.ndarray] = []
        self._n: list[int] = []  # triangles per call
        self._m: list[int] = []  # material id per call
        self._c: list = []  # colour per call (3 values)
        self._g: list[np.ndarray] = []  # tangent per call: [2], or [n, 2] for one per triangle
        self._nv = 0

    def add(self, vertices: np.ndarray, triangles: np.ndarray, material: str, colour=None, tangent=(0.0, 0.0)):
        """Triangles [n, 3] over their own vertices [V, 3]; ``tangent`` [2] for all or [n, 2] one each."""
        vertices = np.asarray(vertices, dtype=np.float64)
        triangles = np.asarray(triangles, dtype=np.int64).reshape(-1, 3)
        mid = MATERIAL_ID[material]
        self._v.append(vertices)
        self._t.append(triangles + self._nv)
        self._n.append(len(triangles))
        self._m.append(mid)
        self._c.append(colour or MATERIALS[mid].colour)
        self._g.append(np.asarray(tangent, dtype=np.float32))
        self._nv += len(vertices)

    def add_polygon(self, poly: Polygon, z: float, material: str, colour=None) -> None:
        """A horizontal polygon (holes allowed), triangulated with earcut."""
        poly = orient(poly, 1.0)
        rings = [np.asarray(poly.exterior.coords)[:-1]] + [np.asarray(r.coords)[:-1] for r in poly.interiors]
        rings = [r for r in rings if len(r) >= 3]
        if not rings:
            return
        verts2 = np.concatenate(rings)
        ends = np.cumsum([len(r) for r in rings]).astype(np.uint32)
        tri = np.asarray(mapbox_earcut.triangulate_float64(verts2, ends), dtype=np.int64).reshape(-1, 3)
        if len(tri):
            self.add(np.column_stack([verts2, np.full(len(verts2), z)]), tri, material, colour)

    def add_walls(self, ring: np.ndarray, z0: float, z1: float, material: str, colour=None) -> None:
        """Vertical quads along a closed ring [K, 2] (last point = first), each with its own tangent; a
        segment shorter than 1 um is skipped. One :meth:`add` for the ring, the quads in ring order."""
        ring = np.asarray(ring, dtype=np.float64)
        p, q = ring[:-1, :2], ring[1:, :2]
        d = q - p
        length = np.hypot(d[:, 0], d[:, 1])
        keep = ~(length < 1e-6)
        if not keep.all():
            p, q, d, length = p[keep], q[keep], d[keep], length[keep]
        k = len(p)
        if k == 0:
            return
        v = np.empty((k, 4, 3))
        v[:, 0, :2] = v[:, 3, :2] = p
        v[:, 1, :2] = v[:, 2, :2] = q
        v[:, :2, 2] = z0
        v[:, 2:, 2] = z1
        tri = (_QUAD + 4 * np.arange(k)[:, None, None]).reshape(-1, 3)
        tangent = np.repeat((d / length[:, None]).astype(np.float32), 2, axis=0)
        self.add(v.reshape(-1, 3), tri, material, colour, tangent=tangent)

    def add_extrusion(self, poly: Polygon, z0: float, z1: float, wall: str, top: str,
                      wall_colour=None, top_colour=None) -> None:
        for ring in [poly.exterior, *poly.interiors]:
            self.add_walls(np.asarray(ring.coords), z0, z1, wall, wall_colour)
        self.add_polygon(poly, z1, top, top_colour)

    def add_box(self, cx: float, cy: float, yaw: float, length: float, width: float, z0: float, z1: float,
                material: str, colour=None) -> None:
        """A box of ``length`` x ``width`` turned by ``yaw`` about (cx, cy), from z0 to z1: four walls, the
        top and the underside (what :meth:`add_extrusion` and :meth:`add_polygon` give for its rectangle,
        whose corners run counter-clockwise, so no polygon object is built)."""
        c, s = np.cos(yaw), np.sin(yaw)
        corners = np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]]) * [length / 2, width / 2]
        xy = corners @ np.array([[c, s], [-s, c]]) + [cx, cy]
        if not (length > 0 and width > 0):  # not counter-clockwise: the general path orients it
            self.add_extrusion(Polygon(xy), z0, z1, material, material, colour, colour)
            self.add_polygon(Polygon(xy), z0, material, colour)
            return
        self.add_walls(np.concatenate([xy, xy[:1]]), z0, z1, material, colour)
        tri = np.asarray(mapbox_earcut.triangulate_float64(xy, _FOUR), dtype=np.int64).reshape(-1, 3)
        if len(tri):
            for z in (z1, z0):  # top, then underside
                self.add(np.column_stack([xy, np.full(4, z)]), tri, material, colour)

    def build(self) -> MeshArrays:
        if not self._v:
            z = np.zeros((0, 3))
            return MeshArrays(z, z.astype(np.int64), np.zeros(0, np.int32), z.astype(np.float32),
                              np.zeros((0, 2), np.float32))
        n = np.asarray(self._n)
        tangent = np.repeat(np.stack([g if g.ndim == 1 else _NO_TANGENT for g in self._g]), n, axis=0)
        start = np.cumsum(n) - n
        for g, s, k in zip(self._g, start, n):
            if g.ndim == 2:
                tangent[s:s + k] = g
        return MeshArrays(np.concatenate(self._v), np.concatenate(self._t),
                          np.repeat(np.asarray(self._m, np.int32), n),
                          np.repeat(np.asarray(self._c, np.float32), n, axis=0), tangent)


_QUAD = np.array([[0, 1, 2], [0, 2, 3]])  # a wall quad's two triangles over (p z0, q z0, q z1, p z1)
_FOUR = np.array([4], np.uint32)  # earcut's ring ends for one 4-corner ring
_NO_TANGENT = np.zeros(2, np.float32)

_SPHERE = o3d.geometry.TriangleMesh.create_icosahedron(radius=1.0).subdivide_loop(1)
_SPHERE_V = np.asarray(_SPHERE.vertices) / np.linalg.norm(np.asarray(_SPHERE.vertices), axis=1, keepdims=True)
_SPHERE_T = np.asarray(_SPHERE.triangles)


def _add_tree(mb: MeshBuilder, tree: Tree, rng: np.random.Generator) -> None:
    ang = np.linspace(0, 2 * np.pi, 7)
    ring = np.stack([tree.x + 0.22 * np.cos(ang), tree.y + 0.22 * np.sin(ang)], 1)
    mb.add_walls(ring, CURB_HEIGHT, tree.canopy_centre_z, "trunk")
    # a slightly irregular canopy, never wider than the radius recorded in world.geojson
    bumps = rng.uniform(0.82, 1.0, len(_SPHERE_V))[:, None]
    v = _SPHERE_V * bumps * [tree.canopy_radius, tree.canopy_radius, 0.85 * tree.canopy_radius]
    mb.add(v + [tree.x, tree.y, tree.canopy_centre_z], _SPHERE_T, "canopy", tree.colour)


def _add_ground_and_buildings(mb: MeshBuilder, world: World) -> None:
    for p in _polygons(world.road_area):
        mb.add_polygon(p, 0.0, "asphalt")
        for ring in [p.exterior, *p.interiors]:
            mb.add_walls(np.asarray(ring.coords), 0.0, CURB_HEIGHT, "curb")
    for p in _polygons(world.sidewalk_area):
        mb.add_polygon(p, CURB_HEIGHT, "sidewalk")
    ground = {"park": "grass", "plaza": "plaza", "buildings": "yard"}
    for poly, use in world.blocks:
        mb.add_polygon(poly, CURB_HEIGHT, ground[use])
    mb.add_polygon(world.field_area, CURB_HEIGHT, "field")
    for b in world.buildings:
        mb.add_extrusion(b.footprint, CURB_HEIGHT, b.height, "facade", "roof", b.facade_colour, b.roof_colour)


def static_mesh(world: World, seed: int) -> MeshArrays:
    """Everything that does not move: ground, curbs, lane markings, buildings and trees."""
    rng = np.random.default_rng([seed, 3])
    mb = MeshBuilder()
    _add_ground_and_buildings(mb, world)
    for quad in world.markings:
        mb.add(np.column_stack([quad, np.full(4, 0.01)]), [[0, 1, 2], [0, 2, 3]], "marking")
    for t in world.trees:
        _add_tree(mb, t, rng)
    return mb.build()


def map_mesh(world: World) -> MeshArrays:
    """What a road map draws: ground areas and buildings (no trees, cars or markings)."""
    mb = MeshBuilder()
    _add_ground_and_buildings(mb, world)
    return mb.build()


def cars_mesh(cars: list[Car]) -> MeshArrays:
    """Parked cars: a body box on a 0.25 m clearance and a glass cabin."""
    mb = MeshBuilder()
    for c in cars:
        mb.add_box(c.x, c.y, c.yaw, c.length, c.width, 0.25, 0.25 + 0.55 * (c.height - 0.25),
                   "car_body", c.colour)
        dx, dy = np.cos(c.yaw) * -0.1 * c.length, np.sin(c.yaw) * -0.1 * c.length
        mb.add_box(c.x + dx, c.y + dy, c.yaw, 0.55 * c.length, 0.92 * c.width,
                   0.25 + 0.55 * (c.height - 0.25), c.height, "car_glass")
    return mb.build()


def _rays(origins: np.ndarray, dirs: np.ndarray) -> np.ndarray:
    """[N, 6] float32 rays: each half cast straight into place (as concatenating in float64 and casting,
    without the float64 copy); either input may be a broadcast view."""
    rays = np.empty((len(dirs), 6), np.float32)
    rays[:, :3] = origins
    rays[:, 3:] = dirs
    return rays


class Scene:
    """A ray-casting scene over a mesh, with the per-triangle attributes to shade its hits."""

    def __init__(self, mesh: MeshArrays) -> None:
        self.mesh = mesh
        self._scene = o3d.t.geometry.RaycastingScene()
        self._scene.add_triangles(o3d.core.Tensor(mesh.vertices.astype(np.float32)),
                                  o3d.core.Tensor(mesh.triangles.astype(np.uint32)))

    def cast(self, origins: np.ndarray, dirs: np.ndarray) -> dict[str, np.ndarray]:
        """Rays [N, 3] + [N, 3] (unit) -> t_hit [N] (inf on a miss), prim [N] (-1 on a miss), normal [N, 3]."""
        ans = self._scene.cast_rays(o3d.core.Tensor(_rays(origins, dirs)))
        t = ans["t_hit"].numpy()
        prim = ans["primitive_ids"].numpy().astype(np.int64)
        prim[~np.isfinite(t)] = -1
        return {"t": t, "prim": prim, "normal": ans["primitive_normals"].numpy()}

    def occluded(self, origins: np.ndarray, dirs: np.ndarray) -> np.ndarray:
        """[N] bool: does anything lie along each ray (shadow test)."""
        return self._scene.test_occlusions(o3d.core.Tensor(_rays(origins, dirs))).numpy().astype(bool)
