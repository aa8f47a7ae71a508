"""The single-modality baselines' parts (agplace.models.aggregators, agplace.models.single_modal): shapes and
unit norm, a gradient for every parameter, NetVLAD against a loop reference, the mixer's invariances, the
LiDAR model on empty clouds; the module's optimiser groups, sensor-dropout warning and descriptor-only loss
for them; the evaluation table's note for a model that reads one sensor."""

from __future__ import annotations

import logging

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from agplace.contract import GroundOutput, LossBatch
from agplace.evaluation.report import sensors_note
from agplace.losses import AGPlaceLoss, InfoNCELoss, MVMMLoss, TripletLoss
from agplace.models import (
    AerialEncoder,
    AerialModel,
    GeMLinear,
    ImageBackbone,
    ImageOnlyModel,
    LidarOnlyModel,
    MixVPR,
    NetVLAD,
    VoxelBackbone,
    drop_image,
)
from agplace.module import AGPlaceModule
from agplace.sparse import SparseTensor, voxelize

pytestmark = pytest.mark.usefixtures("one_thread")

FEATURES = ("ones", "position")


def gen(seed: int) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


def images(b: int, seed: int = 0, size: int = 64) -> torch.Tensor:
    return torch.randn(b, 3, size, size, generator=gen(seed))


def cloud(seed: int, n: int = 400) -> torch.Tensor:
    g = gen(seed)
    return torch.cat([torch.rand(n, 3, generator=g) * 10.0 - 5.0, torch.rand(n, 1, generator=g)], dim=1)


def aggregator(name: str, in_channels: int = 256) -> torch.nn.Module:
    return {"gem": lambda: GeMLinear(in_channels, 256),
            "netvlad": lambda: NetVLAD(in_channels, 256, clusters=4),
            "mixvpr": lambda: MixVPR(in_channels, 256, spatial_size=(4, 4), mix_depth=2)}[name]()


def image_model(name: str) -> ImageOnlyModel:
    torch.manual_seed(0)
    return ImageOnlyModel(ImageBackbone(None, layers=3), aggregator(name))


def lidar_model() -> LidarOnlyModel:
    torch.manual_seed(0)
    backbone = VoxelBackbone(in_channels=4, planes=(8, 16, 8, 8), layers=(1, 1, 1, 1), top_down=True,
                             top_down_levels=2, lateral_dim=16)
    return LidarOnlyModel(backbone, 256)


def vox(clouds: list[torch.Tensor]) -> SparseTensor:
    return voxelize(clouds, 1.0, FEATURES)


def assert_every_parameter_has_a_gradient(model: torch.nn.Module) -> None:
    missing = [n for n, p in model.named_parameters() if p.grad is None]
    assert not missing, f"no gradient for {missing}"
    bad = [n for n, p in model.named_parameters() if not (torch.isfinite(p.grad).all() and p.grad.abs().sum() > 0)]
    assert not bad, f"zero or non-finite gradient for {bad}"


# ----- image-only models ----------------------------------------------------------------------------------
@pytest.mark.parametrize("name", ["gem", "netvlad", "mixvpr"])
def test_image_model_descriptor_shape_unit_norm_and_gradients(name):
    model = image_model(name)
    assert model.inputs == ("images",) and model.out_channels == 256
    out = model(images(3))
    assert isinstance(out, GroundOutput) and out.emb_2d is None and out.emb_3d is None
    assert out.descriptor.shape == (3, 256)
    torch.testing.assert_close(out.descriptor.norm(dim=1), torch.ones(3))
    (out.descriptor * torch.randn(3, 256, generator=gen(1))).sum().backward()
    assert_every_parameter_has_a_gradient(model)


@pytest.mark.parametrize("name", ["gem", "netvlad", "mixvpr"])
def test_image_model_takes_a_failed_camera_and_items_stay_independent(name):
    model = image_model(name).eval()
    imgs = images(3)
    with torch.no_grad():
        blank = model(drop_image(imgs)).descriptor  # untrained, MixVPR's (zero biases) is exactly zero
        assert blank.shape == (3, 256) and torch.isfinite(blank).all() and bool((blank.norm(dim=1) <= 1 + 1e-5).all())
        torch.testing.assert_close(model(imgs).descriptor[1:], model(imgs[1:]).descriptor, atol=1e-5, rtol=1e-5)


def test_image_model_refuses_an_aggregator_of_another_width():
    with pytest.raises(ValueError, match="takes 128 channels but the image backbone gives 256: set the "
                                         "aggregator's init_args.in_channels to 256"):
        ImageOnlyModel(ImageBackbone(None, layers=3), GeMLinear(128, 256))


def test_gem_linear_is_gem_then_its_linear_layer():
    agg = GeMLinear(8, 8, p=2.0)  # equal widths: the linear layer is kept
    x = torch.rand(2, 8, 3, 5, generator=gen(0)) + 0.1
    gem = x.pow(2).mean((2, 3)).sqrt()
    torch.testing.assert_close(agg(x), gem @ agg.whiten.weight.T + agg.whiten.bias)


# ----- NetVLAD ----------------------------------------------------------------------------------------------
def netvlad_reference(agg: NetVLAD, x: torch.Tensor) -> np.ndarray:
    """The VLAD vector [B, K * C] by loops in float64 numpy from the module's parameters."""
    w = agg.assign.weight.detach().double().numpy()[:, :, 0, 0]  # [K, C]
    bias = agg.assign.bias.detach().double().numpy()
    cent = agg.centroids.detach().double().numpy()
    xs = x.detach().double().numpy()
    b, c, h, wd = xs.shape
    k = cent.shape[0]
    out = np.zeros((b, k * c))
    for n in range(b):
        v = np.zeros((k, c))
        for i in range(h):
            for j in range(wd):
                f = xs[n, :, i, j]
                f = f / max(np.linalg.norm(f), 1e-12)
                logits = w @ f + bias
                a = np.exp(logits - logits.max())
                a /= a.sum()
                for kk in range(k):
                    v[kk] += a[kk] * (f - cent[kk])
        v /= np.maximum(np.linalg.norm(v, axis=1, keepdims=True), 1e-12)
        flat = v.reshape(-1)
        out[n] = flat / max(np.linalg.norm(flat), 1e-12)
    return out


def test_netvlad_matches_a_loop_reference():
    torch.manual_seed(3)
    agg = NetVLAD(6, out_channels=5, clusters=3, alpha=2.0)
    with torch.no_grad():  # move w, b and c apart from their tied initialisation
        for p in agg.parameters():
            p.add_(0.3 * torch.randn(p.shape, generator=gen(4)))
    x = torch.randn(2, 6, 3, 4, generator=gen(5))
    ref = netvlad_reference(agg, x)
    np.testing.assert_allclose(agg.vlad(x).detach().double().numpy(), ref, rtol=1e-5, atol=1e-6)
    proj = ref @ agg.proj.weight.detach().double().numpy().T + agg.proj.bias.detach().double().numpy()
    np.testing.assert_allclose(agg(x).detach().double().numpy(), proj, rtol=1e-5, atol=1e-6)
    assert agg.vlad_channels == 18


def test_netvlad_initial_assignment_is_the_nearest_centroid():
    """w = 2 alpha c, b = -alpha |c|^2: for unit features the softmax is that of -alpha |x - c|^2."""
    agg = NetVLAD(16, clusters=5, alpha=50.0)
    c = agg.centroids.detach()
    x = (c[[3, 1]] + 0.05 * torch.randn(2, 16, generator=gen(0)))[:, :, None, None]  # [2, 16, 1, 1]
    a = agg.assign(F.normalize(x, dim=1)).flatten(1).softmax(1)
    assert a.argmax(1).tolist() == [3, 1] and bool((a.max(1).values > 0.9).all())


def test_netvlad_refuses_bad_settings():
    with pytest.raises(ValueError, match="at least one cluster"):
        NetVLAD(8, clusters=0)
    with pytest.raises(ValueError, match=r"expects a map of shape \[B, 8, H, W\]"):
        NetVLAD(8)(torch.zeros(1, 4, 2, 2))


# ----- MixVPR -----------------------------------------------------------------------------------------------
def test_mixvpr_shape_and_batch_independence():
    agg = MixVPR(16, out_channels=24, spatial_size=(3, 2), mix_depth=2, out_rows=3).eval()
    x = torch.randn(4, 16, 3, 2, generator=gen(0))
    out = agg(x)
    assert out.shape == (4, 24) and agg.channel_proj.out_features == 8 and agg.row_proj.out_features == 3
    torch.testing.assert_close(agg(x[2:]), out[2:])


def test_mixvpr_pools_a_larger_map_to_its_positions():
    """A map twice as large with each cell repeated 2 x 2 averages back to the small map: the same output."""
    agg = MixVPR(8, out_channels=16, spatial_size=(4, 4), mix_depth=2, out_rows=2)
    x = torch.randn(2, 8, 4, 4, generator=gen(1))
    big = x.repeat_interleave(2, dim=2).repeat_interleave(2, dim=3)
    torch.testing.assert_close(agg(big), agg(x))
    assert not torch.allclose(agg(x), agg(torch.randn(2, 8, 4, 4, generator=gen(2))))


def test_mixvpr_positions_are_told_apart_only_by_its_weights():
    """Permuting the map's positions and, alike, every position-indexed weight (the blocks' LayerNorm and
    MLPs, the row projection) leaves the output unchanged; permuting the positions alone changes it."""
    torch.manual_seed(0)
    agg = MixVPR(8, out_channels=16, spatial_size=(2, 3), mix_depth=2, mlp_ratio=2.0, out_rows=2)
    with torch.no_grad():
        for p in agg.parameters():  # no parameter left at a position-symmetric value (LayerNorm's 1 and 0)
            p.add_(0.1 * torch.randn(p.shape, generator=gen(7)))
    x = torch.randn(3, 8, 2, 3, generator=gen(3))
    perm = torch.randperm(6, generator=gen(4))
    xp = x.flatten(2)[:, :, perm].reshape(3, 8, 2, 3)
    moved = MixVPR(8, out_channels=16, spatial_size=(2, 3), mix_depth=2, mlp_ratio=2.0, out_rows=2)
    moved.load_state_dict(agg.state_dict())
    with torch.no_grad():
        for block in moved.mixer:
            norm, first, _, second = block.mix
            norm.weight.copy_(norm.weight[perm])
            norm.bias.copy_(norm.bias[perm])
            first.weight.copy_(first.weight[:, perm])
            second.weight.copy_(second.weight[perm])
            second.bias.copy_(second.bias[perm])
        moved.row_proj.weight.copy_(moved.row_proj.weight[:, perm])
    torch.testing.assert_close(moved(xp), agg(x), atol=1e-5, rtol=1e-5)
    assert not torch.allclose(agg(xp), agg(x), atol=1e-3)


def test_mixvpr_refuses_bad_settings():
    with pytest.raises(ValueError, match=r"out_channels \(250\) must be a multiple of out_rows \(4\)"):
        MixVPR(8, out_channels=250)
    with pytest.raises(ValueError, match="two positive sizes"):
        MixVPR(8, spatial_size=(4,))


# ----- LiDAR-only model -------------------------------------------------------------------------------------
def test_lidar_model_shape_unit_norm_and_gradients():
    model = lidar_model()
    assert model.inputs == ("voxels",) and model.out_channels == 256
    out = model(vox([cloud(0), cloud(1)]))
    assert out.descriptor.shape == (2, 256) and out.emb_2d is None and out.emb_3d is None
    torch.testing.assert_close(out.descriptor.norm(dim=1), torch.ones(2))
    (out.descriptor * torch.randn(2, 256, generator=gen(1))).sum().backward()
    assert_every_parameter_has_a_gradient(model)


def test_lidar_model_takes_empty_clouds():
    model = lidar_model()
    clouds = [cloud(0), torch.zeros(0, 4), cloud(2)]
    out = model(vox(clouds)).descriptor  # training mode: a batch with a failed LiDAR trains
    assert torch.isfinite(out).all()
    out.sum().backward()
    assert all(torch.isfinite(p.grad).all() for p in model.parameters() if p.grad is not None)
    model.eval()
    with torch.no_grad():
        out = model(vox(clouds)).descriptor
        torch.testing.assert_close(out.norm(dim=1), torch.ones(3))
        torch.testing.assert_close(out[[0, 2]], model(vox([cloud(0), cloud(2)])).descriptor, atol=1e-5, rtol=1e-5)
        empty = SparseTensor(torch.zeros(0, 4, dtype=torch.long), torch.zeros(0, 4), batch_size=2)
        none = model(empty).descriptor  # no voxels at all: the normalised bias of the projection, for each item
        torch.testing.assert_close(none, F.normalize(model.proj.bias, dim=0).expand(2, 256))
        torch.testing.assert_close(out[1], none[0])


# ----- the module with single-modality models ---------------------------------------------------------------
def small_aerial() -> AerialModel:
    return AerialModel({"satellite": AerialEncoder(layers=3, out_dim=256)})


def descriptor_only_loss() -> AGPlaceLoss:
    return AGPlaceLoss(MVMMLoss(), TripletLoss(), alpha=0.0, contrastive=InfoNCELoss())


def groups(module: AGPlaceModule) -> dict[str, tuple[float, set[int]]]:
    opt = module.configure_optimizers()
    return {g["name"]: (g["lr"], {id(p) for p in g["params"]}) for g in opt.param_groups}


def test_optimiser_groups_of_an_image_only_model():
    module = AGPlaceModule(image_model("gem"), small_aerial(), descriptor_only_loss(), lr_image=1e-4, lr_voxel=1e-3)
    g = groups(module)
    assert set(g) == {"image+fusion", "aerial"}
    assert g["image+fusion"] == (1e-4, {id(p) for p in module.ground.parameters()})


def test_optimiser_groups_of_a_lidar_only_model():
    """Its whole network, head included, trains at lr_voxel."""
    module = AGPlaceModule(lidar_model(), small_aerial(), descriptor_only_loss(), voxel_size=1.0,
                           voxel_features=FEATURES, lr_image=1e-4, lr_voxel=1e-3)
    g = groups(module)
    assert set(g) == {"voxel", "aerial"}
    assert g["voxel"] == (1e-3, {id(p) for p in module.ground.parameters()})


def test_sensor_dropout_on_a_single_sensor_model_is_warned_about(caplog):
    with caplog.at_level(logging.WARNING, logger="agplace.module"):
        AGPlaceModule(image_model("gem"), small_aerial(), descriptor_only_loss(), sensor_dropout=0.2)
    assert "reads only images" in caplog.text and "set model.sensor_dropout 0" in caplog.text
    caplog.clear()
    with caplog.at_level(logging.WARNING, logger="agplace.module"):
        AGPlaceModule(image_model("gem"), small_aerial(), descriptor_only_loss(), sensor_dropout=0.0)
    assert "sensor_dropout" not in caplog.text


def test_the_module_feeds_a_lidar_only_model_its_voxels_and_fails_its_lidar():
    module = AGPlaceModule(lidar_model(), small_aerial(), descriptor_only_loss(), voxel_size=1.0,
                           voxel_features=FEATURES).eval()
    imgs, points = images(2), [cloud(0), cloud(1)]
    with torch.no_grad():
        full = module.describe_ground(imgs, points).descriptor
        torch.testing.assert_close(module.describe_ground(torch.zeros_like(imgs), points).descriptor, full)
        blind = module.describe_ground(imgs, points, drop="lidar").descriptor
        drops = module.describe_ground_drops(imgs, points, ("lidar", "image", "none"))
    torch.testing.assert_close(blind, F.normalize(module.ground.proj.bias, dim=0).expand(2, 256))
    assert drops["image"] is drops["none"]  # the camera it never reads: described once, as "none"
    torch.testing.assert_close(drops["none"].descriptor, full)
    torch.testing.assert_close(drops["lidar"].descriptor, blind)


def test_the_descriptor_only_loss_takes_a_ground_output_without_modal_embeddings():
    b, k, c = 4, 2, 8
    desc = F.normalize(torch.randn(b, c, generator=gen(0)), dim=1)
    xy = torch.arange(b, dtype=torch.float64)[:, None] * torch.tensor([100.0, 0.0], dtype=torch.float64)
    neg_xy = (xy[:, None, :] + torch.tensor([0.0, 300.0], dtype=torch.float64)).expand(b, k, 2).clone()
    batch = LossBatch(GroundOutput(desc), xy, F.normalize(torch.randn(b, c, generator=gen(1)), dim=1),
                      F.normalize(torch.randn(b, k, c, generator=gen(2)), dim=2), neg_xy)
    out = descriptor_only_loss()(batch)
    assert "mvmm_g2d" not in out and "mvmm_g3d" not in out
    torch.testing.assert_close(out["loss"], out["triplet"] + out["contrastive"])


# ----- the evaluation table's note ---------------------------------------------------------------------------
def test_the_table_says_what_the_sensor_rows_mean_for_a_single_sensor_model():
    assert sensors_note(("images", "voxels"), ["none", "image", "lidar"]) is None
    camera = sensors_note(("images",), ["none", "image", "lidar"])
    assert "reads the camera only" in camera and "'LiDAR failing' rows equal them" in camera
    assert "'camera failing' gives it all-zero images" in camera
    lidar = sensors_note(("voxels",), ["none", "image"])
    assert "reads the LiDAR only" in lidar and "'camera failing' rows equal them" in lidar
    assert "empty clouds" not in lidar
