"""Shared fixtures: one tiny synthetic town per test session (generated once, ~20 s)."""

from __future__ import annotations

from pathlib import Path

import pytest

from datasets_tools.synthtown import SynthtownConfig, generate

TINY = SynthtownConfig(preset="tiny", seed=0)
REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def one_thread():
    """Tiny tensors: one thread is as fast, and immune to other load on a shared 2-core machine
    (modules opt in with ``pytestmark = pytest.mark.usefixtures("one_thread")``)."""
    import torch

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


@pytest.fixture(scope="session")
def synthtown_tiny_config() -> SynthtownConfig:
    return TINY


@pytest.fixture(scope="session")
def synthtown_tiny(tmp_path_factory) -> Path:
    """A synthtown 'tiny' (seed 0), rendered with two worker processes."""
    out = tmp_path_factory.mktemp("synthtown") / "tiny"
    generate(out, TINY, progress=False, workers=2)
    return out


def build_ag(town: Path, out: Path, size: int = 320, grid_stride: float = 25.0) -> Path:
    """The aerial-ground dataset of a synthtown at ``out`` (satellite + roadmap, zoom 20, ``size`` px tiles, a
    grid database every ``grid_stride`` m), from the town's local pyramid."""
    from datasets_tools.build import BuildConfig, build
    from datasets_tools.fetch import FetchPolicy
    from datasets_tools.readers import read_frames
    from datasets_tools.sources import LocalSource

    cfg = BuildConfig(dataset="synthtown", root=town, out=out, maptypes=["satellite", "roadmap"],
                      grid_stride=grid_stride, size=size)
    build(cfg, read_frames("synthtown", town), LocalSource(20, size, town / "tiles"), FetchPolicy(), None,
          progress=False, log=lambda *a: None)
    return out


@pytest.fixture(scope="session")
def ag_tiny(synthtown_tiny: Path, tmp_path_factory) -> Path:
    """The aerial-ground dataset of synthtown tiny (satellite + roadmap, zoom 20, 320 px, a 25 m grid
    database), from its local pyramid."""
    return build_ag(synthtown_tiny, tmp_path_factory.mktemp("ag") / "tiny")


TINY_TRAIN_CLI = ["--data.image_short_side", "48", "--data.tile_resize", "64", "--data.batch_size", "4",
                  "--data.num_workers", "0", "--model.miner.init_args.n_candidates", "50",
                  "--model.miner.init_args.n_negatives", "2",
                  # the losses and descriptors these tests check by hand are one symmetry's (the second
                  # symmetry and its term: tests/test_symmetry_pair.py)
                  "--model.symmetry_consistency", "null"]


@pytest.fixture(scope="session")
def tiny_checkpoint(ag_tiny: Path, tmp_path_factory) -> Path:
    """last.ckpt of `train.py fit --config configs/synthtown.yaml` run for 3 steps on ag_tiny (small inputs:
    48 px images, 64 px tiles; the model is the config's)."""
    import train

    out = tmp_path_factory.mktemp("run")
    train.main(["fit", "--config", str(REPO / "configs/synthtown.yaml"), "--data.root", str(ag_tiny), *TINY_TRAIN_CLI,
                "--trainer.accelerator", "cpu", "--trainer.max_steps", "3", "--trainer.limit_val_batches", "0",
                "--trainer.enable_progress_bar", "false", "--trainer.default_root_dir", str(out),
                "--trainer.logger.init_args.save_dir", str(out)])
    return next(out.rglob("last.ckpt"))
