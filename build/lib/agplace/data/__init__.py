"""Data: the AG dataset contract, sample loading and transforms, Datasets, the LightningDataModule.

The names below are imported on first use (PEP 562), so that ``agplace.data.io`` (what ``datasets_tools
verify`` reads samples with) loads without Lightning and torch: importing the data module took ~7 s.
"""

from __future__ import annotations

import importlib

_WHERE = {
    "AGDataModule": "datamodule",
    "GroundDataset": "datasets", "TileDataset": "datasets", "TrainPairDataset": "datasets", "collate": "datasets",
    "SampleError": "io", "error_line": "io", "load_points": "io", "load_rgb": "io",
    "AGDataset": "manifest", "DatasetError": "manifest", "Frame": "manifest", "GridTile": "manifest",
    "carve_validation": "manifest", "load_ag_dataset": "manifest", "load_grid": "manifest",
    "ImageTransform": "transforms", "PointTransform": "transforms", "TileTransform": "transforms",
}
__all__ = sorted(_WHERE)


def __getattr__(name: str):
    if name not in _WHERE:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = getattr(importlib.import_module(f"{__name__}.{_WHERE[name]}"), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_WHERE))
