"""Evaluate a trained AGPlace checkpoint: recall tables, sensor failure, map types, plots.

    agplace-eval --ckpt_path runs/synthtown/.../best.ckpt      (the run's own config.yaml; or python eval.py)
    agplace-eval --config synthtown --ckpt_path runs/synthtown/.../best.ckpt \
        [--split test] [--maptype satellite roadmap both] [--drop none image lidar] \
        [--thresholds 5 10 25] [--database frames|grid [--grid-stride M] [--grid-on-roads]]
        [--rerank geometric [--rerank-k K]]
        [--offset-curve 0 2.5 5 10] [--whiten [--whiten-dims D]] [--out DIR]
    agplace-eval --baseline geometric --config synthtown --data.root DIR [--split test] ...
    agplace-eval --config CFG --ckpt_path CKPT --data.root DIR --protocol ground-ground \
        [--query-drives A,B] [--db-drives C,D]

The command over agplace.evaluation.run.evaluate (the library form: agplace.evaluation.EvalRequest).

Ground queries of the split (camera + LiDAR, or one of them failing: ``--drop image`` zeroes the
camera, ``--drop lidar`` empties the cloud, the paper's Table 2) are searched among aerial descriptors
(``--maptype``: one map type's encoder, or ``both`` for the fused satellite + road map descriptor, Table 6)
of the database: the tiles at the split's own frames (``frames``, as in the paper) or the regular grid
the dataset was built with (``grid``, deployment style). Several map types and drops in one call share
the descriptor extraction. A query is found at K when one of its top-K tiles lies within the threshold
(25 m in the paper); queries without any database entry that close are left out and counted.

Places off the tile's centre. ``--grid-stride M`` keeps the grid points of a lattice M metres apart (a whole
multiple of the stride the grid was built with: a 12.5 m build gives the 12.5 m and the 25 m databases).
``--grid-on-roads`` keeps the lattice cells whose road-map tile shows a road (``--road-colour``), each entry
moved onto the road's centreline: a database made from the map alone, before any query, for a vehicle
on a road (agplace.data.road_grid).
``--rerank geometric`` re-ranks each model row's top ``--rerank-k`` tiles (default 10) by the geometric
baseline's LiDAR-to-tile check with a shift search of half the grid stride (``--rerank-search``), which
also says where in the tile the vehicle is: re-ranked rows (sensors ``+rr``) join the table, and every row
reports its position error in metres (median and 90th percentile; a plain row takes its top-1 tile's
centre as the position, a re-ranked one that centre plus the best shift; agplace.evaluation.rerank).
``--offset-curve D ...`` (frames database) adds R@1 with each query's own tile cut D metres off the query's
position, in a seeded random direction per query: how translation-tolerant the model is
(offset_curve.png, metrics.json ``offset_curve``; offsets the stored tiles cannot hold are skipped and
named; agplace.evaluation.offsets).

``--protocol ground-ground`` is the paper's Table 3 (the Oxford RobotCar benchmark): no aerial tile; each
query drive's frames of the split are searched among each other database drive's frames, both described
by the ground model (the database with both sensors; ``--drop`` fails a sensor of the queries), and R@K
and R@1% are averaged over the (query drive, database drive) pairs of different drives: AR@1, AR@1%
(agplace.evaluation.ground_ground). ``--query-drives`` / ``--db-drives`` (comma-separated or several
words) choose the drives; by default every drive of the split is both. It writes metrics.json,
per_query.csv (one row per query and pair), recall_curve.png (AR@K), ground_descriptors.npz and table.txt.

``--tta dihedral`` describes each north-up cloud and each tile under the 8 symmetries of the square
(quarter turns, with and without a mirror; the transforms ``data.augment_symmetry`` trains with) and joins
the descriptors, so a pair's score is the mean of its 8 scores: test-time augmentation, 8x the extraction
time (agplace.evaluation.extract).

``--whiten`` fits a learned whitening on the training split (the same dataset root's train frames, each
ground descriptor with both sensors against its own tile's aerial descriptor, extracted as the queries
are, ``--tta`` included) and evaluates with whitened descriptors: x -> normalise(P (x - m)), P the inverse
square root of the within-place covariance of the pairs followed by the PCA of the between-place one
(agplace.retrieval.whitening). One whitening per ``--maptype`` label, applied to the database and to
every ``--drop`` row; ``--whiten-dims D`` keeps the D dimensions of largest between-place variance. The
table's header line, metrics.json (``whitening``, each row's ``whitened``) and the default report folder
(``<split>-<database>-whitened``) say so, and each label's fitted whitening is saved as
whitening_<label>.npz in the report folder.

``--baseline geometric`` evaluates the non-learned geometric baseline (agplace.baselines.geometric: a LiDAR
occupancy raster, rotated north-up with the manifest's heading, matched against each tile's edges by
normalised cross-correlation over small shifts) on the same queries and database. Without ``--ckpt`` it
is evaluated alone and needs only the config's data section; with ``--ckpt`` its rows join the model's
table. It reads no camera (``--drop image`` is the same as ``none``) and has nothing to match without
the LiDAR (``--drop lidar`` is skipped).

Config overrides (``--data.root DIR``, ``--data.eval_batch_size 64``, ``--data.num_workers 0``,
``--model.voxel_size 0.5`` ...) are passed on as train.py takes them: the dataset, the extraction batch and
the loader workers have the training config's spelling only. They must leave the model the checkpoint
was trained as.

Writes into --out (default: reports/<run>-<checkpoint stem>/<split>-<database> under the current folder):
metrics.json, per_query.csv, recall_curve.png, retrieval_examples.png, embedding.png (t-SNE or PCA of one drive's descriptors
coloured by frame index, the paper's Figure 6), table.txt. The baseline alone writes the same but
embedding.png (default: reports/geometric-<dataset>/<split>-<database>); next to a checkpoint it adds
its rows to table.txt, metrics.json (``baseline``, ``baseline_results``) and recall_curve.png, and its
per-query ranks to per_query_geometric.csv.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from agplace import __version__
from agplace.baselines.geometric import EDGE_MODES, RASTER_MODES, GeometricParams
from agplace.common.conditions import DROPS, TTA_SYMMETRIES
from agplace.common.files import disk_full
from agplace.data import DatasetError, SampleError, error_line
from agplace.data.road_grid import RoadStyle
from agplace.evaluation.request import (
    BACKENDS,
    BASELINES,
    DATABASES,
    EMBEDDINGS,
    PROTOCOLS,
    RERANKERS,
    SPLITS,
    EvalError,
    EvalRequest,
)
from agplace.evaluation.run import evaluate
from agplace.retrieval.index import INDEXES
from agplace.retrieval.whitening import DEFAULT_SHRINKAGE

from .configs import ConfigNotFound, resolve_config

SAVED_CONFIG = "config.yaml"
"""What train.py writes into each run's ``version_N/`` folder, beside ``checkpoints/``: the resolved config."""

RENAMED = {"--data-root": "--data.root", "--batch-size": "--data.eval_batch_size",
           "--num-workers": "--data.num_workers"}
"""Options that have the training config's spelling only."""


class _OneLineParser(argparse.ArgumentParser):
    """A mistake on the command line is one line (not the whole usage) and exit status 2."""

    def error(self, message: str):
        self.exit(2, f"{self.prog}: error: {message} (`{self.prog} --help` lists the options)\n")


def run_config(ckpt: Path | None) -> list[str]:
    """The config a run saved beside its checkpoints (``version_N/config.yaml`` for
    ``version_N/checkpoints/x.ckpt``), for an evaluation given no ``--config``; ConfigNotFound without one."""
    if ckpt is None:
        raise ConfigNotFound("--config is needed without --ckpt_path (the baseline alone reads the data section)")
    saved = Path(ckpt).resolve().parent.parent / SAVED_CONFIG
    if not saved.is_file():
        raise ConfigNotFound(f"--config not given and no {SAVED_CONFIG} of the run beside {ckpt} (looked for "
                             f"{saved}); give the training config with --config")
    return [str(saved)]


def _rgb(text: str) -> tuple[int, int, int]:
    """``R,G,B`` as a tuple of three whole numbers (their range is :class:`RoadStyle`'s to check); argparse
    reports the ValueError as a bad value."""
    parts = [int(v) for v in text.split(",")]
    if len(parts) != 3:
        raise ValueError(text)
    return parts[0], parts[1], parts[2]


_rgb.__name__ = "R,G,B colour"


def parse_args(argv=None, prog: str = "eval.py") -> EvalRequest:
    """The command line as an :class:`EvalRequest`; ``--data.*`` / ``--model.*`` arguments go to the config, as
    in train.py."""
    p = _OneLineParser(prog=prog, description=__doc__.split("\n\n")[0], epilog=__doc__.split("\n\n", 2)[2],
                       formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--version", action="version", version=f"%(prog)s {__version__}")
    p.add_argument("--config", action="append", default=None,
                   help="the training config(s), a path or a shipped config's name (repeat for override files, "
                        "as with train.py; default with --ckpt_path: the run's own config.yaml, which train.py "
                        "saved beside its checkpoints/)")
    p.add_argument("--ckpt_path", "--ckpt", dest="ckpt", type=Path, default=None,
                   help="checkpoint written by train.py (optional with --baseline: the baseline alone)")
    p.add_argument("--baseline", choices=BASELINES, default=None,
                   help="also (or, without --ckpt, only) evaluate this non-learned baseline")
    p.add_argument("--split", default="test", choices=SPLITS, help="query split (default: test)")
    p.add_argument("--maptype", nargs="+", default=None,
                   help="map type(s) of the database descriptor: a map type, or 'both' for the fused one "
                        "(default: both when the model has several, else its only one)")
    p.add_argument("--drop", nargs="+", default=["none"], choices=DROPS,
                   help="sensor failure: none, image (camera zeroed), lidar (empty cloud); several allowed")
    p.add_argument("--tta", default="none", choices=tuple(TTA_SYMMETRIES),
                   help="test-time symmetries: none, or dihedral (each north-up cloud and each tile described "
                        "under the 8 symmetries of the square and the descriptors joined, 8x the extraction "
                        "time; for models trained with data.augment_symmetry; default: none)")
    p.add_argument("--whiten", action="store_true",
                   help="learned whitening fitted on the train split's (ground, own tile) pairs, one per map type "
                        "label, applied to queries and database (the report says so; default: raw descriptors)")
    p.add_argument("--whiten-dims", type=int, default=None, metavar="D",
                   help="with --whiten: keep the D whitened dimensions of largest between-place variance "
                        "(default: all)")
    p.add_argument("--whiten-shrinkage", type=float, default=DEFAULT_SHRINKAGE, metavar="S",
                   help="with --whiten: S x the mean eigenvalue is added to the within-place covariance before its "
                        "inverse square root, for fewer pairs than dimensions (default: %(default)s)")
    p.add_argument("--thresholds", nargs="+", type=float, default=[25.0],
                   help="positive distances in metres (default: 25); tables and plots use the largest")
    p.add_argument("--ks", nargs="+", type=int, default=[1, 5, 10], help="K of recall@K (default: 1 5 10)")
    p.add_argument("--database", default="frames", choices=DATABASES,
                   help="frames: tiles at the split's frames (paper); grid: the dataset's regular grid")
    p.add_argument("--grid-stride", type=float, default=None, metavar="M",
                   help="with --database grid: keep the grid points of a lattice M metres apart (a whole multiple of "
                        "the built stride; default: the grid as built)")
    p.add_argument("--grid-on-roads", action="store_true",
                   help="with --database grid: keep the lattice cells whose road map shows a road, each entry moved "
                        "onto the road's centreline (the crop cut from the stored tile there): a database made from "
                        "the map alone for a vehicle on a road; needs road-map tiles of at least crop + stride px")
    p.add_argument("--road-spacing", type=float, default=None, metavar="M",
                   help="with --grid-on-roads: entries along every road centreline M metres apart, at most the "
                        "stride (default: one per lattice cell, the centreline pixel nearest the lattice point)")
    p.add_argument("--road-lanes", action="store_true",
                   help="with --grid-on-roads: entries in the middle of each lane of a two-lane road (a quarter of "
                        "its width off the centreline, either side), where vehicles drive, instead of on the "
                        "centreline")
    p.add_argument("--road-colour", type=_rgb, default=RoadStyle().colour, metavar="R,G,B",
                   help="with --grid-on-roads: the road map style's road fill (default: 255,255,255, white: "
                        "OpenStreetMap's and Google's minor roads, synthtown's roads)")
    p.add_argument("--road-tolerance", type=int, default=RoadStyle().tolerance, metavar="T",
                   help="with --grid-on-roads: per-channel colour tolerance (default: %(default)s)")
    p.add_argument("--rerank", choices=RERANKERS, default=None,
                   help="geometric: re-rank the model's top --rerank-k tiles by the LiDAR-to-tile check, which also "
                        "estimates the position (tile centre + best shift); adds re-ranked rows and the position "
                        "error of every row (default: none)")
    p.add_argument("--rerank-k", type=int, default=10, metavar="K", help="tiles re-ranked (default: %(default)s)")
    p.add_argument("--fuse-floor", type=float, default=None, metavar="W",
                   help="with --baseline geometric: add rows (sensors +geo) that rank the whole database by "
                        "z(floor) + W z(model), each score standardised per query (default: none)")
    p.add_argument("--rerank-search", type=float, default=None, metavar="M",
                   help="re-ranking shift search, +- metres (default: half the grid stride on a grid, else "
                        "--geo-search)")
    p.add_argument("--offset-curve", nargs="+", type=float, default=[], metavar="M",
                   help="recall against offset: R@1 with each query's own tile cut M metres off its position "
                        "(frames database; e.g. 0 2.5 5 10; needs tiles larger than the crop)")
    p.add_argument("--protocol", default="aerial-ground", choices=PROTOCOLS,
                   help="aerial-ground: ground queries against aerial tiles (default); ground-ground: query drives "
                        "against database drives described by the ground model, AR@1 / AR@1%% over the pairs of "
                        "different drives (the paper's Table 3)")
    p.add_argument("--query-drives", nargs="+", default=None, metavar="DRIVE",
                   help="ground-ground: the query drives (comma-separated or several words; default: every drive of "
                        "the split)")
    p.add_argument("--db-drives", nargs="+", default=None, metavar="DRIVE",
                   help="ground-ground: the database drives (default: every drive of the split)")
    p.add_argument("--out", type=Path, default=None, help="report folder")
    p.add_argument("--device", default="auto", help="auto (CUDA when present), cpu, cuda, cuda:1 ...")
    p.add_argument("--backend", default="auto", choices=BACKENDS, help="descriptor search")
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
    p.add_argument("--embedding", default="tsne", choices=EMBEDDINGS, help="method of embedding.png")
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
                   help="where the LiDAR sits relative to the GNSS position the tiles are centred on: auto (each "
                        "sequence's calibration in meta.json (nuScenes), else the KITTI-360 calibration of the raw "
                        "log, when it has one), none, or metres forward,left "
                        "(default: %(default)s)")
    args, rest = p.parse_known_args(argv)
    try:
        args.config = [resolve_config(c) for c in args.config] if args.config else run_config(args.ckpt)
    except ConfigNotFound as e:
        p.error(str(e))
    renamed = [f"{a} is spelled {RENAMED[a.split('=')[0]]}" for a in rest if a.split("=")[0] in RENAMED]
    if renamed:
        p.error(f"{'; '.join(renamed)} (the training config's spelling)")
    try:
        geometric = GeometricParams(z_min=args.geo_z[0], z_max=args.geo_z[1], downsample=args.geo_downsample,
                                    search_m=args.geo_search, shift_penalty=args.geo_penalty, raster=args.geo_raster,
                                    edge=args.geo_edge)
    except ValueError as e:
        p.error(f"geometric baseline: {e}")
    try:
        road_style = RoadStyle(colour=args.road_colour, tolerance=args.road_tolerance)
    except ValueError as e:
        p.error(f"--road-colour / --road-tolerance: {e}")
    try:
        return EvalRequest(
            config=args.config, ckpt=args.ckpt, baseline=args.baseline, overrides=rest, split=args.split,
            maptype=args.maptype, drop=args.drop, tta=args.tta, thresholds=args.thresholds, ks=args.ks,
            database=args.database, out=args.out, reports_root=Path.cwd() / "reports", device=args.device,
            backend=args.backend, index=args.index, nprobe=args.nprobe, nlist=args.nlist, examples=args.examples,
            embedding=args.embedding, embedding_seq=args.embedding_seq, progress=not args.quiet,
            geometric=geometric, geo_lidar_offset=args.geo_lidar_offset, protocol=args.protocol,
            query_drives=args.query_drives, db_drives=args.db_drives, whiten=args.whiten,
            whiten_dims=args.whiten_dims, whiten_shrinkage=args.whiten_shrinkage, grid_stride=args.grid_stride,
            grid_roads=args.grid_on_roads, road_style=road_style, road_spacing=args.road_spacing,
            road_lanes=args.road_lanes,
            rerank=args.rerank, rerank_k=args.rerank_k, fuse_floor=args.fuse_floor, rerank_search=args.rerank_search,
            offset_curve=args.offset_curve)
    except EvalError as e:
        p.error(str(e))


def main(argv=None, prog: str = "eval.py") -> dict:
    """Run the evaluation and print its table; a user mistake or a bad dataset file is SystemExit with one
    ``error:`` line. Returns metrics.json's contents."""
    req = parse_args(argv, prog)
    try:
        result = evaluate(req, log=lambda line: print(line, flush=True))
    except EvalError as e:  # bad input: exit status 2, as the parser's
        print(f"error: {e}", file=sys.stderr)
        raise SystemExit(2) from None
    except DatasetError as e:
        print(f"error: {error_line(e)}", file=sys.stderr)
        raise SystemExit(2) from None
    except SampleError as e:  # a file that fails while it is read (changed since the check): at run time
        print(f"error: {error_line(e)}", file=sys.stderr)
        raise SystemExit(1) from None
    except OSError as e:  # a full disk while writing the report: one line, exit status 1
        if not disk_full(e):
            raise
        print(f"error: {disk_full(e)}", file=sys.stderr)
        raise SystemExit(1) from None
    print(result.table)
    if req.ckpt is None:
        for t, v in (result.metrics["baseline"]["best_shift_m"]["own_tile"] or {}).items():
            print(f"geometric baseline, {t}: best shift on the query's own tile: median {v['median_m']:.2f} m, "
                  f"mean {v['mean_m']:.2f} m")
    print(f"\nreport: {result.out}")
    return result.metrics


def cli() -> None:
    """The ``agplace-eval`` console script."""
    sys.exit(0 if main(prog="agplace-eval") else 1)
