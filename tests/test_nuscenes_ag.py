"""nuScenes-AG as the paper builds it, on the schema-true nuScenes fixture (six camera JPEGs per keyframe,
LIDAR_TOP keyframe and sweep scans): the six-camera panorama (size, order, pixels), LIDAR_TOP sweeps moved
into the keyframe's frame (transforms worked out by hand), the devkit's scene splits (named scenes), the
devkit's per-map reference coordinates, and a build + verify + load of the whole thing."""

from __future__ import annotations

import csv
import hashlib
import json
import math
import re
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
from helpers.fixtures_raw import (
    NUSC_CAM_COLOURS,
    NUSC_CAM_SIZE,
    NUSC_CAM_STRIPE,
    NUSC_KEY_POINTS,
    NUSC_SCENES,
    nusc_camera_image,
    write_nuscenes,
)

from datasets_tools.build import BuildConfig, BuildError, build
from datasets_tools.derived import DerivedError
from datasets_tools.fetch import FetchPolicy
from datasets_tools.plan import plan_build
from datasets_tools.readers import nuscenes_splits, read_frames
from datasets_tools.readers.nuscenes import (
    PANORAMA_CAMERAS,
    REFERENCE_COORDINATES,
    PanoramaRecipe,
    derive_latlon,
    derive_latlon_official,
    derive_latlon_wgs84,
    make_panorama,
    make_sweeps,
    transform_matrix,
)
from datasets_tools.sources import LocalSource
from datasets_tools.verify import verify

MINI = {"version": "v1.0-mini"}
RING = ("CAM_FRONT_LEFT", "CAM_FRONT", "CAM_FRONT_RIGHT", "CAM_BACK_RIGHT", "CAM_BACK", "CAM_BACK_LEFT")


@pytest.fixture(scope="module")
def nusc(tmp_path_factory):
    root = tmp_path_factory.mktemp("nuscenes")
    write_nuscenes(root)
    return root


def _copy(root, tmp_path):
    dst = tmp_path / "nuscenes"
    shutil.copytree(root, dst)
    return dst


def _edit_table(root, version, name, edit):
    path = root / version / f"{name}.json"
    rows = json.loads(path.read_text())
    edit(rows)
    path.write_text(json.dumps(rows))


# ----------------------------------------------------------------------------------------------- positions
def test_reference_coordinates_are_the_devkits_and_follow_the_logs_location(nusc, tmp_path):
    # export_poses.py of nuscenes-devkit 1.2.0, REFERENCE_COORDINATES (the maps' south-west corners)
    assert REFERENCE_COORDINATES == {
        "boston-seaport": (42.336849169438615, -71.05785369873047),
        "singapore-onenorth": (1.2882100868743724, 103.78475189208984),
        "singapore-hollandvillage": (1.2993652317780957, 103.78217697143555),
        "singapore-queenstown": (1.2782562240223188, 103.76741409301758),
    }
    # the map origin is the reference corner itself, and 1 km north is 1000 / R radians of latitude
    assert derive_latlon("boston-seaport", 0.0, 0.0) == pytest.approx((42.336849169438615, -71.05785369873047),
                                                                      abs=1e-12)
    lat, lon = derive_latlon("singapore-queenstown", 0.0, 1000.0)
    assert lat - 1.2782562240223188 == pytest.approx(math.degrees(1000.0 / 6378137.0), rel=1e-9)
    assert lon == pytest.approx(103.76741409301758, abs=1e-12)
    # the location is the scene's log's: the same map translation moves with the log's location
    root = _copy(nusc, tmp_path)
    locations = {"log-0": "singapore-hollandvillage", "log-1": "boston-seaport"}

    def relocate(rows):
        for r in rows:
            r["location"] = locations.get(r["token"], r["location"])

    _edit_table(root, "v1.0-mini", "log", relocate)
    before = {(f.seq, f.frame): f for f in read_frames("nuscenes", nusc, **MINI).frames}
    after = {(f.seq, f.frame): f for f in read_frames("nuscenes", root, **MINI).frames}
    for (seq, k), f in after.items():
        x, y, _, _ = NUSC_SCENES[seq][1][k]
        location = {"scene-0061": "singapore-hollandvillage", "scene-0103": "boston-seaport"}[seq]
        assert (f.lat, f.lon) == pytest.approx(derive_latlon(location, x, y), abs=1e-12)
        assert (f.lat, f.lon) != pytest.approx((before[(seq, k)].lat, before[(seq, k)].lon), abs=1e-6)
    assert {f.utm_zone for f in after.values() if f.seq == "scene-0103"} == {"19T"}  # Boston: a zone of its own
    assert {f.utm_zone for f in after.values() if f.seq == "scene-0061"} == {"48N"}
    only = read_frames("nuscenes", root, **MINI, locations="boston-seaport")
    assert {f.seq for f in only.frames} == {"scene-0103"} and not any(s.seq == "scene-0061" for s in only.skipped)
    with pytest.raises(ValueError, match="locations: unknown mars-base"):
        read_frames("nuscenes", root, **MINI, locations="mars-base")


def test_positions_on_wgs84_and_as_the_official_code(nusc, tmp_path):
    import utm

    a, e2 = 6378137.0, 6.69437999014e-3  # WGS84
    for loc, (lat0, lon0) in REFERENCE_COORDINATES.items():
        meridian = a * (1 - e2) / (1 - e2 * math.sin(math.radians(lat0)) ** 2) ** 1.5  # radius of curvature
        lat, lon = derive_latlon_wgs84(loc, 0.0, 100.0)
        assert lat - lat0 == pytest.approx(math.degrees(100.0 / meridian), rel=1e-4) and lon == pytest.approx(lon0)
        assert derive_latlon_wgs84(loc, 0.0, 0.0) == (lat0, lon0)
    # the devkit's sphere (R = a) near the equator: a metre north is 0.67 % too few degrees, ~25 m at the
    # far (north) edge of singapore-queenstown (3687 m)
    lat_d, _ = derive_latlon("singapore-queenstown", 0.0, 3687.1)
    lat_w, _ = derive_latlon_wgs84("singapore-queenstown", 0.0, 3687.1)
    assert 24.0 < math.radians(lat_w - lat_d) * 6335500.0 < 25.5
    # official: the UTM coordinates of the corner plus the translation; Boston's turned 1.5 deg clockwise
    e0, n0, zn, _ = utm.from_latlon(*REFERENCE_COORDINATES["singapore-onenorth"])
    e, n, _, _ = utm.from_latlon(*derive_latlon_official("singapore-onenorth", 300.0, 400.0), force_zone_number=zn)
    assert (e, n) == pytest.approx((e0 + 300.0, n0 + 400.0), abs=1e-4)
    e0, n0, zn, _zl = utm.from_latlon(*REFERENCE_COORDINATES["boston-seaport"])
    e, n, _, _ = utm.from_latlon(*derive_latlon_official("boston-seaport", 1000.0, 0.0), force_zone_number=zn)
    turn = math.radians(1.5)
    assert (e, n) == pytest.approx((e0 + 1000.0 * math.cos(turn), n0 - 1000.0 * math.sin(turn)), abs=1e-4)
    root = _copy(nusc, tmp_path)
    _edit_table(root, "v1.0-mini", "log",
                lambda rows: [r.update(location="boston-seaport") for r in rows if r["token"] == "log-1"])
    devkit = {(f.seq, f.frame): f for f in read_frames("nuscenes", root, **MINI).frames}
    official = {(f.seq, f.frame): f for f in read_frames("nuscenes", root, **MINI, positions="official").frames}
    for key, f in official.items():
        x, y, _, _ = NUSC_SCENES[key[0]][1][key[1]]
        location = "boston-seaport" if key[0] == "scene-0103" else "singapore-onenorth"
        assert (f.lat, f.lon) == pytest.approx(derive_latlon_official(location, x, y), abs=1e-12)
        turned = math.radians(1.5) if location == "boston-seaport" else 0.0
        assert (devkit[key].yaw - f.yaw - turned + math.pi) % (2 * math.pi) - math.pi == pytest.approx(0.0, abs=1e-12)
    wgs = read_frames("nuscenes", root, **MINI, positions="wgs84").frames
    assert [(f.lat, f.lon) for f in wgs] == [derive_latlon_wgs84(
        "boston-seaport" if f.seq == "scene-0103" else "singapore-onenorth", *NUSC_SCENES[f.seq][1][f.frame][:2])
        for f in wgs]
    with pytest.raises(ValueError, match="positions must be one of devkit, wgs84, official"):
        read_frames("nuscenes", root, **MINI, positions="utm")


# ----------------------------------------------------------------------------------------------- panorama
def test_panorama_rows_and_recipes(nusc):
    res = read_frames("nuscenes", nusc, **MINI, camera="panorama", panorama_height=24, panorama_format="png")
    assert [(f.seq, f.frame) for f in res.frames] == [("scene-0061", 0), ("scene-0061", 1), ("scene-0061", 2),
                                                       ("scene-0103", 0)]
    assert all(f.image == f"ground/panorama/{f.seq}/{f.frame:010d}.png" for f in res.frames)
    assert all(f.lidar.startswith("samples/LIDAR_TOP/") for f in res.frames)  # lidar_sweeps=1: the keyframe file
    skipped = {(s.seq, s.frame): s.reason for s in res.skipped}
    assert "CAM_FRONT file missing" in skipped[("scene-0103", 1)]  # one of the six cameras is not on disk
    d = res.derived["image"]
    assert set(res.derived) == {"image"} and set(d.recipes) == {(f.seq, f.frame) for f in res.frames}
    assert d.describe() == {"folder": "panorama", "kind": "nuscenes-panorama", "cameras": list(PANORAMA_CAMERAS),
                            "height_px": 24, "format": "png"}
    recipe = d.recipes[("scene-0061", 1)]
    assert [f.split("/")[1] for f in recipe.files] == list(PANORAMA_CAMERAS)
    assert all(f.endswith(".jpg") and "__1532402928147951" in f for f in recipe.files)  # this sample's keyframes
    assert recipe.heights == (NUSC_CAM_SIZE[1],) * 6
    ring = read_frames("nuscenes", nusc, ["scene-0061"], **MINI, camera="panorama", panorama_cameras=",".join(RING))
    assert [f.split("/")[1] for f in ring.derived["image"].recipes[("scene-0061", 0)].files] == list(RING)
    assert ring.derived["image"].suffix == ".jpg" and ring.frames[0].image.endswith(".jpg")
    for bad, match in (({"panorama_height": 0}, "panorama_height"), ({"panorama_format": "webp"}, "panorama_format"),
                       ({"panorama_cameras": "CAM_FRONT,CAM_FRONT"}, "distinct"),
                       ({"panorama_cameras": "CAM_TOP"}, "distinct")):
        with pytest.raises(ValueError, match=match):
            read_frames("nuscenes", nusc, **MINI, camera="panorama", **bad)


def _slot_checks(pano, order, slot_w):
    """Every slot holds its camera: the colour in its middle, the black stripe at its left."""
    h = pano.shape[0]
    for i, ch in enumerate(order):
        x0 = i * slot_w
        stripe = round(NUSC_CAM_STRIPE * slot_w / NUSC_CAM_SIZE[0])
        middle = pano[h // 4: 3 * h // 4, x0 + stripe + 2: x0 + slot_w - 2].reshape(-1, 3).astype(int)
        assert np.abs(middle - np.array(NUSC_CAM_COLOURS[ch])).max() <= 12, (i, ch)
        assert pano[h // 4: 3 * h // 4, x0: x0 + stripe - 2].max() <= 40, (i, ch)  # the stripe: on the left


def test_panorama_size_order_and_pixels(nusc):
    res = read_frames("nuscenes", nusc, ["scene-0061"], **MINI, camera="panorama", panorama_height=24,
                      panorama_format="png")
    recipe = res.derived["image"].recipes[("scene-0061", 2)]
    pano = cv2.imdecode(np.frombuffer(make_panorama(nusc, recipe), np.uint8), cv2.IMREAD_COLOR)
    slot_w = round(NUSC_CAM_SIZE[0] * 24 / NUSC_CAM_SIZE[1])  # 64 x 36 -> 43 x 24 (42.67 rounded)
    assert slot_w == 43 and pano.shape == (24, 6 * 43, 3)
    # pixel for pixel: each camera's JPEG resized (area) to 43 x 24, side by side in PANORAMA_CAMERAS order
    want = cv2.hconcat([cv2.resize(cv2.imread(str(nusc / f)), (43, 24), interpolation=cv2.INTER_AREA)
                        for f in recipe.files])
    assert np.array_equal(pano, want)
    _slot_checks(pano, PANORAMA_CAMERAS, slot_w)
    # another order puts other cameras in the slots
    ring = PanoramaRecipe(tuple(recipe.files[PANORAMA_CAMERAS.index(c)] for c in RING), recipe.heights, 24, "png")
    _slot_checks(cv2.imdecode(np.frombuffer(make_panorama(nusc, ring), np.uint8), cv2.IMREAD_COLOR), RING, slot_w)
    # the default jpg, quality 95: the same picture up to JPEG's loss
    jpg = PanoramaRecipe(recipe.files, recipe.heights, 24, "jpg")
    data = make_panorama(nusc, jpg)
    assert data.startswith(b"\xff\xd8")
    assert np.abs(cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR).astype(int) - want).mean() < 3


def test_panorama_of_full_size_cameras_is_2046_by_192(tmp_path):
    """Six 1600 x 900 cameras at the official 192 px: 341 px each (341.33 rounded), 2046 x 192; decoded at
    quarter scale (225 px high, from the table's 900) and area-resized, within JPEG noise of resizing the
    full image."""
    files = []
    for ch in PANORAMA_CAMERAS:
        img = cv2.resize(nusc_camera_image(ch), (1600, 900), interpolation=cv2.INTER_NEAREST)
        files.append(f"samples/{ch}/full.jpg")
        (tmp_path / files[-1]).parent.mkdir(parents=True)
        cv2.imwrite(str(tmp_path / files[-1]), img)
    for heights in ((900,) * 6, (0,) * 6, (1800,) * 6):  # right, unknown, wrong (decoded too small: redone)
        pano = cv2.imdecode(np.frombuffer(make_panorama(tmp_path, PanoramaRecipe(tuple(files), heights, 192, "png")),
                                          np.uint8), cv2.IMREAD_COLOR)
        assert pano.shape == (192, 2046, 3)
        full = cv2.hconcat([cv2.resize(cv2.imread(str(tmp_path / f)), (341, 192), interpolation=cv2.INTER_AREA)
                            for f in files])
        assert np.abs(pano.astype(int) - full).mean() < 2.0
        _slot_checks(pano, PANORAMA_CAMERAS, 341)


def test_panorama_of_a_bad_camera_file(nusc, tmp_path):
    root = _copy(nusc, tmp_path)
    res = read_frames("nuscenes", root, ["scene-0061"], **MINI, camera="panorama")
    recipe = res.derived["image"].recipes[("scene-0061", 0)]
    path = root / recipe.files[3]
    path.write_bytes(path.read_bytes()[:-40])
    with pytest.raises(DerivedError, match=re.escape(f"{recipe.files[3]}: camera image truncated")):
        make_panorama(root, recipe)
    path.write_bytes(b"\xff\xd8 not a jpeg \xff\xd9")
    with pytest.raises(DerivedError, match="not decodable"):
        make_panorama(root, recipe)


# ----------------------------------------------------------------------------------------------- sweeps
def _points(data: bytes) -> np.ndarray:
    return np.frombuffer(data, np.float32).reshape(-1, 5).astype(np.float64)


def test_lidar_sweeps_into_the_keyframes_frame(nusc):
    """scene-0061 frame 1: keyframe at map (130, 252, 0.3) heading north; the sweep 0.25 s before it 2 m south
    with the same heading; keyframe 0 0.5 s before it at (120, 250, 0.2) heading east. LiDAR: 1 m forward,
    2 m up, x along the car's y (its +y is the car's -x, backwards). Worked by hand: a sweep point p is at
    p + (0, 2, 0) in the keyframe's LiDAR frame (2 m behind = +2 in LiDAR y); keyframe 0's (5, 0, 0) is
    car 0 (1, 5, 2), map (121, 255, 2.2), car 1 (3, 9, 1.9), LiDAR 1 (9, -2, -0.1); its (-3, 4, 1) is
    (13, 6, 0.9). The points within 1 m of the sensor in x and y are removed from every scan; the fifth value
    is the time lag."""
    res = read_frames("nuscenes", nusc, ["scene-0061"], **MINI, lidar_sweeps=3)
    d = res.derived["lidar"]
    assert all(f.lidar == f"ground/lidar_top_sweeps3/scene-0061/{f.frame:010d}.pcd.bin" for f in res.frames)
    assert all(f.image.startswith("samples/CAM_FRONT/") for f in res.frames)
    r0, r1 = d.recipes[("scene-0061", 0)], d.recipes[("scene-0061", 1)]
    assert len(r0.files) == 1 and r0.files[0].startswith("samples/LIDAR_TOP/")  # no scan before a scene's first
    assert [f.split("/")[0] for f in r1.files] == ["samples", "sweeps", "samples"]
    assert r1.lags == pytest.approx((0.0, 0.25, 0.5))
    key = [[5, 0, 0, 10, 0], [-3, 4, 1, 30, 0]]
    sweep = [[5, 2, 0, 40, 0.25], [2, -5, 0.5, 60, 0.25]]
    key0 = [[9, -2, -0.1, 10, 0.5], [13, 6, 0.9, 30, 0.5]]
    assert np.allclose(_points(make_sweeps(nusc, r1)), key + sweep + key0, atol=1e-5)
    assert np.allclose(_points(make_sweeps(nusc, r0)), key, atol=1e-6)
    two = read_frames("nuscenes", nusc, ["scene-0061"], **MINI, lidar_sweeps=2).derived["lidar"]
    assert np.allclose(_points(make_sweeps(nusc, two.recipes[("scene-0061", 1)])), key + sweep, atol=1e-5)
    assert two.folder == "lidar_top_sweeps2" and two.params["min_distance_m"] == 1.0
    # no point removed at min distance 0: the second point of each scan stays
    all_pts = read_frames("nuscenes", nusc, ["scene-0061"], **MINI, lidar_sweeps=2, lidar_min_distance=0)
    assert len(_points(make_sweeps(nusc, all_pts.derived["lidar"].recipes[("scene-0061", 1)]))) == 6


def test_transform_matrix_and_the_devkits_composition():
    """transform_matrix(inverse=True) is the inverse; the chain of the devkit's from_file_multisweep
    (ref_from_car . car_from_global . global_from_car . car_from_current) is what the recipe holds."""
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(3)
    for _ in range(20):
        x, y, z, w = Rotation.random(random_state=rng).as_quat()
        t = rng.normal(size=3) * 50
        m, inv = transform_matrix(t, [w, x, y, z]), transform_matrix(t, [w, x, y, z], inverse=True)
        assert np.allclose(m @ inv, np.eye(4), atol=1e-12) and np.allclose(m[:3, 3], t)
    with pytest.raises(ValueError, match="quaternion"):
        transform_matrix([0, 0, 0], [0, 0, 0, 0])


def test_lidar_sweeps_options_and_missing_files(nusc, tmp_path):
    for bad in (0, 1.5, True):
        with pytest.raises(ValueError, match="lidar_sweeps"):
            read_frames("nuscenes", nusc, **MINI, lidar_sweeps=bad)
    with pytest.raises(ValueError, match="lidar_min_distance"):
        read_frames("nuscenes", nusc, **MINI, lidar_sweeps=2, lidar_min_distance=-1)
    root = _copy(nusc, tmp_path)
    res = read_frames("nuscenes", root, ["scene-0061"], **MINI, lidar_sweeps=2)
    sweep = res.derived["lidar"].recipes[("scene-0061", 1)].files[1]
    (root / sweep).unlink()
    again = read_frames("nuscenes", root, ["scene-0061"], **MINI, lidar_sweeps=2)
    assert {(s.seq, s.frame): s.reason for s in again.skipped} == {
        ("scene-0061", 1): f"LIDAR_TOP sweep file missing: {sweep}"}
    assert len(read_frames("nuscenes", root, ["scene-0061"], **MINI).frames) == 3  # keyframes alone: all there
    close = NUSC_KEY_POINTS.copy()
    close[:, :2] = 0.1  # every point by the sensor
    key = res.derived["lidar"].recipes[("scene-0061", 0)]
    (root / key.files[0]).write_bytes(close.tobytes())
    with pytest.raises(DerivedError, match="no point left farther than 1.0 m"):
        make_sweeps(root, key)
    (root / key.files[0]).write_bytes(close.tobytes()[:-4])
    with pytest.raises(DerivedError, match="not a whole number"):
        make_sweeps(root, key)


# ----------------------------------------------------------------------------------------------- splits
def _digest(names) -> str:
    return hashlib.sha256("\n".join(names).encode()).hexdigest()[:16]


def test_vendored_devkit_scene_lists():
    s = nuscenes_splits
    assert (len(s.TRAIN), len(s.VAL), len(s.TEST), len(s.MINI_TRAIN), len(s.MINI_VAL)) == (700, 150, 150, 8, 2)
    assert not (set(s.TRAIN) & set(s.VAL) or set(s.TRAIN) & set(s.TEST) or set(s.VAL) & set(s.TEST))
    # sha256 of the lists as nuscenes-devkit 1.2.0's utils/splits.py defines them, one name a line
    assert [_digest(v) for v in (s.TRAIN, s.VAL, s.TEST, s.MINI_TRAIN, s.MINI_VAL)] == [
        "182d90e54953d7b0", "9c6d87239035bbd3", "9e0f5aba17a92e17", "c849f160715c4c6f", "12657200a28a6a68"]
    for name, where in (("scene-0001", s.TRAIN), ("scene-0061", s.TRAIN), ("scene-0003", s.VAL),
                        ("scene-0103", s.VAL), ("scene-0077", s.TEST), ("scene-1110", s.TRAIN),
                        ("scene-0061", s.MINI_TRAIN), ("scene-0553", s.MINI_TRAIN), ("scene-0553", s.VAL),
                        ("scene-0103", s.MINI_VAL), ("scene-0916", s.MINI_VAL)):
        assert name in where, name
    try:
        from nuscenes.utils import splits as devkit  # only where the devkit happens to be installed
    except Exception:
        return
    assert (list(s.TRAIN), list(s.VAL), list(s.TEST)) == (devkit.train, devkit.val, devkit.test)


def test_named_splits_of_the_reader(nusc, tmp_path):
    res = read_frames("nuscenes", nusc, **MINI)
    assert set(res.splits) == {"official", "train-val"}
    # v1.0-mini: the devkit's mini_train / mini_val
    assert res.splits["train-val"].of == {"scene-0061": "train", "scene-0103": "test"}  # scene-0999: in neither
    # official: every trainval scene (devkit train or val) train, every v1.0-test scene test
    assert res.splits["official"].of == {"scene-0061": "train", "scene-0103": "train", "scene-0999": "train"}
    # a v1.0-test folder beside: its scenes (here scene-0077 and scene-0078, from the devkit's test list) test
    root = _copy(nusc, tmp_path)
    shutil.copytree(root / "v1.0-mini", root / "v1.0-test")
    rename = {"scene-0061": "scene-0077", "scene-0103": "scene-0078", "scene-0999": "scene-0080"}
    _edit_table(root, "v1.0-test", "scene", lambda rows: [r.update(name=rename[r["name"]]) for r in rows])
    both = read_frames("nuscenes", root, version="v1.0-mini,v1.0-test")
    assert {f.seq for f in both.frames} == {"scene-0061", "scene-0103", "scene-0077", "scene-0078"}
    assert both.splits["official"].of == {"scene-0061": "train", "scene-0103": "train", "scene-0999": "train",
                                          "scene-0077": "test", "scene-0078": "test", "scene-0080": "test"}
    assert both.splits["train-val"].of == {"scene-0061": "train", "scene-0103": "test"}
    assert read_frames("nuscenes", root, version=["v1.0-mini", "v1.0-test"]).frames == both.frames
    shutil.copytree(root / "v1.0-mini", root / "v1.0-trainval")
    with pytest.raises(ValueError, match="scene scene-0061 is in both v1.0-mini and v1.0-trainval"):
        read_frames("nuscenes", root, version="v1.0-mini,v1.0-trainval")


# ----------------------------------------------------------------------------------------------- build
def _tiles(folder, frames, size):
    """A local pyramid holding every zoom-20 tile the frames' crops need (a grey gradient)."""
    folder.mkdir(parents=True)
    source = LocalSource(20, size, folder)
    tile = cv2.imencode(".png", np.tile(np.arange(256, dtype=np.uint8)[:, None, None], (1, 256, 3)))[1].tobytes()
    plan = source.plan(np.array([f.lat for f in frames]), np.array([f.lon for f in frames]), "satellite")
    for r in plan.iter_requests():
        path = Path(r.url)
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_bytes(tile)
    return source


def test_build_nuscenes_ag_end_to_end(nusc, tmp_path):
    """camera=panorama + lidar_sweeps=2 + --split train-val, scene-0103 moved to Boston (two UTM zones):
    the build writes the panoramas and clouds into ground/, verify passes, agplace loads it (images from the
    dataset, points in the keyframe's frame turned to the vehicle's axes, the two regions apart); a rerun keeps every ground file; other
    parameters are refused without --force; a frame whose camera file is corrupt is left out."""
    from agplace.data.datasets import GroundDataset
    from agplace.data.manifest import ZONE_OFFSET_M, load_ag_dataset
    from agplace.data.transforms import ImageTransform, PointTransform

    root = _copy(nusc, tmp_path)
    _edit_table(root, "v1.0-mini", "log",
                lambda rows: [r.update(location="boston-seaport") for r in rows if r["token"] == "log-1"])
    opts = dict(MINI, camera="panorama", panorama_height=24, lidar_sweeps=2)
    res = read_frames("nuscenes", root, **opts)
    source = _tiles(tmp_path / "tiles", res.frames, 64)
    out = tmp_path / "ag"
    cfg = BuildConfig(dataset="nuscenes", root=root, out=out, maptypes=["satellite"], size=64, split="train-val",
                      workers=2)
    quiet = {"progress": False, "log": lambda *a: None}
    plan = plan_build(cfg, res, source, None)
    assert (plan.train, plan.test) == (3, 1)
    assert [(d["column"], d["files"], d["on_disk"]) for d in plan.derived] == [("image", 4, 0), ("lidar", 4, 0)]
    rep = build(cfg, res, source, FetchPolicy(), None, **quiet)
    assert (rep.frames, rep.train, rep.test, rep.derived_written, rep.derived_reused) == (4, 3, 1, 8, 0)
    rows = list(csv.DictReader((out / "manifest.csv").open()))
    assert [(r["seq"], r["split"], r["image"], r["lidar"]) for r in rows][-1] == (
        "scene-0103", "test", "ground/panorama/scene-0103/0000000000.jpg",
        "ground/lidar_top_sweeps2/scene-0103/0000000000.pcd.bin")
    meta = json.loads((out / "meta.json").read_text())
    assert meta["derived"]["image"]["height_px"] == 24 and meta["derived"]["lidar"]["sweeps"] == 2
    assert meta["split"]["name"] == "train-val" and meta["split"]["test_sequences"] == ["scene-0103"]
    assert (out / "ground/panorama/derivation.json").is_file()
    assert cv2.imread(str(out / rows[0]["image"])).shape == (24, 6 * 43, 3)
    report = verify(out)
    assert report.problems == [] and report.rows == 4
    ds = load_ag_dataset(out)
    assert {f.split for f in ds.frames} == {"train", "val", "test"}
    f = ds.frames[1]
    assert f.image == out / rows[1]["image"] and f.lidar == out / rows[1]["lidar"]
    sample = GroundDataset(ds.frames, ImageTransform(24), PointTransform(max_range=100.0))[1]
    assert tuple(sample["images"].shape) == (3, 24, 258)
    pts = sample["points"].numpy()
    # keyframe + sweep in the keyframe's LiDAR frame (close ones out; LiDAR x {5, -3, 5, 2}, y {0, 4, 2, -5}),
    # then in the vehicle's axes by LIDAR_TOP's calibration: a quarter turn, the LiDAR's x is the car's left
    assert np.allclose(np.sort(pts[:, 1]), np.sort([5, -3, 5, 2]), atol=1e-5)
    assert np.allclose(np.sort(pts[:, 0]), np.sort([0, -4, -2, 5]), atol=1e-5)
    # two UTM zones, 19T (Boston) and 48N (Singapore): each keeps its metres, Singapore moved 1e8 m east
    assert ds.frames[-1].seq == "scene-0103" and ds.frames[-1].xy[0] == float(rows[-1]["utm_e"])
    assert ds.frames[0].xy[0] == pytest.approx(float(rows[0]["utm_e"]) + ZONE_OFFSET_M)
    # a rerun makes nothing again
    rep2 = build(cfg, res, source, FetchPolicy(), None, **quiet)
    assert (rep2.derived_written, rep2.derived_reused, rep2.written) == (0, 8, 0)
    # other panorama parameters: refused, then rebuilt with --force
    res12 = read_frames("nuscenes", root, **dict(opts, panorama_height=12))
    with pytest.raises(BuildError, match=r"height_px 24 -> 12"):
        build(cfg, res12, source, FetchPolicy(), None, **quiet)
    assert "height_px 24 -> 12" in plan_build(cfg, res12, source, None).summary()
    cfg.force = True
    rep3 = build(cfg, res12, source, FetchPolicy(), None, **quiet)
    assert rep3.derived_written == 4 and rep3.derived_reused == 4 and rep3.removed == 4
    assert cv2.imread(str(out / rows[0]["image"])).shape == (12, 6 * 21, 3) and verify(out).problems == []
    # no longer accumulating sweeps: that folder is not part of the build (refused, then removed with --force)
    keyframes = read_frames("nuscenes", root, **dict(opts, panorama_height=12, lidar_sweeps=1))
    cfg.force = False
    with pytest.raises(BuildError, match="ground files are not part of this build"):
        build(cfg, keyframes, source, FetchPolicy(), None, **quiet)
    cfg.force = True
    build(cfg, keyframes, source, FetchPolicy(), None, **quiet)
    assert sorted(p.name for p in (out / "ground").iterdir()) == ["panorama"] and verify(out).problems == []
    assert "lidar" not in json.loads((out / "meta.json").read_text())["derived"]
    # the official split needs v1.0-test: refused before anything is written
    with pytest.raises(BuildError, match="--split official leaves no test frame"):
        build(BuildConfig(dataset="nuscenes", root=root, out=tmp_path / "o", maptypes=["satellite"], size=64,
                          split="official"), res, source, FetchPolicy(), None, **quiet)
    with pytest.raises(BuildError, match="--split trainval: the nuscenes reader offers ratio, official, train-val"):
        plan_build(BuildConfig(dataset="nuscenes", root=root, out=tmp_path / "o", maptypes=["satellite"], size=64,
                               split="trainval"), res, source, None)
    assert not (tmp_path / "o").exists()
    # a corrupt camera file: its frame is left out and listed, the others built
    bad = res.derived["image"].recipes[("scene-0061", 2)].files[0]
    (root / bad).write_bytes(b"\xff\xd8 broken")
    out2 = tmp_path / "ag2"
    rep4 = build(BuildConfig(dataset="nuscenes", root=root, out=out2, maptypes=["satellite"], size=64), res, source,
                 FetchPolicy(), None, **quiet)
    assert rep4.frames == 3 and rep4.derived_failed == 1
    left = list(csv.DictReader((out2 / "skipped_frames.csv").open()))
    assert any(r["seq"] == "scene-0061" and r["frame"] == "2" and "truncated" in r["reason"] for r in left)
    assert verify(out2).problems == []


def test_cli_dry_run_of_nuscenes_ag(nusc, tmp_path, capsys):
    from datasets_tools.cli import main

    res = read_frames("nuscenes", nusc, **MINI)
    _tiles(tmp_path / "tiles", res.frames, 64)
    args = ["build", "--dataset", "nuscenes", "--root", str(nusc), "--out", str(tmp_path / "ag"), "--source", "local",
            "--tiles", str(tmp_path / "tiles"), "--maptypes", "satellite", "--size", "64", "--quiet",
            "--reader-opt", "version=v1.0-mini", "--reader-opt", "camera=panorama", "--reader-opt",
            "panorama_height=24", "--reader-opt", "lidar_sweeps=10", "--split", "train-val", "--dry-run"]
    assert main(args) == 0
    text = capsys.readouterr().out
    assert "frames: 4 in 2 sequences (3 train, 1 test)" in text
    assert "ground files (image, ground/panorama): 4, 0 already in --out, 4 to make" in text
    assert "ground files (lidar, ground/lidar_top_sweeps10): 4" in text
    assert not (tmp_path / "ag").exists()
    assert main([*args[:-3], "--split", "nope", "--dry-run"]) == 2
    assert "--split nope: the nuscenes reader offers ratio, official, train-val" in capsys.readouterr().err


def test_zones_far_apart_load_neighbouring_zones_do_not():
    from agplace.data.manifest import DatasetError, zone_offsets

    offsets = zone_offsets(["48N", "19T", "48N"], [1.29, 42.35, 1.30], [103.78, -71.05, 103.79], "m.csv")
    assert offsets == {"19T": 0.0, "48N": 1.0e8}
    with pytest.raises(DatasetError, match="m.csv: frames in UTM zones 31U and 32U come within 1 km"):
        zone_offsets(["31U", "32U"], [48.9, 48.9], [5.995, 6.005], "m.csv")
