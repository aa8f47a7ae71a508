"""The multi-town report (``benchmarks/towns.py``): per eval variant, map type and sensors, the recall of
every (town, training seed), its mean ± sample sd over towns (of each town's mean over its training seeds)
and over training seeds; the geometric floor and chance likewise; the cross-town rows beside the same
model on its own town. The JSON is built from the run markers, the Markdown from the JSON alone (so
``--report-only`` can redo it)."""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from pathlib import Path

from agplace.common.conditions import DROPS, FUSED_SUFFIX, RERANK_SUFFIX

from .claims import mean_sd
from .plan import DROP_LABELS
from .report import KS, format_stat, write_json_and_markdown

SCHEMA = 1
MAPTYPES = ("satellite", "roadmap", "both")
FLOOR_LABEL = "geometric floor (LiDAR + heading)"
RERANKED_LABEL = ", re-ranked"
SUFFIX_LABELS = {RERANK_SUFFIX: RERANKED_LABEL, FUSED_SUFFIX: ", fused with the floor"}
"""The sensors label a row's method suffix adds (eval.py --rerank, --fuse-floor)."""

Recall = Mapping[str, float]
"""{"R@1": %, "R@5": %, "R@10": %}."""
PerTown = Mapping[int, Mapping[int, Recall]]
"""town seed -> training seed -> recall."""


def _stat(values: list[float]) -> dict:
    m, sd = mean_sd(values)
    return {"mean": m, "sd": sd, "n": len(values), "values": values}


def aggregate(per_town: PerTown) -> dict:
    """One cell over towns and training seeds: each town's values by training seed with their mean (and sd);
    ``over_towns``: mean ± sample sd of the per-town means (the towns are the replicates: a town is a new
    place); ``over_train_seeds`` (with several seeds):
    mean ± sample sd over the seeds of each seed's mean over
    the towns that have it (the training noise at this budget)."""
    towns = []
    for town in sorted(per_town):
        by_seed = {s: per_town[town][s] for s in sorted(per_town[town])}
        if by_seed:
            rec: dict = {"town": town, "seeds": {str(s): dict(v) for s, v in by_seed.items()}}
            for k in KS:
                m, sd = mean_sd([v[k] for v in by_seed.values()])
                rec[k] = {"mean": m, "sd": sd}
            towns.append(rec)
    out: dict = {"towns": towns, "over_towns": {k: _stat([t[k]["mean"] for t in towns]) for k in KS}}
    seeds = sorted({s for by_seed in per_town.values() for s in by_seed})
    if len(seeds) > 1:
        out["over_train_seeds"] = {k: _stat([mean_sd([per_town[t][s][k] for t in per_town
                                                      if s in per_town[t]])[0]
                                             for s in seeds]) for k in KS}
    return out


def _per_town(markers: Mapping[tuple[int, int], dict], pick, first_seed_only: bool = False) -> dict:
    """town -> training seed -> ``pick(marker)`` (leaving out None); with ``first_seed_only``, one value per
    town, from its lowest training seed (the non-learned floor and chance do not depend on the training)."""
    out: dict[int, dict[int, Recall]] = {}
    for (town, ts), marker in sorted(markers.items()):
        value = pick(marker)
        if value is not None and not (first_seed_only and out.get(town)):
            out.setdefault(town, {})[ts] = value
    return out


def _cross_block(name: str, cross: Mapping[tuple[str, int, int, int], dict],
                 own: Mapping[tuple[int, int], dict]) \
        -> list[dict]:
    """The cross-town entries of variant ``name``, each row beside model A on town A and model B on town B."""
    out = []
    for (variant, a, b, ts), marker in sorted(cross.items()):
        if variant != name:
            continue
        rows = [{"maptype": mt, "drop": d, "sensors": DROP_LABELS[d],
                 "cross": marker["cells"].get(f"{mt}|{d}"),
                 "same_town": (own.get((a, ts)) or {}).get("cells", {}).get(f"{mt}|{d}"),
                 "eval_town_model": (own.get((b, ts)) or {}).get("cells", {}).get(f"{mt}|{d}")}
                for mt in MAPTYPES for d in DROPS]
        out.append({"train_town": a, "eval_town": b, "train_seed": ts, "rows": rows,
                    "chance": marker.get("chance")})
    return out


def _over_towns(own: Mapping[tuple[int, int], dict], pick) -> dict:
    """mean ± sample sd over towns of each town's mean over its training seeds
    of a scalar ``pick(marker)``."""
    per_town = _per_town(own, pick)
    return _stat([mean_sd(list(by_seed.values()))[0] for _, by_seed in sorted(per_town.items()) if by_seed])


def _position(own: Mapping[tuple[int, int], dict], key: str) -> dict | None:
    """The position error of a row (median and 90th percentile, metres) over towns; None when not reported."""
    if not any(key in (m.get("position") or {}) for m in own.values()):
        return None
    return {q: _over_towns(own, lambda m, q=q: ((m.get("position") or {}).get(key) or {}).get(f"{q}_m"))
            for q in ("median", "p90")}


def _row(own: Mapping[tuple[int, int], dict], mt: str, d: str, suffix: str = "") -> dict:
    key = f"{mt}|{d}{suffix}"
    row = {"maptype": mt, "drop": d, "sensors": DROP_LABELS[d] + SUFFIX_LABELS.get(suffix, ""),
           **aggregate(_per_town(own, lambda m: m["cells"].get(key)))}
    if suffix == RERANK_SUFFIX:
        row["reranked"] = True
    elif suffix == FUSED_SUFFIX:
        row["fused"] = True
    position = _position(own, key)
    if position:
        row["position_m"] = position
    return row


def _curve(own: Mapping[tuple[int, int], dict]) -> dict | None:
    """The recall-against-offset curve over towns: per map-type label and offset, R@1 mean ± sd."""
    curves = [m["offset_curve"] for m in own.values() if m.get("offset_curve")]
    if not curves:
        return None
    offsets = sorted({d for c in curves for d in c["offsets_m"]})
    labels = list(dict.fromkeys(label for c in curves for label in c["R@1"]))

    def at(m, label, d):
        c = m.get("offset_curve") or {}
        return dict(zip(c.get("offsets_m", []), (c.get("R@1") or {}).get(label, []))).get(d)

    return {"drop": curves[0]["drop"], "offsets_m": offsets,
            "R@1": {label: [_over_towns(own, lambda m, lab=label, d=d: at(m, lab, d)) for d in offsets]
                    for label in labels}}


def _variant_block(variant: dict, evals: Mapping[tuple[str, int, int], dict],
                   cross: Mapping[tuple[str, int, int, int], dict]) -> dict:
    own = {(town, ts): m for (name, town, ts), m in evals.items() if name == variant["name"]}
    rows = [_row(own, mt, d) for mt in MAPTYPES for d in DROPS]
    rows += [_row(own, mt, d, suffix) for suffix in SUFFIX_LABELS for mt in MAPTYPES for d in DROPS
             if any(f"{mt}|{d}{suffix}" in m["cells"] for m in own.values())]
    floor = [{"maptype": mt, "sensors": FLOOR_LABEL,
              **aggregate(_per_town(own, lambda m, mt=mt: (m.get("floor") or {}).get(mt),
                                    first_seed_only=True))}
             for mt in MAPTYPES] if variant["baseline"] else []
    chance = aggregate(_per_town(own, lambda m: m.get("chance"), first_seed_only=True))
    return {**variant, "rows": rows, "floor": floor, "chance": chance, "curve": _curve(own),
            "cross": _cross_block(variant["name"], cross, own)}


def build_report(header: dict, variants: Sequence[dict], evals: Mapping[tuple[str, int, int], dict],
                 cross: Mapping[tuple[str, int, int, int], dict], runs: list[dict],
                 failures: list[dict]) -> dict:
    """The report's JSON. ``variants``: each variant's definition
    (``name``, ``args``, ``baseline``, ``needs``,
    ``skipped``: why it was not run, or None); ``evals``: (variant, town, training seed) -> its eval marker
    (``cells``, ``floor``, ``chance``); ``cross``: (variant, train town, eval town, training seed) -> marker;
    ``runs``: one entry per (town, training seed); ``failures``: this invocation's failed steps."""
    cpus = sorted({r["cpu"] for r in runs if r.get("cpu")})
    return {"schema": SCHEMA, **header, "cpus": cpus,
            "variants": [_variant_block(v, evals, cross) for v in variants], "runs": runs,
            "failures": failures}


def write_report(report: dict, json_path: Path, md_path: Path) -> None:
    """The towns report: the JSON, then the Markdown rendered from it, both atomically."""
    write_json_and_markdown(report, json_path, md_path, render_markdown)


def load_report(json_path: Path) -> dict:
    """The JSON report; ValueError naming the file when it is missing, not JSON or of another schema."""
    try:
        report = json.loads(Path(json_path).read_text())
    except FileNotFoundError:
        raise ValueError(f"{json_path}: no report yet "
                         "(run benchmarks/towns.py without --report-only first)") from None
    except ValueError as e:
        raise ValueError(f"{json_path}: not JSON ({e})") from None
    if not isinstance(report, dict) or report.get("schema") != SCHEMA or "variants" not in report:
        raise ValueError(f"{json_path}: not a towns report of schema {SCHEMA}")
    return report


# ---------------------------------------------------------------------------------------------- Markdown
def _per_town_r1(cell: dict, towns: Sequence[int]) -> str:
    by_town = {t["town"]: t["R@1"]["mean"] for t in cell["towns"]}
    return " / ".join("-" if by_town.get(t) is None else f"{by_town[t]:.1f}" for t in towns)


def _row_md(maptype: str, sensors: str, cell: dict, towns: Sequence[int], several_seeds: bool,
            position: bool = False) -> str:
    cells = [maptype, sensors, *(format_stat(cell["over_towns"][k]) for k in KS), _per_town_r1(cell, towns)]
    if several_seeds:
        cells.append(format_stat((cell.get("over_train_seeds") or {}).get("R@1")))
    if position:
        pm = cell.get("position_m")
        cells.append(f"{format_stat(pm['median'])} / {format_stat(pm['p90'])}" if pm else "-")
    return "| " + " | ".join(cells) + " |"


def _curve_md(curve: dict | None) -> list[str]:
    if not curve:
        return []
    sensors = DROP_LABELS[curve["drop"]]
    lines = ["", (f"R@1 against the query-to-tile offset ({sensors}; each query's own tile cut that far off "
                  "its position; mean ± sd over towns):"), "",
             "| map type | " + " | ".join(f"{d:g} m" for d in curve["offsets_m"]) + " |",
             "|---|" + "---|" * len(curve["offsets_m"])]
    lines += [f"| {label} | " + " | ".join(format_stat(r) for r in rec) + " |"
              for label, rec in curve["R@1"].items()]
    return lines


def _r(rec: Recall | None, k: str = "R@1") -> str:
    return "-" if not rec or rec.get(k) is None else f"{rec[k]:.1f}"


def _cross_md(entries: list[dict]) -> list[str]:
    if not entries:
        return []
    lines = ["", ("Cross-town: the model trained on town A evaluated on town B's test split, "
                  "beside the same model "
                  "on its own town (A on A) and town B's own model (B on B), same training seed."), "",
             ("| trained on -> evaluated on | map type | sensors | R@1 | R@5 | R@10 "
              "| A on A: R@1 | B on B: R@1 |"),
             "|---|---|---|---|---|---|---|---|"]
    for e in entries:
        for r in e["rows"]:
            lines.append(f"| {e['train_town']} -> {e['eval_town']} (seed {e['train_seed']}) "
                         f"| {r['maptype']} | {r['sensors']} | {' | '.join(_r(r['cross'], k) for k in KS)} "
                         f"| {_r(r['same_town'])} | "
                         f"{_r(r['eval_town_model'])} |")
        lines.append(f"| {e['train_town']} -> {e['eval_town']} (seed {e['train_seed']}) | - | chance | "
                     f"{' | '.join(_r(e.get('chance'), k) for k in KS)} | - | - |")
    return lines


def _variant_md(v: dict, towns: Sequence[int], several_seeds: bool) -> list[str]:
    title = (f"## {v['name']}: `{' '.join(v['args'])}`"
             + (", with the geometric baseline" if v["baseline"] else ""))
    if v.get("skipped"):
        return [title, "", f"Not run: {v['skipped']}.", ""]
    head = ["map type", "sensors", "R@1", "R@5", "R@10", f"R@1 per town ({' / '.join(map(str, towns))})"]
    if several_seeds:
        head.append("R@1 over training seeds")
    position = any(r.get("position_m") for r in v["rows"])
    if position:
        head.append("position error (m): median / p90")
    pad = " - |" * (several_seeds + position)
    lines = [title, "", "| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    lines += [_row_md(r["maptype"], r["sensors"], r, towns, several_seeds, position) for r in v["rows"]]
    lines += [_row_md(f["maptype"], f["sensors"], f, towns, False) + pad for f in v["floor"]]
    lines.append(_row_md("-", "chance (random ranking)", v["chance"], towns, False) + pad)
    return lines + _curve_md(v.get("curve")) + _cross_md(v["cross"]) + [""]


def _seeds_line(report: dict) -> str:
    reported, tuning = report["reported_seeds"], report["tuning_seeds"]["seeds"]
    both = sorted(set(reported) & set(tuning))
    line = (f"- **Towns**: reported towns (seeds) {', '.join(map(str, reported))}; tuning towns "
            f"({report['tuning_seeds']['note']}): {', '.join(map(str, tuning)) or 'none recorded'}.")
    if both:
        line += f" **Warning**: town(s) {', '.join(map(str, both))} are both tuning and reported towns."
    return line


def _runs_md(report: dict) -> list[str]:
    lines = ["## Runs", "", "| town | training seed | state | train s | checkpoint | evals | CPU |",
             "|---|---|---|---|---|---|---|"]
    for r in report["runs"]:
        evals = ", ".join(f"{n} ({s:.0f} s)" for n, s in sorted(r["evals"].items())) or "-"
        secs = "-" if r.get("train_seconds") is None else f"{r['train_seconds']:.0f}"
        lines.append(f"| {r['town']} | {r['train_seed']} | {r['state']} | {secs} | "
                     f"{r.get('checkpoint_kind') or '-'} | "
                     f"{evals} | {r.get('cpu') or 'not recorded'} |")
    if report["failures"]:
        lines += ["", "Failed steps (this invocation):", ""]
        lines += [f"- {f['step']}: {f['error']}" for f in report["failures"]]
    return lines + [""]


def render_markdown(report: dict) -> str:
    """The Markdown report, from the JSON report alone."""
    towns = report["reported_seeds"]
    several = len(report["train_seeds"]) > 1
    extra = " ".join(report["config_args"] + report["train_args"])
    epochs = "the config's epochs" if report.get("epochs") is None else f"{report['epochs']} epoch(s)"
    lines = [
        f"# Multi-town benchmark: synthtown {report['preset']}", "",
        (f"Generated {report['generated']} by `benchmarks/towns.py` (git {report['git']}) on "
         f"{', '.join(report['cpus']) or 'a CPU not recorded yet'}. "
         "Rewritten after every finished step: a partial "
         "report holds the steps finished so far."), "",
        _seeds_line(report),
        f"- **Training**: `{' '.join('--config ' + c for c in report['configs'])}`, {epochs}, training seeds "
        f"{', '.join(map(str, report['train_seeds']))}"
        + (f", extra arguments `{extra}`" if extra else "") + ".",
        f"- **Evaluation**: eval.py `--split test --maptype {' '.join(MAPTYPES)} "
        f"--drop {' '.join(DROPS)} --thresholds "
        f"{report['threshold_m']:g}` and each variant's arguments"
        + (f", extra arguments `{' '.join(report['eval_args'])}`" if report["eval_args"] else "")
        + ", on each run's checkpoint of best validation R@1 "
          "(its last one without validation: the Runs table "
          "says which).",
        (f"- **Datasets**: one per town, satellite + road-map tiles of {report['tile_size']} px at zoom "
         f"{report['zoom']} from the town's own pyramid, a grid database every {report['grid_m']:g} m."),
        f"- **Cells**: R@K at {report['threshold_m']:g} m on the test split, in percent: mean ± sample sd "
        "(ddof = 1) over the towns of each town's mean over its training seeds (one town: no ±); per-town "
        "R@1 is that mean"
        + ("; the last column: mean ± sd over the training seeds of each seed's mean over the towns"
           if several else "")
        + ". The floor is the non-learned geometric baseline on the same queries and database "
          "(one value per town); "
          "chance is a random ranking.", ""]
    for v in report["variants"]:
        lines += _variant_md(v, towns, several)
    return "\n".join(lines + _runs_md(report))
