"""The robustness table: one recipe on towns made with each nuisance of real data, beside the clean town.

Each condition is a set of ``datasets_tools synthtown`` options (``datasets_tools/synthtown/nuisances.py``):
its towns are generated, built, trained on and evaluated by the multi-town runner
(:mod:`agplace.experiments.towns`, the ``frames`` variant: one pass, the geometric re-ranking and the
geometric floor, with chance) in a root of its own, ``<root>-<condition>``, resumably; the clean condition
can instead be read from an existing multi-town report (``--clean-json``) holding the same towns. The table
puts, per condition, AGPlace's rows (both map types; camera + LiDAR, each sensor failing, re-ranked, and
the satellite alone) beside the floor and chance of the same town.

Baselines (``--methods``, :data:`METHODS`: the strongest of the paper tables, and AGPlace with the
symmetry-consistency term) train on the same towns:
each method's runs go to ``<root>-<method>-<condition>`` with the condition's towns shared
(``--towns-root <root>-<condition>/towns``, or ``--clean-towns-root`` for a clean condition read from
another report), its config after the dataset config, and the table adds its one-pass row (both map
types, the sensors it has) per condition.

``--grid`` adds the 25 m grid database (the runner's ``grid2x`` variant, the deployment setting: the
query's position unknown) to every run, in a second table; ``--tta`` AGPlace's frames database under the 8
test-time symmetries, and with ``--grid`` its grid database under them too (``grid2x-tta``; a rerun gives
the same flags: a run's report holds the variants it was asked for).
``--correct-positions`` gives each condition
but clean a twin, ``<condition>-corrected``: ``datasets_tools verify --alignment`` finds each frame's
offset on the condition's own dataset, and the twin's datasets are built from the same towns with
``build --position-offsets`` (what a user with GNSS errors or a misregistered map would do). Several town
seeds: each cell is the mean over the towns its condition was run on, and says so when they are fewer.
``--grid-only`` evaluates only the grid database, ``--no-agplace`` runs only the baselines (on towns made
again where the condition's are gone), and ``--keep-json`` fills the cells this run's reports lack from an
earlier table (runs whose folders are not here), recording which cells were kept.
"""

from __future__ import annotations

import argparse
import json
import shlex
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

from agplace.common.files import atomic_write_text

from . import towns

CONDITIONS: dict[str, str] = {
    "clean": "",
    "gnss": "--gnss-bias 1.0 --gnss-walk 1.5 --gnss-heading 1.0",
    "misregistration": "--misregistration 2.0",
    "off-nadir": "--off-nadir 30",
    "capture-time": "--changed-buildings 0.04 --foliage 0.5",
    "living-street": "--traffic 3 --pedestrians 10",
    "sensors": "--exposure 0.3 --white-balance 0.05 --tile-jpeg 80",
    "realism": "--realism",
}
"""Condition -> its synthtown options (the strengths are REALISM's, datasets_tools.synthtown.nuisances)."""

FLOOR, CHANCE = "geometric floor (LiDAR + heading)", "chance (random ranking)"

ROWS: tuple[tuple[str, str, str], ...] = (
    ("both", "camera + LiDAR", "AGPlace, one pass"),
    ("both", "camera + LiDAR, re-ranked", "AGPlace, re-ranked"),
    ("both", "camera failing", "AGPlace, camera failing"),
    ("both", "LiDAR failing", "AGPlace, LiDAR failing"),
    ("satellite", "camera + LiDAR", "AGPlace, satellite alone"),
    ("roadmap", FLOOR, "floor, road map"),
    ("satellite", FLOOR, "floor, satellite"),
    ("-", CHANCE, "chance"),
)
"""(map type, the runner's sensors label, the label here) of the frames database's rows the table shows."""

GRID_VARIANT = "grid2x"
"""The multi-town runner's variant of the 25 m grid database (every second point of the dataset's 12.5 m grid;
one pass, the geometric re-ranking and the floor with its search widened to the stride)."""

GRID_ROWS: tuple[tuple[str, str, str], ...] = (
    ("both", "camera + LiDAR", "AGPlace, one pass"),
    ("both", "camera + LiDAR, re-ranked", "AGPlace, re-ranked"),
    ("roadmap", FLOOR, "floor, road map"),
    ("satellite", FLOOR, "floor, satellite"),
    ("-", CHANCE, "chance"),
)
"""The grid database's rows (``--grid``), as :data:`ROWS`."""

TTA_VARIANT = "frames-tta"
"""The runner's variant of the frames database under the 8 test-time symmetries (``--tta``)."""

TTA_ROWS: tuple[tuple[str, str, str], ...] = (("both", "camera + LiDAR", "AGPlace, symmetries"),)
"""Its row in the frames table (and the grid's), after AGPlace's one pass and the baselines."""

GRID_TTA_VARIANT = "grid2x-tta"
"""The runner's variant of the 25 m grid database under the 8 test-time symmetries (``--grid --tta``: every
query and grid tile described 8 times; no re-ranking, no floor)."""

CORRECTED = "-corrected"
"""Suffix of a condition's twin whose positions were corrected (``--correct-positions``)."""

METHODS: dict[str, tuple[str, str]] = {
    "lidar_range": ("configs/baselines/lidar_range.yaml", "LiDAR range image"),
    "late_fusion": ("configs/baselines/late_fusion.yaml", "late fusion"),
    "image_gem": ("configs/baselines/image_gem.yaml", "camera GeM"),
    "agplace_symmetry": ("configs/ablations/symmetry_consistency.yaml", "AGPlace + symmetry consistency"),
}
"""Method -> (its config, passed after configs/synthtown.yaml; its label in the table): the baselines, and
AGPlace trained with the symmetry-consistency term (:mod:`agplace.symmetry_pair`)."""

TTA_METHODS = ("agplace_symmetry",)
"""The methods that ``--tta`` also evaluates under the 8 test-time symmetries (AGPlace's variants; a
baseline stays one pass)."""

TUNING_SEEDS = (0, 1)
"""The towns the demo recipe's choices were made on (docs/training.md): never reported here."""


def condition_root(root: Path, name: str, method: str | None = None) -> Path:
    """``<root>-<name>`` (``name`` may carry :data:`CORRECTED`), or ``<root>-<method>-<name>``."""
    return Path(f"{root}-{name}") if method is None else Path(f"{root}-{method}-{name}")


def base_condition(key: str) -> str:
    """The condition a key names: ``gnss-corrected`` -> ``gnss``."""
    return key[:-len(CORRECTED)] if key.endswith(CORRECTED) else key


def offsets_file(root: Path, name: str, stem: str) -> Path:
    """Where condition ``name``'s corrected twin keeps the offsets of town ``stem`` (e.g. ``demo-11``)."""
    return condition_root(root, name + CORRECTED) / "offsets" / f"{stem}.csv"


def towns_argv(key: str, seeds: list[int], root: Path, extra: list[str], method: str | None = None,
               towns_root: Path | None = None, grid: bool = False, tta: bool = False,
               frames: bool = True) -> list[str]:
    """The multi-town runner's arguments for condition ``key`` (AGPlace, or baseline ``method`` on the
    condition's towns: ``towns_root``, default AGPlace's ``<root>-<key>/towns``). ``grid`` adds the 25 m grid
    database (:data:`GRID_VARIANT`), ``tta`` the frames database under the symmetries (:data:`TTA_VARIANT`)
    and, with ``grid``, the grid's (:data:`GRID_TTA_VARIANT`); ``frames`` false leaves out the frames
    database (the grid alone).
    A corrected twin (``<condition>-corrected``) builds its datasets with
    the offsets :func:`correct_positions` wrote (``--build-args``, one file per town)."""
    r = condition_root(root, key, method)
    name = base_condition(key)
    argv = ["--seeds", *map(str, seeds), "--tuning-seeds", *map(str, TUNING_SEEDS),
            "--variants", *(["frames"] if frames else []), *([TTA_VARIANT] if tta and frames else []),
            *([GRID_VARIANT] if grid else []), *([GRID_TTA_VARIANT] if grid and tta else []),
            "--root", str(r),
            "--out-json", str(r / "towns.json"), "--out-md", str(r / "towns.md"), *extra]
    if method is not None:
        argv += ["--config", "configs/synthtown.yaml", "--config", METHODS[method][0],
                 "--towns-root", str(towns_root or condition_root(root, key) / "towns")]
    if CONDITIONS[name]:
        argv.append(f"--town-args={CONDITIONS[name]}")
    if key != name:
        preset = towns.parser().parse_args(argv).preset
        argv.append(f"--build-args=--position-offsets {offsets_file(root, name, preset + '-{seed}')}")
    return argv


def run_alignment(dataset: Path, csv: Path, log: Path) -> None:
    """``datasets_tools verify DATASET --alignment --offsets-csv CSV`` in a child process (output to ``log``).
    A drive flagged for its offsets is what a corrected twin is for: only a missing CSV is a failure."""
    log.parent.mkdir(parents=True, exist_ok=True)
    with open(log, "a", encoding="utf-8") as f:
        status = subprocess.run([sys.executable, "-m", "datasets_tools", "verify", str(dataset), "--alignment",
                                 "--offsets-csv", str(csv)], cwd=towns.REPO, stdout=f, stderr=subprocess.STDOUT,
                                check=False).returncode
    if not csv.is_file():
        raise RuntimeError(f"verify --alignment of {dataset} exited {status} without writing {csv} (see {log})")


def correct_positions(name: str, seeds: list[int], root: Path, extra: list[str],
                      align: Callable[[Path, Path, Path], None] = run_alignment) -> None:
    """Prepare condition ``name``'s corrected twin: each town's offsets from ``verify --alignment`` on the
    condition's own dataset (kept once written: a rerun resumes), and the twin's towns folder holding the
    condition's towns (linked: the same town, only the dataset built from it differs)."""
    job = towns.job_of(towns.parser().parse_args(towns_argv(name, seeds, root, extra)))
    twin = towns.job_of(towns.parser().parse_args(towns_argv(name + CORRECTED, seeds, root, extra)))
    for seed in seeds:
        dataset, csv = job.ag_dir(seed), offsets_file(root, name, job.town_dir(seed).name)
        if not (dataset / "meta.json").is_file():
            raise RuntimeError(f"{name}: town {seed}'s dataset {dataset} is not built: run the condition first")
        if not csv.is_file():
            print(f"[robustness] {name}: verify --alignment of {dataset} -> {csv}", file=sys.stderr)
            align(dataset, csv, csv.with_suffix(".log"))
        link = twin.town_dir(seed)
        if not link.exists():
            link.parent.mkdir(parents=True, exist_ok=True)
            link.symlink_to(job.town_dir(seed).resolve(), target_is_directory=True)


def rows_of(report: dict, seeds: list[int], variant: str = "frames",
            rows: tuple[tuple[str, str, str], ...] = ROWS) -> dict[str, dict]:
    """{label: {"R@1": ..., "R@5": ..., "R@10": ..., "seeds": [...], "median_m": ...}} from a multi-town
    report's ``variant``: the mean over those of ``seeds`` the row has (per-town values under "towns")."""
    found = next((v for v in report.get("variants", []) if v["name"] == variant), None)
    if found is None:
        return {}
    out = {}
    candidates = list(found.get("rows", [])) + list(found.get("floor") or [])
    chance = found.get("chance")
    if chance:
        candidates.append(dict(chance, maptype="-", sensors=CHANCE))
    for maptype, sensors, label in rows:
        row = next((r for r in candidates if r["maptype"] == maptype and r["sensors"] == sensors), None)
        if row is None:
            continue
        per_town = {t["town"]: t for t in row["towns"]}
        have = [s for s in seeds if s in per_town]
        if not have:
            continue
        cell = {"towns": {}, "seeds": have}
        for k in ("R@1", "R@5", "R@10"):
            values = [per_town[s][k]["mean"] for s in have]
            cell[k] = sum(values) / len(values)
            cell["towns"][k] = values
        pos = row.get("position_m") or {}
        if pos.get("median") and len(pos["median"].get("values", [])) == len(row["towns"]):
            order = [t["town"] for t in row["towns"]]
            medians = [pos["median"]["values"][order.index(s)] for s in have]
            cell["median_m"] = sum(medians) / len(medians)
        out[label] = cell
    return out


def _read(path: Path) -> dict:
    try:
        return json.loads(Path(path).read_text())
    except (OSError, ValueError):
        return {}


def read_table(path: Path) -> dict:
    """An earlier robustness table (``--keep-json``); ValueError naming the file when it is not one."""
    table = _read(path)
    if not table.get("conditions"):
        raise ValueError(f"{path}: not a robustness table (missing, unreadable or without conditions)")
    return table


def cells_of(report: dict, seeds: list[int]) -> dict[str, dict]:
    """A runner report's rows: ``rows`` the frames database's (one pass, and under the symmetries where
    run), ``grid_rows`` the 25 m grid's (the same two)."""
    return {"rows": {**rows_of(report, seeds), **rows_of(report, seeds, TTA_VARIANT, TTA_ROWS)},
            "grid_rows": {**rows_of(report, seeds, GRID_VARIANT, GRID_ROWS),
                          **rows_of(report, seeds, GRID_TTA_VARIANT, TTA_ROWS)}}


def method_label(method: str) -> str:
    return f"{METHODS[method][1]}, one pass"


def method_tta_label(method: str) -> str:
    return f"{METHODS[method][1]}, symmetries"


def condition_label(key: str) -> str:
    name = base_condition(key)
    return name if key == name else f"{name}, positions corrected"


def keep_cells(entry: dict, earlier: dict | None, source: Path, own_report: bool) -> None:
    """Fill ``entry`` (a condition of :func:`collect`) with the cells of the same condition in an earlier
    table (``earlier``, read from ``source``) that its own reports lack: its frames and grid rows, its
    baselines' reports and, without its own report (``own_report`` false), that report's path, commit, CPU and
    build arguments. A cell a report holds is never replaced. What was kept is recorded under ``kept``."""
    if not earlier:
        return
    kept: dict[str, list[str]] = {}
    for key in ("rows", "grid_rows"):
        labels = [label for label in earlier.get(key, {}) if label not in entry[key]]
        entry[key].update({label: earlier[key][label] for label in labels})
        if labels:
            kept[key] = labels
    methods = [m for m in earlier.get("method_reports", {}) if m not in entry["method_reports"]]
    entry["method_reports"].update({m: earlier["method_reports"][m] for m in methods})
    if methods:
        kept["method_reports"] = methods
    if not own_report and earlier.get("report"):
        for k in ("report", "git", "build_args"):
            entry[k] = earlier.get(k, entry[k])
        entry["cpus"] = earlier.get("cpus", []) + [c for c in entry["cpus"] if c not in earlier.get("cpus", [])]
        kept["report"] = [entry["report"]]
    if kept:
        entry["kept"] = {"from": str(source), **kept}


def collect(conditions: list[str], seeds: list[int], root: Path, clean_json: Path | None,
            methods: list[str] = (), keep_json: Path | None = None, earlier: dict | None = None) -> dict:
    """The table's data: per condition (a name of :data:`CONDITIONS`, or one with :data:`CORRECTED`) its
    options, where its reports are, its towns, its frames-database rows (AGPlace's, the floor, chance, each
    baseline method's one-pass row) and its 25 m grid rows where it was run with them. A corrected twin
    without a report is left out. ``keep_json``: an earlier table whose cells fill what this run's reports
    lack (:func:`keep_cells`; its runs' folders may be gone), ``earlier`` that table when already read. The
    floor's rows and chance, which need no model, come from a baseline's report where neither AGPlace's nor
    the earlier table has them (recorded under ``non_learned_from``)."""
    if earlier is None:
        earlier = read_table(keep_json) if keep_json else {}
    earlier_by_key = {c["key"]: c for c in earlier.get("conditions", [])}
    methods = list(methods) + [m for m in earlier.get("methods", []) if m not in methods]
    table = {"generated": time.strftime("%Y-%m-%d %H:%M:%S %z"), "seeds": seeds, "methods": methods,
             "conditions": []}
    for key in conditions:
        path = clean_json if key == "clean" and clean_json else condition_root(root, key) / "towns.json"
        report = _read(path)
        if key != base_condition(key) and not report and key not in earlier_by_key:
            continue  # a corrected twin never run: no row (a condition never run shows its "-" row)
        entry = {"name": condition_label(key), "key": key, "town_args": CONDITIONS[base_condition(key)],
                 "build_args": report.get("build_args", []), "report": str(path), "git": report.get("git"),
                 "cpus": report.get("cpus", []),
                 **cells_of(report, seeds), "method_reports": {}}
        non_learned: dict[str, dict] = {"rows": {}, "grid_rows": {}}
        for m in methods:
            mpath = condition_root(root, key, m) / "towns.json"
            mreport = _read(mpath)
            found = cells_of(mreport, seeds)
            for part, rows in (("rows", ROWS), ("grid_rows", GRID_ROWS)):
                for *_, label in (r for r in rows if r[1] in (FLOOR, CHANCE)):
                    if label in found[part]:
                        non_learned[part].setdefault(label, (found[part][label], str(mpath)))
            entry["cpus"] += [cpu for cpu in mreport.get("cpus", []) if cpu not in entry["cpus"]]
            if "AGPlace, one pass" in found["rows"]:  # a method not run on this condition shows as "-"
                entry["method_reports"][m] = str(mpath)
            for part, cells in found.items():  # the runner names a method's rows as AGPlace's
                for own, label in (("AGPlace, one pass", method_label(m)),
                                   ("AGPlace, symmetries", method_tta_label(m))):
                    if own in cells:
                        entry[part][label] = cells[own]
        keep_cells(entry, earlier_by_key.get(key), keep_json, bool(report))
        for part, found in non_learned.items():  # the floor and chance need no model: any run of the towns has them
            for label, (cell, mpath) in found.items():
                if label not in entry[part]:
                    entry[part][label] = cell
                    entry.setdefault("non_learned_from", {})[f"{part}: {label}"] = mpath
        first = entry["rows"].get("AGPlace, one pass") or next(iter(entry["rows"].values()), None)
        entry["seeds"] = first["seeds"] if first else []
        table["conditions"].append(entry)
    return table


def _cell(cell: dict | None, seeds: list[int]) -> str:
    if cell is None:
        return "-"
    text = f"{cell['R@1']:.1f} / {cell['R@5']:.1f} / {cell['R@10']:.1f}"
    return text if cell["seeds"] == seeds else f"{text} (town {', '.join(map(str, cell['seeds']))})"


def _options(c: dict) -> str:
    opts = f"`{c['town_args'] or '(none)'}`"
    return opts + (f" + build `{' '.join(c['build_args'])}`" if c.get("build_args") else "")


def _table(conditions: list[dict], key: str, labels: list[str]) -> list[str]:
    lines = ["| condition | synthtown options | towns | " + " | ".join(labels) + " | re-ranked median error (m) |",
             "|---|---|---|" + "---|" * (len(labels) + 1)]
    for c in conditions:
        rows = c[key]
        med = rows.get("AGPlace, re-ranked", {}).get("median_m")
        lines.append(f"| {c['name']} | {_options(c)} | {', '.join(map(str, c['seeds'])) or '-'} | "
                     + " | ".join(_cell(rows.get(lab), c["seeds"]) for lab in labels)
                     + f" | {'-' if med is None else f'{med:.1f}'} |")
    return lines


def render(table: dict) -> str:
    methods = [method_label(m) for m in table.get("methods", [])]
    labels = [label for *_, label in ROWS]
    tta = [label for *_, label in TTA_ROWS] + [method_tta_label(m) for m in table.get("methods", [])]
    labels[1:1] = methods + [label for label in tta if any(label in c["rows"] for c in table["conditions"])]
    lines = ["# Robustness: the demo recipe on towns with the nuisances of real data", "",
             f"Generated {table['generated']} by `benchmarks/robustness.py`. Town seeds "
             f"{', '.join(map(str, table['seeds']))} (reporting towns: nothing was chosen on them); demo preset, "
             "`configs/synthtown.yaml` as it was at each report's commit (the reports' `git`), training seed 0; "
             "test split, R@1 / R@5 / R@10 at 25 m in percent, one forward pass unless the row says re-ranked "
             "or symmetries, each cell the mean over the condition's towns (a cell over fewer names its towns); "
             "the floor is the non-learned geometric baseline (LiDAR + heading "
             "against each tile, with its shift search), chance a random ranking. Each condition is a town of the "
             "same seed made with those synthtown options (docs/datasets.md, \"Nuisances of real data\"); a "
             "condition with its positions corrected is the same town, its dataset built with the offsets "
             "`datasets_tools verify --alignment` found on the condition's own dataset (its evaluation's positions "
             "are the corrected ones). The median position error is the re-ranked rows' own. A baseline's "
             "one-pass row (its config from configs/baselines/ or configs/ablations/ after the demo config, the "
             "same towns, budget and training seed) uses the sensors it has. CPU: "
             + (", ".join(sorted({cpu for c in table["conditions"] for cpu in c.get("cpus", [])})) or "not recorded")
             + ".", "", "## Frames database (a tile centred on every test "
             "frame)", ""]
    lines += _table(table["conditions"], "rows", labels)
    gridded = [c for c in table["conditions"] if c.get("grid_rows")]
    if gridded:
        glabels = [label for *_, label in GRID_ROWS]
        glabels[1:1] = [m for m in methods + tta if any(m in c["grid_rows"] for c in gridded)]
        lines += ["", "## 25 m grid database (the town's tiles on a 25 m grid: the query's position unknown)", "",
                  "The conditions run with the grid database (`--grid`); the floor's shift search is widened to "
                  "+-12.5 m, the stride's half.", ""]
        lines += _table(gridded, "grid_rows", glabels)
    kept = [c for c in table["conditions"] if c.get("kept")]
    if kept:
        lines += ["", f"Cells kept from an earlier table, `{kept[0]['kept']['from']}` (`--keep-json`; their runs' "
                  "folders were not at hand; each condition's `kept` in the JSON names them), frames + grid: "
                  + ", ".join(f"{c['name']} {len(c['kept'].get('rows', []))} + {len(c['kept'].get('grid_rows', []))}"
                              for c in kept) + "."]
    lines += ["", "Reports per condition: " + ", ".join(f"{c['name']}: `{c['report']}`" for c in table["conditions"])]
    if table.get("methods"):
        lines.append("Baselines' reports: " + ", ".join(f"`{p}`" for c in table["conditions"]
                                                          for p in c.get("method_reports", {}).values()))
    lines.append("")
    return "\n".join(lines)


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="robustness.py", description=__doc__.split("\n\n")[0],
        epilog="Each condition's runs are the multi-town runner's (benchmarks/towns.py), in <root>-<condition>; a "
               "rerun resumes them. Expected time per condition and town: about 9 minutes on the 2-core machine.")
    p.add_argument("--seeds", nargs="+", type=int, default=[11], help="town seeds (default: 11, a reporting town)")
    p.add_argument("--conditions", nargs="+", choices=list(CONDITIONS), default=list(CONDITIONS),
                   help="the conditions, in the table's order (default: all)")
    p.add_argument("--root", type=Path, default=Path("runs/robust"), help="runs go to ROOT-<condition>")
    p.add_argument("--clean-json", type=Path, default=None,
                   help="take the clean condition from this multi-town report (e.g. benchmarks/results/towns.json, "
                        "which holds towns 11-13) instead of running it")
    p.add_argument("--methods", nargs="*", choices=list(METHODS), default=[],
                   help="baselines to train and evaluate on each condition's towns too (default: none; "
                        f"{', '.join(METHODS)}: configs/baselines/)")
    p.add_argument("--clean-towns-root", type=Path, default=None,
                   help="with --clean-json, where that report's towns are (e.g. runs/towns/towns), for the "
                        "baselines of the clean condition")
    p.add_argument("--towns-args", default="", metavar="ARGS",
                   help="extra arguments for the multi-town runner (e.g. '--town-workers 2')")
    p.add_argument("--grid", action="store_true",
                   help="evaluate the 25 m grid database too (one pass, re-ranked, the floor and chance; about 2 "
                        "minutes per run), in a second table")
    p.add_argument("--grid-only", action="store_true",
                   help="evaluate only the 25 m grid database (the frames rows then come from earlier reports or "
                        "--keep-json)")
    p.add_argument("--tta", action="store_true",
                   help="evaluate AGPlace's frames database (and that of --methods agplace_symmetry) under the 8 "
                        "test-time symmetries too (eval.py --tta dihedral; about a minute per run), a column of the "
                        "frames table; with --grid or --grid-only its grid database too, a column of the grid "
                        "table")
    p.add_argument("--correct-positions", action="store_true",
                   help="also run each condition (but clean) again on a dataset built with the offsets that "
                        "`datasets_tools verify --alignment` finds on the condition's own dataset, as a user would "
                        "correct their positions: <root>-<condition>-corrected, the table's row '<condition>, "
                        "positions corrected'")
    p.add_argument("--no-agplace", action="store_true",
                   help="run only the --methods on each condition's towns (made if missing), not AGPlace: its rows "
                        "come from its reports or --keep-json")
    p.add_argument("--keep-json", type=Path, default=None,
                   help="an earlier table (e.g. benchmarks/results/robustness.json) whose cells fill what this "
                        "run's reports lack (runs whose folders are gone); a cell a report holds replaces it")
    p.add_argument("--report-only", action="store_true", help="only gather the reports into the table")
    p.add_argument("--out-json", type=Path, default=Path("benchmarks/results/robustness.json"))
    p.add_argument("--out-md", type=Path, default=Path("benchmarks/results/robustness.md"))
    return p


def table_keys(conditions: list[str], corrected: bool) -> list[str]:
    """The table's conditions in order: each, then (``corrected``) its corrected twin (none for clean)."""
    return [k for name in conditions for k in ([name] + ([name + CORRECTED] if corrected and name != "clean"
                                                           else []))]


def main(argv: list[str] | None = None, run_towns: Callable[[list[str]], int] = towns.main,
         align: Callable[[Path, Path, Path], None] = run_alignment) -> int:
    """Run every condition (unless ``--report-only``), then write the table; 0 when all finished, 1 when a
    condition's runner reported failures (or its offsets could not be found), 2 for bad arguments."""
    args = parser().parse_args(argv)
    status = 0
    if args.no_agplace and not args.methods:
        print("error: --no-agplace needs --methods (there is nothing else to run)", file=sys.stderr)
        return 2
    try:
        earlier = read_table(args.keep_json) if args.keep_json else {}
    except ValueError as e:
        print(f"error: --keep-json {e}", file=sys.stderr)
        return 2
    if not args.report_only:
        extra = shlex.split(args.towns_args)
        if args.methods and args.clean_json and "clean" in args.conditions and args.clean_towns_root is None:
            print("error: --methods with --clean-json needs --clean-towns-root (where that report's towns are)",
                  file=sys.stderr)
            return 2
        for key in table_keys(args.conditions, args.correct_positions):
            name = base_condition(key)
            if key != name:
                try:
                    correct_positions(name, args.seeds, args.root, extra, align)
                except (RuntimeError, OSError) as e:
                    print(f"[robustness] {condition_label(key)}: {e}", file=sys.stderr)
                    status = 1
                    continue
            borrowed = key == "clean" and args.clean_json
            jobs = [] if borrowed or args.no_agplace else [(None, None)]
            jobs += [(m, args.clean_towns_root if borrowed else None) for m in args.methods]
            for method, towns_root in jobs:
                print(f"[robustness] {condition_label(key)}: {CONDITIONS[name] or 'no nuisance'}"
                      + (f", {METHODS[method][1]}" if method else ""), file=sys.stderr)
                rc = run_towns(towns_argv(key, args.seeds, args.root, extra, method, towns_root,
                                          args.grid or args.grid_only,
                                          args.tta and (method is None or method in TTA_METHODS),
                                          frames=not args.grid_only))
                if rc == 2:
                    return 2
                status = max(status, rc)
    table = collect(table_keys(args.conditions, args.correct_positions), args.seeds, args.root,
                    args.clean_json, args.methods, args.keep_json, earlier)
    atomic_write_text(args.out_json, json.dumps(table, indent=1) + "\n")
    atomic_write_text(args.out_md, render(table))
    print(f"wrote {args.out_json} and {args.out_md}")
    return status
