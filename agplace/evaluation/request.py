"""What an evaluation is asked to do (:class:`EvalRequest`, the library form of ``eval.py``'s options) and
the error a request that cannot be carried out raises (:class:`EvalError`, one line for the user).

The request is checked when it is made, so a command line and a script fail alike, before anything is
loaded. Dataset settings have one spelling, the training config's: ``--data.root``, ``--data.eval_batch_size``,
``--data.num_workers`` and every other ``--data.*`` / ``--model.*`` override go in ``overrides`` as
``train.py`` takes them.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from agplace.baselines.geometric import GeometricParams
from agplace.common.conditions import DROPS, TTA_SYMMETRIES
from agplace.data.road_grid import RoadStyle
from agplace.retrieval.index import INDEXES, check_index
from agplace.retrieval.whitening import DEFAULT_SHRINKAGE

SPLITS = ("test", "val", "train")
DATABASES = ("frames", "grid")
PROTOCOLS = ("aerial-ground", "ground-ground")
BASELINES = ("geometric",)
RERANKERS = ("geometric",)
EMBEDDINGS = ("tsne", "pca")
BACKENDS = ("auto", "faiss", "torch")
OVERRIDE_PREFIXES = ("--data.", "--model.", "--seed_everything")
"""Config overrides an evaluation passes on to the training config (as train.py takes them)."""


class EvalError(ValueError):
    """A request that cannot be carried out (a bad option, a missing file, a model that lacks what is
    asked); the message is one line that names the option or file."""


def _choice(name: str, value, choices) -> None:
    if value not in choices:
        raise EvalError(f"{name} {value!r}: choose one of {', '.join(map(str, choices))}")


@dataclass
class EvalRequest:
    """One evaluation: a checkpoint (and/or the geometric baseline) on one split against one database.

    With ``protocol="ground-ground"`` (the paper's Table 3) the database is not aerial: the ground
    descriptors of the database drives' frames of the split (:mod:`agplace.evaluation.ground_ground`).

    Args:
        config: the training config file(s), applied in order (as ``train.py --config``).
        ckpt: checkpoint written by train.py; None evaluates ``baseline`` alone (no model is built).
        baseline: ``"geometric"`` adds the non-learned baseline's rows (or, without ``ckpt``, only them).
        overrides: ``--data.*`` / ``--model.*`` / ``--seed_everything`` config overrides, e.g.
            ``["--data.root", "data/ag", "--data.eval_batch_size", "64"]``; they must leave the model the
            checkpoint was trained as.
        split: query split (test, val, train).
        maptype: database descriptor labels: a map type, or ``"both"`` for the fused one (None: both when
            the model has several map types, else its only one).
        drop: sensor failures to evaluate: none, image (camera zeroed), lidar (empty cloud).
        tta: test-time symmetries, ``"none"`` or ``"dihedral"`` (:data:`agplace.evaluation.extract.TTA_SYMMETRIES`).
        thresholds: positive distances in metres; tables and plots use the largest.
        ks: the K of recall@K.
        database: ``frames`` (the split's own tiles, the paper's protocol) or ``grid`` (the dataset's grid).
        out: report folder (None: ``reports_root / <run>-<checkpoint>/<split>-<database>``, or
            ``reports_root / geometric-<dataset>/...`` for the baseline alone).
        reports_root: where default report folders go.
        device: auto (CUDA when present), cpu, cuda, cuda:1 ...
        backend / index / nprobe / nlist: the descriptor search (:class:`agplace.retrieval.DescriptorIndex`).
        examples: queries shown in retrieval_examples.png.
        embedding / embedding_seq: method and drive of embedding.png (default drive: the split's longest).
        progress: progress bars.
        geometric: the baseline's parameters.
        geo_lidar_offset: where the LiDAR sits relative to the GNSS position: ``"auto"`` (the raw log's
            KITTI-360 calibration), ``"none"``, or (forward, left) metres.
        protocol: ``aerial-ground`` (ground queries against aerial tiles, the default) or ``ground-ground``
            (query drives against database drives, both described by the ground model; AR@K and AR@1%
            averaged over the (query drive, database drive) pairs of different drives).
        query_drives / db_drives: ground-ground only: the drives of the split whose frames are queries /
            databases (None: every drive of the split).
        whiten: learned whitening (:mod:`agplace.retrieval.whitening`) fitted on the training split's
            matching pairs, one per map-type label, applied to the queries and the database.
        whiten_dims: keep this many whitened dimensions (None: all).
        whiten_shrinkage: the whitening's shrinkage (a fraction of the mean within-place eigenvalue).
        grid_stride: with ``database="grid"``, keep every grid point of a lattice this many metres apart (a
            whole multiple of the stride the grid was built with, anchored at its north-west corner; None:
            the grid as built), so one build at 12.5 m gives the 12.5 m and 25 m databases.
        grid_roads: with ``database="grid"``, keep the lattice's cells whose road map shows a road, each
            entry moved onto the road's centreline (:mod:`agplace.data.road_grid`): a database built from
            the map alone for a vehicle on a road. Needs road-map tiles in the grid.
        road_style: the road map's road colour and tolerance for ``grid_roads``.
        road_spacing: with ``grid_roads``, entries along every road centreline this many metres apart (None:
            one per lattice cell).
        road_lanes: with ``grid_roads``, entries in the middle of each lane of a two-lane road (a quarter of
            its width off the centreline, on either side) instead of on the centreline.
        rerank: ``"geometric"`` re-ranks each model row's top ``rerank_k`` tiles by the geometric check and
            estimates the position (:mod:`agplace.evaluation.rerank`): extra rows, and the position error of
            every row.
        rerank_k: how many of the model's top tiles are re-ranked.
        fuse_floor: with ``baseline="geometric"``, add rows ranked by ``z(floor) + fuse_floor z(model)`` over the
            whole database (:mod:`agplace.evaluation.fusion`); None: no fused rows.
        rerank_search: the re-ranking's shift search, +- metres (None: half the grid stride for a grid
            database, else the geometric parameters' ``search_m``).
        offset_curve: query-to-tile offsets in metres for the recall-against-offset curve (frames database:
            each query's own tile cut that far off its position, in a seeded random direction;
            :mod:`agplace.evaluation.offsets`); empty: no curve.
    """

    config: list[str]
    ckpt: Path | None = None
    baseline: str | None = None
    overrides: list[str] = field(default_factory=list)
    split: str = "test"
    maptype: list[str] | None = None
    drop: list[str] = field(default_factory=lambda: ["none"])
    tta: str = "none"
    thresholds: list[float] = field(default_factory=lambda: [25.0])
    ks: list[int] = field(default_factory=lambda: [1, 5, 10])
    database: str = "frames"
    out: Path | None = None
    reports_root: Path = Path("reports")
    device: str = "auto"
    backend: str = "auto"
    index: str = "flat"
    nprobe: int | None = None
    nlist: int | None = None
    examples: int = 6
    embedding: str = "tsne"
    embedding_seq: str | None = None
    progress: bool = True
    geometric: GeometricParams = field(default_factory=GeometricParams)
    geo_lidar_offset: str | tuple[float, float] = "auto"
    protocol: str = "aerial-ground"
    query_drives: list[str] | None = None
    db_drives: list[str] | None = None
    whiten: bool = False
    whiten_dims: int | None = None
    whiten_shrinkage: float = DEFAULT_SHRINKAGE
    grid_stride: float | None = None
    grid_roads: bool = False
    road_style: RoadStyle = field(default_factory=RoadStyle)
    road_spacing: float | None = None
    road_lanes: bool = False
    rerank: str | None = None
    rerank_k: int = 10
    fuse_floor: float | None = None
    rerank_search: float | None = None
    offset_curve: list[float] = field(default_factory=list)

    def __post_init__(self) -> None:
        self.config = [str(c) for c in ([self.config] if isinstance(self.config, (str, Path)) else self.config)]
        if not self.config:
            raise EvalError("no training config given (--config)")
        self.ckpt = None if self.ckpt is None else Path(self.ckpt)
        self.out = None if self.out is None else Path(self.out)
        self.overrides = list(self.overrides)
        if self.ckpt is None and self.baseline is None:
            raise EvalError("--ckpt is required (or --baseline geometric to evaluate the non-learned baseline alone)")
        if self.baseline is not None:
            _choice("--baseline", self.baseline, BASELINES)
        _choice("--split", self.split, SPLITS)
        _choice("--database", self.database, DATABASES)
        _choice("--tta", self.tta, tuple(TTA_SYMMETRIES))
        _choice("--embedding", self.embedding, EMBEDDINGS)
        _choice("--backend", self.backend, BACKENDS)
        _choice("--index", self.index, INDEXES)
        self.drop = list(dict.fromkeys(self.drop))  # asked twice, scored once
        for d in self.drop:
            _choice("--drop", d, DROPS)
        if not self.drop or not self.thresholds or not self.ks:
            raise EvalError("--drop, --thresholds and --ks each need at least one value")
        try:
            check_index(self.backend, self.index)
        except ValueError as e:
            raise EvalError(f"--backend {self.backend} --index {self.index}: {e}") from None
        for name in ("nprobe", "nlist"):
            if getattr(self, name) is not None and getattr(self, name) < 1:
                raise EvalError(f"--{name} must be >= 1, got {getattr(self, name)}")
        if self.nlist is not None and self.index != "ivf":
            raise EvalError(f"--nlist is a parameter of --index ivf, not {self.index}")
        _choice("--protocol", self.protocol, PROTOCOLS)
        self.query_drives, self.db_drives = _drives(self.query_drives), _drives(self.db_drives)
        if self.protocol == "ground-ground":
            if self.ckpt is None or self.baseline is not None:
                raise EvalError("--protocol ground-ground describes both sides with a model: it needs --ckpt, and "
                                "the geometric baseline (LiDAR against tiles) has no ground-ground form")
            if self.database != "frames":
                raise EvalError(f"--database {self.database}: the ground-ground database is the database drives' "
                                "frames (--db-drives), not aerial tiles")
            if self.maptype is not None:
                raise EvalError("--maptype: the ground-ground protocol uses no aerial descriptor")
            if self.index != "flat":
                raise EvalError(f"--index {self.index}: the ground-ground protocol searches each drive exactly "
                                "(--index flat)")
        elif self.query_drives is not None or self.db_drives is not None:
            raise EvalError("--query-drives / --db-drives belong to --protocol ground-ground")
        self._check_whitening()
        self._check_localisation()
        bad = [a for a in self.overrides if a.startswith("-") and not a.startswith(OVERRIDE_PREFIXES)
               and not _number(a)]
        if bad:
            raise EvalError(f"unrecognized arguments: {' '.join(bad)} (config overrides must start with "
                            f"{', '.join(OVERRIDE_PREFIXES)})")

    def _check_whitening(self) -> None:
        if self.whiten_dims is not None and self.whiten_dims < 1:
            raise EvalError(f"--whiten-dims must be >= 1, got {self.whiten_dims}")
        if not (self.whiten_shrinkage >= 0 and self.whiten_shrinkage != float("inf")):
            raise EvalError(f"--whiten-shrinkage must be a finite number >= 0, got {self.whiten_shrinkage}")
        if not self.whiten:
            if self.whiten_dims is not None or self.whiten_shrinkage != DEFAULT_SHRINKAGE:
                raise EvalError("--whiten-dims / --whiten-shrinkage are parameters of --whiten")
            return
        if self.ckpt is None:
            raise EvalError("--whiten whitens a model's descriptors: it needs --ckpt")
        if self.protocol != "aerial-ground":
            raise EvalError(f"--whiten: the learned whitening is fitted on ground-aerial pairs, not for --protocol "
                            f"{self.protocol}")

    def _check_localisation(self) -> None:
        if self.grid_stride is not None:
            if self.database != "grid":
                raise EvalError("--grid-stride subsamples the grid database: it needs --database grid")
            if not self.grid_stride > 0:
                raise EvalError(f"--grid-stride must be a positive number of metres, got {self.grid_stride}")
        if self.grid_roads and self.database != "grid":
            raise EvalError("--grid-on-roads keeps the grid cells that hold a road: it needs --database grid")
        if self.road_lanes and not self.grid_roads:
            raise EvalError("--road-lanes places the entries of the road grid: it needs --grid-on-roads")
        if self.road_spacing is not None:
            if not self.grid_roads:
                raise EvalError("--road-spacing spaces the entries of the road grid: it needs --grid-on-roads")
            if not self.road_spacing > 0:
                raise EvalError(f"--road-spacing must be a positive number of metres, got {self.road_spacing}")
        if self.rerank is not None:
            _choice("--rerank", self.rerank, RERANKERS)
            if self.ckpt is None or self.protocol != "aerial-ground":
                raise EvalError("--rerank re-ranks a model's aerial retrieval: it needs --ckpt (aerial-ground)")
        if self.fuse_floor is not None:
            if self.ckpt is None or self.baseline != "geometric" or self.protocol != "aerial-ground" or self.whiten:
                raise EvalError("--fuse-floor fuses a model's scores with the geometric floor's: it needs --ckpt and "
                                "--baseline geometric (aerial-ground, without --whiten)")
            if not self.fuse_floor >= 0:
                raise EvalError(f"--fuse-floor must be a weight >= 0, got {self.fuse_floor}")
        if self.rerank_k < 1:
            raise EvalError(f"--rerank-k must be >= 1, got {self.rerank_k}")
        if self.rerank_search is not None and not self.rerank_search >= 0:
            raise EvalError(f"--rerank-search must be >= 0 metres, got {self.rerank_search}")
        self.offset_curve = sorted({float(d) for d in self.offset_curve})
        if self.offset_curve:
            if any(not d >= 0 for d in self.offset_curve):
                raise EvalError(f"--offset-curve takes offsets >= 0 metres, got {self.offset_curve}")
            if self.ckpt is None or self.protocol != "aerial-ground" or self.database != "frames" or self.whiten:
                raise EvalError("--offset-curve cuts each query's own tile off its position: it needs --ckpt and "
                                "--database frames (without --whiten)")

    @property
    def database_label(self) -> str:
        """The database as reports name it: ``frames``, ``grid`` or ``grid on roads``."""
        return "grid on roads" if self.grid_roads else self.database

    @property
    def symmetries(self) -> tuple[int, ...]:
        """The test-time symmetries ``tta`` names."""
        return TTA_SYMMETRIES[self.tta]


def _drives(value) -> list[str] | None:
    """Drive names from a list and/or comma-separated words (``["A,B", "C"]`` -> A, B, C); None stays None."""
    if value is None:
        return None
    words = [value] if isinstance(value, str) else list(value)
    out = [w.strip() for word in words for w in str(word).split(",") if w.strip()]
    if not out:
        raise EvalError("--query-drives / --db-drives need at least one drive name")
    return list(dict.fromkeys(out))


def _number(text: str) -> bool:
    """Whether a command-line word is a number (``--data.batch_size -4``: a value, not an option)."""
    try:
        float(text)
    except ValueError:
        return False
    return True
