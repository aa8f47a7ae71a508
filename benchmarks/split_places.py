"""Which places the validation and test splits hold, and a model's recall on each kind.

    python benchmarks/split_places.py --data data/synthtown-demo-ag [--data OTHER_AG ...] \
        [--report reports/synthtown-demo ...] [--val-ratio 0.1] [--out benchmarks/results/split_places.json]

For each AG dataset: its validation (carved as training carves it, ``--val-ratio``) and test queries
labelled by :func:`agplace.data.places.place_kinds` against the training frames (a training frame within
25 m driven the same way, only the other way, or none), per split and drive. For each eval.py report
(``--report``, its per_query.csv; matched to the dataset whose root its metrics.json names), R@1 at 25 m
of every (map type, sensors) row per kind of place. Writes the JSON and prints a summary.
"""

from __future__ import annotations

import argparse
import csv
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from agplace.common.files import atomic_write_text
from agplace.data.manifest import load_ag_dataset
from agplace.data.places import KINDS, kind_counts, place_kinds


def split_kinds(root: Path, val_ratio: float, val_gap: float) -> dict:
    """{split: {"kinds": {(seq, frame): kind}, "counts": {...}, "by_drive": {seq: {...}}}} of a dataset."""
    ds = load_ag_dataset(root, None, val_ratio, val_gap=val_gap)
    train = ds.split("train")
    t_xy, t_yaw = ds.xy(train), np.array([f.yaw for f in train])
    out = {}
    for split in ("val", "test"):
        frames = ds.split(split)
        kinds = place_kinds(ds.xy(frames), np.array([f.yaw for f in frames]), t_xy, t_yaw)
        seqs = sorted({f.seq for f in frames})
        out[split] = {"kinds": {(f.seq, f.frame): k for f, k in zip(frames, kinds)},
                      "counts": kind_counts(kinds),
                      "by_drive": {s: kind_counts(kinds[[f.seq == s for f in frames]]) for s in seqs}}
    return out


def recall_by_kind(report: Path, kinds: dict) -> list[dict]:
    """R@1 at 25 m per (map type, sensors) row of a report's per_query.csv, per kind of place."""
    rows: dict[tuple[str, str], dict[str, list[int]]] = {}
    with (report / "per_query.csv").open(newline="") as f:
        for r in csv.DictReader(f):
            kind = kinds.get((r["seq"], int(r["frame"])))
            if kind is None:
                continue
            rank = int(r["first_match_rank_25m"])
            rows.setdefault((r["maptype"], r["drop"]), {k: [] for k in KINDS})[kind].append(rank)
    out = []
    for (maptype, drop), by in rows.items():
        cells = {k: {"n": len(v), "R@1": round(100.0 * np.mean(np.array(v) == 1), 1) if v else None}
                 for k, v in by.items()}
        out.append({"maptype": maptype, "drop": drop, "by_kind": cells})
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], epilog=__doc__.split("\n\n", 2)[2],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--data", type=Path, action="append", required=True, help="an AG dataset (repeatable)")
    p.add_argument("--report", type=Path, action="append", default=[],
                   help="an eval.py report folder (repeatable)")
    p.add_argument("--val-ratio", type=float, default=0.1)
    p.add_argument("--val-gap", type=float, nargs="+", default=[0.0],
                   help="validation gaps in metres (data.val_gap), each reported (default: 0)")
    p.add_argument("--out", type=Path, default=Path("benchmarks/results/split_places.json"))
    args = p.parse_args(argv)
    result = {"val_ratio": args.val_ratio, "radius_m": 25.0, "heading_tolerance_deg": 60.0, "datasets": []}
    by_root = {}
    for root in args.data:
        entry = {"root": str(root), "by_val_gap": {}, "reports": []}
        for gap in args.val_gap:
            kinds = split_kinds(root, args.val_ratio, gap)
            by_root.setdefault(str(root.resolve()), kinds)  # reports are read with the first gap's splits
            entry["by_val_gap"][f"{gap:g}"] = {s: {k: v for k, v in d.items() if k != "kinds"}
                                               for s, d in kinds.items()}
            for s, d in kinds.items():
                n = sum(d["counts"].values())
                print(f"{root} val gap {gap:g} m, {s} ({n}): " + ", ".join(
                    f"{k} {c} ({100 * c / max(n, 1):.0f} %)" for k, c in d["counts"].items()))
        result["datasets"].append(entry)
    for report in args.report:
        meta = json.loads((report / "metrics.json").read_text())
        root = str(Path(meta["dataset_root"]).resolve())
        if root not in by_root:
            raise SystemExit(f"error: {report}/metrics.json: dataset {root} not among --data")
        split = meta["split"]
        rows = recall_by_kind(report, by_root[root][split]["kinds"])
        entry = next(e for e in result["datasets"] if str(Path(e["root"]).resolve()) == root)
        entry["reports"].append({"report": str(report), "split": split, "rows": rows})
        for r in rows:
            print(f"{report} {split} {r['maptype']} {r['drop']}: " + ", ".join(
                f"{k} R@1 {c['R@1']} (n {c['n']})" for k, c in r["by_kind"].items()))
    args.out.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_text(args.out, json.dumps(result, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
