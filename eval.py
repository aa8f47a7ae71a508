"""Evaluate a trained AGPlace checkpoint: recall tables, sensor failure, map types, plots.

    python eval.py --config configs/synthtown.yaml --ckpt runs/synthtown/.../best.ckpt \
        [--split test] [--maptype satellite roadmap both] [--drop none image lidar] \
        [--thresholds 5 10 25] [--database frames|grid] [--out DIR]
    python eval.py --baseline geometric --config configs/synthtown.yaml --data.root DIR [--split test] ...

Ground queries of the split (camera + LiDAR, or one of them failing: ``--drop image`` zeroes the
camera, ``--drop lidar`` empties the cloud, the paper's Table 2) are searched among aerial descriptors
(``--maptype``: one map type's encoder, or ``both`` for the fused satellite + road map descriptor, Table 6)
of the database: the tiles at the split's own frames (``frames``, as in the paper) or the regular grid
the dataset was built with (``grid``, deployment style). Several map types and drops in one call share
the descriptor extraction. A query is found at K when one of its top-K tiles lies within the threshold
(25 m in the paper); queries without any database entry that close are left out and counted.

``--tta dihedral`` describes each north-up cloud and each tile under the 8 symmetries of the square
(quarter turns, with and without a mirror; the transforms ``data.augment_symmetry`` trains with) and joins
the descriptors, so a pair's score is the mean of its 8 scores: test-time augmentation, 8x the extraction
time (agplace.evaluation.extract).

``--baseline geometric`` evaluates the non-learned geometric baseline (agplace.baselines.geometric: a LiDAR
occupancy raster, rotated north-up with the manifest's heading, matched against each tile's edges by
normalised cross-correlation over small shifts) on the same queries and database. Without ``--ckpt`` it
is evaluated alone and needs only the config's data section; with ``--ckpt`` its rows join the model's
table. It reads no camera (``--drop image`` is the same as ``none``) and has nothing to match without
the LiDAR (``--drop lidar`` is skipped).

Config overrides (``--data.val_ratio 0.2``, ``--model.voxel_size 0.5`` ...) are passed on as train.py
takes them; they must leave the model the checkpoint was trained as.

Writes into --out (default: reports/<checkpoint run>/<split>-<database>): metrics.json, per_query.csv,
recall_curve.png, retrieval_examples.png, embedding.png (t-SNE or PCA of one drive's descriptors
coloured by frame index, the paper's Figure 6), table.txt. The baseline alone writes the same but
embedding.png (default: reports/geometric-<dataset>/<split>-<database>); next to a checkpoint it adds
its rows to table.txt, metrics.json (``baseline``, ``baseline_results``) and recall_curve.png, and its
per-query ranks to per_query_geometric.csv.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
import torch
from torch.utils.data import DataLoader

from agplace.baselines.geometric import (
    EDGE_MODES,
    RASTER_MODES,
    GeometricParams,
    geometric_scores,
    grid_for,
    maptype_sets,
    resolve_lidar_to_pose,
    shift_summary,
)
from agplace.data import DatasetError, GroundDataset, SampleError, TileDataset, collate, error_line, load_grid
from agplace.evaluation import (
    DescriptorIndex,
    average_recall_over_pairs,
    chance_recall,
    recall_table_from_index,
    recall_table_from_scores,
)
from agplace.evaluation.checkpoint import CheckpointMismatch, build_from_config, load_weights
from agplace.evaluation.extract import DROPS, TTA_SYMMETRIES, aerial_descriptors, fuse_aerial, ground_descriptors
from agplace.evaluation.plots import embed_2d, embedding_plot, recall_curve, retrieval_examples
from agplace.evaluation.report import SENSORS, git_state, recall_table_text, write_json, write_per_query_csv
from agplace.evaluation.retrieval import INDEXES, check_index
from agplace.common.files import atomic_write_text

ROOT = Path(__file__).resolve().parent
CURVE_K = 25  # recall_curve.png: K = 1..25


OVERRIDE_PREFIXES = ("--data.", "--model.", "--seed_everything")


def _number(text: str) -> bool:
    """Whether a command-line word is a number (``--data.batch_size -4``: a value, not an option)."""
    try:
        float(text)
    except ValueError:
        return False
    return True


class _OneLineParser(argparse.ArgumentParser):
    """A mistake on the command line is one line (not the whole usage) and exit status 2."""

    def error(self, message: str):
        self.exit(2, f"{self.prog}: error: {message} (`{self.prog} --help` lists the options)\n")


def parse_args(argv=None) -> tuple[argparse.Namespace, list[str]]:
    """(options, config overrides): ``--data.*`` / ``--model.*`` arguments go to the config, as in train.py."""
    p = _OneLineParser(prog="eval.py", description=__doc__.split("\n\n")[0], epilog=__doc__.split("\n\n", 2)[2],
                       formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--config", action="append", required=True,
                   help="the training config(s) (repeat for override files, as with train.py)")
    p.add_argument("--ckpt", type=Path, default=None,
                   help="checkpoint written by train.py (optional with --baseline: the baseline alone)")
    p.add_argument("--baseline", choices=("geometric",), default=None,
                   help="also (or, without --ckpt, only) evaluate this non-learned baseline")
    p.add_argument("--split", default="test", choices=("test", "val", "train"), help="query split (default: test)")
    p.add_argument("--maptype", nargs="+", default=None,
                   help="map type(s) of the database descriptor: a map type, or 'both' for the fused one "
                        "(default: both when the model has several, else its only one)")
    p.add_argument("--drop", nargs="+", default=["none"], choices=DROPS,
                   help="sensor failure: none, image (camera zeroed), lidar (empty cloud); several allowed")
    p.add_argument("--tta", default="none", choices=tuple(TTA_SYMMETRIES),
                   help="test-time symmetries: none, or dihedral (each north-up cloud and each tile described "
                        "under the 8 symmetries of the square and the descriptors joined, 8x the extraction "
                        "time; for models trained with data.augment_symmetry; default: none)")
    p.add_argument("--thresholds", nargs="+", type=float, default=[25.0],
                   help="positive distances in metres (default: 25); tables and plots use the largest")
    p.add_argument("--ks", nargs="+", type=int, default=[1, 5, 10], help="K of recall@K (default: 1 5 10)")
    p.add_argument("--database", default="frames", choices=("frames", "grid"),
                   help="frames: tiles at the split's frames (paper); grid: the dataset's regular grid")
    p.add_argument("--out", type=Path, default=None, help="report folder")
    p.add_argument("--data-root", default=None, help="the AG dataset, when not at the config's data.root")
    p.add_argument("--batch-size", type=int, default=None, help="extraction batch (default: data.eval_batch_size)")
    p.add_argument("--num-workers", type=int, default=None, help="loader workers (default: the config's)")
    p.add_argument("--device", default="auto", help="auto (CUDA when present), cpu, cuda, cuda:1 ...")
    p.add_argument("--backend", default="auto", choices=("auto", "faiss", "torch"), help="descriptor search")
    p.add_argument("--index", default="flat", choices=INDEXES,
                   help="faiss index: flat (exact, default) or an approximate one for large databases: hnsw "
                        "(graph), ivf (inverted lists of exact vectors, ~4 sqrt(N) lists, the nearest --nprobe "
                        "visited), ivfpq (inverted lists of product-quantised codes); each database is indexed "
                        "once and searched for every --drop")
    p.add_argument("--nprobe", type=int, default=None,
                   help="lists visited per query by --index ivf / ivfpq (default: ~sqrt(lists) for ivf, 16 for "
                        "ivfpq; as many as there are lists is an exact search)")
    p.add_argument("--nlist", type=int, default=None,
                   help="lists of --index ivf (default: ~4 sqrt(database), at most database / 39; below 78 tiles "
                        "the exact flat index is used instead, with a warning)")
    p.add_argument("--examples", type=int, default=6, help="queries shown in retrieval_examples.png")
    p.add_argument("--embedding", default="tsne", choices=("tsne", "pca"), help="method of embedding.png")
    p.add_argument("--embedding-seq", default=None, help="drive of embedding.png (default: the split's longest)")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    g = p.add_argument_group("geometric baseline (agplace.baselines.geometric)")
    d = GeometricParams()
    g.add_argument("--geo-search", type=float, default=d.search_m, metavar="M",
                   help="shift search, +- metres east and north, 0 = none (default: %(default)s)")
    g.add_argument("--geo-penalty", type=float, default=d.shift_penalty, metavar="P",
                   help="score = max over shifts of NCC - P x shift in metres (default: %(default)s)")
    g.add_argument("--geo-downsample", type=int, default=d.downsample, metavar="N",
                   help="raster cell = N tile pixels (default: %(default)s)")
    g.add_argument("--geo-z", type=float, nargs=2, default=(d.z_min, d.z_max), metavar=("MIN", "MAX"),
                   help="height band above the ground, metres (default: %(default)s)")
    g.add_argument("--geo-raster", choices=RASTER_MODES, default=d.raster, help="raster (default: %(default)s)")
    g.add_argument("--geo-edge", choices=EDGE_MODES, default=d.edge, help="tile edges (default: %(default)s)")
    g.add_argument("--geo-lidar-offset", default="auto", metavar="auto|none|FWD,LEFT",
                   help="where the LiDAR sits relative to the GNSS position the tiles are centred on: auto (the "
                        "KITTI-360 calibration of the raw log, when it has one), none, or metres forward,left "
                        "(default: %(default)s)")
    args, rest = p.parse_known_args(argv)
    try:
        check_index(args.backend, args.index)
    except ValueError as e:
        p.error(f"--backend {args.backend} --index {args.index}: {e}")
    for name in ("nprobe", "nlist"):
        if getattr(args, name) is not None and getattr(args, name) < 1:
            p.error(f"--{name} must be >= 1, got {getattr(args, name)}")
    if args.nlist is not None and args.index != "ivf":
        p.error(f"--nlist is a parameter of --index ivf, not {args.index}")
    if args.ckpt is None and args.baseline is None:
        p.error("--ckpt is required (or --baseline geometric to evaluate the non-learned baseline alone)")
    bad = [a for a in rest if a.startswith("-") and not a.startswith(OVERRIDE_PREFIXES) and not _number(a)]
    if bad:
        p.error(f"unrecognized arguments: {' '.join(bad)} (config overrides must start with "
                f"{', '.join(OVERRIDE_PREFIXES)})")
    return args, rest


def _device(name: str) -> torch.device:
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    dev = torch.device(name)
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise SystemExit(f"--device {name}: CUDA is not available on this machine")
    return dev


def _maptype_sets(requested: list[str] | None, model_types: tuple[str, ...], data_types: list[str],
                  meta_path: Path) -> dict[str, tuple[str, ...]]:
    """Label -> map types fused for it ('both' = every map type of the model)."""
    if requested is None:
        requested = ["both"] if len(model_types) > 1 else [model_types[0]]
    sets = {}
    for r in requested:
        types = tuple(model_types) if r == "both" else (r,)
        if r == "both" and len(model_types) < 2:
            raise SystemExit(f"--maptype both: the model has one aerial encoder only ({model_types[0]})")
        for m in types:
            if m not in model_types:
                raise SystemExit(f"--maptype {r}: the model has no aerial encoder for {m!r} (it has "
                                 f"{list(model_types)})")
            if m not in data_types:
                raise SystemExit(f"--maptype {r}: {meta_path} has no {m!r} tiles loaded (it has {data_types}; "
                                 "see also the config's data.maptypes)")
        sets[r] = types
    return sets


def _loader(ds, batch_size: int, workers: int) -> DataLoader:
    return DataLoader(ds, batch_size=batch_size, shuffle=False, collate_fn=collate, num_workers=workers)


def _database(args, ds, queries: list) -> list:
    """The database items: the split's own frames (``frames``) or the dataset's grid (``grid``)."""
    if args.database != "grid":
        return queries
    try:
        return load_grid(ds)
    except ValueError as e:
        raise SystemExit(f"error: {e}") from None


def _model_selection(ckpt_info: dict, val_ratio: float) -> dict:
    """How the checkpoint was chosen (ModelCheckpoint's monitor and best score): agplace selects on a
    validation split carved from the training frames, never on the test split."""
    out = {"val_ratio": val_ratio, "split_used": "val (last fraction of each drive's training frames)"}
    for state in (ckpt_info.get("callbacks") or {}).values():
        if isinstance(state, dict) and state.get("monitor"):
            score = state.get("best_model_score")
            out.update(monitor=state["monitor"], best_score=None if score is None else float(score))
            break
    return out


def _default_out(ckpt: Path, split: str, database: str) -> Path:
    # runs/<name>/logs/version_0/checkpoints/best.ckpt -> reports/<name>-<ckpt stem>/<split>-<database>
    parts = ckpt.resolve().parts
    run = parts[parts.index("runs") + 1] if "runs" in parts[:-1] else ckpt.resolve().parent.name
    return ROOT / "reports" / f"{run}-{ckpt.stem}" / f"{split}-{database}"


def _load(args, overrides: list[str]):
    """(module on its device, setup data module, checkpoint info) or SystemExit with a clear message."""
    try:
        module, dm = build_from_config(args.config, overrides)
        ckpt_info = load_weights(module, args.ckpt, args.config)
        dm.setup("test")
    except (CheckpointMismatch, FileNotFoundError, ValueError) as e:  # DatasetError names file + problem
        raise SystemExit(f"error: {e}") from None
    device = _device(args.device)
    module.to(device).eval()
    return module, dm, ckpt_info


def _score(args, module, aerial: dict, ground: dict, sets: dict, queries, q_xy, d_xy, q_seq, thresholds, ks,
           table_ks) -> tuple[list, list, dict]:
    """Recall of every (map type, drop): (metrics rows, per-query CSV rows, {(label, drop): RecallTable})."""
    rows, csv_rows, tables = [], [], {}
    main_t = thresholds[-1]
    for label, types in sets.items():
        db_desc = fuse_aerial(module, aerial, types)
        try:  # once per database, searched for every drop
            db_index = DescriptorIndex(db_desc, args.index, args.backend, nprobe=args.nprobe, nlist=args.nlist)
        except ValueError as e:  # an --nlist larger than the database
            raise SystemExit(f"error: --index {args.index}: {e}") from None
        for drop in args.drop:
            tab = recall_table_from_index(ground[drop], db_index, q_xy, d_xy, ks=table_ks, thresholds=thresholds)
            tables[(label, drop)] = tab
            row = {"maptype": label, "maptypes": list(types), "drop": drop, "search": db_index.params(),
                   "thresholds": {}}
            for t, r in tab.results.items():
                row["thresholds"][f"{t:g}"] = {"recall": {k: r.recall[k] for k in ks}, "R@1%": r.recall_at_1_percent,
                                               "queries": r.queries, "without_positive": r.without_positive}
            if args.database == "frames" and len(set(q_seq)) > 1:
                row["cross_drive"] = average_recall_over_pairs(ground[drop], db_desc, q_xy, d_xy, q_seq, q_seq,
                                                               threshold=main_t, backend=args.backend)
            rows.append(row)
            for i, f in enumerate(queries):
                csv_rows.append([label, drop, f.seq, f.frame, f"{f.xy[0]:.3f}", f"{f.xy[1]:.3f}",
                                 *(int(tab.results[t].first_match_rank[i]) for t in thresholds),
                                 int(tab.top1[i]), f"{tab.top1_distance[i]:.2f}", f"{tab.nearest_distance[i]:.2f}"])
    return rows, csv_rows, tables


def _examples(tab, queries, db_items, q_xy, d_xy, maptype: str, n: int, threshold: float) -> list[dict]:
    """Evenly spaced queries with their top-5 tiles (path, metres from the query) for the examples figure."""
    picks = np.unique(np.linspace(0, len(queries) - 1, max(1, min(n, len(queries)))).round().astype(int))
    out = []
    for i in picks:
        f = queries[i]
        rank = int(tab.results[threshold].first_match_rank[i])
        top = [(db_items[j].tiles[maptype], float(np.linalg.norm(q_xy[i] - d_xy[j]))) for j in tab.topk[i, :5] if j >= 0]
        out.append({"image": f.image, "lidar": f.lidar, "top": top,
                    "label": f"{f.seq} #{f.frame} (rank {rank or '>' + str(tab.depth)})"})
    return out


# ---------------------------------------------------------------------------------- geometric baseline

GEO_SENSORS = "geometric"  # the sensors column of the baseline's table rows
GEO_USES = "LiDAR scan + heading (manifest yaw) vs tile edges; no camera, no training"


def _geometric_params(args) -> GeometricParams:
    try:
        return GeometricParams(z_min=args.geo_z[0], z_max=args.geo_z[1], downsample=args.geo_downsample,
                               search_m=args.geo_search, shift_penalty=args.geo_penalty, raster=args.geo_raster,
                               edge=args.geo_edge)
    except ValueError as e:
        raise SystemExit(f"error: geometric baseline: {e}") from None


def _lidar_offset(spec: str, source_root):
    """--geo-lidar-offset -> (4x4 LiDAR-to-pose transform or None, description)."""
    if spec not in ("auto", "none"):
        try:
            spec = [float(v) for v in spec.split(",")]
        except ValueError:
            spec = None
        if spec is None or len(spec) != 2:
            raise SystemExit("error: --geo-lidar-offset takes auto, none or FWD,LEFT (metres)")
    try:
        return resolve_lidar_to_pose(spec, source_root)
    except (OSError, ValueError) as e:  # an unreadable calibration file
        raise SystemExit(f"error: --geo-lidar-offset: {e}") from None


def _yaml_section(value, base: Path, what: str) -> dict:
    """A config's ``data`` entry: a mapping, a class_path/init_args mapping, or a path to a YAML file."""
    import yaml

    if isinstance(value, str):
        path = next((q for q in (base / value, Path(value)) if q.is_file()), None)
        if path is None:
            raise SystemExit(f"error: {what}: {value} not found")
        value = yaml.safe_load(path.read_text()) or {}
    if not isinstance(value, dict):
        raise SystemExit(f"error: {what}: expected a mapping, got {type(value).__name__}")
    return dict(value.get("init_args", {})) if "class_path" in value else dict(value)


def _data_config(configs: list[str], overrides: list[str]) -> dict:
    """The merged ``data`` section of the training config(s) with ``--data.*`` overrides applied (the
    baseline needs no model, so ``--model.*`` overrides are ignored)."""
    import yaml

    data: dict = {}
    for c in configs:
        path = Path(c)
        if not path.is_file():
            raise SystemExit(f"error: {c}: config file not found")
        cfg = yaml.safe_load(path.read_text()) or {}
        if "data" in cfg:
            data.update(_yaml_section(cfg["data"], path.parent, f"{c}: data"))
    i = 0
    while i < len(overrides):
        arg = overrides[i]
        if "=" in arg:
            key, value = arg.split("=", 1)
            i += 1
        else:
            key, value = arg, overrides[i + 1] if i + 1 < len(overrides) else None
            i += 2
        if key.startswith("--data."):
            if value is None:
                raise SystemExit(f"error: {key} needs a value")
            data[key[len("--data."):]] = yaml.safe_load(value)
    return data


def _baseline_data(args, overrides: list[str]):
    """The config's data module, set up (no model is built)."""
    from agplace.data import AGDataModule

    cfg = _data_config(args.config, overrides)
    if "root" not in cfg:
        raise SystemExit(f"error: {', '.join(args.config)}: no data.root (pass --data.root DIR)")
    try:
        dm = AGDataModule(**cfg)
        dm.setup("test")
    except TypeError as e:
        raise SystemExit(f"error: {', '.join(args.config)}: data section: {e}") from None
    except (FileNotFoundError, ValueError) as e:
        raise SystemExit(f"error: {e}") from None
    return dm


def _geometric(args, labels, available, queries, db_items, q_xy, d_xy, thresholds, ks, table_ks, crop: int,
               meta: dict, source_root, progress: bool) -> tuple[list, list, dict, dict]:
    """The baseline's (metrics rows, per-query CSV rows, {label: RecallTable}, description)."""
    params = _geometric_params(args)
    to_pose, placed = _lidar_offset(args.geo_lidar_offset, source_root)
    print(f"geometric baseline: LiDAR offset {placed}", flush=True)
    try:
        grid = grid_for(meta, crop, params)
        t0 = time.time()
        res = geometric_scores(queries, db_items, labels, available, grid, params, progress, log=print,
                               lidar_to_pose=to_pose)
    except ValueError as e:
        raise SystemExit(f"error: geometric baseline: {e}") from None
    seconds = time.time() - t0
    own = args.database == "frames"  # query i's own tile is database entry i
    types = list(res.shifts)
    own_shift = {t: shift_summary(res.shifts[t][np.arange(len(queries)), np.arange(len(queries))])
                 for t in types} if own else None
    rows, csv_rows, tables = [], [], {}
    for label, scores in res.scores.items():
        tab = recall_table_from_scores(scores, q_xy, d_xy, ks=table_ks, thresholds=thresholds)
        tables[label] = tab
        top1 = np.clip(tab.top1, 0, None)
        row = {"maptype": label, "maptypes": list(maptype_sets([label], available)[label]), "method": "geometric",
               "drop": "none", "sensors": "LiDAR + heading", "thresholds": {},
               "best_shift_m": {"top1": {t: shift_summary(res.shifts[t][np.arange(len(queries)), top1])
                                         for t in maptype_sets([label], available)[label]}}}
        for t, r in tab.results.items():
            row["thresholds"][f"{t:g}"] = {"recall": {k: r.recall[k] for k in ks}, "R@1%": r.recall_at_1_percent,
                                           "queries": r.queries, "without_positive": r.without_positive}
        rows.append(row)
        for i, f in enumerate(queries):
            csv_rows.append([label, "none", f.seq, f.frame, f"{f.xy[0]:.3f}", f"{f.xy[1]:.3f}",
                             *(int(tab.results[t].first_match_rank[i]) for t in thresholds),
                             int(tab.top1[i]), f"{tab.top1_distance[i]:.2f}", f"{tab.nearest_distance[i]:.2f}"])
    info = {"name": "geometric", "uses": GEO_USES, "params": params.to_dict(), "lidar_offset": placed,
            "lidar_to_pose": None if to_pose is None else np.asarray(to_pose).round(6).tolist(),
            "grid": {"cell_m": grid.cell, "raster_cells": grid.n, "footprint_m": grid.footprint_m,
                     "footprint_px": grid.crop, "search_m_used": grid.search_m, "search_cells": grid.search_cells,
                     "metres_per_pixel": grid.mpp},
            "fusion": "both = mean of the per-type NCC scores",
            "best_shift_m": {"top1": {r["maptype"]: r["best_shift_m"]["top1"] for r in rows}, "own_tile": own_shift,
                             "what": "magnitude of the best shift (metres) of each query's top-1 tile per label "
                                     "and map type, and of its own tile (frames database)"},
            "seconds": round(seconds, 1)}
    return rows, csv_rows, tables, info


def _table_rows(rows: list[dict]) -> list[dict]:
    """Rows as the text table shows them: the baseline's sensors column reads 'geometric'."""
    return [dict(r, drop=GEO_SENSORS) if r.get("method") == "geometric" else r for r in rows]


def _chance(q_xy, d_xy, thresholds, ks, table_ks, k1, counted: dict) -> tuple[dict, dict]:
    """(chance per threshold {t: {k: %}}, its table row): what a random ranking gets on this database."""
    chance = {f"{t:g}": chance_recall(q_xy, d_xy, sorted(set(table_ks) | {k1}), t) for t in thresholds}
    row = {"maptype": "chance", "drop": "random ranking", "thresholds": {
        t: {"recall": {k: c[k] for k in ks}, "R@1%": c[k1], "queries": counted[t]} for t, c in chance.items()}}
    return chance, row


def _drops_for_baseline(drops: list[str]) -> None:
    """Explain the sensor drops that mean nothing to the baseline; error when none is left."""
    if "image" in drops:
        print("note: the geometric baseline never reads the camera: --drop image is the same as none, "
              "reported once")
    if "lidar" in drops:
        print("note: --drop lidar skipped for the geometric baseline: it matches the LiDAR scan only, and with "
              "the LiDAR failing there is nothing to match")
    if drops == ["lidar"]:
        raise SystemExit("error: --baseline geometric with only --drop lidar: nothing to evaluate (the baseline "
                         "needs the LiDAR)")


def _baseline_main(args, overrides: list[str]) -> dict:
    """--baseline geometric without --ckpt: the baseline alone, from the config's data section."""
    t0 = time.time()
    progress = not args.quiet
    overrides += ["--data.root", args.data_root] if args.data_root else []
    ignored = [a for a in overrides if a.startswith(("--model.", "--seed_everything"))]
    if ignored:
        print(f"note: the geometric baseline builds no model; ignoring {' '.join(ignored)}")
    _drops_for_baseline(args.drop)
    dm = _baseline_data(args, overrides)
    ds = dm.dataset
    queries = dm.frames[args.split]
    if not queries:
        raise SystemExit(f"error: {ds.root}: the {args.split} split has no frames")
    available = list(dm.maptypes)
    labels = args.maptype or (["both"] if len(available) > 1 else [available[0]])
    try:
        maptype_sets(labels, available)
    except ValueError as e:
        raise SystemExit(f"error: --maptype: {ds.root / 'meta.json'}: {e}") from None
    q_seq = np.array([f.seq for f in queries])
    seqs = np.unique(q_seq)
    db_items = _database(args, ds, queries)
    thresholds = sorted(set(args.thresholds))
    main_t = thresholds[-1]
    q_xy = np.array([f.xy for f in queries], np.float64)
    d_xy = np.array([f.xy for f in db_items], np.float64)
    ks = sorted(set(args.ks))
    curve_k = min(CURVE_K, len(db_items))
    table_ks = sorted(set(ks) | set(range(1, curve_k + 1)))
    crop = int(dm.hparams.tile_crop)
    print(f"{args.split} split of {ds.root}: {len(queries)} queries in {len(seqs)} drives; database "
          f"{args.database}: {len(db_items)} tiles; geometric baseline (no model)", flush=True)
    rows, csv_rows, tables, info = _geometric(args, labels, available, queries, db_items, q_xy, d_xy, thresholds,
                                              ks, table_ks, crop, ds.meta, dm.dataset.source_root, progress)
    first = tables[labels[0]]
    k1 = first.k_one_percent
    chance, chance_row = _chance(q_xy, d_xy, thresholds, ks, table_ks, k1,
                                 {f"{t:g}": rows[0]["thresholds"][f"{t:g}"]["queries"] for t in thresholds})
    out = args.out or ROOT / "reports" / f"geometric-{ds.root.name}" / f"{args.split}-{args.database}"
    out.mkdir(parents=True, exist_ok=True)
    title = (f"{ds.meta.get('dataset', ds.root.name)} {args.split}, database {args.database} ({len(db_items)} "
             f"tiles), geometric baseline (search +-{info['grid']['search_m_used']:.1f} m)")
    text = "\n\n".join(recall_table_text([*_table_rows(rows), chance_row], ks, t, title) for t in thresholds)
    write_per_query_csv(out / "per_query.csv",
                        ["maptype", "drop", "seq", "frame", "utm_e", "utm_n",
                         *(f"first_match_rank_{t:g}m" for t in thresholds), "top1_db_index", "top1_distance_m",
                         "nearest_db_distance_m"], csv_rows)
    curves = {f"geometric, {label}": np.array([tab.results[main_t].recall[k] for k in range(1, curve_k + 1)])
              for label, tab in tables.items()}
    recall_curve(out / "recall_curve.png", curves, main_t, title,
                 chance=np.array([chance[f"{main_t:g}"][k] for k in range(1, curve_k + 1)]))
    shown_type = maptype_sets([labels[0]], available)[labels[0]][0]
    retrieval_examples(out / "retrieval_examples.png",
                       _examples(first, queries, db_items, q_xy, d_xy, shown_type, args.examples, main_t),
                       crop, main_t, f"top-5 {shown_type} tiles, geometric baseline ({labels[0]}); "
                                     f"green within {main_t:g} m")
    metrics = {
        "dataset": ds.meta.get("dataset"), "dataset_root": str(ds.root), "split": args.split,
        "database": args.database, "checkpoint": None, "baseline": info,
        "config": [str(Path(c).resolve()) for c in args.config], "git": git_state(ROOT),
        "thresholds_m": thresholds, "ks": ks, "device": "cpu", "search": {"backend": "scores", "index": "precomputed"},
        "counts": {"queries": len(queries), "database": len(db_items), "drives": len(seqs),
                   "queries_with_positive": {f"{t:g}": int(first.results[t].queries) for t in thresholds}},
        "results": rows, "chance": {t: {"recall": {k: c[k] for k in ks}, "R@1%": c[k1]} for t, c in chance.items()},
        "seconds": round(time.time() - t0, 1),
        "files": ["metrics.json", "per_query.csv", "recall_curve.png", "retrieval_examples.png", "table.txt"],
    }
    write_json(out / "metrics.json", metrics)
    atomic_write_text(out / "table.txt", text + "\n")
    print(text)
    b = info["best_shift_m"]
    for t, v in (b["own_tile"] or {}).items():
        print(f"geometric baseline, {t}: best shift on the query's own tile: median {v['median_m']:.2f} m, "
              f"mean {v['mean_m']:.2f} m")
    print(f"\nreport: {out}")
    return metrics


def main(argv=None) -> dict:
    """Run the evaluation; a user mistake or a bad dataset file is SystemExit with one ``error:`` line."""
    try:
        return _main(argv)
    except (DatasetError, SampleError) as e:  # also when raised in a DataLoader worker
        raise SystemExit(f"error: {error_line(e)}") from None


def _main(argv=None) -> dict:
    args, overrides = parse_args(argv)
    if args.ckpt is None:
        return _baseline_main(args, overrides)
    t0 = time.time()
    progress = not args.quiet
    overrides += ["--data.root", args.data_root] if args.data_root else []
    module, dm, ckpt_info = _load(args, overrides)
    ds = dm.dataset
    queries = dm.frames[args.split]
    if not queries:
        raise SystemExit(f"error: {ds.root}: the {args.split} split has no frames")
    sets = _maptype_sets(args.maptype, tuple(module.aerial.maptypes), dm.maptypes, ds.root / "meta.json")
    needed = sorted({m for s in sets.values() for m in s}, key=list(module.aerial.maptypes).index)
    q_seq = np.array([f.seq for f in queries])
    seqs, counts = np.unique(q_seq, return_counts=True)
    emb_seq = args.embedding_seq or str(seqs[np.argmax(counts)])
    if emb_seq not in seqs:
        raise SystemExit(f"error: --embedding-seq {emb_seq}: no {args.split} queries in that drive (drives: "
                         f"{', '.join(map(str, seqs))})")
    symmetries = TTA_SYMMETRIES[args.tta]
    if len(symmetries) > 1 and not dm.point_tf.north_up:
        raise SystemExit(f"error: --tta {args.tta} needs north-up clouds (data.north_up: true): turning a cloud in "
                         "the vehicle frame and a north-up tile alike changes how they correspond")
    db_items = _database(args, ds, queries)
    bs = args.batch_size or dm.hparams.eval_batch_size
    workers = dm.hparams.num_workers if args.num_workers is None else args.num_workers
    thresholds = sorted(set(args.thresholds))
    main_t = thresholds[-1]
    q_xy = np.array([f.xy for f in queries], np.float64)
    d_xy = np.array([f.xy for f in db_items], np.float64)
    ks = sorted(set(args.ks))
    curve_k = min(CURVE_K, len(db_items))
    table_ks = sorted(set(ks) | set(range(1, curve_k + 1)))

    print(f"{args.split} split of {ds.root}: {len(queries)} queries in {len(seqs)} drives; database "
          f"{args.database}: {len(db_items)} tiles; device {module.device}", flush=True)
    aerial = aerial_descriptors(module, _loader(TileDataset(db_items, needed, dm.tile_tf), bs, workers), needed,
                                progress, desc=f"aerial ({args.database})", symmetries=symmetries)
    ground_ds = GroundDataset(queries, dm.image_tf, dm.point_tf)
    ground = {d: ground_descriptors(module, _loader(ground_ds, bs, workers), d, progress, desc=f"ground, drop {d}",
                                    symmetries=symmetries, bird_eye=dm.image_tf.bird_eye)
              for d in args.drop}
    rows, csv_rows, tables = _score(args, module, aerial, ground, sets, queries, q_xy, d_xy, q_seq, thresholds, ks,
                                    table_ks)
    first_label, first_drop = next(iter(sets)), args.drop[0]  # the figures show the first asked for
    first = tables[(first_label, first_drop)]
    # what a random ranking gets on this database: the baseline to beat (high on consecutive frames)
    k1 = first.k_one_percent
    chance, chance_row = _chance(q_xy, d_xy, thresholds, ks, table_ks, k1,
                                 {f"{t:g}": rows[0]["thresholds"][f"{t:g}"]["queries"] for t in thresholds})
    geo_rows, geo_tables, geo_info = [], {}, None
    if args.baseline == "geometric":  # the non-learned floor on the same queries and database
        geo_rows, geo_csv, geo_tables, geo_info = _geometric(args, list(sets), list(dm.maptypes), queries, db_items,
                                                             q_xy, d_xy, thresholds, ks, table_ks,
                                                             int(dm.hparams.tile_crop), ds.meta, dm.dataset.source_root,
                                                             progress)

    out = args.out or _default_out(args.ckpt, args.split, args.database)
    out.mkdir(parents=True, exist_ok=True)
    title = f"{ds.meta.get('dataset', ds.root.name)} {args.split}, database {args.database} ({len(db_items)} tiles)"
    if len(symmetries) > 1:
        title += f", test-time symmetries: {args.tta} ({len(symmetries)})"
    text = "\n\n".join(recall_table_text([*rows, *_table_rows(geo_rows), chance_row], ks, t, title)
                        for t in thresholds)
    csv_columns = ["maptype", "drop", "seq", "frame", "utm_e", "utm_n",
                   *(f"first_match_rank_{t:g}m" for t in thresholds), "top1_db_index", "top1_distance_m",
                   "nearest_db_distance_m"]
    write_per_query_csv(out / "per_query.csv", csv_columns, csv_rows)
    if geo_info:
        write_per_query_csv(out / "per_query_geometric.csv", csv_columns, geo_csv)
    curves = {f"{label}, {SENSORS[drop]}": np.array([tab.results[main_t].recall[k] for k in range(1, curve_k + 1)])
              for (label, drop), tab in tables.items()}
    curves.update({f"geometric, {label}": np.array([tab.results[main_t].recall[k] for k in range(1, curve_k + 1)])
                   for label, tab in geo_tables.items()})
    recall_curve(out / "recall_curve.png", curves, main_t, title,
                 chance=np.array([chance[f"{main_t:g}"][k] for k in range(1, curve_k + 1)]))
    shown_type = sets[first_label][0]
    retrieval_examples(out / "retrieval_examples.png",
                       _examples(first, queries, db_items, q_xy, d_xy, shown_type, args.examples, main_t),
                       dm.tile_tf.crop, main_t,
                       f"top-5 {shown_type} tiles, {first_label} descriptor, {SENSORS[first_drop]}; "
                       f"green within {main_t:g} m")
    sel = np.flatnonzero(q_seq == emb_seq)
    embedding_plot(out / "embedding.png", embed_2d(ground[first_drop][sel], args.embedding),
                   np.array([queries[i].frame for i in sel]),
                   f"{args.embedding.upper()} of ground descriptors, {emb_seq} ({len(sel)} frames)", args.embedding)

    metrics = {
        "dataset": ds.meta.get("dataset"), "dataset_root": str(ds.root), "split": args.split,
        "database": args.database, "checkpoint": str(args.ckpt.resolve()),
        "checkpoint_epoch": ckpt_info.get("epoch"), "checkpoint_step": ckpt_info.get("global_step"),
        "model_selection": _model_selection(ckpt_info, dm.hparams.val_ratio),
        "config": [str(Path(c).resolve()) for c in args.config], "git": git_state(ROOT),
        "thresholds_m": thresholds, "ks": ks, "device": str(module.device),
        "search": {"backend": args.backend, "index": args.index, "nprobe": args.nprobe, "nlist": args.nlist},
        "test_time_symmetries": {"name": args.tta, "symmetries": list(symmetries)},
        "counts": {"queries": len(queries), "database": len(db_items), "drives": len(seqs),
                   "queries_with_positive": {f"{t:g}": int(first.results[t].queries) for t in thresholds}},
        "results": rows, "chance": {t: {"recall": {k: c[k] for k in ks}, "R@1%": c[k1]} for t, c in chance.items()},
        "seconds": round(time.time() - t0, 1),
        "files": ["metrics.json", "per_query.csv", "recall_curve.png", "retrieval_examples.png", "embedding.png",
                  "table.txt"],
    }
    if geo_info:
        metrics.update(baseline=geo_info, baseline_results=geo_rows)
        metrics["files"].append("per_query_geometric.csv")
    write_json(out / "metrics.json", metrics)
    atomic_write_text(out / "table.txt", text + "\n")
    print(text)
    print(f"\nreport: {out}")
    return metrics


if __name__ == "__main__":
    sys.exit(0 if main() else 1)
