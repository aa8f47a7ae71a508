"""What the paper-tables benchmark trains and evaluates: methods, the map types each is trained on, and the
table rows whose cells those runs feed.

A *method* is a list of config files applied after the dataset config (``configs/synthtown.yaml`` by
default) plus CLI overrides. A *training* is a method on one aerial map-type set: as in the paper, the
satellite and road-map columns come from separate models, each trained and evaluated on its map type
alone (``data.maptypes: [satellite]`` and the one-encoder aerial model ``configs/model/aerial_sat.yaml``;
likewise road map); Table 6's "satellite + road map" row is the dataset config's own two-encoder model.
A *cell* names the training, the eval variant (plain, or with ``eval.py --whiten``), the map type of the
database descriptor and the failing sensor. Rows in several tables that need the same training share it
(AGPlace on satellite feeds Tables 1, 2, 4, 5 and 6).
"""

from __future__ import annotations

from dataclasses import dataclass, field

MAPTYPE_SETS: dict[str, tuple[str, ...]] = {"satellite": ("satellite",), "roadmap": ("roadmap",),
                                            "both": ("satellite", "roadmap")}
"""Training map-type set -> data.maptypes."""
AERIAL_FILES: dict[str, str | None] = {"satellite": "configs/model/aerial_sat.yaml",
                                       "roadmap": "configs/model/aerial_road.yaml", "both": None}
"""Training map-type set -> the aerial model that replaces the dataset config's (None: keep it)."""
EVAL_VARIANTS: dict[str, tuple[str, ...]] = {"plain": (), "whiten": ("--whiten",)}
"""Eval variant -> the extra eval.py options (``--whiten``: descriptors whitened with a transform fitted on
the training split; no retraining)."""
DROP_LABELS = {"none": "camera + LiDAR", "image": "camera failing", "lidar": "LiDAR failing"}


class PlanError(ValueError):
    """A row selection or a row's config that cannot be run (names the row or the file)."""


@dataclass(frozen=True)
class Method:
    """A model recipe: config files after the dataset config, then CLI overrides (train.py spelling).
    ``aerial``: (map-type set, aerial model file) pairs replacing :data:`AERIAL_FILES` for this method (for
    a method whose overlay brings an aerial model of its own; by default the one-map-type files replace
    whatever aerial model the configs set)."""

    key: str
    label: str
    configs: tuple[str, ...] = ()
    overrides: tuple[str, ...] = ()
    aerial: tuple[tuple[str, str], ...] = ()


@dataclass(frozen=True)
class Training:
    """A method trained on one map-type set (``satellite``, ``roadmap`` or ``both``)."""

    method: Method
    maptypes: str

    @property
    def id(self) -> str:
        return f"{self.method.key}-{self.maptypes}"

    def overrides(self) -> list[str]:
        """The CLI overrides of train.py and eval.py: the method's, then the map-type set's."""
        out = list(self.method.overrides)
        aerial = dict(self.method.aerial).get(self.maptypes, AERIAL_FILES[self.maptypes])
        if self.maptypes != "both":
            out += ["--data.maptypes", "[" + ", ".join(MAPTYPE_SETS[self.maptypes]) + "]"]
        if aerial:
            out += ["--model.aerial", aerial]
        return out


@dataclass(frozen=True)
class Cell:
    """Where a table cell comes from: a training, an eval variant, the database map type, the failing sensor."""

    training: Training
    variant: str = "plain"
    maptype: str = "satellite"
    drop: str = "none"

    @property
    def key(self) -> str:
        """The key of this cell's recall in an eval marker: ``<maptype>|<drop>``."""
        return f"{self.maptype}|{self.drop}"


@dataclass(frozen=True)
class Row:
    """A row of a table: its cells by column and the paper's row it is read against (None: no counterpart)."""

    table: str
    name: str
    label: str
    cells: dict[str, Cell]
    paper_row: str | None = None
    paper_columns: dict[str, str] = field(default_factory=dict)
    """Our column -> the paper's column name (the same when absent)."""

    @property
    def key(self) -> str:
        return f"{self.table}:{self.name}"

    def trainings(self) -> list[Training]:
        return list(dict.fromkeys(c.training for c in self.cells.values()))


@dataclass(frozen=True)
class Table:
    id: str
    title: str
    paper_table: str | None
    columns: tuple[str, ...]
    rows: tuple[Row, ...]
    note: str = ""


def _m(key: str, label: str, *configs: str) -> Method:
    return Method(key, label, tuple(configs))


METHODS: dict[str, Method] = {m.key: m for m in (
    _m("agplace", "AGPlace (configs/synthtown.yaml)"),
    _m("image_gem", "camera: ResNet + GeM", "configs/baselines/image_gem.yaml"),
    _m("image_netvlad", "camera: ResNet + NetVLAD", "configs/baselines/image_netvlad.yaml"),
    _m("image_mixvpr", "camera: ResNet + MixVPR", "configs/baselines/image_mixvpr.yaml"),
    _m("lidar_gem", "LiDAR: voxels + GeM", "configs/baselines/lidar_gem.yaml"),
    _m("lidar_range", "LiDAR: range image", "configs/baselines/lidar_range.yaml"),
    _m("late_fusion", "late fusion (MinkLoc++-style)", "configs/baselines/late_fusion.yaml"),
    _m("pdpr", "PDPR", "configs/baselines/pdpr.yaml"),
    _m("no_stage1", "AGPlace w/o stage 1", "configs/ablations/no_stage1.yaml"),
    _m("no_stage2", "AGPlace w/o stage 2", "configs/ablations/no_stage2.yaml"),
    _m("no_mvmm", "AGPlace w/o L_MVMM", "configs/ablations/no_mvmm.yaml"),
    _m("update_mlp", "AGPlace w/ MLP update", "configs/ablations/update_mlp.yaml"),
    _m("update_attention", "AGPlace w/ attention update", "configs/ablations/update_attention.yaml"),
    _m("first_to_last", "AGPlace, fusion block 1 -> block L", "configs/ablations/first_to_last.yaml"),
)}


def training(method: str, maptypes: str = "satellite") -> Training:
    return Training(METHODS[method], maptypes)


def _sat_road(method: str, variant: str = "plain") -> dict[str, Cell]:
    return {"satellite": Cell(training(method, "satellite"), variant, "satellite"),
            "road map": Cell(training(method, "roadmap"), variant, "roadmap")}


def _drops(method: str) -> dict[str, Cell]:
    return {DROP_LABELS[d]: Cell(training(method, "satellite"), "plain", "satellite", d) for d in DROP_LABELS}


def _sat(method: str) -> dict[str, Cell]:
    return {"satellite": Cell(training(method, "satellite"), "plain", "satellite")}


T1_ROWS = (  # (method, the paper's closest row or None)
    ("image_gem", "CosPlace (ResNet-18)"), ("image_netvlad", None), ("image_mixvpr", "MixVPR (ResNet-18)"),
    ("lidar_gem", "MinkLoc3DV2"), ("lidar_range", None), ("late_fusion", "MinkLoc++"), ("pdpr", None),
    ("agplace", "AGPlace"),
)
SINGLE_MODAL = ("image_gem", "image_netvlad", "image_mixvpr", "lidar_gem", "lidar_range")
T2_PAPER = {"camera + LiDAR": "cams + LiDAR", "camera failing": "cams fail", "LiDAR failing": "LiDAR fail"}

TABLES: tuple[Table, ...] = (
    Table("1", "Table 1: baselines and AGPlace, one model per aerial map type", "Table 1",
          ("satellite", "road map"),
          tuple(Row("1", m, METHODS[m].label, _sat_road(m), p) for m, p in T1_ROWS),
          "The paper's column is its closest row (same family of method), not the same method: CosPlace is "
          "ResNet + GeM, MinkLoc3DV2 voxels + GeM, MinkLoc++ late fusion; NetVLAD, range-image and PDPR "
          "baselines have no row in the paper's Table 1."),
    Table("2", "Table 2: sensor failure at test time (satellite database)", "Table 2",
          tuple(DROP_LABELS.values()),
          (Row("2", "late_fusion", METHODS["late_fusion"].label, _drops("late_fusion"), "MinkLoc++", T2_PAPER),
           Row("2", "pdpr", METHODS["pdpr"].label, _drops("pdpr"), None, T2_PAPER),
           Row("2", "no_stage2", METHODS["no_stage2"].label, _drops("no_stage2"), "AGPlace w/o stg. 2", T2_PAPER),
           Row("2", "agplace", METHODS["agplace"].label, _drops("agplace"), "AGPlace", T2_PAPER)),
          "Evaluation only: the satellite models of Table 1 and Table 4 with the camera zeroed or the cloud "
          "emptied. The paper's Table 2 is on nuScenes-AG and reports R@1 and R@5 only."),
    Table("4", "Table 4: module ablation (satellite)", "Table 4", ("satellite",),
          (Row("4", "agplace", "full (AGPlace)", _sat("agplace"), "full"),
           Row("4", "no_stage1", "full w/o stage 1", _sat("no_stage1"), "full w/o stage 1"),
           Row("4", "no_stage2", "full w/o stage 2", _sat("no_stage2"), "full w/o stage 2"),
           Row("4", "no_mvmm", "full w/o L_MVMM", _sat("no_mvmm"), "full w/o L_MVMM"))),
    Table("5", "Table 5: state updating method and fusion direction (satellite)", "Table 5", ("satellite",),
          (Row("5", "update_mlp", "w/ MLP", _sat("update_mlp"), "w/ MLP"),
           Row("5", "update_attention", "w/ attention", _sat("update_attention"), "w/ attention"),
           Row("5", "agplace", "w/ ODE, block 1 <- block L (AGPlace)", _sat("agplace"), "w/ ODE"),
           Row("5", "first_to_last", "w/ ODE, block 1 -> block L", _sat("first_to_last"), "block 1 -> block L")),
          "AGPlace is both the paper's 'w/ ODE' and its 'block 1 <- block L' row (the same model; the "
          "paper prints the same numbers twice)."),
    Table("6", "Table 6: aerial modality (image + point cloud queries)", "Table 6", ("camera + LiDAR",),
          (Row("6", "satellite", "satellite", {"camera + LiDAR": Cell(training("agplace", "satellite"), "plain",
                                                                      "satellite")}, "satellite",
               {"camera + LiDAR": "KITTI360-AG"}),
           Row("6", "roadmap", "road map", {"camera + LiDAR": Cell(training("agplace", "roadmap"), "plain",
                                                                   "roadmap")}, "roadmap",
               {"camera + LiDAR": "KITTI360-AG"}),
           Row("6", "both", "satellite + road map",
               {"camera + LiDAR": Cell(training("agplace", "both"), "plain", "both")}, "satellite + roadmap",
               {"camera + LiDAR": "KITTI360-AG"})),
          "satellite and road map: the one-map-type models of Table 1; satellite + road map: the dataset "
          "config's two-encoder model, trained on both map types, descriptors averaged."),
    Table("whitening", "Whitening: descriptors whitened with a transform fitted on the training split "
          "(eval.py --whiten; the same checkpoints, no retraining)", None, ("satellite", "road map"),
          (Row("whitening", "agplace", "AGPlace", _sat_road("agplace")),
           Row("whitening", "agplace_whiten", "AGPlace + whitening", _sat_road("agplace", "whiten")),
           Row("whitening", "image_gem", METHODS["image_gem"].label, _sat_road("image_gem")),
           Row("whitening", "image_gem_whiten", METHODS["image_gem"].label + " + whitening",
               _sat_road("image_gem", "whiten"))),
          "Not in the paper."),
)
TABLE_IDS = tuple(t.id for t in TABLES)


def table(table_id: str) -> Table:
    for t in TABLES:
        if t.id == table_id:
            return t
    raise PlanError(f"no table {table_id!r} (tables: {', '.join(TABLE_IDS)})")


def select_rows(tables: list[str] | None = None, rows: list[str] | None = None) -> list[Row]:
    """The rows of ``tables`` (default: all) named by ``rows`` (``<table>:<name>`` or a bare name matching
    that row in every selected table; default: all of them). A name that matches nothing is an error."""
    chosen = [table(t) for t in (tables or TABLE_IDS)]
    candidates = [r for t in chosen for r in t.rows]
    if not rows:
        return candidates
    out, unknown = [], []
    for name in rows:
        hit = [r for r in candidates if name in (r.key, r.name)]
        if not hit:
            unknown.append(name)
        out += [r for r in hit if r not in out]
    if unknown:
        names = ", ".join(r.key for r in candidates)
        raise PlanError(f"--rows: no row {', '.join(map(repr, unknown))} in the selected tables (rows: {names})")
    return out


def trainings_of(rows: list[Row]) -> list[Training]:
    """The distinct trainings the rows need, in row order."""
    return list(dict.fromkeys(t for r in rows for t in r.trainings()))


def evals_of(rows: list[Row]) -> dict[tuple[str, str], tuple[set[str], set[str]]]:
    """(training id, variant) -> (database map types, drops) that the rows' cells read from that eval."""
    out: dict[tuple[str, str], tuple[set[str], set[str]]] = {}
    for r in rows:
        for c in r.cells.values():
            maps, drops = out.setdefault((c.training.id, c.variant), (set(), set()))
            maps.add(c.maptype)
            drops.add(c.drop)
    return out
