"""Bad data is found before the first step and said in one line: LiDAR files that are not whole points,
all-NaN clouds, non-numeric manifest fields, the setup check and its cache, errors from loader workers,
and mistakes on the train.py / eval.py command lines."""

from __future__ import annotations

import csv
import json
import os
import shutil
from pathlib import Path

import numpy as np
import pytest
from torch.utils.data import DataLoader

import eval as agp_eval
import train
from agplace.data import AGDataModule, DatasetError, SampleError, collate, error_line, load_points
from agplace.data.check import check_dataset
from datasets_tools.build import BuildConfig, build
from datasets_tools.fetch import FetchPolicy
from datasets_tools.kitti360_format import read_velodyne
from datasets_tools.readers import read_frames
from datasets_tools.sources import LocalSource
from datasets_tools.verify import verify

ROOT = Path(__file__).resolve().parents[1]
CFG = str(ROOT / "configs/synthtown.yaml")
SMALL = ["--data.image_short_side", "48", "--data.tile_resize", "64", "--data.batch_size", "4",
         "--data.num_workers", "0", "--model.miner.init_args.n_candidates", "8",
         "--model.miner.init_args.n_negatives", "2",
         "--trainer.accelerator", "cpu", "--trainer.max_steps", "2", "--trainer.limit_val_batches", "0",
         "--trainer.enable_progress_bar", "false", "--trainer.logger", "false"]


@pytest.fixture()
def small(synthtown_tiny, tmp_path) -> Path:
    """An AG dataset of 24 frames of synthtown tiny (12 of its first drive and of its last) whose raw files
    are copies of its own, so they can be damaged."""
    res = read_frames("synthtown", synthtown_tiny)
    frames = [f for f in res.frames if f.seq == res.frames[0].seq][:12] + \
             [f for f in res.frames if f.seq == res.frames[-1].seq][:12]
    raw = tmp_path / "raw"
    shutil.copytree(synthtown_tiny / "calibration", raw / "calibration")  # the camera's ground-plane view reads it
    for f in frames:
        for rel in (f.image, f.lidar):
            (raw / rel).parent.mkdir(parents=True, exist_ok=True)
            shutil.copyfile(synthtown_tiny / rel, raw / rel)
    out = tmp_path / "ag"
    cfg = BuildConfig(dataset="synthtown", root=synthtown_tiny, out=out, maptypes=["satellite", "roadmap"])
    build(cfg, type(res)(frames, []), LocalSource(20, 320, synthtown_tiny / "tiles"), FetchPolicy(), None,
          progress=False, log=lambda *a: None)
    meta = json.loads((out / "meta.json").read_text())
    meta["source_root"] = str(raw)
    (out / "meta.json").write_text(json.dumps(meta, indent=2))
    assert verify(out, progress=False).problems == []
    return out


def _rows(ds: Path) -> list[dict]:
    with (ds / "manifest.csv").open(newline="") as f:
        return list(csv.DictReader(f))


def _raw(ds: Path, row: dict, col: str) -> Path:
    return Path(json.loads((ds / "meta.json").read_text())["source_root"]) / row[col]


def _dm(ds: Path, **kw) -> AGDataModule:
    return AGDataModule(str(ds), image_short_side=48, tile_resize=64, batch_size=4, num_workers=0, val_ratio=0.2,
                        **kw)


def test_lidar_file_with_trailing_bytes_is_an_error(small):
    lidar = _raw(small, _rows(small)[3], "lidar")
    n = len(load_points(lidar))
    lidar.write_bytes(lidar.read_bytes() + b"\0\0\0")  # 16 N + 3 bytes
    with pytest.raises(SampleError, match=f"{lidar}: {16 * n + 3} bytes is not a whole number of 16-byte points"):
        load_points(lidar)
    with pytest.raises(ValueError, match="not a whole number"):
        read_velodyne(lidar)
    assert any(str(lidar) in p for p in verify(small, progress=False).problems)


def test_all_nan_cloud_fails_verify(small):
    lidar = _raw(small, _rows(small)[5], "lidar")
    np.full((100, 4), np.nan, np.float32).tofile(lidar)
    probs = verify(small, progress=False).problems
    assert len(probs) == 1 and str(lidar) in probs[0] and "no finite point" in probs[0]


def test_non_numeric_lat_is_found_before_training(small):
    text = (small / "manifest.csv").read_text().splitlines()
    header = text[0].split(",")
    cells = text[2].split(",")
    cells[header.index("lat")] = "abc"
    text[2] = ",".join(cells)
    (small / "manifest.csv").write_text("\n".join(text) + "\n")
    probs = verify(small, progress=False).problems
    assert len(probs) == 1 and "manifest.csv:3" in probs[0] and "abc" in probs[0]
    with pytest.raises(DatasetError, match=r"manifest.csv:3 .*abc.*datasets_tools verify") as e:
        _dm(small).setup("fit")
    assert "\n" not in str(e.value)


def test_setup_check_finds_a_bad_tile_and_is_cached(small):
    assert check_dataset(small) is True  # ran
    assert check_dataset(small) is False  # reused: nothing changed
    tile = small / _rows(small)[7]["aerial_roadmap"]
    tile.write_bytes(tile.read_bytes()[:300])
    with pytest.raises(DatasetError, match=f"{tile}: roadmap tile not decodable"):
        _dm(small).setup("fit")
    with pytest.raises(DatasetError):  # a failed check is not remembered
        check_dataset(small)


def test_setup_check_notices_a_changed_file(small):
    assert check_dataset(small) is True
    lidar = _raw(small, _rows(small)[2], "lidar")
    st = lidar.stat()
    os.utime(lidar, ns=(st.st_atime_ns, st.st_mtime_ns + 10**9))
    assert check_dataset(small) is True  # re-checked: the file changed


def test_bad_file_stops_training_before_the_first_step_in_one_line(small, tmp_path, capsys):
    img = _raw(small, _rows(small)[1], "image")
    img.write_bytes(b"not a png")
    with pytest.raises(SystemExit) as e:
        train.main(["fit", "--config", CFG, "--data.root", str(small), *SMALL,
                    "--trainer.default_root_dir", str(tmp_path / "run")])
    assert e.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and str(img) in err[0] and "camera image not decodable" in err[0], err
    assert not list((tmp_path / "run").rglob("*.ckpt"))


def test_worker_error_is_one_line_naming_the_file_and_row(small):
    rows = _rows(small)
    img = _raw(small, rows[1], "image")
    img.write_bytes(b"not a png")
    dm = _dm(small, check_files=False)
    dm.setup("fit")
    loader = DataLoader(dm.ground("train"), batch_size=4, num_workers=1, collate_fn=collate)
    with pytest.raises(SampleError) as e:
        list(loader)
    assert "DataLoader worker" in str(e.value)  # it did cross a worker
    line = error_line(e.value)
    assert "\n" not in line and str(img) in line
    assert f"manifest.csv line 3, frame {rows[1]['seq']}/{rows[1]['frame']}" in line


@pytest.mark.parametrize("args, says", [
    (["--data.batchsize", "4"], "unrecognized arguments: --data.batchsize"),
    (["--data.batch_size", "abc"], 'Parser key "data.batch_size"'),
    (["--data.batch_size", "-4"], "data.batch_size must be >= 1, got -4"),
    (["--model.sensor_dropout", "1.5"], "sensor_dropout must lie in [0, 1]"),
])
def test_train_cli_mistakes_are_one_line(args, says, small, tmp_path, capsys):
    with pytest.raises(SystemExit) as e:
        train.main(["fit", "--config", CFG, "--data.root", str(small), *args,
                    "--trainer.default_root_dir", str(tmp_path / "run"), "--trainer.logger", "false"])
    assert e.value.code == 2
    err = [ln for ln in capsys.readouterr().err.strip().splitlines() if ln.startswith("error")]
    assert len(err) == 1 and says in err[0]
    assert "Traceback" not in capsys.readouterr().err


@pytest.mark.parametrize("args, says", [
    (["--data.batchsize", "4"], "unrecognized arguments: --data.batchsize"),
    (["--data.batch_size", "abc"], 'Parser key "data.batch_size"'),
    (["--data.batch_size", "-4"], "data.batch_size must be >= 1, got -4"),
    (["--split", "nope"], "invalid choice: 'nope'"),
    (["--ks", "one"], "invalid int value: 'one'"),
])
def test_eval_cli_mistakes_are_one_line(args, says, small, tmp_path, capsys):
    ckpt = tmp_path / "x.ckpt"
    ckpt.write_bytes(b"")
    with pytest.raises(SystemExit) as e:
        agp_eval.main(["--config", CFG, "--ckpt", str(ckpt), "--data.root", str(small), *args])
    msg = str(e.value.code) if e.value.code not in (2, None) else capsys.readouterr().err
    lines = [ln for ln in msg.strip().splitlines() if ln]
    assert len(lines) == 1 and says in lines[0], msg


def test_worker_error_stops_train_py_in_one_line(small, tmp_path, capsys):
    """With the setup check off, a bad file is met in a loader worker: train.py still says one line, naming
    the file and the manifest row."""
    rows = _rows(small)
    tile = small / rows[4]["aerial_satellite"]
    tile.write_bytes(b"not a png")
    with pytest.raises(SystemExit) as e:
        train.main(["fit", "--config", CFG, "--data.root", str(small), *SMALL, "--data.check_files", "false",
                    "--data.num_workers", "1", "--data.cache_tiles", "false", "--trainer.max_steps", "-1",
                    "--trainer.max_epochs", "1", "--trainer.default_root_dir", str(tmp_path / "run")])
    assert e.value.code == 2
    err = [ln for ln in capsys.readouterr().err.strip().splitlines() if ln.strip()]
    assert len(err) == 1 and str(tile) in err[0] and f"manifest.csv line 6, frame {rows[4]['seq']}/" in err[0], err
