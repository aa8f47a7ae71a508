"""torch Datasets over an AG dataset's frames: ground queries, aerial tiles, training pairs.

A ground item holds the normalised image [3, H, W], the filtered cloud [N, 4] (voxelised later, on the
model's device) and the frame's metric position [2]; an aerial item one tile per map type.
"""

from __future__ import annotations

import math

import torch
from torch.utils.data import Dataset

from agplace.common.conditions import N_DIHEDRAL
from agplace.common.vehicle_frame import rotation_or_none
from agplace.contract import Batch

from .ground_plane import GroundPlaneTransform
from .io import SampleError, load_points, load_rgb
from .manifest import Frame, GridTile, tile_shift
from .transforms import ImageTransform, PointTransform, TileTransform, window


def where(item: Frame | GridTile) -> str:
    """Which manifest row an item is, for error messages."""
    if isinstance(item, GridTile):
        return f"aerial_grid.csv line {item.line}, grid point {item.id}"
    return f"manifest.csv line {item.line}, frame {item.seq}/{item.frame}"


def _loading(item: Frame | GridTile, load):
    """``load()``, with an unreadable file's error (SampleError, or an OSError) turned into one SampleError
    line naming the file and the manifest row (see :func:`agplace.data.io.error_line` for the worker side)."""
    try:
        return load()
    except (SampleError, OSError) as e:
        msg = " ".join(str(e).split()) or type(e).__name__
        raise SampleError(f"{msg} ({where(item)})") from None


class GroundDataset(Dataset):
    """Ground queries: camera image + LiDAR cloud of each frame (the cloud in the vehicle frame's axes by
    its sequence's calibration when meta.json records one, else by ``point_tf``'s)."""

    def __init__(self, frames: list[Frame], image_tf: ImageTransform | GroundPlaneTransform,
                 point_tf: PointTransform) -> None:
        self.frames = frames
        self.image_tf = image_tf
        self.point_tf = point_tf

    def __len__(self) -> int:
        return len(self.frames)

    def __getitem__(self, i: int) -> dict:
        f = self.frames[i]
        return _loading(f, lambda: self._load(i, f))

    def _load(self, i: int, f: Frame) -> dict:
        pts = load_points(f.lidar, f.lidar_format) if f.lidar is not None else torch.zeros(0, 4).numpy()
        if self.point_tf.north_up and not math.isfinite(f.yaw):
            raise SampleError(f"{f.lidar or f.image}: frame {f.seq}/{f.frame} has no yaw in the manifest, "
                              "and north_up needs the heading (set data.north_up false)")
        axes = None if f.lidar_to_vehicle is None else rotation_or_none(f.lidar_to_vehicle)
        return {"images": self.image_tf(load_rgb(f.image, f.image_format), f.yaw),
                "points": self.point_tf(pts, f.yaw, axes), "xy": torch.tensor(f.xy, dtype=torch.float64), "index": i}


def dihedral_points(points: torch.Tensor, k: int) -> torch.Tensor:
    """Symmetry ``k`` (0..7) of a north-up cloud [N, D] (x east, y north): ``k % 4`` quarter turns
    counter-clockwise, then, for ``k >= 4``, the mirror x -> -x. The other columns are kept."""
    out = points.clone()
    x, y = points[:, 0], points[:, 1]
    for _ in range(k % 4):
        x, y = -y, x
    out[:, 0], out[:, 1] = (-x if k >= 4 else x), y
    return out


def dihedral_image(image: torch.Tensor, k: int, bird_eye: bool = False) -> torch.Tensor:
    """The camera image [3, H, W] (or [B, 3, H, W]) of a world under symmetry ``k``: mirrored left-right for
    the mirrors (``k >= 4``), as they are for the quarter turns. A bird's-eye view of the road plane in the
    tile's frame (``bird_eye``, :mod:`agplace.data.ground_plane`) turns as a tile does (:func:`dihedral_tile`).

    A quarter turn of the whole world about the vehicle (sun, streets and vehicle alike) changes only the
    heading, which the camera does not see, so its image stays the same; mirroring the world in a vertical
    plane mirrors every camera's image left-right. Without the flip a mirrored cloud and tile would come
    with the image of the unmirrored street."""
    if bird_eye:
        return dihedral_tile(image, k)
    return torch.flip(image, dims=(-1,)) if k >= 4 else image


def dihedral_tile(tile: torch.Tensor, k: int) -> torch.Tensor:
    """The same symmetry ``k`` applied to a north-up tile [C, H, W] or a batch of them [B, C, H, W]
    (rows run south, columns east)."""
    out = torch.rot90(tile, k % 4, dims=(-2, -1))  # counter-clockwise as displayed, north up
    return torch.flip(out, dims=(-1,)) if k >= 4 else out


class TileDataset(Dataset):
    """Aerial tiles of each frame (or grid point: anything with ``xy`` and ``tiles``), one per map type.

    With ``cache``, each transformed tile is kept in memory after its first load (per process: every
    DataLoader worker holds its own copy): mined negatives are read again and again during training, and
    a decoded 64 px tile is 48 KB where decoding the 320 px PNG costs milliseconds.

    ``margin`` (output pixels, training): each tile is transformed ``margin`` pixels wider on every side
    (:meth:`TileTransform.widened`, cached so) and :meth:`tiles` cuts the window at a given offset from it,
    so a positive need not be centred on its query; offset 0 is the centre crop, pixel for pixel.
    ``shifts`` (evaluation): one fixed (right, down) tile-pixel shift of the crop per item, the database of a
    place that far off each tile's centre (:mod:`agplace.evaluation.offsets`); without them, a grid entry's
    own ``shift`` (a road grid's, :mod:`agplace.data.road_grid`)."""

    def __init__(self, frames: list[Frame] | list[GridTile], maptypes: list[str], tile_tf: TileTransform,
                 cache: bool = False, augment: bool = False, margin: int = 0,
                 shifts: list[tuple[int, int]] | None = None) -> None:
        if margin < 0:
            raise ValueError(f"margin must be >= 0 output pixels, got {margin}")
        if margin and tile_tf.scale * (tile_tf.resize or tile_tf.crop) != tile_tf.crop:
            raise ValueError(f"offset windows need the tile crop ({tile_tf.crop}) to be a whole multiple of its "
                             f"resize ({tile_tf.resize})")
        if shifts is not None and len(shifts) != len(frames):
            raise ValueError(f"{len(shifts)} shifts for {len(frames)} tiles")
        self.frames = frames
        self.maptypes = list(maptypes)
        self.tile_tf = tile_tf
        self.augment = augment
        self.margin = int(margin)
        self.shifts = shifts
        self._load_tf = tile_tf.widened(self.margin) if self.margin else tile_tf
        self._cache: dict[int, dict[str, torch.Tensor]] | None = {} if cache else None

    def __len__(self) -> int:
        return len(self.frames)

    def _transformed(self, i: int) -> dict[str, torch.Tensor]:
        if self._cache is not None and i in self._cache:
            return self._cache[i]
        item = self.frames[i]
        shift = self.shifts[i] if self.shifts is not None else tile_shift(item)
        out = _loading(item, lambda: {m: self._load_tf(load_rgb(item.tiles[m]), shift) for m in self.maptypes})
        if self._cache is not None:
            self._cache[i] = out
        return out

    def tiles(self, i: int, symmetry: int | None = None, offset: tuple[int, int] = (0, 0)) -> dict[str, torch.Tensor]:
        """The tiles of item ``i`` {maptype: [3, h, w]}; with ``augment`` (training), under a random square
        symmetry (the same for every map type) unless ``symmetry`` names one (0: as they are). ``offset``:
        the window's centre (right, down) output pixels off the tile's centre, within ``margin``."""
        out = self._transformed(i)
        if self.margin:
            out = {m: window(t, self.margin, *offset) for m, t in out.items()}
        elif offset != (0, 0):
            raise ValueError(f"tile offset {offset} without a margin (TileDataset(margin=...))")
        return self.turn(out, symmetry)

    def turn(self, tiles: dict[str, torch.Tensor], symmetry: int | None = None) -> dict[str, torch.Tensor]:
        """``tiles`` {maptype: [3, h, w]} under symmetry ``symmetry``, or with ``augment`` (training) under a
        random one drawn from the global RNG (one draw per call; 0, the identity, without ``augment``)."""
        if symmetry is None:
            symmetry = int(torch.randint(N_DIHEDRAL, ())) if self.augment else 0
        return {m: dihedral_tile(t, symmetry) for m, t in tiles.items()} if symmetry else tiles

    def __getitem__(self, i: int) -> dict:
        return {"tiles": self.tiles(i), "xy": torch.tensor(self.frames[i].xy, dtype=torch.float64), "index": i}


class TrainPairDataset(Dataset):
    """A training query with its positive: the tiles around the query's own GNSS position.

    With ``augment`` (north-up clouds only), the cloud and its tiles are turned by one random symmetry of
    the square (a quarter turn and/or a mirror): the same street layout seen in another orientation is a
    new place with the same correspondence, so the model must learn to match geometry rather than to
    remember the training streets. The camera image goes with them (:func:`dihedral_image`): mirrored for
    the mirrors, as it is for the quarter turns, so that it is still the image of the world the cloud and
    the tile show.

    When the tiles have a margin (:class:`TileDataset`, ``data.train_offset``), the positive is the window
    whose centre lies a random offset from the query, uniform over the square of +-margin output pixels
    (east and south; drawn before the symmetry, which then turns tile and offset alike): a database tile is
    seldom centred on the place a deployed vehicle is at (a grid point is up to half the stride away on
    each axis), and a model trained on centred pairs only does not recognise the others. ``offset`` of the
    item holds the draw in metres (east, north) for the loss's and the tests' use."""

    def __init__(self, ground: GroundDataset, tiles: TileDataset, augment: bool = False,
                 metres_per_output_pixel: float = 0.0) -> None:
        if ground.frames is not tiles.frames and ground.frames != tiles.frames:
            raise ValueError("ground and tile datasets must cover the same frames")
        if tiles.margin and not metres_per_output_pixel > 0:
            raise ValueError("offset positives need metres_per_output_pixel > 0")
        self.ground = ground
        self.tiles = tiles
        self.augment = augment
        self.metres_per_output_pixel = metres_per_output_pixel

    def __len__(self) -> int:
        return len(self.ground)

    def __getitem__(self, key: int | tuple[int, int]) -> dict:
        """Item ``key``: an index, whose random draws come from the global RNG (of the process loading it), or
        ``(index, seed)`` as :class:`agplace.data.shuffle.KeyedShuffle` yields them, drawn from that seed
        alone: the same item in any process, worker or resumed run."""
        i, seed = key if isinstance(key, tuple) else (key, None)
        gen = torch.Generator().manual_seed(int(seed)) if seed is not None else None
        item = self.ground[i]
        k = int(torch.randint(N_DIHEDRAL, (), generator=gen)) if self.augment else 0
        m = self.tiles.margin
        if m:
            dx, dy = (int(v) for v in torch.randint(-m, m + 1, (2,), generator=gen))
            item["tiles"] = self.tiles.tiles(i, symmetry=k, offset=(dx, dy))
            east, north = dx * self.metres_per_output_pixel, -dy * self.metres_per_output_pixel
            item["offset"] = dihedral_points(torch.tensor([[east, north]], dtype=torch.float64), k)[0]
        else:
            item["tiles"] = self.tiles.tiles(i, symmetry=k)
        if k:
            item["points"] = dihedral_points(item["points"], k)
            item["images"] = dihedral_image(item["images"], k, self.ground.image_tf.bird_eye)
        return item


def collate(batch: list[dict]) -> Batch:
    """Stack images, tiles and positions into a :class:`agplace.contract.Batch`; clouds stay a list
    (voxelised on the model's device)."""
    out: Batch = {"xy": torch.stack([b["xy"] for b in batch]), "index": torch.tensor([b["index"] for b in batch])}
    if "images" in batch[0]:
        shapes = {tuple(b["images"].shape) for b in batch}
        if len(shapes) > 1:
            raise ValueError(f"images of different sizes in one batch {sorted(shapes)}: resize them to one size")
        out["images"] = torch.stack([b["images"] for b in batch])
        out["points"] = [b["points"] for b in batch]
    if "offset" in batch[0]:
        out["offset"] = torch.stack([b["offset"] for b in batch])
    if "tiles" in batch[0]:
        out["tiles"] = {m: torch.stack([b["tiles"][m] for b in batch]) for m in batch[0]["tiles"]}
    return out
