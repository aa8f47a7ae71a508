"""Training resumes exactly: a run resumed from an epoch-end checkpoint ends with the weights and losses of
the uninterrupted run (CPU), in a narrow module and with the demo config itself killed and resumed through
train.py (0 and 2 loader workers); what a mid-epoch resume does; the miner's and the training order's state."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import pytorch_lightning as pl
import torch
from helpers.resume_probe import Killed, StepLosses
from pytorch_lightning.callbacks import ModelCheckpoint

from agplace.checkpoint_io import load_checkpoint
from agplace.data import AGDataModule
from agplace.data.shuffle import KeyedShuffle
from agplace.losses import AGPlaceLoss, InfoNCELoss, MVMMLoss, TripletLoss
from agplace.mining import HardNegativeMiner, HardNegativeMining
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
from agplace.resume import KEY

pytestmark = pytest.mark.usefixtures("one_thread")
BATCHES = 3  # training batches per epoch


def _module() -> AGPlaceModule:
    """The demo recipe (sensor dropout, mining with refreshes, InfoNCE), narrow."""
    torch.manual_seed(0)
    ground = GroundModel(ImageBackbone(), VoxelBackbone(4, planes=(16, 32, 64)),
                         FusionManifold, Stage2, embedding_dim=64)
    aerial = AerialModel({"satellite": AerialEncoder(out_dim=64), "roadmap": AerialEncoder(out_dim=64)})
    loss = AGPlaceLoss(MVMMLoss(), TripletLoss(), contrastive=InfoNCELoss())
    return AGPlaceModule(ground, aerial, loss, HardNegativeMining(n_candidates=24, refresh_every=12, n_negatives=2),
                         voxel_features=("ones", "position"), voxel_size=1.0, lr_image=3e-4, lr_aerial=3e-4,
                         lr_voxel=1e-3, sensor_dropout=0.3, diagnostics=False)


def _dm(ag_tiny: Path) -> AGDataModule:
    return AGDataModule(str(ag_tiny), image_short_side=32, tile_crop=256, tile_resize=32, batch_size=6,
                        num_workers=0, val_ratio=0.3, north_up=True, crop_to_tile=True, grid_downsample=1.0,
                        augment_symmetry=True)


class Losses(pl.Callback):
    def __init__(self) -> None:
        self.losses: list[float] = []

    def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx) -> None:
        self.losses.append(float(outputs["loss"]))


def _fit(ag_tiny: Path, ckpt_dir: Path, ckpt_path: str | None = None, callbacks_extra=(),
         **kw) -> tuple[AGPlaceModule, list[float]]:
    pl.seed_everything(0)
    module, losses = _module(), Losses()
    callbacks = [losses, ModelCheckpoint(dirpath=ckpt_dir, save_last=True, save_top_k=0), *callbacks_extra]
    trainer = pl.Trainer(accelerator="cpu", logger=False, num_sanity_val_steps=0, enable_progress_bar=False,
                         enable_model_summary=False, limit_val_batches=0, limit_train_batches=BATCHES,
                         callbacks=callbacks, **kw)
    trainer.fit(module, _dm(ag_tiny), ckpt_path=ckpt_path)
    return module, losses.losses


def _same_weights(a: torch.nn.Module, b: torch.nn.Module) -> bool:
    sa, sb = a.state_dict(), b.state_dict()
    return sa.keys() == sb.keys() and all(torch.allclose(sa[k].float(), sb[k].float(), atol=1e-6) for k in sa)


@pytest.mark.slow  # the demo config killed and resumed with loader workers (fast) checks the same through train.py: `make test-all` runs it
def test_resume_at_an_epoch_boundary_equals_the_straight_run(ag_tiny, tmp_path):
    straight, losses = _fit(ag_tiny, tmp_path / "a", max_epochs=2)
    _, first = _fit(ag_tiny, tmp_path / "b", max_epochs=1)
    saved = load_checkpoint(tmp_path / "b/last.ckpt")
    assert saved["global_step"] == BATCHES and saved[KEY]["miner"]["n_refreshes"] >= 1
    resumed, second = _fit(ag_tiny, tmp_path / "c", ckpt_path=str(tmp_path / "b/last.ckpt"), max_epochs=2)
    assert len(losses) == 2 * BATCHES and first + second == pytest.approx(losses, abs=1e-6)
    assert resumed.miner.n_refreshes == straight.miner.n_refreshes
    assert resumed.miner.queries_since_refresh == straight.miner.queries_since_refresh
    assert _same_weights(straight, resumed)


def test_resume_mid_epoch_finishes_that_epoch_with_a_new_order(ag_tiny, tmp_path):
    """Documented (agplace.resume): a checkpoint written in the middle of an epoch resumes that epoch's
    remaining batches from a restarted loader, then the next epochs: the step count is the straight
    run's, the trajectory is not."""
    every_step = ModelCheckpoint(dirpath=tmp_path / "steps", every_n_train_steps=1, save_top_k=-1,
                                 filename="{step}")
    _, losses = _fit(ag_tiny, tmp_path / "a", max_epochs=2, callbacks_extra=[every_step])
    mid = tmp_path / "steps/step=1.ckpt"
    assert load_checkpoint(mid)["global_step"] == 1
    _, second = _fit(ag_tiny, tmp_path / "c", ckpt_path=str(mid), max_epochs=2)
    assert len(losses) == 2 * BATCHES and len(second) == 2 * BATCHES - 1  # the 2 left of epoch 0, then epoch 1
    assert second != pytest.approx(losses[1:], abs=1e-6)  # another sample order: not the straight run
    assert load_checkpoint(tmp_path / "c/last.ckpt")["global_step"] == 2 * BATCHES


def test_miner_state_round_trip():
    xy = torch.rand(50, 2, dtype=torch.float64) * 300
    emb = lambda idx: torch.nn.functional.normalize(torch.sin(idx[:, None].float() * torch.arange(1, 9)), dim=1)  # noqa: E731
    a = HardNegativeMiner(xy, emb, n_candidates=20, refresh_every=8, n_negatives=3, seed=1)
    q = torch.nn.functional.normalize(torch.randn(4, 8), dim=1)
    a.mine(q, xy[:4])
    b = HardNegativeMiner(xy, emb, n_candidates=20, refresh_every=8, n_negatives=3, seed=99)
    b.load_state_dict(a.state_dict())
    for _ in range(5):
        assert torch.equal(a.mine(q, xy[:4]), b.mine(q, xy[:4]))
    assert a.n_refreshes == b.n_refreshes > 1
    small = HardNegativeMiner(xy[:10], emb, n_candidates=5)
    with pytest.raises(ValueError, match="another dataset"):
        small.load_state_dict(a.state_dict())


# ------------------------------------------------------------------ train.py --ckpt_path last, failed setups
ROOT = Path(__file__).resolve().parents[1]
CLI = ["--data.image_short_side", "32", "--data.tile_resize", "32", "--data.batch_size", "4", "--data.num_workers",
       "0", "--model.miner.init_args.n_candidates", "20", "--model.miner.init_args.n_negatives", "2",
       "--trainer.accelerator", "cpu",
       "--trainer.limit_val_batches", "0", "--trainer.enable_progress_bar", "false"]


def _train(ag_root: Path, run: Path, *extra: str):
    import train

    return train.main(["fit", "--config", str(ROOT / "configs/synthtown.yaml"), "--data.root", str(ag_root), *CLI,
                       "--trainer.default_root_dir", str(run), "--trainer.logger.init_args.save_dir", str(run),
                       *extra])


@pytest.mark.slow  # the demo config killed and resumed with loader workers (fast) resumes with --ckpt_path last too: `make test-all` runs it
def test_ckpt_path_last_resumes_the_runs_last_checkpoint(ag_tiny, tmp_path):
    run = tmp_path / "run"
    _train(ag_tiny, run, "--trainer.max_steps", "2")
    first = next(run.rglob("last.ckpt"))
    cli = _train(ag_tiny, run, "--trainer.max_steps", "4", "--ckpt_path", "last")
    assert Path(cli.trainer.ckpt_path) == first
    assert cli.trainer.global_step == 4  # 2 restored + 2 more, not 4 from step 0
    assert load_checkpoint(first)["global_step"] == 2


def test_ckpt_path_last_without_a_checkpoint_fails_loudly(ag_tiny, tmp_path, capsys):
    run = tmp_path / "run"
    with pytest.raises(SystemExit) as e:
        _train(ag_tiny, run, "--trainer.max_steps", "2", "--ckpt_path", "last")
    assert e.value.code == 2
    err = capsys.readouterr().err
    assert "--ckpt_path last: no last.ckpt under" in err and "nothing to resume" in err
    assert not list(run.rglob("*.ckpt"))


def test_failed_setup_leaves_no_version_folder(tmp_path, capsys):
    run = tmp_path / "run"
    with pytest.raises(SystemExit) as e:
        _train(tmp_path / "no-such-dataset", run, "--trainer.max_steps", "2")
    assert e.value.code == 2 and "meta.json: missing" in capsys.readouterr().err
    assert not list(run.rglob("version_*"))


# ------------------------------------------------------------------ the demo config, killed and resumed
def _probe(**init) -> str:
    return "--trainer.callbacks+=" + json.dumps({"class_path": "helpers.resume_probe.StepLosses", "init_args": init})


def _real(ag_root: Path, run: Path, workers: int, epochs: int, *extra: str):
    """configs/synthtown.yaml through train.main (its miner, cosine schedule, sensor dropout, symmetries,
    checkpoints, one validation batch per epoch), on 32 px inputs and BATCHES batches an epoch; the miner
    refreshes every 8 queries, so its cache and counter cross the epoch boundary mid-way."""
    return _train(ag_root, run, "--data.num_workers", str(workers), "--data.eval_batch_size", "16",
                  "--model.miner.init_args.refresh_every", "8", "--trainer.limit_train_batches", str(BATCHES),
                  "--trainer.limit_val_batches", "1", "--trainer.max_epochs", str(epochs), *extra)


def _losses(cli) -> list[tuple[int, float]]:
    return next(c for c in cli.trainer.callbacks if isinstance(c, StepLosses)).losses


def _killed_and_resumed_equals_straight(ag_root: Path, tmp_path: Path, workers: int, epochs: int) -> None:
    """A run killed in epoch 1 and resumed with ``--ckpt_path last`` (from the end of epoch 0) logs the
    straight run's loss at every step from the first resumed one and ends with its weights, bit for bit."""
    straight = _real(ag_root, tmp_path / "a", workers, epochs, _probe())
    hp = straight.model.hparams
    assert straight.model.scheduler_factory is not None and hp.sensor_dropout > 0 and straight.datamodule.hparams.augment_symmetry
    with pytest.raises(Killed):
        _real(ag_root, tmp_path / "b", workers, epochs, _probe(kill_epoch=1, kill_batch=1))
    assert load_checkpoint(next((tmp_path / "b").rglob("last.ckpt")))["global_step"] == BATCHES
    resumed = _real(ag_root, tmp_path / "b", workers, epochs, _probe(), "--ckpt_path", "last")
    expected = _losses(straight)[BATCHES:]
    assert len(expected) == (epochs - 1) * BATCHES and _losses(resumed) == expected
    assert resumed.model.miner.n_refreshes == straight.model.miner.n_refreshes > 2
    sa, sb = straight.model.state_dict(), resumed.model.state_dict()
    assert sa.keys() == sb.keys() and all(torch.equal(sa[k], sb[k]) for k in sa)


@pytest.mark.slow  # the run with two loader workers (fast) is the harder case of the same: `make test-all` runs it
def test_demo_config_killed_and_resumed_equals_straight(ag_tiny, tmp_path):
    _killed_and_resumed_equals_straight(ag_tiny, tmp_path, workers=0, epochs=2)


def test_demo_config_killed_and_resumed_with_loader_workers(ag_tiny, tmp_path):
    """Two persistent workers, and two epochs after the resume: the resumed run starts its workers again
    where the straight run's carry on, for training and validation alike."""
    _killed_and_resumed_equals_straight(ag_tiny, tmp_path, workers=2, epochs=3)


def test_training_order_is_keyed_on_seed_and_pass():
    a = KeyedShuffle(30, seed=5)
    first, second = list(a), list(a)
    assert sorted(i for i, _ in first) == list(range(30)) and first != second
    b = KeyedShuffle(30, seed=99)
    b.load_state_dict({"seed": 5, "passes": 1})
    assert list(b) == second and b.state_dict() == {"seed": 5, "passes": 2}
    assert list(KeyedShuffle(30, seed=6)) != first


def test_keyed_training_items_are_the_same_in_any_process(ag_tiny):
    """With workers, the order and each item's symmetry come from the training order alone: a batch that
    two workers load is the one the main process makes from the same keys, whatever its global RNG."""
    from agplace.data.datasets import collate

    dm = AGDataModule(str(ag_tiny), image_short_side=32, tile_resize=32, batch_size=6, num_workers=2,
                      north_up=True, crop_to_tile=True, augment_symmetry=True)
    dm.setup("fit")
    loader = dm.train_dataloader()
    got = next(iter(loader))
    torch.manual_seed(123)
    want = collate([loader.dataset[key] for key in dm.train_order.order(0)[:6]])
    assert dm.train_order.passes == 1 and torch.equal(got["index"], want["index"])
    assert torch.equal(got["images"], want["images"]) and all(torch.equal(got["tiles"][m], want["tiles"][m])
                                                            for m in got["tiles"])
    assert all(torch.equal(p, q) for p, q in zip(got["points"], want["points"]))
