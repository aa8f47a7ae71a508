"""Devices, mixed precision and per-rank seeding.

On any machine: the device audit (agplace.device_audit) flags the operations that would mix the CPU and
the GPU, finds none in a training step, a validation and the miner's refresh, and finds a user's miner
that indexes CPU positions with indices on the model's device; a batch on another device than the module
fails with our message; bf16-mixed and 16-mixed fits run through training steps and a validation on the
CPU; the sparse convolutions are exact under autocast; the ODE state, the sparse pooling and the losses
are computed in float32 at least; DDP ranks seed their own draws and resume their own states. With a
CUDA device: a training step, a validation, the miner's refresh and the sparse conv on CUDA match the CPU,
and 16-mixed trains on it.
"""

from __future__ import annotations

import functools
import logging
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import pytorch_lightning as pl
import torch
import torch.nn.functional as F
from pytorch_lightning.plugins.precision import MixedPrecision
from torch import nn

from agplace.contract import GroundOutput
from agplace.data import AGDataModule
from agplace.device_audit import DeviceAudit
from agplace.digest import state_digest
from agplace.losses import AGPlaceLoss, InfoNCELoss, MVMMLoss, TripletLoss
from agplace.mining import HardNegativeMiner, HardNegativeMining, rank_seed
from agplace.models import (
    AerialEncoder,
    AerialModel,
    FusionManifold,
    GroundModel,
    ImageBackbone,
    Stage2,
    VoxelBackbone,
)
from agplace.models.fusion import ODEUpdate
from agplace.module import AGPlaceModule
from agplace.precision import at_least_float32, float32_fields
from agplace.resume import apply_training_state
from agplace.sparse import (
    SparseConv3d,
    SparseConvTranspose3d,
    SparseTensor,
    gem_pool,
    global_avg_pool,
    grid_avg_pool,
    voxelize,
)

pytestmark = pytest.mark.usefixtures("one_thread")
CUDA = pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
HERE = str(Path(__file__).resolve().parent)


def _module(seed: int = 0, miner: HardNegativeMining | None = None, camera_only: float = 0.3) -> AGPlaceModule:
    """The demo recipe, narrow, with every branch of the step on: sensor dropout, the camera-only term,
    near negatives, refreshes of the mining cache during the run, InfoNCE and the modal terms."""
    torch.manual_seed(seed)
    ground = GroundModel(ImageBackbone(), VoxelBackbone(4, planes=(16, 32, 64)),
                         FusionManifold, Stage2, embedding_dim=64)
    aerial = AerialModel({"satellite": AerialEncoder(out_dim=64), "roadmap": AerialEncoder(out_dim=64)})
    loss = AGPlaceLoss(MVMMLoss(), TripletLoss(), contrastive=InfoNCELoss(), modal_beta=0.5)
    miner = miner or HardNegativeMining(n_candidates=24, refresh_every=6, n_negatives=2, n_near=1)
    return AGPlaceModule(ground, aerial, loss, miner, voxel_features=("ones", "position"), voxel_size=1.0,
                         lr_image=3e-4, lr_aerial=3e-4, lr_voxel=1e-3, sensor_dropout=0.5,
                         camera_only_weight=camera_only)


def _dm(ag_tiny: Path, px: int = 32) -> AGDataModule:
    return AGDataModule(str(ag_tiny), image_short_side=px, tile_crop=256, tile_resize=px, batch_size=6,
                        eval_batch_size=32, num_workers=0, val_ratio=0.3, north_up=True, crop_to_tile=True,
                        grid_downsample=1.0, cache_tiles=True)


def _trainer(**kw) -> pl.Trainer:
    kw.setdefault("accelerator", "cpu")
    return pl.Trainer(logger=False, enable_checkpointing=False, num_sanity_val_steps=0, enable_progress_bar=False,
                      enable_model_summary=False, **kw)


class Steps(pl.Callback):
    """Each training step's output (loss, terms, descriptor dtypes) and each validation's recall."""

    def __init__(self) -> None:
        self.steps: list[dict] = []
        self.recalls: list[dict] = []

    def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx) -> None:
        self.steps.append({"loss": outputs["loss"].detach(), "terms": dict(outputs["terms"]),
                           "ground": outputs["ground"], "negatives": outputs["negatives"]})

    def on_validation_end(self, trainer, pl_module) -> None:
        if pl_module.last_eval is not None:
            self.recalls.append(pl_module.last_eval["recall"])


# --------------------------------------------------------------------------------- the device audit
def _toy_step(desc: torch.Tensor, device: torch.device) -> list:
    """Every pattern the audit knows, one per line (this file is audited: packages=(HERE,))."""
    xy = torch.as_tensor(np.zeros((10, 2)))  # CPU positions
    idx = desc.argsort(dim=1)[:, :2]  # indices on the model's device
    out = [xy[idx]]  # 1: CPU tensor indexed with device indices (the training step's old bug)
    out.append(xy[idx.cpu()].to(desc.device))  # fine
    out.append(torch.cat([desc, torch.zeros(desc.shape[0], 3)], 1))  # 2: cat of device and CPU
    out.append(torch.cat([desc, torch.zeros(desc.shape[0], 3, device=desc.device)], 1))  # fine
    gen = torch.Generator().manual_seed(0)
    out.append(torch.rand(4, generator=gen, device=device))  # 3: CPU generator for a device tensor
    out.append(desc.numpy())  # 4: numpy of a device tensor
    mask = torch.rand(desc.shape[0], generator=gen) < 0.5  # a CPU draw: fine
    masked = desc.clone()
    masked[mask] = 0.0  # fine: CUDA takes CPU indices
    out.append(masked * torch.tensor(2.0))  # fine: a CPU scalar
    out.append(torch.cdist(desc, torch.randn(3, desc.shape[1])))  # 5: cdist of device and CPU
    return out


def test_audit_flags_what_would_fail_on_a_gpu():
    lin = nn.Linear(4, 4)
    lin._device = torch.device("cpu")  # as a LightningModule's: its device object is followed
    desc = torch.randn(5, 4)
    with DeviceAudit(packages=(HERE,)) as audit:
        audit.on_device(lin, desc)
        _toy_step(desc, lin._device)
    ops = [f.op for f in audit.findings]
    assert ops == ["__getitem__", "cat", "rand", "numpy", "cdist"], "\n".join(map(str, audit.findings))
    assert all("test_device.py" in f.where and "_toy_step" in f.where for f in audit.findings)
    # what it follows: a tagged tensor's device object, .cpu(), factories
    with DeviceAudit(packages=(HERE,)) as audit:
        audit.on_device(desc)
        a = torch.zeros(2, device=desc.device)
        b = desc.cpu()
        c = torch.arange(3)
        d = b.to(desc.device)
    assert [audit.tag(t) for t in (a, b, c, d)] == ["device", "host", "host", "device"]
    assert not audit.findings


class _CPUIndexingMiner:
    """A user's miner with the bug the training step once had: CPU positions indexed with indices derived
    from the descriptors, which live on the model's device."""

    def __init__(self, db_xy) -> None:
        self.db_xy = torch.as_tensor(db_xy)  # CPU
        self.candidate_indices = None

    def mine(self, query_desc, query_xy):
        order = query_desc.argsort(dim=1)[:, :2]  # on the model's device
        self.last_xy = self.db_xy[order]  # the bug: CPU positions indexed with device indices
        far = torch.cdist(query_xy, self.db_xy).topk(2, dim=1).indices  # the two farthest tiles, on the CPU
        return far.to(query_desc.device)

    def state_dict(self):
        return {}

    def load_state_dict(self, state):
        pass


class _CPUIndexingMining:
    def build(self, db_xy, embed):
        return _CPUIndexingMiner(db_xy)


def _audit_fit(module: AGPlaceModule, dm: AGDataModule, audit: DeviceAudit, **trainer_kw) -> None:
    """Fit with on_fit_start, training_step, validation_step and on_validation_epoch_end run under
    ``audit``, the module's parameters, buffers and device, and each batch, tagged as on the model's
    device."""
    def wrap(hook):
        @functools.wraps(hook)
        def run(*args, **kwargs):
            audit.on_device(module, *[a for a in args if isinstance(a, dict)])
            with audit:
                return hook(*args, **kwargs)
        return run

    for name in ("on_fit_start", "training_step", "validation_step", "on_validation_epoch_end"):
        setattr(module, name, wrap(getattr(module, name)))
    _trainer(**trainer_kw).fit(module, dm)


def test_training_and_validation_steps_pass_the_audit(ag_tiny):
    pl.seed_everything(0)
    module = _module()
    audit = DeviceAudit()
    _audit_fit(module, _dm(ag_tiny), audit, max_steps=3, limit_val_batches=1, val_check_interval=3)
    assert not audit.findings, "\n".join(map(str, audit.findings))
    assert audit.ops > 10_000  # it followed the whole step: voxelisation, sparse convs, mining, losses
    assert module.miner.n_refreshes >= 2 and module.last_eval is not None
    # the tensors the steps keep: the positions on the CPU, the mining cache on the model's device
    assert audit.tag(module._train_xy) == "host" and audit.tag(module.miner.db_xy) == "host"
    assert audit.tag(module.miner.candidate_desc) == "device"


def test_audit_finds_a_miner_indexing_cpu_positions_with_device_indices(ag_tiny):
    pl.seed_everything(0)
    module = _module(miner=_CPUIndexingMining(), camera_only=0.0)
    audit = DeviceAudit(packages=("agplace", HERE))
    _audit_fit(module, _dm(ag_tiny), audit, max_steps=1, limit_val_batches=0)
    assert [(f.op, f.where.split(":")[0]) for f in audit.findings] == [("__getitem__", "tests/test_device.py")], \
        "\n".join(map(str, audit.findings))
    assert "mine" in audit.findings[0].where


class _ToyGround(nn.Module):  # agplace.contract.GroundNetwork
    out_channels = 8

    def __init__(self) -> None:
        super().__init__()
        self.head = nn.Linear(3, 8)

    def forward(self, images: torch.Tensor) -> GroundOutput:
        return GroundOutput(F.normalize(self.head(images.mean((2, 3))), dim=-1))


class _ToyAerial(nn.Module):  # agplace.contract.AerialNetwork
    out_channels = 8
    maptypes = ("satellite",)

    def __init__(self) -> None:
        super().__init__()
        self.head = nn.Linear(3, 8)

    def descriptors(self, tiles, maptypes=None):
        return {"satellite": F.normalize(self.head(tiles["satellite"].mean((2, 3))), dim=-1)}

    def combine(self, per_type):
        return per_type["satellite"]

    def forward(self, tiles):
        return self.combine(self.descriptors(tiles))


def _batch(device: str = "cpu") -> dict:
    return {"images": torch.zeros(2, 3, 8, 8, device=device), "points": [torch.zeros(5, 4), torch.zeros(3, 4)],
            "tiles": {"satellite": torch.zeros(2, 3, 8, 8, device=device)},
            "xy": torch.zeros(2, 2, dtype=torch.float64, device=device), "index": torch.arange(2, device=device)}


def test_a_batch_on_another_device_than_the_module_fails_with_our_message():
    module = AGPlaceModule(_ToyGround(), _ToyAerial(), diagnostics=False)
    meta = _batch("meta")
    with pytest.raises(RuntimeError, match=r"training_step: batch\['images'\] is on meta but the module is on cpu"):
        module.training_step(meta, 0)
    with pytest.raises(RuntimeError, match=r"validation_step: batch\['images'\] is on meta"):
        module.validation_step(meta, 0, 0)
    with pytest.raises(RuntimeError, match=r"batch\['tiles'\]\['satellite'\] is on meta"):
        module.validation_step(dict(_batch(), tiles={"satellite": meta["tiles"]["satellite"]}), 0, 1)
    with pytest.raises(RuntimeError, match=r"test_step: batch\['xy'\] is on meta"):
        module.test_step(dict(_batch(), xy=meta["xy"]), 0, 0)
    module.validation_step(_batch(), 0, 0)  # a batch on the module's device (clouds on the CPU) passes
    assert len(module._val[0]) == 1


# --------------------------------------------------------------------------------- mixed precision
def _fit_mixed(ag_tiny: Path, n_steps: int = 3, px: int = 32, **precision) -> tuple:
    """(module, Steps, trainer, weight digest before) of a seeded fit of ``n_steps`` and a validation."""
    pl.seed_everything(0)
    module, steps = _module(), Steps()
    before = state_digest(module, buffers=False)
    trainer = _trainer(max_steps=n_steps, limit_val_batches=1, val_check_interval=n_steps, callbacks=[steps],
                       **precision)
    trainer.fit(module, _dm(ag_tiny, px))
    return module, steps, trainer, before


def _check_mixed_fit(module, steps, before, half_descriptors: bool = True, n_steps: int = 3) -> None:
    assert len(steps.steps) == n_steps and steps.recalls and all(np.isfinite(v) for v in steps.recalls[-1].values())
    for s in steps.steps:
        assert torch.isfinite(s["loss"]) and s["loss"].dtype == torch.float32
        # the losses run in float32 (agplace.precision), whatever the autocast dtype of the descriptors
        assert all(v.dtype == torch.float32 and torch.isfinite(v) for v in s["terms"].values()), s["terms"]
        assert "contrastive_camera" in s["terms"] and "contrastive_3d" in s["terms"]
    if half_descriptors:  # CPU autocast: F.normalize keeps the dtype (CUDA's runs its norm in float32)
        assert any(s["negatives"].dtype in (torch.bfloat16, torch.float16) for s in steps.steps)
    assert all(torch.isfinite(p).all() for p in module.parameters())
    assert state_digest(module, buffers=False) != before  # the optimiser stepped


@pytest.mark.slow  # a minute or more on 2 cores: `make test-all` runs it
def test_bf16_mixed_trains_and_validates_on_the_cpu(ag_tiny):
    module, steps, _, before = _fit_mixed(ag_tiny, precision="bf16-mixed")
    _check_mixed_fit(module, steps, before)


@pytest.mark.slow  # float16 convolution backward on the CPU is a slow fallback; bf16-mixed is the fast CPU test: `make test-all` runs it
def test_16_mixed_trains_and_validates_on_the_cpu(ag_tiny):
    """Lightning turns ``precision='16-mixed'`` on the CPU into bf16-mixed; its plugin, given directly, runs
    float16 autocast and the gradient scaler on the CPU. At a scale of 1024 no step is skipped for inf/NaN
    gradients (at the default 65536 the scaler halves it in the first steps, as it is meant to, before
    settling). Two steps on 16 px inputs: torch's float16 convolution backward on the CPU is a slow
    fallback (15 s a step at 32 px)."""
    scaler = torch.amp.GradScaler("cpu", init_scale=1024.0)
    module, steps, _, before = _fit_mixed(ag_tiny, 2, 16,
                                                plugins=[MixedPrecision("16-mixed", "cpu", scaler=scaler)])
    _check_mixed_fit(module, steps, before, n_steps=2)
    assert any(s["negatives"].dtype == torch.float16 for s in steps.steps)
    assert scaler.get_scale() == 1024.0


@pytest.mark.gpu
@CUDA
def test_16_mixed_trains_and_validates_on_cuda(ag_tiny):
    module, steps, trainer, before = _fit_mixed(ag_tiny, accelerator="gpu", devices=1, precision="16-mixed")
    _check_mixed_fit(module, steps, before, half_descriptors=False)
    assert trainer.precision_plugin.scaler is not None and steps.steps[0]["ground"].device.type == "cuda"


def _clouds(n: int = 2, points: int = 400, seed: int = 0) -> list[torch.Tensor]:
    gen = torch.Generator().manual_seed(seed)
    return [torch.randn(points, 4, generator=gen) * torch.tensor([6.0, 6.0, 2.0, 1.0]) for _ in range(n)]


@pytest.mark.parametrize("dtype", [torch.bfloat16, torch.float16])
def test_sparse_convs_are_exact_under_autocast(dtype):
    """Every sparse conv (kernel 1, submanifold 3 and 5, strided, transposed) gives under autocast the very
    float32 result and gradients it gives without it."""
    torch.manual_seed(0)
    x = voxelize(_clouds(), 0.5, ("ones", "position"))
    convs = [SparseConv3d(4, 8, 5), SparseConv3d(8, 8, 1), SparseConv3d(8, 16, 2, stride=2), SparseConv3d(16, 16, 3)]
    up = SparseConvTranspose3d(16, 8)

    def run(autocast: bool):
        feats = x.feats.clone().requires_grad_(True)
        h = x.replace_feats(feats)
        with torch.autocast("cpu", dtype=dtype, enabled=autocast):
            outs = []
            for conv in convs:
                h = conv(h)
                outs.append(h.feats)
            outs.append(up(h, x.replace_feats(outs[1])).feats)  # back onto the input's sites
        loss = sum((o.float() * torch.linspace(-1, 1, o.shape[1])).sum() for o in outs)
        grads = torch.autograd.grad(loss, [feats, *[c.weight for c in convs], up.weight])
        return outs, grads

    (ref, ref_grads), (amp, amp_grads) = run(False), run(True)
    for a, b in zip(amp, ref):
        assert a.dtype == torch.float32 and torch.equal(a, b)
    for a, b in zip(amp_grads, ref_grads):
        assert torch.equal(a, b)


def test_sparse_pooling_is_computed_in_float32_at_least():
    """70,000 voxels of one item: their count and sum overflow float16 (65,504); the means stay exact."""
    n = 70_000
    coords = torch.zeros(n, 4, dtype=torch.long)
    coords[:, 1] = torch.arange(n) % 250
    coords[:, 2] = torch.arange(n) // 250
    x = SparseTensor(coords, torch.ones(n, 2, dtype=torch.float16), batch_size=1)
    assert global_avg_pool(x).dtype == torch.float16 and torch.equal(global_avg_pool(x), torch.ones(1, 2).half())
    assert torch.equal(gem_pool(x, 3.0), torch.ones(1, 2).half())
    assert torch.equal(grid_avg_pool(x, 1, 1000.0), torch.ones(1, 2).half())
    x32 = x.replace_feats(x.feats.float())
    assert global_avg_pool(x32).dtype == torch.float32  # float32 in, float32 out, the same arithmetic


def test_ode_state_and_losses_run_in_float32_under_autocast():
    torch.manual_seed(0)
    ode = ODEUpdate(16)
    state = torch.randn(4, 16)
    ref = ode(state)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        amp = ode(state.bfloat16())
    assert amp.dtype == torch.float32 and torch.allclose(amp, ref, atol=0.05)
    assert ode(state) is not state and torch.equal(ode(state), ref)  # float32: unchanged
    # the module's cast of the loss inputs: identity on float32, float32 for half precision
    t32, t16 = torch.randn(3), torch.randn(3).half()
    assert at_least_float32(t32) is t32 and at_least_float32(t16).dtype == torch.float32
    out = GroundOutput(t16[None], emb_2d=t32[None])
    cast = float32_fields(out)
    assert cast.descriptor.dtype == torch.float32 and cast.emb_2d is out.emb_2d and cast.emb_3d is None
    full = GroundOutput(t32[None])
    assert float32_fields(full) is full
    # why: a distance computed as sqrt(|x|^2 + |y|^2 - 2 x.y) in half precision cannot resolve nearby unit
    # descriptors (the MVMM's positive pairs): in bfloat16 a distance of 0.05 comes out as 0 or twice as
    # large; the same rounded descriptors cast to float32 give it to 1e-5
    from agplace.losses import pairwise_distances

    x = F.normalize(torch.randn(4, 64), dim=-1)
    y = F.normalize(x + 0.05 / 8 * torch.randn(4, 64), dim=-1)
    for dtype, worst in ((torch.bfloat16, 0.02), (torch.float16, 0.002)):
        xh, yh = x.to(dtype), y.to(dtype)
        ref = torch.cdist(xh.double(), yh.double()).diagonal()
        assert (pairwise_distances(xh, yh).diagonal().double() - ref).abs().max() > worst
        cast = pairwise_distances(at_least_float32(xh), at_least_float32(yh)).diagonal().double()
        assert (cast - ref).abs().max() < 1e-5


# --------------------------------------------------------------------------------- DDP: per-rank seeds
def test_rank_seed_keeps_rank_zero_and_separates_the_others():
    assert [rank_seed(s, 0) for s in (0, 1, 7, 2**40)] == [0, 1, 7, 2**40]
    seeds = {(s, r): rank_seed(s, r) for s in range(4) for r in range(4)}
    low32 = {v % 2**32 for v in seeds.values()}  # torch's CPU generator reads the low 32 bits
    assert len(low32) == len(seeds)
    assert rank_seed(0, 1) == rank_seed(0, 1)  # deterministic
    with pytest.raises(ValueError, match="rank"):
        rank_seed(0, -1)


class _Embed:
    def __init__(self, n: int) -> None:
        self.table = torch.randn(n, 8, generator=torch.Generator().manual_seed(5))

    def __call__(self, idx):
        return self.table[idx]


def test_miner_of_rank_zero_draws_as_today_and_other_ranks_their_own():
    gen = np.random.default_rng(0)
    xy = np.cumsum(gen.normal(size=(300, 2)) * 5, axis=0)
    factory = HardNegativeMining(n_candidates=40, refresh_every=10**6, n_negatives=3, seed=3)
    today = HardNegativeMiner(xy, _Embed(300), n_candidates=40, refresh_every=10**6, n_negatives=3, seed=3)
    q = torch.as_tensor(xy[:6])
    desc = torch.randn(6, 8, generator=torch.Generator().manual_seed(1))
    rank0, rank1 = factory.build(xy, _Embed(300)), factory.build(xy, _Embed(300), rank=1)
    expect = today.mine(desc, q)
    assert torch.equal(rank0.mine(desc, q), expect)
    assert torch.equal(rank0.candidate_indices, torch.randperm(300, generator=torch.Generator().manual_seed(3))[:40])
    assert torch.equal(factory.build(xy, _Embed(300), rank=0).mine(desc, q), expect)
    rank1.mine(desc, q)
    assert not torch.equal(rank1.candidate_indices, rank0.candidate_indices)
    assert rank1.rank == 1 and rank0.rank == 0


def _fit_data(xy) -> SimpleNamespace:
    """A data module of agplace.contract.TrainingData with training positions ``xy`` and nothing else."""
    return SimpleNamespace(train_xy=xy, train_tiles=None, grid_tiles=None, grid_xy=None, loader_workers=0,
                           grid_negatives=0)


def test_module_gives_the_factory_its_rank_and_seeds_sensor_dropout_per_rank(caplog):
    module = AGPlaceModule(_ToyGround(), _ToyAerial(), diagnostics=False, sensor_dropout=0.5)
    seen = []

    class WithRank:
        def build(self, db_xy, embed, rank=0):
            seen.append(rank)
            return HardNegativeMiner(db_xy, embed, rank=rank)

    class WithoutRank:
        def build(self, db_xy, embed):
            return HardNegativeMiner(db_xy, embed)

    xy = np.cumsum(np.ones((30, 2)) * 5, axis=0)
    for rank in (0, 1):
        module._trainer = SimpleNamespace(global_rank=rank, world_size=2, datamodule=_fit_data(xy))
        module.mining = WithRank()
        module.on_fit_start()
        assert seen[-1] == rank
        gen = torch.Generator().manual_seed(rank_seed(1, rank))
        assert torch.equal(module._sensor_gen.get_state(), gen.get_state())
    module.mining = WithoutRank()
    module._trainer = SimpleNamespace(global_rank=0, world_size=2, datamodule=_fit_data(xy))
    with caplog.at_level(logging.WARNING, logger="agplace.mining"):
        module.on_fit_start()
    assert "takes no rank" in caplog.text
    module._trainer = None


def test_a_built_miner_must_meet_the_miner_protocol():
    """A factory whose miner lacks a member of agplace.mining.Miner (here candidate_indices) is refused at
    the start of fit, naming the class and the protocol; with the member it is taken as it is."""
    module = AGPlaceModule(_ToyGround(), _ToyAerial(), diagnostics=False)
    xy = np.cumsum(np.ones((30, 2)) * 5, axis=0)
    module._trainer = SimpleNamespace(global_rank=0, world_size=1, datamodule=_fit_data(xy))

    class NoCache:
        def mine(self, query_desc, query_xy):
            return torch.zeros(len(query_desc), 2, dtype=torch.long)

        def state_dict(self):
            return {}

        def load_state_dict(self, state):
            pass

    class Factory:
        def __init__(self, miner):
            self.miner = miner

        def build(self, db_xy, embed):
            return self.miner

    module.mining = Factory(NoCache())
    with pytest.raises(TypeError, match="NoCache, which lacks .*candidate_indices"):
        module.on_fit_start()
    ok = NoCache()
    ok.candidate_indices = None
    module.mining = Factory(ok)
    module.on_fit_start()
    assert module.miner is ok
    module._trainer = None


def test_resume_gives_each_rank_its_own_state(caplog):
    def fake(rank: int):
        xy = np.cumsum(np.ones((30, 2)) * 5, axis=0)
        return SimpleNamespace(global_rank=rank, miner=HardNegativeMiner(xy, _Embed(30), rank=rank),
                               _sensor_gen=torch.Generator().manual_seed(rank_seed(1, rank)))

    saved = []
    for rank in (0, 1):
        m = fake(rank)
        torch.rand(3, generator=m._sensor_gen)  # advance the streams
        m.miner.refresh()
        saved.append({"miner": m.miner.state_dict(), "sensor_generator": m._sensor_gen.get_state(), "rng": None})
    state = {**saved[0], "ranks": saved}
    for rank in (0, 1):
        m = fake(rank)
        apply_training_state(m, state)
        assert torch.equal(m.miner.candidate_indices, saved[rank]["miner"]["candidate_indices"])
        assert torch.equal(m._sensor_gen.get_state(), saved[rank]["sensor_generator"])
    # a single-process checkpoint resumed on two processes: rank 1 keeps its own fresh streams
    m = fake(1)
    fresh = m._sensor_gen.get_state()
    with caplog.at_level(logging.WARNING, logger="agplace.resume"):
        apply_training_state(m, saved[0])
    assert m.miner.candidate_indices is None and torch.equal(m._sensor_gen.get_state(), fresh)
    assert "no training state of rank 1" in caplog.text


# --------------------------------------------------------------------------------- on a CUDA device
@pytest.fixture
def exact_cuda():
    """No TF32 in cuDNN convolutions or matmuls while comparing with the CPU."""
    old = torch.backends.cudnn.allow_tf32, torch.backends.cuda.matmul.allow_tf32
    torch.backends.cudnn.allow_tf32 = torch.backends.cuda.matmul.allow_tf32 = False
    yield
    torch.backends.cudnn.allow_tf32, torch.backends.cuda.matmul.allow_tf32 = old


def _one_step(ag_tiny: Path, accelerator: str) -> tuple[AGPlaceModule, Steps]:
    """One training step and a validation; the cache holds 8 tiles and a query takes 8 negatives, so the
    negatives do not depend on rounding in the descriptors' ranking (all far cached tiles, then seeded
    fills), and the CPU and CUDA steps see the same tiles."""
    pl.seed_everything(0)
    module, steps = _module(miner=HardNegativeMining(n_candidates=8, refresh_every=100, n_negatives=8, n_near=1)), \
        Steps()
    _trainer(accelerator=accelerator, devices=1, max_steps=1, limit_val_batches=1, val_check_interval=1,
             callbacks=[steps]).fit(module, _dm(ag_tiny))
    return module, steps


@pytest.mark.gpu
@CUDA
def test_training_step_and_validation_on_cuda_match_the_cpu(ag_tiny, exact_cuda):
    cpu, cpu_steps = _one_step(ag_tiny, "cpu")
    gpu, gpu_steps = _one_step(ag_tiny, "gpu")
    assert gpu_steps.steps[0]["ground"].device.type == "cuda"  # (Lightning moves the module back at the end)
    assert torch.equal(gpu.miner.candidate_indices, cpu.miner.candidate_indices)  # CPU draws, same cache
    a, b = gpu_steps.steps[0], cpu_steps.steps[0]
    torch.testing.assert_close(a["loss"].cpu(), b["loss"], rtol=1e-3, atol=1e-4)
    for k in b["terms"]:
        torch.testing.assert_close(a["terms"][k].cpu(), b["terms"][k], rtol=1e-3, atol=1e-4, msg=k)
    for key in ("queries", "database"):
        np.testing.assert_allclose(gpu.last_eval[key], cpu.last_eval[key], atol=2e-3)
    n = len(cpu.last_eval["queries"])
    for k, v in cpu.last_eval["recall"].items():
        assert abs(gpu.last_eval["recall"][k] - v) <= 2 * 100.0 / n  # at most two near-ties flip
    torch.testing.assert_close(gpu.miner.candidate_desc.cpu(), cpu.miner.candidate_desc, rtol=1e-3, atol=1e-4)
    assert gpu.miner.candidate_desc.device.type == "cuda" and gpu.miner.state_dict()["candidate_desc"].is_cpu


@pytest.mark.gpu
@CUDA
def test_miner_refresh_and_mining_on_cuda_match_the_cpu():
    gen = np.random.default_rng(0)
    xy = np.cumsum(gen.normal(size=(300, 2)) * 5, axis=0)
    table = torch.randn(300, 16, generator=torch.Generator().manual_seed(5))
    desc = torch.randn(12, 16, generator=torch.Generator().manual_seed(1))
    q = torch.as_tensor(xy[:12])
    kw = dict(n_candidates=50, refresh_every=12, n_negatives=4, n_near=2, seed=3)
    cpu = HardNegativeMiner(xy, lambda i: table[i], **kw)
    gpu = HardNegativeMiner(xy, lambda i: table[i].cuda(), **kw)
    for _ in range(3):  # mines, refreshes, mines again
        a, b = gpu.mine(desc.cuda(), q), cpu.mine(desc, q)
        assert a.device.type == "cuda" and torch.equal(a.cpu(), b)
        assert torch.equal(gpu.candidate_indices, cpu.candidate_indices)
    assert gpu.n_refreshes == cpu.n_refreshes == 3


@pytest.mark.gpu
@CUDA
def test_sparse_conv_forward_and_backward_on_cuda_match_the_cpu(exact_cuda):
    torch.manual_seed(0)
    convs = [SparseConv3d(4, 8, 5), SparseConv3d(8, 16, 2, stride=2), SparseConv3d(16, 16, 3), SparseConv3d(16, 8, 1)]

    def run(device: str, autocast: bool = False):
        x = voxelize(_clouds(), 0.5, ("ones", "position"), device=device)
        feats = x.feats.clone().requires_grad_(True)
        h = x.replace_feats(feats)
        with torch.autocast("cuda", dtype=torch.float16, enabled=autocast and device == "cuda"):
            for conv in convs:
                h = conv.to(device)(h)
        (h.feats.float() * torch.linspace(-1, 1, h.num_channels, device=device)).sum().backward()
        return x.coords.cpu(), h.feats.detach().cpu(), feats.grad.cpu(), [c.weight.grad.cpu() for c in convs]

    ref = run("cpu")
    for c in convs:
        c.weight.grad = None
    for autocast in (False, True):
        got = run("cuda", autocast)
        for c in convs:
            c.to("cpu").weight.grad = None
        assert torch.equal(got[0], ref[0])
        torch.testing.assert_close(got[1], ref[1], rtol=1e-4, atol=1e-5)
        torch.testing.assert_close(got[2], ref[2], rtol=1e-4, atol=1e-5)
        for g, r in zip(got[3], ref[3]):
            torch.testing.assert_close(g, r, rtol=1e-4, atol=1e-4)

