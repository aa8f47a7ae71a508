"""Data: the AG dataset contract, sample loading and transforms, Datasets, the LightningDataModule."""

from .datamodule import AGDataModule
from .datasets import GroundDataset, TileDataset, TrainPairDataset, collate
from .io import SampleError, error_line, load_points, load_rgb
from .manifest import AGDataset, DatasetError, Frame, GridTile, carve_validation, load_ag_dataset, load_grid
from .transforms import ImageTransform, PointTransform, TileTransform

__all__ = ["AGDataModule", "AGDataset", "DatasetError", "Frame", "GridTile", "GroundDataset", "ImageTransform",
           "PointTransform", "SampleError", "TileDataset", "TileTransform", "TrainPairDataset", "carve_validation",
           "collate", "error_line", "load_ag_dataset", "load_grid", "load_points", "load_rgb"]
