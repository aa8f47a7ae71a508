"""Does ``verify --alignment`` recover what synthtown injected? A GNSS error or a tile misregistration per
town, each frame's offset as the check finds it against the offset the town was made with
(:func:`datasets_tools.synthtown.offsets.injected_offsets`), per drive.

    .venv/bin/python benchmarks/alignment_recovery.py --seeds 1 --out-json runs/alignment/tuning.json
    .venv/bin/python benchmarks/alignment_recovery.py --seeds 11 12 13      # benchmarks/results/alignment.{json,md}

For each condition (``agplace.experiments.robustness.CONDITIONS``: gnss, misregistration, realism) and
seed it generates the ``--preset`` town with that condition's options under ``--root`` (reused when
there), builds its road-map dataset (zoom 20, 512 px, the towns benchmark's tiles; no grid), and runs the
alignment check once, summarised per ``--settings`` pair (track window : shift penalty; 0 : 0 is each
frame alone). Per drive it reports, over the
frames the check placed: the injected median offset, the check's median offset, the difference of the
two (the issue's target: within 0.5 m on every drive), the median and 90th percentile of the per-frame
vector error |found - injected|, and the share of frames within 0.5 m; the frames' own best shifts (whole
cells, no window: the check before the track window) are reported beside them.

Choose the window on the tuning towns (seeds 0 and 1, docs/training.md) and report on the others.
Wall-clock times are whatever the machine gives; every number here is a distance, not a speed.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from agplace.common.files import atomic_write_text
from agplace.experiments.robustness import CONDITIONS
from agplace.experiments.runner import cpu_model, git_describe
from datasets_tools.synthtown.offsets import injected_offsets
from datasets_tools.verify import SHIFT_PENALTY, TRACK_M, place_frames, summarise_alignment

DEFAULT_CONDITIONS = ("gnss", "misregistration")
TARGET_M = 0.5  # issue 28: the per-drive median offset within 0.5 m of the injected one


def _tool(*args: str, log: Path) -> None:
    """``python -m datasets_tools ARGS``, its output appended to ``log``; a failure names the log."""
    with open(log, "a") as f:
        done = subprocess.run([sys.executable, "-m", "datasets_tools", *args], stdout=f, stderr=subprocess.STDOUT,
                              cwd=ROOT)
    if done.returncode:
        raise SystemExit(f"datasets_tools {args[0]} failed (exit {done.returncode}); see {log}")


def prepare(root: Path, condition: str, preset: str, seed: int, workers: int | None) -> tuple[Path, Path]:
    """The condition's town and its road-map dataset under ``root``, made when missing (both resume)."""
    town = root / f"{condition}-{preset}-{seed}"
    ag = root / f"{condition}-{preset}-{seed}-ag"
    root.mkdir(parents=True, exist_ok=True)
    log = root / f"{town.name}.log"
    if not (town / "synthtown.json").is_file():
        extra = ["--workers", str(workers)] if workers else []
        _tool("synthtown", "--out", str(town), "--preset", preset, "--seed", str(seed),
              *CONDITIONS[condition].split(), *extra, log=log)
    if not (ag / "meta.json").is_file():
        _tool("build", "--dataset", "synthtown", "--root", str(town), "--out", str(ag), "--source", "local",
              "--tiles", str(town / "tiles"), "--maptypes", "roadmap", "--zoom", "20", "--size", "512",
              "--rate", "0", log=log)
    return town, ag


def compare(report, truth: dict) -> list[dict]:
    """Per drive of an alignment report: the found offsets against the injected ones (metres)."""
    rows = []
    for s in report.sequences:
        if not s.offsets:
            rows.append({"seq": s.seq, "frames": 0, "low_structure": s.low_structure, "judged": False})
            continue
        found = np.array([(o.east, o.north) for o in s.offsets])
        raw = np.array([(o.raw_east, o.raw_north) for o in s.offsets])
        inj = np.array([truth[(s.seq, o.frame)] for o in s.offsets])
        err, raw_err = np.hypot(*(found - inj).T), np.hypot(*(raw - inj).T)
        inj_med = float(np.median(np.hypot(*inj.T)))
        rows.append({
            "seq": s.seq, "frames": s.frames, "low_structure": s.low_structure, "judged": s.judged,
            "injected_median_m": inj_med, "found_median_m": s.median_m,
            "median_difference_m": abs(s.median_m - inj_med),
            "error_median_m": float(np.median(err)), "error_p90_m": float(np.percentile(err, 90)),
            "within_0.5m": float((err <= TARGET_M).mean()),
            "one_frame_median_m": s.raw_median_m, "one_frame_median_difference_m": abs(s.raw_median_m - inj_med),
            "one_frame_error_median_m": float(np.median(raw_err)),
            "consensus_en": list(s.consensus_en), "injected_mean_en": inj.mean(axis=0).tolist(),
        })
    return rows


def _setting(w: dict) -> str:
    return f"{w['track_m']:g} : {w['shift_penalty']:g}"


def render(result: dict) -> str:
    lines = ["# `verify --alignment` against the offsets synthtown injected", "",
             f"Generated {result['generated']} by `benchmarks/alignment_recovery.py` at {result['git']} on "
             f"{result['cpu']}. Towns: preset {result['preset']}, seeds {result['seeds']} "
             f"({result['seed_role']}); road-map tiles; per drive over the frames the check placed (frames with "
             f"too little structure are left out). Injected: where the vehicle appears in its own tile by "
             f"construction (GNSS error + the road map's misregistration); found: the check's per-frame offset "
             f"with a track window of W m and a shift penalty of P NCC per metre (0 : 0: each frame alone, "
             f"sub-cell peak), and the frame's own best shift "
             f"(whole cells, the check before the window). Target: |found median - injected median| <= "
             f"{TARGET_M} m on every drive.", "",
             "| condition | seed | drive | frames | injected median m | window m : penalty | found median m | difference m "
             "| error median / p90 m | within 0.5 m | 1-frame median m (difference) |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    for run in result["runs"]:
        for w in run["windows"]:
            for r in w["drives"]:
                if not r["frames"]:
                    lines.append(f"| {run['condition']} | {run['seed']} | {r['seq']} | 0 | | {_setting(w)} | "
                                 "no frame placed | | | | |")
                    continue
                ok = "" if r["median_difference_m"] <= TARGET_M else " (over)"
                lines.append(
                    f"| {run['condition']} | {run['seed']} | {r['seq'].replace('synthtown_', '')} | {r['frames']} | "
                    f"{r['injected_median_m']:.2f} | {_setting(w)} | {r['found_median_m']:.2f} | "
                    f"{r['median_difference_m']:.2f}{ok} | {r['error_median_m']:.2f} / {r['error_p90_m']:.2f} | "
                    f"{100 * r['within_0.5m']:.0f} % | {r['one_frame_median_m']:.2f} "
                    f"({r['one_frame_median_difference_m']:.2f}) |")
    lines += ["", "Per window, over every drive of every town: the drives within the target, and the worst "
              "difference.", "", "| window m : penalty | drives within 0.5 m | worst difference m | median error m |",
              "|---|---|---|---|"]
    for w, s in result["summary"].items():
        lines.append(f"| {w} | {s['within']} / {s['drives']} | {s['worst_difference_m']:.2f} | "
                     f"{s['median_error_m']:.2f} |")
    return "\n".join(lines) + "\n"


def summarise(runs: list[dict]) -> dict:
    out: dict[str, dict] = {}
    for run in runs:
        for w in run["windows"]:
            rows = [r for r in w["drives"] if r["frames"]]
            s = out.setdefault(_setting(w), {"drives": 0, "within": 0, "worst_difference_m": 0.0,
                                                     "errors": []})
            s["drives"] += len(rows)
            s["within"] += sum(r["median_difference_m"] <= TARGET_M for r in rows)
            s["worst_difference_m"] = max([s["worst_difference_m"], *(r["median_difference_m"] for r in rows)])
            s["errors"] += [r["error_median_m"] for r in rows]
    for s in out.values():
        s["median_error_m"] = float(np.median(s.pop("errors"))) if s["drives"] else float("nan")
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--seeds", type=int, nargs="+", default=[11, 12, 13],
                   help="town seeds (default: the reporting towns 11 12 13; 0 and 1 are the tuning towns)")
    p.add_argument("--conditions", nargs="+", default=list(DEFAULT_CONDITIONS),
                   choices=list(CONDITIONS),
                   help="robustness conditions whose towns to check (default: %(default)s)")
    p.add_argument("--settings", nargs="+", default=["0:0", f"{TRACK_M:g}:0", f"{TRACK_M:g}:{SHIFT_PENALTY:g}"],
                   metavar="W:P", help="track window (metres) : shift penalty (NCC per metre) pairs to compare "
                                       "(default: %(default)s: each frame alone, the window alone, the check's "
                                       "defaults)")
    p.add_argument("--preset", default="demo", help="synthtown preset (default: %(default)s)")
    p.add_argument("--root", type=Path, default=ROOT / "runs/alignment", help="where the towns go")
    p.add_argument("--workers", type=int, default=None, help="synthtown --workers")
    p.add_argument("--out-json", type=Path, default=ROOT / "benchmarks/results/alignment.json")
    p.add_argument("--out-md", type=Path, default=None, help="the rendered table (default: --out-json's .md)")
    args = p.parse_args(argv)
    try:
        settings = [(float(w), float(pen)) for w, pen in (x.split(":") for x in args.settings)]
    except ValueError:
        p.error(f"--settings {' '.join(args.settings)}: expected WINDOW:PENALTY pairs such as 40:0.01")
    runs = []
    for condition in args.conditions:
        for seed in args.seeds:
            t0 = time.perf_counter()
            print(f"[alignment] {condition} town {seed}: preparing", file=sys.stderr, flush=True)
            town, ag = prepare(args.root, condition, args.preset, seed, args.workers)
            truth = injected_offsets(town)
            windows = []
            placed = place_frames(ag, progress=sys.stderr.isatty())
            for w, pen in settings:
                rep = summarise_alignment(placed, track_m=w, shift_penalty=pen)
                windows.append({"track_m": w, "shift_penalty": pen, "drives": compare(rep, truth)})
                worst = max((r["median_difference_m"] for r in windows[-1]["drives"] if r["frames"]), default=0)
                print(f"[alignment] {condition} town {seed} window {w:g} m, penalty {pen:g}: worst median "
                      f"difference {worst:.2f} m", file=sys.stderr, flush=True)
            runs.append({"condition": condition, "town_args": CONDITIONS[condition], "seed": seed,
                         "town": str(town), "dataset": str(ag), "windows": windows,
                         "seconds": round(time.perf_counter() - t0, 1)})
    tuning = {0, 1}
    role = ("tuning towns" if set(args.seeds) <= tuning else
            "reporting towns: nothing was chosen on them" if not set(args.seeds) & tuning else "tuning and reporting")
    result = {"generated": time.strftime("%Y-%m-%d %H:%M:%S %z"), "git": git_describe(ROOT),
              "cpu": cpu_model(), "preset": args.preset, "seeds": args.seeds,
              "seed_role": role, "target_m": TARGET_M, "runs": runs, "summary": summarise(runs)}
    atomic_write_text(args.out_json, json.dumps(result, indent=1) + "\n")
    md = args.out_md or args.out_json.with_suffix(".md")
    atomic_write_text(md, render(result))
    print(f"[alignment] wrote {args.out_json} and {md}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
