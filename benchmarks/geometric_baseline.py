"""Speed of the non-learned geometric baseline (agplace.baselines.geometric) on an AG dataset split: LiDAR
loading + rasters, tile edge images per map type, the [Nq, Nd] score matrix per map type (every pair and
shift), the recall tables; with the recall it reaches. Writes JSON.

    python benchmarks/geometric_baseline.py [--data data/synthtown-demo-ag] [--split test] [--threads N]
        [--out benchmarks/results/geometric_baseline.json]

The load average is recorded before and after: on a shared machine the wall times are only comparable
between runs with similar loads.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import numpy as np
import torch

from agplace.baselines.geometric import (
    GeometricParams,
    frame_rasters,
    grid_for,
    resolve_lidar_to_vehicle,
    score_matrix,
    tile_edges,
)
from agplace.data import load_ag_dataset
from agplace.retrieval import chance_recall, recall_table_from_scores


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", type=Path, default=ROOT / "data/synthtown-demo-ag")
    ap.add_argument("--split", default="test")
    ap.add_argument("--crop", type=int, default=256, help="footprint in tile pixels (data.tile_crop)")
    ap.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's)")
    ap.add_argument("--out", type=Path, default=ROOT / "benchmarks/results/geometric_baseline.json")
    args = ap.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    params = GeometricParams()
    load0 = os.getloadavg()
    ds = load_ag_dataset(args.data, val_ratio=0.1)
    frames = ds.split(args.split)
    grid = grid_for(ds.meta, args.crop, params)
    to_pose, placed = resolve_lidar_to_vehicle("auto", ds.meta.get("source_root"), frames)
    xy = np.array([f.xy for f in frames])
    times, recall = {}, {}
    t0 = time.perf_counter()
    rasters = frame_rasters(frames, grid, params, lidar_to_vehicle=to_pose)
    times["lidar_load_and_raster_s"] = time.perf_counter() - t0
    scores = {}
    for t in ds.maptypes:
        t0 = time.perf_counter()
        edges = tile_edges(frames, t, grid, params)
        times[f"{t}_edges_s"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        scores[t], _ = score_matrix(rasters, edges, grid, params.shift_penalty)
        times[f"{t}_score_matrix_s"] = time.perf_counter() - t0
    if len(ds.maptypes) > 1:
        scores["both"] = np.mean([scores[t] for t in ds.maptypes], axis=0)
    t0 = time.perf_counter()
    for label, s in scores.items():
        tab = recall_table_from_scores(s, xy, xy, ks=(1, 5, 10), thresholds=(10, 25))
        recall[label] = {f"{th:g}": {f"R@{k}": r.recall[k] for k in (1, 5, 10)} for th, r in tab.results.items()}
    times["recall_tables_s"] = time.perf_counter() - t0
    times["total_s"] = sum(times.values())
    n = len(frames)
    result = {
        "dataset": str(args.data), "split": args.split, "queries": n, "database": n, "maptypes": ds.maptypes,
        "pairs_per_maptype": n * n, "shifts_per_pair": (2 * grid.search_cells + 1) ** 2,
        "params": params.to_dict(), "cell_m": grid.cell, "raster_cells": grid.n, "edge_cells": grid.m,
        "lidar_offset": placed, "torch_threads": torch.get_num_threads(), "cpu_count": os.cpu_count(),
        "load_average_before": load0, "load_average_after": os.getloadavg(),
        "python": platform.python_version(), "torch": torch.__version__, "machine": platform.machine(),
        "seconds": {k: round(v, 2) for k, v in times.items()},
        "recall": recall, "chance": {f"{th:g}": chance_recall(xy, xy, (1, 5, 10), th) for th in (10, 25)},
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2) + "\n")
    print(json.dumps({k: result[k] for k in ("queries", "seconds", "torch_threads", "load_average_before")}))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
