"""One definition of the LiDAR scan layouts (agplace.common.lidar): the loader, ``datasets_tools verify``
and the KITTI-360 reader accept and refuse the same files."""

import numpy as np
import pytest

from agplace.common.lidar import (
    KITTI_BIN_VALUES,
    LAYOUTS,
    format_spec,
    legacy_layout,
    parse_format,
    values_per_point,
)
from agplace.data.io import SampleError, load_points
from agplace.data.verify import VerifyReport, _check_lidar
from datasets_tools.kitti360_format import read_velodyne


def _verify_problems(path) -> list[str]:
    report = VerifyReport()
    _check_lidar(path, report)
    return report.problems


@pytest.mark.parametrize(("suffix", "values"), [(".bin", 4), (".pcd.bin", 5)])
def test_loader_and_verify_agree_on_each_layout(tmp_path, suffix, values):
    assert values_per_point(tmp_path / f"scan{suffix}") == values
    # 3 points: a whole number in this layout and, for .pcd.bin, not in the other (60 bytes)
    good = tmp_path / f"good{suffix}"
    np.arange(3 * values, dtype=np.float32).tofile(good)
    assert load_points(good).shape == (3, 4)
    assert _verify_problems(good) == []
    # one value more: no whole number of points in this layout (for .pcd.bin: 4 whole points in the other)
    bad = tmp_path / f"bad{suffix}"
    np.arange(3 * values + 1, dtype=np.float32).tofile(bad)
    with pytest.raises(SampleError, match=f"not a whole number of {4 * values}-byte points") as err:
        load_points(bad)
    assert _verify_problems(bad) == [str(err.value)]
    if values == KITTI_BIN_VALUES:
        assert read_velodyne(good).shape == (3, 4)
        with pytest.raises(ValueError, match=f"not a whole number of {4 * values}-byte points"):
            read_velodyne(bad)


# ------------------------------------------------------------------------------ layouts named by the manifest

CLOUD = np.array([[1.5, -2.0, 0.25, 7.0], [10.0, 3.0, -1.5, 0.5], [-4.0, 8.5, 2.0, 99.0]], np.float32)


def _write(path, layout: str, cloud: np.ndarray) -> None:
    """``cloud`` [N, 4] (x, y, z, intensity) written as the sensor or benchmark stores it."""
    x, y, z, i = cloud.T
    if layout == "kitti_bin_f32x4":
        cloud.astype("<f4").tofile(path)
    elif layout == "nuscenes_pcd_bin_f32x5":
        np.column_stack([cloud, np.arange(len(cloud))]).astype("<f4").tofile(path)  # + ring index
    elif layout == "robotcar_velodyne_f32_4xN":
        np.stack([x, y, z, i]).astype("<f4").tofile(path)  # 4 x N: all x, all y, all z, all intensities
    elif layout == "robotcar_lms_f64x3":
        np.column_stack([x, y, i]).astype("<f8").tofile(path)  # a planar scan: x, y, reflectance
    else:  # robotcar_ldmrs_f64x3, submap_f64x3: x, y, z
        np.column_stack([x, y, z]).astype("<f8").tofile(path)


EXPECTED = {  # what each layout keeps of CLOUD: (x, y, z, intensity), 0 where the file has nothing
    "kitti_bin_f32x4": CLOUD,
    "nuscenes_pcd_bin_f32x5": CLOUD,
    "robotcar_velodyne_f32_4xN": CLOUD,
    "robotcar_lms_f64x3": CLOUD * [1, 1, 0, 1],
    "robotcar_ldmrs_f64x3": CLOUD * [1, 1, 1, 0],
    "submap_f64x3": CLOUD * [1, 1, 1, 0],
}


@pytest.mark.parametrize("layout", list(EXPECTED))
def test_each_layout_has_its_loader(tmp_path, layout):
    path = tmp_path / "scan.bin"  # one suffix for all: the layout comes from the manifest, not the name
    _write(path, layout, CLOUD)
    np.testing.assert_allclose(load_points(path, layout), EXPECTED[layout], rtol=1e-6)
    assert _verify_problems_with(path, layout) == []
    spec = format_spec(layout, 2.5)
    np.testing.assert_allclose(load_points(path, spec), EXPECTED[layout] * [2.5, 2.5, 2.5, 1], rtol=1e-6)
    assert parse_format(spec).scale == 2.5 and parse_format(spec).name == layout
    truncated = tmp_path / "short.bin"
    truncated.write_bytes(path.read_bytes()[:-2])
    lay = LAYOUTS[layout]
    with pytest.raises(SampleError, match=f"not a whole number of {lay.point_bytes}-byte points.*{layout}") as err:
        load_points(truncated, layout)
    assert _verify_problems_with(truncated, layout) == [str(err.value)]


def _verify_problems_with(path, lidar_format) -> list[str]:
    report = VerifyReport()
    _check_lidar(path, report, lidar_format)
    return report.problems


def test_velodyne_binary_is_channel_major(tmp_path):
    """The Radar RobotCar binary is 4 x N: read point after point it would be other numbers entirely."""
    path = tmp_path / "1547131046353776.bin"
    _write(path, "robotcar_velodyne_f32_4xN", CLOUD)
    raw = np.fromfile(path, np.float32)
    np.testing.assert_array_equal(raw[:3], CLOUD[:, 0])  # all x first
    np.testing.assert_array_equal(raw[3:6], CLOUD[:, 1])
    assert not np.allclose(load_points(path), CLOUD)  # the legacy rule (KITTI N x 4) misreads it
    np.testing.assert_array_equal(load_points(path, "robotcar_velodyne_f32_4xN"), CLOUD)


def test_submap_benchmark_file_and_its_scale(tmp_path):
    """A PointNetVLAD-style submap: 4096 float64 x, y, z in [-1, 1]; the scale makes metres of them."""
    rng = np.random.default_rng(0)
    pts = rng.uniform(-1, 1, (4096, 3))
    path = tmp_path / "1400505893134088.bin"
    pts.astype("<f8").tofile(path)
    assert path.stat().st_size == 4096 * 3 * 8
    got = load_points(path, "submap_f64x3:scale=20")
    assert got.shape == (4096, 4) and got.dtype == np.float32
    np.testing.assert_allclose(got[:, :3], 20 * pts, rtol=1e-6)
    assert (got[:, 3] == 0).all()
    np.testing.assert_allclose(load_points(path, "submap_f64x3")[:, :3], pts, rtol=1e-6)


def test_unknown_and_undecodable_formats(tmp_path):
    path = tmp_path / "1547131046353776.png"
    path.write_bytes(b"\x89PNG\r\n\x1a\n")
    with pytest.raises(SampleError, match=r"raw Velodyne scan.*robotcar_velodyne_raw_png.*load_velodyne_raw"):
        load_points(path, "robotcar_velodyne_raw_png")
    assert _verify_problems_with(path, "robotcar_velodyne_raw_png")
    with pytest.raises(SampleError, match=r"unknown LiDAR layout 'velodyne'.*known: kitti_bin_f32x4"):
        load_points(path, "velodyne")
    for bad in ("submap_f64x3:scale=0", "submap_f64x3:scale=x", "submap_f64x3:size=2"):
        with pytest.raises(ValueError, match="lidar_format"):
            parse_format(bad)
    assert legacy_layout("a/b.pcd.bin").name == "nuscenes_pcd_bin_f32x5"
    assert legacy_layout("x.bin").name == "kitti_bin_f32x4"
    assert format_spec("submap_f64x3") == "submap_f64x3"


def _xyzi_reference(layout, values: np.ndarray, scale: float) -> np.ndarray:
    """The loader's column mapping and finite filter as first written (a column loop and .all(axis=1))."""
    out = np.zeros((len(values), 4), values.dtype)
    for j, col in enumerate(("x", "y", "z", "intensity")):
        if col in layout.columns:
            out[:, j] = values[:, layout.columns.index(col)]
    if scale != 1.0:
        out[:, :3] *= scale
    return np.ascontiguousarray(out[np.isfinite(out).all(axis=1)], dtype=np.float32)


@pytest.mark.parametrize("scale", [1.0, 0.5])
@pytest.mark.parametrize("name", ["kitti_bin_f32x4", "nuscenes_pcd_bin_f32x5", "robotcar_velodyne_f32_4xN",
                                  "robotcar_lms_f64x3", "robotcar_ldmrs_f64x3", "submap_f64x3"])
def test_point_columns_and_finite_filter_equal_the_reference(name, scale):
    """The fast path (a KITTI .bin taken as it is, the finite test as one uint32 per point) gives the
    reference's array bit for bit, NaN / inf in any column dropped, on every loadable layout."""
    from agplace.common.lidar import LAYOUTS
    from agplace.data.io import _xyzi

    lay = LAYOUTS[name]
    rng = np.random.default_rng(3)
    raw = rng.normal(0, 20, 4000 * lay.values).astype(lay.dtype)
    bad = rng.choice(len(raw), 60, replace=False)
    raw[bad[:20]], raw[bad[20:40]], raw[bad[40:]] = np.nan, np.inf, -np.inf
    values = raw.reshape(lay.values, -1).T if lay.channel_major else raw.reshape(-1, lay.values)
    ref = _xyzi_reference(lay, values.copy(), scale)
    got = _xyzi("scan", lay, values, scale)
    assert got.dtype == np.float32 and got.flags.c_contiguous and got.shape == ref.shape and len(got) < len(values)
    assert np.array_equal(got.view(np.uint32), ref.view(np.uint32))
    clean = np.abs(rng.normal(0, 20, (100, lay.values))).astype(lay.dtype)  # all finite: nothing dropped
    assert np.array_equal(_xyzi("scan", lay, clean, scale), _xyzi_reference(lay, clean, scale))
