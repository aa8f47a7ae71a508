"""Runs carried over from an earlier report: seeds whose run folders are gone (another machine, a cleaned
results root) are taken from that report's JSON instead of being trained again.

The report holds every finished run's recall cells in its tables (each cell's per-seed values), and its
``runs`` list holds what was trained (checkpoint, seconds, the evals' reports). A carried run stands in for
a run of the current plan only when the report was made with the same budget (epochs, steps, test-time
symmetries, threshold, extra arguments) on the same dataset (name, map types, split counts and, for a
synthtown, the town's seed and preset parameters: the same streets rendered at another sensor resolution
are another dataset); runs
recorded with their spec hash must also have the current run's hash (the same config files, byte for
byte, and overrides). A run finished in the results root always wins over a carried one.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from .report import KS, load_report
from .runs import Budget, EvalResult, RunStatus

BUDGET_KEYS = ("dataset_config", "epochs", "max_steps", "tta", "threshold", "config_args", "train_args",
               "eval_args")
DATASET_KEYS = ("name", "maptypes", "counts", "town")


class CarryError(ValueError):
    """The report cannot be carried over (a different budget or dataset, or a malformed file)."""


@dataclass
class CarriedRun:
    """One (training, seed) of the earlier report: its status (evals with their cells) and its runs entry."""

    status: RunStatus
    entry: dict
    hash: str | None = None

    def covers(self, variant: str, maptypes: set[str], drops: set[str]) -> bool:
        ev = self.status.evals.get(variant)
        return ev is not None and all(f"{m}|{d}" in ev.cells for m in maptypes for d in drops)


@dataclass
class Carried:
    """The carried runs of one report, by (training id, seed), and where they came from."""

    path: Path
    git: str | None
    generated: str | None
    runs: dict[tuple[str, int], CarriedRun] = field(default_factory=dict)

    def source(self) -> dict:
        return {"report": str(self.path), "git": self.git, "generated": self.generated}


def _differences(old: dict, new: dict, keys: tuple[str, ...]) -> str:
    return ", ".join(f"{k} {old.get(k)!r} there, {new.get(k)!r} here" for k in keys if old.get(k) != new.get(k))


def _check(report: dict, path: Path, budget: Budget, dataset: dict) -> None:
    diff = _differences(report.get("budget") or {}, budget.as_dict(), BUDGET_KEYS)
    if diff:
        raise CarryError(f"{path}: made with another budget ({diff})")
    diff = _differences(report.get("dataset") or {}, dataset, DATASET_KEYS)
    if diff:
        raise CarryError(f"{path}: made on another dataset ({diff})")


def _cells_by_run(report: dict, path: Path) -> dict[tuple[str, int], dict[str, dict[str, dict[str, float]]]]:
    """(training, seed) -> variant -> "<maptype>|<drop>" -> {"R@1": .., "R@5": .., "R@10": ..} from the tables."""
    out: dict[tuple[str, int], dict[str, dict[str, dict[str, float]]]] = {}
    for t in report.get("tables", []):
        for r in t.get("rows", []):
            for column, rec in (r.get("cells") or {}).items():
                if "R@1" not in rec:
                    continue
                seeds = rec.get("seeds", [])
                for k in KS:
                    values = (rec.get(k) or {}).get("values", [])
                    if len(values) != len(seeds):
                        raise CarryError(f"{path}: table {t.get('id')} row {r.get('key')} column {column}: "
                                         f"{len(values)} {k} values for {len(seeds)} seeds")
                    for s, v in zip(seeds, values):
                        key = f"{rec['maptype']}|{rec['drop']}"
                        out.setdefault((rec["training"], int(s)), {}).setdefault(rec["variant"], {}) \
                            .setdefault(key, {})[k] = v
    return out


def load_carried(path: Path, budget: Budget, dataset: dict) -> Carried:
    """The evaluated runs of the report at ``path``; CarryError naming the file when its budget or dataset
    differ from this job's (``dataset``: the current header's dataset block)."""
    path = Path(path)
    try:
        report = load_report(path)
    except (FileNotFoundError, ValueError) as e:
        raise CarryError(str(e)) from None
    _check(report, path, budget, dataset)
    cells = _cells_by_run(report, path)
    carried = Carried(path=path, git=report.get("git"), generated=report.get("generated"))
    for entry in report.get("runs", []):
        key = (entry.get("training"), int(entry.get("seed", -1)))
        if entry.get("state") not in ("evaluated", "carried") or key not in cells:
            continue
        evals = {v: EvalResult(c, float((entry.get("evals") or {}).get(v, {}).get("seconds", 0.0)),
                               str((entry.get("evals") or {}).get(v, {}).get("report", "")))
                 for v, c in cells[key].items()}
        trained = {"carried_from": str(path), "checkpoint": entry.get("checkpoint"),
                   "checkpoint_kind": entry.get("checkpoint_kind"), "seconds": entry.get("train_seconds")}
        carried.runs[key] = CarriedRun(RunStatus(trained=trained, evals=evals), entry, entry.get("hash"))
    return carried
