"""A dataset's tables cannot make verify vouch for, or training open, files outside the dataset and its raw
log; a path that names a FIFO, a device or a huge file is reported, never read; a duplicated row is
refused; and the record of a passing check vouches only for the dataset it checked."""

from __future__ import annotations

import csv
import hashlib
import io
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from agplace.common.paths import MAX_TILE_BYTES, confined, file_problem
from agplace.data.check import CACHE_NAME, check_dataset
from agplace.data.manifest import DatasetError, load_ag_dataset, load_grid
from datasets_tools.verify import verify

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture
def ag(ag_tiny, tmp_path) -> Path:
    """A copy of the tiny dataset (its raw files stay in the session's synthtown)."""
    out = tmp_path / "ag"
    shutil.copytree(ag_tiny, out, ignore=shutil.ignore_patterns(CACHE_NAME))
    return out


def _rows(path: Path) -> tuple[list[str], list[dict]]:
    with path.open(newline="") as f:
        r = csv.DictReader(f)
        return list(r.fieldnames), list(r)


def _write(path: Path, cols: list[str], rows: list[dict]) -> None:
    buf = io.StringIO()
    w = csv.DictWriter(buf, cols, lineterminator="\n")
    w.writeheader()
    w.writerows(rows)
    path.write_text(buf.getvalue())


def _edit_row(ag: Path, index: int, **cells) -> dict:
    cols, rows = _rows(ag / "manifest.csv")
    before = dict(rows[index])
    rows[index].update(cells)
    _write(ag / "manifest.csv", cols, rows)
    return before


def test_confined_paths_by_hand(tmp_path):
    assert confined(tmp_path, "a/b/../c.png") == tmp_path / "a/c.png"
    for bad, why in [("/etc/passwd", "not a path relative"), ("../x.png", "leaves"), ("a/../../x", "leaves"),
                     ("a\\..\\..\\x", "not a path relative"), ("", "empty"), (".", "leaves")]:
        with pytest.raises(ValueError, match=why):
            confined(tmp_path, bad)
    assert file_problem(tmp_path, 10) == "not a regular file (a folder)"
    assert file_problem(tmp_path / "none", 10) == "missing"
    assert file_problem(Path("/dev/zero"), 10) == "not a regular file (a device)"
    big = tmp_path / "big.png"
    with big.open("wb") as f:  # sparse: no disk used
        f.truncate(MAX_TILE_BYTES + 1)
    assert "more than the 64 MiB" in file_problem(big, MAX_TILE_BYTES)


@pytest.mark.parametrize("column, value", [
    ("image", "ABSOLUTE"),  # a valid image, named by its absolute path
    ("lidar", "ESCAPING"),  # a valid scan, reached through ../
    ("aerial_roadmap", "ESCAPING"),
])
def test_a_path_outside_its_root_is_reported_by_verify_and_refused_by_the_loader(ag, column, value):
    _, rows = _rows(ag / "manifest.csv")
    meta = json.loads((ag / "meta.json").read_text())
    root = ag if column.startswith("aerial_") else Path(meta["source_root"])
    target = (root / rows[1][column]).resolve()  # another frame's file: valid, and outside once escaped
    outside = ag.parent / "outside" / target.name
    outside.parent.mkdir()
    shutil.copy(target, outside)
    rel = str(outside) if value == "ABSOLUTE" else os.path.relpath(outside, root)
    assert rel.startswith(("/", ".."))
    _edit_row(ag, 0, **{column: rel})
    rep = verify(ag, progress=False)
    assert len(rep.problems) == 1 and "manifest.csv:2 (" in rep.problems[0] and f"{column} path" in rep.problems[0]
    assert outside not in rep.checked  # never opened
    with pytest.raises(DatasetError, match=rf"manifest.csv:2: {column} path .*(not a path relative|leaves)"):
        load_ag_dataset(ag)
    with pytest.raises(DatasetError, match=rf"manifest.csv:2 \(.*\): {column} path .*found by the dataset check"):
        check_dataset(ag)


def test_a_fifo_a_device_and_a_huge_file_are_reported_without_being_read(ag):
    cols, rows = _rows(ag / "manifest.csv")
    fifo = ag / "aerial" / "roadmap" / "fifo.png"
    os.mkfifo(fifo)
    (ag / "aerial" / "satellite" / "zero.png").symlink_to("/dev/zero")  # a link inside the folder, to a device
    big = ag / "aerial" / "roadmap" / "big.png"
    with big.open("wb") as f:
        f.truncate(MAX_TILE_BYTES + 1)
    rows[0]["aerial_roadmap"] = "aerial/roadmap/fifo.png"
    rows[0]["aerial_satellite"] = "aerial/satellite/zero.png"
    rows[1]["aerial_roadmap"] = "aerial/roadmap/big.png"
    _write(ag / "manifest.csv", cols, rows)
    # in a process of its own, with a time limit: a FIFO opened for reading would block it for good
    run = subprocess.run([sys.executable, "-m", "datasets_tools", "verify", str(ag)], capture_output=True,
                         text=True, timeout=120, cwd=ROOT, check=False)
    assert run.returncode == 1
    assert f"{fifo}: roadmap tile not a regular file (a FIFO)" in run.stdout + run.stderr
    assert "zero.png: satellite tile not a regular file (a device)" in run.stdout + run.stderr
    assert f"{big}: roadmap tile" in run.stdout + run.stderr and "more than the 64 MiB" in run.stdout + run.stderr


def test_a_duplicated_row_is_refused(ag):
    cols, rows = _rows(ag / "manifest.csv")
    _write(ag / "manifest.csv", cols, [*rows, rows[3]])
    line = len(rows) + 2
    rep = verify(ag, progress=False)
    assert rep.problems == [(f"{ag / 'manifest.csv'}:{line} ({rows[3]['seq']}/{rows[3]['frame']}): the same frame "
                             "as line 5 (a duplicated row)")]
    with pytest.raises(DatasetError, match=rf"manifest.csv:{line}: frame {rows[3]['seq']}/{rows[3]['frame']} again "
                                           r"\(first on line 5\)"):
        load_ag_dataset(ag)


def test_a_grid_tile_outside_the_folder_is_refused(ag):
    cols, rows = _rows(ag / "aerial_grid.csv")
    rows[0]["aerial_roadmap"] = "../../elsewhere.png"
    _write(ag / "aerial_grid.csv", cols, rows)
    assert any("aerial_grid.csv:2: aerial_roadmap path" in p for p in verify(ag, progress=False).problems)
    with pytest.raises(DatasetError, match=r"aerial_grid.csv:2: aerial_roadmap path '../../elsewhere.png' leaves"):
        load_grid(load_ag_dataset(ag))


def test_the_check_is_remembered_only_for_the_dataset_it_checked(ag):
    assert check_dataset(ag) is True  # ran
    assert check_dataset(ag) is False  # remembered
    record = json.loads((ag / CACHE_NAME).read_text())
    # the forged record of the issue: no files, so its stamp is the hash of nothing, which it matches
    (ag / CACHE_NAME).write_text(json.dumps({"source_root": None, "stamp": hashlib.sha256(b"").hexdigest(),
                                             "files": []}))
    assert check_dataset(ag) is True
    # a record of an older check (another version) is not reused
    stale = dict(record, version="1:0.0.0")
    (ag / CACHE_NAME).write_text(json.dumps(stale))
    assert check_dataset(ag) is True
    # a record that leaves out a file the manifest names is not reused, even with a matching stamp
    from agplace.data import check as check_module

    rec = json.loads((ag / CACHE_NAME).read_text())
    files = [Path(p) for p in rec["files"] if not p.endswith("0000000003.png")]
    (ag / CACHE_NAME).write_text(json.dumps(dict(rec, files=[str(p) for p in files],
                                                 stamp=check_module._stamp(files))))
    assert check_dataset(ag) is True
    # a manifest edited after the check (a bad row that the old record would have let through) is checked
    _edit_row(ag, 0, lat="abc")
    with pytest.raises(DatasetError, match="non-numeric field"):
        check_dataset(ag)
