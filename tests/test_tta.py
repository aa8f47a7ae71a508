"""Test-time symmetries: the identity set is plain extraction, the joined descriptors are unit-norm
blocks, a query and its tile turned together keep their score under the whole group, map types fuse per
symmetry, and eval.py --tta runs on a checkpoint (and refuses clouds that are not north-up)."""

from __future__ import annotations

import json
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from torch.utils.data import DataLoader

import eval as agp_eval
from agplace.common.conditions import TTA_SYMMETRIES
from agplace.data.datasets import collate, dihedral_image, dihedral_points, dihedral_tile
from agplace.evaluation.extract import aerial_descriptors, fuse_aerial, ground_descriptors
from agplace.models import (
    AerialEncoder,
    AerialModel,
    FusionManifold,
    GroundModel,
    ImageBackbone,
    Stage2,
    VoxelBackbone,
)
from agplace.module import AGPlaceModule
from agplace.sparse import grid_avg_pool, voxelize

pytestmark = pytest.mark.usefixtures("one_thread")
ROOT = Path(__file__).resolve().parents[1]
DIHEDRAL = TTA_SYMMETRIES["dihedral"]


@pytest.fixture(scope="module")
def module() -> AGPlaceModule:
    torch.manual_seed(0)
    img, vox = ImageBackbone(), VoxelBackbone(in_channels=4, planes=(8, 16, 24))
    ground = GroundModel(img, vox, FusionManifold, Stage2)
    aerial = AerialModel({m: AerialEncoder(out_dim=256) for m in ("satellite", "roadmap")})
    return AGPlaceModule(ground, aerial, voxel_size=1.0, voxel_features=("ones", "position")).eval()


def queries(n: int = 4, turn: int = 0, bird_eye: bool = False) -> list[dict]:
    gen = torch.Generator().manual_seed(1)
    out = []
    for i in range(n):
        pts = torch.cat([torch.rand(300, 3, generator=gen) * torch.tensor([24.0, 24.0, 6.0])
                         - torch.tensor([12.0, 12.0, 0.0]), torch.rand(300, 1, generator=gen)], 1)
        # keep points off voxel boundaries so that turned clouds voxelise exactly alike
        pts[:, :2] = torch.floor(pts[:, :2]) + 0.25 + 0.5 * torch.rand(300, 2, generator=gen)
        image = torch.randn(3, 32, 32 if bird_eye else 64, generator=gen)
        out.append({"images": dihedral_image(image, turn, bird_eye), "points": dihedral_points(pts, turn),
                    "xy": torch.zeros(2, dtype=torch.float64), "index": i})
    return out


def tiles(n: int = 4, turn: int = 0) -> list[dict]:
    gen = torch.Generator().manual_seed(2)
    return [{"tiles": {m: dihedral_tile(torch.randn(3, 64, 64, generator=gen), turn) for m in ("satellite", "roadmap")},
             "xy": torch.zeros(2, dtype=torch.float64), "index": i} for i in range(n)]


def loader(items: list[dict]) -> DataLoader:
    return DataLoader(items, batch_size=3, collate_fn=collate)


def test_identity_is_plain_extraction_and_blocks_are_unit(module):
    plain = ground_descriptors(module, loader(queries()), progress=False)
    assert plain.shape == (4, 256)
    np.testing.assert_allclose(ground_descriptors(module, loader(queries()), progress=False, symmetries=(0,)), plain)
    joined = ground_descriptors(module, loader(queries()), progress=False, symmetries=DIHEDRAL)
    assert joined.shape == (4, 8 * 256)
    np.testing.assert_allclose(joined[:, :256] * np.sqrt(8), plain, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(np.linalg.norm(joined, axis=1), 1.0, rtol=1e-5)
    with pytest.raises(ValueError, match="symmetries"):
        ground_descriptors(module, loader(queries()), progress=False, symmetries=(0, 8))


class LayoutModule:
    """A stand-in with the module's extraction interface whose descriptors are fixed random mixtures of the
    layout (points per cell of a 4 x 4 grid and the image's brightness per quarter (2 x 2); tile
    brightness per cell), one mixture per side, as a trained model's are: not equivariant, so a turn of
    query and tile changes their score."""

    device = torch.device("cpu")

    def __init__(self) -> None:
        gen = torch.Generator().manual_seed(3)
        w_ground, w_aerial = torch.randn(16, 16, generator=gen), torch.randn(16, 16, generator=gen)
        w_image = torch.randn(4, 16, generator=gen)

        class Ground:
            def __call__(self, images, voxels):
                columns = F.adaptive_avg_pool2d(images.mean(1, keepdim=True), (2, 2)).flatten(1)  # [B, 4]
                return SimpleNamespace(descriptor=F.normalize(
                    grid_avg_pool(voxels, 4, 12.0) @ w_ground + columns @ w_image, dim=1))

        class Aerial:
            out_channels = 16

            def descriptors(self, tiles, maptypes):
                return {m: F.normalize(F.adaptive_avg_pool2d(tiles[m].mean(1, keepdim=True), 4).flatten(1) @ w_aerial,
                                       dim=1) for m in maptypes}

            def combine(self, per_type):
                return F.normalize(torch.stack(list(per_type.values())).mean(0), dim=1)

        self.ground, self.aerial = Ground(), Aerial()

    def eval(self):
        return self

    def voxelize(self, points):
        return voxelize(points, 1.0, ("ones",))

    def describe_ground(self, images, points, drop="none"):  # AGPlaceModule's, without the sensor drops
        assert drop == "none"
        return self.ground(images, self.voxelize(points))

    def describe_ground_drops(self, images, points, drops=("none",), failed_camera=None):  # as AGPlaceModule's
        return {d: self.describe_ground(images, points, d) for d in drops}


@pytest.mark.parametrize("bird_eye", [False, True])
@pytest.mark.parametrize("turn", [1, 6])
def test_turning_query_and_tile_together_keeps_the_score(turn, bird_eye):
    """Turn 6 mirrors: the query's image is mirrored with its cloud, and the extraction must mirror it back
    for the mirrored symmetries (dihedral_image) for the score to hold. A bird's-eye image (camera_view
    bev) is turned as a tile, quarter turns included."""
    toy, types = LayoutModule(), ("satellite", "roadmap")

    def scores(turned: int, symmetries, extract_bird_eye: bool = bird_eye) -> np.ndarray:
        q = ground_descriptors(toy, loader(queries(turn=turned, bird_eye=bird_eye)), progress=False,
                               symmetries=symmetries, bird_eye=extract_bird_eye)
        d = fuse_aerial(toy, aerial_descriptors(toy, loader(tiles(turn=turned)), types, progress=False,
                                                symmetries=symmetries), types)
        return q @ d.T

    np.testing.assert_allclose(scores(turn, DIHEDRAL), scores(0, DIHEDRAL), atol=1e-6)
    # without the symmetries the same turn changes the scores: the invariance comes from the group
    assert np.abs(scores(turn, (0,)) - scores(0, (0,))).max() > 1e-2
    # and a set that is not a group does not give it
    assert np.abs(scores(turn, (0, 1)) - scores(0, (0, 1))).max() > 1e-3
    if bird_eye:  # extraction that turns the raster as a camera image (mirrors only) loses the invariance
        assert np.abs(scores(turn, DIHEDRAL, False) - scores(0, DIHEDRAL, False)).max() > 1e-3


def test_map_types_fuse_per_symmetry(module):
    types = ("satellite", "roadmap")
    per_type = aerial_descriptors(module, loader(tiles()), types, progress=False, symmetries=(0, 3))
    fused = fuse_aerial(module, per_type, types)
    for j in range(2):
        block = module.aerial.combine({m: torch.from_numpy(per_type[m][:, 256 * j:256 * (j + 1)] * np.sqrt(2))
                                       for m in types}).numpy()
        np.testing.assert_allclose(fused[:, 256 * j:256 * (j + 1)] * np.sqrt(2), block, rtol=1e-5, atol=1e-6)
    with pytest.raises(ValueError, match="whole number"):
        fuse_aerial(module, {m: v[:, :300] for m, v in per_type.items()}, types)


def test_eval_tta_on_a_checkpoint(tiny_checkpoint, ag_tiny, tmp_path, capsys):
    base = ["--config", str(ROOT / "configs/synthtown.yaml"), "--ckpt", str(tiny_checkpoint), "--data.root",
            str(ag_tiny), "--data.image_short_side", "48", "--data.num_workers", "0", "--quiet", "--maptype", "both"]
    metrics = agp_eval.main([*base, "--tta", "dihedral", "--out", str(tmp_path / "tta")])
    assert metrics["test_time_symmetries"] == {"name": "dihedral", "symmetries": list(range(8))}
    saved = json.loads((tmp_path / "tta" / "metrics.json").read_text())
    assert saved["test_time_symmetries"]["name"] == "dihedral"
    assert "test-time symmetries: dihedral (8)" in (tmp_path / "tta" / "table.txt").read_text()
    with pytest.raises(SystemExit) as e:
        agp_eval.main([*base, "--tta", "dihedral", "--data.north_up", "false", "--data.augment_symmetry", "false",
                       "--out", str(tmp_path / "no")])
    assert e.value.code == 2 and "north-up" in capsys.readouterr().err
