"""Evaluate a trained AGPlace checkpoint: recall tables, sensor failure, map types, plots.

    python eval.py --config configs/synthtown.yaml --ckpt runs/synthtown/.../best.ckpt \
        [--split test] [--maptype satellite roadmap both] [--drop none image lidar] \
        [--thresholds 5 10 25] [--database frames|grid] [--out DIR]

Ground queries of the split (camera + LiDAR, or one of them failing: ``--drop image`` zeroes the
camera, ``--drop lidar`` empties the cloud, the paper's Table 2) are searched among aerial descriptors
(``--maptype``: one map type's encoder, or ``both`` for the fused satellite + road map descriptor, Table 6)
of the database: the tiles at the split's own frames (``frames``, as in the paper) or the regular grid
the dataset was built with (``grid``, deployment style). Several map types and drops in one call share
the descriptor extraction. A query is found at K when one of its top-K tiles lies within the threshold
(25 m in the paper); queries without any database entry that close are left out and counted.

Config overrides (``--data.val_ratio 0.2``, ``--model.voxel_size 0.5`` ...) are passed on as train.py
takes them; they must leave the model the checkpoint was trained as.

Writes into --out (default: reports/<checkpoint run>/<split>-<database>): metrics.json, per_query.csv,
recall_curve.png, retrieval_examples.png, embedding.png (t-SNE or PCA of one drive's descriptors
coloured by frame index, the paper's Figure 6), table.txt.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
import torch
from torch.utils.data import DataLoader

from agplace.data import GroundDataset, TileDataset, collate, load_grid
from agplace.evaluation import average_recall_over_pairs, chance_recall, recall_table
from agplace.evaluation.checkpoint import CheckpointMismatch, build_from_config, load_weights
from agplace.evaluation.extract import DROPS, aerial_descriptors, fuse_aerial, ground_descriptors
from agplace.evaluation.plots import embed_2d, embedding_plot, recall_curve, retrieval_examples
from agplace.evaluation.report import SENSORS, git_state, recall_table_text, write_json, write_per_query_csv
from datasets_tools.kitti360_format import atomic_write_text

ROOT = Path(__file__).resolve().parent
CURVE_K = 25  # recall_curve.png: K = 1..25


OVERRIDE_PREFIXES = ("--data.", "--model.", "--seed_everything")


def parse_args(argv=None) -> tuple[argparse.Namespace, list[str]]:
    """(options, config overrides): ``--data.*`` / ``--model.*`` arguments go to the config, as in train.py."""
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], epilog=__doc__.split("\n\n", 2)[2],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--config", action="append", required=True,
                   help="the training config(s) (repeat for override files, as with train.py)")
    p.add_argument("--ckpt", required=True, type=Path, help="checkpoint written by train.py")
    p.add_argument("--split", default="test", choices=("test", "val", "train"), help="query split (default: test)")
    p.add_argument("--maptype", nargs="+", default=None,
                   help="map type(s) of the database descriptor: a map type, or 'both' for the fused one "
                        "(default: both when the model has several, else its only one)")
    p.add_argument("--drop", nargs="+", default=["none"], choices=DROPS,
                   help="sensor failure: none, image (camera zeroed), lidar (empty cloud); several allowed")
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
    p.add_argument("--index", default="flat", choices=("flat", "hnsw", "ivfpq"),
                   help="faiss index: flat (exact, default) or an approximate one for large databases")
    p.add_argument("--examples", type=int, default=6, help="queries shown in retrieval_examples.png")
    p.add_argument("--embedding", default="tsne", choices=("tsne", "pca"), help="method of embedding.png")
    p.add_argument("--embedding-seq", default=None, help="drive of embedding.png (default: the split's longest)")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    args, rest = p.parse_known_args(argv)
    bad = [a for a in rest if a.startswith("-") and not a.startswith(OVERRIDE_PREFIXES)]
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
        for drop in args.drop:
            tab = recall_table(ground[drop], db_desc, q_xy, d_xy, ks=table_ks, thresholds=thresholds,
                               backend=args.backend, index=args.index)
            tables[(label, drop)] = tab
            row = {"maptype": label, "maptypes": list(types), "drop": drop, "thresholds": {}}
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


def main(argv=None) -> dict:
    args, overrides = parse_args(argv)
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
    if args.database == "grid":
        try:
            db_items = load_grid(ds)
        except ValueError as e:
            raise SystemExit(f"error: {e}") from None
    else:
        db_items = queries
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
                                progress, desc=f"aerial ({args.database})")
    ground_ds = GroundDataset(queries, dm.image_tf, dm.point_tf)
    ground = {d: ground_descriptors(module, _loader(ground_ds, bs, workers), d, progress, desc=f"ground, drop {d}")
              for d in args.drop}
    rows, csv_rows, tables = _score(args, module, aerial, ground, sets, queries, q_xy, d_xy, q_seq, thresholds, ks,
                                    table_ks)
    first_label, first_drop = next(iter(sets)), args.drop[0]  # the figures show the first asked for
    first = tables[(first_label, first_drop)]
    # what a random ranking gets on this database: the baseline to beat (high on consecutive frames)
    k1 = first.k_one_percent
    chance = {f"{t:g}": chance_recall(q_xy, d_xy, sorted(set(table_ks) | {k1}), t) for t in thresholds}
    chance_row = {"maptype": "chance", "drop": "random ranking", "thresholds": {
        t: {"recall": {k: c[k] for k in ks}, "R@1%": c[k1], "queries": rows[0]["thresholds"][t]["queries"]}
        for t, c in chance.items()}}

    out = args.out or _default_out(args.ckpt, args.split, args.database)
    out.mkdir(parents=True, exist_ok=True)
    title = f"{ds.meta.get('dataset', ds.root.name)} {args.split}, database {args.database} ({len(db_items)} tiles)"
    text = "\n\n".join(recall_table_text([*rows, chance_row], ks, t, title) for t in thresholds)
    write_per_query_csv(out / "per_query.csv",
                        ["maptype", "drop", "seq", "frame", "utm_e", "utm_n",
                         *(f"first_match_rank_{t:g}m" for t in thresholds), "top1_db_index", "top1_distance_m",
                         "nearest_db_distance_m"], csv_rows)
    curves = {f"{label}, {SENSORS[drop]}": np.array([tab.results[main_t].recall[k] for k in range(1, curve_k + 1)])
              for (label, drop), tab in tables.items()}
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
        "search": {"backend": args.backend, "index": args.index},
        "counts": {"queries": len(queries), "database": len(db_items), "drives": len(seqs),
                   "queries_with_positive": {f"{t:g}": int(first.results[t].queries) for t in thresholds}},
        "results": rows, "chance": {t: {"recall": {k: c[k] for k in ks}, "R@1%": c[k1]} for t, c in chance.items()},
        "seconds": round(time.time() - t0, 1),
        "files": ["metrics.json", "per_query.csv", "recall_curve.png", "retrieval_examples.png", "embedding.png",
                  "table.txt"],
    }
    write_json(out / "metrics.json", metrics)
    atomic_write_text(out / "table.txt", text + "\n")
    print(text)
    print(f"\nreport: {out}")
    return metrics


if __name__ == "__main__":
    sys.exit(0 if main() else 1)
