"""The LightningDataModule: an AG dataset on disk -> train / val / test loaders.

Validation and test each give two loaders: the ground queries and the aerial database of the same split
(tiles at the split's frames). The training set pairs each query with its own tiles; hard negatives are
mined by the LightningModule from :attr:`train_tiles`. With loader workers, the training order and the
training items' random draws come from :attr:`train_order` (:mod:`agplace.data.shuffle`), whose state the
data module keeps in checkpoints, so that a resumed run loads what the uninterrupted one would; without
workers they come from the global RNG, as they always did, which the module restores from the checkpoint
before Lightning builds the loader (:mod:`agplace.resume`).
"""

from __future__ import annotations

import dataclasses
import sys
from pathlib import Path

import numpy as np
import pytorch_lightning as pl
import torch
from torch.utils.data import DataLoader

from .calibration import lidar_axes
from .check import check_dataset
from .datasets import GroundDataset, TileDataset, TrainPairDataset, collate
from .ground_plane import GroundPlaneTransform, kitti360_camera
from .manifest import AGDataset, DatasetError, grid_negative_points, load_ag_dataset, load_grid
from .road_negatives import MinedTiles, road_negative_points
from .shuffle import KeyedShuffle
from .transforms import ImageTransform, PointTransform, TileTransform

CAMERA_VIEWS = ("perspective", "bev")


class AGDataModule(pl.LightningDataModule):
    """An AG dataset for training and evaluation (``data.*`` in the configs): the splits, the camera and
    LiDAR transforms, the tiles, the loaders.

    Args:
        root: the AG dataset folder (manifest.csv, meta.json).
        maptypes: map types to load (default: all of the dataset's).
        val_ratio: last fraction of each sequence's training frames used for validation.
        val_gap: metres: the sequence's training frames within this distance of its validation frames are left
            out of training, so that validation, like the test split, holds no place driven just before in the
            same direction (:func:`agplace.data.manifest.carve_validation`; 0: none).
        image_short_side: query images are resized to this short side (AGPlace: 256).
        camera_view: what the image backbone is given of the camera: ``perspective`` (the image itself, the
            paper's) or ``bev``, the image projected onto the road plane into a raster with the tile's
            footprint and size (``tile_resize`` or ``tile_crop`` pixels; :mod:`agplace.data.ground_plane`),
            rotated north-up with the heading when ``north_up``: the camera, like the cloud, is then given
            the rotation to the map. Needs the source root's KITTI-360 calibration and ``camera_height``.
        camera_height: the camera's height above the road in metres, for ``camera_view: bev``.
        camera_bev_range: half the side of the bird's-eye raster in metres (default: the tile's footprint,
            as ``crop_to_tile`` uses).
        tile_crop: centre crop of each tile in pixels (AGPlace: 256 of 320).
        tile_resize: the side in pixels the crop is resized to (default: kept).
        max_range: LiDAR points farther than this many metres (horizontally) are dropped.
        remove_ground: drop the ground plane's points (RANSAC plane fit).
        north_up: rotate each cloud by its frame's heading (manifest ``yaw``) so that it is north-up like
            the tiles (off in the paper's configs: the paper leaves the rotation to the network).
        crop_to_tile: keep only the points over the tile's footprint (the centre crop, ``tile_crop`` x
            meta.json's ``metres_per_pixel``, in the north-up frame when ``north_up``) plus
            ``crop_margin`` metres on each side: the geometry the scan and the tile both see.
        crop_margin: metres kept beyond the tile's footprint on each side with ``crop_to_tile``.
        grid_downsample: replace the points of each cell of this size (metres) by their mean in the loader
            workers; set it to the model's ``voxel_size`` (same voxels, far fewer points to voxelise).
        augment_symmetry: turn each training cloud and its tiles by a random symmetry of the square (the
            camera image mirrored left-right with the mirrors), and each mined negative tile by another
            (needs ``north_up``: the cloud must be in the tile's frame).
        train_offset: the largest offset in metres, east and north, between a training query and the centre of
            its positive tile (0: the tile centred on the query, the paper's pairs). Each positive is the
            window of the tile whose centre lies a random offset from the query, uniform over the square of
            +- train_offset (in whole output pixels, ``tile_crop / tile_resize`` tile pixels each): a database
            tile is seldom centred on the vehicle (a grid point is up to half its stride away on each axis).
            The tiles must hold the wider window: ``size_px`` >= tile_crop + 2 x the offset in tile pixels
            (build with ``--size``; 512 px at zoom 20 hold +-12.5 m around a 256 px crop).
        grid_negatives: grid-database tiles (``aerial_grid.csv``) drawn at random per training step as extra
            negatives of the contrastive term (0: none). The deployed database is mostly tiles over blocks, yards
            and fields that no training query's positive shows; without them in training the model has never
            been asked to rank such a tile below the road a query sees. Grid points within
            ``grid_negative_margin`` metres of any validation or test frame are left out, so no tile of the
            places the model is judged on is seen in training; InfoNCE masks those near each query.
        grid_negative_margin: metres (25, the positives' threshold); also the margin of ``road_negatives``.
        road_negatives: a spacing in metres (at most the grid's stride), or null (off): places along every road
            centreline of the grid database's road map, that far apart, join the training frames in the
            hard-negative miner's database (:mod:`agplace.data.road_negatives`), so the mined negatives are the
            road places, anywhere in the town, that the model confuses with the query (a database of the town's
            roads holds thousands no training frame passes). Those within ``grid_negative_margin`` of a
            validation or test frame are left out. Needs a dataset built with ``--grid`` and a road map.
        cache_tiles: keep the transformed training tiles in memory (positives and mined negatives are read
            many times; about 2 x 3 x tile_resize^2 x 4 bytes per frame per process).
        batch_size: training queries per batch (AGPlace: 16).
        eval_batch_size: frames or tiles per batch when extracting descriptors (validation, evaluation).
        num_workers: DataLoader worker processes (0: load in the main process).
        source_root: where the raw files are, when not at meta.json's source_root.
        check_files: at setup, check every file of the dataset (``datasets_tools verify``'s checks, see
            :mod:`agplace.data.check`; remembered by size and modification time), so a bad file stops the
            run before its first step, in one line.
    """

    def __init__(self, root: str, maptypes: list[str] | None = None, val_ratio: float = 0.1, val_gap: float = 0.0,
                 image_short_side: int = 256, camera_view: str = "perspective", camera_height: float | None = None,
                 camera_bev_range: float | None = None, tile_crop: int = 256, tile_resize: int | None = None,
                 max_range: float = 100.0, remove_ground: bool = False, north_up: bool = False,
                 crop_to_tile: bool = False, crop_margin: float = 0.0, grid_downsample: float | None = None,
                 cache_tiles: bool = False, augment_symmetry: bool = False, train_offset: float = 0.0,
                 grid_negatives: int = 0, grid_negative_margin: float = 25.0,
                 road_negatives: float | None = None, batch_size: int = 16,
                 eval_batch_size: int = 32, num_workers: int = 2, source_root: str | None = None,
                 check_files: bool = True) -> None:
        super().__init__()
        if augment_symmetry and not north_up:
            raise ValueError("augment_symmetry needs north_up: true (the cloud must share the tiles' frame)")
        for name, value, least in (("batch_size", batch_size, 1), ("eval_batch_size", eval_batch_size, 1),
                                   ("num_workers", num_workers, 0), ("image_short_side", image_short_side, 1),
                                   ("tile_crop", tile_crop, 1)):
            if value < least:
                raise ValueError(f"data.{name} must be >= {least}, got {value}")
        if camera_view not in CAMERA_VIEWS:
            raise ValueError(f"data.camera_view must be one of {CAMERA_VIEWS}, got {camera_view!r}")
        if camera_view == "bev" and not (camera_height is not None and camera_height > 0):
            raise ValueError("data.camera_view bev needs data.camera_height: the camera's height above the road in "
                             f"metres (synthtown: 1.65), got {camera_height}")
        if camera_bev_range is not None and not camera_bev_range > 0:
            raise ValueError(f"data.camera_bev_range must be positive (or null), got {camera_bev_range}")
        if not train_offset >= 0:
            raise ValueError(f"data.train_offset must be >= 0 metres, got {train_offset}")
        if grid_negatives < 0 or not grid_negative_margin >= 0:
            raise ValueError(f"data.grid_negatives must be >= 0 and data.grid_negative_margin >= 0 metres, got "
                             f"{grid_negatives}, {grid_negative_margin}")
        if road_negatives is not None and not road_negatives > 0:
            raise ValueError(f"data.road_negatives is a spacing in metres > 0 (or null: off), got {road_negatives}")
        if tile_resize is not None and tile_resize < 1:
            raise ValueError(f"data.tile_resize must be >= 1 (or null), got {tile_resize}")
        self.save_hyperparameters()
        self.root = Path(root)
        self.image_tf: ImageTransform | GroundPlaneTransform = ImageTransform(image_short_side)
        self.tile_tf = TileTransform(tile_crop, tile_resize)
        self.point_tf = PointTransform(max_range=max_range, remove_ground=remove_ground, north_up=north_up,
                                       grid=grid_downsample)
        self.dataset: AGDataset | None = None
        self.train_order: KeyedShuffle | None = None  # built in setup, on the training frames
        self._order_state: dict | None = None  # a checkpoint's, when it is loaded before setup
        self._mined: tuple | None = None  # the miner's database with road places (road_negatives), on first use

    def setup(self, stage: str | None = None) -> None:
        if self.dataset is not None:
            return
        hp = self.hparams
        self.dataset = load_ag_dataset(self.root, hp.maptypes, hp.val_ratio, hp.source_root, hp.val_gap)
        if hp.check_files:
            check_dataset(self.root, hp.source_root, progress=sys.stderr.isatty())
        self.maptypes = self.dataset.maptypes
        self.point_tf = dataclasses.replace(self.point_tf, to_vehicle=lidar_axes(self.dataset.source_root))
        if hp.crop_to_tile:
            self.point_tf = dataclasses.replace(self.point_tf, square=self.footprint_half_width() + hp.crop_margin)
        if hp.camera_view == "bev":
            self.image_tf = GroundPlaneTransform(kitti360_camera(self.dataset.source_root, hp.camera_height),
                                                 size=hp.tile_resize or hp.tile_crop,
                                                 half_width=hp.camera_bev_range or self.footprint_half_width(),
                                                 north_up=hp.north_up)
        self.frames = {s: self.dataset.split(s) for s in ("train", "val", "test")}
        self.train_tiles = TileDataset(self.frames["train"], self.maptypes, self.tile_tf, cache=hp.cache_tiles,
                                       augment=hp.augment_symmetry, margin=self.offset_margin())
        self.train_xy = AGDataset.xy(self.frames["train"])
        # the run's seed (seed_everything), read without drawing from the global RNG
        self.train_order = KeyedShuffle(len(self.frames["train"]), torch.initial_seed())
        if self._order_state is not None:
            self.train_order.load_state_dict(self._order_state)
        self.grid_tiles, self.grid_xy = None, None
        if hp.grid_negatives:
            grid = grid_negative_points(load_grid(self.dataset), self.frames["val"] + self.frames["test"],
                                        hp.grid_negative_margin)
            if len(grid) < hp.grid_negatives:
                raise DatasetError(f"{self.root / 'meta.json'}: {len(grid)} grid points lie farther than "
                                   f"{hp.grid_negative_margin:g} m from every validation and test frame, fewer "
                                   f"than data.grid_negatives ({hp.grid_negatives})")
            self.grid_tiles = TileDataset(grid, self.maptypes, self.tile_tf, cache=hp.cache_tiles,
                                          augment=hp.augment_symmetry)
            self.grid_xy = np.array([g.xy for g in grid], np.float64)

    @property
    def mined_tiles(self) -> TileDataset | MinedTiles:
        """The miner's database tiles: :attr:`train_tiles`, then (``road_negatives``) the town's road places'
        (agplace.contract.TrainingData); the road places are found on first use, in a fit only."""
        return self._mined_database()[0]

    @property
    def mined_xy(self) -> np.ndarray:
        """[M, 2] float64 positions of :attr:`mined_tiles`' items (the training frames' first)."""
        return self._mined_database()[1]

    def _mined_database(self) -> tuple[TileDataset | MinedTiles, np.ndarray]:
        if self.dataset is None:
            raise RuntimeError("the data module is not set up: call setup('fit') first")
        hp = self.hparams
        if hp.road_negatives is None:
            return self.train_tiles, self.train_xy
        if self._mined is None:
            roads = road_negative_points(self.dataset, self.maptypes, self.tile_tf.crop, hp.road_negatives,
                                         self.frames["val"] + self.frames["test"], hp.grid_negative_margin,
                                         progress=sys.stderr.isatty())
            extra = TileDataset(roads, self.maptypes, self.tile_tf, cache=hp.cache_tiles, augment=hp.augment_symmetry)
            self._mined = (MinedTiles(self.train_tiles, extra), MinedTiles.positions(self.train_xy, roads))
        return self._mined

    @property
    def loader_workers(self) -> int:
        """``num_workers``: the loader workers, which also decode the mined negatives' tiles in a fit
        (agplace.contract.TrainingData)."""
        return int(self.hparams.num_workers)

    @property
    def grid_negatives(self) -> int:
        """Grid tiles drawn per training step as extra negatives (``grid_negatives``; agplace.contract)."""
        return int(self.hparams.grid_negatives)

    def footprint_half_width(self) -> float:
        """Half the side, in metres, of the ground area a (centre-cropped) tile covers."""
        mpp = self.dataset.meta.get("metres_per_pixel")
        if not mpp or not mpp > 0:
            raise DatasetError(f"{self.root / 'meta.json'}: no positive metres_per_pixel, which crop_to_tile and "
                               "camera_view bev need")
        return 0.5 * self.hparams.tile_crop * float(mpp)

    def output_pixel_metres(self) -> float:
        """Metres per pixel of a transformed tile (tile pixels x ``tile_crop / tile_resize``)."""
        self.footprint_half_width()  # the same check of metres_per_pixel
        out = self.hparams.tile_resize or self.hparams.tile_crop
        return float(self.dataset.meta["metres_per_pixel"]) * self.hparams.tile_crop / out

    def offset_margin(self) -> int:
        """``train_offset`` in whole output pixels (0 without offsets); a DatasetError naming meta.json when
        its tiles are too small to hold the widened window."""
        hp = self.hparams
        if not hp.train_offset:
            return 0
        margin = int(hp.train_offset / self.output_pixel_metres() + 1e-9)
        need = hp.tile_crop + 2 * margin * self.tile_tf.scale
        size = int(self.dataset.meta.get("size_px") or 0)
        if size < need:
            raise DatasetError(f"{self.root / 'meta.json'}: tiles of {size} px cannot hold data.train_offset "
                               f"{hp.train_offset:g} m around a {hp.tile_crop} px crop (need {need} px: rebuild with "
                               f"`datasets_tools build ... --size {need}` or lower the offset)")
        return margin

    def ground(self, split: str) -> GroundDataset:
        return GroundDataset(self.frames[split], self.image_tf, self.point_tf)

    def tiles(self, split: str) -> TileDataset:
        return TileDataset(self.frames[split], self.maptypes, self.tile_tf)

    def state_dict(self) -> dict:
        """What a checkpoint keeps of the data module: the training order's seed and passes begun."""
        if self.train_order is not None:
            return {"train_order": self.train_order.state_dict()}
        return {"train_order": self._order_state} if self._order_state is not None else {}

    def load_state_dict(self, state: dict) -> None:
        """Restore :meth:`state_dict` (Lightning calls it after ``setup`` and before ``train_dataloader``)."""
        self._order_state = state.get("train_order")
        if self.train_order is not None and self._order_state is not None:
            self.train_order.load_state_dict(self._order_state)

    def _loader(self, ds, batch_size: int, shuffle: bool = False, sampler=None, drop_last: bool = False
                ) -> DataLoader:
        """A loader; with workers, they take their seeds from a generator of its own: a resumed run starts
        its workers again where the persistent ones of the uninterrupted run carry on, and that must not move
        the global RNG (the training step's draws). Without workers the loader draws from the global RNG, as
        it always did: a run without workers is what it was before the order was keyed."""
        workers = self.hparams.num_workers
        seed = self.train_order.seed if self.train_order is not None else 0
        generator = torch.Generator().manual_seed(seed) if workers > 0 else None
        return DataLoader(ds, batch_size=batch_size, shuffle=shuffle, sampler=sampler, drop_last=drop_last,
                          collate_fn=collate, num_workers=workers, persistent_workers=workers > 0,
                          generator=generator)

    def _require(self, split: str) -> None:
        if not self.frames[split]:
            raise ValueError(f"{self.root}: the {split} split is empty")

    def train_dataloader(self) -> DataLoader:
        self._require("train")
        ds = TrainPairDataset(self.ground("train"), self.train_tiles, augment=self.hparams.augment_symmetry,
                              metres_per_output_pixel=self.output_pixel_metres() if self.train_tiles.margin else 0.0)
        keyed = self.hparams.num_workers > 0  # workers' own random states do not survive a restart
        return self._loader(ds, self.hparams.batch_size, shuffle=not keyed,
                            sampler=self.train_order if keyed else None, drop_last=len(ds) > self.hparams.batch_size)

    def _eval_loaders(self, split: str) -> list[DataLoader]:
        self._require(split)
        bs = self.hparams.eval_batch_size
        return [self._loader(self.ground(split), bs), self._loader(self.tiles(split), bs)]

    def val_dataloader(self) -> list[DataLoader]:
        return self._eval_loaders("val")

    def test_dataloader(self) -> list[DataLoader]:
        return self._eval_loaders("test")
