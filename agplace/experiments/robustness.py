"""The robustness table: one recipe on towns made with each nuisance of real data, beside the clean town.

Each condition is a set of ``datasets_tools synthtown`` options (``datasets_tools/synthtown/nuisances.py``):
its towns are generated, built, trained on and evaluated by the multi-town runner
(:mod:`agplace.experiments.towns`, the ``frames`` variant: one pass, the geometric re-ranking and the
geometric floor, with chance) in a root of its own, ``<root>-<condition>``, resumably; the clean condition
can instead be read from an existing multi-town report (``--clean-json``) holding the same towns. The table
puts, per condition, AGPlace's rows (both map types; camera + LiDAR, each sensor failing, re-ranked, and
the satellite alone) beside the floor and chance of the same town.

Baselines (``--methods``, :data:`METHODS`: the strongest of the paper tables) train on the same towns:
each method's runs go to ``<root>-<method>-<condition>`` with the condition's towns shared
(``--towns-root <root>-<condition>/towns``, or ``--clean-towns-root`` for a clean condition read from
another report), its config after the dataset config, and the table adds its one-pass row (both map
types, the sensors it has) per condition.
"""

from __future__ import annotations

import argparse
import json
import shlex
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

ROWS: tuple[tuple[str, str, str], ...] = (
    ("both", "camera + LiDAR", "AGPlace, one pass"),
    ("both", "camera + LiDAR, re-ranked", "AGPlace, re-ranked"),
    ("both", "camera failing", "AGPlace, camera failing"),
    ("both", "LiDAR failing", "AGPlace, LiDAR failing"),
    ("satellite", "camera + LiDAR", "AGPlace, satellite alone"),
    ("roadmap", "geometric floor (LiDAR + heading)", "floor, road map"),
    ("satellite", "geometric floor (LiDAR + heading)", "floor, satellite"),
    ("-", "chance (random ranking)", "chance"),
)
"""(map type, the runner's sensors label, the label here) of the rows the table shows."""


METHODS: dict[str, tuple[str, str]] = {
    "lidar_range": ("configs/baselines/lidar_range.yaml", "LiDAR range image"),
    "late_fusion": ("configs/baselines/late_fusion.yaml", "late fusion"),
    "image_gem": ("configs/baselines/image_gem.yaml", "camera GeM"),
}
"""Baseline -> (its config, passed after configs/synthtown.yaml; its label in the table)."""

TUNING_SEEDS = (0, 1)
"""The towns the demo recipe's choices were made on (docs/training.md): never reported here."""


def condition_root(root: Path, name: str, method: str | None = None) -> Path:
    return Path(f"{root}-{name}") if method is None else Path(f"{root}-{method}-{name}")


def towns_argv(name: str, seeds: list[int], root: Path, extra: list[str], method: str | None = None,
               towns_root: Path | None = None) -> list[str]:
    """The multi-town runner's arguments for condition ``name`` (AGPlace, or baseline ``method`` on the
    condition's towns: ``towns_root``, default AGPlace's ``<root>-<condition>/towns``)."""
    r = condition_root(root, name, method)
    argv = ["--seeds", *map(str, seeds), "--tuning-seeds", *map(str, TUNING_SEEDS), "--variants", "frames",
            "--root", str(r),
            "--out-json", str(r / "towns.json"), "--out-md", str(r / "towns.md"), *extra]
    if method is not None:
        argv += ["--config", "configs/synthtown.yaml", "--config", METHODS[method][0],
                 "--towns-root", str(towns_root or condition_root(root, name) / "towns")]
    if CONDITIONS[name]:
        argv.append(f"--town-args={CONDITIONS[name]}")
    return argv


def rows_of(report: dict, seeds: list[int]) -> dict[str, dict]:
    """{label: {"R@1": ..., "R@5": ..., "R@10": ..., "median_m": ...}} over ``seeds`` (mean of the towns'
    values; per-town values under "towns") from a multi-town report's ``frames`` variant."""
    variant = next((v for v in report.get("variants", []) if v["name"] == "frames"), None)
    if variant is None:
        return {}
    out = {}
    candidates = list(variant.get("rows", [])) + list(variant.get("floor") or [])
    chance = variant.get("chance")
    if chance:
        candidates.append(dict(chance, maptype="-", sensors="chance (random ranking)"))
    for maptype, sensors, label in ROWS:
        row = next((r for r in candidates if r["maptype"] == maptype and r["sensors"] == sensors), None)
        if row is None:
            continue
        per_town = {t["town"]: t for t in row["towns"] if t["town"] in seeds}
        if len(per_town) != len(seeds):
            continue
        cell = {"towns": {}}
        for k in ("R@1", "R@5", "R@10"):
            values = [per_town[s][k]["mean"] for s in seeds]
            cell[k] = sum(values) / len(values)
            cell["towns"][k] = values
        pos = row.get("position_m") or {}
        if pos.get("median") and len(pos["median"].get("values", [])) == len(row["towns"]):
            order = [t["town"] for t in row["towns"]]
            medians = [pos["median"]["values"][order.index(s)] for s in seeds]
            cell["median_m"] = sum(medians) / len(medians)
        out[label] = cell
    return out


def _read(path: Path) -> dict:
    try:
        return json.loads(Path(path).read_text())
    except (OSError, ValueError):
        return {}


def method_label(method: str) -> str:
    return f"{METHODS[method][1]}, one pass"


def collect(conditions: list[str], seeds: list[int], root: Path, clean_json: Path | None,
            methods: list[str] = ()) -> dict:
    """The table's data: per condition its options, where its reports are and its rows (AGPlace's, the
    floor, chance, and each baseline method's one-pass row)."""
    table = {"generated": time.strftime("%Y-%m-%d %H:%M:%S %z"), "seeds": seeds, "methods": list(methods),
             "conditions": []}
    for name in conditions:
        path = clean_json if name == "clean" and clean_json else condition_root(root, name) / "towns.json"
        report = _read(path)
        entry = {"name": name, "town_args": CONDITIONS[name], "report": str(path), "git": report.get("git"),
                 "rows": rows_of(report, seeds), "method_reports": {}}
        for m in methods:
            mpath = condition_root(root, name, m) / "towns.json"
            mrow = rows_of(_read(mpath), seeds).get("AGPlace, one pass")
            if mrow is not None:  # a method not run on this condition shows as "-"
                entry["method_reports"][m] = str(mpath)
                entry["rows"][method_label(m)] = mrow
        table["conditions"].append(entry)
    return table


def render(table: dict) -> str:
    labels = [label for *_, label in ROWS]
    labels[1:1] = [method_label(m) for m in table.get("methods", [])]  # after AGPlace's one pass
    lines = ["# Robustness: the demo recipe on towns with the nuisances of real data", "",
             f"Generated {table['generated']} by `benchmarks/robustness.py`. Town seeds "
             f"{', '.join(map(str, table['seeds']))} (reporting towns: nothing was chosen on them); demo preset, "
             "`configs/synthtown.yaml`, training seed 0; test split, frames database, R@1 / R@5 / R@10 at 25 m "
             "in percent, one forward pass unless the row says re-ranked; the floor is the non-learned "
             "geometric baseline (LiDAR + heading against each tile, with its shift search), chance a random "
             "ranking. Each condition is a town of the same seed made with those synthtown options "
             "(docs/datasets.md, \"Nuisances of real data\"); the median position error is the re-ranked "
             "rows' own. A baseline's one-pass row (its config from configs/baselines/ after the demo config, "
             "the same towns, budget and training seed) uses the sensors it has.", "",
             "| condition | synthtown options | " + " | ".join(labels) + " | re-ranked median error (m) |",
             "|---|---|" + "---|" * (len(labels) + 1)]
    for c in table["conditions"]:
        rows = c["rows"]
        if not rows:
            lines.append(f"| {c['name']} | `{c['town_args'] or '(none)'}` | " + " | ".join("-" for _ in labels)
                         + " | - |")
            continue
        cells = [f"{rows[lab]['R@1']:.1f} / {rows[lab]['R@5']:.1f} / {rows[lab]['R@10']:.1f}" if lab in rows
                 else "-" for lab in labels]
        med = rows.get("AGPlace, re-ranked", {}).get("median_m")
        lines.append(f"| {c['name']} | `{c['town_args'] or '(none)'}` | " + " | ".join(cells)
                     + f" | {'-' if med is None else f'{med:.1f}'} |")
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
    p.add_argument("--report-only", action="store_true", help="only gather the reports into the table")
    p.add_argument("--out-json", type=Path, default=Path("benchmarks/results/robustness.json"))
    p.add_argument("--out-md", type=Path, default=Path("benchmarks/results/robustness.md"))
    return p


def main(argv: list[str] | None = None, run_towns: Callable[[list[str]], int] = towns.main) -> int:
    """Run every condition (unless ``--report-only``), then write the table; 0 when all finished, 1 when a
    condition's runner reported failures, 2 for bad arguments."""
    args = parser().parse_args(argv)
    status = 0
    if not args.report_only:
        extra = shlex.split(args.towns_args)
        for name in args.conditions:
            borrowed = name == "clean" and args.clean_json
            if borrowed and args.methods and args.clean_towns_root is None:
                print("error: --methods with --clean-json needs --clean-towns-root (where that report's towns are)",
                      file=sys.stderr)
                return 2
            jobs = [] if borrowed else [(None, None)]
            jobs += [(m, args.clean_towns_root if borrowed else None) for m in args.methods]
            for method, towns_root in jobs:
                print(f"[robustness] {name}: {CONDITIONS[name] or 'no nuisance'}"
                      + (f", {METHODS[method][1]}" if method else ""), file=sys.stderr)
                rc = run_towns(towns_argv(name, args.seeds, args.root, extra, method, towns_root))
                if rc == 2:
                    return 2
                status = max(status, rc)
    table = collect(args.conditions, args.seeds, args.root, args.clean_json, args.methods)
    atomic_write_text(args.out_json, json.dumps(table, indent=1) + "\n")
    atomic_write_text(args.out_md, render(table))
    print(f"wrote {args.out_json} and {args.out_md}")
    return status
