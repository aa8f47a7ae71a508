"""Retrieval that ends in a position: a model's top-K tiles re-ranked by the geometric check, which also
says where in the tile the vehicle is.

A descriptor search ranks tiles; a vehicle needs a position. For each query, the model's top ``k`` tiles
are matched against the query's LiDAR raster with the geometric baseline's NCC over every shift of up to
``search_m`` metres east and north (:func:`agplace.baselines.geometric.ncc_surfaces`; for a grid database
half its stride, so the shift reaches from any grid point to the place between it and its neighbours).
Each map type's NCC surface is averaged over the label's map types, a small prior against large shifts
(``penalty`` per metre) is subtracted, and the tiles are re-ordered by their best score; the ranking
below the top ``k`` stays the model's. The estimated position is the top-1 tile's centre plus its best
shift; without re-ranking it is the top-1 tile's centre (:func:`position_errors`).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from tqdm import tqdm

from agplace.baselines.geometric import GeometricParams, Grid, frame_rasters, ncc_surfaces, tile_edges
from agplace.common.conditions import RERANK_SUFFIX, RERANKED, method_suffix
from agplace.retrieval.metrics import recall_table_from_ranking

from .report import SENSORS

QUERY_CHUNK = 32
"""Queries whose K pairs are correlated together (K x 128 x 128 float32 edge windows each)."""


@dataclass
class Reranked:
    """order [Nq, depth] database indices best first (the top ``k`` re-ordered, the rest as the model
    ranked them); position [Nq, 2] estimated metric position; shift [Nq, 2] metres east, north of the
    top-1 placement from its tile's centre; score [Nq] its NCC score."""

    order: np.ndarray
    position: np.ndarray
    shift: np.ndarray
    score: np.ndarray


def position_errors(estimate: np.ndarray, truth: np.ndarray) -> dict:
    """{"median_m", "p90_m", "mean_m", "n"} of the distances [N] between estimated and true positions."""
    ok = np.all(np.isfinite(estimate), axis=1)
    err = np.linalg.norm(estimate[ok] - truth[ok], axis=1)
    if not len(err):
        return {"median_m": float("nan"), "p90_m": float("nan"), "mean_m": float("nan"), "n": 0}
    return {"median_m": round(float(np.median(err)), 3), "p90_m": round(float(np.percentile(err, 90)), 3),
            "mean_m": round(float(err.mean()), 3), "n": len(err)}


def rerank_geometric(queries: Sequence, db_items: Sequence, ranking: np.ndarray, maptypes: Sequence[str],
                     grid: Grid, params: GeometricParams, k: int, lidar_to_vehicle: np.ndarray | None = None,
                     rasters: np.ndarray | None = None, progress: bool = False) -> Reranked:
    """Re-rank the first ``k`` entries of ``ranking`` [Nq, depth] (database indices, best first, -1 =
    missing) by the geometric score averaged over ``maptypes``; queries are frames with LiDAR and yaw, the
    database items anything with ``tiles`` and ``xy``. ``rasters`` [Nq, n, n]: the queries' rasters when
    already made (:func:`agplace.baselines.geometric.frame_rasters`)."""
    ranking = np.asarray(ranking, np.int64)
    nq = len(queries)
    if ranking.shape[0] != nq:
        raise ValueError(f"ranking has {ranking.shape[0]} rows for {nq} queries")
    k = max(1, min(int(k), ranking.shape[1]))
    top = ranking[:, :k]
    if rasters is None:
        rasters = frame_rasters(queries, grid, params, progress, desc="LiDAR rasters (re-rank)",
                                lidar_to_vehicle=lidar_to_vehicle)
    uniq = np.unique(top[top >= 0])
    slot = np.searchsorted(uniq, np.clip(top, 0, None))  # [Nq, k] rows of the unique tiles' edge images
    edges = {t: tile_edges([db_items[j] for j in uniq], t, grid, params, progress,
                           desc=f"{t} edges (re-rank)")
             for t in maptypes}
    penalty = grid.penalty(params.shift_penalty).numpy().astype(np.float32)
    side = 2 * grid.search_cells + 1
    best = np.full((nq, k), -np.inf, np.float32)
    arg = np.zeros((nq, k), np.int64)
    for a in tqdm(range(0, nq, QUERY_CHUNK), desc="geometric re-rank", disable=not progress, leave=False):
        b = min(nq, a + QUERY_CHUNK)
        rep = np.repeat(rasters[a:b], k, axis=0)
        surf = sum(ncc_surfaces(rep, edges[t][slot[a:b].ravel()], grid) for t in maptypes) / len(maptypes)
        flat = (surf - penalty).reshape(b - a, k, side * side)
        arg[a:b] = flat.argmax(axis=2)
        best[a:b] = np.take_along_axis(flat, arg[a:b, :, None], axis=2)[:, :, 0]
    best[top < 0] = -np.inf
    new = np.argsort(-best, axis=1, kind="stable")  # ties keep the model's order
    order = ranking.copy()
    order[:, :k] = np.take_along_axis(top, new, axis=1)
    first = new[:, 0]
    rows = np.arange(nq)
    shift = grid.shift_metres(arg[rows, first] // side, arg[rows, first] % side).astype(np.float64)
    d_xy = np.array([it.xy for it in db_items], np.float64).reshape(-1, 2)
    position = np.full((nq, 2), np.nan)
    ok = order[:, 0] >= 0
    position[ok] = d_xy[order[ok, 0]] + shift[ok]
    return Reranked(order, position, shift, best[rows, first])



def rerank_search_m(database: str, grid_stride: float | None, built_stride: float | None,
                    requested: float | None, default: float) -> float:
    """The re-ranking's shift search: as asked, else half the grid's (effective) stride on a grid database
    (from any grid point to the place half-way to its neighbours), else the baseline's ``default``."""
    if requested is not None:
        return float(requested)
    stride = grid_stride or built_stride
    return 0.5 * float(stride) if database == "grid" and stride else float(default)


def reranked_rows(proto, tables: dict, sets: dict, drops: Sequence[str], grid: Grid, params: GeometricParams,
                  k: int, lidar_to_vehicle: np.ndarray | None, progress: bool, log) -> tuple[list, list, dict]:
    """(metrics rows, per-query CSV rows, {(label, drop): RecallTable}) of every model table ``tables``
    {(label, drop): RecallTable} re-ranked by the geometric check; the LiDAR-failing rows have nothing to
    check and are left out (said in ``log``)."""
    if "lidar" in drops:
        log("note: re-ranking skips the LiDAR-failing rows: the geometric check matches the LiDAR scan")
    rasters = frame_rasters(proto.queries, grid, params, progress, desc="LiDAR rasters (re-rank)",
                            lidar_to_vehicle=lidar_to_vehicle)
    rows, csv_rows, out = [], [], {}
    info = {"k": int(k), "search_m": round(grid.search_m, 3), "penalty_per_m": params.shift_penalty}
    for (label, drop), tab in tables.items():
        if drop == "lidar":
            continue
        rr = rerank_geometric(proto.queries, proto.db_items, tab.topk, sets[label], grid, params, k,
                              lidar_to_vehicle, rasters, progress)
        new = recall_table_from_ranking(rr.order, proto.q_xy, proto.d_xy, tab.ks, tab.thresholds, tab.backend,
                                        tab.index)
        out[(label, drop)] = new
        rows.append({"maptype": label, "maptypes": list(sets[label]), "drop": drop, "method": RERANKED,
                     "rerank": info, "thresholds": proto.recall_fields(new),
                     "position_error_m": position_errors(rr.position, proto.q_xy)})
        csv_rows += proto.csv_rows(new, label, f"{drop}{RERANK_SUFFIX}")
    return rows, csv_rows, out


def centre_position_error(tab, proto) -> dict:
    """The position error of a plain retrieval: the top-1 tile's centre taken as the position."""
    est = np.full((len(tab.top1), 2), np.nan)
    ok = tab.top1 >= 0
    est[ok] = proto.d_xy[tab.top1[ok]]
    return position_errors(est, proto.q_xy)


def position_lines(rows: Sequence[dict]) -> str:
    """One text line per row with a position error: median and 90th percentile in metres."""
    lines = [("position error (metres from the true position: median / 90th percentile; "
              "a plain row takes the "
              "top-1 tile's centre, a re-ranked row (+rr) that centre plus the geometric shift)")]
    for r in rows:
        pe = r.get("position_error_m")
        if pe:
            name = SENSORS.get(r["drop"], r["drop"]) + method_suffix(r)
            lines.append(f"  {r['maptype']:<10} {name:<18} {pe['median_m']:7.2f} / {pe['p90_m']:7.2f}")
    return "\n".join(lines)
