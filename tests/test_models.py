"""Image backbone, GeM, fusion manifold, stage 2, ground and aerial models: contracts and behaviour."""

from __future__ import annotations

import functools
import logging

import pytest
import torch
import torchvision
from torch import Tensor, nn

from agplace.models.aerial import AerialEncoder, AerialModel
from agplace.models.fusion import (
    AttentionUpdate,
    FusionManifold,
    MLPUpdate,
    ODEUpdate,
    ReLULinearField,
    StateUpdate,
    level_order,
)
from agplace.models.ground import GroundModel, GroundOutput, build_ground_model, drop_image, drop_lidar
from agplace.models.image_backbone import ImageBackbone
from agplace.models.pooling import GeM2d
from agplace.models.stage2 import Stage2
from agplace.models.voxel_backbone import VoxelBackbone
from agplace.sparse import SparseTensor, global_avg_pool, voxelize

PLANES = (16, 32, 64)  # reduced voxel widths where a test is about wiring
H, W = 64, 128
LOGGER = "agplace.models.image_backbone"


def cloud(seed: int, n: int = 800) -> Tensor:
    """A ground plane and a blob, float32 [n, 4] (x, y, z, reflectance) in metres."""
    gen = torch.Generator().manual_seed(seed)
    k = n // 2
    ground = torch.cat([torch.rand(k, 2, generator=gen) * 20 - 10, torch.full((k, 1), -1.7)], 1)
    blob = torch.randn(n - k, 3, generator=gen) * 2.0 + torch.tensor([3.0, -2.0, 0.5])
    return torch.cat([torch.cat([ground, blob]), torch.rand(n, 1, generator=gen)], 1)


def images(batch: int, seed: int = 0) -> Tensor:
    return torch.randn(batch, 3, H, W, generator=torch.Generator().manual_seed(seed))


def small_ground(fusion: bool = True, stage2: bool = True, update=ODEUpdate, **kwargs) -> GroundModel:
    img, vox = ImageBackbone(), VoxelBackbone(planes=PLANES)
    fm = functools.partial(FusionManifold, update=update) if fusion else None
    return GroundModel(img, vox, fm, Stage2 if stage2 else None, **kwargs)


def backward_all(out: GroundOutput) -> None:
    gen = torch.Generator().manual_seed(1)
    loss = sum((t * torch.randn(t.shape, generator=gen)).sum() for t in vars(out).values())
    loss.backward()


def assert_all_grads(model: nn.Module) -> None:
    missing = [n for n, p in model.named_parameters() if p.requires_grad and p.grad is None]
    assert not missing, f"no gradient for {missing}"
    bad = [n for n, p in model.named_parameters() if p.grad is not None and not torch.isfinite(p.grad).all()]
    assert not bad, f"non-finite gradient for {bad}"
    zero = [n for n, p in model.named_parameters() if p.grad is not None and not p.grad.abs().sum() > 0]
    assert not zero, f"all-zero gradient for {zero}"


# ----- image backbone ------------------------------------------------------------------------------
def test_image_backbone_levels():
    net = ImageBackbone()
    assert net.level_channels == (64, 128, 256) and net.out_channels == 256 and not hasattr(net, "layer4")
    maps = net(images(2))
    assert [tuple(m.shape) for m in maps] == [(2, 64, 16, 32), (2, 128, 8, 16), (2, 256, 4, 8)]
    assert all(m.dtype == torch.float32 for m in maps)
    deep = ImageBackbone(layers=4)
    assert deep.level_channels == (64, 128, 256, 512) and deep(images(1))[-1].shape == (1, 512, 2, 4)
    with pytest.raises(ValueError, match="images must be"):
        net(torch.zeros(2, 1, H, W))


def test_random_init_is_logged_once(caplog):
    with caplog.at_level(logging.INFO, logger=LOGGER):
        net = ImageBackbone(weights=None)
        net(images(1))
    random_msgs = [r for r in caplog.records if r.name == LOGGER and "random initialisation" in r.message]
    assert len(random_msgs) == 1 and net.weights_source == "random"


def test_weights_file_round_trip(tmp_path):
    src = ImageBackbone()
    path = tmp_path / "backbone.pth"
    torch.save(src.state_dict(), path)
    dst = ImageBackbone(weights=path)
    assert dst.weights_source == str(path)
    for (name, a), b in zip(src.state_dict().items(), dst.state_dict().values()):
        assert torch.equal(a, b), name
    # A whole torchvision ResNet-18 state dict loads too (fc and the unused layer4 are ignored).
    resnet = torchvision.models.resnet18(weights=None)
    full = tmp_path / "resnet18.pth"
    torch.save(resnet.state_dict(), full)
    cut = ImageBackbone(weights=str(full))
    assert torch.equal(cut.layer3[1].conv2.weight, resnet.layer3[1].conv2.weight)
    deep = ImageBackbone(weights=full, layers=4)
    assert torch.equal(deep.layer4[0].conv1.weight, resnet.layer4[0].conv1.weight)


def test_wrong_weights_files_give_clear_errors(tmp_path):
    with pytest.raises(FileNotFoundError, match="nothere.pth"):
        ImageBackbone(weights=tmp_path / "nothere.pth")
    other = tmp_path / "linear.pth"
    torch.save(nn.Linear(3, 4).state_dict(), other)
    with pytest.raises(ValueError, match="linear.pth.*does not match"):
        ImageBackbone(weights=other)
    garbage = tmp_path / "garbage.pth"
    garbage.write_bytes(b"not a checkpoint")
    with pytest.raises(ValueError, match="garbage.pth"):
        ImageBackbone(weights=garbage)
    state = ImageBackbone().state_dict()
    state["conv1.weight"] = torch.zeros(64, 3, 3, 3)
    shapes = tmp_path / "shapes.pth"
    torch.save(state, shapes)
    with pytest.raises(ValueError, match="shapes.pth"):
        ImageBackbone(weights=shapes)


# ----- GeM -----------------------------------------------------------------------------------------
def test_gem2d():
    x = torch.rand(2, 8, 5, 7) + 0.1
    torch.testing.assert_close(GeM2d(8, p=1.0)(x), x.mean(dim=(2, 3)))
    gem = GeM2d(8, out_channels=4)
    assert gem.out_channels == 4 and GeM2d(8).out_channels == 8
    y = gem(x)
    assert y.shape == (2, 4)
    y.sum().backward()
    assert gem.p.grad is not None and torch.isfinite(gem.p.grad)
    assert torch.isfinite(GeM2d(8)(torch.zeros(1, 8, 2, 2))).all()  # eps clamp: all-zero map is fine
    with pytest.raises(ValueError, match="GeM2d expects x"):
        gem(torch.zeros(2, 6, 5, 7))


# ----- fusion manifold -----------------------------------------------------------------------------
def test_euler_step_01_equals_ten_explicit_steps():
    torch.manual_seed(0)
    ode = ODEUpdate(32)  # defaults: Euler, step 0.1, t in [0, 1]
    state = torch.randn(4, 32)
    by_hand = state.clone()
    for _ in range(10):
        by_hand = by_hand + 0.1 * ode.field(None, by_hand)
    torch.testing.assert_close(ode(state, None), by_hand, atol=1e-6, rtol=1e-6)
    assert not torch.allclose(by_hand, state)  # the field is not trivially zero


def test_ode_keeps_distinct_inputs_distinct():
    """Theorem 1: different initial states give different end states (and equal ones equal)."""
    torch.manual_seed(0)
    ode = ODEUpdate(16)
    a = torch.randn(1, 16)
    b = a + 1e-3 * torch.randn(1, 16)
    out = ode(torch.cat([a, b, a]), None)
    assert not torch.allclose(out[0], out[1], atol=1e-7, rtol=0) and torch.equal(out[0], out[2])
    with torch.no_grad():
        many = ode(torch.randn(64, 16), None)
    dist = torch.cdist(many, many) + torch.eye(64)
    assert float(dist.min()) > 0


def test_ode_solver_options():
    torch.manual_seed(0)
    state = torch.randn(3, 8, requires_grad=True)
    direct = ODEUpdate(8, method="rk4", step_size=0.05)
    adjoint = ODEUpdate(8, method="rk4", step_size=0.05, adjoint=True)
    adjoint.load_state_dict(direct.state_dict())
    grads = []
    for ode in (direct, adjoint):
        out = ode(state, None)
        g_state, g_w = torch.autograd.grad(out.pow(2).sum(), [state, ode.field.linear.weight])
        grads.append((out.detach(), g_state, g_w))
    for a, b in zip(*grads):
        torch.testing.assert_close(a, b, atol=1e-4, rtol=1e-4)
    adaptive = ODEUpdate(8, method="dopri5", rtol=1e-6, atol=1e-6)
    adaptive.load_state_dict(direct.state_dict())
    torch.testing.assert_close(adaptive(state, None).detach(), grads[0][0], atol=1e-3, rtol=1e-3)
    assert isinstance(direct.field, ReLULinearField)
    with pytest.raises(ValueError, match="unknown ODE method"):
        ODEUpdate(8, method="leapfrog")
    with pytest.raises(ValueError, match="direction"):
        level_order(3, "sideways")


class Doubling(StateUpdate):
    """A state update that records its inputs and returns 2 * state."""

    def __init__(self, dim: int) -> None:
        super().__init__()
        self.starts: list[Tensor] = []

    def forward(self, state: Tensor, charts: Tensor) -> Tensor:
        self.starts.append(state)
        return 2 * state


def level_maps(batch: int = 2) -> tuple[list[Tensor], list[SparseTensor]]:
    vox = VoxelBackbone(planes=PLANES)(voxelize([cloud(i) for i in range(batch)], 0.5))
    maps_2d = [torch.randn(batch, c, 8 // 2**i, 16 // 2**i) for i, c in enumerate((8, 16, 24))]
    return maps_2d, vox.levels


def test_fusion_follows_eqs_4_to_6():
    torch.manual_seed(0)
    maps_2d, maps_3d = level_maps()
    fm = FusionManifold((8, 16, 24), PLANES, update=Doubling, dim=24)
    assert isinstance(fm.charts_2d[2], nn.Identity) and isinstance(fm.charts_3d[0], nn.Linear)
    with torch.no_grad():
        e_fuse = fm(maps_2d, maps_3d)
        momenta = [
            fm.charts_2d[k](maps_2d[k].mean(dim=(2, 3))) + fm.charts_3d[k](global_avg_pool(maps_3d[k]))
            for k in range(3)
        ]
    gamma = 2 * momenta[2]  # top level: gamma(0) = m^L
    gamma = 2 * (momenta[1] + gamma)  # below: gamma(0) = m^l + gamma^(l+1)(T)
    gamma = 2 * (momenta[0] + gamma)
    torch.testing.assert_close(e_fuse, gamma)
    torch.testing.assert_close(fm.updates[1].starts[0], momenta[1] + 2 * momenta[2])
    with pytest.raises(ValueError, match=r"maps_2d\[1\]"):
        fm([maps_2d[0], maps_2d[0], maps_2d[2]], maps_3d)


def test_direction_sets_the_level_order():
    maps_2d, maps_3d = level_maps()
    for direction, expected in (("last_to_first", [2, 1, 0]), ("first_to_last", [0, 1, 2])):
        fm = FusionManifold((8, 16, 24), PLANES, dim=24, direction=direction)
        assert list(fm.order) == expected
        calls: list[int] = []
        for level, update in enumerate(fm.updates):
            update.register_forward_hook(lambda mod, inp, out, level=level, calls=calls: calls.append(level))
        assert fm(maps_2d, maps_3d).shape == (2, 24)
        assert calls == expected


@pytest.mark.parametrize("update", [MLPUpdate, AttentionUpdate, ODEUpdate])
def test_state_updates_run_and_learn(update):
    torch.manual_seed(0)
    maps_2d, maps_3d = level_maps()
    fm = FusionManifold((8, 16, 24), PLANES, update=update, dim=24)
    out = fm(maps_2d, maps_3d)
    assert out.shape == (2, 24) and torch.isfinite(out).all()
    out.pow(2).sum().backward()
    assert_all_grads(fm)


def test_fusion_accepts_one_module_per_level():
    modules = [MLPUpdate(24), AttentionUpdate(24, heads=2), ODEUpdate(24)]
    fm = FusionManifold((8, 16, 24), PLANES, update=modules, dim=24)
    assert list(fm.updates) == modules
    with pytest.raises(ValueError, match="2 modules for 3 levels"):
        FusionManifold((8, 16, 24), PLANES, update=modules[:2], dim=24)
    with pytest.raises(TypeError, match="factory"):
        FusionManifold((8, 16, 24), PLANES, update=MLPUpdate(24), dim=24)


# ----- stage 2 -------------------------------------------------------------------------------------
def test_stage2_injects_e_fuse():
    torch.manual_seed(0)
    vox = VoxelBackbone(planes=PLANES)(voxelize([cloud(0), cloud(1)], 0.5))
    map_2d = torch.randn(2, 32, 4, 8)
    s2 = Stage2(32, PLANES[-1], fusion_dim=24, out_dim=20).eval()
    e1 = torch.randn(2, 24)
    a2, a3 = s2(map_2d, vox.final, e1)
    b2, b3 = s2(map_2d, vox.final, e1 + 1)
    assert a2.shape == a3.shape == (2, 20)
    assert not torch.allclose(a2, b2) and not torch.allclose(a3, b3)
    with pytest.raises(ValueError, match="needs e_fuse"):
        s2(map_2d, vox.final)
    plain = Stage2(32, PLANES[-1], fusion_dim=None, out_dim=20)
    assert plain.psi_2d is None and plain(map_2d, vox.final)[0].shape == (2, 20)
    with pytest.raises(ValueError, match="cannot inject"):
        plain(map_2d, vox.final, e1)


# ----- ground model --------------------------------------------------------------------------------
def test_ground_model_shapes_and_gradients():
    torch.manual_seed(0)
    model = small_ground()
    out = model(images(2), voxelize([cloud(0), cloud(1)], 0.5))
    for name, t in vars(out).items():
        assert t.shape == (2, 256) and t.dtype == torch.float32, name
        torch.testing.assert_close(t.norm(dim=1), torch.ones(2), msg=name)
    assert not model.voxel_backbone.pool.p.requires_grad  # unused beside stage 2, hence frozen
    backward_all(out)
    assert_all_grads(model)


def test_ground_model_descriptor_is_eq_12():
    torch.manual_seed(0)
    model = small_ground(normalize=False).eval()
    imgs, vox = images(2), voxelize([cloud(0), cloud(1)], 0.5)
    with torch.no_grad():
        out = model(imgs, vox)
        maps = model.image_backbone(imgs)
        v = model.voxel_backbone(vox)
        e_fuse = nn.functional.normalize(model.fusion(maps, v.levels), dim=-1)
        e_2d, e_3d = model.stage2(maps[-1], v.final, e_fuse)
    torch.testing.assert_close(out.emb_fuse, e_fuse)
    torch.testing.assert_close(out.descriptor, 1.0 * e_fuse + 0.1 * (e_2d + e_3d))


@pytest.mark.parametrize("fusion,stage2", [pytest.param(False, True, marks=pytest.mark.slow),
                                           pytest.param(True, False, marks=pytest.mark.slow), (False, False)])
def test_ablations_give_256_d_descriptors(fusion, stage2):
    torch.manual_seed(0)
    model = small_ground(fusion=fusion, stage2=stage2)
    out = model(images(2), voxelize([cloud(0), cloud(1)], 0.5))
    assert all(t.shape == (2, 256) and torch.isfinite(t).all() for t in vars(out).values())
    if not fusion:  # descriptor = lambda' (e'_2D + e'_3D); emb_fuse = their mean: the same direction
        torch.testing.assert_close(out.descriptor, out.emb_fuse)
    if fusion and not stage2:  # descriptor = lambda_fuse e_fuse
        torch.testing.assert_close(out.descriptor, out.emb_fuse)
    backward_all(out)
    assert_all_grads(model)


def test_the_ground_model_builds_its_stages_from_the_backbones_widths():
    """Stage 1 and stage 2 get the backbones' widths and the embedding width from the ground model (a config
    states none of them); without stage 1, stage 2 is built without the charts that inject e_fuse."""
    img, vox = ImageBackbone(), VoxelBackbone(planes=PLANES)
    model = GroundModel(img, vox, FusionManifold, Stage2, embedding_dim=96)
    assert model.fusion.channels_2d == tuple(img.level_channels) and model.fusion.channels_3d == PLANES
    assert model.fusion.dim == 96 == model.stage2.fusion_dim == model.stage2.out_dim == model.out_channels
    assert (model.stage2.channels_2d, model.stage2.channels_3d) == (img.out_channels, PLANES[-1])
    plain = GroundModel(img, vox, None, Stage2)
    assert plain.stage2.fusion_dim is None and not plain.stage2.injects
    e = plain(images(2), voxelize([cloud(0), cloud(1)], 0.5))
    assert e.descriptor.shape == (2, 256)
    model = GroundModel(img, vox, FusionManifold, None)
    with pytest.raises(ValueError, match="voxels.batch_size"):
        model(images(3), voxelize([cloud(0), cloud(1)], 0.5))
    with pytest.raises(ValueError, match=r"in_channels is 1: set model.ground.init_args.voxel_backbone.init_args."
                                         r"in_channels to 4"):
        model.check_voxel_input(0.5, ("ones", "position"))
    model.check_voxel_input(0.5, ("ones",))


@pytest.mark.parametrize("fusion,stage2", [pytest.param(True, True, marks=pytest.mark.slow),
                                           pytest.param(False, True, marks=pytest.mark.slow), (True, False)])
def test_camera_only_view_equals_a_forward_without_lidar(fusion, stage2):
    """forward_with_camera_only (eval mode) gives forward(x) and forward(images, drop_lidar(voxels)); in
    training mode the full view keeps forward's voxel batch statistics and both views carry gradients."""
    torch.manual_seed(0)
    model = small_ground(fusion=fusion, stage2=stage2).eval()
    imgs, vox = images(3), voxelize([cloud(0), cloud(1), cloud(2)], 0.5)
    with torch.no_grad():
        full, camera = model.forward_with_camera_only(imgs, vox)
        ref_full, ref_camera = model(imgs, vox), model(imgs, drop_lidar(vox))
    for name in vars(full):
        torch.testing.assert_close(getattr(full, name), getattr(ref_full, name), msg=name)
        torch.testing.assert_close(getattr(camera, name), getattr(ref_camera, name), msg=name)
    assert (camera.emb_3d - full.emb_3d).abs().max() > 1e-3  # the LiDAR mattered (seeded, untrained)
    model.train()
    full, camera = model.forward_with_camera_only(imgs, vox)
    (full.descriptor.sum() + (camera.descriptor * torch.randn_like(camera.descriptor)).sum()).backward()
    assert model.image_backbone.conv1.weight.grad.abs().sum() > 0
    with pytest.raises(ValueError, match="voxels.batch_size"):
        model.forward_with_camera_only(images(2), vox)


def test_ground_model_survives_sensor_failure():
    torch.manual_seed(0)
    model = small_ground().eval()
    imgs, vox = images(2), voxelize([cloud(0), cloud(1)], 0.5)
    no_lidar = drop_lidar(vox)
    assert len(no_lidar) == 0 and no_lidar.batch_size == 2 and no_lidar.num_channels == vox.num_channels
    assert torch.equal(drop_image(imgs), torch.zeros_like(imgs))
    with torch.no_grad():
        full = model(imgs, vox)
        for out in (model(drop_image(imgs), vox), model(imgs, no_lidar)):
            assert all(t.shape == (2, 256) and torch.isfinite(t).all() for t in vars(out).values())
            assert not torch.allclose(out.descriptor, full.descriptor)


def test_one_empty_cloud_in_a_batch():
    torch.manual_seed(0)
    model = small_ground()
    imgs = images(3)
    batch = voxelize([cloud(0), torch.zeros(0, 4), cloud(2)], 0.5)
    out = model(imgs, batch)  # training mode: BatchNorm over the voxels that exist
    assert all(torch.isfinite(t).all() for t in vars(out).values())
    backward_all(out)
    assert_all_grads(model)
    model.eval()
    with torch.no_grad():
        with_empty = model(imgs, batch)
        without = model(imgs[[0, 2]], voxelize([cloud(0), cloud(2)], 0.5))
    for name in vars(with_empty):
        torch.testing.assert_close(getattr(with_empty, name)[[0, 2]], getattr(without, name), msg=name)


def test_paper_size_ground_model():
    torch.manual_seed(0)
    model = build_ground_model()
    assert model.fusion.channels_2d == model.fusion.channels_3d == (64, 128, 256)
    assert model.fusion.order == (2, 1, 0) and model.fusion.dim == 256
    assert model.stage2.channels_2d == model.stage2.channels_3d == model.stage2.out_dim == 256
    ode = model.fusion.updates[0]
    assert (ode.method, ode.step_size, ode.t_end) == ("euler", 0.1, 1.0)
    assert (model.lambda_fuse, model.lambda_modal) == (1.0, 0.1)
    out = model.eval()(images(2), voxelize([cloud(0), cloud(1)], 0.5))
    assert out.descriptor.shape == (2, 256) and torch.isfinite(out.descriptor).all()


def test_ground_model_from_config():
    jsonargparse = pytest.importorskip("jsonargparse")
    parser = jsonargparse.ArgumentParser()
    parser.add_argument("--model", type=GroundModel)
    config = {
        "model": {
            "class_path": "agplace.models.ground.GroundModel",
            "init_args": {
                "image_backbone": {"class_path": "agplace.models.image_backbone.ImageBackbone"},
                "voxel_backbone": {
                    "class_path": "agplace.models.voxel_backbone.VoxelBackbone",
                    "init_args": {"planes": list(PLANES)},
                },
                "fusion": {
                    "class_path": "agplace.models.fusion.FusionManifold",
                    "init_args": {
                        "update": {
                            "class_path": "agplace.models.fusion.AttentionUpdate",
                            "init_args": {"heads": 8},
                        },
                        "direction": "first_to_last",
                    },
                },
                "stage2": {"class_path": "agplace.models.stage2.Stage2"},
            },
        }
    }
    instantiate = getattr(parser, "instantiate", None) or parser.instantiate_classes
    model = instantiate(parser.parse_object(config)).model
    assert isinstance(model, GroundModel) and model.fusion.order == (0, 1, 2)
    assert all(isinstance(u, AttentionUpdate) for u in model.fusion.updates)
    assert model.fusion.updates[0].attn.num_heads == 8
    assert model.fusion.channels_3d == PLANES and model.stage2.channels_3d == PLANES[-1]  # from the backbone
    # a width is the ground model's to give: a config that states one is refused, naming it
    config["model"]["init_args"]["stage2"]["init_args"] = {"channels_3d": 64}
    with pytest.raises((jsonargparse.ArgumentError, SystemExit)):
        parser.parse_object(config)


# ----- aerial model --------------------------------------------------------------------------------
def test_aerial_model_is_unit_norm_and_fuses_by_mean():
    torch.manual_seed(0)
    model = AerialModel({"satellite": AerialEncoder(), "roadmap": AerialEncoder()}).eval()
    assert model.out_channels == 256 and model.maptypes == ("satellite", "roadmap")
    tiles = {"satellite": torch.randn(3, 3, 64, 64), "roadmap": torch.randn(3, 3, 64, 64)}
    with torch.no_grad():
        fused = model(tiles)
        sat = model(tiles, maptypes=["satellite"])
        road = model.encoders["roadmap"](tiles["roadmap"])
    for d in (fused, sat, road):
        assert d.shape == (3, 256)
        torch.testing.assert_close(d.norm(dim=1), torch.ones(3))
    torch.testing.assert_close(sat, model.encoders["satellite"](tiles["satellite"]))
    torch.testing.assert_close(fused, nn.functional.normalize((sat + road) / 2, dim=-1))
    with pytest.raises(ValueError, match="no entry for map types"):
        model({"satellite": tiles["satellite"]})
    with pytest.raises(ValueError, match="no aerial encoder"):
        model(tiles, maptypes=["hybrid"])


def test_aerial_encoder_options_and_gradients():
    torch.manual_seed(0)
    enc = AerialEncoder(layers=4, out_dim=128)
    assert enc.backbone.out_channels == 512 and enc.out_channels == 128
    assert [type(m) for m in enc.mlp] == [nn.Linear, nn.LayerNorm, nn.ReLU, nn.Linear]
    model = AerialModel({"satellite": enc})
    out = model({"satellite": torch.randn(2, 3, 64, 64)})
    assert out.shape == (2, 128)
    (out * torch.randn(2, 128)).sum().backward()
    assert_all_grads(model)
    with pytest.raises(ValueError, match="same out_channels"):
        AerialModel({"satellite": enc, "roadmap": AerialEncoder()})


def test_ground_model_under_cpu_autocast():
    """Mixed precision: the sparse convs run in float32 inside autocast, the rest in bfloat16."""
    from agplace.models import build_ground_model
    from agplace.sparse import voxelize

    torch.manual_seed(0)
    model = build_ground_model()
    images = torch.randn(2, 3, 64, 128)
    clouds = [torch.randn(500, 4) * torch.tensor([10.0, 10.0, 2.0, 1.0]) for _ in range(2)]
    with torch.autocast("cpu", dtype=torch.bfloat16):
        out = model(images, voxelize(clouds, 0.5))
        out.descriptor.float().sum().backward()
    assert out.descriptor.shape == (2, 256) and torch.isfinite(out.descriptor.float()).all()
    assert all(p.grad is None or torch.isfinite(p.grad).all() for p in model.parameters())
