"""voxelize against a plain-Python reference: the batched, one-sort merge (issue 13) must give exactly the
voxels and mean features of "group points by voxel, sort each voxel's points by their feature values,
sum in float64, divide" on awkward clouds; lexsort against Python's sorted()."""

from __future__ import annotations

import math
import random
import sys

import pytest
import torch

from agplace.sparse import voxelize
from agplace.sparse.lexsort import float32_order_code, lexsort
from agplace.sparse.voxelize import POSITION_SCALE

pytestmark = pytest.mark.usefixtures("one_thread")

MODES = [
    ("ones",),
    ("ones", "position"),
    ("reflectance",),
    ("offset",),
    ("ones", "reflectance", "offset", "position"),
    ("position", "ones", "offset"),
    ("position", "position"),
    ("position", "reflectance"),
]


def reference_voxelize(clouds: list[torch.Tensor], voxel_size: float, features: tuple[str, ...]):
    """(coords int64 [M, 4], feats float32 [M, F]) the slow, obvious way, in Python floats (IEEE
    float64, like the library's arithmetic)."""
    groups: dict[tuple[int, int, int, int], list[tuple[float, ...]]] = {}
    for b, cloud in enumerate(clouds):
        for row in cloud.to(torch.float64).tolist():
            if not all(math.isfinite(v) for v in row[: 4 if "reflectance" in features else 3]):
                continue
            scaled = [v / voxel_size for v in row[:3]]
            vox = [math.floor(s) for s in scaled]
            values: list[float] = []
            for name in features:
                if name == "ones":
                    values.append(1.0)
                elif name == "reflectance":
                    values.append(row[3])
                elif name == "offset":
                    values.extend(s - v - 0.5 for s, v in zip(scaled, vox))
                else:
                    values.extend(v / POSITION_SCALE for v in row[:3])
            groups.setdefault((b, *vox), []).append(tuple(values))
    keys = sorted(groups)
    width = sum(3 if f in ("offset", "position") else 1 for f in features)
    feats = []
    for key in keys:
        points = sorted(groups[key])  # the fixed summation order: ascending feature values
        sums = [0.0] * width
        for point in points:
            for c, v in enumerate(point):
                sums[c] += v
        feats.append([s / len(points) for s in sums])
    coords = torch.tensor(keys, dtype=torch.long).reshape(-1, 4)
    return coords, torch.tensor(feats, dtype=torch.float64).reshape(-1, width).to(torch.float32)


def awkward_batch(gen: torch.Generator, voxel_size: float) -> list[torch.Tensor]:
    """Clouds that exercise the corner cases: an empty one, NaN / inf rows, points exactly on voxel
    boundaries (and -0.0), negative coordinates, duplicates, ties in single columns, and sums whose
    value depends on the order of their terms."""
    smooth = torch.randn(300, 4, generator=gen) * 4 - 3  # mostly negative coordinates
    smooth[:, 3] = torch.rand(300, generator=gen)
    grid = torch.randint(-6, 6, (300, 4), generator=gen).float() * (voxel_size / 2)  # on boundaries
    grid[:40, 0] = -0.0
    grid[:, 3] = torch.randint(0, 3, (300,), generator=gen).float() / 2
    ties = torch.randn(200, 4, generator=gen)
    ties[:, 0] = torch.randint(-2, 2, (200,), generator=gen).float()  # same x, different y, z
    ties[100:150] = ties[50:100]  # exact duplicates
    holes = torch.randn(100, 4, generator=gen) * 4
    holes[::9, 1] = float("nan")
    holes[::13, 0] = float("inf")
    # Reflectances that cancel (1e20 + -1e20 + 1 depends on the order): a wrong summation order shows.
    cancel = torch.randint(-2, 2, (400, 4), generator=gen).float() * voxel_size  # ~6 points a voxel
    cancel[:200, :3] += torch.randint(0, 3, (200, 3), generator=gen).float() * (voxel_size / 3)  # ties
    cancel[200:, :3] += torch.rand(200, 3, generator=gen) * (voxel_size * 0.9)  # x decides the order
    extremes = torch.tensor([1e20, -1e20, 1.0, -3.0, 7.5])
    cancel[:, 3] = extremes[torch.randint(0, 5, (400,), generator=gen)]
    return [smooth, torch.zeros(0, 4), grid, ties, holes, cancel]


@pytest.mark.parametrize("merge", ["table", "sort"])
@pytest.mark.parametrize("voxel_size", [0.5, 0.3])
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_voxelize_matches_the_python_reference(voxel_size, dtype, merge, monkeypatch):
    module = sys.modules["agplace.sparse.voxelize"]  # the package exports the function under its name
    if merge == "table":  # distinct voxels through the occupancy table, however sparse the batch
        monkeypatch.setattr(module, "_TABLE_PER_POINT", 10**9)
    else:  # through torch.unique
        monkeypatch.setattr(module, "_TABLE_LIMIT", 0)
    gen = torch.Generator().manual_seed(0)
    clouds = [c.to(dtype) for c in awkward_batch(gen, voxel_size)]
    for features in MODES:
        x = voxelize(clouds, voxel_size, features)
        coords, feats = reference_voxelize(clouds, voxel_size, features)
        assert x.batch_size == len(clouds)
        assert x.coords.dtype == torch.long and x.feats.dtype == torch.float32
        assert torch.equal(x.coords, coords), features
        assert torch.equal(x.feats.view(torch.int32), feats.view(torch.int32)), features  # bit for bit
        found, ok = x.manager.index(x.coord_key).find(coords)
        assert bool(ok.all()) and torch.equal(found, torch.arange(len(coords)))


def test_voxelize_matches_the_reference_far_apart_and_fine():
    """Scans 3,000 km apart at 1 cm: the key space is too wide for the occupancy table and the float64
    key arithmetic, so the torch.unique and int64 paths run."""
    gen = torch.Generator().manual_seed(1)
    clouds = [torch.randn(400, 3, generator=gen).double() * 0.05 + 3.0e6 * i for i in range(3)]
    clouds.append(torch.randn(300, 3, generator=gen) * 100)
    for features in [("ones",), ("ones", "position"), ("offset",)]:
        x = voxelize(clouds, 0.01, features)
        coords, feats = reference_voxelize(clouds, 0.01, features)
        assert torch.equal(x.coords, coords) and torch.equal(x.feats, feats), features


def test_voxelize_one_point_per_voxel():
    """Clouds already averaged on the voxel grid (what the synthtown loaders hand over) take the path
    without sorting; a -0.0 feature still averages to +0.0, as (0 + v) / 1 does."""
    gen = torch.Generator().manual_seed(2)
    clouds = []
    for _ in range(3):
        cells = torch.unique(torch.randint(-20, 20, (1000, 3), generator=gen), dim=0)
        xyz = cells + 0.01 + 0.98 * torch.rand(cells.shape, generator=gen)
        pts = torch.cat([xyz, torch.rand(len(cells), 1, generator=gen)], 1)
        pts[cells[:, 0] == 0, 0] = -0.0  # on the boundary of voxel x = 0
        clouds.append(pts.float())
    for features in [("ones", "position"), ("position", "offset", "reflectance")]:
        x = voxelize(clouds, 1.0, features)
        coords, feats = reference_voxelize(clouds, 1.0, features)
        assert len(x) == sum(len(c) for c in clouds)
        assert torch.equal(x.coords, coords)
        assert torch.equal(x.feats.view(torch.int32), feats.view(torch.int32)), features


def test_voxelize_all_empty_batch():
    x = voxelize([torch.zeros(0, 4), torch.full((3, 4), float("nan"))], 0.5, ("ones", "position"))
    assert x.batch_size == 2 and x.coords.shape == (0, 4) and x.feats.shape == (0, 4)
    assert x.feats.dtype == torch.float32


def test_lexsort_orders_like_python_sorted():
    rng = random.Random(0)
    n = 3000
    for key_bound in (7, 3_000_000, 2**40):  # float64 code, int64 code, separate sorts
        key = torch.tensor([rng.randrange(min(key_bound, 50)) * (key_bound // 50 or 1) for _ in range(n)])
        key = key.clamp(max=key_bound - 1)
        a = torch.tensor([rng.choice([-1.5, -0.0, 0.0, 2.25, rng.uniform(-3, 3)]) for _ in range(n)])
        b = torch.tensor([rng.choice([0.5, rng.uniform(-1, 1)]) for _ in range(n)], dtype=torch.float64)
        c = torch.tensor([float(rng.randrange(3)) for _ in range(n)])
        order = lexsort(key, key_bound, [a, b, c])
        rows = list(zip(key.tolist(), a.tolist(), b.tolist(), c.tolist()))
        assert [rows[i] for i in order.tolist()] == sorted(rows)  # -0.0 == 0.0 in both
        assert sorted(order.tolist()) == list(range(n))


def test_float32_order_code_orders_like_the_floats():
    x = torch.tensor([3.0, -0.0, 0.0, -1e-40, 1e-40, -2.5, float("-inf"), 1e38, -1e38, float("inf")])
    code = float32_order_code(x)
    assert code.dtype == torch.int32
    assert code[1] == code[2]  # -0.0 == +0.0
    for i in range(len(x)):
        for j in range(len(x)):
            assert (x[i] < x[j]) == (code[i] < code[j])
    with pytest.raises(ValueError, match="float32"):
        float32_order_code(x.double())
