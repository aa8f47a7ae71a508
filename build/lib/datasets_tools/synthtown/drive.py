"""Drives through the town: routes on the road graph, smoothed into lane-keeping trajectories.

Sequence 0 is a random tour, sequence 1 drives it backwards (the same streets in the opposite
direction), later sequences start on streets already driven and prefer new ones, so a test split holds
both revisited and unseen places. Each drive has its own lighting and its own parked cars.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .shading import Lighting
from .world import LANE_OFFSET, World

CONDITIONS = (
    Lighting("morning", 105.0, 22.0, (1.00, 0.88, 0.74), direct=0.85, ambient=0.36),
    Lighting("noon", 185.0, 58.0, (1.00, 1.00, 0.96), direct=0.90, ambient=0.36),
    Lighting("overcast", 230.0, 40.0, (0.80, 0.82, 0.86), direct=0.35, ambient=0.62),
    Lighting("evening", 282.0, 13.0, (1.00, 0.74, 0.52), direct=0.80, ambient=0.33),
)
AERIAL_LIGHTING = Lighting("aerial", 160.0, 52.0, (1.00, 0.98, 0.94), direct=0.85, ambient=0.40)


@dataclass
class Drive:
    """One sequence: ``xy`` [F, 2] vehicle positions (local frame), ``yaw`` [F] (0 = east, CCW),
    ``distance`` [F] metres along the route, the edges driven, its lighting and parked-car seed."""

    index: int
    xy: np.ndarray
    yaw: np.ndarray
    distance: np.ndarray
    edges: list[tuple[int, bool]]
    lighting: Lighting
    cars_seed: int

    @property
    def length_m(self) -> float:
        return float(self.distance[-1] - self.distance[0]) if len(self.distance) else 0.0


def _walk(world: World, start: int, length: float, visits: np.ndarray, rng: np.random.Generator,
          first_edge: int | None = None) -> list[tuple[int, bool]]:
    """A random walk without U-turns preferring little-driven edges; [(edge index, a->b?)]."""
    route: list[tuple[int, bool]] = []
    node, prev_edge, total = start, None, 0.0
    while total < length:
        options = [(e, other) for e, other in world.adjacency[node] if e != prev_edge] or world.adjacency[node]
        if first_edge is not None and not route:
            options = [o for o in options if o[0] == first_edge] or options
        weights = np.array([1.0 / (1.0 + visits[e]) ** 2 for e, _ in options])
        e, other = options[rng.choice(len(options), p=weights / weights.sum())]
        route.append((e, world.edges[e].a == node))
        visits[e] += 1
        total += world.edges[e].length
        node, prev_edge = other, e
    return route


def _centreline(world: World, route: list[tuple[int, bool]]) -> np.ndarray:
    parts = []
    for e, forward in route:
        pts = world.edges[e].points
        parts.append(pts if forward else pts[::-1])
    line = np.concatenate([parts[0]] + [p[1:] for p in parts[1:]])
    return line


def _trajectory(line: np.ndarray, spacing: float, rng: np.random.Generator):
    """Densify, round the corners (moving average over ~12 m), keep right, sample frames."""
    seg = np.linalg.norm(np.diff(line, axis=0), axis=1)
    cum = np.concatenate([[0], np.cumsum(seg)])
    s = np.arange(0, cum[-1], 0.5)
    dense = np.stack([np.interp(s, cum, line[:, 0]), np.interp(s, cum, line[:, 1])], 1)
    win = 25
    pad = np.concatenate([np.repeat(dense[:1], win // 2, 0), dense, np.repeat(dense[-1:], win // 2, 0)])
    kernel = np.ones(win) / win
    smooth = np.stack([np.convolve(pad[:, i], kernel, mode="valid") for i in (0, 1)], 1)
    tan = np.gradient(smooth, axis=0)
    tan /= np.linalg.norm(tan, axis=1, keepdims=True) + 1e-12
    right = np.stack([tan[:, 1], -tan[:, 0]], 1)
    lane = smooth + right * LANE_OFFSET
    lseg = np.linalg.norm(np.diff(lane, axis=0), axis=1)
    lcum = np.concatenate([[0], np.cumsum(lseg)])
    # frames at a jittered spacing, leaving the first and last few metres (the smoothing's edge effects)
    samples = [5.0]
    while samples[-1] + spacing * 1.15 < lcum[-1] - 5.0:
        samples.append(samples[-1] + spacing * rng.uniform(0.85, 1.15))
    samples = np.array(samples)
    xy = np.stack([np.interp(samples, lcum, lane[:, 0]), np.interp(samples, lcum, lane[:, 1])], 1)
    tx = np.interp(samples, lcum, tan[:, 0])
    ty = np.interp(samples, lcum, tan[:, 1])
    return xy, np.arctan2(ty, tx), samples


def plan_drives(world: World, n_sequences: int, route_m: float, spacing: float, seed: int) -> list[Drive]:
    rng = np.random.default_rng([seed, 4])
    visits = np.zeros(len(world.edges))
    drives: list[Drive] = []
    routes: list[list[tuple[int, bool]]] = []
    for i in range(n_sequences):
        if i == 1:
            route = [(e, not fwd) for e, fwd in reversed(routes[0])]
        else:
            if i == 0:
                start = int(rng.integers(len(world.nodes)))
            else:  # begin on a street already driven, then prefer new ones
                e0, fwd0 = routes[int(rng.integers(len(routes)))][0]
                start = world.edges[e0].a if fwd0 else world.edges[e0].b
            route = _walk(world, start, route_m, visits, rng)
        routes.append(route)
        xy, yaw, dist = _trajectory(_centreline(world, route), spacing, rng)
        drives.append(Drive(i, xy, yaw, dist, route, CONDITIONS[i % len(CONDITIONS)],
                            cars_seed=seed * 1000 + 10 + i))
    return drives
