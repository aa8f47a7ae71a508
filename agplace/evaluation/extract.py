"""Descriptor extraction for evaluation: ground queries (optionally with a failed sensor) and aerial tiles
(one descriptor set per map type, fused afterwards), in dataset order, with progress bars.

Test-time symmetries (``symmetries``, e.g. ``TTA_SYMMETRIES["dihedral"]`` of
:mod:`agplace.common.conditions`): each north-up cloud and each tile is described once per symmetry of the square (:func:`agplace.data.datasets.dihedral_points`,
``dihedral_tile`` and, for the query's image, ``dihedral_image``: the transforms ``data.augment_symmetry``
trains with), and the unit
descriptors are concatenated and divided by sqrt(n). The inner product of two such descriptors is the mean,
over the symmetries, of the plain descriptors' inner products for the query and the tile turned alike;
with the whole group, turning a query and its tile together leaves their score unchanged.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch
from torch.utils.data import DataLoader
from tqdm.auto import tqdm

from agplace.common.conditions import DROPS, N_DIHEDRAL
from agplace.data.datasets import dihedral_image, dihedral_points, dihedral_tile
from agplace.module import AGPlaceModule


def _check_symmetries(symmetries: Sequence[int]) -> tuple[int, ...]:
    out = tuple(int(k) for k in symmetries)
    if not out or any(not 0 <= k < N_DIHEDRAL for k in out) or len(set(out)) != len(out):
        raise ValueError(f"symmetries must be distinct integers in [0, {N_DIHEDRAL}), got {list(symmetries)}")
    return out


def _join(parts: list[torch.Tensor]) -> torch.Tensor:
    """Per-symmetry descriptors [B, D] each -> [B, n D] / sqrt(n) (unit norm when each part is)."""
    return parts[0] if len(parts) == 1 else torch.cat(parts, dim=1) / len(parts) ** 0.5


def ground_descriptors(module: AGPlaceModule, loader: DataLoader, drop: str = "none", progress: bool = True,
                       desc: str = "ground", symmetries: Sequence[int] = (0,), bird_eye: bool = False) -> np.ndarray:
    """Ground descriptors [N, D x len(symmetries)] float32 of every query in ``loader`` (row i = dataset
    index i) with sensor failure ``drop``; :func:`ground_descriptors_by_drop` with one drop."""
    return ground_descriptors_by_drop(module, loader, (drop,), progress, desc, symmetries, bird_eye)[drop]


@torch.no_grad()
def ground_descriptors_by_drop(module: AGPlaceModule, loader: DataLoader, drops: Sequence[str] = ("none",),
                               progress: bool = True, desc: str = "ground", symmetries: Sequence[int] = (0,),
                               bird_eye: bool = False) -> dict[str, np.ndarray]:
    """{drop: ground descriptors [N, D x len(symmetries)] float32} of every query in ``loader`` (row i =
    dataset index i), all drops from one pass over the loader (:meth:`AGPlaceModule.describe_ground_drops`:
    each backbone sees a batch once; the descriptors equal one pass per drop).

    drops: ``"none"``; ``"image"`` zeroes the camera, ``"lidar"`` empties the cloud (the paper's Table 2
        sensor failure).
    symmetries: the test-time symmetries of the (north-up) cloud and its image, see the module docstring;
        (0,) = none.
    bird_eye: the images are bird's-eye rasters in the tile's frame (``data.camera_view: bev``), turned as
        tiles are (:func:`agplace.data.datasets.dihedral_image`).
    """
    drops = tuple(drops)
    bad = [d for d in drops if d not in DROPS]
    if bad or not drops or len(set(drops)) != len(drops):
        raise ValueError(f"drops must be distinct names out of {DROPS}, got {list(drops)}")
    symmetries = _check_symmetries(symmetries)
    module.eval()
    out: dict[str, np.ndarray] = {}
    failed_camera: dict = {}  # the all-zero camera's image maps, once per batch shape (the weights are fixed)
    for batch in tqdm(loader, desc=desc, disable=not progress, leave=False):
        images = batch["images"].to(module.device)
        parts: dict[str, list[torch.Tensor]] = {d: [] for d in drops}
        for k in symmetries:
            points = [dihedral_points(p, k) for p in batch["points"]] if k else batch["points"]
            turned = dihedral_image(images, k, bird_eye)
            for d, o in module.describe_ground_drops(turned, points, drops, failed_camera).items():
                parts[d].append(o.descriptor)
        idx = batch["index"].numpy()
        for d in drops:
            joined = _join(parts[d]).float().cpu().numpy()
            if d not in out:
                out[d] = np.zeros((len(loader.dataset), joined.shape[1]), np.float32)
            out[d][idx] = joined
    if not out:
        raise ValueError("no ground queries to describe (empty split)")
    return out


@torch.no_grad()
def aerial_descriptors(module: AGPlaceModule, loader: DataLoader, maptypes: Sequence[str], progress: bool = True,
                       desc: str = "aerial", symmetries: Sequence[int] = (0,)) -> dict[str, np.ndarray]:
    """Per-map-type descriptors {maptype: [N, D x len(symmetries)]} of every tile set in ``loader``: the unit
    descriptor of each symmetry of the tile, joined as the module docstring says ((0,) = none)."""
    symmetries = _check_symmetries(symmetries)
    module.eval()
    out: dict[str, np.ndarray] = {}
    for batch in tqdm(loader, desc=desc, disable=not progress, leave=False):
        tiles = {m: batch["tiles"][m].to(module.device) for m in maptypes}
        turned = [module.aerial.descriptors({m: dihedral_tile(t, k) if k else t for m, t in tiles.items()},
                                            maptypes) for k in symmetries]
        per_type = {m: _join([p[m] for p in turned]) for m in maptypes}
        idx = batch["index"].numpy()
        for m, d in per_type.items():
            if m not in out:
                out[m] = np.zeros((len(loader.dataset), d.shape[1]), np.float32)
            out[m][idx] = d.float().cpu().numpy()
    if not out:
        raise ValueError("no aerial tiles to describe (empty database)")
    return out


def fuse_aerial(module: AGPlaceModule, per_type: dict[str, np.ndarray], maptypes: Sequence[str]) -> np.ndarray:
    """The aerial model's fusion of ``maptypes`` (e.g. satellite + road map, Table 6) -> [N, D x n].

    Descriptors of n test-time symmetries ([N, D x n], from :func:`aerial_descriptors`) are fused per
    symmetry (each block of D as the model fuses its own), then joined again."""
    width = int(module.aerial.out_channels)
    n = per_type[maptypes[0]].shape[1] // width
    if n < 1 or per_type[maptypes[0]].shape[1] != n * width:
        raise ValueError(f"aerial descriptors of width {per_type[maptypes[0]].shape[1]} are not a whole number "
                         f"of the model's {width}-wide descriptors")
    blocks = [module.aerial.combine({m: torch.from_numpy(per_type[m][:, j * width:(j + 1) * width]) for m in maptypes})
              for j in range(n)]
    return _join(blocks).numpy().astype(np.float32)
