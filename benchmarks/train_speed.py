"""Training throughput and ground-model inference latency of AGPlace on this machine. Writes JSON.

    python benchmarks/train_speed.py [--town DIR] [--steps 6] [--out benchmarks/results/train_speed.json]

Two settings, measured in the same process on the same synthtown batches:
  * synthtown: the CPU-sized inputs of configs/synthtown.yaml (64 px images, 96 px tiles, batch 8,
    4 negatives, 1 m voxels);
  * paper: the paper's inputs (256 px short side, 256 px tiles, batch 16, 10 negatives, 0.5 m voxels).
Training throughput is queries per second over full steps (forward, MVMM + triplet, backward, Adam);
latency is the ground model's forward per query at batch 1 and at batch 16 (eval mode, no grad).
Peak memory: RSS high-water mark on CPU (ru_maxrss, whole process, so it grows monotonically over the
settings), max allocated on CUDA. With a GPU, also FPS of the ground model at the paper's input size
(paper Table 7: 62 FPS, 0.61 GB on an A100).

Data path (``--fit-steps``, 0 to skip): real ``Trainer.fit`` steps of configs/synthtown.yaml on the AG
dataset (the demo's when it exists, else the generated tiny one), with the mined negatives' tiles loaded
by the loader workers (agplace.data.candidate_tiles, "after") against the training step loading them
itself (the code before issue 13, "before"), alternated in this process, with and without
``data.cache_tiles``. Reported per run: training queries/s over the timed steps, and where the main
process's time went: waiting for the batch loader, loading tiles (decoding them, or waiting for the
candidate loader's workers), the rest of the step (forward, loss, backward, optimiser). The final
weights of a before/after pair are compared: the same run, so the same digest.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import contextlib

import pytorch_lightning as pl
import torch

from agplace.contract import LossBatch
from agplace.data import AGDataModule
from agplace.data.datasets import TrainPairDataset, collate
from agplace.losses import AGPlaceLoss, MVMMLoss, TripletLoss
from agplace.models import AerialEncoder, AerialModel, build_ground_model
from agplace.sparse import voxelize

SETTINGS = {
    "synthtown": {"image_short_side": 64, "tile_resize": 96, "batch": 8, "negatives": 4, "voxel_size": 1.0},
    "paper": {"image_short_side": 256, "tile_resize": None, "batch": 16, "negatives": 10, "voxel_size": 0.5},
}


def rss_mib() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def ensure_dataset(town: Path | None) -> Path:
    from datasets_tools.build import BuildConfig, build
    from datasets_tools.fetch import FetchPolicy
    from datasets_tools.readers import read_frames
    from datasets_tools.sources import LocalSource
    from datasets_tools.synthtown import SynthtownConfig, generate

    base = Path(tempfile.mkdtemp())
    town = town or base / "town"
    if not (town / "synthtown.json").is_file():
        generate(town, SynthtownConfig(preset="tiny"), progress=False, workers=2)
    ag = base / "ag"
    build(BuildConfig("synthtown", town, ag, ["satellite", "roadmap"]), read_frames("synthtown", town),
          LocalSource(20, 320, town / "tiles"), FetchPolicy(), None, progress=False, log=lambda *a: None)
    return ag


def sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize()


def measure(ag: Path, name: str, cfg: dict, steps: int, device: torch.device) -> dict:
    torch.manual_seed(0)
    dm = AGDataModule(str(ag), image_short_side=cfg["image_short_side"], tile_resize=cfg["tile_resize"],
                      num_workers=0)
    dm.setup("fit")
    pairs = TrainPairDataset(dm.ground("train"), dm.train_tiles)
    b, k = cfg["batch"], cfg["negatives"]
    batch = collate([pairs[i % len(pairs)] for i in range(b)])
    negs = collate([pairs[(i * 7 + 3) % len(pairs)] for i in range(b * k)])["tiles"]
    ground = build_ground_model().to(device)
    aerial = AerialModel({m: AerialEncoder() for m in dm.maptypes}).to(device)
    loss_fn = AGPlaceLoss(MVMMLoss(), TripletLoss())
    opt = torch.optim.Adam(list(ground.parameters()) + list(aerial.parameters()), lr=1e-5)
    images = batch["images"].to(device)
    tiles = {m: t.to(device) for m, t in batch["tiles"].items()}
    neg_tiles = {m: t.to(device) for m, t in negs.items()}
    xy = batch["xy"].to(device)
    neg_xy = xy[:, None].expand(b, k, 2) + 100.0
    if device.type == "cuda":
        torch.cuda.reset_peak_memory_stats()

    def step() -> None:
        vox = voxelize([p.to(device) for p in batch["points"]], cfg["voxel_size"], device=device)
        g = ground(images, vox)
        # one aerial forward for positives and negatives, as AGPlaceModule.training_step does
        both = aerial({m: torch.cat([tiles[m], neg_tiles[m]]) for m in tiles})
        pos, neg = both[:b], both[b:].reshape(b, k, -1)
        out = loss_fn(LossBatch(g, xy, pos, neg, neg_xy))
        opt.zero_grad()
        out["loss"].backward()
        opt.step()

    step()  # warm-up (kernel maps, allocator)
    sync(device)
    t0 = time.perf_counter()
    for _ in range(steps):
        step()
    sync(device)
    train_s = (time.perf_counter() - t0) / steps
    ground.eval()
    lat = {}
    with torch.no_grad():
        for bs in (1, 16):
            idx = [i % b for i in range(bs)]
            im = images[idx]
            pts = [batch["points"][i].to(device) for i in idx]
            ground(im, voxelize(pts, cfg["voxel_size"], device=device))
            sync(device)
            reps = 5 if bs == 1 else 2
            t0 = time.perf_counter()
            for _ in range(reps):
                ground(im, voxelize(pts, cfg["voxel_size"], device=device))
            sync(device)
            lat[f"batch{bs}_ms_per_query"] = (time.perf_counter() - t0) / reps / bs * 1000
    res = {"setting": name, **cfg, "image_shape": list(images.shape[1:]), "tile_shape": list(
        next(iter(tiles.values())).shape[1:]), "train_s_per_step": train_s, "train_queries_per_s": b / train_s,
           **lat, "fps_batch1": 1000 / lat["batch1_ms_per_query"], "peak_rss_mib": rss_mib()}
    if device.type == "cuda":
        res["cuda_max_allocated_gib"] = torch.cuda.max_memory_allocated() / 2**30
    return res


class _Clock(pl.Callback):
    """Wall time of each training step and the wait for its batch (the time from the previous step's end),
    and of the main process's tile loading inside the step, from step ``skip`` on."""

    def __init__(self, skip: int) -> None:
        self.skip = skip
        self.steps: list[float] = []
        self.waits: list[float] = []
        self.tiles: list[float] = []
        self._end: float | None = None
        self._start = 0.0
        self.tile_s = 0.0  # accumulated by the wrapped loaders while a step runs

    def on_train_batch_start(self, trainer, pl_module, batch, batch_idx) -> None:
        now = time.perf_counter()
        if self._end is not None and batch_idx >= self.skip:
            self.waits.append(now - self._end)
        self._start, self.tile_s = now, 0.0

    def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx) -> None:
        now = time.perf_counter()
        if batch_idx >= self.skip:
            self.steps.append(now - self._start)
            self.tiles.append(self.tile_s)
        self._end = now


def _timed(clock: _Clock, fn):
    def wrapper(*a, **k):
        t0 = time.perf_counter()
        try:
            return fn(*a, **k)
        finally:
            clock.tile_s += time.perf_counter() - t0
    return wrapper


def fit_run(ag: Path, loading: str, cache_tiles: bool, steps: int, skip: int = 4) -> dict:
    """``steps`` training steps of configs/synthtown.yaml; ``loading``: "workers" (CandidateTiles) or "step"
    (TileDataset.tiles in the training step, as before)."""
    import agplace.module as module_mod
    import train as train_script
    from agplace.data.candidate_tiles import CandidateTiles
    from agplace.data.datasets import TileDataset
    from agplace.digest import state_digest

    clock = _Clock(skip)
    pid = os.getpid()
    original_tiles, original_ensure = TileDataset.tiles, CandidateTiles.ensure
    patched_factory = None
    if loading == "step":
        patched_factory = module_mod.CandidateTiles
        module_mod.CandidateTiles = lambda *a, **k: None
        timed_tiles = _timed(clock, original_tiles)
        # only this process's calls count (the loader workers inherit the patch, and run in parallel)
        TileDataset.tiles = lambda self, i, symmetry=None: (timed_tiles if os.getpid() == pid else original_tiles)(
            self, i, symmetry)
    else:
        CandidateTiles.ensure = _timed(clock, original_ensure)
    folder = Path(tempfile.mkdtemp())
    argv, sys.argv = sys.argv, sys.argv[:1]  # the CLI reads its args below, not this script's
    try:
        cli = train_script.AGPlaceCLI(
            module_mod.AGPlaceModule, train_script.AGDataModule,
            seed_everything_default=0, run=False, save_config_callback=None,
            args=["--config", str(ROOT / "configs/synthtown.yaml"), "--data.root", str(ag),
                  "--data.cache_tiles", str(cache_tiles).lower(), "--trainer.max_steps", str(steps + skip),
                  "--trainer.limit_val_batches", "0", "--trainer.logger", "false",
                  "--trainer.enable_checkpointing", "false", "--trainer.callbacks", "[]",
                  "--trainer.enable_progress_bar", "false", "--trainer.enable_model_summary", "false",
                  "--trainer.default_root_dir", str(folder)])
        cli.trainer.callbacks.append(clock)
        cli.trainer.fit(cli.model, cli.datamodule)
        digest = state_digest(cli.model)
    finally:
        sys.argv = argv
        TileDataset.tiles, CandidateTiles.ensure = original_tiles, original_ensure
        if patched_factory is not None:
            module_mod.CandidateTiles = patched_factory
    step_s, wait_s, tile_s = sum(clock.steps), sum(clock.waits), sum(clock.tiles)
    total = step_s + wait_s
    b = cli.datamodule.hparams.batch_size
    return {"loading": loading, "cache_tiles": cache_tiles, "timed_steps": len(clock.steps), "batch": b,
            "queries_per_s": b * len(clock.steps) / total, "s_per_step": total / len(clock.steps),
            "share_waiting_for_batches": wait_s / total, "share_loading_tiles": tile_s / total,
            "share_forward_backward_rest": (step_s - tile_s) / total, "digest": digest}


def data_path(ag: Path, steps: int, repeats: int) -> dict:
    """Before/after pairs, alternated, with and without the tile cache; ratios from the same process."""
    out = {}
    for cache in (False, True):
        runs = {"step": [], "workers": []}
        for r in range(repeats):
            for loading in (("step", "workers") if r % 2 == 0 else ("workers", "step")):
                res = fit_run(ag, loading, cache, steps)
                runs[loading].append(res)
                print(f"  cache_tiles={cache} loading in {loading:7s}: {res['queries_per_s']:.2f} queries/s, "
                      f"tiles {100 * res['share_loading_tiles']:.1f} %, forward/backward/rest "
                      f"{100 * res['share_forward_backward_rest']:.1f} %, batch wait "
                      f"{100 * res['share_waiting_for_batches']:.1f} %", flush=True)
        qps = {k: sum(x["queries_per_s"] for x in v) / len(v) for k, v in runs.items()}
        out["cache_tiles" if cache else "no_cache"] = {
            "runs": runs, "queries_per_s_before": qps["step"], "queries_per_s_after": qps["workers"],
            "speedup_after_vs_before": qps["workers"] / qps["step"],
            "same_weights": all(a["digest"] == b["digest"] for a, b in zip(runs["step"], runs["workers"]))}
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--town", type=Path, help="an existing synthtown (default: generate tiny in a temp folder)")
    ap.add_argument("--steps", type=int, default=6)
    ap.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    ap.add_argument("--out", type=Path, default=ROOT / "benchmarks/results/train_speed.json")
    ap.add_argument("--fit-steps", type=int, default=30,
                    help="timed Trainer.fit steps per data-path run (after 4 untimed ones); 0 skips the data path")
    ap.add_argument("--fit-repeats", type=int, default=2, help="before/after pairs per tile-cache setting")
    ap.add_argument("--ag", type=Path, help="the AG dataset of the data-path runs (default: the demo's "
                    "data/synthtown-demo-ag when it exists, else the tiny one generated here)")
    ap.add_argument("--skip-models", action="store_true",
                    help="only the data path (the model settings' results already in --out are kept)")
    args = ap.parse_args()
    device = torch.device(args.device)
    demo = ROOT / "data/synthtown-demo-ag"
    fit_ag = args.ag or (demo if (demo / "meta.json").is_file() else None)
    ag = ensure_dataset(args.town) if not (args.skip_models and fit_ag) else fit_ag
    out = {"device": str(device), "torch": torch.__version__, "threads": torch.get_num_threads(),
           "machine": platform.machine(), "results": []}
    for name, cfg in ({} if args.skip_models else SETTINGS).items():
        r = measure(ag, name, cfg, args.steps, device)
        out["results"].append(r)
        print(f"{name:9s}: {r['train_queries_per_s']:.2f} queries/s training, ground model "
              f"{r['batch1_ms_per_query']:.0f} ms/query at batch 1 ({r['fps_batch1']:.1f} FPS), "
              f"{r['batch16_ms_per_query']:.0f} ms/query at batch 16, peak RSS {r['peak_rss_mib']:.0f} MiB")
    for r in out["results"]:
        r["train_throughput_vs_synthtown"] = r["train_queries_per_s"] / out["results"][0]["train_queries_per_s"]
    if args.fit_steps > 0 and device.type == "cpu":
        fit_ag = fit_ag or ag
        print(f"data path: {fit_ag}, {args.fit_steps} timed steps per run", flush=True)
        out["data_path"] = {"dataset": str(fit_ag), **data_path(fit_ag, args.fit_steps, args.fit_repeats)}
        for key, d in out["data_path"].items():
            if isinstance(d, dict):
                print(f"{key}: {d['queries_per_s_before']:.2f} -> {d['queries_per_s_after']:.2f} queries/s "
                      f"({d['speedup_after_vs_before']:.2f}x), same weights: {d['same_weights']}")
    if args.skip_models and args.out.is_file():  # keep the model settings of the last full run
        with contextlib.suppress(json.JSONDecodeError):
            out["results"] = json.loads(args.out.read_text()).get("results", [])
    args.out.parent.mkdir(parents=True, exist_ok=True)
    tmp = args.out.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(out, indent=2) + "\n")
    tmp.replace(args.out)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
