"""Oxford RobotCar end to end on a fixture of several drives in the Radar RobotCar layout (INS in NED,
Bayer-gbrg camera PNGs, Velodyne float32 4 x N binaries): the reader records the formats, the build writes
them into the manifest, training reads the files by them, and eval.py runs the paper's ground-ground
protocol (Table 3: query drives against database drives, AR@1 and AR@1% at 25 m), whose numbers are
checked against a brute-force computation on the descriptors the report saved."""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path

import numpy as np
import pytest
from helpers.fixtures_raw import (
    DRIVE_FRAMES,
    ROBOTCAR_DRIVES,
    drive_scene,
    write_robotcar_drives,
    write_tile_pyramid,
)
from helpers.ground_ground_reference import brute_force

REPO = Path(__file__).resolve().parents[1]
CFG = str(REPO / "configs/synthtown.yaml")
SMALL = ["--data.camera_view", "perspective", "--data.image_short_side", "32", "--data.tile_crop", "128",
         "--data.tile_resize", "32", "--data.num_workers", "0"]
"""The demo config at fixture size; the perspective camera (the bird's-eye view needs KITTI-360 calibration)."""
ZOOM, SIZE = 19, 128


@pytest.fixture(scope="module")
def robotcar(tmp_path_factory):
    """(raw root, AG dataset, truth) of three drives; half of each drive's frames are the test split."""
    from datasets_tools.build import BuildConfig, build
    from datasets_tools.fetch import FetchPolicy
    from datasets_tools.readers import read_frames
    from datasets_tools.sources import LocalSource

    base = tmp_path_factory.mktemp("robotcar")
    root, out, tiles = base / "raw", base / "ag", base / "tiles"
    truth = write_robotcar_drives(root)
    result = read_frames("robotcar", root, lidar="velodyne_left")
    lat = np.array([f.lat for f in result.frames])
    lon = np.array([f.lon for f in result.frames])
    write_tile_pyramid(tiles, lat, lon, ZOOM)
    cfg = BuildConfig(dataset="robotcar", root=root, out=out, maptypes=["satellite", "roadmap"], zoom=ZOOM, size=SIZE,
                      train_ratio=0.5)
    build(cfg, result, LocalSource(ZOOM, SIZE, tiles), FetchPolicy(), None, progress=False, log=lambda *a: None)
    return root, out, truth, result


def test_reader_and_build_record_the_formats(robotcar):
    from agplace.data import load_ag_dataset
    from agplace.data.io import load_points, load_rgb
    from datasets_tools.verify import verify

    _root, out, truth, result = robotcar
    assert not result.skipped and len(result.frames) == len(ROBOTCAR_DRIVES) * DRIVE_FRAMES
    for f in result.frames:
        assert f.image_format == "bayer_gbrg" and f.lidar_format == "robotcar_velodyne_f32_4xN"
        want = truth[f.seq]["heading"]  # ENU; the INS said pi/2 (east) or -pi/2 (west) in NED
        assert abs((f.yaw - want + math.pi) % (2 * math.pi) - math.pi) < 1e-8
    rows = list(csv.DictReader((out / "manifest.csv").open()))
    assert {r["image_format"] for r in rows} == {"bayer_gbrg"}
    assert {r["lidar_format"] for r in rows} == {"robotcar_velodyne_f32_4xN"}
    assert verify(out, progress=False).problems == []
    ds = load_ag_dataset(out)
    f = ds.frames[3]
    t = truth[f.seq]
    j = int(np.flatnonzero(t["cam_t"] == int(Path(f.image).stem))[0])
    scene = drive_scene(t["e"][j], t["n"][j], t["heading"])
    rgb = load_rgb(f.image, f.image_format)  # demosaiced: the scene's colours, not a grey mosaic
    assert rgb.shape == scene.shape and np.abs(rgb[2:-2, 2:-2].astype(int) - scene[2:-2, 2:-2]).mean() < 6
    raw = np.fromfile(f.lidar, np.float32).reshape(4, -1)
    np.testing.assert_array_equal(load_points(f.lidar, f.lidar_format), raw.T)


@pytest.fixture(scope="module")
def checkpoint(robotcar, tmp_path_factory):
    """last.ckpt of `train.py fit` for 2 steps on the RobotCar fixture (files read by their formats,
    the data check included)."""
    import train

    _, out, _, _ = robotcar
    run = tmp_path_factory.mktemp("run")
    train.main(["fit", "--config", CFG, "--data.root", str(out), *SMALL, "--data.batch_size", "4",
                "--model.miner.init_args.n_candidates", "20", "--model.miner.init_args.n_negatives", "2",
                "--trainer.accelerator", "cpu", "--trainer.max_steps", "2", "--trainer.limit_val_batches", "0",
                "--trainer.enable_progress_bar", "false", "--trainer.default_root_dir", str(run),
                "--trainer.logger.init_args.save_dir", str(run)])
    return next(run.rglob("last.ckpt"))


@pytest.mark.slow  # a minute or more on 2 cores: `make test-all` runs it
def test_eval_ground_ground_all_against_all(robotcar, checkpoint, tmp_path):
    import eval as agp_eval

    _, out, _, _ = robotcar
    report = tmp_path / "report"
    metrics = agp_eval.main(["--config", CFG, "--ckpt", str(checkpoint), "--data.root", str(out), *SMALL,
                             "--protocol", "ground-ground", "--drop", "none", "lidar", "--backend", "torch",
                             "--out", str(report), "--quiet"])
    for name in ("metrics.json", "per_query.csv", "recall_curve.png", "ground_descriptors.npz", "table.txt"):
        assert (report / name).is_file() and (report / name).stat().st_size > 0, name
    saved = json.loads((report / "metrics.json").read_text())
    assert saved["protocol"] == "ground-ground" and saved["split"] == "test"
    drives = sorted(ROBOTCAR_DRIVES)
    pairs = [(a, b) for a in drives for b in drives if a != b]
    assert [tuple(p) for p in saved["pairs"]] == pairs and saved["query_drives"] == drives
    assert saved["counts"]["queries"] == saved["counts"]["database"] == len(ROBOTCAR_DRIVES) * DRIVE_FRAMES // 2
    npz = np.load(report / "ground_descriptors.npz")
    seq, xy = npz["seq"].astype(str), npz["xy"]
    qi, di = npz["query_index"], npz["db_index"]
    for row in saved["results"]:
        got = row["thresholds"]["25"]
        expect = brute_force(npz[f"descriptor_{row['drop']}"][qi], npz["descriptor_none"][di], xy[qi], xy[di],
                             seq[qi], seq[di], pairs)
        assert [(p["query_seq"], p["db_seq"]) for p in got["pairs"]] == pairs
        for p, (r1, r1p, n) in zip(got["pairs"], expect):
            assert p["queries"] == n > 0 and p["k_one_percent"] == 1
            assert p["R@K"]["1"] == pytest.approx(r1) and p["R@1%"] == pytest.approx(r1p)
        assert got["AR@K"]["1"] == pytest.approx(np.mean([e[0] for e in expect]))
        assert got["AR@1%"] == pytest.approx(np.mean([e[1] for e in expect]))
        assert 0 <= got["AR@K"]["1"] <= got["AR@1%"] <= 100
    assert metrics["results"][0]["thresholds"]["25"]["AR@1%"] == saved["results"][0]["thresholds"]["25"]["AR@1%"]
    text = (report / "table.txt").read_text()
    assert "ground-ground" in text and "AR@1" in text and "AR@1%" in text and "LiDAR failing" in text
    assert "chance" in text and f"{drives[0]} -> {drives[1]}" in text
    rows = list(csv.DictReader((report / "per_query.csv").open()))
    assert len(rows) == 2 * len(pairs) * DRIVE_FRAMES // 2  # per drop, per pair, per query of its drive
    # the database descriptors are what the model gives the frames (described again through the library)
    from torch.utils.data import DataLoader

    from agplace.data import GroundDataset, collate
    from agplace.evaluation.extract import ground_descriptors
    from agplace.evaluation.loading import load_model
    from agplace.evaluation.request import EvalRequest

    module, dm, _ = load_model(EvalRequest(config=[CFG], ckpt=checkpoint, overrides=["--data.root", str(out), *SMALL],
                                           protocol="ground-ground"))
    frames = list(dm.frames["test"])
    assert [f.seq for f in frames] == list(seq) and [f.frame for f in frames] == list(npz["frame"])
    again = ground_descriptors(module, DataLoader(GroundDataset(frames, dm.image_tf, dm.point_tf), batch_size=16,
                                                  collate_fn=collate), progress=False)
    np.testing.assert_allclose(again, npz["descriptor_none"], atol=1e-5)


@pytest.mark.slow  # a minute or more on 2 cores: `make test-all` runs it
def test_eval_ground_ground_chosen_drives(robotcar, checkpoint, tmp_path, capsys):
    import eval as agp_eval

    _, out, _, _ = robotcar
    a, b, c = ROBOTCAR_DRIVES
    metrics = agp_eval.main(["--config", CFG, "--ckpt", str(checkpoint), "--data.root", str(out), *SMALL,
                             "--protocol", "ground-ground", "--query-drives", f"{a},{b}", "--db-drives", c,
                             "--out", str(tmp_path / "r"), "--quiet"])
    assert metrics["pairs"] == [[a, c], [b, c]] and metrics["db_drives"] == [c]
    assert metrics["counts"]["queries"] == DRIVE_FRAMES and metrics["counts"]["database"] == DRIVE_FRAMES // 2
    printed = capsys.readouterr().out
    assert "AR@1%" in printed and f"{a} -> {c}" in printed
    with pytest.raises(SystemExit) as err:
        agp_eval.main(["--config", CFG, "--ckpt", str(checkpoint), "--data.root", str(out), *SMALL,
                       "--protocol", "ground-ground", "--db-drives", "2099-01-01-00-00-00", "--quiet"])
    assert err.value.code == 2
    assert "--db-drives 2099-01-01-00-00-00: not a drive of the test split" in capsys.readouterr().err
