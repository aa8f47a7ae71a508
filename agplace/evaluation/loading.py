"""Loading what an evaluation needs: the model and data module of a checkpoint's training config, the data
module alone (the geometric baseline builds no model), the database items, the device, and the map-type
sets a request asks for. Every failure is an :class:`~agplace.evaluation.request.EvalError` naming the
option or file."""

from __future__ import annotations

from pathlib import Path

import torch

from agplace.data import AGDataModule, load_grid

from .checkpoint import CheckpointMismatch, build_from_config, load_weights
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


def _yaml_section(value, base: Path, what: str) -> dict:
    """A config's ``data`` entry: a mapping, a class_path/init_args mapping, or a path to a YAML file."""
    import yaml

    if isinstance(value, str):
        path = next((q for q in (base / value, Path(value)) if q.is_file()), None)
        if path is None:
            raise EvalError(f"{what}: {value} not found")
        value = yaml.safe_load(path.read_text()) or {}
    if not isinstance(value, dict):
        raise EvalError(f"{what}: expected a mapping, got {type(value).__name__}")
    return dict(value.get("init_args", {})) if "class_path" in value else dict(value)


def data_config(configs: list[str], overrides: list[str]) -> dict:
    """The merged ``data`` section of the training config(s) with ``--data.*`` overrides applied (the
    baseline needs no model, so ``--model.*`` overrides are ignored)."""
    import yaml

    data: dict = {}
    for c in configs:
        path = Path(c)
        if not path.is_file():
            raise EvalError(f"{c}: config file not found")
        cfg = yaml.safe_load(path.read_text()) or {}
        if "data" in cfg:
            data.update(_yaml_section(cfg["data"], path.parent, f"{c}: data"))
    i = 0
    while i < len(overrides):
        arg = overrides[i]
        if "=" in arg:
            key, value = arg.split("=", 1)
            i += 1
        else:
            key, value = arg, overrides[i + 1] if i + 1 < len(overrides) else None
            i += 2
        if key.startswith("--data."):
            if value is None:
                raise EvalError(f"{key} needs a value")
            data[key[len("--data."):]] = yaml.safe_load(value)
    return data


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
    """The database: the split's own frames (``frames``) or the dataset's grid (``grid``)."""
    if req.database != "grid":
        return queries
    try:
        return load_grid(dm.dataset)
    except ValueError as e:
        raise EvalError(str(e)) from None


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
