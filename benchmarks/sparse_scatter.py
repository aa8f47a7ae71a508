"""Native PyTorch reductions against torch-scatter's, replayed at the sizes of real demo training steps.

Why: torch-scatter is a compiled extension (minutes to build, no wheels) while agplace.sparse calls
PyTorch's own ``index_add_`` / ``scatter_reduce_`` / ``segment_reduce``; this measures whether it would
earn its build anywhere the package reduces.

Sizes are not guessed. A few training steps of configs/synthtown.yaml run on the demo dataset
(``--ag-root``, written by ``make demo``) with its model, on the CPU, one loader process; in some of them a
dispatch-mode recorder keeps every reduction call: its call site in agplace, its index tensor, its shapes
and its time inside the step (the other steps, in turn at each ``--threads``, give the step's time). The
raw clouds of the last batch (before the loader's 1 m pre-averaging) are voxelised once more under the
recorder for the voxelisation of configs that do not pre-average. The families below replay those calls with random values, per step:

  conv_forward    sparse conv forward: ``index_add_`` of each offset group's products into the output rows
  conv_backward   its input gradient: the same loop on the transposed map
  pool_sum        per-item sums of global_avg_pool (ECA blocks, fusion manifold) and gem_pool
  broadcast       per-item broadcasts (``index_select`` of [B, C]; the backward is an ``index_add``)
  max_pool        global_max_pool (not in the demo model) on the final level's batch index
  grid_pool       grid_avg_pool's cell sums (configs/model/ground_agplace_grid.yaml, 2 x 2) on that level
  voxel_bounds    voxelize's per-item box (``segment_reduce`` min and max, float64), pre-averaged clouds
  voxel_bounds_raw, voxel_means_raw   the same, and the per-voxel means, on the raw clouds
  packer_mins     KeyPacker's per-item minimum corner (``scatter_reduce_`` amin, int64)
  grid_mean       the loader's 1 m pre-averaging (numpy ``bincount`` column sums, float64), per batch

Each family's methods run on identical inputs, repeats interleaved, at each ``--threads``; ratios are
``t_native / t_method`` from medians and from minima (> 1: the method is faster; minima are the least
disturbed by other load on a shared machine). segment_coo / segment_csr need the rows sorted by output
index: whether the captured indices are sorted is reported per family, and where they are not the stable
argsort and the permuting gather are timed as part of the method. Autograd families
are timed forward (graph built) and forward + backward. Determinism: each method runs three times per
thread count, outputs and gradients compared bit for bit within and across thread counts; agreement with
the native op is the max |diff|. Share: the native per-step minimum over the whole's minimum (the
training step; for the raw-cloud families the raw voxelize call, for grid_mean the batch's grid_mean).

    .venv/bin/python benchmarks/sparse_scatter.py       # -> results/sparse_scatter.json and .md
    .venv/bin/python benchmarks/sparse_scatter.py --save-inputs /tmp/in.pt   # keep the captured calls
    .venv/bin/python benchmarks/sparse_scatter.py --load-inputs /tmp/in.pt --device cuda   # replay only

torch-scatter is optional (``pip install -e '.[scatter]'`` or ``make scatter``); without it its methods
are left out and the JSON says "not installed". ``--device cuda`` without a GPU records that it was
skipped and exits 0.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import platform
import statistics
import sys
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pytorch_lightning as pl
import torch
from torch import Tensor
from torch.utils._python_dispatch import TorchDispatchMode

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
from sparse_conv import timed  # benchmarks/, the script's folder: the same timing as sparse_conv.py

try:
    import torch_scatter

    SCATTER = getattr(torch_scatter, "__version__", "unknown")
except Exception as exc:
    torch_scatter = None
    SCATTER = f"not installed ({type(exc).__name__})"

aten = torch.ops.aten
RECORDED = {
    aten.index_add.default: "index_add",
    aten.index_add_.default: "index_add",
    aten.index_select.default: "index_select",
    aten.scatter_reduce.two: "scatter_reduce",
    aten.scatter_reduce_.two: "scatter_reduce",
    aten.segment_reduce.default: "segment_reduce",
}


# ----- capture --------------------------------------------------------------------------------------------
def call_site() -> str:
    """The two innermost agplace frames of the current Python stack ("" inside autograd's engine)."""
    frame, chain = sys._getframe(2), []
    while frame is not None and len(chain) < 2:
        name = frame.f_code.co_filename
        if "/agplace/" in name:
            chain.append(f"{name.rsplit('/agplace/', 1)[1]}:{frame.f_code.co_name}")
        frame = frame.f_back
    return " <- ".join(chain)


class Recorder(TorchDispatchMode):
    """Keeps the reductions' index tensors, shapes, call sites and wall times; every op is passed on."""

    def __init__(self) -> None:
        super().__init__()
        self.calls: list[dict] = []

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        kwargs = kwargs or {}
        t0 = time.perf_counter()
        out = func(*args, **kwargs)
        ms = (time.perf_counter() - t0) * 1e3
        kind = RECORDED.get(func)
        if kind == "index_select" and "_per_item" not in call_site():
            kind = None  # gathers are everywhere; only the per-item broadcast is a reduction's mirror
        if kind is not None:
            self.calls.append({"op": kind, "site": call_site(), "ms": ms, **_describe(kind, args, kwargs)})
        return out


def _describe(kind: str, args: tuple, kwargs: dict) -> dict:
    if kind == "index_add":  # (self [R, C], dim, index [M], source [M, C])
        return {"dst": tuple(args[0].shape), "index": args[2].clone(), "src": tuple(args[3].shape)}
    if kind == "index_select":  # (self [B, C], dim, index [N])
        return {"dst": tuple(args[0].shape), "index": args[2].clone(), "src": (args[2].numel(), args[0].shape[1])}
    if kind == "scatter_reduce":  # (self [R, C], dim, index [M, C] (expanded), src [M, C], reduce)
        return {"dst": tuple(args[0].shape), "index": args[2][:, 0].clone(), "src": tuple(args[3].shape),
                "dtype": str(args[3].dtype), "reduce": args[4]}
    return {"src": tuple(args[0].shape), "dtype": str(args[0].dtype), "reduce": args[1],  # segment_reduce
            "lengths": kwargs["lengths"].clone()}


class StepRecorder(pl.Callback):
    """From step ``skip`` on, in turn: a step timed at each of ``threads`` torch threads, then one whose
    reductions are recorded (at the threads the process started with)."""

    def __init__(self, skip: int, threads: list[int]) -> None:
        self.skip, self.threads, self.default = skip, threads, torch.get_num_threads()
        self.step_s: dict[int, list[float]] = {t: [] for t in threads}
        self.recorded: list[list[dict]] = []
        self._mode: Recorder | None = None
        self._t0 = 0.0

    def _turn(self, batch_idx: int) -> int | None:
        """The thread count this step is timed at, None for a recorded step (or a warm-up one)."""
        j, cycle = batch_idx - self.skip, len(self.threads) + 1
        if j < 0 or j % cycle == len(self.threads):
            return None
        return self.threads[j % cycle]

    def on_train_batch_start(self, trainer, pl_module, batch, batch_idx) -> None:
        threads = self._turn(batch_idx)
        torch.set_num_threads(threads or self.default)
        if threads is None and batch_idx >= self.skip:
            self._mode = Recorder()
            self._mode.__enter__()
        self._t0 = time.perf_counter()

    def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx) -> None:
        dt = time.perf_counter() - self._t0
        if self._mode is not None:
            self._mode.__exit__(None, None, None)
            self.recorded.append(self._mode.calls)
            self._mode = None
        elif (threads := self._turn(batch_idx)) is not None:
            self.step_s[threads].append(dt)
        torch.set_num_threads(self.default)


def capture(ag_root: Path, steps: int, threads: list[int]) -> dict:
    """Training steps of configs/synthtown.yaml on ``ag_root`` (CPU, no loader workers): the recorded
    reductions of the last recorded step, the other steps' wall times at each of ``threads``, the raw
    clouds of the last batch, and the final level's grid-pooling index."""
    import agplace.module as module_mod
    import agplace.sparse.nn as sparse_nn
    import train as train_script
    from agplace.data import transforms
    from agplace.sparse import voxelize

    rec = StepRecorder(skip=2, threads=threads)
    raw: list[np.ndarray] = []
    grid_index: list[Tensor] = []
    grid_mean, gem_pool = transforms.grid_mean, sparse_nn.gem_pool

    def keep_raw(pts: np.ndarray, cell: float) -> np.ndarray:
        raw.append(np.array(pts, copy=True))
        del raw[:-64]
        return grid_mean(pts, cell)

    def keep_grid_index(x, p, eps=1e-6):
        # the 2 x 2 cells of configs/model/ground_agplace_grid.yaml (half width 12.54 m, 1 m voxels)
        grid_index[:] = [x.batch_index * 4 + sparse_nn.grid_cells(x, 2, 12.54)]
        return gem_pool(x, p, eps)

    transforms.grid_mean, sparse_nn.gem_pool = keep_raw, keep_grid_index
    argv, sys.argv = sys.argv, sys.argv[:1]  # the CLI reads its args below, not this script's
    try:
        cli = train_script.AGPlaceCLI(
            module_mod.AGPlaceModule, train_script.AGDataModule, seed_everything_default=0, run=False,
            save_config_callback=None,
            args=["--config", str(ROOT / "configs/synthtown.yaml"), "--data.root", str(ag_root),
                  "--data.num_workers", "0", "--trainer.accelerator", "cpu", "--trainer.max_steps", str(steps),
                  "--trainer.limit_val_batches", "0", "--trainer.logger", "false",
                  "--trainer.enable_checkpointing", "false", "--trainer.callbacks", "[]",
                  "--trainer.enable_progress_bar", "false", "--trainer.enable_model_summary", "false",
                  "--trainer.default_root_dir", tempfile.mkdtemp()])
        cli.trainer.callbacks.append(rec)
        cli.trainer.fit(cli.model, cli.datamodule)
    finally:
        sys.argv = argv
        transforms.grid_mean, sparse_nn.gem_pool = grid_mean, gem_pool
    if not rec.recorded or not all(rec.step_s.values()):
        raise SystemExit(f"--steps {steps} timed or recorded no step: use at least {3 + len(threads)}")
    batch = cli.datamodule.hparams.batch_size
    clouds = [torch.from_numpy(np.ascontiguousarray(p[:, :3], dtype=np.float32)) for p in raw[-batch:]]
    size, features = cli.model.hparams.voxel_size, tuple(cli.model.hparams.voxel_features)
    mode = Recorder()
    with mode:  # the voxelisation of configs that do not pre-average (the paper's)
        voxelize(clouds, size, features)
    raw_batch = [np.ascontiguousarray(p[:, :3]) for p in raw[-batch:]]
    totals: dict[str, dict[str, float]] = {"step": {str(t): min(v) for t, v in rec.step_s.items()}}
    for t in threads:
        torch.set_num_threads(t)
        totals.setdefault("voxelize_raw", {})[str(t)] = _min_s(lambda: voxelize(clouds, size, features))
        totals.setdefault("grid_mean", {})[str(t)] = _min_s(lambda: [grid_mean(p, size) for p in raw_batch])
    torch.set_num_threads(rec.default)
    return {
        "calls": rec.recorded[-1],
        "calls_raw": mode.calls,
        "in_step_ms": [sum(c["ms"] for c in calls) for calls in rec.recorded],
        "step_s": {str(t): v for t, v in rec.step_s.items()},
        "raw_clouds": raw_batch,
        "totals_s": totals,
        "grid_index": grid_index[0],
        "batch_size": batch,
        "threads": torch.get_num_threads(),
        "ag_root": str(ag_root),
    }


def _min_s(fn: Callable[[], object], repeat: int = 5) -> float:
    """The least disturbed of ``repeat`` wall times (s), as the shares' micro-benchmark minima."""
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return min(times)


# ----- families -------------------------------------------------------------------------------------------
@dataclass
class Family:
    """Replayed calls of one reduction and the ways to compute them.

    cases: one dict of tensors per call; methods: name -> fn(case) -> output (in-place ones write
    ``case["dst"]``, zeroed by the checks); autograd: whether ``case["src"]`` is a leaf to backpropagate to.
    """

    what: str
    cases: list[dict]
    methods: dict[str, Callable[[dict], Tensor]]
    autograd: bool = False
    sorted_calls: str = ""
    notes: list[str] = field(default_factory=list)
    share_of: str = "step"  # the whole its native time is a share of (capture's "totals_s")


def _sorted(index: Tensor) -> bool:
    return bool((index[1:] >= index[:-1]).all()) if index.numel() > 1 else True


def _sorted_note(indices: list[Tensor]) -> str:
    return f"{sum(_sorted(i) for i in indices)} of {len(indices)} calls' indices sorted"


def _indptr(index: Tensor, rows: int) -> Tensor:
    """CSR row pointers [rows + 1] of a sorted index."""
    return torch.cat([index.new_zeros(1), torch.bincount(index, minlength=rows).cumsum(0)])


def _scatter(name: str, fn: Callable[[dict], Tensor]) -> dict[str, Callable[[dict], Tensor]]:
    return {name: fn} if torch_scatter is not None else {}


def conv_family(calls: list[dict], what: str, device: torch.device, gen: torch.Generator) -> Family:
    cases = []
    for c in calls:
        index = c["index"].to(device)
        perm = torch.argsort(index, stable=True)
        cases.append({"dst": torch.zeros(c["dst"], device=device), "index": index,
                      "src": torch.randn(c["src"], generator=gen).to(device),
                      "index_sorted": index[perm]})
        cases[-1]["src_sorted"] = cases[-1]["src"][perm]

    def coo_sorted_in_call(k: dict) -> Tensor:
        perm = torch.argsort(k["index"], stable=True)
        return torch_scatter.segment_coo(k["src"].index_select(0, perm), k["index"][perm], out=k["dst"])

    def csr_sorted_in_call(k: dict) -> Tensor:
        perm = torch.argsort(k["index"], stable=True)
        ptr = _indptr(k["index"], k["dst"].shape[0])
        return k["dst"].add_(torch_scatter.segment_csr(k["src"].index_select(0, perm), ptr))

    methods = {"native index_add_": lambda k: k["dst"].index_add_(0, k["index"], k["src"])}
    methods |= _scatter("torch_scatter.scatter sum", lambda k: torch_scatter.scatter(
        k["src"], k["index"], 0, out=k["dst"], reduce="sum"))
    methods |= _scatter("segment_coo, argsort + gather included", coo_sorted_in_call)
    methods |= _scatter("segment_csr, argsort + gather included", csr_sorted_in_call)
    methods |= _scatter("segment_coo, rows already sorted (lower bound)", lambda k: torch_scatter.segment_coo(
        k["src_sorted"], k["index_sorted"], out=k["dst"]))
    return Family(what, cases, methods, sorted_calls=_sorted_note([k["index"] for k in cases]), notes=[
        "torch_scatter.scatter's sum is torch's own scatter_add_ on the index expanded to [M, C]",
        ("the lower bound times segment_coo alone on rows sorted beforehand (source permuted too): what "
        "an offset loop emitting its products in output order for free could reach (no such order exists: "
        "each group's rows come offset by offset)"),
    ])


def pool_sum_family(calls: list[dict], what: str, device: torch.device, gen: torch.Generator) -> Family:
    cases = [{"index": c["index"].to(device), "rows": c["dst"][0],
              "src": torch.randn(c["src"], generator=gen).to(device).requires_grad_()} for c in calls]
    for k in cases:
        k["grad"] = torch.randn(k["rows"], k["src"].shape[1], generator=gen).to(device)
    methods = {"native index_add": lambda k: k["src"].new_zeros(k["rows"], k["src"].shape[1]).index_add(
        0, k["index"], k["src"])}
    methods |= _scatter("torch_scatter.scatter sum", lambda k: torch_scatter.scatter(
        k["src"], k["index"], 0, dim_size=k["rows"], reduce="sum"))
    methods |= _scatter("segment_coo", lambda k: torch_scatter.segment_coo(k["src"], k["index"], dim_size=k["rows"]))
    methods |= _scatter("segment_csr (indptr included)", lambda k: torch_scatter.segment_csr(
        k["src"], _indptr(k["index"], k["rows"])))
    return Family(what, cases, methods, autograd=True, sorted_calls=_sorted_note([k["index"] for k in cases]),
                  notes=[("voxel rows come out of voxelize and downsample_coords sorted by key, batch first, "
                         "so batch_index is sorted: segment_* apply without a sort")])


def broadcast_family(calls: list[dict], what: str, device: torch.device, gen: torch.Generator) -> Family:
    cases = [{"index": c["index"].to(device), "rows": c["dst"][0],
              "src": torch.randn(c["dst"], generator=gen).to(device).requires_grad_()} for c in calls]
    for k in cases:
        k["grad"] = torch.randn(k["index"].numel(), k["src"].shape[1], generator=gen).to(device)
    methods = {"native index_select": lambda k: k["src"].index_select(0, k["index"])}
    methods |= _scatter("gather_coo", lambda k: torch_scatter.gather_coo(k["src"], k["index"]))
    methods |= _scatter("gather_csr (indptr included)", lambda k: torch_scatter.gather_csr(
        k["src"], _indptr(k["index"], k["rows"])))
    return Family(what, cases, methods, autograd=True, sorted_calls=_sorted_note([k["index"] for k in cases]),
                  notes=[("the reduction is the backward: native index_add into [B, C], torch-scatter's "
                         "segment_coo / segment_csr")])


def _pool_case(index: Tensor, rows: int, channels: int, device: torch.device, gen: torch.Generator) -> dict:
    """One pooling case: ``index`` [N] -> ``rows`` pooled rows, random features [N, channels] to pool (with
    gradient) and a random upstream gradient [rows, channels]."""
    src = torch.randn(index.numel(), channels, generator=gen).to(device).requires_grad_()
    return {"index": index.to(device), "rows": rows, "src": src,
            "grad": torch.randn(rows, channels, generator=gen).to(device)}


def max_pool_family(index: Tensor, rows: int, channels: int, device: torch.device, gen: torch.Generator
                    ) -> Family:
    case = _pool_case(index, rows, channels, device, gen)

    def native(k: dict) -> Tensor:
        out = k["src"].new_zeros(k["rows"], k["src"].shape[1])
        expanded = k["index"][:, None].expand(-1, k["src"].shape[1])
        return out.scatter_reduce(0, expanded, k["src"], reduce="amax", include_self=False)

    methods = {"native scatter_reduce amax": native}
    methods |= _scatter("torch_scatter.scatter max", lambda k: torch_scatter.scatter(
        k["src"], k["index"], 0, dim_size=k["rows"], reduce="max"))
    methods |= _scatter("segment_csr max (indptr included)", lambda k: torch_scatter.segment_csr(
        k["src"], _indptr(k["index"], k["rows"]), reduce="max"))
    return Family("global_max_pool at the final level's size (nn.global_max_pool; not in the demo model)",
                  [case], methods, autograd=True, sorted_calls=_sorted_note([case["index"]]),
                  notes=[("random values have no ties; with ties native amax shares the gradient among them, "
                         "torch-scatter gives it to one")])


def grid_pool_family(index: Tensor, rows: int, channels: int, device: torch.device, gen: torch.Generator
                     ) -> Family:
    case = _pool_case(index, rows, channels, device, gen)

    def csr_sorted_in_call(k: dict) -> Tensor:
        perm = torch.argsort(k["index"], stable=True)
        return torch_scatter.segment_csr(k["src"].index_select(0, perm), _indptr(k["index"], k["rows"]))

    methods = {"native index_add": lambda k: k["src"].new_zeros(k["rows"], k["src"].shape[1]).index_add(
        0, k["index"], k["src"])}
    methods |= _scatter("torch_scatter.scatter sum", lambda k: torch_scatter.scatter(
        k["src"], k["index"], 0, dim_size=k["rows"], reduce="sum"))
    methods |= _scatter("segment_csr, argsort + gather included", csr_sorted_in_call)
    return Family("grid_avg_pool's cell sums, 2 x 2 cells (ground_agplace_grid.yaml) on the final level",
                  [case], methods, autograd=True, sorted_calls=_sorted_note([case["index"]]))


def segment_family(calls: list[dict], what: str, device: torch.device, gen: torch.Generator,
                   share_of: str = "step") -> Family:
    """segment_reduce calls (float64 values along sorted, contiguous segments given by their lengths)."""
    cases = [{"src": torch.randn(c["src"], generator=gen, dtype=torch.float64).to(device),
              "lengths": c["lengths"].to(device), "reduce": c["reduce"]} for c in calls]
    for k in cases:
        k["indptr"] = torch.cat([k["lengths"].new_zeros(1), k["lengths"].cumsum(0)])
    methods = {"native segment_reduce": lambda k: torch.segment_reduce(
        k["src"], k["reduce"], lengths=k["lengths"], axis=0)}
    methods |= _scatter("segment_csr", lambda k: torch_scatter.segment_csr(k["src"], k["indptr"], reduce=k["reduce"]))
    reduces = sorted({c["reduce"] for c in calls})
    return Family(f"{what} ({'/'.join(reduces)})", cases, methods,
                  sorted_calls="sorted by construction (contiguous segments)", share_of=share_of,
                  notes=[("empty segments: segment_reduce gives the reduction's identity (+-inf for min/max, "
                         "nan for mean), segment_csr 0")])


def packer_family(calls: list[dict], device: torch.device, gen: torch.Generator) -> Family:
    cases = []
    for c in calls:
        index = c["index"].to(device)
        cases.append({"index": index, "rows": c["dst"][0],
                      "src": torch.randint(-1000, 1000, c["src"], generator=gen).to(device)})

    def native(k: dict) -> Tensor:
        out = torch.full((k["rows"], 3), torch.iinfo(torch.int64).max, dtype=torch.long, device=k["src"].device)
        return out.scatter_reduce_(0, k["index"][:, None].expand(-1, 3), k["src"], reduce="amin")

    methods = {"native scatter_reduce_ amin": native}
    methods |= _scatter("torch_scatter.scatter min", lambda k: torch_scatter.scatter(
        k["src"], k["index"], 0, dim_size=k["rows"], reduce="min"))
    return Family("KeyPacker's per-item minimum corner (keys.py, int64)", cases, methods,
                  sorted_calls=_sorted_note([k["index"] for k in cases]),
                  notes=["empty items: native keeps int64 max (replaced by 0 in keys.py), torch-scatter 0"])


def grid_mean_family(clouds: list[np.ndarray], cell: float, device: torch.device) -> Family:
    cases = []
    for pts in clouds:
        q = np.floor(pts[:, :3].astype(np.float64) / cell).astype(np.int64)
        q -= q.min(axis=0)
        span = q.max(axis=0) + 1
        keys = (q[:, 0] * span[1] + q[:, 1]) * span[2] + q[:, 2]
        w = pts.astype(np.float64)
        cases.append({"keys": keys, "w": w, "cells": int(np.prod(span)),
                      "index": torch.from_numpy(keys).to(device), "src": torch.from_numpy(w).to(device)})

    def numpy_bincount(k: dict) -> Tensor:
        return torch.from_numpy(np.stack([np.bincount(k["keys"], weights=k["w"][:, c], minlength=k["cells"])
                                          for c in range(k["w"].shape[1])], axis=1))

    def csr_sorted_in_call(k: dict) -> Tensor:
        perm = torch.argsort(k["index"], stable=True)
        return torch_scatter.segment_csr(k["src"].index_select(0, perm), _indptr(k["index"], k["cells"]))

    methods = {"numpy bincount per column (as grid_mean)": numpy_bincount,
               "torch index_add_": lambda k: k["src"].new_zeros(k["cells"], k["src"].shape[1]).index_add_(
                   0, k["index"], k["src"])}
    methods |= _scatter("torch_scatter.scatter sum", lambda k: torch_scatter.scatter(
        k["src"], k["index"], 0, dim_size=k["cells"], reduce="sum"))
    methods |= _scatter("segment_csr, argsort + gather included", csr_sorted_in_call)
    return Family("the loader's 1 m pre-averaging (data/transforms.py grid_mean), column sums over the "
                  "dense cell grid, float64, the batch's raw clouds", cases, methods,
                  sorted_calls=_sorted_note([k["index"] for k in cases]),
                  share_of="grid_mean",
                  notes=["runs in the DataLoader workers, beside the training step, on numpy arrays"])


def families(inputs: dict, device: torch.device) -> dict[str, Family]:
    gen = torch.Generator().manual_seed(0)
    calls, raw = inputs["calls"], inputs["calls_raw"]

    def pick(source: list[dict], op: str, site: str) -> list[dict]:
        return [c for c in source if c["op"] == op and site in c["site"]]

    gem = pick(calls, "index_add", "gem_pool")[-1]
    out = {
        "conv_forward": conv_family(pick(calls, "index_add", "_offset_loop_forward <- sparse/conv_ops.py:forward"),
                                    "sparse conv forward: offset groups' products into the output rows "
                                    "(conv_ops._offset_loop_forward)", device, gen),
        "conv_backward": conv_family(pick(calls, "index_add", "<- sparse/conv_ops.py:_conv_backward"),
                                     "sparse conv backward, input gradient: the loop on the transposed map",
                                     device, gen),
        "pool_sum": pool_sum_family(pick(calls, "index_add", "nn.py:_sum"),
                                    "per-item sums of global_avg_pool and gem_pool (nn._sum)", device, gen),
        "broadcast": broadcast_family(pick(calls, "index_select", "_per_item"),
                                      "per-item broadcasts (nn._per_item: ECA blocks, stage 2)", device, gen),
        "max_pool": max_pool_family(gem["index"], gem["dst"][0], gem["dst"][1], device, gen),
        "grid_pool": grid_pool_family(inputs["grid_index"], gem["dst"][0] * 4, gem["dst"][1], device, gen),
        "voxel_bounds": segment_family(pick(calls, "segment_reduce", "voxelize"),
                                       "voxelize's per-item box, pre-averaged clouds (the demo)", device, gen),
        "voxel_bounds_raw": segment_family(pick(raw, "segment_reduce", "_voxel_keys"),
                                           "voxelize's per-item box, raw clouds", device, gen, "voxelize_raw"),
        "voxel_means_raw": segment_family(pick(raw, "segment_reduce", "_voxel_means"),
                                          "voxelize's per-voxel means, raw clouds", device, gen, "voxelize_raw"),
        "packer_mins": packer_family(pick(calls, "scatter_reduce", "keys.py"), device, gen),
        "grid_mean": grid_mean_family(inputs["raw_clouds"], 1.0, device),
    }
    # the backward's autograd index_add of the broadcasts is recorded with no agplace frame
    engine = sum(c["op"] == "index_add" and not c["site"] for c in calls)
    out["broadcast"].notes.append(f"{engine} index_add calls of the step have no "
                                  "agplace frame (autograd's engine): the broadcasts' backward")
    return {k: v for k, v in out.items() if v.cases}


# ----- measurement ----------------------------------------------------------------------------------------
def _step(fam: Family, fn: Callable[[dict], Tensor], backward: bool) -> list[Tensor]:
    outs = []
    for k in fam.cases:
        out = fn(k)
        if backward:
            k["src"].grad = None
            out.backward(k["grad"])
        outs.append(out)
    return outs


def _results(fam: Family, fn: Callable[[dict], Tensor]) -> list[Tensor]:
    """Outputs (and input gradients) of one fresh run."""
    for k in fam.cases:
        if "dst" in k:
            k["dst"].zero_()
    outs = [o.detach().clone() for o in _step(fam, fn, fam.autograd)]
    return outs + ([k["src"].grad.clone() for k in fam.cases] if fam.autograd else [])


def _same(a: list[Tensor], b: list[Tensor]) -> bool:
    return all(torch.equal(x, y) for x, y in zip(a, b, strict=True))


def _max_diff(native: list[Tensor], other: list[Tensor]) -> float:
    """Max |diff| where the native result is defined: finite, and for integers not int64 max (an empty
    segment's or item's value differs by convention, see the families' notes)."""
    worst = 0.0
    for x, y in zip(native, other, strict=True):
        x, y = x.double(), y.double()
        keep = torch.isfinite(x) & (x != float(torch.iinfo(torch.int64).max))
        if keep.any():
            worst = max(worst, float((x[keep] - y[keep]).abs().max()))
    return worst


def probe(fn: Callable[[], object]) -> str | None:
    try:
        fn()
    except Exception as exc:
        return f"{type(exc).__name__}: {str(exc).splitlines()[0][:200]}"
    return None


def thread_label(threads: int) -> str:
    return f"{threads} thread{'s' * (threads > 1)}"


def measure(fam: Family, threads: list[int], repeat: int, device: torch.device) -> dict:
    """Per-step times per method and thread count, ratios to the native method, determinism, agreement."""
    names = list(fam.methods)
    base = names[0]
    failed = {n: e for n in names if (e := probe(lambda n=n: _results(fam, fam.methods[n]))) is not None}
    names = [n for n in names if n not in failed]
    passes = {"forward": False} | ({"forward + backward": True} if fam.autograd else {})
    out: dict = {"what": fam.what, "calls_per_step": len(fam.cases), "index": fam.sorted_calls,
                 "notes": fam.notes, "failed": failed, "times": {}}
    runs: dict[str, list[list[Tensor]]] = {n: [] for n in names}
    for t in threads:
        if device.type == "cpu":
            torch.set_num_threads(t)
        label = thread_label(t) if device.type == "cpu" else device.type
        for pname, backward in passes.items():
            res = timed({n: (lambda fn=fam.methods[n], b=backward: _step(fam, fn, b)) for n in names},
                        repeat, device)
            out["times"][f"{label}, {pname}"] = res
            for stat, key in (("median_ms", "ratio_native_over_method"), ("min_ms", "ratio_from_minima")):
                out.setdefault(key, {})[f"{label}, {pname}"] = {
                    n: res[base][stat] / res[n][stat] for n in names if n != base and base in res}
        for n in names:
            runs[n] += [_results(fam, fam.methods[n]) for _ in range(3)]
        if device.type != "cpu":
            break
    out["deterministic"] = {n: all(_same(runs[n][0], r) for r in runs[n][1:]) for n in names}
    out["max_abs_diff_to_native"] = {n: _max_diff(runs[base][0], runs[n][0]) for n in names if n != base}
    return out


def environment(device: torch.device) -> dict:
    cpu = platform.processor()
    with contextlib.suppress(OSError, StopIteration):
        cpu = next(ln.split(":", 1)[1].strip() for ln in Path("/proc/cpuinfo").read_text().splitlines()
                   if ln.startswith("model name"))
    return {"python": platform.python_version(), "torch": torch.__version__, "torch_scatter": SCATTER,
            "cpu": cpu, "cpu_count": os.cpu_count(), "load_average_start": os.getloadavg(),
            "device": torch.cuda.get_device_name(0) if device.type == "cuda" else "cpu",
            "date": time.strftime("%Y-%m-%d")}


WHOLES = {"step": "the demo training step", "voxelize_raw": "voxelize on the raw clouds",
          "grid_mean": "the batch's grid_mean"}


def markdown(report: dict) -> str:
    """Per family and device: the native per-step time, each method's ratio, determinism."""
    cap = report.get("capture", {})
    lines = ["# Native PyTorch reductions vs torch-scatter (benchmarks/sparse_scatter.py)", ""]
    if cap:
        steps = ", ".join(f"{statistics.median(v) * 1e3:.0f} ms median and {min(v) * 1e3:.0f} ms min at "
                          f"{thread_label(int(t))}" for t, v in cap["step_s"].items())
        lines += [(f"Calls replayed from training steps of configs/synthtown.yaml on {cap['ag_root']} (batch "
                   f"{cap['batch_size']}; a step {steps}). Ratio = t_native / t_method from medians, from "
                   "minima in brackets (> 1: the method is faster). Share: the native minimum over the "
                   "whole's minimum at the same threads."), ""]
    for dev in ("cpu", "cuda"):
        sect = report.get(dev)
        if not sect:
            continue
        if "skipped" in sect:
            lines += [f"## {dev}: skipped ({sect['skipped']})", ""]
            continue
        env = sect["environment"]
        lines += [f"## {dev}", "", (f"{env['device']}, {env['cpu']} ({env['cpu_count']} cores, load average "
                  f"{env['load_average_start'][0]:.1f} at the start), torch {env['torch']}, torch-scatter "
                  f"{env['torch_scatter']}, {env['date']}."), ""]
        for name, r in sect["families"].items():
            passes = list(r["times"])
            others = list(r["ratio_native_over_method"][passes[0]])
            native = next(iter(r["times"][passes[0]]))
            share = r.get("native_share")
            shares = ", ".join(f"{v:.2%} at {k}" for k, v in share["by_threads"].items()) if share else ""
            lines += [f"### {name}", "", f"{r['what']}. {r['calls_per_step']} calls per step; {r['index']}."
                      + (f" Native: {shares} of {WHOLES[share['of']]}." if share else ""), "",
                      f"| pass | {native} ms, median (min) | " + " | ".join(others) + " |",
                      "|---" * (2 + len(others)) + "|"]
            for p in passes:
                med, low, t = r["ratio_native_over_method"][p], r["ratio_from_minima"][p], r["times"][p][native]
                lines.append(f"| {p} | {t['median_ms']:.3f} ({t['min_ms']:.3f}) | "
                             + " | ".join(f"{med[m]:.2f}x ({low[m]:.2f}x)" if m in med else "-" for m in others)
                             + " |")
            det = ", ".join(f"{k} {'yes' if v else 'NO'}" for k, v in r["deterministic"].items())
            lines += ["", f"Deterministic (bit for bit, repeated and across thread counts): {det}.", ""]
    return "\n".join(lines) + "\n"


def write(report: dict, out: Path) -> None:
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(report, indent=1))
    out.with_suffix(".md").write_text(markdown(report))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--ag-root", type=Path, default=ROOT / "data/synthtown-demo-ag",
                        help="the demo AG dataset the sizes come from (make demo writes it)")
    parser.add_argument("--steps", type=int, default=14,
                        help="training steps: 2 warm-up, then in turn one timed per --threads and one recorded")
    parser.add_argument("--threads", type=int, nargs="+", default=[1, 2], help="torch thread counts (CPU)")
    parser.add_argument("--repeat", type=int, default=21, help="timed repeats per measurement")
    parser.add_argument("--device", choices=["cpu", "cuda"], default="cpu",
                        help="where the replayed calls run (cuda: skipped, and recorded so, without a GPU)")
    parser.add_argument("--save-inputs", type=Path, help="also write the captured calls here (torch.save)")
    parser.add_argument("--load-inputs", type=Path, help="replay calls saved by --save-inputs, no training")
    parser.add_argument("--out", type=Path, default=ROOT / "benchmarks/results/sparse_scatter.json")
    args = parser.parse_args()
    device = torch.device(args.device)
    report = json.loads(args.out.read_text()) if args.out.exists() else {}  # the other device's part kept
    if device.type == "cuda" and not torch.cuda.is_available():
        report["cuda"] = {"skipped": "no CUDA device", "date": time.strftime("%Y-%m-%d")}
        write(report, args.out)
        print("[cuda] no CUDA device: skipped")
        return
    if args.load_inputs:
        inputs = torch.load(args.load_inputs, weights_only=False)
    else:
        if not (args.ag_root / "manifest.csv").is_file():
            raise SystemExit(f"no AG dataset at {args.ag_root}: run `make demo` or pass --ag-root")
        t0 = time.perf_counter()
        inputs = capture(args.ag_root, args.steps, args.threads)
        print(f"[capture] {len(inputs['calls'])} reductions in a step, steps (s) by threads "
              f"{ {t: [round(x, 2) for x in v] for t, v in inputs['step_s'].items()} } "
              f"({time.perf_counter() - t0:.0f} s)")
        if args.save_inputs:
            torch.save(inputs, args.save_inputs)
    report["capture"] = {
        "ag_root": inputs["ag_root"], "batch_size": inputs["batch_size"], "threads": inputs["threads"],
        "step_s": inputs["step_s"], "totals_s": inputs["totals_s"],
        "recorded_reductions_in_step_ms": inputs["in_step_ms"],
        "raw_points_per_cloud": [len(p) for p in inputs["raw_clouds"]],
        "calls": [{k: (list(v.shape) if isinstance(v, Tensor) else v) for k, v in c.items()}
                  for c in inputs["calls"] + inputs["calls_raw"]],
    }
    fams = families(inputs, device)
    sect: dict = {"environment": environment(device), "families": {}}
    for name, fam in fams.items():
        t0 = time.perf_counter()
        r = measure(fam, args.threads, args.repeat, device)
        whole = inputs["totals_s"][fam.share_of]
        by_threads = {}
        for t in args.threads if device.type == "cpu" else []:
            times = r["times"].get(f"{thread_label(t)}, forward" + (" + backward" if fam.autograd else ""))
            if times and str(t) in whole:
                by_threads[thread_label(t)] = next(iter(times.values()))["min_ms"] / 1e3 / whole[str(t)]
        if by_threads:
            r["native_share"] = {"of": fam.share_of, "by_threads": by_threads}
        sect["families"][name] = r
        print(f"[{device.type}] {name} ({time.perf_counter() - t0:.1f} s): "
              + "; ".join(f"{p}: " + ", ".join(f"{m} {v:.2f}x" for m, v in ratios.items())
                          for p, ratios in r["ratio_native_over_method"].items()), flush=True)
    report[device.type] = sect
    write(report, args.out)
    print(f"wrote {args.out} and {args.out.with_suffix('.md')}")


if __name__ == "__main__":
    main()
