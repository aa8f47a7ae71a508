"""A living street: cars driving in the lanes and pedestrians walking on the sidewalks during the drives.

They occlude the camera and the LiDAR and are never in the tiles (the capture shows a street of its own
moment). Each mover follows a polyline (a lane, the road's centreline offset to the right of its direction
of travel, or a sidewalk) at its own speed and comes back to its start at the end; its position at a
frame's time gives the frame's boxes (:func:`movers_mesh`). Movers within a few metres of the drive's own
vehicle are left out of that frame (no sensor ray starts inside one). Drawn from (seed, drive, a tag of its
own): the same town gives the same street, and another drive another one.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property

import numpy as np

from .mesh import MeshArrays, MeshBuilder, Scene
from .world import LANE_OFFSET, ROAD_WIDTH, SIDEWALK_WIDTH, World

_TRAFFIC_TAG = 14
CLEAR_M = 5.0  # movers nearer the drive's vehicle than this are left out of its frame
VISIBLE_M = 90.0  # and those farther than this (beyond the LiDAR's range and the camera's detail)
_CAR = (4.3, 1.8, 1.5)  # length, width, height in metres
_PERSON = (0.5, 0.5, 1.75)


@dataclass(frozen=True)
class Mover:
    """One car or pedestrian: its path [K, 2] (metres, the town's frame), where on it it starts (metres
    along), its speed (m/s), its box (length, width, height) and colour."""

    path: np.ndarray
    start_m: float
    speed: float
    size: tuple[float, float, float]
    colour: tuple[float, float, float]
    car: bool

    @cached_property
    def _lengths(self) -> tuple[np.ndarray, np.ndarray]:
        """(segment lengths [K-1], cumulative length at each point [K]), computed once per mover."""
        seg = np.linalg.norm(np.diff(self.path, axis=0), axis=1)
        return seg, np.concatenate([[0.0], np.cumsum(seg)])

    def pose(self, t: float) -> tuple[float, float, float]:
        """(x, y, yaw) at ``t`` seconds: ``speed * t`` metres along the path from its start, wrapping."""
        seg, cum = self._lengths
        s = (self.start_m + self.speed * t) % cum[-1]
        k = int(np.clip(np.searchsorted(cum, s, side="right") - 1, 0, len(seg) - 1))
        a, b = self.path[k], self.path[k + 1]
        f = (s - cum[k]) / max(seg[k], 1e-9)
        x, y = a + f * (b - a)
        return float(x), float(y), math.atan2(b[1] - a[1], b[0] - a[0])


def _offset(points: np.ndarray, right: float) -> np.ndarray:
    """A polyline [K, 2] moved ``right`` metres to the right of its direction of travel."""
    tangent = np.gradient(points, axis=0)
    tangent /= np.maximum(np.linalg.norm(tangent, axis=1, keepdims=True), 1e-9)
    return points + right * np.stack([tangent[:, 1], -tangent[:, 0]], 1)


def plan_movers(world: World, cars_per_km: float, people_per_km: float, seed: int, drive: int) -> list[Mover]:
    """The movers of one drive: ``cars_per_km`` and ``people_per_km`` of road (rounded), each on a road
    drawn with probability proportional to its length, in a random direction."""
    edges = [e for e in world.edges if len(e.points) >= 2 and e.length > 1.0]
    if not edges or not (cars_per_km or people_per_km):
        return []
    rng = np.random.default_rng([seed, _TRAFFIC_TAG, drive])
    lengths = np.array([e.length for e in edges])
    km = lengths.sum() / 1000.0
    movers = []
    for car, density in ((True, cars_per_km), (False, people_per_km)):
        for _ in range(int(round(density * km))):
            e = edges[int(rng.choice(len(edges), p=lengths / lengths.sum()))]
            points = e.points if rng.random() < 0.5 else e.points[::-1]
            side = LANE_OFFSET if car else (ROAD_WIDTH / 2 + SIDEWALK_WIDTH / 2) * rng.choice([-1.0, 1.0])
            path = _offset(np.asarray(points, np.float64), side)
            speed = rng.uniform(6.0, 12.0) if car else rng.uniform(1.0, 1.6)
            colour = tuple(float(c) for c in rng.uniform(0.1, 0.8, 3))
            movers.append(Mover(path, float(rng.uniform(0, e.length)), float(speed), _CAR if car else _PERSON,
                                colour, car))
    return movers


def movers_mesh(movers: list[Mover], t: float, vehicle_xy: np.ndarray) -> MeshArrays | None:
    """The movers' boxes at ``t`` seconds (cars: a body and a glass cabin, pedestrians: one box), those
    nearer ``vehicle_xy`` than :data:`CLEAR_M` or farther than :data:`VISIBLE_M` left out; None when
    none is left."""
    mb = MeshBuilder()
    n = 0
    for m in movers:
        x, y, yaw = m.pose(t)
        dist = math.hypot(x - vehicle_xy[0], y - vehicle_xy[1])
        if dist < CLEAR_M or dist > VISIBLE_M:
            continue
        length, width, height = m.size
        if m.car:
            mb.add_box(x, y, yaw, length, width, 0.25, 0.25 + 0.55 * (height - 0.25), "car_body", m.colour)
            dx, dy = math.cos(yaw) * -0.1 * length, math.sin(yaw) * -0.1 * length
            mb.add_box(x + dx, y + dy, yaw, 0.55 * length, 0.92 * width, 0.25 + 0.55 * (height - 0.25), height,
                       "car_glass")
        else:
            mb.add_box(x, y, yaw, length, width, 0.15, height, "car_body", m.colour)  # on the sidewalk's curb
        n += 1
    return mb.build() if n else None


class _Joined:
    """Per-triangle attributes of two meshes as one array, indexed by the joint primitive ids."""

    def __init__(self, a: np.ndarray, b: np.ndarray) -> None:
        self.a, self.b, self.n = a, b, len(a)

    def __getitem__(self, idx) -> np.ndarray:
        idx = np.asarray(idx)
        out = np.empty(idx.shape + self.a.shape[1:], self.a.dtype)
        first = idx < self.n
        out[first] = self.a[idx[first]]
        out[~first] = self.b[idx[~first] - self.n]
        return out


@dataclass
class _JoinedMesh:
    material: _Joined
    colour: _Joined
    tangent: _Joined


class SceneWithMovers:
    """The town's scene and one frame's movers, cast as one: the nearer hit wins; primitive ids of the
    movers follow the town's, and their attributes are read through ``mesh`` as the town's are."""

    def __init__(self, town: Scene, movers: MeshArrays) -> None:
        self.town, self.movers = town, Scene(movers)
        self.mesh = _JoinedMesh(*(_Joined(getattr(town.mesh, k), getattr(movers, k))
                                  for k in ("material", "colour", "tangent")))
        self._n = len(town.mesh.triangles)

    def cast(self, origins: np.ndarray, dirs: np.ndarray) -> dict[str, np.ndarray]:
        a, b = self.town.cast(origins, dirs), self.movers.cast(origins, dirs)
        nearer = b["t"] < a["t"]
        return {"t": np.where(nearer, b["t"], a["t"]),
                "prim": np.where(nearer, b["prim"] + self._n, a["prim"]),
                "normal": np.where(nearer[:, None], b["normal"], a["normal"])}

    def occluded(self, origins: np.ndarray, dirs: np.ndarray) -> np.ndarray:
        return self.town.occluded(origins, dirs) | self.movers.occluded(origins, dirs)
