"""Builds never mislabel or clash: provenance and fingerprints, --force, the folder lock, stale
temporaries, file modes under the umask."""

from __future__ import annotations

import json
import os
import shutil
import stat
import subprocess
import sys
from pathlib import Path

import pytest

from agplace.common import provenance
from agplace.common.files import LOCK_NAME, FolderLocked, OutputLock
from datasets_tools.build import BuildConfig, BuildError, build
from datasets_tools.cli import main as cli_main
from datasets_tools.fetch import FetchPolicy
from datasets_tools.readers import read_frames
from datasets_tools.serve import serve_in_thread
from datasets_tools.sources import LocalSource, XYZSource
from datasets_tools.verify import verify

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def frames(synthtown_tiny: Path):
    """The first 12 frames of the first drive (plus nothing skipped): a small, quick build."""
    res = read_frames("synthtown", synthtown_tiny)
    return type(res)(res.frames[:12], [])


def _build(root: Path, out: Path, frames, zoom: int = 20, size: int = 320, maptypes=("satellite",), every: int = 1,
           tiles: Path | None = None, force: bool = False, log=lambda *a: None, url: str | None = None):
    cfg = BuildConfig(dataset="synthtown", root=root, out=out, maptypes=list(maptypes), zoom=zoom, size=size,
                      every=every, force=force)
    source = XYZSource(zoom, size, url, "agplace-tests/1.0") if url else LocalSource(zoom, size, tiles or root / "tiles")
    return build(cfg, frames, source, FetchPolicy(rate=0), out / ".cache", progress=False, log=log)


def _tiles(out: Path) -> list[Path]:
    return sorted((out / "aerial").rglob("*.png"))


CHANGES = {"zoom": {"zoom": 19}, "size": {"size": 256}, "maptypes": {"maptypes": ("roadmap",)},
           "every": {"every": 2}, "tiles": {"tiles": "copy"}, "source": {"url": "serve"}}


@pytest.mark.parametrize("change", sorted(CHANGES))
def test_rebuild_with_other_parameters_is_refused_then_forced(change, synthtown_tiny, frames, tmp_path):
    out = tmp_path / "ds"
    _build(synthtown_tiny, out, frames)
    before = {p: p.read_bytes() for p in out.rglob("*") if p.is_file()}
    kw = dict(CHANGES[change])
    if kw.get("tiles") == "copy":  # the same pyramid in another folder: another --tiles
        kw["tiles"] = tmp_path / "tiles-copy"
        shutil.copytree(synthtown_tiny / "tiles", kw["tiles"])
    server = None
    if kw.get("url") == "serve":  # the same pyramid through the xyz source: another --source
        server, _ = serve_in_thread(synthtown_tiny / "tiles")
        kw["url"] = f"http://127.0.0.1:{server.server_address[1]}/{{maptype}}/{{z}}/{{x}}/{{y}}.png"
    try:
        _rebuild(synthtown_tiny, out, frames, before, kw, change)
    finally:
        if server is not None:
            server.shutdown()
            server.server_close()


def _rebuild(synthtown_tiny, out, frames, before, kw, change):
    with pytest.raises(BuildError, match="other parameters.*--force"):
        _build(synthtown_tiny, out, frames, **kw)
    assert {p: p.read_bytes() for p in out.rglob("*") if p.is_file()} == before  # nothing was touched
    logged = []
    rep = _build(synthtown_tiny, out, frames, force=True, log=logged.append, **kw)
    assert any("--force" in m for m in logged)
    meta = json.loads((out / "meta.json").read_text())
    assert verify(out, progress=False).problems == []
    listed = set()
    for line in (out / "manifest.csv").read_text().splitlines()[1:]:
        listed.update(c for c in line.split(",") if c.startswith("aerial/"))
    assert {str(p.relative_to(out)) for p in _tiles(out)} == listed  # nothing the manifest does not list
    for p in _tiles(out):
        rec = provenance.read(p)
        assert (rec["zoom"], rec["size"], rec["maptype"]) == (meta["zoom"], meta["size_px"], p.parts[-3])
    if change in ("zoom", "size", "tiles", "source"):
        assert rep.written == len(listed) and rep.reused == 0
    if change in ("maptypes", "every"):
        assert rep.removed > 0


def test_rebuild_with_the_same_parameters_resumes(synthtown_tiny, frames, tmp_path):
    out = tmp_path / "ds"
    _build(synthtown_tiny, out, frames)
    rep = _build(synthtown_tiny, out, frames)
    assert rep.written == 0 and rep.reused == 12


def test_verify_checks_each_tiles_provenance(synthtown_tiny, frames, tmp_path):
    a, b = tmp_path / "z20", tmp_path / "z19"
    _build(synthtown_tiny, a, frames, zoom=20)
    _build(synthtown_tiny, b, frames, zoom=19)
    assert verify(a, progress=False).problems == []
    tile = _tiles(a)[3]
    shutil.copyfile(b / tile.relative_to(a), tile)  # same size, another zoom
    probs = verify(a, progress=False).problems
    assert len(probs) == 1 and str(tile) in probs[0] and "zoom 19 -> 20" in probs[0]
    other = _tiles(a)[4]
    shutil.copyfile(_tiles(a)[5], other)  # the right parameters, the wrong place
    probs = verify(a, progress=False).problems
    assert any(str(other) in p and "centre" in p for p in probs)
    # meta.json edited to describe another zoom: its own fingerprint disagrees
    meta = json.loads((b / "meta.json").read_text())
    meta["zoom"] = 20
    (b / "meta.json").write_text(json.dumps(meta))
    assert any("zoom 20 but the build's fingerprint says 19" in p for p in verify(b, progress=False).problems)
    # a dataset from before provenance: a problem for verify, a warning when not required
    meta = json.loads((a / "meta.json").read_text())
    del meta["fingerprint"]
    (a / "meta.json").write_text(json.dumps(meta))
    assert any("no build fingerprint" in p for p in verify(a, progress=False).problems)
    rep = verify(a, progress=False, require_provenance=False)
    assert rep.warnings and not any("fingerprint" in p for p in rep.problems)


_HOLD = """
import sys, time
from agplace.common.files import OutputLock
with OutputLock(sys.argv[1], "build"):
    print("held", flush=True)
    time.sleep(60)
"""


def test_a_second_build_into_the_same_folder_stops(synthtown_tiny, frames, tmp_path, capsys):
    out = tmp_path / "ds"
    holder = subprocess.Popen([sys.executable, "-c", _HOLD, str(out)], cwd=ROOT, stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "held"
        with pytest.raises(FolderLocked, match=f"PID {holder.pid}"):
            _build(synthtown_tiny, out, frames)
        args = ["build", "--dataset", "synthtown", "--root", str(synthtown_tiny), "--out", str(out), "--source", "local",
                "--tiles", str(synthtown_tiny / "tiles"), "--maptypes", "satellite", "--quiet"]
        assert cli_main(args) == 2
        err = capsys.readouterr().err.strip()
        assert err.count("\n") == 0 and f"PID {holder.pid}" in err and "another build" in err
        assert not (out / "manifest.csv").exists()
    finally:
        holder.kill()
        holder.wait()
    # the holder was killed: its lock file is stale and is taken over
    assert (out / LOCK_NAME).read_text().startswith(f"PID {holder.pid}")
    logged = []
    _build(synthtown_tiny, out, frames, log=logged.append)
    assert any("no longer running" in m and str(holder.pid) in m for m in logged)
    assert not (out / LOCK_NAME).exists() and (out / "manifest.csv").is_file()


def test_lock_is_exclusive_within_a_process_too(tmp_path):
    with OutputLock(tmp_path, "build"), pytest.raises(FolderLocked):
        OutputLock(tmp_path, "build").acquire()
    with OutputLock(tmp_path, "build") as again:
        assert again.stale is None


def test_rerun_removes_stale_temporaries(synthtown_tiny, frames, tmp_path):
    out = tmp_path / "ds"
    _build(synthtown_tiny, out, frames)
    tile = _tiles(out)[0]
    left = [tile.parent / f".{tile.name}.k3j_x9Qa.tmp", out / ".manifest.csv.abcdefgh.tmp"]
    for p in left:
        p.write_bytes(b"half a file")
    mine = out / ".notes.tmp"  # not named like our temporaries: kept
    mine.write_text("user file")
    logged = []
    rep = _build(synthtown_tiny, out, frames, log=logged.append)
    assert rep.temporaries == 2 and not any(p.exists() for p in left) and mine.exists()
    assert any("temporary files" in m for m in logged)


def _modes(root: Path) -> set[int]:
    return {stat.S_IMODE(p.stat().st_mode) for p in root.rglob("*") if p.is_file()}


@pytest.mark.parametrize("umask", [0o022, 0o077])
def test_build_outputs_honour_the_umask(umask, synthtown_tiny, tmp_path):
    out = tmp_path / "ds"
    cmd = (f"umask {umask:03o} && exec {sys.executable} -m datasets_tools build --dataset synthtown --root "
           f"{synthtown_tiny} --out {out} --source local --tiles {synthtown_tiny / 'tiles'} --maptypes satellite "
           "--every 20 --grid 100 --quiet")
    subprocess.run(["bash", "-c", cmd], cwd=ROOT, check=True, capture_output=True)
    assert _modes(out) == {0o666 & ~umask}
    assert {"manifest.csv", "meta.json", "aerial_grid.csv"} <= {p.name for p in out.iterdir()}


def test_synthtown_files_honour_the_umask(synthtown_tiny):
    umask = os.umask(0o022)
    os.umask(umask)
    assert _modes(synthtown_tiny) == {0o666 & ~umask}
