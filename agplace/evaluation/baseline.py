"""The geometric baseline (:mod:`agplace.baselines.geometric`) evaluated like a model: its recall rows,
per-query rows and tables on an evaluation's :class:`~agplace.evaluation.rows.Protocol`, and what it used."""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from agplace.baselines.geometric import (
    geometric_scores,
    grid_for,
    maptype_sets,
    resolve_lidar_to_vehicle,
    shift_summary,
)
from agplace.retrieval.metrics import RecallTable, recall_table_from_scores

from .request import EvalError, EvalRequest
from .rows import Protocol

GEO_SENSORS = "geometric"  # the sensors column of the baseline's table rows
GEO_USES = "LiDAR scan + heading (manifest yaw) vs tile edges; no camera, no training"


@dataclass
class BaselineResult:
    """rows: metrics.json rows; csv_rows: per-query rows; tables: {label: RecallTable}; info: what it used;
    scores: {label: [Nq, Nd] scores} (what :mod:`agplace.evaluation.fusion` fuses with the model's)."""

    rows: list[dict]
    csv_rows: list[list]
    tables: dict[str, RecallTable]
    info: dict
    scores: dict[str, np.ndarray] = field(default_factory=dict)


def lidar_offset(spec, source_root, frames=()):
    """``geo_lidar_offset`` (auto, none, or (forward, left) metres) -> (4x4 LiDAR-to-vehicle, one per frame of
    ``frames`` when they carry their sequence's calibration, or None; description)."""
    if isinstance(spec, str) and spec not in ("auto", "none"):
        try:
            spec = [float(v) for v in spec.split(",")]
        except ValueError:
            spec = None
        if spec is None or len(spec) != 2:
            raise EvalError("--geo-lidar-offset takes auto, none or FWD,LEFT (metres)")
    try:
        return resolve_lidar_to_vehicle(spec if isinstance(spec, str) else list(spec), source_root, frames)
    except (OSError, ValueError) as e:  # an unreadable calibration file
        raise EvalError(f"--geo-lidar-offset: {e}") from None


def mounting_record(to_pose, queries) -> list | dict | None:
    """The LiDAR mounting the baseline used, for metrics.json: one 4x4, {seq: 4x4} when each sequence had
    its own (a list with one per query), or None."""
    if to_pose is None:
        return None
    if isinstance(to_pose, list):
        return {f.seq: np.asarray(t).round(6).tolist() for f, t in zip(queries, to_pose)}
    return np.asarray(to_pose).round(6).tolist()


def table_rows(rows: list[dict]) -> list[dict]:
    """Rows as the text table shows them: the baseline's sensors column reads 'geometric'."""
    return [dict(r, drop=GEO_SENSORS) if r.get("method") == "geometric" else r for r in rows]


def check_baseline_drops(drops: list[str], log: Callable[[str], None] = print) -> None:
    """Explain the sensor drops that mean nothing to the baseline; an error when none is left."""
    if "image" in drops:
        log("note: the geometric baseline never reads the camera: --drop image is the same as none, "
            "reported once")
    if "lidar" in drops:
        log("note: --drop lidar skipped for the geometric baseline: it matches the LiDAR scan only, and with "
            "the LiDAR failing there is nothing to match")
    if drops == ["lidar"]:
        raise EvalError("--baseline geometric with only --drop lidar: nothing to evaluate (the baseline "
                        "needs the LiDAR)")


def geometric_rows(req: EvalRequest, proto: Protocol, labels: list[str], available: list[str], crop: int,
                   meta: dict, source_root, log: Callable[[str], None] = print) -> BaselineResult:
    """Score every query against every database tile with the baseline, for each label (a map type or
    'both'), and describe what it used (parameters, LiDAR offset, grid, best shifts, seconds)."""
    params = req.geometric
    to_pose, placed = lidar_offset(req.geo_lidar_offset, source_root, proto.queries)
    log(f"geometric baseline: LiDAR offset {placed}")
    try:
        grid = grid_for(meta, crop, params)
        t0 = time.time()
        res = geometric_scores(proto.queries, proto.db_items, labels, available, grid, params, req.progress,
                               log=log, lidar_to_vehicle=to_pose)
    except ValueError as e:
        raise EvalError(f"geometric baseline: {e}") from None
    seconds = time.time() - t0
    n = len(proto.queries)
    own_shift = {t: shift_summary(res.shifts[t][np.arange(n), np.arange(n)]) for t in res.shifts} \
        if proto.own_tiles else None
    rows, csv_rows, tables = [], [], {}
    for label, scores in res.scores.items():
        tab = recall_table_from_scores(scores, proto.q_xy, proto.d_xy, ks=proto.table_ks, thresholds=proto.thresholds)
        tables[label] = tab
        top1 = np.clip(tab.top1, 0, None)
        types = maptype_sets([label], available)[label]
        rows.append({"maptype": label, "maptypes": list(types), "method": "geometric", "drop": "none",
                     "sensors": "LiDAR + heading", "thresholds": proto.recall_fields(tab),
                     "best_shift_m": {"top1": {t: shift_summary(res.shifts[t][np.arange(n), top1]) for t in types}}})
        csv_rows += proto.csv_rows(tab, label, "none")
    info = {"name": "geometric", "uses": GEO_USES, "params": params.to_dict(), "lidar_offset": placed,
            "lidar_to_vehicle": mounting_record(to_pose, proto.queries),
            "grid": {"cell_m": grid.cell, "raster_cells": grid.n, "footprint_m": grid.footprint_m,
                     "footprint_px": grid.crop, "search_m_used": grid.search_m, "search_cells": grid.search_cells,
                     "metres_per_pixel": grid.mpp},
            "fusion": "both = mean of the per-type NCC scores",
            "best_shift_m": {"top1": {r["maptype"]: r["best_shift_m"]["top1"] for r in rows}, "own_tile": own_shift,
                             "what": "magnitude of the best shift (metres) of each query's top-1 tile per label "
                                     "and map type, and of its own tile (frames database)"},
            "seconds": round(seconds, 1)}
    return BaselineResult(rows, csv_rows, tables, info, res.scores)
