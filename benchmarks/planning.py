"""Planning a build at city scale: ``datasets_tools build --dry-run`` on a 10 x 10 km grid at 25 m and on a
million frame positions, wall time and peak memory, against the planning before issue 13 (target 6).

    .venv/bin/python benchmarks/planning.py            # writes benchmarks/results/planning.json
    .venv/bin/python benchmarks/planning.py --quick    # 100 k frames, no extrapolation runs: a smoke run

Workloads, written in a temp folder: drives on a lattice of 125 m blocks filling a 9,875 m square in
Karlsruhe (UTM 32U), 1 m a frame, as KITTI-360 positions files (``data_poses/<seq>/poses.txt`` and
``oxts/timestamps.txt``, no sensor files, read with ``--reader-opt check_files=False``):

- ``grid``: two 10,000-frame drives along the square's south and west edges, ``--grid 25`` (margin 50 m):
  400 x 400 = 160,000 grid points on 9,975 m x 9,975 m;
- ``frames``: 1,000,000 frames in 100 drives of 10,000 frames, no grid;
- ``frames+grid``: both at once.

Each runs in a process of its own through the CLI, ``datasets_tools.cli.main([... "--dry-run"])``, with
satellite + roadmap, zoom 20, 320 px and an xyz source at a dead URL (a dry run sends nothing): the wall
time of the command (reading the positions included; ``process_wall_s`` adds the interpreter's start and
imports), the time of the planning after the reader, the peak RSS of the process (``ru_maxrss``,
interpreter and imports included), and the plan's counts.

Before: the code at commit ``BEFORE`` (the tree this work started from), unpacked from git and imported as
``datasets_tools_before``. It had no dry run; its planning is assembled from its own build steps up to the
first request (lines of ``build._build_locked`` and ``_render_tiles``): the reader, ``subsample``,
``grid_points``, the planned tiles' provenance records, and per map type, for every crop, the reuse check
and ``requests_for``, deduplicated by key as its fetcher did. The grid workload runs in full; the frames
workload is extrapolated linearly in the number of frames (time and RSS) from 20 k, 50 k and 100 k frames,
since in full it takes minutes and several GB (linear: the per-frame cost grows a little with size, so
this underestimates). On 5,000 frames and a 4,900-point grid, before and now run in
this process, interleaved, median of 3 (the ratio), and their counts and distinct tile keys are checked equal.
The CLI imports synthtown and with it open3d (~170 MB of the RSS, before and now alike: see
``rss_after_imports_mib``).
"""

from __future__ import annotations

import argparse
import contextlib
import importlib
import io
import json
import os
import platform
import resource
import shutil
import statistics
import subprocess
import sys
import tarfile
import tempfile
import time
from datetime import datetime, timedelta
from pathlib import Path

import numpy as np
import utm

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from datasets_tools.geodesy import KITTI360_FRAME
from datasets_tools.kitti360_format import format_timestamp, poses_path

BEFORE = "cae66f1f74265aa28ff75cf626aae8c0d72c438d"  # main before issue 13, target 6
CENTRE = (49.0, 8.42)  # Karlsruhe
MAPTYPES = ("satellite", "roadmap")
ZOOM, SIZE, STRIDE, MARGIN = 20, 320, 25.0, 50.0
DEAD_URL = "http://127.0.0.1:9/{maptype}/{z}/{x}/{y}.png"
UA = "agplace-benchmark/1.0"


# ------------------------------------------------------------------------------------------- workloads
def drives(n_frames: int, n_seq: int, side_m: float, block_m: float = 125.0,
           seed: int = 0) -> tuple[list[tuple[np.ndarray, np.ndarray, np.ndarray]], tuple[int, str]]:
    """Per drive, UTM (easting, northing) and heading (ENU radians) of ``n_frames // n_seq`` frames 1 m
    apart on a street lattice of ``block_m`` blocks filling a ``side_m`` square centred on :data:`CENTRE`.
    Drives 0 and 1 start at the south-west corner and run along the south and west edges first, so the
    drives' bounding box is the whole square; the others start anywhere and turn at random (no U-turns)."""
    rng = np.random.default_rng(seed)
    e_c, n_c, zone, letter = utm.from_latlon(*CENTRE)
    e0, n0 = e_c - side_m / 2, n_c - side_m / 2
    k = int(round(side_m / block_m))
    dirs = np.array([(1, 0), (0, 1), (-1, 0), (0, -1)])
    step = np.arange(int(block_m))[:, None] / block_m
    out = []
    for s in range(n_seq):
        n = n_frames // n_seq + (s < n_frames % n_seq)
        ij = np.array([0, 0]) if s < 2 else rng.integers(0, k + 1, 2)
        d = s if s < 2 else int(rng.integers(4))
        blocks, count = [], 0
        while count < n:
            if not (s < 2 and len(blocks) < k):
                ok = [dd for dd in range(4) if dd != (d + 2) % 4 and (ij + dirs[dd] >= 0).all()
                      and (ij + dirs[dd] <= k).all()]
                d = d if d in ok and rng.random() < 0.6 else int(rng.choice(ok))
            p = (ij[None, :] + step * dirs[d][None, :]) * block_m
            blocks.append(np.concatenate([p, np.full((len(p), 1), d)], axis=1))
            count += len(p)
            ij = ij + dirs[d]
        a = np.concatenate(blocks)[:n]
        out.append((e0 + a[:, 0], n0 + a[:, 1], np.pi / 2 * a[:, 2]))
    return out, (zone, letter)


def write_positions(root: Path, n_frames: int, n_seq: int, side_m: float, seed: int = 0) -> int:
    """The drives of :func:`drives` as a KITTI-360 layout without sensor files: per sequence ``poses.txt``
    (the pose in KITTI-360's scaled Mercator frame, 9 decimals) and ``oxts/timestamps.txt`` (10 Hz)."""
    t0 = datetime(2013, 5, 28, 8, 46, 2)
    ds, (zone, letter) = drives(n_frames, n_seq, side_m, seed=seed)
    for s, (e, n, yaw) in enumerate(ds):
        seq = f"2013_05_28_drive_{s:04d}_sync"
        lat, lon = utm.to_latlon(e, n, zone, letter)
        x, y = KITTI360_FRAME.to_xy(lat, lon)
        c, sn, zero = np.cos(yaw), np.sin(yaw), np.zeros(len(e))
        rows = np.stack([np.arange(len(e)), c, -sn, zero, x, sn, c, zero, y, zero, zero, zero + 1, zero + 115.0], 1)
        path = root / poses_path(seq)
        path.parent.mkdir(parents=True, exist_ok=True)
        np.savetxt(path, rows, fmt=["%d"] + ["%.9f"] * 12)
        stamps = root / f"data_poses/{seq}/oxts/timestamps.txt"
        stamps.parent.mkdir(parents=True, exist_ok=True)
        stamps.write_text("".join(format_timestamp(t0 + timedelta(hours=s, microseconds=100_000 * i)) + "\n"
                                  for i in range(len(e))))
    return sum(len(d[0]) for d in ds)


def dry_run_argv(root: Path, out: Path, grid: bool) -> list[str]:
    return (["build", "--dataset", "kitti360", "--root", str(root), "--reader-opt", "check_files=False",
             "--out", str(out), "--source", "xyz", "--url", DEAD_URL, "--user-agent", UA, "--maptypes",
             ",".join(MAPTYPES), "--zoom", str(ZOOM), "--size", str(SIZE), "--dry-run", "--quiet"]
            + (["--grid", str(STRIDE), "--grid-margin", str(MARGIN)] if grid else []))


# ---------------------------------------------------------------------------------------- the two paths
def plan_now(root: Path, out: Path, grid: bool, quiet: bool = True) -> dict:
    """``build --dry-run`` through the CLI; the plan it printed, observed through plan_build."""
    import datasets_tools.plan as plan_mod
    from datasets_tools.cli import main

    seen = {}
    original = plan_mod.plan_build

    def observed(*a, **k):
        seen["plan"] = original(*a, **k)
        return seen["plan"]

    plan_mod.plan_build = observed
    buf = io.StringIO()
    try:
        with contextlib.redirect_stdout(buf) if quiet else contextlib.nullcontext():
            t0 = time.perf_counter()
            rc = main(dry_run_argv(root, out, grid))
            seconds = time.perf_counter() - t0
    finally:
        plan_mod.plan_build = original
    if rc != 0:
        raise RuntimeError(f"dry run failed ({rc}): {buf.getvalue()}")
    p = seen["plan"]
    return {"seconds": seconds, "planning_s": p.seconds, "reading_s": seconds - p.seconds, "frames": p.frames,
            "grid_points": p.grid_points, "crops": p.crops,
            "distinct_tiles": {m.maptype: m.requests for m in p.maptypes}, "to_fetch": p.to_fetch,
            "summary": buf.getvalue().strip().splitlines()}


def unpack_before(dest: Path) -> Path:
    """``datasets_tools`` at :data:`BEFORE`, unpacked as ``dest/datasets_tools_before``."""
    data = subprocess.run(["git", "-C", str(ROOT), "archive", BEFORE, "datasets_tools"], check=True,
                          capture_output=True).stdout
    with tarfile.open(fileobj=io.BytesIO(data)) as tar:
        tar.extractall(dest, filter="data")
    shutil.move(dest / "datasets_tools", dest / "datasets_tools_before")
    return dest


def plan_before(root: Path, out: Path, grid: bool, keys: bool = False) -> dict:
    """The planning of ``build`` before this work, up to its first request, with that code's own steps."""
    old = importlib.import_module("datasets_tools_before")
    importlib.import_module("datasets_tools_before.cli")  # what its build command imported (synthtown, open3d)
    b = importlib.import_module("datasets_tools_before.build")
    provenance = importlib.import_module("datasets_tools_before.provenance")
    read_frames = importlib.import_module("datasets_tools_before.readers").read_frames
    source = importlib.import_module("datasets_tools_before.sources").XYZSource(ZOOM, SIZE, DEAD_URL, UA)
    assert old.__file__ and "datasets_tools_before" in old.__file__
    t0 = time.perf_counter()
    cfg = b.BuildConfig(dataset="kitti360", root=root, out=out, maptypes=list(MAPTYPES), zoom=ZOOM, size=SIZE,
                        grid_stride=STRIDE if grid else None, grid_margin=MARGIN)
    result = read_frames("kitti360", root, None, check_files=False)
    t_read = time.perf_counter() - t0
    # build(): the frames; _build_locked(): tile parameters, grid, planned tiles with their provenance
    frames = b.subsample(sorted(result.frames, key=lambda f: (f.seq, f.frame)), cfg.every)
    tparams = {m: provenance.tile_params(source.identity(), m, cfg.zoom, cfg.size, source.scale) for m in cfg.maptypes}
    pts = b.grid_points(frames, cfg.grid_stride, cfg.grid_margin) if cfg.grid_stride else []
    planned = {out / b.tile_relpath(m, f.seq, f.frame): provenance.record(tparams[m], f.lat, f.lon)
               for m in cfg.maptypes for f in frames}
    planned.update({out / b.tile_relpath(m, b.GRID_DIR, p["id"]): provenance.record(tparams[m], p["lat"], p["lon"])
                    for m in cfg.maptypes for p in pts})
    distinct: dict[str, set[str]] = {}
    for m in cfg.maptypes:
        distinct[m] = set()
        for items in ([(f"{f.seq}/{f.frame}", f.lat, f.lon, out / b.tile_relpath(m, f.seq, f.frame)) for f in frames],
                      [(p["id"], p["lat"], p["lon"], out / b.tile_relpath(m, b.GRID_DIR, p["id"])) for p in pts]):
            # _render_tiles: the reuse check of every crop, its requests, the fetcher's deduplication
            todo = [it for it in items if not b._reusable(it[3], cfg.size, provenance.record(tparams[m], it[1], it[2]))]
            reqs = {name: source.requests_for(lat, lon, m) for name, lat, lon, _ in todo}
            unique = list({r.key: r for rs in reqs.values() for r in rs}.values())
            distinct[m].update(r.key for r in unique)
            del todo, reqs, unique
    seconds = time.perf_counter() - t0
    res = {"seconds": seconds, "planning_s": seconds - t_read, "reading_s": t_read, "frames": len(frames),
           "grid_points": len(pts), "crops": len(planned), "distinct_tiles": {m: len(k) for m, k in distinct.items()}}
    if keys:
        res["keys"] = distinct
    return res


def keys_now(root: Path, grid: bool) -> dict[str, set[str]]:
    """The distinct tile keys of the current plan (all crops), for the equality check."""
    from datasets_tools.build import make_grid, subsample
    from datasets_tools.readers import read_frames
    from datasets_tools.sources import XYZSource

    frames = subsample(sorted(read_frames("kitti360", root, None, check_files=False).frames,
                              key=lambda f: (f.seq, f.frame)), 1)
    lat, lon = np.array([f.lat for f in frames]), np.array([f.lon for f in frames])
    if grid:
        g = make_grid(frames, STRIDE, MARGIN)
        lat, lon = np.concatenate([lat, g.lat]), np.concatenate([lon, g.lon])
    src = XYZSource(ZOOM, SIZE, DEAD_URL, UA)
    return {m: set(src.plan(lat, lon, m).keys()) for m in MAPTYPES}


# ------------------------------------------------------------------------------------------- processes
def child(which: str, root: Path, grid: bool, before_dir: Path | None) -> dict:
    """Run one path in a fresh process; its result and its own peak RSS."""
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(ROOT)] + ([str(before_dir)] if before_dir else [])))
    cmd = [sys.executable, str(Path(__file__).resolve()), "--child", which, "--root", str(root)] + (
        ["--grid"] if grid else [])
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, check=True, capture_output=True, text=True, env=env, cwd=ROOT)
    res = json.loads(proc.stdout.strip().splitlines()[-1])
    res["process_wall_s"] = time.perf_counter() - t0  # interpreter start and imports included
    return res


def run_child(args) -> None:
    out = Path(tempfile.mkdtemp()) / "out"  # never created: the dry run writes nothing
    importlib.import_module("datasets_tools.cli" if args.child == "now" else "datasets_tools_before.cli")
    imports = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    res = (plan_now if args.child == "now" else plan_before)(args.root, out, args.grid)
    res["peak_rss_mib"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    res["rss_after_imports_mib"] = imports
    print(json.dumps(res))


def linear_fit(xs: list[float], ys: list[float], x: float) -> float:
    slope, intercept = np.polyfit(np.asarray(xs, float), np.asarray(ys, float), 1)
    return float(slope * x + intercept)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="100 k frames, no extrapolation runs")
    ap.add_argument("--out", type=Path, default=ROOT / "benchmarks/results/planning.json")
    ap.add_argument("--child", choices=["now", "before"], help=argparse.SUPPRESS)
    ap.add_argument("--root", type=Path, help=argparse.SUPPRESS)
    ap.add_argument("--grid", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        return run_child(args)

    n_frames = 100_000 if args.quick else 1_000_000
    tmp = Path(tempfile.mkdtemp(prefix="agplace-planning-"))
    results: dict = {"python": platform.python_version(), "machine": platform.machine(),
                     "cpus": os.cpu_count(), "load_avg_at_start": os.getloadavg(), "before_commit": BEFORE,
                     "zoom": ZOOM, "size_px": SIZE, "maptypes": list(MAPTYPES), "grid_stride_m": STRIDE,
                     "grid_margin_m": MARGIN, "workloads": {}}
    try:
        before_dir = unpack_before(tmp / "before")
        roots = {}
        for name, n, seqs, side in (("grid", 20_000, 2, 9875.0), ("frames", n_frames, 100, 9875.0),
                                    ("small", 5_000, 2, 1625.0)):
            roots[name] = tmp / name
            t0 = time.perf_counter()
            write_positions(roots[name], n, seqs, side)
            print(f"{name}: {n} positions written in {time.perf_counter() - t0:.0f} s", flush=True)

        # now: each workload in its own process, through the CLI
        for name, root, grid in (("grid", roots["grid"], True), ("frames", roots["frames"], False),
                                 ("frames+grid", roots["frames"], True)):
            r = child("now", root, grid, None)
            results["workloads"][name] = {"now": r}
            print(f"now    {name:12s}: {r['frames']} frames, {r['grid_points']} grid points, {r['crops']} crops, "
                  f"{sum(r['distinct_tiles'].values())} distinct tiles; {r['seconds']:.1f} s (reading "
                  f"{r['reading_s']:.1f} s, planning {r['planning_s']:.1f} s), peak RSS {r['peak_rss_mib']:.0f} MiB",
                  flush=True)

        # before: the grid workload in full
        r = child("before", roots["grid"], True, before_dir)
        w = results["workloads"]["grid"]
        w["before"] = dict(r, measured="in full")
        assert (r["frames"], r["grid_points"], r["distinct_tiles"]) == (w["now"]["frames"], w["now"]["grid_points"],
                                                                        w["now"]["distinct_tiles"]), "plans differ"
        print(f"before grid        : {r['seconds']:.1f} s, peak RSS {r['peak_rss_mib']:.0f} MiB", flush=True)

        # before: the frames workload, extrapolated from smaller sizes (its own drives, the first n frames)
        sizes = [] if args.quick else [20_000, 50_000, 100_000]
        points = []
        for n in sizes:
            root = tmp / f"before-{n}"
            write_positions(root, n, max(2, n // 10_000), 9875.0)
            r = child("before", root, False, before_dir)
            points.append({"frames": n, "seconds": r["seconds"], "reading_s": r["reading_s"],
                           "planning_s": r["planning_s"], "peak_rss_mib": r["peak_rss_mib"]})
            print(f"before frames {n:7d}: {r['seconds']:.1f} s, peak RSS {r['peak_rss_mib']:.0f} MiB", flush=True)
            shutil.rmtree(root)
        if points:
            xs = [p["frames"] for p in points]
            est = {k: linear_fit(xs, [p[k] for p in points], n_frames)
                   for k in ("seconds", "reading_s", "planning_s", "peak_rss_mib")}
            results["workloads"]["frames"]["before"] = dict(
                est, measured=f"linear fit over {xs} frames, extrapolated to {n_frames} (an underestimate if "
                              "the per-frame cost keeps growing with size)", points=points)
            print(f"before frames {n_frames} (extrapolated): {est['seconds']:.0f} s, "
                  f"peak RSS {est['peak_rss_mib']:.0f} MiB", flush=True)

        # small: before and now in this process, interleaved, same outputs
        sys.path.insert(0, str(before_dir))
        small = {}
        for grid in (False, True):
            times = {"before": [], "now": []}
            for _ in range(3):
                times["before"].append(plan_before(roots["small"], tmp / "o", grid)["seconds"])
                times["now"].append(plan_now(roots["small"], tmp / "o", grid)["seconds"])
            ref = plan_before(roots["small"], tmp / "o", grid, keys=True)
            now = plan_now(roots["small"], tmp / "o", grid)
            same = (ref["keys"] == keys_now(roots["small"], grid)
                    and (ref["frames"], ref["grid_points"], ref["crops"], ref["distinct_tiles"])
                    == (now["frames"], now["grid_points"], now["crops"], now["distinct_tiles"]))
            med = {k: statistics.median(v) for k, v in times.items()}
            small["frames+grid" if grid else "frames"] = {
                "frames": now["frames"], "grid_points": now["grid_points"], "crops": now["crops"],
                "distinct_tiles": now["distinct_tiles"], "median_s": med, "all_s": times,
                "speedup_before_over_now": med["before"] / med["now"], "identical_plans": same}
            print(f"small {'frames+grid' if grid else 'frames':11s}: {now['frames']} frames, {now['grid_points']} "
                  f"grid points: before {med['before']:.2f} s, now {med['now']:.2f} s "
                  f"({med['before'] / med['now']:.1f}x), identical {same}", flush=True)
            assert same, "before and now plan differently"
        results["small_same_process"] = small
        results["load_avg_at_end"] = os.getloadavg()
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(results, indent=2) + "\n")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
