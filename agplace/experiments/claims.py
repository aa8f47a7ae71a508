"""The paper's comparative claims and whether the reproduced tables bear them out.

Each claim is one or more comparisons "cell A beats cell B" on R@1 at 25 m. A comparison is judged on the
per-seed paired differences d_s = A_s - B_s over the seeds both cells have (same seed: same data order and
initialisation seed), with their mean m and sample standard deviation s (ddof = 1):

- **holds**: m > 2 s;
- **does not hold**: m < -2 s (B beats A by more than the noise);
- **within noise**: |m| <= 2 s;
- **undetermined**: one common seed only (no noise estimate); **not run**: no common seed.

A claim with several comparisons does not hold when any of them does not hold; otherwise it is not run
when none was run, incomplete when some were not, undetermined when some had one seed only, holds when all
hold and is within noise when all are either.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

from .paper_numbers import PaperCell, paper_cell

HOLDS, FAILS, NOISE = "holds", "does not hold", "within noise"
UNDETERMINED, NOT_RUN, INCOMPLETE = "undetermined (one seed)", "not run", "incomplete (some comparisons not run)"
METRIC = "R@1"
SD_FACTOR = 2.0


@dataclass(frozen=True)
class CellRef:
    """A cell of the reproduced tables: table id, row name, column."""

    table: str
    row: str
    column: str

    def __str__(self) -> str:
        return f"Table {self.table} / {self.row} / {self.column}"


@dataclass(frozen=True)
class Comparison:
    better: CellRef
    worse: CellRef
    paper: tuple[PaperCell, PaperCell] | None = None


@dataclass(frozen=True)
class Claim:
    id: str
    text: str
    comparisons: tuple[Comparison, ...]


def mean_sd(values: Sequence[float]) -> tuple[float | None, float | None]:
    """(mean, sample standard deviation with ddof = 1); None where undefined (no value; one value for sd)."""
    n = len(values)
    if n == 0:
        return None, None
    m = sum(values) / n
    if n == 1:
        return m, None
    return m, math.sqrt(sum((v - m) ** 2 for v in values) / (n - 1))


def judge(differences: Sequence[float]) -> str:
    """The verdict on per-seed differences A - B (module docstring)."""
    m, s = mean_sd(differences)
    if m is None:
        return NOT_RUN
    if s is None:
        return UNDETERMINED
    if m > SD_FACTOR * s:
        return HOLDS
    if m < -SD_FACTOR * s:
        return FAILS
    return NOISE


def combine(verdicts: Sequence[str]) -> str:
    """The verdict of a claim from those of its comparisons (module docstring)."""
    if any(v == FAILS for v in verdicts):
        return FAILS
    if all(v == NOT_RUN for v in verdicts):
        return NOT_RUN
    if any(v == NOT_RUN for v in verdicts):
        return INCOMPLETE
    if any(v == UNDETERMINED for v in verdicts):
        return UNDETERMINED
    return HOLDS if all(v == HOLDS for v in verdicts) else NOISE


def _pc(table: str, row: str, column: str) -> PaperCell:
    return paper_cell(table, row, column)


def _vs(better: tuple[str, str, str], worse: tuple[str, str, str], paper=None) -> Comparison:
    return Comparison(CellRef(*better), CellRef(*worse), paper)


_T1_PAPER_COL = {"satellite": "satellite", "road map": "road map"}
_SINGLE = {"image_gem": "CosPlace (ResNet-18)", "image_netvlad": None, "image_mixvpr": "MixVPR (ResNet-18)",
           "lidar_gem": "MinkLoc3DV2", "lidar_range": None}


def _t1(row: str, column: str, paper_row: str | None) -> Comparison:
    paper = (_pc("Table 1", "AGPlace", column), _pc("Table 1", paper_row, column)) if paper_row else None
    return _vs(("1", "agplace", column), ("1", row, column), paper)


CLAIMS: tuple[Claim, ...] = (
    Claim("multimodal", "multi-modal AGPlace beats every single-modal baseline (camera or LiDAR alone)",
          tuple(_t1(r, c, p) for r, p in _SINGLE.items() for c in ("satellite", "road map"))),
    Claim("manifold_vs_late", "the fusion manifold (AGPlace) beats late fusion",
          tuple(_t1("late_fusion", c, "MinkLoc++") for c in ("satellite", "road map"))),
    Claim("ode", "the ODE update beats the MLP and the attention updates",
          (_vs(("5", "agplace", "satellite"), ("5", "update_mlp", "satellite"),
               (_pc("Table 5", "w/ ODE", "satellite"), _pc("Table 5", "w/ MLP", "satellite"))),
           _vs(("5", "agplace", "satellite"), ("5", "update_attention", "satellite"),
               (_pc("Table 5", "w/ ODE", "satellite"), _pc("Table 5", "w/ attention", "satellite"))))),
    Claim("direction", "fusing last-to-first (block L -> block 1) beats first-to-last",
          (_vs(("5", "agplace", "satellite"), ("5", "first_to_last", "satellite"),
               (_pc("Table 5", "block 1 <- block L", "satellite"),
                _pc("Table 5", "block 1 -> block L", "satellite"))),)),
    Claim("stage1", "stage 1 (the fusion manifold) helps",
          (_vs(("4", "agplace", "satellite"), ("4", "no_stage1", "satellite"),
               (_pc("Table 4", "full", "satellite"), _pc("Table 4", "full w/o stage 1", "satellite"))),)),
    Claim("stage2", "stage 2 (modal-wise fusion) helps",
          (_vs(("4", "agplace", "satellite"), ("4", "no_stage2", "satellite"),
               (_pc("Table 4", "full", "satellite"), _pc("Table 4", "full w/o stage 2", "satellite"))),)),
    Claim("mvmm", "the MVMM loss helps",
          (_vs(("4", "agplace", "satellite"), ("4", "no_mvmm", "satellite"),
               (_pc("Table 4", "full", "satellite"), _pc("Table 4", "full w/o L_MVMM", "satellite"))),)),
    Claim("aerial_fusion", "fusing satellite + road map beats either alone",
          tuple(_vs(("6", "both", "camera + LiDAR"), ("6", single, "camera + LiDAR"),
                    (_pc("Table 6", "satellite + roadmap", "KITTI360-AG"), _pc("Table 6", single, "KITTI360-AG")))
                for single in ("satellite", "roadmap"))),
)


def evaluate_comparison(comp: Comparison, values: dict[CellRef, dict[int, float]]) -> dict:
    """One comparison as a JSON record: per-seed values of both cells (``values[cell][seed]``), the paired
    differences, their mean and sd, the verdict, and the paper's two cells and difference."""
    a, b = values.get(comp.better, {}), values.get(comp.worse, {})
    seeds = sorted(set(a) & set(b))
    diffs = [a[s] - b[s] for s in seeds]
    m, s = mean_sd(diffs)
    out = {"better": str(comp.better), "worse": str(comp.worse), "metric": METRIC, "seeds": seeds,
           "differences": diffs, "mean_difference": m, "sd_difference": s, "verdict": judge(diffs)}
    if comp.paper:
        pa, pb = comp.paper
        out["paper"] = {"better": pa.as_dict(), "worse": pb.as_dict(), "difference": round(pa.r1 - pb.r1, 2)}
    return out


def evaluate_claims(values: dict[CellRef, dict[int, float]], claims: Sequence[Claim] = CLAIMS) -> list[dict]:
    """Every claim as a JSON record with its comparisons and the combined verdict."""
    out = []
    for claim in claims:
        comps = [evaluate_comparison(c, values) for c in claim.comparisons]
        out.append({"id": claim.id, "claim": claim.text, "metric": METRIC,
                    "verdict": combine([c["verdict"] for c in comps]), "comparisons": comps})
    return out
