"""The LiDAR-as-image baselines: the contract's ``points`` input, the spherical projection against a
brute-force reference, the false colour, RangeImageModel and PDPRModel, and each overlay config trained
and evaluated on synthtown tiny through train.py and eval.py."""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path

import matplotlib
import numpy as np
import pytest
import pytorch_lightning as pl
import torch
import torch.nn.functional as F
from torch import nn

import agplace.module
from agplace.contract import GroundOutput, ground_inputs, reads_sensors
from agplace.device_audit import DeviceAudit
from agplace.evaluation.report import sensors_note
from agplace.losses import PlainTripletLoss
from agplace.models import (
    AerialEncoder,
    AerialModel,
    ImageBackbone,
    PDPRModel,
    RangeImageModel,
    RangeProjection,
    build_ground_model,
)
from agplace.models.colormap import FalseColour, colormap_table
from agplace.models.range_image_model import adapt_input_channels
from agplace.module import AGPlaceModule
from agplace.sparse import voxelize

pytestmark = pytest.mark.usefixtures("one_thread")

ROOT = Path(__file__).resolve().parents[1]
CFG = str(ROOT / "configs/synthtown.yaml")
PROJ = RangeProjection(height=8, width=24, fov_up=10.0, fov_down=-20.0, max_range=30.0)


# --------------------------------------------------------------------------------- the projection
def reference_projection(clouds: list[np.ndarray], proj: RangeProjection) -> np.ndarray:
    """The range image [B, C, H, W] by a loop over the points, in float64: each pixel keeps its nearest
    point (the first one among equal ranges)."""
    h, w = proj.height, proj.width
    out = np.zeros((len(clouds), len(proj.channels), h, w))
    best = np.full((len(clouds), h, w), np.inf)
    for b, cloud in enumerate(clouds):
        for p in cloud:
            x, y, z = (float(v) for v in p[:3])
            r = math.sqrt(x * x + y * y + z * z)
            if not math.isfinite(r) or r == 0:
                continue
            el = math.degrees(math.asin(z / r))
            row = min(max(int(math.floor((proj.fov_up - el) / (proj.fov_up - proj.fov_down) * h)), 0), h - 1)
            col = int(math.floor(0.5 * (1 - math.atan2(y, x) / math.pi) * w)) % w
            if r < best[b, row, col]:
                best[b, row, col] = r
                values = {"range": min(r / proj.max_range, 1.0), "intensity": float(p[3]) if len(p) > 3 else 0.0}
                out[b, :, row, col] = [values[c] for c in proj.channels]
    return out


def centred_cloud(gen: np.random.Generator, n: int, proj: RangeProjection) -> np.ndarray:
    """n points at the centres of random pixels (so no rounding can move them), several to a pixel, plus
    points above and below the field of view; columns x, y, z, intensity."""
    row = gen.integers(0, proj.height, n)
    col = gen.integers(0, proj.width, n)
    row[:4], col[:4] = 2, 5  # one pixel hit four times
    d = (proj.fov_up - proj.fov_down) / proj.height
    el = np.radians(proj.fov_up - (row + 0.5) * d)
    el[-3:] = np.radians([proj.fov_up + 5.0, proj.fov_down - 5.0, proj.fov_down - 40.0])  # clamped rows
    az = math.pi * (1 - 2 * (col + 0.5) / proj.width)
    r = gen.uniform(1.0, 40.0, n)  # some beyond max_range: clipped to 1
    xyz = np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)], 1) * r[:, None]
    return np.column_stack([xyz, gen.uniform(0, 1, n)]).astype(np.float32)


def test_projection_matches_the_brute_force_reference():
    gen = np.random.default_rng(0)
    clouds = [centred_cloud(gen, 300, PROJ), (gen.normal(size=(500, 4)) * [9, 9, 3, 1]).astype(np.float32),
              np.zeros((0, 4), np.float32), centred_cloud(gen, 50, PROJ)[:, :3]]  # 3 columns: intensity 0
    clouds[1][:3] = [np.nan, 0, 0, 0], [0, 0, 0, 0.5], [1, 1, np.inf, 0]  # dropped: non-finite, the origin
    got = PROJ([torch.from_numpy(c) for c in clouds])
    assert got.shape == (4, 2, 8, 24) and got.dtype == torch.float32
    np.testing.assert_allclose(got.numpy(), reference_projection(clouds, PROJ), rtol=1e-5, atol=1e-6)
    assert (got[0, 0] > 0).sum() > 50 and not got[2].any() and not got[3, 1].any()
    # nearest wins: the pixel hit four times holds the smallest of their ranges
    r = np.linalg.norm(clouds[0][:4, :3], axis=1)
    assert got[0, 0, 2, 5].item() == pytest.approx(min(r.min() / 30.0, 1.0), rel=1e-6)
    # the same from float64 clouds and one cloud at a time
    alone = PROJ([torch.from_numpy(clouds[1]).double()])
    torch.testing.assert_close(alone[0], got[1])


def test_projection_conventions_and_channels():
    """+x is the centre column, +y (90 degrees to the left) a quarter turn to its left; row 0 the top."""
    proj = RangeProjection(height=4, width=8, fov_up=10.0, fov_down=-30.0, max_range=10.0, channels=("range",))
    pts = torch.tensor([[5.0, 0.0, 0.0], [0.0, 2.0, 0.0], [0.0, 0.0, 3.0], [-1.0, 0.0, -0.1]])
    img = proj([pts])[0, 0]
    assert img[1, 4] == pytest.approx(0.5) and img[1, 2] == pytest.approx(0.2)  # +x, +y (row 1: 0 to -10 deg)
    assert img[0, 4] == pytest.approx(0.3)  # straight up: clamped into row 0
    assert img[1, 0] == pytest.approx(math.hypot(1.0, 0.1) / 10)  # -x: the wrap-around column 0
    assert int((img > 0).sum()) == 4
    for bad, message in [(dict(fov_up=-30.0), "fov_up must be above"), (dict(channels=("depth",)), "channels"),
                         (dict(height=0), "positive integers"), (dict(max_range=0.0), "max_range")]:
        with pytest.raises(ValueError, match=message):
            RangeProjection(**{**dict(fov_up=10.0, fov_down=-30.0), **bad})
    with pytest.raises(ValueError, match="at least one cloud"):
        proj([])
    with pytest.raises(ValueError, match=r"cloud 1 must be \[N, >=3\]"):
        proj([pts, torch.zeros(4, 2)])


def test_false_colour_is_matplotlibs_jet_and_black_without_a_return():
    fc = FalseColour("jet")
    values = torch.tensor([[[0.0, 1.0, 0.5, 0.3]]])
    rgb = fc(values, torch.tensor([[[True, True, True, False]]]))
    jet = matplotlib.colormaps["jet"]
    assert rgb.shape == (1, 3, 1, 4)
    for i, v in enumerate([0.0, 1.0, 128 / 255]):  # 0.5 quantised to entry 128 of 256
        np.testing.assert_allclose(rgb[0, :, 0, i].numpy(), jet(v)[:3], atol=1e-6)
    assert not rgb[0, :, 0, 3].any()  # no return: black, which jet never is
    assert (colormap_table("jet").sum(1) > 0.4).all()
    with pytest.raises(ValueError, match="unknown matplotlib colormap"):
        FalseColour("no-such-map")


@pytest.mark.parametrize("channels", [1, 2])
def test_the_adapted_first_convolution_sees_equal_channels_as_a_grey_image(channels):
    torch.manual_seed(0)
    backbone = ImageBackbone(None, layers=1)
    rgb_conv = backbone.conv1
    grey = torch.randn(2, 1, 16, 16)
    adapt_input_channels(backbone, channels)
    assert backbone.conv1.in_channels == channels
    torch.testing.assert_close(backbone.conv1(grey.expand(-1, channels, -1, -1)), rgb_conv(grey.expand(-1, 3, -1, -1)))
    assert backbone(torch.randn(1, channels, 32, 32))[0].shape == (1, 64, 8, 8)
    with pytest.raises(ValueError, match=rf"images must be \[B, {channels}, H, W\]"):
        backbone(torch.randn(1, 3, 32, 32))


# --------------------------------------------------------------------------------- the models
def clouds(b: int, seed: int = 0, n: int = 3000) -> list[torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    return [torch.randn(n, 4, generator=g) * torch.tensor([7.0, 7.0, 1.5, 0.3]) + torch.tensor([0, 0, -1.0, 0.5])
            for _ in range(b)]


def small_backbone() -> ImageBackbone:
    return ImageBackbone(None, layers=2)


def range_model(**kw) -> RangeImageModel:
    torch.manual_seed(0)
    return RangeImageModel(small_backbone(), height=16, width=64, **kw)


def pdpr_model(**kw) -> PDPRModel:
    torch.manual_seed(0)
    return PDPRModel(small_backbone(), small_backbone(), height=16, width=64, **kw)


def images(b: int, seed: int = 0) -> torch.Tensor:
    return torch.randn(b, 3, 32, 32, generator=torch.Generator().manual_seed(seed))


def run(model: nn.Module, b: int = 3, pts: list[torch.Tensor] | None = None, imgs: torch.Tensor | None = None):
    pts = clouds(b) if pts is None else pts
    if isinstance(model, PDPRModel):
        return model(images(len(pts)) if imgs is None else imgs, pts)
    return model(pts)


@pytest.mark.parametrize("make", [range_model, pdpr_model])
def test_descriptor_shape_unit_norm_and_no_modal_embeddings(make):
    model = make()
    out = run(model)
    assert isinstance(out, GroundOutput) and out.emb_2d is None and out.emb_3d is None and out.emb_fuse is None
    assert out.descriptor.shape == (3, 256) and model.out_channels == 256
    torch.testing.assert_close(out.descriptor.norm(dim=1), torch.ones(3))


def test_pdpr_is_the_normalised_concatenation_of_two_unit_descriptors():
    model = pdpr_model().eval()
    pts, imgs = clouds(2), images(2)
    with torch.no_grad():
        d_image, d_depth = model.embeddings(imgs, pts)
        out = model(imgs, pts).descriptor
    assert d_image.shape == d_depth.shape == (2, 128)
    torch.testing.assert_close(d_image.norm(dim=1), torch.ones(2))
    torch.testing.assert_close(out, torch.cat([d_image, d_depth], 1) / math.sqrt(2))
    assert model.image_backbone is not model.depth_backbone
    with pytest.raises(ValueError, match="two backbones"):
        b = small_backbone()
        PDPRModel(b, b)
    with pytest.raises(ValueError, match="number of clouds"):
        model(images(3), pts)


@pytest.mark.parametrize("make", [range_model, pdpr_model])
def test_every_parameter_gets_a_gradient(make):
    model = make()
    out = run(model).descriptor
    (out * torch.randn(out.shape, generator=torch.Generator().manual_seed(1))).sum().backward()
    missing = [n for n, p in model.named_parameters() if p.grad is None]
    assert not missing, f"no gradient for {missing}"
    zero = [n for n, p in model.named_parameters() if not (torch.isfinite(p.grad).all() and p.grad.abs().sum() > 0)]
    assert not zero, f"zero or non-finite gradient for {zero}"


@pytest.mark.parametrize("make", [range_model, pdpr_model])
def test_empty_clouds_and_a_dropped_camera_are_valid_input(make):
    model = make().eval()
    pts = clouds(3)
    with_empty = [pts[0], torch.zeros(0, 4), pts[2]]
    with torch.no_grad():
        outs = [run(model, pts=with_empty), run(model, pts=[torch.zeros(0, 4)] * 3),
                run(model, pts=[p[:, :3] for p in pts])]  # 3-column clouds: the intensity channel is 0
        if isinstance(model, PDPRModel):
            outs.append(model(torch.zeros(3, 3, 32, 32), pts))
        for out in outs:
            assert out.descriptor.shape == (3, 256) and torch.isfinite(out.descriptor).all()
            torch.testing.assert_close(out.descriptor.norm(dim=1), torch.ones(3))
        # eval mode: an empty cloud does not change its neighbours' descriptors
        alone = run(model, pts=[pts[0], pts[2]], imgs=images(3)[[0, 2]]).descriptor
        torch.testing.assert_close(outs[0].descriptor[[0, 2]], alone, atol=1e-5, rtol=1e-5)
        assert not torch.allclose(outs[0].descriptor[1], run(model, pts=pts).descriptor[1])


def test_range_model_channels_follow_the_config():
    model = range_model(channels=("range",))
    assert model.backbone.conv1.in_channels == 1 and model.projection.channels == ("range",)
    assert run(model).descriptor.shape == (3, 256)
    assert range_model().backbone.conv1.in_channels == 2


# --------------------------------------------------------------------------------- the contract
class Recorder(nn.Module):
    """Reads images and points; records what it is given."""

    inputs = ("images", "points")
    out_channels = 256

    def __init__(self) -> None:
        super().__init__()
        self.head = nn.Linear(3, 256)
        self.seen: list[dict] = []

    def forward(self, images, points):
        self.seen.append({"images": images, "points": points})
        feats = torch.stack([p[:, :3].mean(0) if len(p) else p.new_zeros(3) for p in points]) + images.mean((2, 3))
        return GroundOutput(F.normalize(self.head(feats), dim=-1))


def _aerial() -> AerialModel:
    return AerialModel({"satellite": AerialEncoder(layers=3, out_dim=256)})


def test_points_are_fed_only_to_models_that_read_them(monkeypatch):
    assert "points" in agplace.contract.GROUND_INPUTS
    assert ground_inputs(range_model()) == ("points",) and ground_inputs(pdpr_model()) == ("images", "points")

    class ReadsPointsByName(nn.Module):
        def forward(self, points):
            return points

    assert ground_inputs(ReadsPointsByName()) == ("points",)
    rec = Recorder()
    module = AGPlaceModule(rec, _aerial(), PlainTripletLoss(), diagnostics=False)
    monkeypatch.setattr(agplace.module, "voxelize", lambda *a, **k: pytest.fail("a points model was voxelised"))
    pts, imgs = clouds(2, n=50), images(2)
    module.describe_ground(imgs, pts)
    assert [p is q or torch.equal(p, q) for p, q in zip(rec.seen[-1]["points"], pts)] == [True, True]
    module.describe_ground(imgs, pts, drop="lidar")
    assert [tuple(p.shape) for p in rec.seen[-1]["points"]] == [(0, 4), (0, 4)]
    assert torch.equal(rec.seen[-1]["images"], imgs)
    module.eval()
    outs = module.describe_ground_drops(imgs, pts, ("none", "image", "lidar"))
    assert not rec.seen[-2]["images"].any() and [len(p) for p in rec.seen[-1]["points"]] == [0, 0]
    assert set(outs) == {"none", "image", "lidar"}


def test_agplace_is_fed_images_and_voxels_only_and_unchanged():
    """AGPlace never reads points: describe_ground gives it exactly images and the voxels of the clouds, and
    its descriptors are bit for bit those of calling it directly."""
    torch.manual_seed(0)
    ground = build_ground_model(voxel_in_channels=1).eval()
    module = AGPlaceModule(ground, _aerial(), voxel_size=0.5, diagnostics=False).eval()
    calls = []
    forward = ground.forward
    ground.forward = lambda *a, **k: calls.append(sorted(k)) or forward(*a, **k)
    pts, imgs = clouds(2, n=400), images(2)
    with torch.no_grad():
        got = module.describe_ground(imgs, pts)
        direct = forward(images=imgs, voxels=voxelize(pts, 0.5, ("ones",)))
    assert calls == [["images", "voxels"]]
    for name in ("descriptor", "emb_2d", "emb_3d", "emb_fuse"):
        assert torch.equal(getattr(got, name), getattr(direct, name)), name


def _dm(ag_tiny: Path):
    from agplace.data import AGDataModule

    return AGDataModule(root=ag_tiny, maptypes=["satellite"], image_short_side=32, tile_resize=32, batch_size=4,
                        eval_batch_size=8, num_workers=0, north_up=True, crop_to_tile=True, camera_view="bev",
                        camera_height=1.65)


def test_pdpr_steps_and_evaluation_pass_the_device_audit(ag_tiny):
    """Training steps and a validation (the batch on the model's device, as Lightning moves it) and the
    evaluation's extraction (the clouds on the CPU, moved by describe_ground) mix no devices."""
    pl.seed_everything(0)
    module = AGPlaceModule(pdpr_model(), _aerial(), PlainTripletLoss(), sensor_dropout=0.5, diagnostics=False)
    from agplace.mining import HardNegativeMining

    module.mining = HardNegativeMining(n_candidates=20, refresh_every=8, n_negatives=2)
    audit = DeviceAudit()

    def wrap(hook):
        def hooked(*args, **kwargs):
            audit.on_device(module, *[a for a in args if isinstance(a, dict)])
            with audit:
                return hook(*args, **kwargs)
        return hooked

    for name in ("on_fit_start", "training_step", "validation_step"):
        setattr(module, name, wrap(getattr(module, name)))
    dm = _dm(ag_tiny)
    pl.Trainer(accelerator="cpu", max_steps=2, limit_val_batches=1, val_check_interval=2, logger=False,
               enable_checkpointing=False, enable_progress_bar=False, enable_model_summary=False,
               num_sanity_val_steps=0).fit(module, dm)
    assert module.last_eval is not None
    dm.setup("test")
    batch = next(iter(dm.test_dataloader()[0]))  # the test queries, as the evaluation loads them
    audit.on_device(module, batch["images"])
    with audit:
        module.eval()
        module.describe_ground_drops(batch["images"], batch["points"], ("none", "image", "lidar"))
    assert not audit.findings, "\n".join(map(str, audit.findings))
    assert audit.ops > 1000


# --------------------------------------------------------------------------------- the overlay configs
TINY = ["--data.image_short_side", "48", "--data.tile_resize", "64", "--data.batch_size", "4",
        "--data.num_workers", "0", "--model.miner.init_args.n_candidates", "50",
        "--model.symmetry_consistency", "null"]  # the hand-computed losses are one symmetry's


POINTS_OVERLAYS = ("lidar_range", "pdpr")
"""The overlays of configs/baselines/ whose models read the raw clouds, tested here (the others: tests/
test_baseline_configs.py)."""


@pytest.mark.parametrize("overlay", POINTS_OVERLAYS)
def test_overlay_trains_through_train_py_and_evaluates_through_eval_py(overlay, ag_tiny, tmp_path):
    import eval as agp_eval
    import train

    config = ["--config", CFG, "--config", str(ROOT / f"configs/baselines/{overlay}.yaml"), "--data.root",
              str(ag_tiny)]
    train.main(["fit", *config, *TINY, "--trainer.accelerator", "cpu", "--trainer.max_steps", "3",
                "--trainer.limit_val_batches", "0", "--trainer.enable_progress_bar", "false",
                "--trainer.log_every_n_steps", "1", "--trainer.default_root_dir", str(tmp_path),
                "--trainer.logger.init_args.save_dir", str(tmp_path)])
    rows = list(csv.DictReader(next(tmp_path.rglob("metrics.csv")).open()))
    steps = [r for r in rows if r.get("train/loss")]
    assert len(steps) == 3 and all(math.isfinite(float(r["train/loss"])) for r in steps)
    for r in steps:  # alpha 0: the MVMM is logged but not added; no modal terms (the models have none)
        total = float(r["train/triplet"]) + float(r["train/contrastive"])
        assert float(r["train/loss"]) == pytest.approx(total, rel=1e-5, abs=1e-6)
    assert "train/mvmm_g2d" not in rows[0] and "train/mvmm_g3d" not in rows[0]
    saved = next(tmp_path.rglob("config.yaml")).read_text()
    assert ("RangeImageModel" if overlay == "lidar_range" else "PDPRModel") in saved
    drops = ["none", "lidar"] if overlay == "lidar_range" else ["none", "image", "lidar"]
    out = tmp_path / "report"
    metrics = agp_eval.main([*config, "--ckpt", str(next(tmp_path.rglob("last.ckpt"))), "--drop", *drops,
                             "--embedding", "pca", "--examples", "2", "--out", str(out), "--quiet",
                             "--data.image_short_side", "48", "--data.tile_resize", "64", "--data.num_workers", "0"])
    assert [r["drop"] for r in metrics["results"]] == drops
    for r in metrics["results"]:
        rec = r["thresholds"]["25"]["recall"]
        assert 0 <= rec[1] <= rec[5] <= rec[10] <= 100
    assert json.loads((out / "metrics.json").read_text())["counts"]["queries"] > 0


@pytest.mark.gpu
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_projection_and_pdpr_on_cuda_match_the_cpu():
    """The projection on CUDA is the CPU's; a module on CUDA is given CPU clouds (as the evaluation's loader
    gives them) and describes them as on the CPU."""
    pts = clouds(3)
    torch.testing.assert_close(PROJ([p.cuda() for p in pts]).cpu(), PROJ(pts))
    model = pdpr_model().eval()
    module = AGPlaceModule(model, _aerial(), PlainTripletLoss(), diagnostics=False).eval()
    imgs = images(3)
    with torch.no_grad():
        cpu = module.describe_ground(imgs, pts).descriptor
        module.cuda()
        gpu = module.describe_ground(imgs.cuda(), pts).descriptor
    assert gpu.device.type == "cuda"
    torch.testing.assert_close(gpu.cpu(), cpu, atol=1e-3, rtol=1e-3)


def test_sensor_rows_of_points_models_count_the_points_as_the_lidar():
    """A model reading points reads the LiDAR: its LiDAR-failing description empties the clouds (not a copy
    of the full one), its camera-failing one is the full one when it has no camera; the table's note agrees."""
    assert reads_sensors(("points",)) == {"camera": False, "lidar": True}
    assert reads_sensors(("images", "points")) == {"camera": True, "lidar": True}
    assert sensors_note(("images", "points"), ("none", "image", "lidar")) is None
    assert "reads the LiDAR only" in sensors_note(("points",), ("none", "image", "lidar"))
    torch.manual_seed(0)
    module = AGPlaceModule(range_model(), _aerial(), PlainTripletLoss(), diagnostics=False).eval()
    pts, imgs = clouds(2, n=400), images(2)
    with torch.no_grad():
        outs = module.describe_ground_drops(imgs, pts, ("none", "image", "lidar"))
        empty = module.describe_ground(imgs, [p[:0] for p in pts])
    assert torch.equal(outs["image"].descriptor, outs["none"].descriptor)
    assert torch.equal(outs["lidar"].descriptor, empty.descriptor)
    assert not torch.equal(outs["lidar"].descriptor, outs["none"].descriptor)
