"""``make demo`` from a fresh clone, stage by stage: the town, the dataset build, its verification, the
training and the evaluation, each timed by the Makefile itself. Writes JSON.

    .venv/bin/python benchmarks/demo_time.py                          # -> benchmarks/results/demo_time.json
    .venv/bin/python benchmarks/demo_time.py --compare-preset demo-full --keep /tmp/demo-clone

The clone is of the committed HEAD (uncommitted changes are not in it: the JSON records ``dirty``) into a
temporary folder; it gets this checkout's ``.venv`` as a link, so the time is the demo's "after set-up"
(``make -o setup -o system-deps demo``). Recorded: every stage's seconds from the Makefile's
``runs/synthtown-demo.stage_times``, the town's own split (world, drives, tiles) from its summary line, the
whole command's wall time, the demo's test table, the CPU and the load average before and after (the
machine is shared: a busy one slows the two-thread training several times over). ``--compare-preset P``
then generates the same town with preset P in the same clone and process tree, for a ratio from one run
(e.g. ``demo-full``, the KITTI-360-like sensors the demo rendered before it was sized to its consumers).
``--verify-rounds N`` then times ``verify`` of the demo dataset with one thread against the default
read-ahead threads, alternating, and checks that the reports are the same.
The targets (the town at most 90 s, the dataset build and verification at most 45 s, the whole at most
10 minutes) are checked and reported, not asserted.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from agplace.experiments.runner import cpu_model

ROOT = Path(__file__).resolve().parents[1]
TOWN_LINE = re.compile(r"time: ([\d.]+) s \(world ([\d.]+) s, drives ([\d.]+) s, tiles ([\d.]+) s\)")
TARGETS_S = {"town": 90, "dataset_and_verify": 45, "total": 600}


def _git(*args: str, cwd: Path = ROOT) -> str:
    return subprocess.run(["git", *args], cwd=cwd, check=True, capture_output=True, text=True).stdout.strip()


def town_split(log: str) -> dict | None:
    """The synthtown CLI's ``time: T s (world W s, drives D s, tiles X s)`` line, as numbers."""
    m = TOWN_LINE.search(log)
    if m is None:
        return None
    return dict(zip(("total_s", "world_s", "drives_s", "tiles_s"), map(float, m.groups())))


def read_stage_times(path: Path) -> dict[str, int]:
    """The Makefile's ``NAME SECONDS`` lines."""
    out: dict[str, int] = {}
    for line in path.read_text().splitlines():
        name, _, secs = line.partition(" ")
        if secs.strip():
            out[name] = int(secs)
    return out


def run_logged(cmd: list[str], cwd: Path, log: Path) -> tuple[int, float, str]:
    """Run ``cmd``, its output to ``log`` and to this terminal; (exit status, wall seconds, output)."""
    t0 = time.perf_counter()
    with log.open("w") as f:
        proc = subprocess.Popen(cmd, cwd=cwd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        assert proc.stdout is not None
        for line in proc.stdout:
            f.write(line)
            sys.stdout.write(line)
        rc = proc.wait()
    return rc, time.perf_counter() - t0, log.read_text()


def verify_threads(dataset: Path, rounds: int) -> dict:
    """``datasets_tools verify`` of the demo dataset with its tiles read on one thread (each where it is
    checked, as before the read-ahead) and with the default read-ahead threads, alternating in this process
    (the OS file cache warm after the first pass); the two reports compared."""
    sys.path.insert(0, str(ROOT))
    from datasets_tools.verify import verify

    verify(dataset, progress=False, threads=1)  # warm the file cache
    times: dict[str, list[float]] = {"1": [], "default": []}
    reports = {}
    for r in range(rounds):
        for key in (("1", "default") if r % 2 == 0 else ("default", "1")):
            t0 = time.perf_counter()
            rep = verify(dataset, progress=False, threads=1 if key == "1" else None)
            times[key].append(round(time.perf_counter() - t0, 2))
            reports[key] = (rep.problems, rep.checked)
    med = {k: statistics.median(v) for k, v in times.items()}
    return {"rounds": rounds, "seconds": times, "median_s": med, "speedup": round(med["1"] / med["default"], 2),
            "same_report": reports["1"] == reports["default"], "files_checked": len(reports["1"][1])}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--compare-preset", metavar="PRESET",
                    help="also generate the demo town with this preset (e.g. demo-full) and report the ratio")
    ap.add_argument("--keep", type=Path, metavar="DIR",
                    help="clone into DIR (must not exist) and keep it: the town, dataset, run and report")
    ap.add_argument("--verify-rounds", type=int, default=3, metavar="N",
                    help="then time verify of the demo dataset N times with one thread and N with the default "
                         "read-ahead threads, alternating (0: skip)")
    ap.add_argument("--out", type=Path, default=ROOT / "benchmarks/results/demo_time.json")
    args = ap.parse_args()

    venv = ROOT / ".venv"
    if not (venv / "bin/python").exists():
        ap.error(f"{venv}: no virtual environment; run `make setup` first (the benchmark times the demo after it)")
    if args.keep is not None and args.keep.exists():
        ap.error(f"--keep {args.keep}: already exists")
    keep = args.keep is not None  # a failed demo keeps its clone too, for its log
    tmp = None if keep else Path(tempfile.mkdtemp(prefix="agplace-demo-time-"))
    clone = args.keep if keep else tmp / "agplace"
    try:
        _git("clone", "--quiet", "--no-hardlinks", str(ROOT), str(clone))
        (clone / ".venv").symlink_to(venv)
        result: dict = {
            "git": _git("rev-parse", "--short", "HEAD"), "dirty": bool(_git("status", "--porcelain", "-uno")),
            "cpu": cpu_model(), "cpus": os.cpu_count(), "load_avg_at_start": os.getloadavg(),
            "targets_s": TARGETS_S,
        }
        log = clone / "demo.log"
        rc, wall, text = run_logged(["make", "-o", "setup", "-o", "system-deps", "demo"], clone, log)
        result["make_demo"] = {"exit_status": rc, "wall_s": round(wall, 1)}
        if rc != 0:
            print(f"make demo failed (exit {rc}); its log: {log}", file=sys.stderr)
            keep = True
            return 1
        stages = read_stage_times(clone / "runs/synthtown-demo.stage_times")
        result["stages_s"] = stages
        result["town_split"] = town_split(text)
        total = sum(stages.values())
        result["total_s"] = total
        checks = {"town": stages.get("town"), "dataset_and_verify": stages.get("dataset", 0) + stages.get("verify", 0),
                  "total": total}
        result["targets_met"] = {k: v is not None and v <= TARGETS_S[k] for k, v in checks.items()}
        table = clone / "reports/synthtown-demo/table.txt"
        result["demo_table"] = table.read_text().splitlines() if table.is_file() else None
        if args.verify_rounds:
            result["verify_threads"] = verify_threads(clone / "data/synthtown-demo-ag", args.verify_rounds)
        if args.compare_preset:
            out = clone / f"data/synthtown-{args.compare_preset}"
            rc2, wall2, text2 = run_logged([str(venv / "bin/python"), "-m", "datasets_tools", "synthtown", "--out",
                                            str(out), "--preset", args.compare_preset, "--seed", "0"],
                                           clone, clone / f"town-{args.compare_preset}.log")
            other = town_split(text2)
            result["compare"] = {"preset": args.compare_preset, "exit_status": rc2, "wall_s": round(wall2, 1),
                                 "town_split": other}
            if other and result["town_split"]:
                result["compare"]["ratio_demo_to_compare"] = {
                    k: round(result["town_split"][k] / other[k], 3) for k in other if other[k] > 0}
        result["load_avg_at_end"] = os.getloadavg()
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(result, indent=2) + "\n")
        print(json.dumps(result, indent=2))
        return 0
    finally:
        if not keep:
            shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    sys.exit(main())
