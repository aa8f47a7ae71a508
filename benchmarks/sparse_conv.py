"""Speed and memory of agplace.sparse against spconv's CPU build and dense conv3d, on KITTI-like scans.

Scans are ray-cast from a 64-beam spinning LiDAR (HDL-64E elevations, 2048 azimuth steps, 50 m range)
in a seeded street scene, ~125 k points each, voxelised at 0.5 m (only ~5,500 voxels a scan). The conv
sections add a *drive scan* with the density of real data: 24 such scans of one 240 m street taken every
4.5 m along a drive and accumulated, ground kept (~35 k voxels at 0.5 m); its |x| <= 20 m part carries
the dense conv3d reference that ours and spconv's outputs (1 and 2 threads) are each compared with.
Every comparison runs in this process on identical inputs and weights; times are medians of interleaved
repeats and ratios are against the baseline measured in the same run (speedup = t_baseline / t_ours,
> 1: ours faster; from medians and from minima, the latter being the least disturbed by other load on a
shared machine).
Outputs are checked against each other (max |diff|, rows differing by more than 1e-4).

Voxelisation (issue 13): ``voxelize`` against its implementation before issue 13 (kept here as
``voxelize_before_issue13``) on the same batches: raw KITTI-like scans (0.5 m voxels), synthtown-like
scans (the demo preset's LiDAR cropped to a tile; 1 m voxels) raw and pre-averaged on the 1 m grid as
the synthtown recipe feeds them, three feature sets each; the outputs must be identical bit for bit.

Peak memory is the rise of the process's peak RSS (VmHWM, reset through /proc/self/clear_refs) during one
call on CPU, after ``malloc_trim(0)`` has handed cached free memory back so earlier calls cannot hide it;
``torch.cuda.max_memory_allocated`` above the baseline on CUDA.

    .venv/bin/python benchmarks/sparse_conv.py                  # writes benchmarks/results/sparse_conv.json
    .venv/bin/python benchmarks/sparse_conv.py --quick          # fewer repeats, 2 scans, smoke test
    .venv/bin/python benchmarks/sparse_conv.py --conv-only      # conv_profile + conv3x3x3, others kept

spconv is optional (``pip install spconv``, the ``bench`` extra); without it those columns are null and
the JSON says why. CUDA figures are added when a GPU is present (spconv's CPU build has no CUDA path).
"""

from __future__ import annotations

import argparse
import gc
import json
import math
import os
import platform
import statistics
import sys
import time
from collections.abc import Callable
from pathlib import Path

import torch
import torch.nn.functional as F
from torch import nn

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from proc_memory import reset_high_water, status_kib  # benchmarks/, the script's folder

from agplace.data.transforms import grid_mean
from agplace.models import VoxelBackbone
from agplace.sparse import CoordinateManager, CoordIndex, KeyPacker, SparseConv3d, SparseTensor, voxelize
from agplace.sparse.conv_ops import TABLE_MAX_CHANNELS, _group_rows, offset_loop_conv, table_conv
from agplace.sparse.kernel_map import KernelMap
from agplace.sparse.voxelize import POSITION_SCALE

try:
    import spconv.pytorch as spconv

    SPCONV_VERSION = __import__("spconv").__version__
    SPCONV_ABSENT = None
except Exception as exc:
    spconv = None
    SPCONV_VERSION = None
    SPCONV_ABSENT = f"spconv not importable ({type(exc).__name__}: {exc}); pip install spconv"

try:
    import torch_scatter
except Exception:
    torch_scatter = None

VOXEL = 0.5
MISMATCH_TOL = 1e-4


# ----- data -----------------------------------------------------------------------------------------------
def street_scene(g: torch.Generator, half_length: float = 60.0) -> torch.Tensor:
    """A seeded street scene: float32 [B, 6] boxes (x0, y0, z0, x1, y1, z1), ground at z = -1.73:
    buildings along a street (x in [-half_length, half_length]), cars, poles, bushes and tree canopies
    (150 and 220 per 120 m)."""
    h = float(half_length)
    per = h / 60.0

    def rnd() -> float:
        return torch.rand(1, generator=g).item()

    boxes = []
    for side in (-1, 1):
        x = -h
        while x < h:
            length, depth, height = 8 + 17 * rnd(), 8 + 10 * rnd(), 4 + 14 * rnd()
            y0 = side * (12 + 20 * rnd())
            y1 = y0 + side * depth
            boxes.append([x, min(y0, y1), -1.73, x + length, max(y0, y1), -1.73 + height])
            x += length + 3 + 15 * rnd()
    for _ in range(round(150 * per)):
        kind, cx, cy = rnd(), -(h - 10) + 2 * (h - 10) * rnd(), -30 + 60 * rnd()
        sx, sy, sz = (4.5, 1.8, 1.5) if kind < 0.5 else (0.3, 0.3, 6.0) if kind < 0.8 else (2.0, 2.0, 2.5)
        if abs(cx) < 3 and abs(cy) < 2:
            continue
        boxes.append([cx - sx / 2, cy - sy / 2, -1.73, cx + sx / 2, cy + sy / 2, -1.73 + sz])
    for _ in range(round(220 * per)):
        cx, cy = -(h - 15) + 2 * (h - 15) * rnd(), (1 if rnd() < 0.5 else -1) * (9 + 25 * rnd())
        r, z0 = 1.2 + 1.5 * rnd(), 1.5 + 2 * rnd()
        boxes.append([cx - r, cy - r, z0, cx + r, cy + r, z0 + 1.5 * r])
    return torch.tensor(boxes, dtype=torch.float32)


def ray_cast(
    box: torch.Tensor,
    g: torch.Generator,
    beams: int = 64,
    azimuth_steps: int = 2048,
    max_range: float = 50.0,
    sensor_x: float = 0.0,
    tilt: tuple[float, float] = (0.0, 0.0),
) -> torch.Tensor:
    """One spinning-LiDAR scan of a :func:`street_scene` from (sensor_x, 0, 0), 1.73 m above a gently
    rolling ground, the sensor pitched and rolled by ``tilt`` (radians); float32 [N, 4] (x, y, z in the
    scene's frame, reflectance)."""
    lo, hi = box[:, :3], box[:, 3:]
    if sensor_x:
        shift = torch.tensor([sensor_x, 0.0, 0.0])
        lo, hi = lo - shift, hi - shift
    # boxes wholly beyond the range cannot give a kept hit: leaving them out changes no point
    near = (torch.maximum(lo, torch.minimum(hi, torch.zeros(3))).norm(dim=1)) < max_range
    lo, hi = lo[near], hi[near]
    elev = torch.linspace(math.radians(-24.8), math.radians(2.0), beams)
    azim = torch.linspace(0, 2 * math.pi, azimuth_steps + 1)[:-1] + 0.002 * torch.randn(
        azimuth_steps, generator=g
    )
    e, a = torch.meshgrid(elev, azim, indexing="ij")
    d = torch.stack([torch.cos(e) * torch.cos(a), torch.cos(e) * torch.sin(a), torch.sin(e)], -1).reshape(
        -1, 3
    )
    if tilt != (0.0, 0.0):
        (cp, sp), (cr, sr) = (math.cos(tilt[0]), math.sin(tilt[0])), (math.cos(tilt[1]), math.sin(tilt[1]))
        pitch = torch.tensor([[cp, 0.0, sp], [0.0, 1.0, 0.0], [-sp, 0.0, cp]])
        roll = torch.tensor([[1.0, 0.0, 0.0], [0.0, cr, -sr], [0.0, sr, cr]])
        d = d @ (pitch @ roll).T
    inv = 1.0 / torch.where(d.abs() < 1e-9, torch.full_like(d, 1e-9), d)
    t_hit = torch.full((d.shape[0],), float("inf"))
    for s in range(0, lo.shape[0], 32):  # slab test against 32 boxes at a time
        t1, t2 = lo[None, s : s + 32] * inv[:, None], hi[None, s : s + 32] * inv[:, None]
        tmin, tmax = torch.minimum(t1, t2).amax(-1), torch.maximum(t1, t2).amin(-1)
        ok = (tmax >= tmin.clamp(min=0)) & (tmax > 0)
        t_hit = torch.minimum(
            t_hit, torch.where(ok, tmin.clamp(min=0), torch.full_like(tmin, float("inf"))).amin(-1)
        )
    t_hit = torch.minimum(
        t_hit, torch.where(d[:, 2] < 0, -1.73 / d[:, 2], torch.full_like(t_hit, float("inf")))
    )
    keep = t_hit < max_range
    xyz = d[keep] * (t_hit[keep] + 0.02 * torch.randn(int(keep.sum()), generator=g))[:, None]
    if sensor_x:
        xyz[:, 0] += sensor_x
    ground = xyz[:, 2] < -1.7
    xyz[:, 2] += torch.where(ground, 0.25 * torch.sin(0.3 * xyz[:, 0]) * torch.cos(0.23 * xyz[:, 1]), 0.0)
    return torch.cat([xyz, torch.rand(xyz.shape[0], 1, generator=g)], 1)


def kitti_like_scan(
    seed: int, beams: int = 64, azimuth_steps: int = 2048, max_range: float = 50.0
) -> torch.Tensor:
    """One ray-cast scan of a seeded :func:`street_scene` from its origin, float32 [N, 4] (x, y, z,
    reflectance)."""
    g = torch.Generator().manual_seed(seed)
    return ray_cast(street_scene(g), g, beams, azimuth_steps, max_range)


DRIVE_SCANS = 24
DRIVE_STEP_M = 4.5
DRIVE_STREET_M = 240.0


def drive_scan(seed: int, scans: int = DRIVE_SCANS, step: float = DRIVE_STEP_M) -> torch.Tensor:
    """A dense scan with the density of real data: ``scans`` KITTI-like scans (64 beams, 2048
    azimuths, 50 m) of one street scene (``DRIVE_STREET_M`` long) taken every ``step`` metres along a
    straight drive down its middle, accumulated in the scene's frame with the ground kept (a local map
    as a multi-sweep or map-building pipeline accumulates it). float32 [N, 4]."""
    g = torch.Generator().manual_seed(seed + 1000)
    box = street_scene(g, DRIVE_STREET_M / 2)
    x0 = -(scans - 1) * step / 2
    return torch.cat([ray_cast(box, g, sensor_x=x0 + i * step) for i in range(scans)])


SYNTH_VOXEL = 1.0
SYNTH_SQUARE = 35.0


def synthtown_like_scan(seed: int) -> torch.Tensor:
    """A synthtown-sized scan: 64 beams, 1440 azimuths, 100 m (the demo preset's LiDAR), cropped to a
    tile's footprint (|x|, |y| <= 35 m) as configs/synthtown.yaml does. float32 [N, 4]."""
    scan = kitti_like_scan(seed + 100, beams=64, azimuth_steps=1440, max_range=100.0)
    return scan[(scan[:, 0].abs() <= SYNTH_SQUARE) & (scan[:, 1].abs() <= SYNTH_SQUARE)]


def pre_averaged(scan: torch.Tensor) -> torch.Tensor:
    """The scan as the synthtown recipe's loader workers hand it over: pre-averaged on the 1 m grid
    (agplace.data.transforms.grid_mean), one point per occupied cell. float32 [M, 4]."""
    return torch.from_numpy(grid_mean(scan.numpy(), SYNTH_VOXEL))


# ----- measurement helpers ------------------------------------------------------------------------------
def sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize()


def peak_memory_mib(fn: Callable[[], object], device: torch.device) -> float | None:
    """Peak memory rise during one call: RSS high-water mark on CPU, allocator peak on CUDA."""
    gc.collect()
    if device.type == "cuda":
        torch.cuda.synchronize()
        base = torch.cuda.memory_allocated()
        torch.cuda.reset_peak_memory_stats()
        fn()
        torch.cuda.synchronize()
        return (torch.cuda.max_memory_allocated() - base) / 2**20
    if not reset_high_water():
        return None
    base = status_kib("VmRSS")
    fn()
    peak = status_kib("VmHWM")
    return None if base is None or peak is None else max(0, peak - base) / 1024


def timed(fns: dict[str, Callable[[], object]], repeat: int, device: torch.device) -> dict[str, dict]:
    """Median and min wall time (ms) per function, repeats interleaved so load hits all alike."""
    for fn in fns.values():  # warm-up
        fn()
    times: dict[str, list[float]] = {k: [] for k in fns}
    for _ in range(repeat):
        for name, fn in fns.items():
            sync(device)
            t = time.perf_counter()
            fn()
            sync(device)
            times[name].append((time.perf_counter() - t) * 1e3)
    return {
        k: {"median_ms": statistics.median(v), "min_ms": min(v), "repeats": len(v)} for k, v in times.items()
    }


def diff_stats(a: torch.Tensor, b: torch.Tensor) -> dict:
    d = (a.double() - b.double()).abs()
    rows = d.max(dim=1).values if d.ndim == 2 else d
    return {
        "max_abs_diff": float(d.max()) if d.numel() else 0.0,
        "rows_over_1e-4": int((rows > MISMATCH_TOL).sum()),
    }


def probe(fn: Callable[[], object]) -> str | None:
    """None if one call works, else the error (spconv's CPU backward asks for a CUDA stream, for one)."""
    try:
        fn()
    except Exception as exc:
        return f"{type(exc).__name__}: {str(exc).splitlines()[0][:200]}"
    return None


def speedups(times: dict[str, dict], pairs: dict[str, tuple[str, str]]) -> dict[str, dict | None]:
    """``t_baseline / t_ours`` for median and min times (> 1: ours faster); None where one is missing."""
    out: dict[str, dict | None] = {}
    for name, (base, ours) in pairs.items():
        if base in times and ours in times:
            out[name] = {
                stat: times[base][f"{stat}_ms"] / times[ours][f"{stat}_ms"] for stat in ("median", "min")
            }
        else:
            out[name] = None
    return out


# ----- spconv side ----------------------------------------------------------------------------------------
def spconv_coords(coords: torch.Tensor, multiple: int) -> tuple[torch.Tensor, list[int], torch.Tensor]:
    """Our coords shifted to non-negative by a multiple of ``multiple`` (keeps floor division consistent)."""
    shift = torch.div(coords[:, 1:].min(0).values, multiple, rounding_mode="floor") * multiple
    c = coords.clone()
    c[:, 1:] -= shift
    shape = [int(math.ceil((int(v) + 1) / multiple) * multiple) for v in c[:, 1:].max(0).values]
    return c.int(), shape, shift


def to_spconv_weight(weight: torch.Tensor, k: int) -> torch.Tensor:
    """Ours [k^3, C_in, C_out] -> spconv 2.x [C_out, k, k, k, C_in]."""
    return weight.reshape(k, k, k, weight.shape[1], weight.shape[2]).permute(4, 0, 1, 2, 3).contiguous()


def match_rows(ours_coords: torch.Tensor, sp_indices: torch.Tensor, shift: torch.Tensor) -> torch.Tensor:
    """Permutation p with ours_coords[i] == spconv row p[i] (after undoing the shift)."""
    sp = sp_indices.long().clone()
    sp[:, 1:] += shift
    scale = (torch.cat([ours_coords, sp]).abs().max() + 1) * 2

    def key(c: torch.Tensor) -> torch.Tensor:
        return ((c[:, 0] * scale + c[:, 1]) * scale + c[:, 2]) * scale + c[:, 3]

    ko, ks = key(ours_coords), key(sp)
    order = torch.argsort(ks)
    pos = torch.searchsorted(ks[order], ko)
    return order[pos.clamp(max=len(order) - 1)]


class SpconvMinkFPN(nn.Module):
    """VoxelBackbone(top_down=False) rebuilt layer by layer with spconv, weights copied from ours."""

    def __init__(self, ours: VoxelBackbone) -> None:
        super().__init__()
        self.ours = ours
        k0 = ours.conv0.kernel_size
        self.conv0 = spconv.SubMConv3d(
            ours.in_channels, ours.level_channels[0], k0, bias=False, indice_key="s0"
        )
        self.down, self.blocks = nn.ModuleList(), nn.ModuleList()
        for i, (down, blocks) in enumerate(zip(ours.down, ours.blocks)):
            self.down.append(
                spconv.SparseConv3d(down.in_channels, down.out_channels, 2, 2, bias=False, indice_key=f"d{i}")
            )
            convs = nn.ModuleList()
            for blk in blocks:
                convs.append(
                    nn.ModuleList(
                        [
                            spconv.SubMConv3d(
                                blk.conv1.in_channels,
                                blk.conv1.out_channels,
                                3,
                                bias=False,
                                indice_key=f"s{i + 1}",
                            ),
                            spconv.SubMConv3d(
                                blk.conv2.in_channels,
                                blk.conv2.out_channels,
                                3,
                                bias=False,
                                indice_key=f"s{i + 1}",
                            ),
                        ]
                    )
                )
            self.blocks.append(convs)
        with torch.no_grad():
            self.conv0.weight.copy_(to_spconv_weight(ours.conv0.weight, k0))
            for sd, od in zip(self.down, ours.down):
                sd.weight.copy_(to_spconv_weight(od.weight, 2))
            for sb, ob in zip(self.blocks, ours.blocks):
                for (c1, c2), blk in zip(sb, ob):
                    c1.weight.copy_(to_spconv_weight(blk.conv1.weight, 3))
                    c2.weight.copy_(to_spconv_weight(blk.conv2.weight, 3))

    @staticmethod
    def _pool_mean(feats: torch.Tensor, batch: torch.Tensor, b: int) -> torch.Tensor:
        s = feats.new_zeros(b, feats.shape[1]).index_add(0, batch, feats)
        return s / torch.bincount(batch, minlength=b).clamp(min=1).to(feats.dtype)[:, None]

    def forward(self, x, batch_size: int) -> torch.Tensor:  # the same BN / ECA / GeM modules as ours
        o = self.ours

        def bn_relu(t, bn, relu=True):
            f = bn.bn(t.features)
            return t.replace_feature(o.relu(f) if relu else f)

        x = bn_relu(self.conv0(x), o.bn0)
        for down, dbn, sblocks, oblocks in zip(self.down, o.down_bn, self.blocks, o.blocks):
            x = bn_relu(down(x), dbn)
            for (c1, c2), blk in zip(sblocks, oblocks):
                h = bn_relu(c1(x), blk.norm1)
                h = bn_relu(c2(h), blk.norm2, relu=False)
                batch = h.indices[:, 0].long()
                f = h.features
                if hasattr(blk, "eca"):
                    y = self._pool_mean(f, batch, batch_size)
                    y = torch.sigmoid(blk.eca.conv(y[:, None, :])[:, 0, :])
                    f = f * y[batch]
                x = x.replace_feature(o.relu(f + x.features))
        batch = x.indices[:, 0].long()
        p = o.pool.p
        m = self._pool_mean(x.features.clamp(min=o.pool.eps).pow(p), batch, batch_size)
        present = torch.bincount(batch, minlength=batch_size)[:, None] > 0
        return torch.where(
            present, torch.where(present, m, torch.ones_like(m)).pow(1 / p), torch.zeros_like(m)
        )


# ----- sections -------------------------------------------------------------------------------------------
def voxelize_before_issue13(
    clouds: list[torch.Tensor], voxel_size: float, features: tuple[str, ...]
) -> SparseTensor:
    """agplace.sparse.voxelize as it was before issue 13, kept verbatim (less its input checks) as the
    reference the new one is timed and compared against: a loop over the clouds, then one stable sort
    per non-constant feature column and one by the packed key, then a segment mean."""
    device = clouds[0].device
    batch_size = len(clouds)
    need_cols = 4 if "reflectance" in features else 3
    pts, batch = [], []
    for i, cloud in enumerate(clouds):
        cloud = cloud[:, :need_cols].to(device)
        cloud = cloud[torch.isfinite(cloud).all(dim=1)].to(torch.float64)
        pts.append(cloud)
        batch.append(torch.full((cloud.shape[0],), i, dtype=torch.long, device=device))
    p = torch.cat(pts, dim=0)
    b = torch.cat(batch, dim=0)
    scaled = p[:, :3] / voxel_size
    vox = torch.floor(scaled)
    coords = torch.cat([b[:, None], vox.long()], dim=1)
    cols, constant = [], []
    for name in features:
        if name == "ones":
            cols.append(torch.ones_like(p[:, :1]))
        elif name == "reflectance":
            cols.append(p[:, 3:4])
        elif name == "offset":
            cols.append(scaled - vox - 0.5)
        else:  # "position"
            cols.append(p[:, :3] / POSITION_SCALE)
        constant += [name == "ones"] * cols[-1].shape[1]
    per_point = torch.cat(cols, dim=1)  # float64 [P, F]
    packer = KeyPacker(coords, batch_size, margin=2)
    keys = packer.pack(coords)
    order = torch.arange(keys.numel(), device=device)
    for c in range(per_point.shape[1] - 1, -1, -1):
        if not constant[c]:  # a constant column needs no ordering
            order = order[torch.sort(per_point[order, c], stable=True).indices]
    order = order[torch.sort(keys[order], stable=True).indices]
    keys, per_point = keys[order], per_point[order]
    unique_keys, counts = torch.unique_consecutive(keys, return_counts=True)
    if unique_keys.numel():
        feats = torch.segment_reduce(per_point, "mean", lengths=counts, axis=0)
    else:
        feats = per_point.new_zeros(0, per_point.shape[1])
    voxel_coords = packer.unpack(unique_keys)
    manager = CoordinateManager(batch_size)
    key = manager.add(voxel_coords, 1, CoordIndex.from_sorted_keys(packer, unique_keys))
    return SparseTensor(voxel_coords, feats.to(torch.float32), manager=manager, coord_key=key)


def identical(a: SparseTensor, b: SparseTensor) -> dict[str, bool]:
    """Whether two voxelisations agree: coordinates (and their order), features bit for bit (as int32
    patterns), dtypes, batch size and the coordinate index's packing and sorted keys."""
    ia, ib = a.manager.index(a.coord_key), b.manager.index(b.coord_key)
    checks = {
        "coords": a.coords.dtype == b.coords.dtype and torch.equal(a.coords, b.coords),
        "feats_bitwise": a.feats.dtype == b.feats.dtype
        and a.feats.shape == b.feats.shape
        and torch.equal(a.feats.view(torch.int32), b.feats.view(torch.int32)),
        "batch_size": a.batch_size == b.batch_size,
        "index": ia.packer.space == ib.packer.space
        and torch.equal(ia.packer.mins, ib.packer.mins)
        and torch.equal(ia.sorted_keys, ib.sorted_keys),
    }
    checks["all"] = all(checks.values())
    return checks


VOXEL_FEATURE_SETS = (("ones",), ("ones", "position"), ("ones", "reflectance", "offset", "position"))


def bench_voxelize(
    batches: dict[str, tuple[list[torch.Tensor], float]], repeat: int, device: torch.device
) -> list[dict]:
    """voxelize now vs before issue 13 on the same batch, in this process: identical output, time ratio
    (also with one thread, the figure least disturbed by other load on a shared machine)."""
    out = []
    for name, (clouds, voxel_size) in batches.items():
        clouds = [c.to(device) for c in clouds]
        for features in VOXEL_FEATURE_SETS:
            new = voxelize(clouds, voxel_size, features)
            before = voxelize_before_issue13(clouds, voxel_size, features)
            fns = {
                "before issue 13": lambda c=clouds, v=voxel_size, f=features: voxelize_before_issue13(
                    c, v, f
                ),
                "now": lambda c=clouds, v=voxel_size, f=features: voxelize(c, v, f),
            }
            times = timed(fns, repeat, device)
            threads = torch.get_num_threads()
            torch.set_num_threads(1)
            one = timed(fns, repeat, device)
            torch.set_num_threads(threads)
            times.update({f"{k}, 1 thread": v for k, v in one.items()})
            out.append(
                {
                    "batch": name,
                    "scans": len(clouds),
                    "points": int(sum(c.shape[0] for c in clouds)),
                    "voxels": len(new),
                    "voxel_size_m": voxel_size,
                    "features": list(features),
                    "device": device.type,
                    "identical_to_before": identical(new, before),
                    "times": times,
                    "ratios": speedups(
                        times,
                        {
                            "now vs before": ("before issue 13", "now"),
                            "now vs before, 1 thread": ("before issue 13, 1 thread", "now, 1 thread"),
                        },
                    ),
                }
            )
    return out


def bench_scatter(n_rows: int, pairs: int, repeat: int, device: torch.device) -> list[dict]:
    """index_add_ vs scatter_add_ vs torch_scatter for the sum, native amax vs torch_scatter max."""
    out = []
    gen = torch.Generator().manual_seed(0)
    for c in (32, 64):
        idx = torch.randint(0, n_rows, (pairs,), generator=gen).to(device)
        src = torch.randn(pairs, c, generator=gen).to(device)
        dst = torch.zeros(n_rows, c, device=device)
        expanded = idx[:, None].expand(-1, c)
        fns = {
            "sum: index_add_": lambda d=dst, i=idx, v=src: d.index_add_(0, i, v),
            "sum: scatter_add_": lambda d=dst, e=expanded, v=src: d.scatter_add_(0, e, v),
            "max: scatter_reduce_(amax)": lambda d=dst, e=expanded, v=src: d.scatter_reduce_(0, e, v, "amax"),
        }
        if torch_scatter is not None:
            fns["sum: torch_scatter.scatter"] = lambda d=dst, i=idx, v=src: torch_scatter.scatter(
                v, i, 0, out=d, reduce="sum"
            )
            fns["max: torch_scatter.scatter"] = lambda i=idx, v=src: torch_scatter.scatter(
                v, i, 0, dim_size=n_rows, reduce="max"
            )
        failed = {name: err for name, fn in fns.items() if (err := probe(fn)) is not None}
        res = timed({k: v for k, v in fns.items() if k not in failed}, repeat, device)
        out.append({"rows": n_rows, "pairs": pairs, "channels": c, "times": res, "failed": failed})
    return out


def bench_kernel_maps(batches: dict[int, SparseTensor], repeat: int, device: torch.device) -> list[dict]:
    out = []
    for b, x in batches.items():
        coords = x.coords.to(device)

        def build(limit: int, kernel: int, coords: torch.Tensor = coords, b: int = b) -> None:
            t = SparseTensor(coords, coords.new_zeros(coords.shape[0], 1).float(), batch_size=b)
            t.manager.table_limit = limit
            t.manager.kernel_map(t.coord_key, t.coord_key, kernel, 1, 1)
            t.manager.kernel_map(t.coord_key, t.manager.downsample(t.coord_key, 2), 2, 2, 1)

        fns = {
            "3x3x3 + down, direct table": lambda: build(1 << 24, 3),
            "3x3x3 + down, searchsorted": lambda: build(0, 3),
            "5x5x5 + down, direct table": lambda: build(1 << 24, 5),
        }
        res = timed(fns, repeat, device)
        out.append(
            {
                "batch": b,
                "voxels": len(x),
                "times": res,
                "note": "index (sort) + submanifold map + "
                "downsampled set + kernel-2 stride-2 map, from raw coordinates",
            }
        )
    return out


def bench_algorithms(x: SparseTensor, repeat: int, device: torch.device) -> list[dict]:
    """The two conv kernels on the same map: offset loop vs neighbour table (why TABLE_MAX_CHANNELS)."""
    out = []
    x = x.to(device)
    gen = torch.Generator().manual_seed(1)
    for k, c_in, c_out in ((5, 1, 64), (3, 4, 32), (3, 8, 32), (3, 32, 32), (3, 64, 64)):
        kmap = x.manager.kernel_map(x.coord_key, x.coord_key, k, 1, 1)
        kmap.out_table()
        f = torch.randn(len(x), c_in, generator=gen).to(device)
        w = (torch.randn(k**3, c_in, c_out, generator=gen) * 0.1).to(device)
        res = timed(
            {
                "offset loop": lambda f=f, w=w, m=kmap: offset_loop_conv(f, w, m),
                "table": lambda f=f, w=w, m=kmap: table_conv(f, w, m),
            },
            repeat,
            device,
        )
        out.append(
            {
                "kernel": k,
                "c_in": c_in,
                "c_out": c_out,
                "fill": kmap.num_pairs / max(1, len(x) * k**3),
                "times": res,
                "chosen": "table" if c_in <= TABLE_MAX_CHANNELS else "offset loop",
            }
        )
    return out


def bench_conv(
    x: SparseTensor, c: int, repeat: int, device: torch.device, dense: bool, data: str = ""
) -> dict:
    """3x3x3 submanifold conv c->c: ours vs spconv (2 threads and 1 thread) vs dense conv3d; with
    ``dense`` every output (ours, spconv at both thread counts) is also compared with conv3d's."""
    gen = torch.Generator().manual_seed(c)
    b = x.batch_size
    coords = x.coords.to(device)
    feats = torch.randn(len(x), c, generator=gen).to(device)
    conv = SparseConv3d(c, c, 3).to(device)
    xt = SparseTensor(coords, feats, batch_size=b)
    with torch.no_grad():
        ref_ours = conv(xt).feats
    result: dict = {"data": data, "batch": b, "voxels": len(x), "channels": c, "device": device.type}
    fns: dict[str, Callable[[], object]] = {}

    def ours_cold():
        with torch.no_grad():
            return conv(SparseTensor(coords, feats, batch_size=b)).feats

    def ours_warm():
        with torch.no_grad():
            return conv(xt).feats

    fg = feats.clone().requires_grad_(True)
    xg = SparseTensor(coords, fg, batch_size=b)

    def ours_train():
        fg.grad, conv.weight.grad = None, None
        y = conv(xg.replace_feats(fg)).feats
        y.sum().backward()

    fns.update(
        {
            "ours forward (maps cached)": ours_warm,
            "ours forward (maps built)": ours_cold,
            "ours forward+backward (maps cached)": ours_train,
        }
    )

    sp = None
    if spconv is not None and device.type == "cpu":
        c_sp, shape, shift = spconv_coords(x.coords, 2)
        sp = spconv.SubMConv3d(c, c, 3, bias=False, indice_key="bench")
        with torch.no_grad():
            sp.weight.copy_(to_spconv_weight(conv.weight.detach(), 3))
        st0 = spconv.SparseConvTensor(feats, c_sp, shape, b)
        with torch.no_grad():
            warm_src = sp(st0)  # carries the indice pairs under "bench"

        def sp_cold():
            with torch.no_grad():
                return sp(spconv.SparseConvTensor(feats, c_sp, shape, b)).features

        def sp_warm():
            with torch.no_grad():
                return sp(warm_src.replace_feature(feats)).features

        fsp = feats.clone().requires_grad_(True)

        def sp_train():
            fsp.grad, sp.weight.grad = None, None
            y = sp(warm_src.replace_feature(fsp)).features
            y.sum().backward()

        fns.update({"spconv forward (pairs cached)": sp_warm, "spconv forward (pairs built)": sp_cold})
        sp_backward_error = probe(sp_train)
        if sp_backward_error is None:
            fns["spconv forward+backward (pairs cached)"] = sp_train
        else:
            result["spconv_backward"] = f"failed on this machine: {sp_backward_error}"

    times = timed(fns, repeat, device)
    threads = torch.get_num_threads()
    # spconv's multi-threaded CPU path is checked even in a 1-thread run (one untimed call)
    mt = threads if threads > 1 else max(2, os.cpu_count() or 2)
    if sp is not None:
        perm = match_rows(x.coords, st0.indices, shift)
        torch.set_num_threads(mt)
        with torch.no_grad():
            out_mt = sp(spconv.SparseConvTensor(feats, c_sp, shape, b)).features[perm]
        torch.set_num_threads(1)
        if threads > 1:
            one = timed(
                {
                    "ours forward (maps cached), 1 thread": ours_warm,
                    "spconv forward (pairs cached), 1 thread": sp_warm,
                    "ours forward (maps built), 1 thread": ours_cold,
                    "spconv forward (pairs built), 1 thread": sp_cold,
                },
                repeat,
                device,
            )
            times.update(one)
        with torch.no_grad():
            out_1t = sp(spconv.SparseConvTensor(feats, c_sp, shape, b)).features[perm]
        torch.set_num_threads(threads)
        result["agreement"] = {
            f"spconv {mt} threads vs ours": diff_stats(out_mt, ref_ours),
            "spconv 1 thread vs ours": diff_stats(out_1t, ref_ours),
        }
    mem = {
        "ours forward (maps built)": peak_memory_mib(ours_cold, device),
        "ours forward (maps cached)": peak_memory_mib(ours_warm, device),
        "ours forward+backward (maps cached)": peak_memory_mib(ours_train, device),
    }
    if sp is not None:
        mem["spconv forward (pairs built)"] = peak_memory_mib(sp_cold, device)
        mem["spconv forward (pairs cached)"] = peak_memory_mib(sp_warm, device)
        if "spconv forward+backward (pairs cached)" in fns:
            mem["spconv forward+backward (pairs cached)"] = peak_memory_mib(sp_train, device)
    if dense:
        origin = x.coords[:, 1:].min(0).values - 1
        size = [int(v) + 2 for v in (x.coords[:, 1:] - origin).max(0).values]
        grid_bytes = b * c * size[0] * size[1] * size[2] * 4
        result["dense_grid"] = {"shape": [b, c, *size], "MiB": grid_bytes / 2**20}
        local = (x.coords[:, 1:] - origin).to(device)
        bi = coords[:, 0]
        dense_in = torch.zeros(b, size[0], size[1], size[2], c, device=device)
        dense_in[bi, local[:, 0], local[:, 1], local[:, 2]] = feats
        dense_in = dense_in.permute(0, 4, 1, 2, 3).contiguous()
        w = conv.dense_weight().detach().contiguous()

        def dense_fwd():
            with torch.no_grad():
                return F.conv3d(dense_in, w, padding=1)

        dg = dense_in.clone().requires_grad_(True)
        wg = w.clone().requires_grad_(True)

        def dense_train():
            dg.grad, wg.grad = None, None
            F.conv3d(dg, wg, padding=1).sum().backward()

        dense_times = timed(
            {"dense conv3d forward": dense_fwd, "dense conv3d forward+backward": dense_train},
            max(2, repeat // 3),
            device,
        )
        times.update(dense_times)
        out_dense = dense_fwd()[bi, :, local[:, 0], local[:, 1], local[:, 2]]
        agree = result.setdefault("agreement", {})
        agree["ours vs dense conv3d"] = diff_stats(ref_ours, out_dense)
        if sp is not None:
            agree[f"spconv {mt} threads vs dense conv3d"] = diff_stats(out_mt, out_dense)
            agree["spconv 1 thread vs dense conv3d"] = diff_stats(out_1t, out_dense)
        mem["dense forward"] = peak_memory_mib(dense_fwd, device)
        mem["dense forward+backward"] = peak_memory_mib(dense_train, device)
        del dense_in, dg
    result["times"] = times
    result["per_voxel_us"] = {
        k: v["median_ms"] * 1e3 / max(1, len(x)) for k, v in times.items() if "forward+backward" in k
    }
    result["peak_memory_MiB"] = mem
    result["ratios"] = speedups(
        times,
        {
            "forward vs spconv (cached)": ("spconv forward (pairs cached)", "ours forward (maps cached)"),
            "forward vs spconv (built)": ("spconv forward (pairs built)", "ours forward (maps built)"),
            "forward+backward vs spconv": (
                "spconv forward+backward (pairs cached)",
                "ours forward+backward (maps cached)",
            ),
            "forward vs spconv, 1 thread (cached)": (
                "spconv forward (pairs cached), 1 thread",
                "ours forward (maps cached), 1 thread",
            ),
            "forward vs spconv, 1 thread (built)": (
                "spconv forward (pairs built), 1 thread",
                "ours forward (maps built), 1 thread",
            ),
            "forward vs dense": ("dense conv3d forward", "ours forward (maps cached)"),
            "forward+backward vs dense": (
                "dense conv3d forward+backward",
                "ours forward+backward (maps cached)",
            ),
        },
    )
    return result


def bench_profile(x: SparseTensor, repeat: int, device: torch.device) -> dict:
    """Where a 3x3x3 submanifold forward's time goes (the offset loop, maps cached): kernel-map build,
    the gathers, the per-offset GEMMs, the centre GEMM and the index_add_ scatters timed apart on the
    same map and buffers, at this thread count and at one thread; the GEMMs' share is the floor of any
    exact gather/GEMM/scatter algorithm (spconv's included), their GFLOP/s says how close to the
    CPU's peak they run."""
    x = x.to(device)
    coords = x.coords

    def build() -> KernelMap:
        t = SparseTensor(coords, coords.new_zeros(coords.shape[0], 1).float(), batch_size=x.batch_size)
        return t.manager.kernel_map(t.coord_key, t.coord_key, 3, 1, 1)

    kmap = build()
    result: dict = {"voxels": len(x), "pairs": kmap.num_pairs, "fill": kmap.num_pairs / (27 * len(x))}
    gen = torch.Generator().manual_seed(3)
    threads = torch.get_num_threads()
    for c in (32, 64):
        f = torch.randn(len(x), c, generator=gen).to(device)
        w = (torch.randn(27, c, c, generator=gen) * 0.1).to(device)
        groups = kmap.groups(_group_rows(c, c))
        rows = max(g.in_rows.numel() for g in groups)
        gbuf, pbuf, out = f.new_empty(rows, c), f.new_empty(rows, c), f.new_zeros(len(x), c)

        def gathers() -> None:
            for g in groups:
                torch.index_select(f, 0, g.in_rows, out=gbuf[: g.in_rows.numel()])

        def gemms() -> None:
            for g in groups:
                b = g.bounds
                for j, k in enumerate(g.offsets):
                    torch.mm(gbuf[b[j] : b[j + 1]], w[k], out=pbuf[b[j] : b[j + 1]])

        def scatters() -> None:
            for g in groups:
                out.index_add_(0, g.out_rows, pbuf[: g.in_rows.numel()])

        fns = {
            "kernel map build": build,
            "gathers (index_select)": gathers,
            "offset GEMMs": gemms,
            "centre GEMM": lambda: torch.mm(f, w[kmap.identity]),
            "scatters (index_add_)": scatters,
            "whole forward": lambda: offset_loop_conv(f, w, kmap),
        }
        entry = {"threads": threads, "times": timed(fns, repeat, device)}
        if threads > 1:
            torch.set_num_threads(1)
            entry["times, 1 thread"] = timed(fns, repeat, device)
            torch.set_num_threads(threads)
        flops = 2 * kmap.num_pairs * c * c
        for key in [k for k in ("times", "times, 1 thread") if k in entry]:
            t = entry[key]
            gemm_ms = t["offset GEMMs"]["min_ms"] + t["centre GEMM"]["min_ms"]
            entry[f"GEMM GFLOP/s ({key}, minima)"] = flops / gemm_ms / 1e6
            entry[f"GEMM share of the whole forward ({key}, minima)"] = gemm_ms / t["whole forward"]["min_ms"]
        result[f"{c}->{c}"] = entry
    return result


def bench_backbone(clouds: list[torch.Tensor], repeat: int, device: torch.device) -> dict:
    torch.manual_seed(0)
    net = VoxelBackbone().to(device)
    x = voxelize(clouds, VOXEL, device=device)
    b = x.batch_size
    result: dict = {
        "batch": b,
        "voxels": len(x),
        "device": device.type,
        "config": "planes (64, 128, 256), layers (1, 1, 1), conv0 kernel 5, ECA blocks, no top-down",
    }
    with torch.no_grad():
        net.eval()
        out = net(x)
        result["level_voxels"] = [len(lv) for lv in out.levels]

    def ours_eval():
        net.eval()
        with torch.no_grad():
            return net(SparseTensor(x.coords, x.feats, batch_size=b)).global_desc

    def ours_train():
        net.train()
        net.zero_grad(set_to_none=True)
        net(SparseTensor(x.coords, x.feats, batch_size=b)).global_desc.sum().backward()

    def voxelize_only():
        return voxelize(clouds, VOXEL, device=device)

    fns = {
        "voxelize (8 scans)" if b == 8 else f"voxelize ({b} scans)": voxelize_only,
        "ours forward, eval": ours_eval,
        "ours forward+backward, train": ours_train,
    }
    sp_net = None
    if spconv is not None and device.type == "cpu":
        sp_net = SpconvMinkFPN(net)
        c_sp, shape, _ = spconv_coords(x.coords, 8)

        def sp_eval():
            net.eval()
            with torch.no_grad():
                return sp_net(spconv.SparseConvTensor(x.feats, c_sp, shape, b), b)

        def sp_train():
            net.train()
            sp_net.zero_grad(set_to_none=True)
            sp_net(spconv.SparseConvTensor(x.feats, c_sp, shape, b), b).sum().backward()

        fns["spconv forward, eval"] = sp_eval
        sp_backward_error = probe(sp_train)
        if sp_backward_error is None:
            fns["spconv forward+backward, train"] = sp_train
        else:
            result["spconv_backward"] = f"failed on this machine: {sp_backward_error}"
    times = timed(fns, repeat, device)
    mem = {
        "ours forward, eval": peak_memory_mib(ours_eval, device),
        "ours forward+backward, train": peak_memory_mib(ours_train, device),
    }
    if sp_net is not None:
        threads = torch.get_num_threads()
        desc_ours = ours_eval()  # after the training-mode runs: both sides see the same BN statistics
        desc_mt = sp_eval()
        torch.set_num_threads(1)
        times.update(
            timed(
                {"ours forward, eval, 1 thread": ours_eval, "spconv forward, eval, 1 thread": sp_eval},
                max(2, repeat // 2),
                device,
            )
        )
        desc_1t = sp_eval()
        torch.set_num_threads(threads)
        result["agreement"] = {
            f"spconv {threads} threads vs ours (descriptor)": diff_stats(desc_mt, desc_ours),
            "spconv 1 thread vs ours (descriptor)": diff_stats(desc_1t, desc_ours),
        }
        mem["spconv forward, eval"] = peak_memory_mib(sp_eval, device)
        if "spconv forward+backward, train" in fns:
            mem["spconv forward+backward, train"] = peak_memory_mib(sp_train, device)
    result["times"] = times
    result["peak_memory_MiB"] = mem
    result["ratios"] = speedups(
        times,
        {
            "forward vs spconv": ("spconv forward, eval", "ours forward, eval"),
            "forward+backward vs spconv": ("spconv forward+backward, train", "ours forward+backward, train"),
            "forward vs spconv, 1 thread": ("spconv forward, eval, 1 thread", "ours forward, eval, 1 thread"),
        },
    )
    result["dense"] = (
        "not run: a dense pyramid of 8 scans is ~0.9 GB per 64-channel map at stride 1 and its BN / ECA "
        "statistics would include empty cells, so it is not the same network"
    )
    return result


def environment() -> dict:
    cpu = platform.processor()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return {
        "python": platform.python_version(),
        "torch": torch.__version__,
        "threads": torch.get_num_threads(),
        "cpu": cpu,
        "cpu_count": os.cpu_count(),
        "spconv": SPCONV_VERSION,
        "spconv_absent": SPCONV_ABSENT,
        "torch_scatter": getattr(torch_scatter, "__version__", None),
        "cuda": torch.cuda.get_device_name(0) if torch.cuda.is_available() else None,
        "load_average_start": os.getloadavg(),
    }


SECTIONS = (
    "voxelize",
    "scatter_ops",
    "kernel_maps",
    "conv_algorithms",
    "conv_profile",
    "conv3x3x3",
    "backbone",
)
DENSE_CROP_M = 20.0  # the dense conv3d reference of a drive scan runs on its |x| <= 20 m part


def crop(x: SparseTensor, half_x_m: float) -> SparseTensor:
    """The voxels of a batch with |x| <= half_x_m (0.5 m voxels), as a new tensor."""
    keep = (x.coords[:, 1].float() * VOXEL).abs() <= half_x_m
    return SparseTensor(x.coords[keep], x.feats[keep], batch_size=x.batch_size)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--scans", type=int, default=8, help="scans in the batch")
    parser.add_argument("--repeat", type=int, default=7, help="timed repeats per measurement")
    parser.add_argument("--quick", action="store_true", help="2 scans, 3 repeats, short drive (smoke test)")
    parser.add_argument(
        "--sections",
        nargs="+",
        choices=SECTIONS,
        default=list(SECTIONS),
        help="sections to run; the others are kept from the existing JSON",
    )
    parser.add_argument(
        "--threads", type=int, default=0, help="torch threads (0: torch's default, the CPU's cores)"
    )
    parser.add_argument(
        "--conv-only", action="store_true", help="only the conv_profile and conv3x3x3 sections"
    )
    parser.add_argument(
        "--out", type=Path, default=Path(__file__).resolve().parent / "results" / "sparse_conv.json"
    )
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    if args.conv_only:
        args.sections = ["conv_profile", "conv3x3x3"]
    drive_scans = DRIVE_SCANS
    if args.quick:
        args.scans, args.repeat, drive_scans = 2, 3, 4
    report: dict = {}
    if set(args.sections) != set(SECTIONS) and args.out.exists():
        report = json.loads(args.out.read_text())  # keep the sections not run now
    env = environment()
    env["sections"] = list(args.sections)
    report["environment"] = env
    report.setdefault("environment_by_section", {}).update(dict.fromkeys(args.sections, env))
    report["voxel_size_m"] = VOXEL
    t0 = time.perf_counter()
    clouds = [kitti_like_scan(seed) for seed in range(args.scans)]
    batches = {1: voxelize(clouds[:1], VOXEL), args.scans: voxelize(clouds, VOXEL)}
    report["data"] = {
        "points_per_scan": [int(c.shape[0]) for c in clouds],
        "voxels_per_scan": [len(voxelize([c], VOXEL)) for c in clouds],
        "generator": "64-beam ray cast (HDL-64E elevations -24.8..+2 deg, 2048 azimuths), 50 m range, "
        "seeded street scene",
    }
    synth = [synthtown_like_scan(seed) for seed in range(args.scans)]
    averaged = [pre_averaged(c) for c in synth]
    report["data"]["synthtown_like_points_per_scan"] = [int(c.shape[0]) for c in synth]
    report["data"]["synthtown_like_pre_averaged_points_per_scan"] = [int(c.shape[0]) for c in averaged]
    drive = None
    if {"conv3x3x3", "conv_profile"} & set(args.sections):
        t_drive = time.perf_counter()
        drive_cloud = drive_scan(0, drive_scans)
        drive = voxelize([drive_cloud], VOXEL)
        report["data"]["drive"] = {
            "generator": f"{drive_scans} KITTI-like scans (as above) of one seeded {DRIVE_STREET_M:.0f} m "
            f"street scene, taken every {DRIVE_STEP_M} m along a straight drive down its middle and "
            "accumulated in the scene's frame, ground kept (a local map of a short drive): the density "
            "of real data at 0.5 m, where a single scan of this generator has only ~5,500 voxels",
            "points": int(drive_cloud.shape[0]),
            "voxels": len(drive),
            "dense_reference_crop": f"|x| <= {DENSE_CROP_M} m of the drive scan",
            "generate_s": time.perf_counter() - t_drive,
        }
        del drive_cloud
        print(f"[data] drive scan: {report['data']['drive']['points']} points, {len(drive)} voxels")
    print(
        f"[data] {args.scans} scans, {report['data']['points_per_scan'][0]} points and "
        f"{report['data']['voxels_per_scan'][0]} voxels in scan 0, "
        f"{len(batches[args.scans])} voxels in the batch"
    )
    voxel_batches = {
        f"KITTI-like, {args.scans} raw scans": (clouds, VOXEL),
        f"synthtown-like, {args.scans} raw scans cropped to the tile": (synth, SYNTH_VOXEL),
        f"synthtown-like, {args.scans} scans cropped to the tile, pre-averaged on 1 m": (
            averaged,
            SYNTH_VOXEL,
        ),
    }
    devices = [torch.device("cpu")] + ([torch.device("cuda")] if torch.cuda.is_available() else [])
    synth_batch = voxelize(averaged, SYNTH_VOXEL)
    for device in devices:
        sect: dict = report.get(device.type, {})
        big = batches[args.scans]
        if "voxelize" in args.sections:
            sect["voxelize"] = bench_voxelize(voxel_batches, args.repeat, device)
            for r in sect["voxelize"]:
                t = r["times"]
                print(
                    f"[{device.type}] voxelize {r['batch']}, {'+'.join(r['features'])}: before "
                    f"{t['before issue 13']['median_ms']:.0f} ms, now {t['now']['median_ms']:.0f} ms "
                    f"(1 thread {t['before issue 13, 1 thread']['median_ms']:.0f} / "
                    f"{t['now, 1 thread']['median_ms']:.0f} ms), identical {r['identical_to_before']['all']}"
                )
        if "scatter_ops" in args.sections:
            pairs = big.manager.kernel_map(big.coord_key, big.coord_key, 3, 1, 1).in_rows[4].numel()
            sect["scatter_ops"] = bench_scatter(len(big), pairs, args.repeat, device)
            print(f"[{device.type}] scatter ops done")
        if "kernel_maps" in args.sections:
            sect["kernel_maps"] = bench_kernel_maps(batches, args.repeat, device)
            print(f"[{device.type}] kernel maps done")
        if "conv_algorithms" in args.sections:
            sect["conv_algorithms"] = bench_algorithms(big, args.repeat, device)
            print(f"[{device.type}] conv algorithms done")
        if "conv_profile" in args.sections:
            assert drive is not None
            sect["conv_profile"] = bench_profile(drive, args.repeat, device)
            print(f"[{device.type}] profile: {json.dumps(sect['conv_profile'])[:1500]}", flush=True)
        if "conv3x3x3" in args.sections:
            assert drive is not None
            cases = [
                (f"drive scan ({report['data']['drive']['voxels']} voxels)", drive, False),
                (f"drive scan, |x| <= {DENSE_CROP_M:.0f} m (dense ref.)", crop(drive, DENSE_CROP_M), True),
                ("KITTI-like, 1 scan", batches[1], True),
                (f"KITTI-like, {args.scans} scans", big, False),
                (f"synthtown-like, {args.scans} scans pre-averaged, 1 m voxels", synth_batch, False),
            ]
            sect["conv3x3x3"] = []
            for name, x, dense in cases:
                for c in (32, 64):
                    r = bench_conv(x, c, args.repeat, device, dense=dense, data=name)
                    sect["conv3x3x3"].append(r)
                    print(
                        f"[{device.type}] conv {c}->{c} {name}: "
                        + ", ".join(f"{k} {v['median_ms']:.1f} ms" for k, v in r["times"].items())
                        + " | "
                        + ", ".join(
                            f"{k} {v['median']:.2f}/{v['min']:.2f}" for k, v in r["ratios"].items() if v
                        )
                        + " | "
                        + ", ".join(
                            f"{k} {v['max_abs_diff']:.2g}" for k, v in r.get("agreement", {}).items()
                        ),
                        flush=True,
                    )
        if "backbone" in args.sections:
            sect["backbone"] = bench_backbone(clouds, max(3, args.repeat // 2), device)
            print(
                f"[{device.type}] backbone: "
                + ", ".join(f"{k} {v['median_ms']:.0f} ms" for k, v in sect["backbone"]["times"].items())
            )
        report[device.type] = sect
    report["environment"]["load_average_end"] = os.getloadavg()
    report["environment"]["wall_s"] = time.perf_counter() - t0
    args.out.parent.mkdir(parents=True, exist_ok=True)
    tmp = args.out.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(report, indent=2))
    tmp.replace(args.out)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
