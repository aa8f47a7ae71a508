"""``build --force`` removes only what a build wrote, and ``--out`` never overlaps what the build reads:
a PNG under aerial/ without an agplace provenance record, a file under ground/ outside what a build makes
there, are left in place and counted in one log line; an --out that is, lies inside or holds --root or
--tiles is refused with one ``error:`` line and exit status 2 before anything is written."""

from __future__ import annotations

import dataclasses
import os
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

from agplace.common import provenance
from datasets_tools.build import BuildConfig, BuildError, build
from datasets_tools.cli import main as cli_main
from datasets_tools.derived import MARKER, DerivedFiles
from datasets_tools.fetch import FetchPolicy
from datasets_tools.frames import ReadResult
from datasets_tools.plan import plan_build
from datasets_tools.readers import read_frames
from datasets_tools.sources import LocalSource


@pytest.fixture(scope="module")
def frames(synthtown_tiny: Path) -> ReadResult:
    """The first 12 frames of the first drive: a small, quick build."""
    res = read_frames("synthtown", synthtown_tiny)
    return ReadResult(res.frames[:12], [])


def _build(root: Path, out: Path, frames: ReadResult, every: int = 1, force: bool = False, log=lambda *a: None):
    cfg = BuildConfig(dataset="synthtown", root=root, out=out, maptypes=["satellite"], every=every, force=force)
    return build(cfg, frames, LocalSource(20, 320, root / "tiles"), FetchPolicy(rate=0), None, progress=False, log=log)


def _png(value: int) -> bytes:
    ok, buf = cv2.imencode(".png", np.full((8, 8, 3), value, np.uint8))
    assert ok
    return buf.tobytes()


def _plant(files: dict[Path, bytes]) -> dict[Path, bytes]:
    for path, data in files.items():
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_bytes(data)
    return files


def _left_lines(logged: list[str]) -> list[str]:
    return [m for m in logged if "no build wrote" in m]


def test_force_removes_another_builds_tiles_and_leaves_the_users(synthtown_tiny, frames, tmp_path):
    out = tmp_path / "ds"
    _build(synthtown_tiny, out, frames)
    seq = frames.frames[0].seq
    mine = _plant({out / f"aerial/satellite/{seq}/mine.png": _png(7),  # a PNG beside the tiles
                   out / "aerial/notes/overview.png": _png(9),  # a folder of the user's own
                   # a text chunk under the provenance keyword that is no provenance record
                   out / f"aerial/satellite/{seq}/tagged.png": provenance.embed(_png(3), {"by": "me"})})
    logged: list[str] = []
    rep = _build(synthtown_tiny, out, frames, every=2, force=True, log=logged.append)
    assert rep.removed == 6  # the other build's tiles: its provenance says a build wrote them
    assert {p: p.read_bytes() for p in mine} == mine  # the user's files, untouched
    tiles = {p for p in (out / "aerial").rglob("*.png") if provenance.is_record(provenance.read(p))}
    assert len(tiles) == 6 and not tiles & set(mine)
    left = _left_lines(logged)
    assert len(left) == 1 and "kept 3 files" in left[0] and any(str(p) in left[0] for p in mine), logged


def test_files_no_build_wrote_do_not_block_a_rebuild(synthtown_tiny, frames, tmp_path):
    out = tmp_path / "ds"
    _build(synthtown_tiny, out, frames)
    mine = _plant({out / "aerial/satellite/extra.png": _png(1)})
    logged: list[str] = []
    rep = _build(synthtown_tiny, out, frames, log=logged.append)  # no --force: it resumes
    assert rep.reused == 12 and rep.written == 0 and rep.removed == 0
    assert {p: p.read_bytes() for p in mine} == mine
    left = _left_lines(logged)
    assert len(left) == 1 and "kept 1 file that" in left[0] and str(next(iter(mine))) in left[0], logged


def _with_ground(frames: ReadResult, version: int) -> ReadResult:
    """``frames`` with a derived image column (``ground/test_pano/<seq>/<frame>.bin``) made by ``version``."""
    d = DerivedFiles("image", "test_pano", ".bin", {"kind": "test", "version": version},
                     {(f.seq, f.frame): f.frame for f in frames.frames},
                     lambda root, frame: f"v{version} frame {frame}".encode())
    fs = [dataclasses.replace(f, image=d.relpath(f.seq, f.frame)) for f in frames.frames]
    return ReadResult(fs, [], derived={"image": d})


def test_force_removes_only_the_ground_files_a_build_made(synthtown_tiny, frames, tmp_path):
    out = tmp_path / "ds"
    _build(synthtown_tiny, out, _with_ground(frames, 1))
    seq, pano = frames.frames[0].seq, out / "ground/test_pano"
    assert len(list(pano.rglob("*.bin"))) == 12 and (pano / MARKER).is_file()
    mine = _plant({pano / seq / "notes.txt": b"mine",  # beside the build's files
                   pano / "readme.txt": b"mine",
                   out / "ground/photos/0000000001.bin": b"mine",  # a build's name, but no build's folder
                   out / "ground/list.txt": b"mine"})
    logged: list[str] = []
    rep = _build(synthtown_tiny, out, _with_ground(frames, 2), force=True, log=logged.append)  # other parameters
    assert rep.removed == 12 and rep.derived_written == 12 and rep.derived_reused == 0
    assert (pano / seq / f"{frames.frames[0].frame:010d}.bin").read_bytes().startswith(b"v2 ")
    assert {p: p.read_bytes() for p in mine} == mine
    left = _left_lines(logged)
    assert len(left) == 1 and "kept 4 files" in left[0], logged
    logged.clear()
    rep = _build(synthtown_tiny, out, frames, force=True, log=logged.append)  # no ground files at all now
    assert rep.removed == 13  # the 12 files and the folder's marker
    assert {p: p.read_bytes() for p in mine} == mine
    assert sorted(p for p in (out / "ground").rglob("*") if p.is_file()) == sorted(mine)
    assert len(_left_lines(logged)) == 1


@pytest.fixture()
def raw(synthtown_tiny, tmp_path) -> Path:
    """A copy of synthtown tiny made of links to its files: whatever a build did there, the session's
    town stays as it is."""
    shutil.copytree(synthtown_tiny, tmp_path / "raw", copy_function=os.symlink)
    return tmp_path / "raw"


def _tree(folder: Path) -> set[Path]:
    return set(folder.rglob("*"))


@pytest.mark.parametrize("case", ["out=root", "out in root", "root in out", "out=tiles", "out in tiles",
                                  "tiles in out"])
def test_out_overlapping_what_the_build_reads_is_refused(case, raw, tmp_path, capsys):
    tiles = tmp_path / ("work" if case == "tiles in out" else "") / "pyramid"  # apart from --root
    shutil.copytree(raw / "tiles", tiles, symlinks=True)
    out = {"out=root": raw, "out in root": raw / "ag", "root in out": tmp_path, "out=tiles": tiles,
           "out in tiles": tiles / "ag", "tiles in out": tmp_path / "work"}[case]
    before = _tree(tmp_path)
    code = cli_main(["build", "--dataset", "synthtown", "--root", str(raw), "--out", str(out), "--source", "local",
                     "--tiles", str(tiles), "--maptypes", "satellite", "--every", "20", "--quiet"])
    err = capsys.readouterr().err
    assert code == 2, err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), err
    flag, other = ("--root", raw) if "root" in case else ("--tiles", tiles)
    assert f"--out {out}" in lines[0] and f"{flag} {other}" in lines[0], err
    assert _tree(tmp_path) == before  # nothing written


def test_build_and_its_plan_refuse_an_out_inside_the_raw_log(raw, frames):
    cfg = BuildConfig(dataset="synthtown", root=raw, out=raw / "data_poses" / "ag", maptypes=["satellite"])
    source = LocalSource(20, 320, raw / "tiles")
    with pytest.raises(BuildError, match=r"--out .*ag lies inside --root .*raw \(the raw log\)"):
        build(cfg, frames, source, FetchPolicy(), None, progress=False, log=lambda *a: None)
    with pytest.raises(BuildError, match="lies inside --root"):
        plan_build(cfg, frames, source, None)
    assert not (raw / "data_poses" / "ag").exists()
