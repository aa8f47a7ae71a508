"""Procedural town layout (2D plan + heights): road graph, blocks, buildings, trees, parked cars.

Everything is in a local metric frame centred on the town (x east, y north, z up, road surface at z=0).
The plan is pure geometry (shapely); :mod:`.mesh` turns it into the triangle mesh every sensor sees.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field

import numpy as np
import shapely
from shapely.geometry import LineString, MultiPolygon, Point, Polygon, box
from shapely.geometry.polygon import orient
from shapely.ops import polygonize, unary_union

from .materials import BUILDING_STYLES, CAR_COLOURS
from .presets import Preset

ROAD_WIDTH = 10.0  # two 3.25 m lanes and a 1.75 m parking strip each side
SIDEWALK_WIDTH = 3.0
CURB_HEIGHT = 0.12  # everything that is not road sits this much above it
LANE_OFFSET = 1.7  # vehicle centre right of the road centreline
PARKING_OFFSET = ROAD_WIDTH / 2 - 1.05
FLOOR_HEIGHT = 3.1
FIELD_MARGIN = 250.0  # open land around the town, so views out of town are not of the void


@dataclass
class Edge:
    """A road between two graph nodes; ``points`` [K, 2] run from node ``a`` to node ``b``."""

    a: int
    b: int
    points: np.ndarray
    kind: str  # "grid", "curved" or "diagonal"

    @property
    def length(self) -> float:
        return float(np.linalg.norm(np.diff(self.points, axis=0), axis=1).sum())


@dataclass
class Building:
    footprint: Polygon
    height: float  # top of the roof above the road surface
    kind: str  # "rect", "L" or "courtyard"
    roof_colour: tuple[float, float, float]
    facade_colour: tuple[float, float, float]


@dataclass
class Tree:
    x: float
    y: float
    trunk_height: float
    canopy_radius: float
    colour: tuple[float, float, float]

    @property
    def canopy_centre_z(self) -> float:
        return CURB_HEIGHT + self.trunk_height + 0.6 * self.canopy_radius

    @property
    def height(self) -> float:
        return self.canopy_centre_z + self.canopy_radius


@dataclass
class Car:
    x: float
    y: float
    yaw: float
    length: float
    width: float
    height: float
    colour: tuple[float, float, float]


@dataclass
class World:
    """The static town. ``blocks`` pairs each block interior with its use (buildings, park, plaza)."""

    extent: float
    nodes: np.ndarray  # [M, 2]
    edges: list[Edge]
    road_area: Polygon | MultiPolygon
    sidewalk_area: Polygon | MultiPolygon
    blocks: list[tuple[Polygon, str]]
    buildings: list[Building]
    trees: list[Tree]
    markings: list[np.ndarray]  # quads [4, 2]
    field_area: Polygon
    adjacency: dict[int, list[tuple[int, int]]] = field(default_factory=dict)  # node -> [(edge, other)]

    def areas(self, use: str) -> list[Polygon]:
        return [p for p, u in self.blocks if u == use]


def _polygons(geom) -> list[Polygon]:
    if geom.is_empty:
        return []
    if isinstance(geom, Polygon):
        return [geom]
    return [g for g in getattr(geom, "geoms", []) if isinstance(g, Polygon) and not g.is_empty]


def _colour_jitter(rng: np.random.Generator, c, amount: float = 0.05) -> tuple[float, float, float]:
    j = np.clip(np.asarray(c) * (1 + rng.uniform(-amount, amount)) + rng.uniform(-amount, amount, 3) * 0.5,
                0, 1)
    return tuple(float(v) for v in j)


def _road_graph(preset: Preset, rng: np.random.Generator) -> tuple[np.ndarray, list[Edge]]:
    """A jittered grid of nodes with some edges removed, some curved and some diagonals across cells."""
    half = preset.extent_m / 2
    edge_band = 0.45 * preset.block_m
    n = max(2, int(round((preset.extent_m - 2 * edge_band) / preset.block_m)) + 1)
    coords = np.linspace(-half + edge_band, half - edge_band, n)
    spacing = coords[1] - coords[0]
    gx, gy = np.meshgrid(coords, coords, indexing="ij")
    nodes = np.stack([gx.ravel(), gy.ravel()], 1) + rng.uniform(-0.12, 0.12, (n * n, 2)) * spacing
    idx = lambda i, j: i * n + j  # noqa: E731

    pairs = [(idx(i, j), idx(i + 1, j)) for i in range(n - 1) for j in range(n)]
    pairs += [(idx(i, j), idx(i, j + 1)) for i in range(n) for j in range(n - 1)]

    def degree_ok_and_connected(cands: list[tuple[int, int]]) -> bool:
        deg = np.zeros(n * n, int)
        adj: dict[int, list[int]] = {k: [] for k in range(n * n)}
        for a, b in cands:
            deg[a] += 1
            deg[b] += 1
            adj[a].append(b)
            adj[b].append(a)
        if deg.min() < 2:
            return False
        seen, todo = {0}, deque([0])
        while todo:
            for m in adj[todo.popleft()]:
                if m not in seen:
                    seen.add(m)
                    todo.append(m)
        return len(seen) == n * n

    # Remove a few interior edges: larger blocks for parks and plazas, a less regular street plan.
    interior = [p for p in pairs if all(0 < c < n - 1 for c in divmod(p[0], n)) or
                all(0 < c < n - 1 for c in divmod(p[1], n))]
    for k in rng.permutation(len(interior))[: int(0.06 * len(pairs))]:
        trial = [p for p in pairs if p != interior[k]]
        if degree_ok_and_connected(trial):
            pairs = trial

    edges: list[Edge] = []
    curved_budget = max(1, int(round(0.15 * len(pairs))))
    curve_pick = set(rng.choice(len(pairs), size=curved_budget, replace=False).tolist())
    for k, (a, b) in enumerate(pairs):
        pa, pb = nodes[a], nodes[b]
        if k in curve_pick:
            d = pb - pa
            normal = np.array([-d[1], d[0]]) / np.linalg.norm(d)
            ctrl = (pa + pb) / 2 + normal * rng.choice([-1, 1]) * rng.uniform(0.12, 0.2) * np.linalg.norm(d)
            t = np.linspace(0, 1, 25)[:, None]
            pts = (1 - t) ** 2 * pa + 2 * (1 - t) * t * ctrl + t**2 * pb
            edges.append(Edge(a, b, pts, "curved"))
        else:
            edges.append(Edge(a, b, np.stack([pa, pb]), "grid"))

    # Diagonals across cells whose four sides all exist (never crossing another road).
    present = set(pairs)
    cells = [(i, j) for i in range(n - 1) for j in range(n - 1)
             if {(idx(i, j), idx(i + 1, j)), (idx(i, j + 1), idx(i + 1, j + 1)),
                 (idx(i, j), idx(i, j + 1)), (idx(i + 1, j), idx(i + 1, j + 1))} <= present]
    n_diag = max(1 if len(cells) >= 6 else 0, int(round(0.1 * len(cells))))
    for c in rng.permutation(len(cells))[:n_diag]:
        i, j = cells[c]
        a, b = (idx(i, j), idx(i + 1, j + 1)) if rng.random() < 0.5 else (idx(i + 1, j), idx(i, j + 1))
        edges.append(Edge(a, b, np.stack([nodes[a], nodes[b]]), "diagonal"))
    return nodes, edges


def _lot(origin, t, nrm, u0, u1, v0, v1) -> Polygon:
    """A rectangle [u0, u1] x [v0, v1] in an edge frame (origin, tangent t, inward normal nrm)."""
    corners = [origin + t * u + nrm * v for u, v in ((u0, v0), (u1, v0), (u1, v1), (u0, v1))]
    return Polygon(corners)


class _Rows:
    """Rows of ``width`` floats appended one at a time into one array (its capacity doubled when full), so
    a test against all of them does not rebuild an array from a list."""

    def __init__(self, width: int) -> None:
        self._a = np.empty((64, width))
        self._n = 0

    def append(self, row) -> None:
        if self._n == len(self._a):
            self._a = np.concatenate([self._a, np.empty_like(self._a)])
        self._a[self._n] = row
        self._n += 1

    @property
    def array(self) -> np.ndarray:
        """The rows so far [n, width] (a view)."""
        return self._a[:self._n]


class _Footprints:
    """The footprints placed so far and their bounding boxes (minx, miny, maxx, maxy)."""

    def __init__(self) -> None:
        self.polygons: list[Polygon] = []
        self._bounds = _Rows(4)

    def append(self, fp: Polygon) -> None:
        self._bounds.append(fp.bounds)
        self.polygons.append(fp)

    def near(self, fp: Polygon) -> bool:
        """Whether ``fp`` comes within 0.5 m of a placed footprint: whether its 0.5 m buffer meets one.

        Only the footprints whose boxes come within 0.5 m of ``fp``'s box can meet the buffer (which lies
        in that grown box; 1 um more allows for its rounding), so the buffer is built, and tested, only
        when there are some: the answer of testing every footprint, at a fraction of the cost.
        """
        if not self.polygons:
            return False
        x0, y0, x1, y1 = fp.bounds
        m = 0.5 + 1e-6
        b = self._bounds.array
        near = np.flatnonzero((b[:, 0] <= x1 + m) & (b[:, 2] >= x0 - m)
                              & (b[:, 1] <= y1 + m) & (b[:, 3] >= y0 - m))
        if not len(near):
            return False
        grown = shapely.prepared.prep(fp.buffer(0.5))
        return any(grown.intersects(self.polygons[k]) for k in near)


def _place_buildings(block: Polygon, rng: np.random.Generator, taken: _Footprints) -> list[Building]:
    """Perimeter-block placement: lots along each side of the block, facing the street."""
    out: list[Building] = []
    setback = rng.uniform(0.0, 2.5)
    inset = block.buffer(-setback, join_style=2)
    for poly in _polygons(inset):
        oriented = orient(poly.simplify(1.0), 1.0)
        prepared = shapely.prepared.prep(poly)
        # the block lies left of every ring once oriented (exterior CCW, holes CW): lots face the street
        # holes first: on the fringe around the grid they, not the outer edge, face the street
        sides = [np.asarray(r.coords) for r in [*oriented.interiors, oriented.exterior]]
        for p0, p1 in ((r[k], r[k + 1]) for r in sides for k in range(len(r) - 1)):
            seg = p1 - p0
            length = float(np.linalg.norm(seg))
            if length < 9.0:
                continue
            t = seg / length
            nrm = np.array([-t[1], t[0]])
            u = rng.uniform(0.0, 3.0)
            while u < length - 8.0:
                w = min(rng.uniform(9.0, 22.0), length - u)
                d = rng.uniform(9.0, 16.0)
                chosen = str(rng.choice(["rect", "L", "courtyard"], p=[0.6, 0.25, 0.15]))
                placed = None
                for kind in dict.fromkeys([chosen, "rect"]):  # fall back to a plain block on the same lot
                    fp = _lot(p0, t, nrm, u, u + w, 0.0, d)
                    if kind == "L":
                        fp = fp.union(_lot(p0, t, nrm, u, u + w * rng.uniform(0.35, 0.55), d - 0.5,
                                           d + rng.uniform(5, 9)))
                    elif kind == "courtyard":
                        if w < 16.0:
                            continue
                        fp = _lot(p0, t, nrm, u, u + w, 0.0, max(d, 14.0)).difference(
                            _lot(p0, t, nrm, u + 5.0, u + w - 5.0, 5.0, max(d, 14.0) - 5.0))
                    fp = shapely.set_precision(fp, 0.001)
                    if isinstance(fp, Polygon) and prepared.contains(fp) and not taken.near(fp):
                        placed = (fp, kind)
                        break
                if placed is None:
                    u += 2.0  # slide along the street and try again
                    continue
                fp, kind = placed
                floors = rng.integers(2, 7) if rng.random() > 0.1 else rng.integers(7, 11)
                roof, facade = BUILDING_STYLES[rng.integers(len(BUILDING_STYLES))]
                out.append(Building(fp, CURB_HEIGHT + floors * FLOOR_HEIGHT + rng.uniform(0.3, 1.0), kind,
                                    _colour_jitter(rng, roof), _colour_jitter(rng, facade)))
                taken.append(fp)
                u += w + rng.uniform(0.0, 3.5)
    return out


def _tree(rng: np.random.Generator, x: float, y: float) -> Tree:
    green = (0.18 + rng.uniform(-0.04, 0.05), 0.36 + rng.uniform(-0.06, 0.08), 0.13 + rng.uniform(-0.03, 0.04))
    return Tree(float(x), float(y), float(rng.uniform(2.2, 3.4)), float(rng.uniform(1.8, 3.0)), green)


class _Points(_Rows):
    """A growing set of 2-D points."""

    def __init__(self) -> None:
        super().__init__(2)

    def distances(self, p: np.ndarray) -> np.ndarray:
        """Distances [K] from a point [2] to each of the K points (K may be 0)."""
        d = p - self.array
        return np.hypot(d[:, 0], d[:, 1])


def _poisson_points(area: Polygon, rng: np.random.Generator, density: float, min_dist: float,
                    avoid: _Points) -> list[np.ndarray]:
    """Random points in ``area`` (``density`` per m^2), at least ``min_dist`` from each other and ``avoid``."""
    pts: list[np.ndarray] = []
    placed = _Points()
    minx, miny, maxx, maxy = area.bounds
    target = int(area.area * density)
    prepared = shapely.prepared.prep(area)
    for _ in range(target * 8):
        if len(pts) >= target:
            break
        p = rng.uniform([minx, miny], [maxx, maxy])
        if not prepared.contains(Point(p)):
            continue
        if (placed.distances(p) < min_dist).any() or (avoid.distances(p) < min_dist).any():
            continue
        pts.append(p)
        placed.append(p)
    return pts


def _resample(points: np.ndarray, step: float) -> tuple[np.ndarray, np.ndarray]:
    """Points every ``step`` along a polyline and their unit tangents: ([K, 2], [K, 2])."""
    seg = np.diff(points, axis=0)
    cum = np.concatenate([[0], np.cumsum(np.linalg.norm(seg, axis=1))])
    s = np.arange(0, cum[-1] + 1e-9, step)
    xy = np.stack([np.interp(s, cum, points[:, 0]), np.interp(s, cum, points[:, 1])], 1)
    tan = np.gradient(xy, axis=0)
    tan /= np.linalg.norm(tan, axis=1, keepdims=True) + 1e-12
    return xy, tan


def generate_world(preset: Preset, seed: int) -> World:
    """The static town of a preset and seed (deterministic)."""
    rng = np.random.default_rng([seed, 1])
    half = preset.extent_m / 2
    town = box(-half, -half, half, half)
    nodes, edges = _road_graph(preset, rng)
    lines = [LineString(e.points) for e in edges]
    road = unary_union([ln.buffer(ROAD_WIDTH / 2, quad_segs=8) for ln in lines]).intersection(town)

    faces = list(polygonize(unary_union(lines + [town.exterior])))
    faces.sort(key=lambda f: (round(f.centroid.x, 3), round(f.centroid.y, 3)))
    blocks: list[tuple[Polygon, str]] = []
    inner = [k for k, f in enumerate(faces) if not f.intersects(town.exterior)]
    uses = dict.fromkeys(range(len(faces)), "buildings")
    if inner:
        n_green = max(1 if len(inner) >= 3 else 0, int(round(0.14 * len(inner))))
        picks = rng.permutation(inner)
        for k in picks[:n_green]:
            uses[int(k)] = "park"
        for k in picks[n_green: n_green + int(round(0.06 * len(inner)))]:
            uses[int(k)] = "plaza"
    for k, f in enumerate(faces):
        for p in _polygons(f.buffer(-(ROAD_WIDTH / 2 + SIDEWALK_WIDTH), join_style=2).intersection(town)):
            if p.area > 30.0:
                blocks.append((shapely.set_precision(p, 0.001), uses[k]))
    block_union = unary_union([p for p, _ in blocks])
    sidewalk = town.difference(road).difference(block_union)

    buildings: list[Building] = []
    taken = _Footprints()
    for poly, use in blocks:
        if use == "buildings":
            buildings.extend(_place_buildings(poly, rng, taken))

    # Street trees along the sidewalks, park trees, a few yard trees.
    trees: list[Tree] = []
    tree_xy = _Points()
    sidewalk_prep = shapely.prepared.prep(sidewalk.buffer(-0.6))
    for e in edges:
        xy, tan = _resample(e.points, 0.5)
        for side in (-1.0, 1.0):
            s = rng.uniform(3.0, 10.0)
            while s < len(xy) * 0.5:
                k = min(int(s / 0.5), len(xy) - 1)
                p = xy[k] + side * np.array([-tan[k, 1], tan[k, 0]]) * (ROAD_WIDTH / 2 + 0.55 * SIDEWALK_WIDTH)
                near_node = np.min(np.hypot(*(nodes - p).T)) < ROAD_WIDTH / 2 + SIDEWALK_WIDTH + 5.0
                if not near_node and sidewalk_prep.contains(Point(p)) and \
                        (tree_xy.distances(p) > 6.0).all():
                    trees.append(_tree(rng, *p))
                    tree_xy.append(p)
                s += rng.uniform(9.0, 15.0)
    footprints = unary_union([b.footprint for b in buildings]) if buildings else Polygon()
    clearance = footprints.buffer(4.0)  # yard trees keep 4 m from buildings (built once, not per block)
    for poly, use in blocks:
        if use == "park":
            for p in _poisson_points(poly.buffer(-2.0), rng, 1 / 140.0, 6.0, tree_xy):
                trees.append(_tree(rng, *p))
                tree_xy.append(p)
        elif use == "buildings":
            free = poly.buffer(-2.5).difference(clearance)
            for part in _polygons(free):
                for p in _poisson_points(part, rng, 1 / 500.0, 7.0, tree_xy):
                    trees.append(_tree(rng, *p))
                    tree_xy.append(p)

    # Dashed centre lines, stopping short of the intersections.
    markings: list[np.ndarray] = []
    for e in edges:
        xy, tan = _resample(e.points, 0.25)
        length = (len(xy) - 1) * 0.25
        s = ROAD_WIDTH / 2 + SIDEWALK_WIDTH + 2.0
        while s + 3.0 < length - (ROAD_WIDTH / 2 + SIDEWALK_WIDTH + 2.0):
            k0, k1 = int(s / 0.25), int((s + 3.0) / 0.25)
            n0 = np.array([-tan[k0, 1], tan[k0, 0]]) * 0.075
            n1 = np.array([-tan[k1, 1], tan[k1, 0]]) * 0.075
            markings.append(np.stack([xy[k0] - n0, xy[k1] - n1, xy[k1] + n1, xy[k0] + n0]))
            s += 3.0 + 5.0

    adjacency: dict[int, list[tuple[int, int]]] = {k: [] for k in range(len(nodes))}
    for k, e in enumerate(edges):
        adjacency[e.a].append((k, e.b))
        adjacency[e.b].append((k, e.a))
    field_area = box(-half - FIELD_MARGIN, -half - FIELD_MARGIN, half + FIELD_MARGIN, half + FIELD_MARGIN
                     ).difference(town)
    return World(preset.extent_m, nodes, edges, road, sidewalk, blocks, buildings, trees, markings,
                 field_area, adjacency)


def parked_cars(world: World, seed: int, occupancy: float = 0.35) -> list[Car]:
    """Cars parked along the curbs. Each condition (drive, aerial capture) draws its own set."""
    rng = np.random.default_rng([seed, 2])
    cars: list[Car] = []
    keep_clear = ROAD_WIDTH / 2 + SIDEWALK_WIDTH + 8.0
    for e in world.edges:
        xy, tan = _resample(e.points, 0.5)
        length = (len(xy) - 1) * 0.5
        for side in (-1.0, 1.0):
            s = keep_clear
            while s < length - keep_clear:
                if rng.random() < occupancy:
                    k = int(s / 0.5)
                    nrm = np.array([-tan[k, 1], tan[k, 0]])
                    p = xy[k] + side * nrm * PARKING_OFFSET
                    yaw = float(np.arctan2(tan[k, 1], tan[k, 0]) + (np.pi if side > 0 else 0.0))
                    colour = CAR_COLOURS[rng.integers(len(CAR_COLOURS))]
                    cars.append(Car(float(p[0]), float(p[1]), yaw, float(rng.uniform(4.0, 4.8)),
                                    float(rng.uniform(1.75, 1.9)), float(rng.uniform(1.4, 1.6)),
                                    _colour_jitter(rng, colour, 0.03)))
                s += 6.0
    return cars
