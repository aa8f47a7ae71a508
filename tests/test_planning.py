"""Build planning on arrays: the tile math against mercantile (random points and edge cases), the plan
against the per-crop planning it replaces (same tiles, same grid), and ``build --dry-run``: the counts it
prints, no request sent, nothing written."""

from __future__ import annotations

import math
import os
from pathlib import Path

import mercantile
import numpy as np
import pytest
import requests
import utm

from datasets_tools.build import BuildConfig, build, grid_points, make_grid
from datasets_tools.cli import main as cli_main
from datasets_tools.fetch import FetchPolicy
from datasets_tools.frames import make_record
from datasets_tools.plan import plan_build, split_counts
from datasets_tools.readers import read_frames
from datasets_tools.sources import GoogleStaticSource, LocalSource, WMSSource, XYZSource
from datasets_tools.sources.crop_requests import PerCropRequests, TileGridRequests, pack_tiles, unpack_tiles
from datasets_tools.sources.xyz import _tiles_for_crop
from datasets_tools.tiles import TILE_SIZE, crop_origins, crop_tile_ranges, global_pixel, global_pixels

DEAD_URL = "http://127.0.0.1:9/{maptype}/{z}/{x}/{y}.png"


# --------------------------------------------------------------------------------------------- tile math
def _edge_points() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(lat, lon, zoom) that sit on borders: tile corners, the equator and prime meridian, the
    antimeridian, the web map's latitude limit, and points within 1e-7 px of a rounding tie."""
    lat, lon, zoom = [], [], []
    for z in (0, 1, 5, 12, 19, 20, 23):
        for t in (mercantile.Tile(0, 0, z), mercantile.Tile(2**z - 1, 2**z - 1, z),
                  mercantile.Tile(2**z // 2, 2**z // 3, z), mercantile.Tile(int(0.52 * 2**z), int(0.35 * 2**z), z)):
            w, n = mercantile.ul(t)
            lat.append(n), lon.append(w), zoom.append(z)
        for a, b in ((0.0, 0.0), (0.0, 180.0), (0.0, -180.0), (85.0511287798, 179.9999999), (-85.0511287798, -180.0),
                     (48.9843445, 8.4295857), (-33.8688, 151.2093), (40.0, -74.0)):
            lat.append(a), lon.append(b), zoom.append(z)
        # a pixel x of exactly k + 0.5 + size / 2 (size 320): a tie for round(px - size / 2), up to the last bit
        n_px = TILE_SIZE * 2**z
        for k in (0.25, 0.5, 0.75):
            x = math.floor(k * n_px) + 0.5 + 160
            lon.append(math.degrees((x / n_px * 2 - 1) * math.pi)), lat.append(49.0), zoom.append(z)
    return np.array(lat), np.array(lon), np.array(zoom)


def test_global_pixels_equal_mercantile_point_by_point():
    rng = np.random.default_rng(0)
    lat = np.concatenate([rng.uniform(-85, 85, 3000), rng.uniform(48.9, 49.1, 3000), _edge_points()[0]])
    lon = np.concatenate([rng.uniform(-180, 180, 3000), rng.uniform(8.3, 8.5, 3000), _edge_points()[1]])
    for z in (0, 3, 17, 20, 23):
        px, py = global_pixels(lat, lon, z)
        ref = np.array([global_pixel(a, b, z) for a, b in zip(lat.tolist(), lon.tolist())])
        # the C library's log/tan and numpy's may differ in the last bit on some machines; ties are redone
        np.testing.assert_allclose(px, ref[:, 0], rtol=0, atol=1e-6)
        np.testing.assert_allclose(py, ref[:, 1], rtol=0, atol=1e-6)
        wx, _wy = mercantile.xy(float(lon[0]), float(lat[0]))
        assert px[0] == pytest.approx((wx + math.pi * 6378137.0) / (2 * math.pi * 6378137.0) * 256 * 2**z)
    px, py = global_pixels(np.array([90.0, -90.0]), np.array([0.0, 0.0]), 10)
    assert py[0] == -np.inf and py[1] == np.inf  # mercantile.xy: +-inf at the poles


@pytest.mark.filterwarnings("ignore:Mercantile 2.0 will require")  # crops over the antimeridian
@pytest.mark.parametrize("size", [1, 255, 256, 257, 320, 640])
def test_crop_tiles_equal_the_per_crop_walk(size):
    """crop_origins + crop_tile_ranges give the tiles _tiles_for_crop (crop_centered's walk) gives."""
    rng = np.random.default_rng(size)
    e_lat, e_lon, e_zoom = _edge_points()
    for z in (0, 1, 12, 20, 23):
        lat = np.concatenate([rng.uniform(-85, 85, 400), rng.uniform(48.98, 49.0, 400), e_lat[e_zoom == z]])
        lon = np.concatenate([rng.uniform(-180, 180, 400), rng.uniform(8.40, 8.44, 400), e_lon[e_zoom == z]])
        x0, y0 = crop_origins(lat, lon, z, size)
        tx0, ty0, tx1, ty1 = crop_tile_ranges(x0, y0, size)
        for i, (a, b) in enumerate(zip(lat.tolist(), lon.tolist())):
            px, py = global_pixel(a, b, z)
            assert (x0[i], y0[i]) == (int(round(px - size / 2)), int(round(py - size / 2)))
            ref = _tiles_for_crop(a, b, z, size)
            got = [mercantile.Tile(x, y, z) for y in range(ty0[i], ty1[i] + 1) for x in range(tx0[i], tx1[i] + 1)]
            assert got == ref, (a, b, z)


def test_exact_ties_round_to_even():
    # zoom 0, lon 0: px = 128 exactly; a 1 px crop starts at round(127.5) = 128 (Python and numpy: to even)
    x0, _ = crop_origins(np.array([10.0]), np.array([0.0]), 0, 1)
    assert x0[0] == 128 == round(global_pixel(10.0, 0.0, 0)[0] - 0.5)
    x0, _ = crop_origins(np.array([10.0]), np.array([0.0]), 0, 3)  # round(126.5) = 126
    assert x0[0] == 126


def test_bad_positions_are_refused():
    with pytest.raises(ValueError, match="no web-map pixel"):
        crop_origins(np.array([49.0, np.nan]), np.array([8.4, 8.4]), 20, 320)
    with pytest.raises(ValueError, match="pole"):
        crop_origins(np.array([90.0]), np.array([8.4]), 20, 320)


def test_tile_ids_pack_and_order():
    tx = np.array([-1, 0, 5, 2**23, 2**23 - 1, 3])
    ty = np.array([0, 0, -1, 7, 2**23 - 1, 7])
    ids = pack_tiles(tx, ty)
    back = unpack_tiles(ids)
    assert (back[0] == tx).all() and (back[1] == ty).all()
    order = np.argsort(ids)
    assert [(int(ty[i]), int(tx[i])) for i in order] == sorted(zip(ty.tolist(), tx.tolist()))


# ------------------------------------------------------------------------------------ plan vs per crop
def _frames_near(n: int, seed: int) -> list:
    rng = np.random.default_rng(seed)
    lat = 48.99 + np.cumsum(rng.normal(0, 5e-5, n))
    lon = 8.42 + np.cumsum(rng.normal(0, 7e-5, n))
    return [make_record(f"seq{k % 3}", k, 0.1 * k, float(a), float(b), 115.0, 0.0, "", "", zone=(32, "U"))
            for k, (a, b) in enumerate(zip(lat, lon))]


def _reference_keys(source, lat, lon, maptype):
    """Today's planning, crop by crop: requests_for for each crop, deduplicated by key as the fetcher does."""
    per_crop = [[r.key for r in source.requests_for(a, b, maptype)] for a, b in zip(lat.tolist(), lon.tolist())]
    return per_crop, {k for ks in per_crop for k in ks}


def _check_same_plan(source, lat, lon, maptype, kind=TileGridRequests):
    plan = source.plan(lat, lon, maptype)
    assert isinstance(plan, kind) and plan.n_crops == len(lat)
    per_crop, distinct = _reference_keys(source, lat, lon, maptype)
    assert plan.n_requests == len(distinct) and set(plan.keys()) == distinct
    assert len(plan.keys()) == len(set(plan.keys()))
    assert all(plan.crop_keys(i) == ks for i, ks in enumerate(per_crop))
    reqs = {r.key: r for a, b in zip(lat.tolist(), lon.tolist()) for r in source.requests_for(a, b, maptype)}
    assert {r.key: r for r in plan.requests()} == reqs  # same labels and URLs too
    return plan, per_crop


def grid_points_before(frames, stride: float, margin: float) -> list[dict]:
    """build.grid_points before it worked on arrays, verbatim (less its input check): the reference."""
    zone = frames[0].utm_zone
    num, letter = int(zone[:-1]), zone[-1]
    e = np.array([f.utm_e for f in frames])
    n = np.array([f.utm_n for f in frames])
    es = np.arange(e.min() - margin, e.max() + margin + 1e-6, stride)
    ns = np.arange(n.max() + margin, n.min() - margin - 1e-6, -stride)
    pts = []
    for r, nn in enumerate(ns):
        for c, ee in enumerate(es):
            lat, lon = utm.to_latlon(ee, nn, num, letter)
            pts.append({"id": f"{len(pts):06d}", "row": r, "col": c, "lat": float(lat), "lon": float(lon),
                        "utm_e": float(ee), "utm_n": float(nn), "utm_zone": zone})
    return pts


def test_plan_equals_per_crop_planning_on_synthtown(synthtown_tiny):
    """The existing tests' case: synthtown tiny's frames and its 25 m grid, both map types, xyz and local."""
    frames = read_frames("synthtown", synthtown_tiny).frames
    pts = grid_points(frames, 25.0, 50.0)
    assert pts == grid_points_before(frames, 25.0, 50.0)
    lat = np.array([f.lat for f in frames] + [p["lat"] for p in pts])
    lon = np.array([f.lon for f in frames] + [p["lon"] for p in pts])
    for source in (XYZSource(20, 320, DEAD_URL, "agplace-tests/1.0"), LocalSource(20, 320, synthtown_tiny / "tiles"),
                   XYZSource(19, 257, DEAD_URL, "agplace-tests/1.0")):
        for maptype in ("satellite", "roadmap"):
            _check_same_plan(source, lat, lon, maptype)


def test_plan_equals_per_crop_planning_mid_size():
    """A random mid-sized case: 6000 frames of a random drive and a 5 m grid over them."""
    frames = _frames_near(6000, seed=3)
    grid = make_grid(frames, 5.0, 30.0)
    assert len(grid) > 5000 and grid.records() == grid_points_before(frames, 5.0, 30.0)
    lat = np.concatenate([[f.lat for f in frames], grid.lat])
    lon = np.concatenate([[f.lon for f in frames], grid.lon])
    plan, per_crop = _check_same_plan(XYZSource(20, 320, DEAD_URL, "agplace-tests/1.0"), lat, lon, "satellite")
    assert plan.n_requests < sum(map(len, per_crop)) / 3  # neighbouring crops share most tiles
    # subset: the plan of some crops only, as build --dry-run makes it for the crops not on disk yet
    keep = np.random.default_rng(0).random(len(lat)) < 0.1
    sub = plan.subset(keep)
    assert sub.n_crops == keep.sum()
    assert set(sub.keys()) == {k for ks, m in zip(per_crop, keep) if m for k in ks}
    # complete: crops all of whose tiles are at hand
    have = set(plan.keys()[::2])
    assert (plan.complete(have) == np.array([all(k in have for k in ks) for ks in per_crop])).all()


def test_per_crop_sources_plan_like_requests_for(monkeypatch):
    monkeypatch.setenv("GOOGLE_MAPS_API_KEY", "k")
    frames = _frames_near(300, seed=1)
    lat = np.array([f.lat for f in frames] + [frames[0].lat])  # the last crop repeats the first's centre
    lon = np.array([f.lon for f in frames] + [frames[0].lon])
    for source in (GoogleStaticSource(20, 320, endpoint="http://127.0.0.1:9/staticmap"),
                   WMSSource(20, 320, "http://127.0.0.1:9/wms", layers="{maptype}")):
        plan, _ = _check_same_plan(source, lat, lon, "roadmap", kind=PerCropRequests)
        assert plan.n_requests == len(frames)
        assert set(plan.subset(np.arange(len(lat)) < 10).keys()) == set(plan.keys()[:10])


def test_split_counts_follow_the_split_rule():
    from datasets_tools.build import split_frames

    frames = _frames_near(1001, seed=2)
    for ratio in (0.0, 0.85, 0.5, 1.0):
        splits = split_frames(frames, ratio)
        assert split_counts(frames, ratio) == (sum(v == "train" for v in splits.values()),
                                                sum(v == "test" for v in splits.values()))


# ------------------------------------------------------------------------------------------- dry run
def _listing(root: Path) -> dict[str, tuple[int, int]]:
    """Every path under root with its size and modification time (ns)."""
    if not root.exists():
        return {}
    return {str(p.relative_to(root)): (p.stat().st_size, p.stat().st_mtime_ns) for p in sorted(root.rglob("*"))}


class NoNetwork(XYZSource):
    """An XYZ source that fails on any request."""

    def send(self, session, request, timeout):
        raise AssertionError(f"a dry run sent {request.label}")


@pytest.fixture()
def no_requests(monkeypatch):
    """Any HTTP request through requests fails the test."""
    sent = []

    def refuse(self, request, **kw):
        sent.append(request.url)
        raise AssertionError(f"request sent: {request.url}")

    monkeypatch.setattr(requests.Session, "send", refuse)
    return sent


def _cfg(root: Path, out: Path, **kw) -> BuildConfig:
    return BuildConfig(dataset="synthtown", root=root, out=out, maptypes=["satellite", "roadmap"], **kw)


def test_dry_run_counts_and_touches_nothing(synthtown_tiny, tmp_path, no_requests):
    res = read_frames("synthtown", synthtown_tiny)
    out, cache = tmp_path / "ds", tmp_path / "cache"
    src = NoNetwork(20, 320, DEAD_URL, "agplace-tests/1.0")
    plan = plan_build(_cfg(synthtown_tiny, out, grid_stride=25.0), res, src, cache)
    assert not out.exists() and not cache.exists() and no_requests == []
    pts = grid_points(res.frames, 25.0, 50.0)
    assert plan.frames == len(res.frames) and plan.grid_points == len(pts) and plan.unit == "tiles"
    lat = np.array([f.lat for f in res.frames] + [p["lat"] for p in pts])
    lon = np.array([f.lon for f in res.frames] + [p["lon"] for p in pts])
    for m in plan.maptypes:
        _, distinct = _reference_keys(src, lat, lon, m.maptype)
        assert (m.crops, m.on_disk, m.requests, m.available, m.to_fetch) == (len(lat), 0, len(distinct), 0,
                                                                               len(distinct))
    assert plan.train + plan.test == plan.frames and "nothing written" in plan.summary()

    # after a real build (from the local pyramid, into the same folder and cache): everything is on disk
    local = LocalSource(20, 320, synthtown_tiny / "tiles")
    build(_cfg(synthtown_tiny, out, grid_stride=25.0), res, local, FetchPolicy(), None, progress=False,
          log=lambda *a: None)
    for name in ("aerial/satellite/_grid/000003.png", f"aerial/roadmap/{res.frames[5].seq}/0000000005.png"):
        (out / name).unlink()
    before = _listing(tmp_path)
    plan = plan_build(_cfg(synthtown_tiny, out, grid_stride=25.0), res, local, None)
    assert _listing(tmp_path) == before and no_requests == []
    sat, road = plan.maptypes
    assert (sat.on_disk, road.on_disk) == (len(lat) - 1, len(lat) - 1)
    assert sat.requests == len(_tiles_for_crop(pts[3]["lat"], pts[3]["lon"], 20, 320))
    assert sat.available == sat.requests and sat.missing == 0 and plan.param_changes == []
    # another zoom (config and source both at 19, as `--zoom 19` makes them): the dry run says the build
    # would be refused
    plan = plan_build(_cfg(synthtown_tiny, out, grid_stride=25.0, zoom=19), res,
                      LocalSource(19, 320, synthtown_tiny / "tiles"), None)
    assert any("zoom" in c for c in plan.param_changes) and "--force" in plan.summary()
    assert _listing(tmp_path) == before


def test_cli_dry_run_sends_nothing_writes_nothing(synthtown_tiny, tmp_path, no_requests, capsys):
    out = tmp_path / "ds"
    args = ["build", "--dataset", "synthtown", "--root", str(synthtown_tiny), "--out", str(out), "--source", "xyz",
            "--url", DEAD_URL, "--user-agent", "agplace-tests/1.0", "--grid", "25", "--dry-run", "--quiet"]
    before = _listing(synthtown_tiny)
    assert cli_main(args) == 0
    assert not out.exists() and no_requests == [] and _listing(synthtown_tiny) == before
    text = capsys.readouterr().out
    assert "dry run: nothing fetched" in text and "satellite:" in text and "roadmap:" in text
    assert "to fetch" in text and "grid:" in text
    # into an existing folder with a cache: still nothing touched
    out.mkdir()
    (out / ".tile-cache" / "xyz").mkdir(parents=True)
    (out / "keep.txt").write_text("x")
    before = _listing(out)
    assert cli_main(args) == 0
    assert _listing(out) == before and no_requests == [] and sorted(os.listdir(out)) == [".tile-cache", "keep.txt"]
