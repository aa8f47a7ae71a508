"""Places off the tile's centre: tiles cut off-centre (the wide window equals the narrow crop pixel for
pixel), training positives at a random offset, the grid database subsampled to a coarser stride, the
recall-against-offset database, the geometric re-ranking that ends in a position, and eval.py's rows for
them on synthtown tiny built with 512 px tiles and a 12.5 m grid."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
from conftest import REPO, TINY_TRAIN_CLI
from test_geometric_baseline import CROP, MPP, RECTS, SIZE, _scan, _tile, _walls

import eval as agp_eval
from agplace.baselines.geometric import GeometricParams, Grid
from agplace.data import AGDataModule, DatasetError, Frame, GridTile, TileDataset, TileTransform
from agplace.data.datasets import TrainPairDataset, dihedral_tile
from agplace.data.transforms import window
from agplace.evaluation.loading import subsample_grid
from agplace.evaluation.offsets import max_offset_m, offset_database
from agplace.evaluation.rerank import position_errors, rerank_geometric, rerank_search_m

pytestmark = pytest.mark.usefixtures("one_thread")

CFG = str(REPO / "configs/synthtown.yaml")


@pytest.fixture(scope="module")
def ag_wide(synthtown_tiny: Path, tmp_path_factory) -> Path:
    """synthtown tiny's AG dataset with 512 px tiles (room for +-12.5 m around the 256 px crop at zoom 20) and
    a 12.5 m grid database."""
    from datasets_tools.build import BuildConfig, build
    from datasets_tools.fetch import FetchPolicy
    from datasets_tools.readers import read_frames
    from datasets_tools.sources import LocalSource

    out = tmp_path_factory.mktemp("ag_wide") / "tiny"
    cfg = BuildConfig(dataset="synthtown", root=synthtown_tiny, out=out, maptypes=["satellite", "roadmap"],
                      size=512, grid_stride=12.5)
    build(cfg, read_frames("synthtown", synthtown_tiny), LocalSource(20, 512, synthtown_tiny / "tiles"),
          FetchPolicy(), None, progress=False, log=lambda *a: None)
    return out


# ------------------------------------------------------------------------------------- off-centre crops

def test_shifted_crop_and_wide_window_equal_the_crop_of_a_moved_tile():
    rng = np.random.default_rng(0)
    img = rng.integers(0, 256, (512, 512, 3), dtype=np.uint8)
    tf = TileTransform(256, 64)
    # a crop shifted by (dx, dy) tile pixels is the centre crop of the tile moved by (-dx, -dy)
    dx, dy = 40, -24
    moved = np.roll(img, (-dy, -dx), axis=(0, 1))
    assert torch.equal(tf(img, (dx, dy)), tf(moved))
    with pytest.raises(ValueError, match="leaves the tile"):
        tf(img, (129, 0))
    # the widened transform's windows are the shifted crops, pixel for pixel (aligned 4x4 box averages)
    wide = tf.widened(31)(img)
    assert wide.shape == (3, 64 + 62, 64 + 62)
    for ox, oy in ((0, 0), (5, -7), (-31, 31), (31, 0)):
        assert torch.equal(window(wide, 31, ox, oy), tf(img, (4 * ox, 4 * oy))), (ox, oy)
    with pytest.raises(ValueError, match="exceeds the margin"):
        window(wide, 31, 32, 0)


def test_the_crop_is_the_same_pixels_at_any_tile_size(ag_tiny, ag_wide):
    """The 256 px crop of a 512 px tile is the 256 px crop of the 320 px tile of the same frame: a larger
    build changes no model input, only the margin around it."""
    for m in ("satellite", "roadmap"):
        frames = [f for f in sorted((ag_tiny / "aerial" / m).rglob("*.png")) if f.parent.name != "_grid"]
        for name in frames[::40]:
            rel = name.relative_to(ag_tiny)
            small, wide = (cv2.imread(str(root / rel)) for root in (ag_tiny, ag_wide))
            assert small.shape == (320, 320, 3) and wide.shape == (512, 512, 3)
            assert np.array_equal(small[32:288, 32:288], wide[128:384, 128:384]), rel


def test_train_offsets_need_tiles_that_hold_them(ag_tiny, ag_wide):
    dm = AGDataModule(str(ag_tiny), tile_resize=64, train_offset=6.0, check_files=False)
    with pytest.raises(DatasetError,
                       match=r"meta.json: tiles of 320 px cannot hold data.train_offset 6 m .*--size"):
        dm.setup("fit")
    dm = AGDataModule(str(ag_wide), tile_resize=64, train_offset=6.0, check_files=False)
    dm.setup("fit")
    mpo = dm.output_pixel_metres()
    assert dm.train_tiles.margin == int(6.0 / mpo) and dm.train_tiles.margin * mpo <= 6.0
    with pytest.raises(ValueError, match="train_offset must be >= 0"):
        AGDataModule(str(ag_wide), train_offset=-1.0)


def test_offset_positives_are_the_window_the_offset_names(ag_wide):
    """A training pair's positive is the tile's window at the drawn offset: re-cut from the stored tile by
    hand, it is the same tensor; the offsets cover the square and their mean is near zero; offset 0 is the
    centre crop that evaluation uses."""
    dm = AGDataModule(str(ag_wide), tile_resize=64, train_offset=6.0, north_up=True, augment_symmetry=False,
                      check_files=False)
    dm.setup("fit")
    ds = TrainPairDataset(dm.ground("train"), dm.train_tiles,
                          metres_per_output_pixel=dm.output_pixel_metres())
    plain = TileDataset(dm.frames["train"], dm.maptypes, dm.tile_tf)
    torch.manual_seed(0)
    offsets = []
    for i in range(12):
        item = ds[i]
        east, north = item["offset"].tolist()
        dx, dy = round(east / dm.output_pixel_metres()), round(-north / dm.output_pixel_metres())
        offsets.append((dx, dy))
        img = cv2.cvtColor(cv2.imread(str(dm.frames["train"][i].tiles["roadmap"])), cv2.COLOR_BGR2RGB)
        assert torch.equal(item["tiles"]["roadmap"], dm.tile_tf(img, (4 * dx, 4 * dy)))
    assert max(max(abs(a), abs(b)) for a, b in offsets) <= dm.train_tiles.margin
    assert len(set(offsets)) > 6
    assert torch.equal(dm.train_tiles.tiles(3, symmetry=0)["satellite"], plain.tiles(3)["satellite"])
    # with the symmetry augmentation, the offset turns with the tile
    dm.train_tiles.augment = True
    aug = TrainPairDataset(dm.ground("train"), dm.train_tiles, augment=True,
                           metres_per_output_pixel=dm.output_pixel_metres())
    torch.manual_seed(1)
    k = int(torch.randint(8, ()))
    dx, dy = (int(v) for v in torch.randint(-dm.train_tiles.margin, dm.train_tiles.margin + 1, (2,)))
    torch.manual_seed(1)
    item = aug[5]
    expect = dihedral_tile(dm.train_tiles.tiles(5, symmetry=0, offset=(dx, dy))["roadmap"], k)
    assert torch.equal(item["tiles"]["roadmap"], expect)


# ------------------------------------------------------------------------------------------------- grids

def _lattice(stride: float, rows: int, cols: int) -> list[GridTile]:
    return [GridTile(f"r{r}c{c}", (1000.0 + c * stride, 5000.0 - r * stride), {})
            for r in range(rows) for c in range(cols)]


def test_grid_subsampled_to_a_multiple_of_its_stride():
    pts = _lattice(12.5, 5, 7)
    coarse = subsample_grid(pts, 12.5, 25.0)
    assert [p.id for p in coarse] == [f"r{r}c{c}" for r in (0, 2, 4) for c in (0, 2, 4, 6)]
    assert subsample_grid(pts, 12.5, 12.5) == pts
    with pytest.raises(ValueError, match="not a whole multiple"):
        subsample_grid(pts, 12.5, 20.0)


def test_offset_database_moves_each_tile_by_the_offset():
    queries = [Frame("s", i, "test", (100.0 * i, 50.0), Path("x.png"), None, {"roadmap": Path("t.png")})
               for i in range(50)]
    items, shifts = offset_database(queries, 5.0, 0.1)
    dist = np.array([np.hypot(it.xy[0] - q.xy[0], it.xy[1] - q.xy[1]) for it, q in zip(items, queries)])
    assert np.allclose(dist, 5.0, atol=0.08)
    # the crop moves right for east and down for south, as the tile's pixels run
    for it, q, (dx, dy) in zip(items, queries, shifts):
        assert (it.xy[0] - q.xy[0] == pytest.approx(dx * 0.1)
                and it.xy[1] - q.xy[1] == pytest.approx(-dy * 0.1))
    again, _ = offset_database(queries, 10.0, 0.1)  # the same directions at every offset
    d5 = np.array([it.xy for it in items]) - [q.xy for q in queries]
    d10 = np.array([it.xy for it in again]) - [q.xy for q in queries]
    assert np.allclose(d10, 2 * d5, atol=0.15)
    assert (max_offset_m(512, 256, 0.1) == pytest.approx(12.8)
            and max_offset_m(320, 256, 0.1) == pytest.approx(3.2))


# ------------------------------------------------------------------------------------------- re-ranking

def test_rerank_puts_the_right_tile_first_and_finds_the_position(tmp_path):
    """A scan taken 4 m east and 2.5 m south of the centre of the first of three hand-made maps, ranked by a
    'model' that put the two wrong maps first: the re-ranking puts the right map first and its position
    estimate lies within one raster cell of the truth; without re-ranking the estimate is the tile centre."""
    rng = np.random.default_rng(3)
    maps = [RECTS] + [[(w + dx, s + dy, e + dx, n + dy) for w, s, e, n in RECTS[::-1][:4]]
                      for dx, dy in rng.uniform(-5, 5, (2, 2))]
    centres = [(500.0, 800.0), (700.0, 800.0), (900.0, 800.0)]
    db = []
    for j, (rects, c) in enumerate(zip(maps, centres)):
        path = tmp_path / f"tile{j}.png"
        cv2.imwrite(str(path), _tile(rects))
        db.append(GridTile(str(j), c, {"roadmap": path}))
    yaw, off = 0.6, (4.0, -2.5)
    scan = _scan(off, yaw, _walls())
    lidar = tmp_path / "scan.bin"
    scan.tofile(lidar)
    truth = (centres[0][0] + off[0], centres[0][1] + off[1])
    q = Frame("s", 0, "test", truth, tmp_path / "img.png", lidar, {}, yaw)
    params = GeometricParams(search_m=6.0, shift_penalty=0.0)
    grid = Grid.make(MPP, CROP, SIZE, params)
    ranking = np.array([[2, 1, 0]])
    rr = rerank_geometric([q], db, ranking, ("roadmap",), grid, params, k=3)
    assert rr.order[0, 0] == 0 and sorted(rr.order[0].tolist()) == [0, 1, 2]
    assert np.hypot(*(rr.position[0] - truth)) <= grid.cell * 1.5
    assert rr.shift[0] == pytest.approx(off, abs=grid.cell * 1.01)
    # k = 1 leaves the ranking as it was
    assert rerank_geometric([q], db, ranking, ("roadmap",), grid, params, k=1).order.tolist() == [[2, 1, 0]]
    err = position_errors(np.array([[0.0, 0.0], [3.0, 4.0], [np.nan, 0.0]]), np.zeros((3, 2)))
    assert err == {"median_m": 2.5, "p90_m": 4.5, "mean_m": 2.5, "n": 2}


def test_rerank_search_defaults_to_half_the_stride():
    assert rerank_search_m("grid", None, 12.5, None, 3.0) == 6.25
    assert rerank_search_m("grid", 25.0, 12.5, None, 3.0) == 12.5
    assert rerank_search_m("frames", None, 12.5, None, 3.0) == 3.0
    assert rerank_search_m("grid", 25.0, 12.5, 4.0, 3.0) == 4.0


# ------------------------------------------------------------------------------------------- eval.py rows

def _tiny_run(ag: Path, tmp: Path, *extra: str) -> Path:
    import train

    out = tmp / "run"
    train.main(["fit", "--config", CFG, "--data.root", str(ag), *TINY_TRAIN_CLI,
                "--trainer.accelerator", "cpu", "--trainer.max_steps", "2",
                "--trainer.limit_val_batches", "0", "--trainer.enable_progress_bar", "false",
                "--trainer.default_root_dir", str(out), "--trainer.logger.init_args.save_dir", str(out),
                *extra])
    return next(out.rglob("last.ckpt"))


def test_eval_grid_stride_rerank_and_offset_curve(ag_wide, tmp_path):
    """Trained with offset positives on the 512 px tiles; eval.py on the grid subsampled to 25 m with the
    geometric re-ranking, and on the frames database with the offset curve."""
    ckpt = _tiny_run(ag_wide, tmp_path, "--data.train_offset", "6.0")
    common = ["--config", CFG, "--ckpt", str(ckpt), "--data.root", str(ag_wide), *TINY_TRAIN_CLI[:8],
              "--quiet",
              "--device", "cpu", "--maptype", "roadmap", "both", "--drop", "none", "lidar", "--examples", "1",
              "--embedding", "pca"]
    grid = agp_eval.main([*common, "--database", "grid", "--grid-stride", "25", "--rerank", "geometric",
                          "--rerank-k", "5", "--out", str(tmp_path / "grid")])
    meta = json.loads((ag_wide / "meta.json").read_text())
    n12 = len((ag_wide / "aerial_grid.csv").read_text().splitlines()) - 1
    assert grid["grid"] == {"built_stride_m": 12.5, "stride_m": 25.0, "entries": grid["counts"]["database"],
                            "on_roads": False}
    assert 0 < grid["counts"]["database"] < n12 / 3  # about a quarter of the 12.5 m lattice
    plain = [r for r in grid["results"] if r.get("method") != "rerank-geometric"]
    reranked = [r for r in grid["results"] if r.get("method") == "rerank-geometric"]
    assert (len(plain) == 4
            and {(r["maptype"], r["drop"]) for r in reranked} == {("roadmap", "none"), ("both", "none")})
    for r in reranked:
        assert r["rerank"]["search_m"] == pytest.approx(12.5, abs=0.4) and r["rerank"]["k"] == 5
        pe = r["position_error_m"]
        assert pe["n"] > 0 and 0 <= pe["median_m"] <= pe["p90_m"]
    for r in plain:  # a plain row's position is its top-1 tile's centre
        assert r["position_error_m"]["median_m"] >= 0
    text = (tmp_path / "grid/table.txt").read_text()
    assert "camera+LiDAR+rr" in text and "position error" in text
    assert meta["size_px"] == 512
    # the road grid: entries along synthtown's white roads, 5 m apart, each where its crop is centred
    roads = agp_eval.main([*common, "--database", "grid", "--grid-on-roads", "--road-spacing", "5", "--rerank",
                           "geometric", "--rerank-k", "5", "--rerank-search", "3", "--baseline", "geometric",
                           "--geo-search", "3", "--fuse-floor", "0", "--out", str(tmp_path / "roads")])
    info = roads["grid"]
    assert info["on_roads"] and info["road_spacing_m"] == 5.0 and info["road_style"]["colour"] == [255, 255, 255]
    assert info["entries"] == roads["counts"]["database"] > 0
    counts = roads["counts"]
    assert counts["queries_with_positive"]["25"] == counts["queries"]  # every test place: a road entry within 25 m
    assert "database grid on roads" in (tmp_path / "roads/table.txt").read_text()
    # fused with weight 0 the floor's ranking is the fused one: the same recall as the floor's row
    fused = {(r["maptype"], r["drop"]): r for r in roads["results"] if r.get("method") == "fused-geometric"}
    assert set(fused) == {("roadmap", "none"), ("both", "none")}  # not with the LiDAR failing
    floor = {r["maptype"]: r for r in roads["baseline_results"]}
    for (label, _), r in fused.items():
        assert r["thresholds"]["25"]["recall"] == floor[label]["thresholds"]["25"]["recall"]
        assert r["position_error_m"]["n"] > 0
    assert "camera+LiDAR+geo" in (tmp_path / "roads/table.txt").read_text()
    frames = agp_eval.main([*common, "--offset-curve", "0", "2.5", "5", "10", "20",
                            "--out", str(tmp_path / "fr")])
    curve = frames["offset_curve"]
    assert curve["offsets_m"] == [0.0, 2.5, 5.0, 10.0] and curve["skipped_m"] == [20.0]
    # offset 0 is the frames database itself: each label's first point is that row's R@1
    assert set(curve["R@1"]) == {"roadmap", "both"} and curve["drop"] == "none"
    for label in ("roadmap", "both"):
        row = next(r for r in frames["results"] if r["maptype"] == label and r["drop"] == "none")
        assert curve["R@1"][label][0] == pytest.approx(row["thresholds"]["25"]["recall"][1])
    assert "R@1 against the query-to-tile offset" in (tmp_path / "fr/table.txt").read_text()
    assert (tmp_path / "fr/offset_curve.png").stat().st_size > 0 and "offset_curve.png" in frames["files"]


def test_eval_refuses_bad_localisation_options(ag_tiny, tiny_checkpoint, capsys):
    base = ["--config", CFG, "--ckpt", str(tiny_checkpoint), "--data.root", str(ag_tiny), "--quiet"]
    for extra, msg in ((["--grid-stride", "25"], "needs --database grid"),
                       (["--database", "grid", "--grid-stride", "30"], "not a whole multiple"),
                       (["--offset-curve", "5", "--database", "grid"], "needs --ckpt and --database frames"),
                       (["--rerank-k", "0"], "--rerank-k must be >= 1")):
        with pytest.raises(SystemExit) as e:
            agp_eval.main([*base, *extra])
        said = f"{e.value.code} {capsys.readouterr().err}"
        assert msg in said, said
