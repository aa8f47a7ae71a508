"""torch-scatter is an optional extra (benchmarks only): agplace never imports it, and its sparse layers,
whose reductions are PyTorch's own, train without it (benchmarks/README.md, sparse_scatter.py)."""

from __future__ import annotations

import re
import subprocess
import sys
import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

WITHOUT_SCATTER = r"""
import importlib, pkgutil, sys
sys.modules["torch_scatter"] = None  # any import of it now raises ImportError
import agplace, datasets_tools
for pkg in (agplace, datasets_tools):
    for m in pkgutil.walk_packages(pkg.__path__, pkg.__name__ + "."):
        if not m.name.endswith("__main__"):
            importlib.import_module(m.name)
import eval, train  # noqa: E401, F401

import torch
import torch.nn.functional as F
from agplace.sparse import SparseConv3d, SparseTensor, gem_pool, global_max_pool

# a 3x3x3 conv 6 -> 8 (the offset loop's index_add_), GeM (index_add) and max pooling (scatter_reduce amax)
# on two items of a 7^3 box, against conv3d and the pools of the zero-filled dense grid, gradients too
gen = torch.Generator().manual_seed(0)
axis = torch.arange(7)
grid = torch.stack(torch.meshgrid(axis, axis, axis, indexing="ij"), -1).reshape(-1, 3)
coords = torch.cat([torch.cat([torch.full((int(k.sum()), 1), b), grid[k]], 1)
                    for b in range(2) for k in [torch.rand(len(grid), generator=gen) < 0.3]])
feats = torch.randn(len(coords), 6, generator=gen, dtype=torch.float64, requires_grad=True)
conv = SparseConv3d(6, 8, 3).double()
y = conv(SparseTensor(coords, feats, batch_size=2))
y = y.replace_feats(y.feats.relu() + 0.1)
ours = torch.cat([gem_pool(y, 3.0), global_max_pool(y)], 1)

dense = torch.zeros(2, 9, 9, 9, 6, dtype=torch.float64).index_put(
    (coords[:, 0], *(coords[:, 1:] + 1).unbind(1)), feats).permute(0, 4, 1, 2, 3)
out = F.conv3d(dense, conv.dense_weight(), padding=0)  # [2, 8, 7, 7, 7], the box's sites
site = out[coords[:, 0], :, coords[:, 1], coords[:, 2], coords[:, 3]].relu() + 0.1
rows = [site[coords[:, 0] == b] for b in range(2)]
ref = torch.stack([torch.cat([r.pow(3).mean(0).pow(1 / 3), r.amax(0)]) for r in rows])
torch.testing.assert_close(ours, ref)
up = torch.randn(ref.shape, generator=gen, dtype=torch.float64)
g_ours = torch.autograd.grad((ours * up).sum(), [feats, conv.weight])
g_ref = torch.autograd.grad((ref * up).sum(), [feats, conv.weight])
for a, b in zip(g_ours, g_ref):
    torch.testing.assert_close(a, b)
assert "torch_scatter" not in {m.split(".")[0] for m, v in sys.modules.items() if v is not None}
print("ok")
"""


def test_torch_scatter_is_an_optional_extra():
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    required = {re.split(r"[<>=!~\[; ]", d, maxsplit=1)[0].lower().replace("_", "-") for d in project["dependencies"]}
    assert "torch-scatter" not in required
    assert any(d.startswith("torch-scatter") for d in project["optional-dependencies"]["scatter"])


def test_agplace_imports_and_trains_without_torch_scatter():
    res = subprocess.run([sys.executable, "-c", WITHOUT_SCATTER], cwd=ROOT, capture_output=True, text=True,
                         check=False, timeout=600)
    assert res.returncode == 0 and res.stdout.strip().endswith("ok"), res.stderr[-3000:]
