"""Data: the AG dataset contract, sample loading and transforms, Datasets, the LightningDataModule."""

from .datamodule import AGDataModule
from .datasets import GroundDataset, TileDataset, TrainPairDataset, collate
from .io import SampleError, load_points, load_rgb
from .manifest import AGDataset, DatasetError, Frame, carve_validation, load_ag_dataset
from .transforms import ImageTransform, PointTransform, TileTransform

__all__ = ["AGDataModule", "AGDataset", "DatasetError", "Frame", "GroundDataset", "ImageTransform",
           "PointTransform", "SampleError", "TileDataset", "TileTransform", "TrainPairDataset", "carve_validation",
           "collate", "load_ag_dataset", "load_points", "load_rgb"]
