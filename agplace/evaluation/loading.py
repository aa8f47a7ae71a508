"""Loading what an evaluation needs: the model and data module of a checkpoint's training config, the data
module alone (the geometric baseline builds no model), the database items, the device, and the map-type
sets a request asks for. Every failure is an :class:`~agplace.evaluation.request.EvalError` naming the
option or file."""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import torch

from agplace.data import AGDataModule, load_grid
from agplace.data.road_grid import ROAD_MAPTYPE, road_grid

from .checkpoint import CheckpointMismatch, build_from_config, load_weights, parse_cli
from .request import EvalError, EvalRequest


def device(name: str) -> torch.device:
    """``auto`` (CUDA when present), ``cpu``, ``cuda``, ``cuda:1`` ... as a torch device."""
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    try:
        dev = torch.device(name)
    except RuntimeError as e:
        raise EvalError(f"--device {name}: {e}") from None
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise EvalError(f"--device {name}: CUDA is not available on this machine")
    return dev


def load_model(req: EvalRequest):
    """(module in eval mode on its device, set-up data module, checkpoint info) of ``req.ckpt``."""
    try:
        module, dm = build_from_config(req.config, req.overrides)
        ckpt_info = load_weights(module, req.ckpt, req.config)
        dm.setup("test")
    except (CheckpointMismatch, FileNotFoundError, ValueError) as e:  # DatasetError names file + problem
        raise EvalError(str(e)) from None
    module.to(device(req.device)).eval()
    return module, dm, ckpt_info


def data_config(configs: list[str], overrides: list[str]) -> dict:
    """The ``data`` section the training CLI resolves from the config(s) (base configs, section files and
    dotted keys included) with the ``--data.*`` overrides applied, without building the model or anything
    else (the baseline needs no model, so ``--model.*`` overrides are left out)."""
    from pytorch_lightning.cli import LightningCLI

    class _ParseOnly(LightningCLI):
        def instantiate_classes(self) -> None:  # the resolved config is all that is wanted
            pass

    for c in configs:
        if not Path(c).is_file():
            raise EvalError(f"{c}: config file not found")
    data_args, i = [], 0
    while i < len(overrides):
        arg = overrides[i]
        step = 1 if "=" in arg else 2
        if arg.startswith("--data."):
            if step == 2 and i + 1 >= len(overrides):
                raise EvalError(f"{arg} needs a value")
            data_args += overrides[i:i + step]
        i += step
    args = [a for c in configs for a in ("--config", str(c))] + data_args
    try:
        cli = parse_cli(_ParseOnly, args)
    except (argparse.ArgumentError, TypeError, ValueError) as e:
        raise EvalError(f"{', '.join(map(str, configs))}: {' '.join(str(e).split())}") from None
    return cli.config["data"].as_dict()


def load_data(req: EvalRequest) -> AGDataModule:
    """The request's data module (config data section + ``--data.*`` overrides), set up; no model."""
    cfg = data_config(req.config, req.overrides)
    if "root" not in cfg:
        raise EvalError(f"{', '.join(req.config)}: no data.root (pass --data.root DIR)")
    try:
        dm = AGDataModule(**cfg)
        dm.setup("test")
    except TypeError as e:
        raise EvalError(f"{', '.join(req.config)}: data section: {e}") from None
    except (FileNotFoundError, ValueError) as e:
        raise EvalError(str(e)) from None
    return dm


def database_items(req: EvalRequest, dm: AGDataModule, queries: list) -> list:
    """The database: the split's own frames (``frames``) or the dataset's grid (``grid``), subsampled to
    ``req.grid_stride`` when given and kept to its road cells with ``req.grid_roads``
    (:func:`agplace.data.road_grid.road_grid`)."""
    if req.database != "grid":
        return queries
    ds = dm.dataset
    meta_path = ds.root / "meta.json"
    types = list(dm.maptypes)
    if req.grid_roads and ROAD_MAPTYPE not in types:
        types.append(ROAD_MAPTYPE)  # the roads are found on the road map, whichever map types are searched
    try:
        grid = load_grid(ds, types)
    except ValueError as e:
        hint = f" (--grid-on-roads finds the roads on the {ROAD_MAPTYPE} tiles)" if req.grid_roads else ""
        raise EvalError(f"{e}{hint}") from None
    built = float(ds.meta["grid"]["stride_m"])
    stride = req.grid_stride or built
    try:
        if req.grid_stride is not None:
            grid = subsample_grid(grid, built, req.grid_stride)
        if req.grid_roads:
            grid = road_grid(grid, stride, float(ds.meta["metres_per_pixel"]), int(ds.meta["size_px"]),
                             int(dm.tile_tf.crop), req.road_style, req.road_spacing, req.road_lanes,
                             req.progress)
    except ValueError as e:
        raise EvalError(f"{meta_path}: {e}") from None
    if req.grid_roads and not grid:
        raise EvalError(f"{meta_path}: --grid-on-roads: no grid cell's road map shows the road colour "
                        f"{req.road_style.colour} (+-{req.road_style.tolerance}); give the style's own with --road-colour")
    return grid


def subsample_grid(points: list, built: float, stride: float) -> list:
    """The grid points of a lattice ``stride`` metres apart among ``points`` built ``built`` metres apart
    (row-major from the north-west corner, :func:`datasets_tools.build.make_grid`): every k-th row and
    column counted from that corner, k = stride / built, which must be a whole number."""
    k = stride / built
    if abs(k - round(k)) > 1e-6 or round(k) < 1:
        raise ValueError(f"--grid-stride {stride:g} m is not a whole multiple of the grid's stride {built:g} m")
    k = int(round(k))
    xy = np.array([p.xy for p in points], np.float64)
    col = np.rint((xy[:, 0] - xy[:, 0].min()) / built).astype(np.int64)
    row = np.rint((xy[:, 1].max() - xy[:, 1]) / built).astype(np.int64)
    keep = (col % k == 0) & (row % k == 0)
    return [p for p, ok in zip(points, keep) if ok]


def split_queries(req: EvalRequest, dm: AGDataModule) -> list:
    """The frames of the request's split; an error when it has none."""
    queries = dm.frames[req.split]
    if not queries:
        raise EvalError(f"{dm.dataset.root}: the {req.split} split has no frames")
    return queries


def model_maptype_sets(requested: list[str] | None, model_types: tuple[str, ...], data_types: list[str],
                       meta_path: Path) -> dict[str, tuple[str, ...]]:
    """Label -> map types fused for it ('both' = every map type of the model)."""
    if requested is None:
        requested = ["both"] if len(model_types) > 1 else [model_types[0]]
    sets = {}
    for r in requested:
        types = tuple(model_types) if r == "both" else (r,)
        if r == "both" and len(model_types) < 2:
            raise EvalError(f"--maptype both: the model has one aerial encoder only ({model_types[0]})")
        for m in types:
            if m not in model_types:
                raise EvalError(f"--maptype {r}: the model has no aerial encoder for {m!r} (it has "
                                f"{list(model_types)})")
            if m not in data_types:
                raise EvalError(f"--maptype {r}: {meta_path} has no {m!r} tiles loaded (it has {data_types}; "
                                "see also the config's data.maptypes)")
        sets[r] = types
    return sets
