"""The model, loss and miner contracts (agplace.contract, agplace.mining): a user's own ground model, loss
and hard-negative miner, defined only in this file, train through `train.py fit`; a model is fed only the
inputs it reads; every loss returns named terms the module logs; the paper's mining factory builds its
miner and refuses bad settings when the config is read; late fusion trains and evaluates; the aerial model
fuses map types in one place."""

from __future__ import annotations

import contextlib
import csv
import io
import sys
from pathlib import Path
from unittest import mock

import numpy as np
import pytest
import torch
import torch.nn.functional as F
import yaml
from torch import nn

import agplace.module
from agplace.contract import GroundOutput, LossBatch, ground_inputs
from agplace.losses import InfoNCELoss, MVMMLoss, PlainTripletLoss, Sample4GeoLoss, TripletLoss
from agplace.mining import HardNegativeMiner, HardNegativeMining, Miner, MinerFactory

ROOT = Path(__file__).resolve().parents[1]
CFG = str(ROOT / "configs/synthtown.yaml")


class ToyImageGround(nn.Module):
    """An image-only ground model (agplace.contract.GroundNetwork): two convolutions, global average
    pooling, a linear layer, and its descriptor width; it declares no inputs, so its forward's parameter
    (images) says what it reads."""

    def __init__(self, dim: int = 256) -> None:
        super().__init__()
        self.out_channels = dim
        self.conv = nn.Sequential(nn.Conv2d(3, 16, 3, 2, 1), nn.ReLU(), nn.Conv2d(16, 32, 3, 2, 1), nn.ReLU())
        self.head = nn.Linear(32, dim)

    def forward(self, images: torch.Tensor) -> GroundOutput:
        return GroundOutput(F.normalize(self.head(self.conv(images).mean((2, 3))), dim=-1))


class ToyLoss(nn.Module):
    """A user's loss: the triplet loss plus a named term the module must log (the descriptors' mean norm)."""

    def __init__(self, margin: float = 0.2) -> None:
        super().__init__()
        self.triplet = TripletLoss(margin)

    def forward(self, batch: LossBatch) -> dict[str, torch.Tensor]:
        trip = self.triplet(batch.ground.descriptor, batch.positive, batch.negatives)
        return {"loss": trip, "toy_triplet": trip, "toy_norm": batch.ground.descriptor.norm(dim=1).mean().detach()}


class FarRandomMiner:
    """A user's miner (agplace.contract.Miner): k random training tiles farther than ``radius`` from each
    query, whatever the descriptors; it checks what it is given and counts its calls in its state (so the
    checkpoint shows them)."""

    def __init__(self, db_xy, k: int, radius: float, seed: int) -> None:
        self.db_xy = torch.as_tensor(db_xy, dtype=torch.float64)  # [Nd, 2]
        self.k, self.radius = k, radius
        self.generator = torch.Generator().manual_seed(seed)
        self.calls = self.queries = 0
        self.candidate_indices = None  # no cache of candidate tiles: it draws from the whole database

    def mine(self, query_desc: torch.Tensor, query_xy: torch.Tensor) -> torch.Tensor:
        assert query_desc.dim() == 2 and not query_desc.requires_grad
        assert query_xy.shape == (len(query_desc), 2) and query_xy.dtype == torch.float64
        dist = torch.cdist(query_xy, self.db_xy)  # [B, Nd]
        key = torch.rand(dist.shape, generator=self.generator, dtype=torch.float64).masked_fill(dist <= self.radius, 2.0)
        out = key.topk(self.k, dim=1, largest=False).indices  # [B, k], random far tiles
        assert bool((dist.gather(1, out) > self.radius).all())
        self.calls += 1
        self.queries += len(query_xy)
        return out.to(query_desc.device)

    def state_dict(self) -> dict:
        return {"generator": self.generator.get_state(), "calls": self.calls, "queries": self.queries}

    def load_state_dict(self, state: dict) -> None:
        self.generator.set_state(state["generator"])
        self.calls, self.queries = state["calls"], state["queries"]


class FarRandomMining:
    """The factory a config names for :class:`FarRandomMiner` (agplace.contract.MinerFactory)."""

    def __init__(self, k: int = 2, radius: float = 25.0, seed: int = 0) -> None:
        self.k, self.radius, self.seed = k, radius, seed

    def build(self, db_xy, embed):
        return FarRandomMiner(db_xy, self.k, self.radius, self.seed)


class NoBuild:
    def __init__(self, k: int = 2) -> None:
        self.k = k


def _fit(tmp_path: Path, model: dict, steps: int = 2, extra: tuple = ()) -> Path:
    from conftest import TINY_TRAIN_CLI

    import train

    cli = list(TINY_TRAIN_CLI)
    if "miner" in model:  # the shared options set HardNegativeMining's arguments: not this miner's
        keep = [i for i in range(0, len(cli), 2) if not cli[i].startswith("--model.miner.")]
        cli = [a for i in keep for a in cli[i:i + 2]]
    override = tmp_path / "override.yaml"
    # another class than the base config's: its init_args are not carried over (jsonargparse)
    model = {k: dict(v if isinstance(v, dict) else yaml.safe_load(Path(v).read_text()), prior_init_args="discard")
             for k, v in model.items()}
    override.write_text(yaml.safe_dump({"model": model}))
    train.main(["fit", "--config", CFG, "--config", str(override), "--data.root", str(tmp_path.parent / "ag"),
                *cli, *extra, "--trainer.accelerator", "cpu", "--trainer.max_steps", str(steps),
                "--trainer.limit_val_batches", "0", "--trainer.enable_progress_bar", "false",
                "--trainer.log_every_n_steps", "1", "--trainer.default_root_dir", str(tmp_path),
                "--trainer.logger.init_args.save_dir", str(tmp_path)])
    return tmp_path


@pytest.fixture
def run_dir(ag_tiny, tmp_path):
    (tmp_path / "ag").symlink_to(ag_tiny)
    out = tmp_path / "run"
    out.mkdir()
    return out


def test_a_toy_image_model_and_loss_from_this_file_train_through_train_py(run_dir, monkeypatch):
    """class_path to classes defined here; the clouds are never voxelised for a model that reads images
    only; every term the loss returns is logged as train/<term>."""

    def no_voxels(*args, **kwargs):
        raise AssertionError("an image-only ground model's batch was voxelised")

    monkeypatch.setattr(agplace.module, "voxelize", no_voxels)
    out = _fit(run_dir, {"ground": {"class_path": "test_contract.ToyImageGround", "init_args": {"dim": 256}},
                         "loss": {"class_path": "test_contract.ToyLoss", "init_args": {"margin": 0.2}}}, steps=3)
    rows = list(csv.DictReader(next(out.rglob("metrics.csv")).open()))
    logged = [r for r in rows if r.get("train/toy_norm")]
    assert len(logged) == 3 and {"train/loss", "train/toy_triplet"} <= set(rows[0])
    for r in logged:
        assert float(r["train/toy_norm"]) == pytest.approx(1.0, abs=1e-4)  # unit descriptors
        assert float(r["train/loss"]) == pytest.approx(float(r["train/toy_triplet"]), rel=1e-6)
    assert next(out.rglob("last.ckpt")).is_file()


@pytest.mark.slow  # a minute or more on 2 cores: `make test-all` runs it
def test_a_toy_miner_from_this_file_trains_through_train_py(run_dir):
    """class_path to a mining factory defined here: its miner gives every training step's negatives
    (it asserts they are far from the queries) and agplace.resume saves its own state in the checkpoint."""
    from agplace.checkpoint_io import load_checkpoint
    from agplace.resume import KEY

    steps = 3
    out = _fit(run_dir, {"miner": {"class_path": "test_contract.FarRandomMining",
                                   "init_args": {"k": 3, "radius": 30.0, "seed": 5}}}, steps=steps)
    state = load_checkpoint(next(out.rglob("last.ckpt")))[KEY]["miner"]
    assert set(state) == {"generator", "calls", "queries"}  # the toy's state, not HardNegativeMiner's
    assert state["calls"] == steps and state["queries"] == steps * 4  # batch size 4 (TINY_TRAIN_CLI)
    config = yaml.safe_load(next(out.rglob("config.yaml")).read_text())
    assert config["model"]["miner"] == {"class_path": "test_contract.FarRandomMining",
                                        "init_args": {"k": 3, "radius": 30.0, "seed": 5}}
    rows = list(csv.DictReader(next(out.rglob("metrics.csv")).open()))
    assert len([r for r in rows if r.get("train/loss")]) == steps


def test_jsonargparse_takes_a_miner_by_class_path_and_refuses_a_class_without_build():
    from jsonargparse import ArgumentParser

    parser = ArgumentParser(exit_on_error=False)
    parser.add_argument("--miner", type=MinerFactory)
    cfg = parser.parse_args(["--miner", '{"class_path": "test_contract.FarRandomMining", "init_args": {"k": 4}}'])
    factory = parser.instantiate_classes(cfg).miner
    assert type(factory).__name__ == "FarRandomMining" and factory.k == 4 and isinstance(factory, MinerFactory)
    with pytest.raises(Exception, match="does not implement protocol MinerFactory"):
        parser.parse_args(["--miner", '{"class_path": "test_contract.NoBuild"}'])


def test_the_paper_mining_builds_a_hard_negative_miner_with_its_values():
    settings = dict(n_candidates=7, refresh_every=5, n_negatives=3, exclusion_radius=12.5, seed=4, n_near=1,
                    near_band=9.0)
    factory = HardNegativeMining(**settings)
    xy = np.random.default_rng(0).uniform(0, 200, (40, 2))

    def embed(idx):
        return F.normalize(torch.randn(len(idx), 8, generator=torch.Generator().manual_seed(len(idx))), dim=1)

    miner = factory.build(xy, embed)
    assert isinstance(factory, MinerFactory) and isinstance(miner, HardNegativeMiner) and isinstance(miner, Miner)
    got = {k: getattr(miner, k) for k in settings if k != "seed"}
    assert got == {k: v for k, v in settings.items() if k != "seed"}
    direct = HardNegativeMiner(xy, embed, **settings)  # same seed: the same negatives
    q, q_xy = F.normalize(torch.randn(6, 8), dim=1), torch.as_tensor(xy[:6])
    neg = miner.mine(q, q_xy)
    assert neg.shape == (6, 4) and neg.dtype == torch.long
    assert torch.equal(neg, direct.mine(q, q_xy))
    # the defaults are the official mining, and the module's default miner
    paper = HardNegativeMining()
    assert (paper.n_candidates, paper.refresh_every, paper.n_negatives, paper.exclusion_radius, paper.seed,
            paper.n_near) == (1000, 4000, 10, 25.0, 0, 0)
    from agplace.models import AerialEncoder, AerialModel

    module = agplace.module.AGPlaceModule(ToyImageGround(), AerialModel({"satellite": AerialEncoder(layers=3)}),
                                          PlainTripletLoss())
    assert isinstance(module.mining, HardNegativeMining) and module.mining.n_negatives == 10
    assert module.miner is None  # built at the start of fit, on the training frames
    with pytest.raises(TypeError, match="model.miner must be an agplace.contract.MinerFactory"):
        agplace.module.AGPlaceModule(ToyImageGround(), AerialModel({"satellite": AerialEncoder(layers=3)}),
                                     PlainTripletLoss(), miner=NoBuild())


@pytest.mark.parametrize("bad, message", [
    ({"n_negatives": 0}, r"n_candidates, refresh_every and n_negatives must be >= 1, got 1000, 4000, 0"),
    ({"n_candidates": -5}, r"must be >= 1, got -5, 4000, 10"),
    ({"exclusion_radius": -1.0}, r"exclusion_radius must be >= 0, got -1.0"),
    ({"exclusion_radius": float("nan")}, r"exclusion_radius must be >= 0, got nan"),
    ({"n_near": -1}, r"n_near must be >= 0 and near_band positive, got -1 and 15.0"),
    ({"near_band": 0.0}, r"n_near must be >= 0 and near_band positive, got 0 and 0.0"),
    ({"n_negatives": 2.5}, r"mining counts must be integers, got n_negatives=2.5"),
])
def test_bad_mining_settings_are_refused_at_construction(bad, message):
    with pytest.raises((ValueError, TypeError), match=message):
        HardNegativeMining(**bad)


def test_a_bad_mining_setting_in_a_config_is_one_error_line(tmp_path, capsys):
    """Refused when the config is read (before any data is loaded): one line, status 2, the value."""
    import train

    with mock.patch.object(sys, "argv", ["train.py"]), pytest.raises(SystemExit) as e:
        train.main(["fit", "--config", CFG, "--model.miner.init_args.n_negatives", "0",
                    "--data.root", str(tmp_path / "absent"), "--trainer.default_root_dir", str(tmp_path),
                    "--trainer.logger", "false"])
    assert e.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()[-1]
    assert err.startswith("error: ") and "n_negatives must be >= 1, got 200, 160, 0" in err


def test_the_miner_option_is_spelled_through_init_args():
    """`--model.miner.init_args.<name>` (what the docs and tests use) sets the config's miner."""
    import train

    out = io.StringIO()
    with mock.patch.object(sys, "argv", ["train.py"]), contextlib.redirect_stdout(out), \
            pytest.raises(SystemExit):
        train.main(["fit", "--config", CFG, "--model.miner.init_args.n_near", "2", "--print_config"])
    miner = yaml.safe_load(out.getvalue())["model"]["miner"]
    assert miner["class_path"] == "agplace.mining.HardNegativeMining"
    assert miner["init_args"] == {"n_candidates": 200, "refresh_every": 160, "n_negatives": 2,
                                  "exclusion_radius": 25.0, "seed": 0, "n_near": 2, "near_band": 15.0}


@pytest.mark.slow  # a minute or more on 2 cores: `make test-all` runs it
def test_late_fusion_trains_and_evaluates(run_dir, tmp_path):
    """The MinkLoc++ late-fusion config with the plain triplet loss trains through train.py fit and its
    checkpoint is scored by the evaluation library like AGPlace's."""
    from agplace.evaluation import EvalRequest, evaluate

    model = {"ground": str(ROOT / "configs/model/ground_late_fusion.yaml"),
             "loss": str(ROOT / "configs/model/loss_triplet.yaml")}
    out = _fit(run_dir, model, extra=("--model.voxel_features", "[ones]", "--model.sensor_dropout", "0"))
    rows = list(csv.DictReader(next(out.rglob("metrics.csv")).open()))
    assert any(r.get("train/triplet") for r in rows) and "train/mvmm" not in rows[0]
    override = out / "override.yaml"
    res = evaluate(EvalRequest(config=[CFG, str(override)], ckpt=next(out.rglob("last.ckpt")),
                               overrides=["--data.root", str(tmp_path / "ag"), "--model.voxel_features", "[ones]",
                                          "--data.image_short_side", "48", "--data.tile_resize", "64",
                                          "--data.num_workers", "0"],
                               drop=["none", "lidar"], embedding="pca", out=tmp_path / "report", progress=False),
                   log=lambda line: None)
    assert [r["drop"] for r in res.metrics["results"]] == ["none", "lidar"]
    for r in res.metrics["results"]:
        rec = r["thresholds"]["25"]["recall"]
        assert 0 <= rec[1] <= rec[5] <= rec[10] <= 100


def test_inputs_are_declared_or_read_from_forward():
    from agplace.models import build_ground_model
    from agplace.models.late_fusion import build_late_fusion_model

    assert ground_inputs(ToyImageGround()) == ("images",)
    assert ground_inputs(build_ground_model()) == ("images", "voxels")
    assert ground_inputs(build_late_fusion_model()) == ("images", "voxels")

    class Lidar(nn.Module):
        inputs = ("voxels",)

        def forward(self, *args):  # no named parameters: only the declaration says what it reads
            return args[0]

    assert ground_inputs(Lidar()) == ("voxels",)

    class Neither(nn.Module):
        def forward(self, x):
            return x

    with pytest.raises(TypeError, match="Neither must read some of"):
        ground_inputs(Neither())


def test_a_ground_model_must_return_a_ground_output(ag_tiny):
    from agplace.models import AerialEncoder, AerialModel

    class Bare(ToyImageGround):
        def forward(self, images):
            return super().forward(images).descriptor

    aerial = AerialModel({"satellite": AerialEncoder(layers=3, out_dim=256)})
    module = agplace.module.AGPlaceModule(Bare(), aerial, PlainTripletLoss())
    with pytest.raises(TypeError, match="Bare returned Tensor, not a GroundOutput"):
        module.describe_ground(torch.zeros(2, 3, 32, 32), [torch.zeros(0, 4)] * 2)
    with pytest.raises(ValueError, match="unknown drop"):
        module.describe_ground(torch.zeros(2, 3, 32, 32), [torch.zeros(0, 4)] * 2, drop="camera")


def _batch(gen, b=4, k=3, c=8, modal=True) -> LossBatch:
    g = [F.normalize(torch.randn(b, c, generator=gen), dim=1) for _ in range(3)]
    xy = torch.arange(b, dtype=torch.float64)[:, None] * torch.tensor([100.0, 0.0], dtype=torch.float64)
    neg_xy = (xy[:, None, :] + torch.tensor([0.0, 300.0], dtype=torch.float64)).expand(b, k, 2).clone()
    ground = GroundOutput(g[0], g[1], g[2]) if modal else GroundOutput(g[0])
    return LossBatch(ground, xy, F.normalize(torch.randn(b, c, generator=gen), dim=1),
                     F.normalize(torch.randn(b, k, c, generator=gen), dim=2), neg_xy)


def test_plain_triplet_and_sample4geo_losses_by_hand():
    gen = torch.Generator().manual_seed(5)
    batch = _batch(gen, modal=False)
    out = PlainTripletLoss(TripletLoss(0.3))(batch)
    assert set(out) == {"loss", "triplet"}
    assert out["loss"].item() == pytest.approx(
        TripletLoss(0.3)(batch.ground.descriptor, batch.positive, batch.negatives).item(), rel=1e-9)
    nce = Sample4GeoLoss(InfoNCELoss(0.1, 0.1))(batch)
    b, k, c = batch.negatives.shape
    cand = torch.cat([batch.positive, batch.negatives.reshape(b * k, c)])
    cand_xy = torch.cat([batch.ground_xy, batch.negatives_xy.reshape(b * k, 2)])
    expected = InfoNCELoss(0.1, 0.1)(batch.ground.descriptor, batch.ground_xy, cand, cand_xy)
    assert set(nce) == {"loss", "contrastive"} and nce["loss"].item() == pytest.approx(expected.item(), rel=1e-9)


def test_mvmm_leaves_out_the_modal_terms_a_model_does_not_have():
    gen = torch.Generator().manual_seed(6)
    batch = _batch(gen)
    _b, _k, c = batch.negatives.shape
    aerial = torch.cat([batch.positive.unsqueeze(1), batch.negatives], 1).reshape(-1, c)
    a_xy = torch.cat([batch.ground_xy.unsqueeze(1), batch.negatives_xy], 1).reshape(-1, 2)
    full = MVMMLoss().terms(aerial, batch.ground.descriptor, batch.ground.emb_2d, batch.ground.emb_3d, a_xy,
                            batch.ground_xy)
    bare = MVMMLoss().terms(aerial, batch.ground.descriptor, None, None, a_xy, batch.ground_xy)
    assert set(bare) == {"aa", "g"} and set(full) == {"aa", "g", "g2d", "g3d"}
    for key in bare:
        assert bare[key].item() == pytest.approx(full[key].item(), rel=1e-12)


def test_the_aerial_model_fuses_by_its_rule(monkeypatch):
    from agplace.models import AerialEncoder, AerialModel
    from agplace.models import aerial as aerial_module

    monkeypatch.setitem(aerial_module.FUSIONS, "first", lambda parts: parts[0])
    encoders = {m: AerialEncoder(layers=3, out_dim=16) for m in ("satellite", "roadmap")}
    tiles = {m: torch.randn(2, 3, 32, 32, generator=torch.Generator().manual_seed(i)) for i, m in enumerate(encoders)}
    with torch.no_grad():
        mean = AerialModel(encoders).eval()
        first = AerialModel(encoders, fuse="first").eval()
        per = mean.descriptors(tiles)
        torch.testing.assert_close(first(tiles), per["satellite"])
        torch.testing.assert_close(mean(tiles), F.normalize((per["satellite"] + per["roadmap"]) / 2, dim=1))
    with pytest.raises(ValueError, match="unknown aerial fuse mode"):
        AerialModel(encoders, fuse="max")
