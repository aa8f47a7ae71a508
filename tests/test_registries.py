"""Tile sources and dataset readers found by name: a source and a reader defined only here (one class or
function plus its registration) build a dataset through the CLI; the built-in sources' options parse as
before; a source and a build config that disagree on zoom or size are refused before anything is fetched."""

from __future__ import annotations

import csv
import json
from collections.abc import Mapping
from pathlib import Path

import cv2
import numpy as np
import pytest

from agplace.data.io import decode_image
from datasets_tools.build import BuildConfig, BuildError, build
from datasets_tools.cli import _make_source, build_parser
from datasets_tools.cli import main as cli_main
from datasets_tools.contract import Source
from datasets_tools.fetch import FetchPolicy
from datasets_tools.frames import SkippedFrame
from datasets_tools.plan import plan_build
from datasets_tools.readers import READERS, read_frames, reader_options, register_reader
from datasets_tools.readers._common import RawFrame, finish
from datasets_tools.sources import (
    SOURCES,
    GoogleStaticSource,
    LocalSource,
    TileRequest,
    TileSource,
    WMSSource,
    XYZSource,
    register_source,
)


# ------------------------------------------------------------------------------- a reader of our own
def read_toy(root: Path, sequences: list[str] | None = None, *, heading: float = 0.0):
    """``root/toy.csv`` (seq, frame, lat, lon); frames without a position are skipped."""
    raws, skipped = [], []
    with (root / "toy.csv").open(newline="") as fh:
        for row in csv.DictReader(fh):
            if sequences is not None and row["seq"] not in sequences:
                continue
            if not row["lat"]:
                skipped.append(SkippedFrame(row["seq"], int(row["frame"]), "no position"))
                continue
            raws.append(RawFrame(row["seq"], int(row["frame"]), float(row["frame"]), float(row["lat"]),
                                 float(row["lon"]), 110.0, heading, f"img/{row['frame']}.png", ""))
    return finish(raws, skipped)


# --------------------------------------------------------------------------------- a source of our own
class SolidSource(TileSource):
    """Every crop one colour (``--solid-rgb``), from one request per map type."""

    name = "solid"
    cli_help = "one colour everywhere (a test source)"

    def __init__(self, zoom: int, size: int, rgb: tuple[int, int, int] = (40, 120, 200)) -> None:
        super().__init__(zoom, size)
        self.rgb = tuple(rgb)

    @classmethod
    def add_arguments(cls, group) -> None:
        group.add_argument("--solid-rgb", default="40,120,200", metavar="R,G,B", help="the colour")
        group.add_argument("--attribution", default="", metavar="TEXT", help="ignored")  # shared with local/xyz/wms

    @classmethod
    def from_args(cls, args, zoom: int, size: int) -> SolidSource:
        return cls(zoom, size, tuple(int(v) for v in args.solid_rgb.split(",")))

    def requests_for(self, lat: float, lon: float, maptype: str) -> list[TileRequest]:
        return [TileRequest(f"solid|{maptype}|{self.rgb}", f"solid {maptype}")]

    def send(self, session, request: TileRequest, timeout: float) -> bytes:
        img = np.zeros((8, 8, 3), np.uint8)
        img[:] = self.rgb[::-1]  # BGR for cv2
        return cv2.imencode(".png", img)[1].tobytes()

    def assemble(self, lat: float, lon: float, maptype: str, images: Mapping[str, np.ndarray]) -> np.ndarray:
        img = images[self.requests_for(lat, lon, maptype)[0].key]
        return np.ascontiguousarray(np.broadcast_to(img[:1, :1], (self.size, self.size, 3)))

    def describe(self) -> dict:
        return {"name": self.name, "rgb": list(self.rgb), "zoom": self.zoom}


class FixedZoomSolid(SolidSource):
    """A source that serves one zoom only, whatever ``--zoom`` says."""

    name = "solid-z18"

    @classmethod
    def add_arguments(cls, group) -> None:
        pass

    @classmethod
    def from_args(cls, args, zoom: int, size: int) -> FixedZoomSolid:
        return cls(18, size)


@pytest.fixture
def toys(tmp_path):
    """The toy reader and sources registered (and removed again), and a raw log for the reader."""
    rows = [("a", k, 49.0 + 1e-5 * k, 8.43) for k in range(6)] + [("b", 0, 49.001, 8.431), ("b", 1, "", "")]
    root = tmp_path / "raw"
    root.mkdir()
    with (root / "toy.csv").open("w", newline="") as fh:
        csv.writer(fh).writerows([("seq", "frame", "lat", "lon"), *rows])
    register_reader("toy", read_toy)
    register_source(SolidSource)
    register_source(FixedZoomSolid)
    yield root
    READERS.unregister("toy")
    SOURCES.unregister("solid")
    SOURCES.unregister("solid-z18")


def test_a_reader_registered_here_is_found_by_name(toys):
    res = read_frames("toy", toys, heading=0.25)
    assert [(f.seq, f.frame) for f in res.frames] == [("a", k) for k in range(6)] + [("b", 0)]
    assert [(s.seq, s.frame, s.reason) for s in res.skipped] == [("b", 1, "no position")]
    assert res.frames[3].lat == pytest.approx(49.00003) and res.frames[0].yaw == pytest.approx(0.25)
    assert len({f.utm_zone for f in res.frames}) == 1
    assert [f.seq for f in read_frames("toy", toys, ["b"]).frames] == ["b"]
    assert reader_options(READERS.lookup("toy")) == {"heading": 0.0}
    with pytest.raises(ValueError, match=r"toy reader: unknown option\(s\) camera; options: heading=0.0"):
        read_frames("toy", toys, camera="x")
    # the CLI's --dataset choices are the registry's
    args = build_parser().parse_args(["build", "--dataset", "toy", "--root", str(toys), "--out", "o",
                                      "--source", "solid"])
    assert (args.dataset, args.source, args.solid_rgb) == ("toy", "solid", "40,120,200")
    # a name is taken once
    with pytest.raises(ValueError, match="dataset 'kitti360' is already registered"):
        register_reader("kitti360", read_toy)
    register_reader("toy", read_toy)  # the same reader again: a no-op


def test_unregistered_names_are_unknown(toys):
    READERS.unregister("toy")
    try:
        with pytest.raises(ValueError, match=r"unknown dataset 'toy'; known datasets: kitti360, nuscenes"):
            read_frames("toy", toys)
        with pytest.raises(SystemExit):
            build_parser().parse_args(["build", "--dataset", "toy", "--root", ".", "--out", "o", "--source", "solid"])
    finally:
        register_reader("toy", read_toy)
    with pytest.raises(TypeError, match="TileSource subclass"):
        register_source(dict)
    with pytest.raises(TypeError, match="reader must be callable"):
        register_reader("not-callable", "datasets_tools/readers/kitti360.py")
    with pytest.raises(ValueError, match="tile source 'xyz' is already registered"):
        register_source(type("OtherXYZ", (SolidSource,), {"name": "xyz"}))


def test_a_source_registered_here_builds_a_dataset_through_the_cli(toys, tmp_path, capsys):
    out = tmp_path / "ag"
    args = ["build", "--dataset", "toy", "--root", str(toys), "--out", str(out), "--source", "solid",
            "--solid-rgb", "10,200,30", "--maptypes", "satellite,roadmap", "--zoom", "19", "--size", "48",
            "--train-ratio", "0.5", "--quiet"]
    assert cli_main(args) == 0
    with (out / "manifest.csv").open(newline="") as fh:
        rows = list(csv.DictReader(fh))
    assert [(r["seq"], r["frame"]) for r in rows] == [("a", str(k)) for k in range(6)] + [("b", "0")]
    assert [r["split"] for r in rows[:6]] == ["train"] * 3 + ["test"] * 3
    for r in rows:
        for m in ("satellite", "roadmap"):
            img = decode_image((out / r[f"aerial_{m}"]).read_bytes())
            assert img.shape == (48, 48, 3) and (img == (10, 200, 30)).all()
    meta = json.loads((out / "meta.json").read_text())
    assert meta["tile_source"] == {"name": "solid", "rgb": [10, 200, 30], "zoom": 19}
    assert (meta["zoom"], meta["size_px"], meta["dataset"]) == (19, 48, "toy")
    # one request per map type, shared by all 7 crops of it
    assert "tiles written 14, kept 0; source requests fetched 2, cached 0" in capsys.readouterr().out
    # a rerun keeps every tile
    assert cli_main(args) == 0
    assert "tiles written 0, kept 14; source requests fetched 0, cached 0" in capsys.readouterr().out
    # --help lists the source's options in a group of its own, the shared flag once
    with pytest.raises(SystemExit):
        build_parser().parse_args(["build", "--help"])
    text = capsys.readouterr().out
    assert "source solid:\n  one colour everywhere (a test source)\n" in text and "--solid-rgb R,G,B" in text
    assert text.count("--attribution TEXT  ") == 1 and "also --attribution (listed under source local)" in text
    for name in ("local", "xyz", "google", "wms"):
        assert f"\nsource {name}:\n" in text


def test_zoom_or_size_disagreeing_with_the_source_is_refused_before_fetching(toys, tmp_path, capsys):
    res = read_toy(toys)
    out, cache = tmp_path / "ag", tmp_path / "cache"
    cfg = BuildConfig(dataset="toy", root=toys, out=out, maptypes=["satellite"], zoom=20, size=64)
    for source, says in ((SolidSource(19, 64), "zoom 20 in the build config, 19 in the solid source"),
                         (SolidSource(20, 32), "size 64 in the build config, 32 in the solid source")):
        with pytest.raises(BuildError, match=says):
            build(cfg, res, source, FetchPolicy(), cache, progress=False, log=lambda *a: None)
        with pytest.raises(BuildError, match=says):
            plan_build(cfg, res, source, cache)
    with pytest.raises(BuildError, match=r"zoom 20 in the build config, 18 in the solid source; size 64 in the build "
                                         r"config, 256 in the solid source"):
        build(cfg, res, SolidSource(18, 256), FetchPolicy(), cache, progress=False, log=lambda *a: None)
    assert not out.exists() and not cache.exists()
    # through the CLI: a source that ignores --zoom is one line, exit 2, nothing written
    args = ["build", "--dataset", "toy", "--root", str(toys), "--out", str(out), "--source", "solid-z18",
            "--zoom", "20", "--size", "64", "--quiet"]
    for extra in ([], ["--dry-run"]):
        assert cli_main(args + extra) == 2
        err = capsys.readouterr().err.strip()
        assert err.count("\n") == 0 and "zoom 20 in the build config, 18 in the solid-z18 source" in err
    assert not out.exists()
    # agreeing, it builds
    assert cli_main(args[:-5] + ["--zoom", "18", "--size", "64", "--quiet"]) == 0
    assert json.loads((out / "meta.json").read_text())["zoom"] == 18


def test_built_in_sources_from_their_options(tmp_path, monkeypatch):
    """Each built-in source's command line gives the source the if-chain it replaces gave."""
    base = ["build", "--dataset", "synthtown", "--root", str(tmp_path), "--out", str(tmp_path / "o"), "--zoom", "19",
            "--size", "256"]

    def make(*extra):
        return _make_source(build_parser().parse_args(base + list(extra)))

    (tmp_path / "tiles").mkdir()
    (tmp_path / "synthtown.json").write_text(json.dumps({"attribution": "synthtown (c) nobody"}))
    local = make("--source", "local", "--tiles", str(tmp_path / "tiles"))
    assert isinstance(local, LocalSource) and (local.zoom, local.size, local.tiles) == (19, 256, tmp_path / "tiles")
    assert local.attribution == "synthtown (c) nobody"
    assert make("--source", "local", "--tiles", str(tmp_path / "tiles"), "--attribution", "mine").attribution == "mine"
    with pytest.raises(ValueError, match="--source local needs --tiles DIR"):
        make("--source", "local")

    xyz = make("--source", "xyz", "--url", "https://t.example.org/{z}/{x}/{y}.png", "--user-agent", "ua/1",
               "--attribution", "(c) t")
    assert isinstance(xyz, XYZSource) and (xyz.zoom, xyz.size, xyz.url, xyz.user_agent, xyz.attribution) == (
        19, 256, "https://t.example.org/{z}/{x}/{y}.png", "ua/1", "(c) t")
    with pytest.raises(ValueError, match="--source xyz needs --url TEMPLATE"):
        make("--source", "xyz")

    wms = make("--source", "wms", "--wms-url", "https://w.example.org/wms", "--layers", "{maptype}")
    assert all(isinstance(s, Source) for s in (local, xyz, wms))  # the protocol of datasets_tools/contract.py
    assert isinstance(wms, WMSSource) and (wms.url, wms.layers, wms.styles, wms.fmt, wms.user_agent) == (
        "https://w.example.org/wms", "{maptype}", "", "image/png", "agplace")
    wms = make("--source", "wms", "--wms-url", "https://w.example.org/wms", "--layers", "o", "--wms-styles", "s",
               "--wms-format", "image/jpeg", "--user-agent", "ua/2", "--attribution", "(c) w")
    assert (wms.styles, wms.fmt, wms.user_agent, wms.attribution) == ("s", "image/jpeg", "ua/2", "(c) w")
    with pytest.raises(ValueError, match="--source wms needs --wms-url URL and --layers L"):
        make("--source", "wms")

    monkeypatch.setenv("GOOGLE_MAPS_API_KEY", "k")
    google = make("--source", "google")
    assert isinstance(google, GoogleStaticSource)
    assert (google.endpoint, google.scale, google.margin, google.style) == (
        "https://maps.googleapis.com/maps/api/staticmap", 1, 30, "")
    google = make("--source", "google", "--google-endpoint", "http://127.0.0.1:9/s", "--google-scale", "2",
                  "--google-margin", "20", "--google-style", "a|style=b")
    assert (google.endpoint, google.scale, google.margin, google.style) == ("http://127.0.0.1:9/s", 2, 20, "a|style=b")
