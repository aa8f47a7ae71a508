"""Faults while writing: a checkpoint save killed or out of space keeps the previous checkpoint loadable
and ``--ckpt_path last`` resuming from it; a full disk in a build, an evaluation or a training run is one
``error:`` line with exit status 1. The disk is made to fill by a stubbed writer that fails after N bytes
(no tmpfs is needed), the kills are real SIGKILLs of a writer process."""

from __future__ import annotations

import errno
import os
import signal
import subprocess
import sys
import textwrap
import time
import types
from pathlib import Path

import pytest
import torch

from agplace import checkpoint_io
from agplace.checkpoint_io import (
    AtomicCheckpointIO,
    CheckpointNotSaved,
    clean_partial_checkpoints,
    load_checkpoint,
    partial_name,
)

ROOT = Path(__file__).resolve().parents[1]


def _state(value: float, n: int = 1000) -> dict:
    return {"state_dict": {"w": torch.full((n,), value)}, "global_step": int(value)}


def _fill_disk_after(monkeypatch, room: int) -> None:
    """Checkpoint writes find the disk full after ``room`` bytes: those bytes are written, then ENOSPC."""
    real = checkpoint_io.write_durably

    def fills(path, data) -> None:
        real(path, memoryview(data)[:room])
        if len(data) > room:
            raise OSError(errno.ENOSPC, "No space left on device", str(path))

    monkeypatch.setattr(checkpoint_io, "write_durably", fills)


def test_a_save_that_fills_the_disk_keeps_the_previous_checkpoint(tmp_path, monkeypatch):
    io_ = AtomicCheckpointIO()
    path = tmp_path / "ckpts" / "latest.ckpt"
    io_.save_checkpoint(_state(1.0), path)
    before = path.read_bytes()
    _fill_disk_after(monkeypatch, 4096)
    with pytest.raises(CheckpointNotSaved, match=r"ckpts: checkpoint latest.ckpt not saved: the disk is full "
                                                 r"\(it needs 0\.0 MB\); the previous checkpoint is kept"):
        io_.save_checkpoint(_state(2.0), path)
    assert path.read_bytes() == before and load_checkpoint(path)["global_step"] == 1
    assert sorted(p.name for p in path.parent.iterdir()) == ["latest.ckpt"]  # no partial file left


def test_too_little_free_space_is_refused_before_anything_is_written(tmp_path, monkeypatch):
    io_ = AtomicCheckpointIO()
    path = tmp_path / "latest.ckpt"
    io_.save_checkpoint(_state(1.0), path)
    stamp = path.stat().st_mtime_ns
    monkeypatch.setattr(checkpoint_io.shutil, "disk_usage",
                        lambda p: types.SimpleNamespace(total=10**9, used=10**9 - 1000, free=1000))
    with pytest.raises(CheckpointNotSaved, match=r"no space to save checkpoint latest.ckpt: it needs \d+\.\d MB, "
                                                 r"0\.0 MB free; the previous checkpoint is kept"):
        io_.save_checkpoint(_state(2.0, 100_000), path)
    assert path.stat().st_mtime_ns == stamp and load_checkpoint(path)["global_step"] == 1


def test_lightnings_refusal_of_storage_options_is_kept(tmp_path):
    with pytest.raises(TypeError, match="storage_options"):
        AtomicCheckpointIO().save_checkpoint(_state(1.0), tmp_path / "x.ckpt", storage_options={"a": 1})


WRITER = textwrap.dedent("""
    import sys, torch
    from agplace.checkpoint_io import AtomicCheckpointIO
    io_, path, step = AtomicCheckpointIO(), sys.argv[1], 0
    while True:  # ~32 MB per save, as fast as it goes, until killed
        step += 1
        io_.save_checkpoint({"state_dict": {"w": torch.full((8_000_000,), float(step))}, "global_step": step}, path)
        print(step, flush=True)
""")


@pytest.mark.parametrize("delay", [pytest.param(0.0, marks=pytest.mark.slow), 0.03,
                                   pytest.param(0.11, marks=pytest.mark.slow)])  # 5 s each: one in the fast suite
def test_a_save_killed_at_any_moment_leaves_a_whole_checkpoint(tmp_path, delay):
    path = tmp_path / "latest.ckpt"
    proc = subprocess.Popen([sys.executable, "-c", WRITER, str(path)], stdout=subprocess.PIPE, text=True,
                            cwd=ROOT, env={**os.environ, "PYTHONPATH": str(ROOT)})
    try:
        assert proc.stdout.readline().strip() == "1"  # the first save is whole
        time.sleep(delay)
        proc.send_signal(signal.SIGKILL)
        proc.wait(30)
    finally:
        proc.kill()
    ckpt = load_checkpoint(path)
    assert ckpt["global_step"] >= 1 and torch.equal(ckpt["state_dict"]["w"],
                                                   torch.full((8_000_000,), float(ckpt["global_step"])))
    leftovers = [p for p in tmp_path.iterdir() if p.name != "latest.ckpt"]
    assert all(p.name.endswith(f".{proc.pid}.partial") for p in leftovers)
    assert clean_partial_checkpoints(tmp_path) == leftovers  # the writer is dead: its partial file goes
    assert [p.name for p in tmp_path.iterdir()] == ["latest.ckpt"]


def test_a_running_writers_partial_file_is_left_alone(tmp_path):
    mine = partial_name(tmp_path / "latest.ckpt")  # this process's: alive
    mine.write_bytes(b"half")
    other = tmp_path / ".latest.ckpt.otherhost.1.partial"
    other.write_bytes(b"half")
    assert clean_partial_checkpoints(tmp_path) == [] and mine.is_file() and other.is_file()


# ------------------------------------------------------------------------------------------- the commands
CLI = ["--data.image_short_side", "32", "--data.tile_resize", "32", "--data.batch_size", "4", "--data.num_workers",
       "0", "--model.miner.init_args.n_candidates", "20", "--model.miner.init_args.n_negatives", "2",
       "--trainer.accelerator", "cpu", "--trainer.limit_val_batches", "0", "--trainer.enable_progress_bar", "false"]


def _train(ag_root: Path, run: Path, *extra: str):
    import train

    return train.main(["fit", "--config", str(ROOT / "configs/synthtown.yaml"), "--data.root", str(ag_root), *CLI,
                       "--trainer.default_root_dir", str(run), "--trainer.logger.init_args.save_dir", str(run),
                       *extra])


@pytest.mark.usefixtures("one_thread")
def test_training_that_runs_out_of_space_exits_in_one_line_and_resumes(ag_tiny, tmp_path, monkeypatch, capsys):
    run = tmp_path / "run"
    cli = _train(ag_tiny, run, "--trainer.max_steps", "2")
    assert isinstance(cli.trainer.strategy.checkpoint_io, AtomicCheckpointIO)
    first = next(run.rglob("latest.ckpt"))
    saved = first.read_bytes()
    # the next run's first save fills the disk: one line, exit status 1, the earlier checkpoint intact
    _fill_disk_after(monkeypatch, 1 << 16)
    with pytest.raises(SystemExit) as e:
        _train(ag_tiny, run, "--trainer.max_steps", "4", "--ckpt_path", "last")
    assert e.value.code == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1].startswith("error: ") and "not saved: the disk is full" in err[-1]
    assert first.read_bytes() == saved and not list(run.rglob("*.partial"))
    # a partial file of a killed save, and a run killed before its first save: removed, and skipped with a note
    monkeypatch.undo()
    stale = first.parent / f".latest.ckpt.{partial_name(first).name.split('.')[3]}.999999999.partial"
    stale.write_bytes(b"half a checkpoint")
    empty = run / "logs" / "version_99"
    empty.mkdir(parents=True)
    (empty / "config.yaml").write_text("{}\n")
    cli = _train(ag_tiny, run, "--trainer.max_steps", "4", "--ckpt_path", "last")
    err = capsys.readouterr().err
    assert "removed 1 partial checkpoint file(s)" in err and not stale.exists()
    assert f"skipping {empty}: it holds no checkpoint" in err
    assert Path(cli.trainer.ckpt_path).resolve() == first.resolve() and cli.trainer.global_step == 4


def test_ckpt_path_last_without_the_link_takes_latest(tmp_path, monkeypatch):
    import train

    ckpts = tmp_path / "runs" / "logs" / "version_0" / "checkpoints"
    AtomicCheckpointIO().save_checkpoint(_state(3.0), ckpts / "latest.ckpt")  # killed before last.ckpt's link
    cfg = {"logger": None, "callbacks": [], "default_root_dir": str(tmp_path / "runs")}
    assert train.resolve_last(cfg) == ckpts / "latest.ckpt"


def test_a_build_that_fills_the_disk_is_one_line_and_a_rerun_carries_on(synthtown_tiny, tmp_path, monkeypatch,
                                                                         capsys):
    from agplace.common import files
    from datasets_tools import build as build_module
    from datasets_tools.cli import main

    args = ["build", "--dataset", "synthtown", "--root", str(synthtown_tiny), "--out", str(tmp_path / "d"),
            "--source", "local", "--tiles", str(synthtown_tiny / "tiles"), "--zoom", "20", "--size", "320",
            "--rate", "0", "--quiet"]
    real, written = files.atomic_write_bytes, []

    def fills_after_five(path, data):
        if len(written) >= 5:
            raise OSError(errno.ENOSPC, "No space left on device", str(path))
        real(path, data)
        written.append(path)

    monkeypatch.setattr(build_module, "atomic_write_bytes", fills_after_five)
    assert main(args) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: no space left on the device writing ")
    assert "run `datasets_tools build` again to carry on" in err[0]
    assert all(p.is_file() for p in written) and not list((tmp_path / "d").rglob("*.tmp"))
    monkeypatch.undo()
    assert main(args) == 0 and main(["verify", str(tmp_path / "d")]) == 0


def test_an_evaluation_that_fills_the_disk_is_one_line(ag_tiny, tmp_path, monkeypatch, capsys):
    import eval as eval_script
    from agplace.evaluation import report as report_module

    def full(path, text):
        raise OSError(errno.ENOSPC, "No space left on device", str(path))

    monkeypatch.setattr(report_module, "atomic_write_text", full)  # the report's JSON and CSV files
    with pytest.raises(SystemExit) as e:
        eval_script.main(["--baseline", "geometric", "--config", str(ROOT / "configs/synthtown.yaml"),
                          "--data.root", str(ag_tiny), "--out", str(tmp_path / "report"), "--quiet"])
    assert e.value.code == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith(f"error: no space left on the device writing {tmp_path / 'report'}")
    assert err[0].endswith(": free some space (what was already written is kept)")
