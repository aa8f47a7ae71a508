"""The official nuScenes devkit (``nuscenes-devkit``) as the judge of the nuScenes reader.

The fixture of :func:`helpers.fixtures_raw.write_nuscenes` must load in the devkit's ``NuScenes(version, dataroot)``;
then the reader's frames must be the devkit's rows (sample, LIDAR_TOP keyframe, its ego pose, the camera
keyframe), its lat/lon the devkit's ``scripts/export_poses.py`` conversion, its yaw the ego pose's
(pyquaternion), its scene splits ``utils/splits.py``'s ``create_splits_scenes()`` and its accumulated LiDAR
sweeps ``LidarPointCloud.from_file_multisweep``'s. Skipped where the devkit is not installed (it is not a
dependency of the project).
"""

from __future__ import annotations

import itertools
import json
import math
import os
import shutil

import numpy as np
import pytest

pytest.importorskip("nuscenes")

from helpers.fixtures_raw import NUSC_CAMERAS, NUSC_CHANNELS, NUSC_MAP_MASK_SIZE, NUSC_TABLES, write_nuscenes
from nuscenes import NuScenes
from nuscenes.utils.data_classes import LidarPointCloud
from nuscenes.utils.splits import create_splits_scenes
from pyquaternion import Quaternion

from datasets_tools.readers import nuscenes as reader
from datasets_tools.readers import read_frames

try:  # nuscenes-devkit >= 1.0.9 (2020): the lat/lon export of the ego poses
    from nuscenes.scripts import export_poses
except ImportError:  # an older devkit: its documented formula instead (see _devkit_latlon)
    export_poses = None
try:  # the devkit's heading of a box / pose: the rotated x axis projected on the xy plane
    from nuscenes.eval.common.utils import quaternion_yaw
except ImportError:  # not in this devkit: its documented formula, arctan2 of that projection
    def quaternion_yaw(q: Quaternion) -> float:
        v = q.rotation_matrix @ np.array([1.0, 0.0, 0.0])
        return float(np.arctan2(v[1], v[0]))

# the maps' south-west corners: export_poses.py's (where it is missing, the reader's copy of them)
REFERENCES = export_poses.REFERENCE_COORDINATES if export_poses is not None else reader.REFERENCE_COORDINATES
VERSION = "v1.0-mini"
MINI = {"version": VERSION}
BOSTON_TURN = math.radians(1.5)  # the official AGPlace code's turn of Boston (reader module docstring)


@pytest.fixture(scope="module")
def raw(tmp_path_factory):
    root = tmp_path_factory.mktemp("nuscenes")
    return root, write_nuscenes(root, VERSION)


@pytest.fixture(scope="module")
def nusc(raw):
    return NuScenes(version=VERSION, dataroot=str(raw[0]), verbose=False)


def _relocated(root, tmp_path, locations: dict[str, str]):
    """A copy of the fixture whose logs (by token) are moved to other locations."""
    dst = tmp_path / "nuscenes"
    shutil.copytree(root, dst)
    path = dst / VERSION / "log.json"
    rows = json.loads(path.read_text())
    for r in rows:
        r["location"] = locations.get(r["token"], r["location"])
    path.write_text(json.dumps(rows))
    return dst


def _devkit_rows(nusc: NuScenes):
    """{(scene name, index): (scene, location, sample)}: every sample in time order, as the devkit walks them."""
    rows = {}
    for scene in nusc.scene:
        location = nusc.get("log", scene["log_token"])["location"]
        token, k = scene["first_sample_token"], 0
        while token:
            sample = nusc.get("sample", token)
            rows[(scene["name"], k)] = (scene, location, sample)
            token, k = sample["next"], k + 1
        assert k == scene["nbr_samples"]
    return rows


def _devkit_latlon(location: str, poses: list[dict]) -> dict[str, tuple[float, float]]:
    """{ego_pose token: (lat, lon)} by export_poses.derive_latlon; with no export_poses in the installed devkit,
    by the formula it documents (movable-type.co.uk destination point: ``hypot(x, y)`` metres along bearing
    ``atan(x / y)`` from the map's south-west corner, on a sphere of radius 6378137 m)."""
    if export_poses is not None:
        coords = export_poses.derive_latlon(location, poses)
        return {p["token"]: (c["latitude"], c["longitude"]) for p, c in zip(poses, coords)}
    out = {}
    lat0, lon0 = (math.radians(v) for v in REFERENCES[location])
    for p in poses:
        x, y = p["translation"][:2]
        bearing, d = math.atan(x / y), math.hypot(x, y) / 6378137.0
        lat = math.asin(math.sin(lat0) * math.cos(d) + math.cos(lat0) * math.sin(d) * math.cos(bearing))
        lon = lon0 + math.atan2(math.sin(bearing) * math.sin(d) * math.cos(lat0),
                                math.cos(d) - math.sin(lat0) * math.sin(lat))
        out[p["token"]] = (math.degrees(lat), math.degrees(lon))
    return out


def _wrap(a: float) -> float:
    return (a + math.pi) % (2 * math.pi) - math.pi


# ----------------------------------------------------------------------------------------------- loading
def test_the_fixture_loads_in_the_devkit(raw, nusc):
    root, truth = raw
    assert nusc.table_names == list(NUSC_TABLES)
    for name in NUSC_TABLES:  # every table loaded, none empty, each record reachable by its token
        rows = getattr(nusc, name)
        assert rows and len(rows) == len(json.loads((root / VERSION / f"{name}.json").read_text())), name
        assert all(nusc.get(name, r["token"]) is r for r in rows), name
    assert nusc.field2token("scene", "name", "scene-0061") == ["scene-token-0"]
    assert nusc.field2token("log", "location", "singapore-queenstown") == ["log-1"]
    assert nusc.field2token("visibility", "level", "v80-100") == ["4"]
    # one map per location: its mask is the PNG written under the root, reached from each log
    for log in nusc.log:
        m = nusc.get("map", log["map_token"])
        assert m["filename"] == truth["maps"][log["location"]] and log["token"] in m["log_tokens"]
        mask = m["mask"].mask()
        assert mask.shape == NUSC_MAP_MASK_SIZE[::-1] and set(np.unique(mask)) == {0, 255}
    # the devkit's reverse index: each sample's seven keyframes and its one annotation
    rows = _devkit_rows(nusc)
    assert len(rows) == len(nusc.sample) == 6
    for scene, _, sample in rows.values():
        assert set(sample["data"]) == set(NUSC_CHANNELS) and sample["scene_token"] == scene["token"]
        assert len(sample["anns"]) == 1
        ann = nusc.get("sample_annotation", sample["anns"][0])
        assert ann["category_name"] in ("vehicle.car", "human.pedestrian.adult")
        assert nusc.get("attribute", ann["attribute_tokens"][0])["name"] in ("vehicle.parked", "pedestrian.moving")
        # the box in the LIDAR_TOP frame: 10 m ahead of the ego, 0.9 m up; the sensor 1 m ahead, 2 m up, its x
        # axis along the car's y (helpers.fixtures_raw.NUSC_LIDAR_CALIB)
        path, boxes, intrinsic = nusc.get_sample_data(sample["data"]["LIDAR_TOP"])
        assert os.path.isfile(path) and len(boxes) == 1 and intrinsic is None
        assert boxes[0].center == pytest.approx([0.0, -9.0, -1.1], abs=1e-9) and boxes[0].name == ann["category_name"]
    # an instance's annotations: first_annotation_token, then next, one per sample of its scene in time order
    for inst in nusc.instance:
        chain, token = [], inst["first_annotation_token"]
        while token:
            chain.append(nusc.get("sample_annotation", token))
            token = chain[-1]["next"]
        assert len(chain) == inst["nbr_annotations"] and chain[-1]["token"] == inst["last_annotation_token"]
        assert all(b["prev"] == a["token"] for a, b in itertools.pairwise(chain))
        scene = nusc.get("sample", chain[0]["sample_token"])["scene_token"]
        assert [a["sample_token"] for a in chain] == [s["token"] for sc, _, s in rows.values()
                                                        if sc["token"] == scene]
    # a sweep (not a keyframe): the devkit interpolates the annotations of the samples around it
    sweep = nusc.get("sample_data", "sd-0-0-sweep")
    assert not sweep["is_key_frame"] and len(nusc.get_boxes(sweep["token"])) == 1


# ----------------------------------------------------------------------------------------------- frames
def test_the_readers_frames_are_the_devkits_rows(raw, nusc):
    """Every devkit sample is a frame of the reader (same index, timestamp, LIDAR_TOP keyframe file, ego pose
    altitude, camera keyframe file), or skipped for a reason the devkit confirms."""
    root, _ = raw
    rows = _devkit_rows(nusc)
    for camera in NUSC_CAMERAS:
        res = read_frames("nuscenes", root, **MINI, camera=camera)
        got = {(f.seq, f.frame): f for f in res.frames}
        why = {(s.seq, s.frame): s.reason for s in res.skipped}
        assert set(got) | set(why) == set(rows) and not set(got) & set(why)
        for key, (_, location, sample) in rows.items():
            lidar_sd = nusc.get("sample_data", sample["data"]["LIDAR_TOP"])
            cam_sd = nusc.get("sample_data", sample["data"][camera])
            assert lidar_sd["is_key_frame"] and cam_sd["is_key_frame"]
            missing = [sd["filename"] for sd in (cam_sd, lidar_sd)
                       if not os.path.isfile(nusc.get_sample_data_path(sd["token"]))]
            known = location in REFERENCES
            if not known or missing:  # the devkit has no position for it, or its file is not there
                assert key in why, key
                assert (location in why[key]) if not known else (missing[0].split("/")[1] in why[key])
                continue
            f = got[key]
            pose = nusc.get("ego_pose", lidar_sd["ego_pose_token"])
            assert f.timestamp == sample["timestamp"] / 1e6
            assert f.lidar == lidar_sd["filename"] and f.image == cam_sd["filename"]
            assert f.alt == pose["translation"][2]
    # keyframe_files: every channel's keyframe of every sample, as sample['data'] gives it
    files = reader.keyframe_files(root, VERSION)
    assert files == {key: {ch: nusc.get("sample_data", tok)["filename"] for ch, tok in sample["data"].items()}
                     for key, (_, _, sample) in rows.items()}


def test_lidar_mounting_is_the_devkits_calibrated_sensor(raw, nusc):
    """Each scene's ``lidar_to_vehicle`` is the devkit's ``transform_matrix`` of its LIDAR_TOP keyframes'
    calibrated_sensor, and the loader's turn of a keyframe scan into the vehicle's axes is the devkit's
    ``LidarPointCloud.rotate`` by that calibration (the fixture's LiDAR is a quarter turn from the ego frame,
    as on nuScenes' car)."""
    from nuscenes.utils.geometry_utils import transform_matrix

    from agplace.common.vehicle_frame import rotation_or_none
    from agplace.data.transforms import PointTransform

    root, _ = raw
    res = read_frames("nuscenes", root, **MINI)
    assert set(res.lidar_to_vehicle) == {f.seq for f in res.frames}
    for f in res.frames:
        sample = nusc.get("sample", next(s["token"] for s in nusc.sample if s["timestamp"] / 1e6 == f.timestamp))
        lidar_sd = nusc.get("sample_data", sample["data"]["LIDAR_TOP"])
        cs = nusc.get("calibrated_sensor", lidar_sd["calibrated_sensor_token"])
        devkit = transform_matrix(cs["translation"], Quaternion(cs["rotation"]))
        np.testing.assert_allclose(res.lidar_to_vehicle[f.seq], devkit, rtol=0, atol=1e-12)
    assert not np.allclose(np.asarray(res.lidar_to_vehicle[f.seq])[:3, :3], np.eye(3))  # a real turn
    cloud = LidarPointCloud.from_file(nusc.get_sample_data_path(lidar_sd["token"]))
    raw_points = cloud.points.T.copy()  # [N, 4]: x, y, z, intensity
    cloud.rotate(Quaternion(cs["rotation"]).rotation_matrix)
    ours = PointTransform(max_range=1e9)(raw_points, to_vehicle=rotation_or_none(res.lidar_to_vehicle[f.seq]))
    np.testing.assert_allclose(ours.numpy(), cloud.points.T, rtol=0, atol=1e-5)


# ----------------------------------------------------------------------------------------------- positions
@pytest.mark.parametrize("boston", [False, True], ids=["singapore", "scene-0103-in-boston"])
def test_latlon_is_export_poses_and_yaw_the_ego_poses(raw, tmp_path, boston):
    """positions=devkit: lat/lon = export_poses.derive_latlon of the LIDAR_TOP keyframe's ego pose (within
    1e-9 deg), yaw = pyquaternion's yaw of that pose; positions=official: the same yaw, Boston's 1.5 deg
    clockwise (its lat/lon are the official code's UTM construction, which the devkit does not have)."""
    root = _relocated(raw[0], tmp_path, {"log-1": "boston-seaport"}) if boston else raw[0]
    nusc = NuScenes(version=VERSION, dataroot=str(root), verbose=False)
    if export_poses is not None:
        assert {k: tuple(v) for k, v in export_poses.REFERENCE_COORDINATES.items()} == reader.REFERENCE_COORDINATES
        assert export_poses.EARTH_RADIUS_METERS == reader.EARTH_RADIUS_METERS
    frames = {(f.seq, f.frame): f for f in read_frames("nuscenes", root, **MINI).frames}
    official = {(f.seq, f.frame): f for f in read_frames("nuscenes", root, **MINI, positions="official").frames}
    assert set(official) == set(frames) and len(frames) == 4
    latlon = {}
    for scene in nusc.scene:
        location = nusc.get("log", scene["log_token"])["location"]
        if location not in REFERENCES:  # the devkit refuses it; the reader skips it
            if export_poses is not None:
                with pytest.raises(AssertionError, match="no available reference"):
                    export_poses.derive_latlon(location, [nusc.ego_pose[0]])
            assert not any(seq == scene["name"] for seq, _ in frames)
            continue
        # export_poses.get_poses: every LIDAR_TOP pose of the scene (keyframes and sweeps), by sample_data token
        poses = (export_poses.get_poses(nusc, scene["token"]) if export_poses is not None else
                 [nusc.get("ego_pose", sd["ego_pose_token"]) for sd in nusc.sample_data
                  if sd["channel"] == "LIDAR_TOP" and nusc.get("sample", sd["sample_token"])["scene_token"]
                  == scene["token"]])
        assert len(poses) == 2 * scene["nbr_samples"] - 1  # a sweep between keyframes
        latlon.update(_devkit_latlon(location, poses))
    rows = _devkit_rows(nusc)
    for key, f in frames.items():
        _, location, sample = rows[key]
        pose = nusc.get("ego_pose", nusc.get("sample_data", sample["data"]["LIDAR_TOP"])["ego_pose_token"])
        lat, lon = latlon[pose["token"]]
        assert abs(f.lat - lat) <= 1e-9 and abs(f.lon - lon) <= 1e-9, key  # (here: to the last bit)
        yaw = Quaternion(pose["rotation"]).yaw_pitch_roll[0]  # the fixture's poses turn about z alone
        assert _wrap(f.yaw - yaw) == pytest.approx(0.0, abs=1e-12), key
        assert _wrap(f.yaw - quaternion_yaw(Quaternion(pose["rotation"]))) == pytest.approx(0.0, abs=1e-12), key
        turn = BOSTON_TURN if location == "boston-seaport" else 0.0
        assert _wrap(official[key].yaw - (yaw - turn)) == pytest.approx(0.0, abs=1e-12), key
    assert {f.utm_zone for f in frames.values()} == ({"48N", "19T"} if boston else {"48N"})


def test_yaw_of_tilted_quaternions_is_the_devkits_quaternion_yaw():
    """For any rotation with |pitch| < 90 deg (an ego pose: tilted by the road, never upside down) the reader's
    yaw is the devkit's quaternion_yaw (eval/common/utils.py: heading of the rotated x axis). pyquaternion's
    yaw_pitch_roll[0] is that only for a rotation about z alone (the fixture's poses): its angles are those of
    the inverse rotation (extrinsic z-y-x; pyquaternion issue #72), ~pitch x roll radians off otherwise."""
    rng = np.random.default_rng(0)
    for _ in range(200):
        yaw, pitch, roll = rng.uniform(-math.pi, math.pi), rng.uniform(-1.4, 1.4), rng.uniform(-math.pi, math.pi)
        q = (Quaternion(axis=[0, 0, 1], angle=yaw) * Quaternion(axis=[0, 1, 0], angle=pitch)
             * Quaternion(axis=[1, 0, 0], angle=roll))  # intrinsic z-y'-x''
        got = reader.yaw_of_quaternion(list(q.elements))
        assert _wrap(got - yaw) == pytest.approx(0.0, abs=1e-9)
        assert _wrap(got - quaternion_yaw(q)) == pytest.approx(0.0, abs=1e-12)
        assert _wrap(got + q.inverse.yaw_pitch_roll[0]) == pytest.approx(0.0, abs=1e-9)
        assert _wrap(got - Quaternion(axis=[0, 0, 1], angle=yaw).yaw_pitch_roll[0]) == pytest.approx(0.0, abs=1e-9)
    # a road's tilt, 1 deg of pitch and 1 deg of roll: pyquaternion's yaw is 0.016 deg off the heading
    q = (Quaternion(axis=[0, 0, 1], angle=0.3) * Quaternion(axis=[0, 1, 0], angle=math.radians(1))
         * Quaternion(axis=[1, 0, 0], angle=math.radians(1)))
    assert reader.yaw_of_quaternion(list(q.elements)) == pytest.approx(0.3, abs=1e-12)
    assert 0.015 < math.degrees(0.3 - q.yaw_pitch_roll[0]) < 0.017


# ----------------------------------------------------------------------------------------------- splits
def _expected(splits: dict, versions: dict[str, list[str]]) -> tuple[dict, dict]:
    """(official, train-val) as the reader's docstring defines them from create_splits_scenes()."""
    official, train_val = {}, {}
    for version, names in versions.items():
        tr, va = (("mini_train", "mini_val") if version == "v1.0-mini" else ("train", "val"))
        for name in names:
            if name in splits[tr] or name in splits[va]:
                train_val[name] = "train" if name in splits[tr] else "test"
            if name in splits["train"] + splits["val"] + splits["test"]:
                official[name] = "test" if name in splits["test"] else "train"
    return official, train_val


def test_splits_are_create_splits_scenes(raw, nusc, tmp_path):
    splits = create_splits_scenes()
    assert (len(splits["train"]), len(splits["val"]), len(splits["test"])) == (700, 150, 150)
    names = [s["name"] for s in nusc.scene]
    res = read_frames("nuscenes", raw[0], **MINI)
    official, train_val = _expected(splits, {VERSION: names})
    assert res.splits["official"].of == official and res.splits["train-val"].of == train_val
    assert train_val == {"scene-0061": "train", "scene-0103": "test"}  # devkit mini_train / mini_val
    # v1.0-trainval + v1.0-test: the fixture's scenes renamed to devkit train / val / test scenes
    root = tmp_path / "nuscenes"
    shutil.copytree(raw[0], root)
    renames = {"v1.0-trainval": [splits["train"][5], splits["val"][3], splits["val"][7]],
               "v1.0-test": [splits["test"][0], splits["test"][9], splits["test"][-1]]}
    for version, new in renames.items():
        shutil.copytree(root / VERSION, root / version)
        path = root / version / "scene.json"
        rows = json.loads(path.read_text())
        for r, name in zip(rows, new):
            r["name"] = name
        path.write_text(json.dumps(rows))
        assert [s["name"] for s in NuScenes(version=version, dataroot=str(root), verbose=False).scene] == new
    both = read_frames("nuscenes", root, version="v1.0-trainval,v1.0-test")
    official, train_val = _expected(splits, renames)
    assert both.splits["official"].of == official and both.splits["train-val"].of == train_val
    assert set(official.values()) == {"train", "test"} and set(train_val.values()) == {"train", "test"}
    # every one of the devkit's 1000 scene names (the reader's split maker, on names alone)
    everything = {"v1.0-trainval": splits["train"] + splits["val"], "v1.0-test": splits["test"]}
    made = reader._splits(everything)
    official, train_val = _expected(splits, everything)
    assert made["official"].of == official and made["train-val"].of == train_val
    assert sorted(n for n, v in train_val.items() if v == "test") == sorted(splits["val"])
    mini = reader._splits({VERSION: splits["mini_train"] + splits["mini_val"]})
    assert mini["train-val"].of == _expected(splits, {VERSION: splits["mini_train"] + splits["mini_val"]})[1]


# ----------------------------------------------------------------------------------------------- sweeps
@pytest.mark.parametrize("nsweeps,min_distance", [(2, 1.0), (3, 1.0), (10, 1.0), (3, 0.0)])
def test_lidar_sweeps_are_from_file_multisweep(raw, nusc, nsweeps, min_distance):
    """lidar_sweeps=N: the build's cloud (x, y, z, intensity, time lag) is the devkit's
    LidarPointCloud.from_file_multisweep(sample, LIDAR_TOP, LIDAR_TOP, N, min_distance) points and times."""
    root, _ = raw
    res = read_frames("nuscenes", root, **MINI, lidar_sweeps=nsweeps, lidar_min_distance=min_distance)
    recipes = res.derived["lidar"].recipes
    rows = _devkit_rows(nusc)
    assert set(recipes) == {(f.seq, f.frame) for f in res.frames}
    for key, recipe in recipes.items():
        cloud = np.frombuffer(reader.make_sweeps(root, recipe), np.float32).reshape(-1, 5)
        pc, times = LidarPointCloud.from_file_multisweep(nusc, rows[key][2], "LIDAR_TOP", "LIDAR_TOP",
                                                         nsweeps=nsweeps, min_distance=min_distance)
        assert cloud.shape == (pc.nbr_points(), 5), key
        assert np.allclose(cloud[:, :4], pc.points.T, atol=1e-4), key
        assert np.allclose(cloud[:, 4], times[0], atol=1e-6), key
