"""The paper-tables report: the JSON (every table's cells over seeds, the claims, the runs) and the Markdown
rendered from that JSON alone (so ``--report-only`` can redo it at any time)."""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path

from agplace.common.files import atomic_write_text

from .claims import CLAIMS, FAILS, HOLDS, NOISE, SD_FACTOR, CellRef, evaluate_claims, mean_sd
from .paper_numbers import paper_cell
from .plan import TABLES, Row, Table
from .runs import RunStatus

KS = ("R@1", "R@5", "R@10")
SCHEMA = 1


def _cell_record(row: Row, column: str, statuses: dict[tuple[str, int], RunStatus], seeds: Sequence[int]) -> dict:
    """mean, sd, n and per-seed values of one cell for each K; ``missing`` when no seed has it."""
    cell = row.cells[column]
    per_seed: dict[int, dict[str, float]] = {}
    reasons = []
    for s in seeds:
        st = statuses.get((cell.training.id, s))
        if st is None:
            continue
        if st.errors:
            reasons += list(st.errors.values())
        ev = st.evals.get(cell.variant)
        if ev and cell.key in ev.cells:
            per_seed[s] = ev.cells[cell.key]
    out: dict = {"training": cell.training.id, "variant": cell.variant, "maptype": cell.maptype, "drop": cell.drop,
                 "seeds": sorted(per_seed)}
    if not per_seed:
        out["missing"] = reasons[0] if reasons else "not run"
        return out
    for k in KS:
        vals = [per_seed[s][k] for s in sorted(per_seed) if per_seed[s].get(k) is not None]
        m, sd = mean_sd(vals)
        out[k] = {"mean": m, "sd": sd, "n": len(vals), "values": vals}
    return out


def _paper_record(table: Table, row: Row, column: str) -> dict | None:
    if not (table.paper_table and row.paper_row):
        return None
    try:
        return paper_cell(table.paper_table, row.paper_row, row.paper_columns.get(column, column)).as_dict()
    except KeyError:
        return None


def build_report(statuses: dict[tuple[str, int], RunStatus], seeds: Sequence[int], header: dict,
                 runs: list[dict], failures: list[dict], tables: Sequence[Table] = TABLES) -> dict:
    """The report's JSON: ``header`` (budget, dataset, protocol), every table with its cells, the claims,
    the runs and this invocation's failures."""
    out_tables, values = [], {}
    for t in tables:
        rows = []
        for r in t.rows:
            cells = {c: _cell_record(r, c, statuses, seeds) for c in t.columns}
            for c, rec in cells.items():
                if "R@1" in rec:
                    values[CellRef(t.id, r.name, c)] = dict(zip(rec["seeds"], rec["R@1"]["values"]))
            rows.append({"key": r.key, "name": r.name, "label": r.label, "configs": _configs_of(r), "cells": cells,
                         "paper_row": r.paper_row, "paper": {c: _paper_record(t, r, c) for c in t.columns}})
        out_tables.append({"id": t.id, "title": t.title, "paper_table": t.paper_table, "columns": list(t.columns),
                           "note": t.note, "rows": rows})
    return {"schema": SCHEMA, **header, "seeds": list(seeds), "tables": out_tables,
            "claims": evaluate_claims(values, CLAIMS), "runs": runs, "failures": failures}


def _configs_of(row: Row) -> dict[str, list[str]]:
    return {c.training.id: [*c.training.method.configs, *c.training.overrides()] for c in row.cells.values()}


def write_json_and_markdown(report: dict, json_path: Path, md_path: Path, render) -> None:
    """Both files of a benchmark report, atomically: the JSON, then the Markdown ``render(report)`` makes."""
    atomic_write_text(json_path, json.dumps(report, indent=2, allow_nan=False) + "\n")
    atomic_write_text(md_path, render(report))


def write_report(report: dict, json_path: Path, md_path: Path) -> None:
    """The paper-tables report: :func:`write_json_and_markdown` with this module's Markdown."""
    write_json_and_markdown(report, json_path, md_path, render_markdown)


def load_report(json_path: Path) -> dict:
    try:
        report = json.loads(Path(json_path).read_text())
    except FileNotFoundError:
        raise FileNotFoundError(f"{json_path}: no report yet (run benchmarks/paper_tables.py without "
                                "--report-only first)") from None
    except ValueError as e:
        raise ValueError(f"{json_path}: not JSON ({e})") from None
    if report.get("schema") != SCHEMA:
        raise ValueError(f"{json_path}: schema {report.get('schema')!r}, this code reads schema {SCHEMA}")
    return report


# ---------------------------------------------------------------------------------------------- Markdown
def format_stat(stat: dict | None) -> str:
    if not stat or stat.get("mean") is None:
        return "-"
    return f"{stat['mean']:.1f}" if stat.get("sd") is None else f"{stat['mean']:.1f} ± {stat['sd']:.1f}"


def _fmt_cell(rec: dict) -> str:
    if "R@1" not in rec:
        return "-"
    return " / ".join(format_stat(rec.get(k)) for k in KS)


def _fmt_paper(p: dict | None) -> str:
    if not p:
        return "-"
    return " / ".join("-" if p.get(k) is None else f"{p[k]:.1f}" for k in KS)


def _n(rows_cells: dict) -> str:
    ns = sorted({rec["R@1"]["n"] for rec in rows_cells.values() if "R@1" in rec})
    return "/".join(map(str, ns)) if ns else "0"


def _table_md(t: dict) -> list[str]:
    cols = t["columns"]
    has_paper = any(r["paper"].get(c) for r in t["rows"] for c in cols)
    head = ["row", "n seeds", *[f"{c} R@1 / R@5 / R@10" for c in cols]]
    if has_paper:
        head += [f"paper {c}" for c in cols] + ["paper row"]
    lines = [f"## {t['title']}", "", "| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in t["rows"]:
        cells = [r["label"], _n(r["cells"]), *[_fmt_cell(r["cells"][c]) for c in cols]]
        if has_paper:
            cells += [_fmt_paper(r["paper"].get(c)) for c in cols] + [r["paper_row"] or "-"]
        lines.append("| " + " | ".join(cells) + " |")
    missing = sorted({f"{r['label']}: {rec['missing']}" for r in t["rows"] for rec in r["cells"].values()
                      if "missing" in rec and rec["missing"] != "not run"})
    if t.get("note"):
        lines += ["", t["note"]]
    if missing:
        lines += ["", "Missing: " + "; ".join(missing) + "."]
    return lines + [""]


def _diff(c: dict) -> str:
    if c["mean_difference"] is None:
        return "-"
    sd = "" if c["sd_difference"] is None else f" ± {c['sd_difference']:.1f}"
    return f"{c['mean_difference']:+.1f}{sd} (n={len(c['seeds'])})"


def _claims_md(claims: list[dict]) -> list[str]:
    lines = ["## The paper's claims", "",
             f"Each comparison is R@1 at the threshold above, A - B per seed (paired by seed), mean ± sample sd "
             f"(ddof = 1) of that difference over the seeds both have: **{HOLDS}** when the mean exceeds "
             f"{SD_FACTOR:g} sd, **{FAILS}** when it is below -{SD_FACTOR:g} sd, **{NOISE}** in between; "
             "one seed gives no noise estimate (undetermined). A claim holds when all its comparisons hold and "
             "does not hold when any does not (incomplete: some of its comparisons not run yet). The paper's difference (its KITTI360-AG / nuScenes-AG numbers, "
             "one run each) is given for reference.", "",
             "| claim | verdict | comparison (A > B) | ours: A - B | verdict | paper: A - B |",
             "|---|---|---|---|---|---|"]
    for cl in claims:
        for i, c in enumerate(cl["comparisons"]):
            paper = c.get("paper")
            ptxt = (f"{paper['difference']:+.1f} ({paper['better']['row']} {paper['better']['R@1']:.1f} vs "
                    f"{paper['worse']['row']} {paper['worse']['R@1']:.1f})") if paper else "-"
            first = (f"{cl['claim']}", f"**{cl['verdict']}**") if i == 0 else ("", "")
            lines.append(f"| {first[0]} | {first[1]} | {c['better']} > {c['worse']} | {_diff(c)} | {c['verdict']} "
                         f"| {ptxt} |")
    return lines + [""]


def _cpus_line(runs: list[dict]) -> str:
    """Where the finished runs were made: a seeded run repeats only on the same CPU and releases."""
    cpus: dict[str, int] = {}
    for r in runs:
        if r["state"] in ("evaluated", "carried"):
            cpu = r.get("cpu") or "not recorded"
            cpus[cpu] = cpus.get(cpu, 0) + 1
    return "CPUs of the finished runs: " + (", ".join(f"{c} ({n})" for c, n in sorted(cpus.items())) or "none") + "."


def _runs_md(report: dict) -> list[str]:
    runs = report.get("runs", [])
    state = {}
    for r in runs:
        state[r["state"]] = state.get(r["state"], 0) + 1
    lines = ["## Runs", "", f"{len(runs)} runs (training x seed) in the plan: "
             + ", ".join(f"{n} {s}" for s, n in sorted(state.items())) + ".", "", _cpus_line(runs), "",
             "| training | seed | state | train s | checkpoint | evals | CPU |", "|---|---|---|---|---|---|---|"]
    for r in runs:
        evals = ", ".join(f"{v} ({e['seconds']:.0f} s)" for v, e in sorted(r.get("evals", {}).items())) or "-"
        lines.append(f"| {r['training']} | {r['seed']} | {r['state']} | "
                     f"{'-' if r.get('train_seconds') is None else format(r['train_seconds'], '.0f')} | "
                     f"{r.get('checkpoint_kind') or '-'} | {evals} | {r.get('cpu') or 'not recorded'} |")
    if report.get("failures"):
        lines += ["", "Failures of the last invocation:", ""]
        lines += [f"- {f['training']} seed {f['seed']} ({f['step']}): {f['error']}" for f in report["failures"]]
    return lines + [""]


def _town_md(town: dict | None) -> str:
    if not town:
        return ""
    w, h = town.get("image_size", ("?", "?"))
    return (f", built from a synthtown of seed {town.get('seed')} ({town.get('extent_m', 0):.0f} m, camera "
            f"{w} x {h}, LiDAR {town.get('lidar_beams')} x {town.get('lidar_columns')})")


def render_markdown(report: dict) -> str:
    """The Markdown report, from the JSON report alone."""
    b, d = report["budget"], report.get("dataset", {})
    epochs = b["epochs"] if b.get("epochs") is not None else f"{report.get('config_epochs')} (the dataset config's)"
    counts = d.get("counts") or {}
    lines = [
        "# The paper's tables, reproduced", "",
        f"Generated {report.get('generated')} by `benchmarks/paper_tables.py` (git {report.get('git', '?')}). "
        "Written by the runner after every finished run; a partial table is a table of the runs finished so far.",
        "",
        f"- **Dataset**: `{d.get('root')}` ({d.get('name')}; {counts.get('train', '?')} training frames, of which "
        f"a validation fraction selects the checkpoint, {counts.get('test', '?')} test queries; map types "
        f"{', '.join(d.get('maptypes', []))})" + _town_md(d.get("town")) + ".",
        f"- **Budget** (the same for every row): dataset config `{b['dataset_config']}`, {epochs} epoch(s)"
        + (f", at most {b['max_steps']} steps" if b.get("max_steps") else "")
        + f", seeds {' '.join(map(str, report['seeds']))}"
        + (f", extra arguments `{' '.join(b['config_args'] + b['train_args'])}`" if b['config_args'] or b['train_args']
           else "") + ".",
        f"- **Evaluation**: test split, database of the test frames' tiles, a query found at K when one of its "
        f"top-K tiles lies within {b['threshold']:g} m; test-time symmetries `--tta {b['tta']}`; the checkpoint "
        "with the best validation R@1. Cells: R@1 / R@5 / R@10 in percent, mean ± sample sd (ddof = 1) over the "
        "seeds; one value without ± is one seed.",
        "- **Map types**: as in the paper, each aerial map type column is its own model, trained and evaluated on "
        "that map type alone (`--data.maptypes [satellite]` with `configs/model/aerial_sat.yaml`, likewise road "
        "map); Table 6's satellite + road map row is the dataset config's two-encoder model.",
        "- **The paper's numbers** are from its own datasets (KITTI360-AG; Table 2 nuScenes-AG) at its own budget; "
        "they are a reference for the direction of each comparison, not for the level.",
    ]
    carried = report.get("carried_from")
    if carried:
        lines.append(f"- **Carried runs**: {carried.get('runs')} run(s) are taken from the earlier report "
                     f"`{carried.get('report')}` (generated {carried.get('generated')}, git {carried.get('git')}), "
                     "made with the same budget on the same dataset; their checkpoints are that report's.")
    lines.append("")
    for t in report["tables"]:
        lines += _table_md(t)
    lines += _claims_md(report["claims"])
    lines += _runs_md(report)
    return "\n".join(lines)
