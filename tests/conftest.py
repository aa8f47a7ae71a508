"""Shared fixtures: one tiny synthetic town per test session (generated once, ~20 s)."""

from __future__ import annotations

import os
import shutil
import tempfile
from pathlib import Path

import pytest

from datasets_tools.synthtown import SynthtownConfig, generate

TINY = SynthtownConfig(preset="tiny", seed=0)
REPO = Path(__file__).resolve().parents[1]

# The suite writes towns, datasets and checkpoints under pytest's temporary folder: 2.5 GiB at its peak
# (`make test`, two workers, 2026-12-25). With less free space there, tests fail at random places with
# "No space left on device" and a run can go on for an hour (a CI run did). AGPLACE_TEST_MIN_FREE_GIB
# overrides the need.
MIN_FREE_GIB = float(os.environ.get("AGPLACE_TEST_MIN_FREE_GIB", "4"))
FIRST_FAILURES_SHOWN = 10
_config: pytest.Config | None = None
_failures_shown = 0


def _temp_space(config: pytest.Config) -> tuple[Path, float]:
    """The nearest existing folder of pytest's basetemp (``--basetemp`` or the system's temp folder) and the
    GiB free there."""
    folder = Path(config.option.basetemp or tempfile.gettempdir()).resolve()
    while not folder.exists():
        folder = folder.parent
    return folder, shutil.disk_usage(folder).free / 2**30


def _machine_line(config: pytest.Config) -> str:
    folder, free = _temp_space(config)
    try:
        meminfo = dict(line.split(":", 1) for line in Path("/proc/meminfo").read_text().splitlines())
        memory = f", {int(meminfo['MemAvailable'].split()[0]) / 2**20:.1f} GiB memory available"
    except (OSError, KeyError, ValueError):
        memory = ""
    return f"machine: {os.cpu_count()} CPUs{memory}, {free:.1f} GiB free in {folder}"


def pytest_configure(config: pytest.Config) -> None:
    global _config
    _config = config


def pytest_report_header(config: pytest.Config) -> str:
    """The machine's state in the header, so a CI log that ends early still says what the run had."""
    return _machine_line(config)


def pytest_sessionstart(session: pytest.Session) -> None:
    """Refuse to start without the disk space the suite needs, naming the folder (the controller checks
    once; xdist's workers share its folder)."""
    config = session.config
    if hasattr(config, "workerinput"):
        return
    folder, free = _temp_space(config)
    if free < MIN_FREE_GIB:
        pytest.exit(f"only {free:.1f} GiB free in {folder}, where the tests write their towns and "
                    f"checkpoints; the suite needs about {MIN_FREE_GIB:g} GiB: free some space (or point "
                    "--basetemp / TMPDIR at a disk that has it)", returncode=3)


def pytest_runtest_logreport(report: pytest.TestReport) -> None:
    """Print the first failures' one-line causes as they happen (the summary comes only at the end, which a
    run killed by a time limit never reaches)."""
    global _failures_shown
    if not report.failed or _config is None or hasattr(_config, "workerinput"):
        return
    _failures_shown += 1
    if _failures_shown > FIRST_FAILURES_SHOWN:
        return
    crash = getattr(report.longrepr, "reprcrash", None)
    cause = crash.message if crash is not None else (report.longreprtext.strip().splitlines() or [""])[-1]
    cause = cause.splitlines()[0][:300] if cause else "(no message)"
    reporter = _config.pluginmanager.get_plugin("terminalreporter")
    more = " (the next ones in the summary)" if _failures_shown == FIRST_FAILURES_SHOWN else ""
    if reporter is not None:
        reporter.write_line(f"\n[failed {report.when}] {report.nodeid}: {cause}{more}")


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
