"""Each overlay of configs/baselines/ on the demo config trains through `train.py fit` and is scored by
`eval.py` like AGPlace, on synthtown tiny with tiny inputs: the loss reads the descriptor only (no modal
MVMM terms), a model is fed only what it reads (an image-only model's clouds are never voxelised), the rows
of a sensor the model does not read equal its full rows and the table says so."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import pytest
import yaml
from conftest import TINY_TRAIN_CLI
from test_lidar_image_baselines import POINTS_OVERLAYS

import agplace.module
import eval as agp_eval
import train

ROOT = Path(__file__).resolve().parents[1]
CFG = str(ROOT / "configs/synthtown.yaml")
BASELINES = {  # overlay -> (ground class, the inputs it reads)
    "image_gem": ("ImageOnlyModel", ["images"]),
    "image_netvlad": ("ImageOnlyModel", ["images"]),
    "image_mixvpr": ("ImageOnlyModel", ["images"]),
    "lidar_gem": ("LidarOnlyModel", ["voxels"]),
    "late_fusion": ("LateFusionModel", ["images", "voxels"]),
}
SMALL_EVAL = ["--data.image_short_side", "48", "--data.tile_resize", "64", "--data.num_workers", "0", "--quiet",
              "--examples", "1"]
COARSE = ["--model.voxel_size", "2.0"]
"""Fewer voxels for the models that read the LiDAR (the weights do not depend on the voxel size)."""


def test_every_overlay_in_the_folder_is_tested():
    """Here, or (the models that read the raw clouds) in tests/test_lidar_image_baselines.py."""
    tested = set(BASELINES) | set(POINTS_OVERLAYS)
    assert not set(BASELINES) & set(POINTS_OVERLAYS)
    assert {p.stem for p in (ROOT / "configs/baselines").glob("*.yaml")} == tested


FAST_BASELINE = "image_gem"
"""The one baseline trained in the fast suite (20-35 s on a loaded 2-core machine; those reading the LiDAR
twice that): the command path is the same for all of them, `make test-all` trains every one."""


@pytest.mark.parametrize("name", [n if n == FAST_BASELINE else pytest.param(n, marks=pytest.mark.slow)
                                  for n in BASELINES])
def test_a_baseline_trains_and_evaluates_through_the_commands(name, ag_tiny, tmp_path, monkeypatch):
    cls, inputs = BASELINES[name]
    overlay = str(ROOT / f"configs/baselines/{name}.yaml")
    if "voxels" not in inputs:
        def no_voxels(*args, **kwargs):
            raise AssertionError(f"the batch of {name}, a model that reads no LiDAR, was voxelised")

        monkeypatch.setattr(agplace.module, "voxelize", no_voxels)
    coarse = COARSE if "voxels" in inputs else []
    run = tmp_path / "run"
    train.main(["fit", "--config", CFG, "--config", overlay, "--data.root", str(ag_tiny), *TINY_TRAIN_CLI, *coarse,
                "--trainer.accelerator", "cpu", "--trainer.max_steps", "2", "--trainer.limit_val_batches", "0",
                "--trainer.enable_progress_bar", "false", "--trainer.log_every_n_steps", "1",
                "--trainer.default_root_dir", str(run), "--trainer.logger.init_args.save_dir", str(run)])
    config = yaml.safe_load(next(run.rglob("config.yaml")).read_text())["model"]
    assert config["ground"]["class_path"] == f"agplace.models.{cls}"
    assert config["loss"]["init_args"]["alpha"] == 0.0
    assert config["sensor_dropout"] == (0.2 if len(inputs) == 2 else 0.0)
    rows = list(csv.DictReader(next(run.rglob("metrics.csv")).open()))
    logged = [r for r in rows if r.get("train/loss")]
    assert len(logged) == 2 and all(float(r["train/triplet"]) >= 0 and r["train/contrastive"] for r in logged)
    assert "train/mvmm_g2d" not in rows[0] and "train/mvmm_g3d" not in rows[0]  # no modal embeddings

    out = tmp_path / "report"
    metrics = agp_eval.main(["--config", CFG, "--config", overlay, "--ckpt", str(next(run.rglob("last.ckpt"))),
                             "--data.root", str(ag_tiny), "--maptype", "satellite", "--drop", "none", "image",
                             "lidar", "--embedding", "pca", "--out", str(out), *SMALL_EVAL, *coarse])
    saved = json.loads((out / "metrics.json").read_text())
    assert saved["ground_inputs"] == inputs == metrics["ground_inputs"]
    recall = {r["drop"]: r["thresholds"]["25"]["recall"] for r in saved["results"]}
    assert set(recall) == {"none", "image", "lidar"}
    for rec in recall.values():
        assert 0 <= rec["1"] <= rec["5"] <= rec["10"] <= 100
    text = (out / "table.txt").read_text()
    if len(inputs) == 2:
        assert "note:" not in text
    else:  # the rows of the sensor it never reads are its full rows, and the table says so
        unread = "lidar" if inputs == ["images"] else "image"
        assert recall[unread] == recall["none"]
        assert "note: the ground model reads the " + ("camera" if unread == "lidar" else "LiDAR") + " only" in text
