"""Evaluation as a library: :func:`evaluate` carries out an :class:`~agplace.evaluation.request.EvalRequest`
(a checkpoint, the geometric baseline, or both, on one split and database) and writes its report.

The report folder holds metrics.json, per_query.csv, recall_curve.png, retrieval_examples.png,
embedding.png (model only: t-SNE or PCA of one drive's ground descriptors, the paper's Figure 6) and
table.txt; with the baseline next to a model, also per_query_geometric.csv and the baseline's rows in the
table, the curves and metrics.json (``baseline``, ``baseline_results``); with ``whiten``, one
whitening_<map type>.npz per map-type label and metrics.json's ``whitening``
(:mod:`agplace.evaluation.whiten_eval`). The ground-ground protocol
(:mod:`agplace.evaluation.ground_ground`) writes metrics.json, per_query.csv, recall_curve.png, table.txt
and ground_descriptors.npz. Every file is written atomically. ``eval.py`` is the command over this module.
"""

from __future__ import annotations

import dataclasses
import io
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from torch.utils.data import DataLoader

from agplace.baselines.geometric import grid_for, maptype_sets
from agplace.common.files import atomic_write_bytes, atomic_write_text
from agplace.contract import ground_inputs
from agplace.data import GroundDataset, TileDataset, collate
from agplace.retrieval.index import DescriptorIndex
from agplace.retrieval.metrics import average_recall_over_pairs, recall_table_from_index

from . import ground_ground as gg
from . import whiten_eval
from .baseline import check_baseline_drops, geometric_rows, lidar_offset, table_rows
from .extract import aerial_descriptors, fuse_aerial, ground_descriptors_by_drop
from .fusion import fused_rows
from .loading import database_items, load_data, load_model, model_maptype_sets, split_queries
from .offsets import curve_line, offset_curve
from .plots import embed_2d, embedding_plot, offset_curve_plot, recall_curve, retrieval_examples
from .report import (
    SENSORS,
    environment,
    git_state,
    recall_table_text,
    sensors_note,
    write_json,
    write_per_query_csv,
)
from .request import EvalError, EvalRequest
from .rerank import centre_position_error, position_lines, rerank_search_m, reranked_rows
from .rows import Protocol

CODE_ROOT = Path(__file__).resolve().parents[2]
"""The checkout holding this code (its git state goes into metrics.json)."""


@dataclass
class EvalResult:
    """metrics: what metrics.json holds; table: the text of table.txt; out: the report folder."""

    metrics: dict
    table: str
    out: Path


def evaluate(req: EvalRequest, log: Callable[[str], None] = print) -> EvalResult:
    """Carry out ``req`` and write its report; ``log`` receives one-line progress notes.

    Raises :class:`EvalError` for a request that cannot be carried out (the message names the option or
    file), :class:`agplace.data.DatasetError` / ``SampleError`` for a bad dataset file."""
    if req.ckpt is None:
        return _evaluate_baseline(req, log)
    if req.protocol == "ground-ground":
        return _evaluate_ground_ground(req, log)
    return _evaluate_model(req, log)


def _loader(ds, batch_size: int, workers: int) -> DataLoader:
    return DataLoader(ds, batch_size=batch_size, shuffle=False, collate_fn=collate, num_workers=workers)


def grid_info(req: EvalRequest, meta: dict, entries: int) -> dict:
    """metrics.json's ``grid``: the strides, how many entries, and the road grid's style when it is one."""
    built = meta["grid"].get("stride_m")
    info = {"built_stride_m": built, "stride_m": req.grid_stride or built, "entries": entries,
            "on_roads": req.grid_roads}
    if req.grid_roads:
        style = dataclasses.asdict(req.road_style)
        info["road_style"] = {**style, "colour": list(style["colour"])}  # as metrics.json holds it
        info["road_spacing_m"] = req.road_spacing
        info["road_lanes"] = req.road_lanes
    return info


def default_out(req: EvalRequest, dataset_root: Path) -> Path:
    """``reports_root/<run>-<checkpoint stem>/<split>-<database>`` for a checkpoint
    (runs/<run>/logs/version_0/checkpoints/best.ckpt), ``reports_root/geometric-<dataset>/...`` for the
    baseline alone."""
    leaf = f"{req.split}-{'ground-ground' if req.protocol == 'ground-ground' else req.database_label.replace(' on ', '-')}"
    if req.whiten:  # never the raw report's folder
        leaf += "-whitened"
    if req.ckpt is None:
        return req.reports_root / f"geometric-{dataset_root.name}" / leaf
    parts = req.ckpt.resolve().parts
    run = parts[parts.index("runs") + 1] if "runs" in parts[:-1] else req.ckpt.resolve().parent.name
    return req.reports_root / f"{run}-{req.ckpt.stem}" / leaf


def _model_selection(ckpt_info: dict, val_ratio: float, val_gap: float = 0.0) -> dict:
    """How the checkpoint was chosen (ModelCheckpoint's monitor and best score): agplace selects on a
    validation split carved from the training frames, never on the test split."""
    out = {"val_ratio": val_ratio, "val_gap_m": val_gap,
           "split_used": "val (last fraction of each drive's training frames)"}
    for state in (ckpt_info.get("callbacks") or {}).values():
        if isinstance(state, dict) and state.get("monitor"):
            score = state.get("best_model_score")
            out.update(monitor=state["monitor"], best_score=None if score is None else float(score))
            break
    return out


def _score(req: EvalRequest, module, proto: Protocol, aerial: dict, ground: dict, sets: dict,
           whitenings: dict | None = None):
    """Recall of every (map type, drop): (metrics rows, per-query CSV rows, {(label, drop): RecallTable});
    with ``whitenings`` ({label: Whitening}) each label's queries and database are whitened first."""
    rows, csv_rows, tables = [], [], {}
    raw_ground, blocks = ground, len(req.symmetries)
    for label, types in sets.items():
        db_desc = fuse_aerial(module, aerial, types)
        if whitenings:
            db_desc = whitenings[label].transform(db_desc, blocks)
            ground = {d: whitenings[label].transform(raw_ground[d], blocks) for d in req.drop}
        try:  # once per database, searched for every drop
            db_index = DescriptorIndex(db_desc, req.index, req.backend, nprobe=req.nprobe, nlist=req.nlist)
        except ValueError as e:  # an --nlist larger than the database
            raise EvalError(f"--index {req.index}: {e}") from None
        for drop in req.drop:
            tab = recall_table_from_index(ground[drop], db_index, proto.q_xy, proto.d_xy, ks=proto.table_ks,
                                          thresholds=proto.thresholds)
            tables[(label, drop)] = tab
            row = {"maptype": label, "maptypes": list(types), "drop": drop, "search": db_index.params(),
                   "thresholds": proto.recall_fields(tab)}
            if proto.own_tiles and len(set(proto.q_seq)) > 1:
                row["cross_drive"] = average_recall_over_pairs(ground[drop], db_desc, proto.q_xy, proto.d_xy,
                                                               proto.q_seq, proto.q_seq,
                                                               threshold=proto.main_threshold, backend=req.backend)
            if whitenings:
                row["whitened"] = True
            rows.append(row)
            csv_rows += proto.csv_rows(tab, label, drop)
    return rows, csv_rows, tables


def _evaluate_model(req: EvalRequest, log: Callable[[str], None]) -> EvalResult:
    t0 = time.time()
    module, dm, ckpt_info = load_model(req)
    ds = dm.dataset
    queries = split_queries(req, dm)
    sets = model_maptype_sets(req.maptype, tuple(module.aerial.maptypes), dm.maptypes, ds.root / "meta.json")
    needed = sorted({m for s in sets.values() for m in s}, key=list(module.aerial.maptypes).index)
    proto = Protocol(queries, database_items(req, dm, queries), req.thresholds, req.ks, req.database)
    seqs, counts = np.unique(proto.q_seq, return_counts=True)
    emb_seq = req.embedding_seq or str(seqs[np.argmax(counts)])
    if emb_seq not in seqs:
        raise EvalError(f"--embedding-seq {emb_seq}: no {req.split} queries in that drive (drives: "
                        f"{', '.join(map(str, seqs))})")
    symmetries = req.symmetries
    if len(symmetries) > 1 and not dm.point_tf.north_up:
        raise EvalError(f"--tta {req.tta} needs north-up clouds (data.north_up: true): turning a cloud in "
                        "the vehicle frame and a north-up tile alike changes how they correspond")
    bs, workers = dm.hparams.eval_batch_size, dm.hparams.num_workers
    main_t = proto.main_threshold

    log(f"{req.split} split of {ds.root}: {len(queries)} queries in {len(seqs)} drives; database "
        f"{req.database_label}: {len(proto.db_items)} tiles; device {module.device}")
    whitenings = _fit_whitenings(req, module, dm, needed, sets, log) if req.whiten else None
    aerial = aerial_descriptors(module, _loader(TileDataset(proto.db_items, needed, dm.tile_tf), bs, workers), needed,
                                req.progress, desc=f"aerial ({req.database_label})", symmetries=symmetries)
    ground = _describe_ground(module, dm, req, queries, tuple(req.drop),
                              f"ground ({', '.join(SENSORS[d] for d in req.drop)})")
    rows, csv_rows, tables = _score(req, module, proto, aerial, ground, sets, whitenings)
    for row, tab in zip(rows, tables.values()):  # the position a plain retrieval gives: its top-1 tile's centre
        row["position_error_m"] = centre_position_error(tab, proto)
    first_label, first_drop = next(iter(sets)), req.drop[0]  # the figures show the first asked for
    first = tables[(first_label, first_drop)]
    chance, chance_row = proto.chance(first)
    if req.rerank:
        rr_rows, rr_csv, _ = _rerank(req, proto, tables, sets, dm, log)
        rows, csv_rows = rows + rr_rows, csv_rows + rr_csv
    curve = None
    if req.offset_curve:
        curve = offset_curve(module, dm, queries, ground[first_drop], sets, req.offset_curve, proto.thresholds,
                             symmetries, {"kind": "flat", "backend": req.backend}, req.progress, log,
                             own_aerial=aerial if proto.own_tiles else None)
        curve["drop"] = first_drop
    geo = None
    if req.baseline == "geometric":  # the non-learned floor on the same queries and database
        geo = geometric_rows(req, proto, list(sets), list(dm.maptypes), int(dm.hparams.tile_crop), ds.meta,
                             ds.source_root, log)
        if req.fuse_floor is not None:  # every entry scored by both (agplace.evaluation.fusion)
            f_rows, f_csv, f_tables = fused_rows(proto, module, aerial, ground, sets, geo.scores, req.drop,
                                                 req.fuse_floor)
            for row, tab in zip(f_rows, f_tables.values()):
                row["position_error_m"] = centre_position_error(tab, proto)
            rows, csv_rows = rows + f_rows, csv_rows + f_csv

    out = req.out or default_out(req, ds.root)
    out.mkdir(parents=True, exist_ok=True)
    title = f"{ds.meta.get('dataset', ds.root.name)} {req.split}, database {req.database_label} ({len(proto.db_items)} tiles)"
    if len(symmetries) > 1:
        title += f", test-time symmetries: {req.tta} ({len(symmetries)})"
    if whitenings:
        title += whiten_eval.title_note(whitenings, len(dm.frames["train"]))
    text = "\n\n".join(recall_table_text([*rows, *table_rows(geo.rows if geo else []), chance_row], proto.ks, t, title)
                       for t in proto.thresholds)
    if any("position_error_m" in r for r in rows):
        text += "\n\n" + position_lines(rows)
    if curve:
        text += "\n\n" + curve_line(curve)
    inputs = ground_inputs(module.ground)
    note = sensors_note(inputs, req.drop)
    if note:
        text += "\n\n" + note
        log(note)
    write_per_query_csv(out / "per_query.csv", proto.csv_columns(), csv_rows)
    if geo:
        write_per_query_csv(out / "per_query_geometric.csv", proto.csv_columns(), geo.csv_rows)
    curves = {f"{label}, {SENSORS[drop]}": proto.curve(tab) for (label, drop), tab in tables.items()}
    curves.update({f"geometric, {label}": proto.curve(tab) for label, tab in (geo.tables if geo else {}).items()})
    recall_curve(out / "recall_curve.png", curves, main_t, title, chance=proto.chance_curve(chance))
    shown_type = sets[first_label][0]
    retrieval_examples(out / "retrieval_examples.png", proto.examples(first, shown_type, req.examples),
                       dm.tile_tf.crop, main_t,
                       f"top-5 {shown_type} tiles, {first_label} {'whitened ' if whitenings else ''}descriptor, "
                       f"{SENSORS[first_drop]}; "
                       f"green within {main_t:g} m")
    sel = np.flatnonzero(proto.q_seq == emb_seq)
    shown, what = ground[first_drop][sel], "ground descriptors"
    if whitenings:  # the descriptors the first label scored
        shown = whitenings[first_label].transform(shown, len(symmetries))
        what = f"whitened ({first_label}) ground descriptors"
    embedding_plot(out / "embedding.png", embed_2d(shown, req.embedding), np.array([queries[i].frame for i in sel]),
                   f"{req.embedding.upper()} of {what}, {emb_seq} ({len(sel)} frames)", req.embedding)

    metrics = {
        "dataset": ds.meta.get("dataset"), "dataset_root": str(ds.root), "split": req.split,
        "database": req.database, "checkpoint": str(req.ckpt.resolve()),
        "checkpoint_epoch": ckpt_info.get("epoch"), "checkpoint_step": ckpt_info.get("global_step"),
        "model_selection": _model_selection(ckpt_info, dm.hparams.val_ratio, dm.hparams.val_gap),
        "config": [str(Path(c).resolve()) for c in req.config], "git": git_state(CODE_ROOT),
        "environment": environment(),
        "thresholds_m": proto.thresholds, "ks": proto.ks, "device": str(module.device),
        "ground_inputs": list(inputs),
        "search": {"backend": req.backend, "index": req.index, "nprobe": req.nprobe, "nlist": req.nlist},
        "test_time_symmetries": {"name": req.tta, "symmetries": list(symmetries)},
        "counts": proto.counts(first),
        "results": rows, "chance": proto.chance_metrics(chance, first),
        "seconds": round(time.time() - t0, 1),
        "files": ["metrics.json", "per_query.csv", "recall_curve.png", "retrieval_examples.png", "embedding.png",
                  "table.txt"],
    }
    if geo:
        metrics.update(baseline=geo.info, baseline_results=geo.rows)
        metrics["files"].append("per_query_geometric.csv")
    if curve:
        metrics["offset_curve"] = curve
        offset_curve_plot(out / "offset_curve.png", curve, f"{title}: {SENSORS[curve['drop']]}")
        metrics["files"].append("offset_curve.png")
    if req.database == "grid":
        metrics["grid"] = grid_info(req, ds.meta, len(proto.db_items))
    if whitenings:
        metrics["whitening"] = whiten_eval.describe(whitenings, len(dm.frames["train"]), req.tta, req.whiten_dims)
        metrics["files"] += whiten_eval.save_all(out, whitenings)
    write_json(out / "metrics.json", metrics)
    atomic_write_text(out / "table.txt", text + "\n")
    return EvalResult(metrics, text, out)


def _rerank(req: EvalRequest, proto: Protocol, tables: dict, sets: dict, dm, log: Callable[[str], None]):
    """The model's tables re-ranked by the geometric check (:func:`agplace.evaluation.rerank.reranked_rows`),
    its shift search widened to half the grid stride on a grid database."""
    meta = dm.dataset.meta
    built = (meta.get("grid") or {}).get("stride_m")
    search = rerank_search_m(req.database, req.grid_stride, built, req.rerank_search, req.geometric.search_m)
    params = dataclasses.replace(req.geometric, search_m=search)
    to_pose, placed = lidar_offset(req.geo_lidar_offset, dm.dataset.source_root, proto.queries)
    try:
        grid = grid_for(meta, int(dm.hparams.tile_crop), params)
    except ValueError as e:
        raise EvalError(f"--rerank: {e}") from None
    log(f"re-ranking the top {req.rerank_k} tiles geometrically (shift search +-{grid.search_m:.2f} m, LiDAR offset "
        f"{placed})")
    return reranked_rows(proto, tables, sets, req.drop, grid, params, req.rerank_k, to_pose, req.progress, log)


def _describe_ground(module, dm, req: EvalRequest, frames: list, drops: tuple[str, ...], desc: str) -> dict:
    """{drop: ground descriptors} of ``frames``, extracted as every evaluation extracts them (the data
    module's transforms and extraction batch, the request's symmetries and progress): the queries, the
    ground-ground database and the whitening's training pairs are described alike."""
    loader = _loader(GroundDataset(frames, dm.image_tf, dm.point_tf), dm.hparams.eval_batch_size,
                     dm.hparams.num_workers)
    return ground_descriptors_by_drop(module, loader, drops, req.progress, desc=desc, symmetries=req.symmetries,
                                      bird_eye=dm.image_tf.bird_eye)


def _fit_whitenings(req: EvalRequest, module, dm, needed: list[str], sets: dict,
                    log: Callable[[str], None]) -> dict:
    """{label: Whitening} fitted on the training frames and their own tiles, described as the queries and
    the database are (same symmetries, both sensors): :mod:`agplace.evaluation.whiten_eval`."""
    train = dm.frames["train"]
    if len(train) < 2:
        raise EvalError(f"--whiten: the train split of {dm.dataset.root} has {len(train)} frame(s); the whitening "
                        "is fitted on at least 2")
    width = int(module.aerial.out_channels)
    if req.whiten_dims is not None and req.whiten_dims > width:
        raise EvalError(f"--whiten-dims {req.whiten_dims}: the model's descriptors have {width} dimensions")
    if req.split == "train":
        log("note: --whiten --split train: the whitening is fitted on the queries it is evaluated on")
    bs, workers, symmetries = dm.hparams.eval_batch_size, dm.hparams.num_workers, req.symmetries
    log(f"whitening: fitting on {len(train)} train frames and their own tiles ({', '.join(sets)})")
    aerial = aerial_descriptors(module, _loader(TileDataset(train, needed, dm.tile_tf), bs, workers), needed,
                                req.progress, desc="aerial (train, whitening)", symmetries=symmetries)
    ground = _describe_ground(module, dm, req, train, ("none",), "ground (train, whitening)")["none"]
    whitenings = whiten_eval.fit_per_maptype(module, ground, aerial, sets, len(symmetries), req.whiten_dims,
                                             req.whiten_shrinkage)
    for line in whiten_eval.rank_notes(whitenings):
        log(line)
    return whitenings


def _evaluate_baseline(req: EvalRequest, log: Callable[[str], None]) -> EvalResult:
    """The geometric baseline alone, from the config's data section (no model is built)."""
    t0 = time.time()
    ignored = [a for a in req.overrides if a.startswith(("--model.", "--seed_everything"))]
    if ignored:
        log(f"note: the geometric baseline builds no model; ignoring {' '.join(ignored)}")
    check_baseline_drops(req.drop, log)
    dm = load_data(req)
    ds = dm.dataset
    queries = split_queries(req, dm)
    available = list(dm.maptypes)
    labels = req.maptype or (["both"] if len(available) > 1 else [available[0]])
    try:
        maptype_sets(labels, available)
    except ValueError as e:
        raise EvalError(f"--maptype: {ds.root / 'meta.json'}: {e}") from None
    proto = Protocol(queries, database_items(req, dm, queries), req.thresholds, req.ks, req.database)
    main_t = proto.main_threshold
    crop = int(dm.hparams.tile_crop)
    log(f"{req.split} split of {ds.root}: {len(queries)} queries in {len(np.unique(proto.q_seq))} drives; database "
        f"{req.database_label}: {len(proto.db_items)} tiles; geometric baseline (no model)")
    geo = geometric_rows(req, proto, labels, available, crop, ds.meta, ds.source_root, log)
    first = geo.tables[labels[0]]
    chance, chance_row = proto.chance(first)
    out = req.out or default_out(req, ds.root)
    out.mkdir(parents=True, exist_ok=True)
    title = (f"{ds.meta.get('dataset', ds.root.name)} {req.split}, database {req.database_label} ({len(proto.db_items)} "
             f"tiles), geometric baseline (search +-{geo.info['grid']['search_m_used']:.1f} m)")
    text = "\n\n".join(recall_table_text([*table_rows(geo.rows), chance_row], proto.ks, t, title)
                       for t in proto.thresholds)
    write_per_query_csv(out / "per_query.csv", proto.csv_columns(), geo.csv_rows)
    recall_curve(out / "recall_curve.png", {f"geometric, {label}": proto.curve(tab) for label, tab in geo.tables.items()},
                 main_t, title, chance=proto.chance_curve(chance))
    shown_type = maptype_sets([labels[0]], available)[labels[0]][0]
    retrieval_examples(out / "retrieval_examples.png", proto.examples(first, shown_type, req.examples), crop, main_t,
                       f"top-5 {shown_type} tiles, geometric baseline ({labels[0]}); green within {main_t:g} m")
    metrics = {
        "dataset": ds.meta.get("dataset"), "dataset_root": str(ds.root), "split": req.split,
        "database": req.database, "checkpoint": None, "baseline": geo.info,
        "config": [str(Path(c).resolve()) for c in req.config], "git": git_state(CODE_ROOT),
        "environment": environment(),
        "thresholds_m": proto.thresholds, "ks": proto.ks, "device": "cpu",
        "search": {"backend": "scores", "index": "precomputed"},
        "counts": proto.counts(first),
        "results": geo.rows, "chance": proto.chance_metrics(chance, first),
        "seconds": round(time.time() - t0, 1),
        "files": ["metrics.json", "per_query.csv", "recall_curve.png", "retrieval_examples.png", "table.txt"],
    }
    if req.database == "grid":
        metrics["grid"] = grid_info(req, ds.meta, len(proto.db_items))
    write_json(out / "metrics.json", metrics)
    atomic_write_text(out / "table.txt", text + "\n")
    return EvalResult(metrics, text, out)


def _evaluate_ground_ground(req: EvalRequest, log: Callable[[str], None]) -> EvalResult:
    """The ground-ground protocol (the paper's Table 3): the split's frames of the query drives searched,
    pair by pair, among the ground descriptors of each database drive's frames
    (:mod:`agplace.evaluation.ground_ground`)."""
    t0 = time.time()
    module, dm, ckpt_info = load_model(req)
    ds = dm.dataset
    frames = split_queries(req, dm)
    try:
        pairs = gg.drive_pairs([f.seq for f in frames], req.query_drives, req.db_drives, req.split)
    except ValueError as e:
        raise EvalError(str(e)) from None
    q_drives = list(dict.fromkeys(a for a, _ in pairs))
    d_drives = list(dict.fromkeys(b for _, b in pairs))
    used = set(q_drives) | set(d_drives)
    frames = [f for f in frames if f.seq in used]  # each frame described once, as a query and / or a map
    seq = np.array([f.seq for f in frames])
    xy = np.array([f.xy for f in frames], np.float64)
    q_idx = np.flatnonzero(np.isin(seq, q_drives))
    d_idx = np.flatnonzero(np.isin(seq, d_drives))
    symmetries = req.symmetries
    if len(symmetries) > 1 and not dm.point_tf.north_up:
        raise EvalError(f"--tta {req.tta} needs north-up clouds (data.north_up: true)")
    drops = tuple(dict.fromkeys([*req.drop, "none"]))  # the database always has both sensors
    log(f"{req.split} split of {ds.root}: ground-ground, {len(q_idx)} queries in {len(q_drives)} drives against "
        f"{len(d_idx)} database frames in {len(d_drives)} drives ({len(pairs)} pairs); device {module.device}")
    desc = _describe_ground(module, dm, req, frames, drops, f"ground ({', '.join(SENSORS[d] for d in drops)})")
    thresholds = sorted({float(t) for t in req.thresholds})
    ks = sorted({int(k) for k in req.ks})
    smallest_db = min(int((seq[d_idx] == b).sum()) for b in d_drives)
    curve_k = min(25, smallest_db)
    table_ks = sorted(set(ks) | set(range(1, curve_k + 1)))
    queries, database = [frames[i] for i in q_idx], [frames[i] for i in d_idx]
    results, rows, csv_rows, curves = {}, [], [], {}
    for drop in req.drop:
        res = gg.ground_ground_recall(desc[drop][q_idx], desc["none"][d_idx], xy[q_idx], xy[d_idx], seq[q_idx],
                                      seq[d_idx], pairs, table_ks, thresholds, backend=req.backend)
        results[drop] = res
        rows.append({"drop": drop, "label": SENSORS[drop], "thresholds": gg.result_fields(res, ks)})
        csv_rows += gg.csv_rows(res, drop, queries, database)
        curves[SENSORS[drop]] = res.curve(thresholds[-1], curve_k)
    chance = gg.chance_average(xy[q_idx], xy[d_idx], seq[q_idx], seq[d_idx], pairs, table_ks, thresholds)
    chance_row = {"label": "chance", "thresholds": {
        t: {"AR@K": {k: c["AR@K"][k] for k in ks}, "AR@1%": c["AR@1%"]} for t, c in chance.items()}}

    out = req.out or default_out(req, ds.root)
    out.mkdir(parents=True, exist_ok=True)
    title = (f"{ds.meta.get('dataset', ds.root.name)} {req.split}, ground-ground: {len(q_drives)} query drives x "
             f"{len(d_drives)} database drives, {len(pairs)} pairs")
    if len(symmetries) > 1:
        title += f", test-time symmetries: {req.tta} ({len(symmetries)})"
    text = "\n\n".join(gg.table_text([*rows, chance_row], ks, t, title) for t in thresholds)
    write_per_query_csv(out / "per_query.csv", gg.csv_columns(thresholds), csv_rows)
    main_t = thresholds[-1]
    chance_curve = np.array([chance[f"{main_t:g}"]["AR@K"][k] for k in range(1, curve_k + 1)])
    recall_curve(out / "recall_curve.png", curves, main_t, title + " (AR@K over the pairs)", chance=chance_curve,
                 xlabel="K (top-K database frames of the pair's database drive)")
    buf = io.BytesIO()
    np.savez(buf, seq=seq, frame=np.array([f.frame for f in frames]), xy=xy, query_index=q_idx, db_index=d_idx,
             **{f"descriptor_{d}": desc[d] for d in drops})
    atomic_write_bytes(out / "ground_descriptors.npz", buf.getvalue())
    first = results[req.drop[0]]
    metrics = {
        "dataset": ds.meta.get("dataset"), "dataset_root": str(ds.root), "split": req.split,
        "protocol": "ground-ground", "database": "ground frames of the database drives",
        "query_drives": q_drives, "db_drives": d_drives, "pairs": [list(p) for p in pairs],
        "checkpoint": str(req.ckpt.resolve()),
        "checkpoint_epoch": ckpt_info.get("epoch"), "checkpoint_step": ckpt_info.get("global_step"),
        "model_selection": _model_selection(ckpt_info, dm.hparams.val_ratio, dm.hparams.val_gap),
        "config": [str(Path(c).resolve()) for c in req.config], "git": git_state(CODE_ROOT),
        "environment": environment(),
        "thresholds_m": thresholds, "ks": ks, "device": str(module.device),
        "search": {"backend": req.backend, "index": "flat"},
        "test_time_symmetries": {"name": req.tta, "symmetries": list(symmetries)},
        "database_sensors": SENSORS["none"],
        "counts": {"queries": int(len(q_idx)), "database": int(len(d_idx)), "frames_described": len(frames),
                   "pairs": len(pairs), "queries_with_positive": {
                       f"{t:g}": int(sum(p.table.results[t].queries for p in first.pairs)) for t in thresholds}},
        "results": rows, "chance": chance,
        "seconds": round(time.time() - t0, 1),
        "files": ["metrics.json", "per_query.csv", "recall_curve.png", "ground_descriptors.npz", "table.txt"],
    }
    write_json(out / "metrics.json", metrics)
    atomic_write_text(out / "table.txt", text + "\n")
    return EvalResult(metrics, text, out)
