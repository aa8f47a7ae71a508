"""Inference runtime of AGPlace against a MinkLoc++-style late-fusion model (paper Table 7). Writes JSON.

    .venv/bin/python benchmarks/runtime.py                    # -> benchmarks/results/runtime.json
    .venv/bin/python benchmarks/runtime.py --quick --out /tmp/runtime.json   # smoke run, tiny sizes

Models, all randomly initialised (weights do not change the cost):
  * agplace: build_ground_model(), the paper-size AGPlace ground model (256-d descriptor);
  * late_fusion: build_late_fusion_model(), MinkLoc++ late fusion at AGPlace's widths (ResNet-18 to
    layer3, voxel planes 64/128/256 with MinkLoc3D's top-down path, 128 + 128 = 256-d descriptor);
  * aerial: AerialModel with a satellite and a road-map encoder (one query = one tile of each).
Inputs at the paper's size: query images 256 x 958 (a KITTI-360 376 x 1408 frame resized to 256 on the
short side, as torchvision's Resize(256) does), made from synthtown camera frames; the same frames'
LiDAR clouds voxelised at 0.5 m (``ones`` features); aerial tiles 256 x 256 from the town's zoom-20
tiles. The town is a synthtown "tiny" generated into a temporary folder unless --town names one.

Each measurement runs in a fresh subprocess of this script. Memory: one subprocess per model, which
builds it and runs 2 passes at batch 1, then at the throughput batch ``--batch``; on CPU the figure is
the rise of the process's RSS high-water mark (VmHWM) over its RSS just before the model was built
(weights + activations; cumulative, so the throughput-batch figure covers batch 1 too), on CUDA
torch.cuda.max_memory_allocated over each batch's passes (weights + that batch's inputs + activations).
Speed: one more subprocess holds all three models and runs their passes in turn (``--warmup`` untimed
rounds, then ``--reps`` timed ones) at batch 1 and at ``--batch``, so load from other work on a shared
machine hits every model alike; eval mode, no_grad; medians, and minima (the least disturbed). A ground
pass voxelises the clouds (timed apart and reported, part of the FPS) and runs the model; FPS = queries
per second. Ratios AGPlace / late fusion come from the same run. ``--device auto`` measures on the CPU
and, when a GPU is present, on CUDA as well.
Paper Table 7 (A100): AGPlace 62 FPS, 0.61 GB.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from functools import partial
from pathlib import Path

import numpy as np
import torch
from torch import Tensor, nn

BENCH = Path(__file__).resolve().parent
ROOT = BENCH.parent
sys.path[:0] = [str(ROOT), str(BENCH)]

from proc_memory import reset_high_water, status_kib
from sparse_conv import environment, sync
from train_speed import rss_mib

from agplace.data.io import load_points, load_rgb
from agplace.data.transforms import TileTransform, to_tensor
from agplace.models import AerialEncoder, AerialModel, build_ground_model
from agplace.models.late_fusion import build_late_fusion_model
from agplace.sparse import voxelize

VOXEL_SIZE = 0.5
KITTI360_FRAME_HW = (376, 1408)
PAPER_IMAGE_HW = (256, 958)  # int(1408 * 256 / 376) = 958, torchvision Resize(256)
QUICK_IMAGE_HW = (64, 240)
PAPER_TILE, QUICK_TILE = 256, 64
MAPTYPES = ("satellite", "roadmap")
PAPER_TABLE7 = {"model": "AGPlace", "fps": 62.0, "memory_gb": 0.61, "gpu": "NVIDIA A100"}

GROUND_MODELS: dict[str, Callable[[], nn.Module]] = {
    "agplace": build_ground_model,
    "late_fusion": build_late_fusion_model,
}
MODELS: dict[str, Callable[[], nn.Module]] = {
    **GROUND_MODELS,
    "aerial": lambda: AerialModel({m: AerialEncoder() for m in MAPTYPES}),
}
TIMING = "timing"  # the worker that times every model, interleaved
MEMORY_PASSES = 2


# ----- inputs -------------------------------------------------------------------------------------------
def ensure_town(town: Path | None, workdir: Path) -> Path:
    """An existing synthtown, or a fresh "tiny" one generated under ``workdir``."""
    from datasets_tools.synthtown import SynthtownConfig, generate

    if town is not None:
        if not (town / "synthtown.json").is_file():
            raise SystemExit(f"--town {town}: not a synthtown (no synthtown.json)")
        return town
    town = workdir / "town"
    generate(town, SynthtownConfig(preset="tiny"), progress=False, workers=2)
    return town


def pick(items: list[Path], n: int) -> list[Path]:
    """``n`` items evenly spread over ``items`` (repeating when there are fewer)."""
    if not items:
        raise ValueError("nothing to pick from")
    idx = np.linspace(0, len(items) - 1, n).round().astype(int) if len(items) >= n else np.arange(n) % len(items)
    return [items[i] for i in idx]


def load_inputs(town: Path, n: int, image_hw: tuple[int, int], tile: int) -> dict:
    """``n`` queries from ``town``: images [n, 3, H, W], clouds (list of [N_i, 4]), tiles per map type
    [n, 3, tile, tile], all ImageNet-normalised float32, plus a description of what was loaded."""
    import cv2

    scans = sorted(town.glob("data_3d_raw/*/velodyne_points/data/*.bin"))
    scans = pick(scans, n)
    images, clouds = [], []
    for scan in scans:
        seq = scan.parents[2].name
        png = town / "data_2d_raw" / seq / "image_00" / "data_rect" / f"{scan.stem}.png"
        rgb = cv2.resize(load_rgb(png), (image_hw[1], image_hw[0]), interpolation=cv2.INTER_AREA)
        images.append(to_tensor(rgb))
        clouds.append(torch.from_numpy(load_points(scan)))
    tiles = {}
    to_tile = TileTransform(crop=256, resize=tile)
    for m in MAPTYPES:
        files = sorted((town / "tiles" / m / "20").glob("*/*.png"))
        tiles[m] = torch.stack([to_tile(load_rgb(f)) for f in pick(files, n)])
    voxels = [len(voxelize([c], VOXEL_SIZE)) for c in clouds]
    info = {
        "town": str(town),
        "frames": [f"{s.parents[2].name}/{s.stem}" for s in scans],
        "points_per_cloud": [int(c.shape[0]) for c in clouds],
        "voxels_per_cloud": voxels,
        "mean_voxels_per_cloud": float(np.mean(voxels)),
    }
    return {"images": torch.stack(images), "clouds": clouds, "tiles": tiles, "info": info}


# ----- measurement (runs in the worker subprocess) --------------------------------------------------------
def rss_now_mib() -> float:
    kib = status_kib("VmRSS")
    return kib / 1024 if kib is not None else rss_mib()


def rss_high_water_mib() -> float:
    kib = status_kib("VmHWM")
    return kib / 1024 if kib is not None else rss_mib()


def param_count(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters())


def summary(ms: list[float]) -> dict:
    return {"median_ms": statistics.median(ms), "min_ms": min(ms)}


def time_interleaved(runs: dict[str, Callable[[], dict[str, float]]], warmup: int, reps: int) -> dict:
    """Calls every ``run`` (returning named durations in ms) in turn, warmup + reps rounds, so that other
    load on the machine hits all alike; -> name -> duration name -> median / minimum over the reps."""
    times: dict[str, dict[str, list[float]]] = {name: {} for name in runs}
    for i in range(warmup + reps):
        for name, run in runs.items():
            durations = run()
            if i >= warmup:
                for k, v in durations.items():
                    times[name].setdefault(k, []).append(v)
    return {name: {k: summary(v) for k, v in t.items()} for name, t in times.items()}


def ground_pass(model: nn.Module, images: Tensor, clouds: list[Tensor], device: torch.device) -> dict:
    """One query batch: voxelise, then the model; durations in ms."""
    sync(device)
    t0 = time.perf_counter()
    vox = voxelize(clouds, VOXEL_SIZE, device=device)
    sync(device)
    t1 = time.perf_counter()
    model(images, vox)
    sync(device)
    t2 = time.perf_counter()
    return {"voxelize": (t1 - t0) * 1e3, "model": (t2 - t1) * 1e3, "total": (t2 - t0) * 1e3}


def aerial_pass(model: nn.Module, tiles: dict[str, Tensor], device: torch.device) -> dict:
    """One batch of tiles (every map type); duration in ms."""
    sync(device)
    t0 = time.perf_counter()
    model(tiles)
    sync(device)
    return {"total": (time.perf_counter() - t0) * 1e3}


def build(name: str, device: torch.device) -> nn.Module:
    torch.manual_seed(0)
    return MODELS[name]().to(device).eval()


def make_pass(name: str, model: nn.Module, inputs: dict, bs: int, device: torch.device) -> Callable[[], dict]:
    """One pass of model ``name`` over the first ``bs`` queries (moved to ``device`` here, once)."""
    if name in GROUND_MODELS:
        images = inputs["images"][:bs].to(device)
        clouds = [c.to(device) for c in inputs["clouds"][:bs]]
        return partial(ground_pass, model, images, clouds, device)
    tiles = {m: t[:bs].to(device) for m, t in inputs["tiles"].items()}
    return partial(aerial_pass, model, tiles, device)


def measure_memory(name: str, inputs: dict, device: torch.device, batches: list[int]) -> dict:
    """Model ``name`` alone in this process: parameters and peak memory at each batch size."""
    reset_high_water()
    base = rss_now_mib()
    if device.type == "cuda":
        torch.cuda.reset_peak_memory_stats()
    model = build(name, device)
    res: dict = {"params": param_count(model), "rss_base_mib": base,
                 "rss_after_build_mib": rss_now_mib() - base, "batches": {}}
    for bs in batches:
        run = make_pass(name, model, inputs, bs, device)
        if device.type == "cuda":
            torch.cuda.synchronize()
            torch.cuda.reset_peak_memory_stats()
        with torch.no_grad():
            for _ in range(MEMORY_PASSES):
                run()
        r = {"peak_rss_increase_mib": rss_high_water_mib() - base}
        if device.type == "cuda":
            r["cuda_max_allocated_mib"] = torch.cuda.max_memory_allocated() / 2**20
        r["peak_memory_mib"] = r["cuda_max_allocated_mib" if device.type == "cuda" else "peak_rss_increase_mib"]
        res["batches"][str(bs)] = r
        del run
    return res


def measure_timing(inputs: dict, device: torch.device, batches: list[int], warmup: int, reps: int) -> dict:
    """Every model in this process, passes interleaved: name -> batch -> FPS and times."""
    models = {name: build(name, device) for name in MODELS}
    out: dict = {"threads": torch.get_num_threads(), "models": {name: {} for name in MODELS}}
    for bs in batches:
        runs = {name: make_pass(name, m, inputs, bs, device) for name, m in models.items()}
        with torch.no_grad():
            times = time_interleaved(runs, warmup, reps)
        for name, t in times.items():
            total = t["total"]["median_ms"]
            r = {"batch": bs, "times": t, "ms_per_query": total / bs, "fps": bs * 1e3 / total,
                 "fps_best": bs * 1e3 / t["total"]["min_ms"]}
            if "model" in t:
                r["fps_model_only"] = bs * 1e3 / t["model"]["median_ms"]
                r["voxelize_ms"] = t["voxelize"]["median_ms"]
            out["models"][name][str(bs)] = r
        del runs
    return out


def worker(args: argparse.Namespace) -> None:
    """The hidden ``--worker`` mode: memory of one model, or the timing of all, on one device; writes the
    result JSON to ``--result``."""
    inputs = torch.load(args.inputs, weights_only=True)
    batches, device = sorted({1, args.batch}), torch.device(args.device)
    load_start = os.getloadavg()
    if args.worker == TIMING:
        res = measure_timing(inputs, device, batches, args.warmup, args.reps)
    else:
        res = measure_memory(args.worker, inputs, device, batches)
    res["load_average_start"], res["load_average_end"] = load_start, os.getloadavg()
    Path(args.result).write_text(json.dumps(res, indent=2))


def run_worker(what: str, device: str, inputs: Path, args: argparse.Namespace, workdir: Path) -> dict:
    """Runs ``--worker what`` in a fresh subprocess of this script; returns its result."""
    result = workdir / f"{what}-{device}.json"
    cmd = [sys.executable, str(Path(__file__).resolve()), "--worker", what, "--inputs", str(inputs),
           "--result", str(result), "--device", device, "--batch", str(args.batch), "--reps", str(args.reps),
           "--warmup", str(args.warmup)]
    proc = subprocess.run(cmd, check=False, capture_output=True, text=True)
    if proc.returncode != 0:
        raise RuntimeError(f"measuring {what} on {device} failed (exit {proc.returncode}):\n{proc.stderr[-4000:]}")
    return json.loads(result.read_text())


def measure_device(device: str, inputs: Path, args: argparse.Namespace, workdir: Path) -> dict:
    """Memory of each model (a subprocess each), then the interleaved timing (one more): name -> result."""
    sect: dict = {}
    for name in MODELS:
        sect[name] = run_worker(name, device, inputs, args, workdir)
        print(f"[{device}] {name}: {sect[name]['params'] / 1e6:.2f} M parameters, peak memory " + ", ".join(
            f"batch {k} {v['peak_memory_mib']:.0f} MiB" for k, v in sect[name]["batches"].items()), flush=True)
    timing = run_worker(TIMING, device, inputs, args, workdir)
    for name in MODELS:
        for bs, r in timing["models"][name].items():
            sect[name]["batches"][bs] = {**r, **sect[name]["batches"][bs]}
        print(f"[{device}] {name}: " + ", ".join(
            f"batch {k} {v['fps']:.2f} FPS" for k, v in sect[name]["batches"].items()), flush=True)
    sect["timing_process"] = {k: timing[k] for k in ("threads", "load_average_start", "load_average_end")}
    return sect


# ----- report -------------------------------------------------------------------------------------------
def ratios(a: dict, b: dict) -> dict:
    """a / b for FPS (from medians and from best passes) and peak memory at each batch size, and for the
    parameter counts."""
    out = {"params": a["params"] / b["params"]}
    for bs in a["batches"]:
        ra, rb = a["batches"][bs], b["batches"][bs]
        out[f"fps_batch{bs}"] = ra["fps"] / rb["fps"]
        out[f"fps_best_batch{bs}"] = ra["fps_best"] / rb["fps_best"]
        out[f"peak_memory_batch{bs}"] = ra["peak_memory_mib"] / rb["peak_memory_mib"]
    return out


def table(report: dict) -> str:
    bs = str(report["settings"]["batch"])
    keys = ["1", bs] if bs != "1" else ["1"]
    head = f"{'device':6s} {'model':11s} {'params':>8s} " + " ".join(
        f"{'FPS b' + k:>9s} {'vox ms b' + k:>10s} {'mem MiB b' + k:>11s}" for k in keys)
    lines = [head]
    for dev, sect in report["results"].items():
        for name in MODELS:
            r = sect[name]
            cells = []
            for k in keys:
                b = r["batches"][k]
                vox = f"{b['voxelize_ms']:10.1f}" if "voxelize_ms" in b else f"{'-':>10s}"
                cells.append(f"{b['fps']:9.2f} {vox} {b['peak_memory_mib']:11.0f}")
            lines.append(f"{dev:6s} {name:11s} {r['params'] / 1e6:7.2f}M " + " ".join(cells))
        q = sect["ratios_agplace_over_late_fusion"]
        lines.append(f"{dev:6s} AGPlace / late fusion: " + ", ".join(f"{k} {v:.2f}x" for k, v in q.items()))
    t = report["reference"]["paper_table7"]
    lines.append(f"paper Table 7 ({t['gpu']}): {t['model']} {t['fps']:.0f} FPS, {t['memory_gb']} GB")
    return "\n".join(lines)


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--town", type=Path, help="an existing synthtown folder (default: generate a tiny one "
                    "in a temporary folder, ~20 s)")
    ap.add_argument("--device", choices=("cpu", "cuda", "auto"), default="auto",
                    help="where to measure; auto: the CPU, and CUDA as well when a GPU is present")
    ap.add_argument("--batch", type=int, help="throughput batch size (default 16; --quick: 2)")
    ap.add_argument("--reps", type=int, help="timed passes per batch size (default 10; --quick: 2)")
    ap.add_argument("--warmup", type=int, help="untimed passes first (default 2; --quick: 1)")
    ap.add_argument("--quick", action="store_true",
                    help=f"smoke run: {QUICK_IMAGE_HW[0]}x{QUICK_IMAGE_HW[1]} images, {QUICK_TILE} px tiles, "
                    "batch 2, 1 + 2 passes")
    ap.add_argument("--out", type=Path, default=BENCH / "results" / "runtime.json", help="JSON to write")
    ap.add_argument("--worker", choices=(*MODELS, TIMING), help=argparse.SUPPRESS)
    ap.add_argument("--inputs", type=Path, help=argparse.SUPPRESS)
    ap.add_argument("--result", type=Path, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    quick = {"batch": 2, "reps": 2, "warmup": 1}
    full = {"batch": 16, "reps": 10, "warmup": 2}
    for k, v in (quick if args.quick else full).items():
        if getattr(args, k) is None:
            setattr(args, k, v)
    if args.batch < 1 or args.reps < 1 or args.warmup < 0:
        ap.error("--batch and --reps must be >= 1, --warmup >= 0")
    return args


def main(argv: list[str] | None = None) -> None:
    args = parse_args(argv)
    if args.worker:
        worker(args)
        return
    if args.device == "cuda" and not torch.cuda.is_available():
        raise SystemExit("--device cuda: no GPU is available")
    devices = ["cpu", "cuda"] if args.device == "auto" and torch.cuda.is_available() else (
        ["cpu"] if args.device == "auto" else [args.device])
    image_hw, tile = (QUICK_IMAGE_HW, QUICK_TILE) if args.quick else (PAPER_IMAGE_HW, PAPER_TILE)
    t_start = time.perf_counter()
    machine = {k: v for k, v in environment().items() if not k.startswith("spconv")}
    with tempfile.TemporaryDirectory(prefix="agplace-runtime-") as tmp:
        workdir = Path(tmp)
        town = ensure_town(args.town, workdir)
        inputs = load_inputs(town, args.batch, image_hw, tile)
        info = inputs.pop("info")
        torch.save(inputs, workdir / "inputs.pt")
        print(f"[inputs] {args.batch} queries from {town}: images {image_hw[0]}x{image_hw[1]}, tiles {tile} px, "
              f"{info['mean_voxels_per_cloud']:.0f} voxels per cloud at {VOXEL_SIZE} m", flush=True)
        report: dict = {
            "benchmark": "runtime",
            "machine": machine,
            "settings": {
                "quick": args.quick, "devices": devices, "batch": args.batch, "reps": args.reps,
                "warmup": args.warmup, "voxel_size_m": VOXEL_SIZE, "voxel_features": ["ones"],
                "image_shape": [3, *image_hw], "image_source_frame_hw": list(KITTI360_FRAME_HW),
                "tile_shape": [3, tile, tile], "maptypes": list(MAPTYPES), "weights": "random init",
                "timing": "one subprocess, models interleaved; eval, no_grad; median (and min) of reps after warm-up; "
                "ground FPS includes voxelisation",
                "memory": f"one subprocess per model, {MEMORY_PASSES} passes per batch; cpu: VmHWM rise over RSS "
                "before the model is built; cuda: max_memory_allocated per batch",
                "inputs": {**info, "town": str(args.town) if args.town else "synthtown tiny (generated)"},
            },
            "reference": {"paper_table7": PAPER_TABLE7},
            "results": {},
        }
        for device in devices:
            sect = measure_device(device, workdir / "inputs.pt", args, workdir)
            sect["ratios_agplace_over_late_fusion"] = ratios(sect["agplace"], sect["late_fusion"])
            report["results"][device] = sect
    report["params"] = {name: report["results"][devices[0]][name]["params"] for name in MODELS}
    report["machine"]["device_names"] = {
        d: (torch.cuda.get_device_name(0) if d == "cuda" else machine.get("cpu")) for d in devices}
    report["machine"]["load_average_end"] = os.getloadavg()
    report["machine"]["wall_s"] = time.perf_counter() - t_start
    args.out.parent.mkdir(parents=True, exist_ok=True)
    tmp_out = args.out.with_suffix(".json.tmp")
    tmp_out.write_text(json.dumps(report, indent=2) + "\n")
    tmp_out.replace(args.out)
    print(table(report))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
