"""LateFusionModel (MinkLoc++-style late fusion) and the runtime benchmark's smoke run."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from agplace.models import ImageBackbone, VoxelBackbone, drop_image, drop_lidar
from agplace.models.late_fusion import LateFusionModel, build_late_fusion_model
from agplace.sparse import SparseTensor, voxelize

ROOT = Path(__file__).resolve().parents[1]
PLANES = (8, 16, 32)


def cloud(seed: int, n: int = 600) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return torch.cat([torch.rand(n, 3, generator=g) * 12.0, torch.rand(n, 1, generator=g)], dim=1)


def images(b: int, seed: int = 0) -> torch.Tensor:
    return torch.randn(b, 3, 64, 96, generator=torch.Generator().manual_seed(seed))


def small_model(**kwargs) -> LateFusionModel:
    torch.manual_seed(0)
    voxel = VoxelBackbone(planes=PLANES, top_down=True)
    return LateFusionModel(ImageBackbone(None), voxel, **kwargs)


def test_descriptor_shape_and_unit_norm():
    model = small_model()
    assert model.out_channels == 256
    out = model(images(3), voxelize([cloud(i) for i in range(3)], 0.5))
    assert out.emb_2d is None and out.emb_3d is None and out.emb_fuse is None  # the descriptor only
    out = out.descriptor
    assert out.shape == (3, 256)
    torch.testing.assert_close(out.norm(dim=1), torch.ones(3))
    assert small_model(image_dim=64, cloud_dim=32, normalize=False)(
        images(2), voxelize([cloud(0), cloud(1)], 0.5)
    ).descriptor.shape == (2, 96)


def test_every_parameter_gets_a_gradient():
    model = small_model()
    out = model(images(2), voxelize([cloud(0), cloud(1)], 0.5)).descriptor
    target = torch.randn(2, 256, generator=torch.Generator().manual_seed(1))
    (out * target).sum().backward()
    names = [n for n, _ in model.named_parameters()]
    assert any(n.startswith("voxel_backbone.up.") for n in names)  # the top-down path is there
    missing = [n for n, p in model.named_parameters() if p.grad is None]
    assert not missing, f"no gradient for {missing}"
    zero = [n for n, p in model.named_parameters() if not (torch.isfinite(p.grad).all() and p.grad.abs().sum() > 0)]
    assert not zero, f"zero or non-finite gradient for {zero}"


def test_descriptor_is_the_normalised_concatenation():
    model = small_model().eval()
    imgs, vox = images(2), voxelize([cloud(0), cloud(1)], 0.5)
    with torch.no_grad():
        e_img, e_cloud = model.embeddings(imgs, vox)
        out = model(imgs, vox).descriptor
    assert e_img.shape == (2, 128) and e_cloud.shape == (2, 128)
    torch.testing.assert_close(out, torch.nn.functional.normalize(torch.cat([e_img, e_cloud], 1), dim=1))


def test_dropped_camera_and_empty_clouds_are_accepted():
    model = small_model().eval()
    imgs, vox = images(3), voxelize([cloud(0), torch.zeros(0, 4), cloud(2)], 0.5)
    with torch.no_grad():
        for out in (
            model(drop_image(imgs), vox).descriptor,
            model(imgs, drop_lidar(vox)).descriptor,
            model(imgs, SparseTensor(torch.zeros(0, 4, dtype=torch.long), torch.zeros(0, 1), batch_size=3)).descriptor,
        ):
            assert out.shape == (3, 256) and torch.isfinite(out).all()
            torch.testing.assert_close(out.norm(dim=1), torch.ones(3))
        # an item without voxels does not disturb its neighbours
        alone = model(imgs[[0, 2]], voxelize([cloud(0), cloud(2)], 0.5)).descriptor
        torch.testing.assert_close(model(imgs, vox).descriptor[[0, 2]], alone, atol=1e-5, rtol=1e-5)


def test_wrong_batch_size_is_a_clear_error():
    with pytest.raises(ValueError, match="voxels.batch_size"):
        small_model()(images(3), voxelize([cloud(0), cloud(1)], 0.5))


def test_paper_size_widths():
    model = build_late_fusion_model()
    assert model.voxel_backbone.level_channels == (64, 128, 256) and model.voxel_backbone.top_down
    assert model.image_backbone.out_channels == 256 and model.out_channels == 256


@pytest.mark.slow
def test_runtime_benchmark_quick(synthtown_tiny: Path, tmp_path: Path):
    out = tmp_path / "runtime.json"
    proc = subprocess.run(
        [sys.executable, str(ROOT / "benchmarks" / "runtime.py"), "--quick", "--device", "cpu",
         "--town", str(synthtown_tiny), "--out", str(out)],
        capture_output=True, text=True, timeout=900, check=False,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    report = json.loads(out.read_text())
    assert {"machine", "settings", "reference", "results", "params"} <= set(report)
    assert report["settings"]["quick"] and report["settings"]["batch"] == 2
    cpu = report["results"]["cpu"]
    assert {"agplace", "late_fusion", "aerial", "ratios_agplace_over_late_fusion"} <= set(cpu)
    for name in ("agplace", "late_fusion", "aerial"):
        assert report["params"][name] == cpu[name]["params"] > 0
        for bs in ("1", "2"):
            r = cpu[name]["batches"][bs]
            assert r["fps"] > 0 and r["ms_per_query"] > 0 and r["peak_memory_mib"] >= 0
    for name in ("agplace", "late_fusion"):
        assert cpu[name]["batches"]["1"]["voxelize_ms"] > 0
    ratios = cpu["ratios_agplace_over_late_fusion"]
    assert {"params", "fps_batch1", "fps_batch2", "peak_memory_batch1", "peak_memory_batch2"} <= set(ratios)
    assert all(v > 0 for v in ratios.values())
    assert "AGPlace / late fusion" in proc.stdout
