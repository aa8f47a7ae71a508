"""One definition of the LiDAR scan layouts (agplace.common.lidar): the loader, ``datasets_tools verify``
and the KITTI-360 reader accept and refuse the same files."""

import numpy as np
import pytest

from agplace.common.lidar import KITTI_BIN_VALUES, values_per_point
from agplace.data.io import SampleError, load_points
from datasets_tools.kitti360_format import read_velodyne
from datasets_tools.verify import VerifyReport, _check_lidar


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
