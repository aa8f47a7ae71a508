"""The non-learned geometric baseline: LiDAR raster geometry (heading, height band), tile edges, the NCC
shift search on a hand-made map, the score-matrix recall table, and end to end on synthtown tiny
(API, ``eval.py --baseline geometric``, ``datasets_tools verify --alignment``)."""

from __future__ import annotations

import itertools
import json
import math
from pathlib import Path

import cv2
import numpy as np
import pytest

import eval as agp_eval
from agplace.baselines.geometric import (
    GeometricParams,
    Grid,
    edge_image,
    geometric_recall,
    geometric_recall_frames,
    ground_height,
    match,
    ncc,
    ncc_search,
    ncc_surfaces,
    rasterise,
    resolve_lidar_to_vehicle,
    score_matrix,
)
from agplace.retrieval import chance_recall, recall_table, recall_table_from_scores
from datasets_tools.cli import main as dt_main
from datasets_tools.verify import alignment

pytestmark = pytest.mark.usefixtures("one_thread")

ROOT = Path(__file__).resolve().parents[1]
CFG = str(ROOT / "configs/synthtown.yaml")
MPP, SIZE, CROP = 0.1, 320, 256
GROUND_Z = -1.73  # sensor height above the road, as on KITTI's car

# buildings of the hand-made map: (west, south, east, north) in metres from the tile centre
RECTS = [(-11.0, 4.0, -3.0, 9.5), (2.5, 3.0, 7.0, 11.0), (-10.0, -10.0, -4.5, -3.0), (3.5, -9.0, 11.5, -4.0),
         (8.5, -1.5, 12.0, 1.5)]


def _tile(rects=RECTS) -> np.ndarray:
    """A road-map-like tile: white ground, grey buildings with dark outlines; north up, centred on (0, 0)."""
    img = np.full((SIZE, SIZE, 3), 245, np.uint8)
    for w, s, e, n in rects:
        p0 = (int(round(SIZE / 2 + w / MPP)), int(round(SIZE / 2 - n / MPP)))
        p1 = (int(round(SIZE / 2 + e / MPP)), int(round(SIZE / 2 - s / MPP)))
        cv2.rectangle(img, p0, p1, (200, 190, 180), -1)
        cv2.rectangle(img, p0, p1, (90, 90, 90), 2)
    return img


def _walls(rects=RECTS, step=0.05) -> np.ndarray:
    """[N, 2] world points (east, north) along the buildings' outlines."""
    pts = []
    for w, s, e, n in rects:
        for (x0, y0), (x1, y1) in (((w, s), (e, s)), ((e, s), (e, n)), ((e, n), (w, n)), ((w, n), (w, s))):
            t = np.arange(0, 1, step / math.hypot(x1 - x0, y1 - y0))
            pts.append(np.stack([x0 + t * (x1 - x0), y0 + t * (y1 - y0)], 1))
    return np.concatenate(pts)


WALL_HEIGHTS = np.arange(0.2, 9.0, 0.6)


def _scan(vehicle_en, yaw, walls_en, heights=WALL_HEIGHTS, ground_step=0.5, ground_radius=12.0):
    """A LiDAR scan (sensor frame: x forward, y left, z up) of walls and a flat road, seen from a vehicle at
    world position vehicle_en (east, north) with heading yaw."""
    g = np.arange(-ground_radius, ground_radius, ground_step)
    gx, gy = np.meshgrid(g, g)
    ground = np.stack([gx.ravel(), gy.ravel(), np.full(gx.size, GROUND_Z)], 1)
    rel = walls_en - np.asarray(vehicle_en)
    c, s = math.cos(yaw), math.sin(yaw)
    x, y = c * rel[:, 0] + s * rel[:, 1], -s * rel[:, 0] + c * rel[:, 1]  # world -> sensor: rotate by -yaw
    walls = np.concatenate([np.stack([x, y, np.full(len(x), GROUND_Z + h)], 1) for h in heights])
    pts = np.concatenate([ground, walls])
    return np.concatenate([pts, np.ones((len(pts), 1))], 1).astype(np.float32)


def _grid(params: GeometricParams, crop=CROP) -> Grid:
    return Grid.make(MPP, crop, SIZE, params)


# ---------------------------------------------------------------------------------------- raster geometry

@pytest.mark.parametrize("yaw, where", [(math.pi / 2, "top"), (0.0, "right"), (math.pi, "left"),
                                        (-math.pi / 2, "bottom")])
def test_wall_north_of_the_vehicle_lands_north_in_the_raster(yaw, where):
    """A wall 8 m ahead of the vehicle: facing north (yaw = pi/2) it is north (top rows), facing east
    (yaw 0) east (right columns), facing west left, facing south bottom."""
    params = GeometricParams(raster_blur=0)
    grid = _grid(params)
    wall = np.stack([np.full(50, 8.0), np.linspace(-4, 4, 50)], 1)  # sensor frame: x = 8 m ahead, y across
    pts = np.concatenate([np.c_[wall, np.full(50, GROUND_Z + h), np.ones(50)] for h in (1.5, 2.5, 3.5)])
    ground = _scan((0, 0), 0.0, np.zeros((0, 2)))
    r = rasterise(np.concatenate([ground, pts.astype(np.float32)]), yaw, grid, params)
    rows, cols = np.nonzero(r)
    n, off = grid.n, 8.0 / grid.cell
    assert len(rows) > 10
    centre = {"top": (n / 2 - off, n / 2), "bottom": (n / 2 + off, n / 2), "right": (n / 2, n / 2 + off),
              "left": (n / 2, n / 2 - off)}[where]
    assert abs(rows.mean() - centre[0]) < 1.5 and abs(cols.mean() - centre[1]) < 1.5
    spread = np.ptp(cols if where in ("top", "bottom") else rows)
    assert spread == pytest.approx(8.0 / grid.cell, abs=2)  # the 8 m wall runs across


def test_height_band_and_ground_estimate():
    """Points below z_min (the road) and above z_max (a canopy) are left out; the ground height is found
    despite a few returns below the road."""
    ground = _scan((0, 0), 0.0, np.zeros((0, 2)))
    noise = np.array([[2.0, 1.0, GROUND_Z - 1.5, 1.0]] * 5, np.float32)
    canopy = np.array([[3.0, 3.0, GROUND_Z + 9.0, 1.0]] * 20, np.float32)
    post = np.array([[-2.0, 4.0, GROUND_Z + 2.0, 1.0]] * 3, np.float32)
    pts = np.concatenate([ground, noise, canopy, post])
    assert ground_height(pts) == pytest.approx(GROUND_Z, abs=0.01)
    params = GeometricParams(raster_blur=0)
    grid = _grid(params)
    r = rasterise(pts, 0.0, grid, params)
    rows, cols = np.nonzero(r)
    assert len(rows) == 1  # only the post, 2 m above the road, at x = -2, y = 4: yaw 0 puts it 2 m west, 4 m north
    assert (rows[0], cols[0]) == (math.floor(grid.n / 2 - 4.0 / grid.cell), math.floor(grid.n / 2 - 2.0 / grid.cell))
    with pytest.raises(ValueError, match="yaw"):
        rasterise(pts, float("nan"), grid, params)


def test_edge_image_outlines_the_buildings():
    params = GeometricParams()
    grid = _grid(params)
    e = edge_image(_tile(), grid, params)
    assert e.shape == (grid.m, grid.m)
    w, s, east, n = RECTS[0]
    # the building's west wall column is an edge, its inside is not
    col = int((w + grid.m * grid.cell / 2) / grid.cell)
    row = int((grid.m * grid.cell / 2 - (s + n) / 2) / grid.cell)
    inside = int((grid.m * grid.cell / 2 + (w + east) / 2) / grid.cell)
    assert e[row, col] > 5 * max(e[row, inside], 1e-6)
    with pytest.raises(ValueError, match="px"):
        edge_image(np.zeros((100, 100, 3), np.uint8), grid, params)


# --------------------------------------------------------------------------------------------- NCC

def test_ncc_properties():
    rng = np.random.default_rng(0)
    a, b = rng.normal(size=(12, 12)), rng.normal(size=(12, 12))
    assert ncc(a, a) == pytest.approx(1.0)
    assert ncc(a, 3 * a + 7) == pytest.approx(1.0)  # invariant to gain and offset
    assert ncc(a, -a) == pytest.approx(-1.0)
    assert ncc(a, b) == pytest.approx(ncc(b, a))
    assert -1 <= ncc(a, b) <= 1 and abs(ncc(a, b)) < 0.5
    assert ncc(a, np.ones_like(a)) == 0.0  # a flat image carries no information


@pytest.mark.parametrize("crop", [10, 20, 21])  # the inverse by full FFT (10), by small DFTs, even or odd size
def test_shift_search_equals_brute_force(crop):
    """ncc_search / score_matrix = the NCC of the raster with every window, maximised, by brute force."""
    rng = np.random.default_rng(1)
    grid = Grid(mpp=0.5, crop=crop, tile_size=crop + 4, downsample=1, search_cells=2)
    n, m, s = grid.n, grid.m, grid.search_cells
    rasters, edges = rng.random((3, n, n)), rng.random((4, m, m))
    brute = np.zeros((3, 4))
    arg = np.zeros((3, 4, 2))
    for i in range(3):
        for j in range(4):
            best = -2
            for u in range(2 * s + 1):
                for v in range(2 * s + 1):
                    c = ncc(rasters[i], edges[j, u:u + n, v:v + n])
                    if c > best:
                        best, arg[i, j] = c, ((v - s) * grid.cell, -(u - s) * grid.cell)
            brute[i, j] = best
    scores, shifts = score_matrix(rasters, edges, grid, chunk_bytes=1)  # one query per chunk
    np.testing.assert_allclose(scores, brute, atol=1e-5)
    np.testing.assert_allclose(shifts, arg)
    pair_s, pair_sh = ncc_search(rasters, edges[:3], grid)
    np.testing.assert_allclose(pair_s, np.diag(brute[:, :3]), atol=1e-5)
    np.testing.assert_allclose(pair_sh, arg[np.arange(3), np.arange(3)])
    surf = ncc_surfaces(rasters[:1], edges[:1], grid)[0]
    np.testing.assert_allclose(surf[s, s], ncc(rasters[0], edges[0, s:s + n, s:s + n]), atol=1e-5)
    # the shift penalty: maximise NCC - penalty x metres; a heavy penalty leaves the centred placement
    pen = 0.05
    u = (np.arange(2 * s + 1) - s) * grid.cell
    expect = (surf - pen * np.hypot(u[:, None], u[None])).max()
    assert score_matrix(rasters[:1], edges[:1], grid, penalty=pen)[0][0, 0] == pytest.approx(expect, abs=1e-5)
    heavy_s, heavy_sh = ncc_search(rasters, edges[:3], grid, penalty=10.0)
    np.testing.assert_allclose(heavy_sh, 0.0)
    np.testing.assert_allclose(heavy_s, [ncc(rasters[i], edges[i, s:s + n, s:s + n]) for i in range(3)], atol=1e-5)
    # no search: the plain NCC of the raster with the edge image's centre
    g0 = Grid(mpp=0.5, crop=crop, tile_size=crop + 4, downsample=1, search_cells=0)
    sc, sh = match(rasters[0], edges[0, s:s + n, s:s + n], g0)
    assert sc == pytest.approx(ncc(rasters[0], edges[0, s:s + n, s:s + n]), abs=1e-6) and sh == (0.0, 0.0)


@pytest.mark.parametrize("shift_en, yaw", [((1.6, -1.2), 0.7), ((-2.4, 2.0), -2.2), ((0.0, 0.0), 1.9)])
def test_shift_search_recovers_a_known_offset(shift_en, yaw):
    """A scan of the hand-made map's walls taken from a vehicle 'shift_en' metres off the tile centre, with
    some heading: the search finds where the vehicle is, to within one raster cell."""
    params = GeometricParams(search_m=3.0)
    grid = _grid(params)
    scan = _scan(shift_en, yaw, _walls())
    score, (east, north) = match(rasterise(scan, yaw, grid, params), edge_image(_tile(), grid, params), grid)
    assert abs(east - shift_en[0]) <= grid.cell + 1e-6 and abs(north - shift_en[1]) <= grid.cell + 1e-6
    assert score > 0.3
    # without the search the offset costs score; with the wrong heading the match is poor
    s0, _ = match(rasterise(scan, yaw, _grid(GeometricParams(search_m=0)), params),
                  edge_image(_tile(), _grid(GeometricParams(search_m=0)), params), _grid(GeometricParams(search_m=0)))
    if shift_en != (0.0, 0.0):
        assert s0 < score - 0.1
    wrong, _ = match(rasterise(scan, yaw + math.pi / 2, grid, params), edge_image(_tile(), grid, params), grid)
    assert wrong < score - 0.15


def test_retrieval_on_hand_made_maps_prefers_the_right_tile():
    """Three different maps, a scan of each: the score matrix's diagonal wins every row."""
    rng = np.random.default_rng(2)
    maps = [RECTS] + [[(w + dx, s + dy, e + dx, n + dy) for w, s, e, n in RECTS[::-1][:4]]
                      for dx, dy in rng.uniform(-4, 4, (2, 2))]
    params = GeometricParams()
    grid = _grid(params)
    rasters = np.stack([rasterise(_scan((0.4, -0.4), 0.3, _walls(r)), 0.3, grid, params) for r in maps])
    edges = np.stack([edge_image(_tile(r), grid, params) for r in maps])
    scores, _ = score_matrix(rasters, edges, grid)
    assert (scores.argmax(axis=1) == np.arange(3)).all()


# ------------------------------------------------------------------------------ score-matrix recall table

def test_recall_table_from_scores_equals_descriptor_table():
    rng = np.random.default_rng(3)
    q_desc, d_desc = rng.normal(size=(40, 8)), rng.normal(size=(150, 8))
    q_xy, d_xy = rng.uniform(0, 120, (40, 2)), rng.uniform(0, 120, (150, 2))
    ref = recall_table(q_desc, d_desc, q_xy, d_xy, ks=(1, 5, 10), thresholds=(10, 25), backend="torch")
    dist = np.sqrt(((q_desc[:, None] - d_desc[None]) ** 2).sum(-1))
    got = recall_table_from_scores(-dist, q_xy, d_xy, ks=(1, 5, 10), thresholds=(10, 25))
    assert (got.ks, got.k_one_percent, got.depth, got.database) == (ref.ks, ref.k_one_percent, ref.depth, ref.database)
    np.testing.assert_array_equal(got.topk, ref.topk)
    np.testing.assert_array_equal(got.top1, ref.top1)
    np.testing.assert_allclose(got.top1_distance, ref.top1_distance)
    np.testing.assert_allclose(got.nearest_distance, ref.nearest_distance)
    for t in (10.0, 25.0):
        a, b = got.results[t], ref.results[t]
        assert a.recall == b.recall and a.recall_at_1_percent == b.recall_at_1_percent
        assert (a.queries, a.without_positive) == (b.queries, b.without_positive)
        np.testing.assert_array_equal(a.first_match_rank, b.first_match_rank)
    assert got.backend == "scores" and ref.results[25.0].recall[10] > 0


def test_recall_table_from_scores_ties_and_nan():
    """Ties rank the lower database index first, NaN ranks last; a wrong shape is an error."""
    xy = np.array([[0.0, 0.0], [100.0, 0.0], [200.0, 0.0]])
    scores = np.array([[0.5, 0.5, np.nan], [np.nan, 0.1, 0.1], [0.9, np.nan, 0.9]])
    tab = recall_table_from_scores(scores, xy, xy, ks=(1, 2, 3), thresholds=(10,))
    np.testing.assert_array_equal(tab.topk, [[0, 1, 2], [1, 2, 0], [0, 2, 1]])
    assert tab.results[10.0].recall == {1: pytest.approx(200 / 3), 2: 100.0, 3: 100.0}  # query 2 loses a tie
    with pytest.raises(ValueError, match="scores must be"):
        recall_table_from_scores(scores[:2], xy, xy)


# ------------------------------------------------------------------------------------- synthtown tiny

@pytest.fixture(scope="module")
def tiny_tables(ag_tiny):
    return geometric_recall(ag_tiny, "test", ["satellite", "roadmap", "both"], thresholds=(10, 25))


def test_geometric_recall_beats_chance_on_tiny(tiny_tables, ag_tiny):
    from agplace.data import load_ag_dataset

    test = load_ag_dataset(ag_tiny, val_ratio=0.1).split("test")
    xy = np.array([f.xy for f in test])
    chance = chance_recall(xy, xy, (1, 5), 10.0)
    for label in ("roadmap", "both"):
        r = tiny_tables[label].results[10.0]
        assert r.queries == len(test)
        print(f"geometric {label}: R@1 {r.recall[1]:.1f} % vs chance {chance[1]:.1f} % (10 m)")
        assert r.recall[1] > chance[1] + 30 and r.recall[1] > 2 * chance[1]
    assert tiny_tables["satellite"].results[10.0].recall[5] > chance[5]


def test_eval_baseline_writes_a_report(ag_tiny, tmp_path, capsys):
    out = tmp_path / "geo"
    agp_eval.main(["--baseline", "geometric", "--config", CFG, "--data.root", str(ag_tiny),
                             "--split", "test", "--maptype", "satellite", "roadmap", "both", "--drop", "none",
                             "lidar", "--thresholds", "10", "25", "--out", str(out), "--quiet"])
    printed = capsys.readouterr().out
    assert "--drop lidar skipped" in printed
    saved = json.loads((out / "metrics.json").read_text())
    for name in saved["files"]:
        assert (out / name).is_file() and (out / name).stat().st_size > 0, name
    assert saved["checkpoint"] is None and saved["baseline"]["name"] == "geometric"
    assert saved["baseline"]["params"] == GeometricParams().to_dict()
    assert saved["baseline"]["grid"]["footprint_px"] == 256
    own, limit = saved["baseline"]["best_shift_m"]["own_tile"], saved["baseline"]["grid"]["search_m_used"]
    assert set(own) == {"satellite", "roadmap"} and "+0.77 m forward" in saved["baseline"]["lidar_offset"]
    for v in own.values():  # the test split's outskirts see little structure: offsets are bounded, not ~0
        assert v["n"] == saved["counts"]["queries"] and 0 <= v["median_m"] <= v["p90_m"] <= limit * math.sqrt(2)
    assert [(r["maptype"], r["method"]) for r in saved["results"]] == [
        ("satellite", "geometric"), ("roadmap", "geometric"), ("both", "geometric")]
    for r in saved["results"]:
        rec = r["thresholds"]["25"]["recall"]
        assert 0 <= rec["1"] <= rec["5"] <= rec["10"] <= 100
        assert "top1" in r["best_shift_m"]
    assert saved["chance"]["25"]["recall"]["1"] < saved["results"][1]["thresholds"]["25"]["recall"]["1"]
    text = (out / "table.txt").read_text()
    assert "geometric baseline" in text and "geometric" in text.splitlines()[3] and "chance" in text
    # the frames API (what training diagnostics call with a data module's split) gives the report's numbers
    from agplace.data import load_ag_dataset

    ds = load_ag_dataset(ag_tiny, val_ratio=0.1)
    api = geometric_recall_frames(ds.split("test"), ds.split("test"), ds.meta, ["roadmap"], thresholds=(25,))
    api = api["roadmap"].results[25.0]
    assert api.recall[1] == pytest.approx(saved["results"][1]["thresholds"]["25"]["recall"]["1"])
    capsys.readouterr()
    with pytest.raises(SystemExit) as e:
        agp_eval.main(["--baseline", "geometric", "--config", CFG, "--data.root", str(ag_tiny), "--drop", "lidar",
                       "--out", str(tmp_path / "x"), "--quiet"])
    assert e.value.code == 2 and "nothing to evaluate" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        agp_eval.parse_args(["--config", CFG])  # neither --ckpt nor --baseline


def test_verify_alignment_on_tiny(ag_tiny, capsys):
    """Exact GNSS: the LiDAR lands on its own road-map tile (offsets ~0) once its 0.77 m mounting offset is
    applied; without it the offset shows up along the track; a threshold no drive meets fails verify."""
    rep = alignment(ag_tiny, progress=False)
    assert rep.maptype == "roadmap" and not rep.skipped and len(rep.sequences) >= 2
    assert "+0.77 m forward" in rep.lidar_to_vehicle
    for s in rep.sequences:
        print(s)
        assert s.frames >= 5 and s.median_m < 0.5 and s.p90_m < 3.0 and not s.flagged and s.mean_score > 0.2
        assert abs(s.along_m) < 1.0 and max(map(abs, s.consensus_en)) < 0.5
    raw = alignment(ag_tiny, progress=False, lidar_to_vehicle="none", every=2)
    for s in raw.sequences:
        assert 0.4 < s.along_m < 1.5 and abs(s.across_m) < 0.5  # the lever arm, forward
    assert dt_main(["verify", str(ag_tiny), "--alignment", "--every", "4", "--no-raw"]) == 0
    out = capsys.readouterr().out
    assert "alignment" in out and "median m" in out and "0 problems" in out
    assert dt_main(["verify", str(ag_tiny), "--alignment", "--every", "8", "--max-offset", "-1", "--no-raw",
                    "--min-frames", "2"]) == 1
    assert "FLAGGED" in capsys.readouterr().out


def test_verify_alignment_says_when_a_drive_has_too_few_frames_to_judge(ag_tiny, capsys):
    """A drive with fewer placed frames than min_frames is reported as not judged, never flagged, even at a
    threshold every drive exceeds; the command warns and passes; given enough frames it flags again."""
    few = alignment(ag_tiny, progress=False, every=8, max_median_m=-1.0)
    assert few.min_frames == 10 and few.sequences and all(0 < s.frames < 10 for s in few.sequences)
    assert few.unjudged == few.sequences and not few.flagged
    assert "too few frames to judge (under 10)" in few.text() and "FLAGGED" not in few.text()
    judged = alignment(ag_tiny, progress=False, every=8, max_median_m=-1.0, min_frames=1)
    assert not judged.unjudged and judged.flagged == judged.sequences
    with pytest.raises(ValueError, match="min_frames must be at least 1"):
        alignment(ag_tiny, progress=False, min_frames=0)
    assert dt_main(["verify", str(ag_tiny), "--alignment", "--every", "8", "--max-offset", "-1", "--no-raw"]) == 0
    out = capsys.readouterr().out
    assert out.count("fewer than --min-frames 10: too few to judge its alignment") == len(few.sequences)
    assert "FLAGGED" not in out and "0 problems" in out


def test_verify_alignment_measures_a_displaced_tile(ag_tiny, tmp_path):
    """Each frame paired with the next frame's road-map tile (centred ~1.5-2 m ahead): the check measures
    that offset, behind the tile's centre along the track, and flags it at a 1 m threshold."""
    import csv

    rows = list(csv.DictReader((ag_tiny / "manifest.csv").open()))
    out = []
    for a, b in itertools.pairwise(rows):
        if a["seq"] == b["seq"]:
            out.append(dict(a, aerial_roadmap=b["aerial_roadmap"], aerial_satellite=b["aerial_satellite"]))
    with (tmp_path / "manifest.csv").open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(out)
    (tmp_path / "meta.json").write_text((ag_tiny / "meta.json").read_text())
    (tmp_path / "aerial").symlink_to(ag_tiny / "aerial")  # the tiles, inside the dataset folder as they must be
    step = np.median([math.hypot(float(a["utm_e"]) - float(b["utm_e"]), float(a["utm_n"]) - float(b["utm_n"]))
                      for a, b in itertools.pairwise(rows) if a["seq"] == b["seq"]])
    rep = alignment(tmp_path, progress=False, max_median_m=1.0)
    for s in rep.sequences:
        print(s, step)
        assert abs(s.median_m - step) < 0.6 and s.along_m < -0.6 * step and s.flagged


def test_lidar_offset_from_calibration(synthtown_tiny):
    t, text = resolve_lidar_to_vehicle("auto", synthtown_tiny)
    assert t is not None and t[:3, 3] == pytest.approx([0.77, 0.0, 0.85], abs=0.02) and "calibration" in text
    assert resolve_lidar_to_vehicle("auto", synthtown_tiny / "nowhere")[0] is None
    assert resolve_lidar_to_vehicle((1.0, -0.5), None)[0][:2, 3].tolist() == [1.0, -0.5]
    with pytest.raises(ValueError):
        resolve_lidar_to_vehicle("sideways", None)
