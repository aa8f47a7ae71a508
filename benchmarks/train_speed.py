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
"""

from __future__ import annotations

import argparse
import json
import platform
import resource
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import torch  # noqa: E402

from agplace.data import AGDataModule  # noqa: E402
from agplace.data.datasets import TrainPairDataset, collate  # noqa: E402
from agplace.contract import LossBatch  # noqa: E402
from agplace.losses import AGPlaceLoss, MVMMLoss, TripletLoss  # noqa: E402
from agplace.models import AerialEncoder, AerialModel, build_ground_model  # noqa: E402
from agplace.sparse import voxelize  # noqa: E402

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
    images = batch["image"].to(device)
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


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--town", type=Path, help="an existing synthtown (default: generate tiny in a temp folder)")
    ap.add_argument("--steps", type=int, default=6)
    ap.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    ap.add_argument("--out", type=Path, default=ROOT / "benchmarks/results/train_speed.json")
    args = ap.parse_args()
    device = torch.device(args.device)
    ag = ensure_dataset(args.town)
    out = {"device": str(device), "torch": torch.__version__, "threads": torch.get_num_threads(),
           "machine": platform.machine(), "results": []}
    for name, cfg in SETTINGS.items():
        r = measure(ag, name, cfg, args.steps, device)
        out["results"].append(r)
        print(f"{name:9s}: {r['train_queries_per_s']:.2f} queries/s training, ground model "
              f"{r['batch1_ms_per_query']:.0f} ms/query at batch 1 ({r['fps_batch1']:.1f} FPS), "
              f"{r['batch16_ms_per_query']:.0f} ms/query at batch 16, peak RSS {r['peak_rss_mib']:.0f} MiB")
    base = out["results"][0]
    for r in out["results"]:
        r["train_throughput_vs_synthtown"] = r["train_queries_per_s"] / base["train_queries_per_s"]
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(out, indent=2) + "\n")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
