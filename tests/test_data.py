"""agplace.data: the AG contract reader, validation carving, transforms, bad-file errors, loaders."""

from __future__ import annotations

import dataclasses
import shutil

import cv2
import numpy as np
import pytest
import torch

from agplace.data import (
    AGDataModule,
    DatasetError,
    ImageTransform,
    SampleError,
    TileDataset,
    TileTransform,
    load_ag_dataset,
    load_points,
    load_rgb,
    transforms,
)
from agplace.data.transforms import IMAGENET_MEAN, IMAGENET_STD, PointTransform, grid_mean


def test_splits_and_validation_carving(ag_tiny):
    ds = load_ag_dataset(ag_tiny, val_ratio=0.1)
    assert set(ds.maptypes) == {"satellite", "roadmap"}
    for seq in {f.seq for f in ds.frames}:
        fr = sorted((f for f in ds.frames if f.seq == seq), key=lambda f: f.frame)
        labels = [f.split for f in fr]
        n_test = labels.count("test")
        n_train_orig = len(fr) - n_test
        n_val = int(np.ceil(n_train_orig * 0.1))
        # order within a sequence: train, then val (end of the training part), then test
        assert labels == ["train"] * (n_train_orig - n_val) + ["val"] * n_val + ["test"] * n_test
    assert all(f.image.is_file() and f.lidar.is_file() and f.tiles["satellite"].is_file() for f in ds.frames)
    assert load_ag_dataset(ag_tiny, val_ratio=0.0).split("val") == []
    with pytest.raises(DatasetError, match="not in this dataset"):
        load_ag_dataset(ag_tiny, maptypes=["hybrid"])


def test_transforms_hand_values():
    img = np.zeros((188, 704, 3), np.uint8)
    img[:] = (255, 0, 128)
    x = ImageTransform(94)(img)
    assert x.shape == (3, 94, 352)
    np.testing.assert_allclose(x[:, 0, 0].numpy(), (np.array([1.0, 0.0, 128 / 255]) - IMAGENET_MEAN) / IMAGENET_STD,
                               rtol=1e-5)
    tile = np.arange(320 * 320 * 3, dtype=np.int64).reshape(320, 320, 3) % 251
    t = TileTransform(256)(tile.astype(np.uint8))
    assert t.shape == (3, 256, 256)
    expect = (tile[32, 32, 0] / 255.0 - IMAGENET_MEAN[0]) / IMAGENET_STD[0]
    assert float(t[0, 0, 0]) == pytest.approx(expect, rel=1e-5)
    assert TileTransform(256, resize=128)(tile.astype(np.uint8)).shape == (3, 128, 128)


def test_bad_files_name_the_file(tmp_path):
    png = tmp_path / "bad.png"
    png.write_bytes(b"\x89PNG\r\n\x1a\nnot really")
    with pytest.raises(SampleError, match="bad.png: not a decodable image"):
        load_rgb(png)
    with pytest.raises(SampleError, match="missing"):
        load_rgb(tmp_path / "none.png")
    nan = tmp_path / "nan.bin"
    np.full((10, 4), np.nan, np.float32).tofile(nan)
    with pytest.raises(SampleError, match="nan.bin: no finite point"):
        load_points(nan)
    odd = tmp_path / "odd.bin"
    np.zeros(7, np.float32).tofile(odd)
    with pytest.raises(SampleError, match="28 bytes is not a whole number of 16-byte points"):
        load_points(odd)
    nus = tmp_path / "x.pcd.bin"
    np.arange(20, dtype=np.float32).tofile(nus)  # 4 points of 5 values
    assert load_points(nus).shape == (4, 4)
    empty = tmp_path / "empty.bin"
    empty.write_bytes(b"")
    with pytest.raises(SampleError, match="empty"):
        load_points(empty)


def test_datamodule_batches(ag_tiny, tmp_path):
    dm = AGDataModule(str(ag_tiny), image_short_side=64, tile_crop=256, tile_resize=64, batch_size=4,
                      eval_batch_size=8, num_workers=0)
    dm.setup("fit")
    b = next(iter(dm.train_dataloader()))
    assert b["images"].shape == (4, 3, 64, 235) and b["images"].dtype == torch.float32
    assert len(b["points"]) == 4 and all(p.shape[1] == 4 and len(p) > 1000 for p in b["points"])
    assert set(b["tiles"]) == {"satellite", "roadmap"} and b["tiles"]["roadmap"].shape == (4, 3, 64, 64)
    assert b["xy"].dtype == torch.float64
    ground, tiles = dm.val_dataloader()
    assert len(ground.dataset) == len(tiles.dataset) == len(dm.frames["val"]) > 0
    # a corrupt tile fails loudly, naming the file (a damaged copy: ag_tiny is shared by the whole test run)
    frame = dm.frames["train"][0]
    bad = tmp_path / "bad.png"
    bad.write_bytes(frame.tiles["satellite"].read_bytes()[:64])
    damaged = dataclasses.replace(frame, tiles={**frame.tiles, "satellite": bad})
    with pytest.raises(SampleError, match=str(bad)):
        TileDataset([damaged], dm.maptypes, dm.tile_tf)[0]
    assert cv2.imread(str(frame.tiles["satellite"])) is not None


def test_grid_database(ag_tiny, tmp_path):
    """load_grid reads aerial_grid.csv (one entry per grid point, tiles on disk, a 25 m lattice) and says
    which file is wrong when the dataset has no grid or the grid file lacks a map type."""
    import json

    from agplace.data import load_grid

    ds = load_ag_dataset(ag_tiny)
    grid = load_grid(ds)
    meta = json.loads((ag_tiny / "meta.json").read_text())
    assert len(grid) == meta["counts"]["grid_points"] > 0
    assert all(g.tiles["satellite"].is_file() and g.tiles["roadmap"].is_file() for g in grid)
    xy = np.array([g.xy for g in grid])
    steps = np.diff(np.unique(np.round(xy[:, 0], 3)))
    assert np.allclose(steps, 25.0)
    copy = tmp_path / "ag"
    shutil.copytree(ag_tiny, copy, ignore=shutil.ignore_patterns("aerial"))
    no_grid = dict(meta, grid=None)
    (copy / "meta.json").write_text(json.dumps(no_grid))
    with pytest.raises(DatasetError, match="no grid database"):
        load_grid(load_ag_dataset(copy))
    (copy / "meta.json").write_text(json.dumps(meta))
    text = (copy / "aerial_grid.csv").read_text().replace("aerial_roadmap", "aerial_hybrid")
    (copy / "aerial_grid.csv").write_text(text)
    with pytest.raises(DatasetError, match="aerial_grid.csv: columns missing: aerial_roadmap"):
        load_grid(load_ag_dataset(copy))


def test_manifest_without_format_columns_loads_and_verifies_as_before(ag_tiny, tmp_path):
    """A manifest written before image_format / lidar_format: loaded and verified as it always was (the
    scan layout from the file name); a format the tools do not know is refused, naming the line."""
    import csv

    from datasets_tools.verify import verify

    copy = tmp_path / "ag"
    shutil.copytree(ag_tiny, copy, symlinks=True)
    rows = list(csv.DictReader((copy / "manifest.csv").open()))
    assert {r["image_format"] for r in rows} == {""} and {r["lidar_format"] for r in rows} == {""}
    cols = [c for c in rows[0] if c not in ("image_format", "lidar_format")]
    with (copy / "manifest.csv").open("w", newline="") as f:
        w = csv.DictWriter(f, cols, extrasaction="ignore", lineterminator="\n")
        w.writeheader()
        w.writerows(rows)
    old = load_ag_dataset(copy)
    assert [(f.seq, f.frame, f.image_format, f.lidar_format) for f in old.frames] == \
        [(f.seq, f.frame, "", "") for f in load_ag_dataset(ag_tiny).frames]
    assert verify(copy, progress=False).problems == []
    rows[1]["lidar_format"] = "velodyne_hdl64"
    with (copy / "manifest.csv").open("w", newline="") as f:
        w = csv.DictWriter(f, list(rows[0]), lineterminator="\n")
        w.writeheader()
        w.writerows(rows)
    with pytest.raises(DatasetError, match=r"manifest.csv:3: unknown LiDAR layout 'velodyne_hdl64'"):
        load_ag_dataset(copy)
    problems = verify(copy, check_raw=False, progress=False).problems
    assert len(problems) == 1 and "manifest.csv:3" in problems[0] and "velodyne_hdl64" in problems[0]


def test_point_transform_north_up_and_square_crop():
    # a point 10 m ahead and one 3 m to the left; the vehicle faces north (ENU yaw pi/2)
    pts = np.array([[10.0, 0.0, 1.0, 0.5], [0.0, 3.0, 2.0, 0.1], [40.0, 0.0, 1.0, 0.0]], np.float32)
    out = PointTransform(north_up=True)(pts, yaw=np.pi / 2).numpy()
    np.testing.assert_allclose(out[0], [0.0, 10.0, 1.0, 0.5], atol=1e-5)  # ahead = north (+y)
    np.testing.assert_allclose(out[1], [-3.0, 0.0, 2.0, 0.1], atol=1e-5)  # left of north-facing = west (-x)
    # facing east (yaw 0) the frame is unchanged; the square crop keeps |x|, |y| <= 12.5 m
    kept = PointTransform(north_up=True, square=12.5)(pts, yaw=0.0).numpy()
    np.testing.assert_allclose(kept, pts[:2], atol=1e-6)
    with pytest.raises(ValueError, match="heading"):
        PointTransform(north_up=True)(pts, yaw=float("nan"))


def test_grid_mean_is_the_mean_per_cell_on_both_paths(monkeypatch):
    """One row per occupied cell, ascending in x-major cell order, each column the mean of the cell's
    points; the dense-count path (a bounded grid) and the sorted path (a large one) agree bit for bit."""
    hand = np.array([[0.2, 0.1, 0.3, 1.0], [0.6, 0.9, 0.1, 3.0], [-0.5, 0.5, 0.5, 2.0]], np.float32)
    # cells (-1, 0, 0) and (0, 0, 0): the negative x cell first; the two points of cell 0 averaged
    np.testing.assert_allclose(grid_mean(hand, 1.0), [[-0.5, 0.5, 0.5, 2.0], [0.4, 0.5, 0.2, 2.0]], atol=1e-6)
    rng = np.random.default_rng(3)
    pts = np.concatenate([rng.uniform(-12.5, 12.5, (5000, 2)), rng.uniform(-2.0, 6.0, (5000, 1)),
                          rng.random((5000, 1))], 1).astype(np.float32)
    dense = grid_mean(pts, 1.0)
    cells = np.floor(pts[:, :3] / 1.0).astype(np.int64)
    ref_keys = sorted({tuple(c) for c in cells})
    assert len(dense) == len(ref_keys)
    for row, key in zip(dense[::97], ref_keys[::97]):
        members = pts[(cells == key).all(1)]
        np.testing.assert_allclose(row, members.astype(np.float64).mean(0), rtol=1e-6, atol=1e-6)
    monkeypatch.setattr(transforms, "_DENSE_CELLS", 0)  # every grid is "large": the sorted path
    assert grid_mean(pts, 1.0).tobytes() == dense.tobytes()


def test_datamodule_crops_to_the_tile_footprint(ag_tiny):
    dm = AGDataModule(str(ag_tiny), image_short_side=48, tile_crop=256, tile_resize=64, num_workers=0,
                      north_up=True, crop_to_tile=True, crop_margin=1.0)
    dm.setup()
    half = dm.footprint_half_width()
    assert half == pytest.approx(0.5 * 256 * dm.dataset.meta["metres_per_pixel"])
    item = dm.ground("train")[0]
    assert len(item["points"]) > 0 and float(item["points"][:, :2].abs().max()) <= half + 1.0 + 1e-4


def test_square_symmetries_move_cloud_and_tile_together():
    from agplace.common.conditions import N_DIHEDRAL
    from agplace.data.datasets import dihedral_points, dihedral_tile

    # a tile 8 x 8 with one bright pixel north-north-east of the centre (row 1, column 5), and a
    # point at the matching place in a north-up frame (x east, y north; 1 px = 1 m, centre at 4, 4)
    tile = torch.zeros(1, 8, 8)
    tile[0, 1, 5] = 1.0
    pt = torch.tensor([[5.5 - 4.0, 4.0 - 1.5, 0.0, 0.3]])
    seen = set()
    for k in range(N_DIHEDRAL):
        t, p = dihedral_tile(tile, k), dihedral_points(pt, k)
        row, col = map(int, torch.nonzero(t[0])[0])
        assert (col + 0.5 - 4.0, 4.0 - (row + 0.5)) == pytest.approx(tuple(p[0, :2].tolist()))
        assert p[0, 2:].tolist() == pytest.approx([0.0, 0.3])
        seen.add((row, col))
    assert len(seen) == N_DIHEDRAL  # eight distinct symmetries
    # a quarter turn counter-clockwise takes east to north
    assert dihedral_points(torch.tensor([[5.0, 0.0, 1.0]]), 1)[0, :2].tolist() == pytest.approx([0.0, 5.0])


def test_camera_image_is_mirrored_with_the_mirrors_only():
    """A quarter turn of the world about the vehicle changes only its heading (same image); a mirror in a
    vertical plane mirrors the image left-right: checked on a pinhole camera, then on dihedral_image."""
    from agplace.common.conditions import N_DIHEDRAL
    from agplace.data.datasets import dihedral_image, dihedral_points

    f, cx = 100.0, 50.0

    def column(points: torch.Tensor, yaw: float) -> torch.Tensor:
        """Image column of north-up points [N, 2] seen by a camera at the origin facing ``yaw`` (CCW from
        east): u = cx + f * right / forward."""
        fwd = torch.tensor([np.cos(yaw), np.sin(yaw)], dtype=points.dtype)
        right = torch.tensor([np.sin(yaw), -np.cos(yaw)], dtype=points.dtype)
        return cx + f * (points @ right) / (points @ fwd)

    pts = torch.tensor([[8.0, 3.0, 0.0], [6.0, -2.0, 1.0], [9.0, 1.0, 2.0]], dtype=torch.float64)
    yaw = 0.3
    u = column(pts[:, :2], yaw)
    for k in range(N_DIHEDRAL):
        turned_yaw = yaw + (k % 4) * np.pi / 2
        if k >= 4:
            turned_yaw = np.pi - turned_yaw  # x -> -x takes the heading vector (c, s) to (-c, s)
        u_k = column(dihedral_points(pts, k)[:, :2], turned_yaw)
        np.testing.assert_allclose(u_k.numpy(), (2 * cx - u).numpy() if k >= 4 else u.numpy(), atol=1e-9)
    image = torch.arange(2 * 3 * 4, dtype=torch.float32).reshape(2, 3, 4)
    for k in range(N_DIHEDRAL):
        expected = image.flip(-1) if k >= 4 else image
        assert torch.equal(dihedral_image(image, k), expected)
        assert torch.equal(dihedral_image(image[None], k)[0], expected)


def test_augmented_pairs_turn_cloud_tile_and_image_by_one_symmetry(ag_tiny):
    from agplace.data.datasets import (
        N_DIHEDRAL,
        TileDataset,
        TrainPairDataset,
        dihedral_image,
        dihedral_points,
        dihedral_tile,
    )

    dm = AGDataModule(str(ag_tiny), image_short_side=48, tile_crop=256, tile_resize=64, num_workers=0,
                      north_up=True, augment_symmetry=True)
    dm.setup()
    tiles = dm.train_tiles
    plain = TrainPairDataset(dm.ground("train"), TileDataset(tiles.frames, tiles.maptypes, tiles.tile_tf))[3]
    augmented = TrainPairDataset(dm.ground("train"), dm.train_tiles, augment=True)
    seen = set()
    torch.manual_seed(0)
    for _ in range(24):
        item = augmented[3]
        k = next(k for k in range(N_DIHEDRAL)
                 if torch.equal(item["tiles"]["roadmap"], dihedral_tile(plain["tiles"]["roadmap"], k)))
        seen.add(k)
        for m in plain["tiles"]:
            assert torch.equal(item["tiles"][m], dihedral_tile(plain["tiles"][m], k))
        assert torch.equal(item["points"], dihedral_points(plain["points"], k))
        assert torch.equal(item["images"], dihedral_image(plain["images"], k))
    assert {k >= 4 for k in seen} == {False, True}
