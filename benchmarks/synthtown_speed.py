"""synthtown rendering speed: camera frame, LiDAR scan and z20 aerial tiles, the code now against the code at
``BEFORE`` (the tree the speed-up started from), in one process, interleaved, outputs checked identical.

    .venv/bin/python benchmarks/synthtown_speed.py                  # writes benchmarks/results/synthtown_speed.json
    .venv/bin/python benchmarks/synthtown_speed.py --frames 4 --tiles 2      # a smoke run
    .venv/bin/python benchmarks/synthtown_speed.py --town data/synthtown-demo --tiny-town

Before: ``mesh.py``, ``shading.py``, ``sensors.py`` and ``aerial.py`` as of ``BEFORE``, read with ``git show``
and executed as the package ``datasets_tools._synthtown_before`` (its other modules, unchanged since, are
today's). Each side gets its own ``Scene`` over the same mesh arrays.

Workload: the ``--preset`` town (default ``demo-full``: 704 x 188 camera, 64 x 1440 LiDAR, the demo preset's
sensors when this benchmark was written) and seed, built as
``generate`` builds it; ``--frames`` frames spread along the first drive(s) and ``--tiles`` z20 tiles per
style spread over the pyramid. Per frame and per tile the two sides run back to back with the order
alternating (before first on even items, now first on odd ones), each from a fresh generator with the
generator's key, camera then LiDAR on one generator as ``generate`` does; after one warm-up item (caches,
lattices). Reported per part: median and mean milliseconds, and the ratio now / before of the medians and
of the totals. Every output pair is compared (arrays equal, PNG bytes equal for images and tiles);
``identical`` says whether all were.

``--town DIR``: also compare today's outputs with a generated town's files (frames' PNG and ``.bin`` bytes,
tiles' PNG bytes), when that town was made with the same preset and seed. ``--tiny-town``: also time the
whole ``python -m datasets_tools synthtown --preset tiny --workers 1`` before (unpacked from git into a temp
folder) and now, alternating, ``--tiny-rounds`` rounds each, and compare every file of the two towns.

Timings are wall clock on whatever machine runs it; ratios come from the same process and the same load.
"""

from __future__ import annotations

import argparse
import importlib
import json
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time
import types
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import cv2
import open3d as o3d

from datasets_tools.geodesy import KITTI360_FRAME
from datasets_tools.kitti360_format import image_path, velodyne_path
from datasets_tools.tiles import local_tile_path

gen = importlib.import_module("datasets_tools.synthtown.generate")
now_mesh = importlib.import_module("datasets_tools.synthtown.mesh")
now_sensors = importlib.import_module("datasets_tools.synthtown.sensors")
now_aerial = importlib.import_module("datasets_tools.synthtown.aerial")
from town_time import digest, unpack

from datasets_tools.synthtown.drive import AERIAL_LIGHTING, plan_drives
from datasets_tools.synthtown.presets import PRESETS
from datasets_tools.synthtown.world import generate_world, parked_cars

BEFORE = "2f6deb45c365b2a2874f5b3a268b479500a94324"
_CHANGED = ("mesh", "shading", "sensors", "aerial")  # in import order
_PKG = "datasets_tools._synthtown_before"


def _resolve(rev: str) -> str:
    return subprocess.run(["git", "-C", str(ROOT), "rev-parse", rev], check=True, capture_output=True,
                          text=True).stdout.strip()


def load_before(rev: str) -> dict[str, types.ModuleType]:
    """The changed modules as of ``rev``, as ``datasets_tools._synthtown_before.<name>``; their relative
    imports of unchanged modules (materials, world, ``..geodesy``, ...) resolve to today's."""
    pkg = types.ModuleType(_PKG)
    pkg.__path__ = []
    sys.modules[_PKG] = pkg
    for name in ("materials", "world"):
        sys.modules[f"{_PKG}.{name}"] = importlib.import_module(f"datasets_tools.synthtown.{name}")
    mods = {}
    for name in _CHANGED:
        path = f"datasets_tools/synthtown/{name}.py"
        src = subprocess.run(["git", "-C", str(ROOT), "show", f"{rev}:{path}"], check=True,
                             capture_output=True, text=True).stdout
        mod = types.ModuleType(f"{_PKG}.{name}")
        mod.__package__ = _PKG
        mod.__file__ = f"{rev[:7]}:{path}"
        sys.modules[mod.__name__] = mod
        exec(compile(src, mod.__file__, "exec"), mod.__dict__)
        mods[name] = mod
    return mods


def _stats(before: list[float], now: list[float]) -> dict:
    mb, mn = statistics.median(before), statistics.median(now)
    return {"n": len(now), "before_ms_median": round(mb * 1e3, 2), "now_ms_median": round(mn * 1e3, 2),
            "before_ms_mean": round(statistics.fmean(before) * 1e3, 2),
            "now_ms_mean": round(statistics.fmean(now) * 1e3, 2),
            "ratio_now_before_median": round(mn / mb, 3), "ratio_now_before_total": round(sum(now) / sum(before), 3)}


def _timed(fn, *args):
    t0 = time.perf_counter()
    out = fn(*args)
    return out, time.perf_counter() - t0


def bench_frames(before: dict, preset, seed: int, n_frames: int, town: Path | None) -> dict:
    world = generate_world(preset, seed)
    static = now_mesh.static_mesh(world, seed)
    rig = now_sensors.Rig(image_size=preset.image_size)
    drives = plan_drives(world, preset.n_sequences, preset.route_m, preset.frame_spacing_m, seed)
    per = -(-(n_frames + 1) // len(drives))  # (drive, frame) items, spread along every drive in turn
    items = [(d, int(round(j * (len(d.xy) - 1) / max(per - 1, 1)))) for j in range(per) for d in drives]
    items = items[:n_frames + 1]
    scenes: dict = {}
    times = {"camera": ([], []), "lidar": ([], [])}
    identical, town_same, town_checked = True, True, 0
    for i, (d, k) in enumerate(items):
        if d.index not in scenes:
            arrays = now_mesh.MeshArrays.concat([static, now_mesh.cars_mesh(parked_cars(world, d.cars_seed))])
            scenes[d.index] = (before["mesh"].Scene(arrays), now_mesh.Scene(arrays))
        local = gen._vehicle_poses_local(d, rig)
        cam_pose, velo_pose = local[k] @ rig.cam_to_vehicle, local[k] @ rig.velo_to_vehicle
        out = {}
        for side in ((0, 1) if i % 2 == 0 else (1, 0)):
            sensors = before["sensors"] if side == 0 else now_sensors
            rng = np.random.default_rng([seed, 7, d.index, k])
            img, t_cam = _timed(sensors.render_camera, scenes[d.index][side], cam_pose, rig, d.lighting, seed, rng)
            pts, t_lid = _timed(sensors.scan_lidar, scenes[d.index][side], velo_pose, rig, preset.lidar_beams,
                                preset.lidar_columns, preset.lidar_range_m, rng)
            out[side] = (img, pts)
            if i > 0:  # item 0 warms the caches up
                times["camera"][side].append(t_cam)
                times["lidar"][side].append(t_lid)
        same = (np.array_equal(out[0][0], out[1][0]) and gen._png_bytes(out[0][0]) == gen._png_bytes(out[1][0])
                and out[0][1].dtype == out[1][1].dtype and out[0][1].tobytes() == out[1][1].tobytes())
        identical &= same
        if town is not None:
            seq = gen.sequence_name(d.index)
            town_same &= (gen._png_bytes(out[1][0]) == (town / image_path(seq, k)).read_bytes()
                          and out[1][1].tobytes() == (town / velodyne_path(seq, k)).read_bytes())
            town_checked += 1
    res = {part: _stats(*times[part]) for part in times}
    res["frames"] = [[gen.sequence_name(d.index), k] for d, k in items]
    res["identical"] = bool(identical)
    if town is not None:
        res["town_frames_checked"] = town_checked
        res["town_identical"] = bool(town_same)
    return res


def bench_tiles(before: dict, preset, seed: int, n_tiles: int, town: Path | None) -> dict:
    world = generate_world(preset, seed)
    static = now_mesh.static_mesh(world, seed)
    frame = KITTI360_FRAME
    cx, cy = (float(v) for v in frame.to_xy(gen.DEFAULT_LAT, gen.DEFAULT_LON))
    tiles = now_aerial.tile_set(frame, (cx, cy), preset.extent_m / 2 + preset.tile_margin_m, preset.zooms)
    z20 = tiles[max(tiles)]
    picks = [z20[int(j)] for j in np.linspace(0, len(z20) - 1, n_tiles + 1).round()]
    sat = now_mesh.MeshArrays.concat([static, now_mesh.cars_mesh(parked_cars(world, seed * 1000 + 999))])
    road = now_mesh.map_mesh(world)
    scenes = {"satellite": (before["mesh"].Scene(sat), now_mesh.Scene(sat)),
              "roadmap": (before["mesh"].Scene(road), now_mesh.Scene(road))}
    res: dict = {"tiles": [[t.z, t.x, t.y] for t in picks]}
    identical, town_same, town_checked = True, True, 0
    for style in ("satellite", "roadmap"):
        times: tuple[list, list] = ([], [])
        for i, t in enumerate(picks):
            out = {}
            for side in ((0, 1) if i % 2 == 0 else (1, 0)):
                aerial = before["aerial"] if side == 0 else now_aerial
                sc = scenes[style][side]
                if style == "satellite":
                    img, dt = _timed(aerial.render_satellite, sc, t, frame, (cx, cy), AERIAL_LIGHTING, seed)
                else:
                    img, dt = _timed(aerial.render_roadmap, sc, t, frame, (cx, cy))
                out[side] = img
                if i > 0:
                    times[side].append(dt)
            identical &= np.array_equal(out[0], out[1]) and gen._png_bytes(out[0]) == gen._png_bytes(out[1])
            if town is not None:
                town_same &= gen._png_bytes(out[1]) == local_tile_path(town / "tiles" / style, t).read_bytes()
                town_checked += 1
        res[style] = _stats(*times)
    res["identical"] = bool(identical)
    if town is not None:
        res["town_tiles_checked"] = town_checked
        res["town_identical"] = bool(town_same)
    return res


def bench_tiny_town(rev: str, rounds: int) -> dict:
    """Whole ``--preset tiny`` towns, before and now, each in a fresh interpreter (wall time of the
    command, imports included; the CLI's own stage times kept); every file of the towns compared."""
    with tempfile.TemporaryDirectory(prefix="synthtown-speed-") as tmp:
        tmp = Path(tmp)
        src = tmp / "before-src"
        src.mkdir()
        unpack(rev, src)
        walls: dict[str, list[float]] = {"before": [], "now": []}
        stages: dict[str, list[str]] = {"before": [], "now": []}
        for r in range(rounds):
            for side in (("before", "now") if r % 2 == 0 else ("now", "before")):
                out = tmp / f"{side}-{r}"
                t0 = time.perf_counter()
                run = subprocess.run([sys.executable, "-m", "datasets_tools", "synthtown", "--out", str(out),
                                      "--preset", "tiny", "--seed", "0", "--workers", "1", "--quiet"], check=True,
                                     cwd=src if side == "before" else ROOT, capture_output=True, text=True)
                walls[side].append(time.perf_counter() - t0)
                stages[side] += [ln.strip() for ln in run.stdout.splitlines() if ln.strip().startswith("time:")]
        ref = digest(tmp / "before-0")
        same = all(digest(tmp / f"{s}-{r}") == ref for s in ("before", "now") for r in range(rounds))
        return {"rounds": rounds, "before_s": [round(w, 2) for w in walls["before"]],
                "now_s": [round(w, 2) for w in walls["now"]], "cli_time_lines": stages,
                "ratio_now_before_median": round(statistics.median(walls["now"]) / statistics.median(walls["before"]), 3),
                "files_compared": len(ref), "identical": bool(same)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--frames", type=int, default=12, help="timed frames (one more warms up)")
    ap.add_argument("--tiles", type=int, default=6, help="timed z20 tiles per style (one more warms up)")
    ap.add_argument("--preset", default="demo-full", choices=sorted(PRESETS))
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--before", default=BEFORE, help="git revision of the code to compare against")
    ap.add_argument("--town", type=Path, help="a town generated with --preset/--seed: compare with its files")
    ap.add_argument("--tiny-town", action="store_true", help="also time whole tiny towns before and now")
    ap.add_argument("--tiny-rounds", type=int, default=2)
    ap.add_argument("--out", type=Path, default=ROOT / "benchmarks/results/synthtown_speed.json")
    args = ap.parse_args()

    rev = _resolve(args.before)
    town = args.town
    if town is not None:
        params = json.loads((town / "synthtown.json").read_text())["params"]
        if (params["preset"], params["seed"]) != (args.preset, args.seed):
            ap.error(f"{town} is preset {params['preset']} seed {params['seed']}, not {args.preset} {args.seed}")
        if (params["lat"], params["lon"]) != (gen.DEFAULT_LAT, gen.DEFAULT_LON):
            ap.error(f"{town} is not anchored at the default lat/lon")
    before = load_before(rev)
    preset = PRESETS[args.preset]
    results: dict = {
        "before_commit": rev, "preset": args.preset, "seed": args.seed,
        "image_size": list(preset.image_size), "lidar": [preset.lidar_beams, preset.lidar_columns],
        "python": platform.python_version(), "numpy": np.__version__, "open3d": o3d.__version__,
        "cv2": cv2.__version__, "cpus": os.cpu_count(), "nice": os.nice(0),
        "openblas_num_threads_env": os.environ.get("OPENBLAS_NUM_THREADS"),
        "load_avg_at_start": os.getloadavg(),
    }
    t0 = time.perf_counter()
    results["frames"] = bench_frames(before, preset, args.seed, args.frames, town)
    results["tiles_z20"] = bench_tiles(before, preset, args.seed, args.tiles, town)
    if args.tiny_town:
        results["tiny_town"] = bench_tiny_town(rev, args.tiny_rounds)
    results["identical"] = bool(results["frames"]["identical"] and results["tiles_z20"]["identical"]
                                and results.get("tiny_town", {}).get("identical", True))
    results["load_avg_at_end"] = os.getloadavg()
    results["bench_s"] = round(time.perf_counter() - t0, 1)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(results, indent=2) + "\n")
    print(json.dumps(results, indent=2))


if __name__ == "__main__":
    main()
