"""agplace.experiments.symmetry_spread (benchmarks/symmetry_spread.py): the recalls of each symmetry alone and
of their mean, from descriptors laid out as the test-time symmetries' extraction lays them out."""

from __future__ import annotations

import numpy as np
import pytest

from agplace.experiments.symmetry_spread import spread


def _joined(parts: list[np.ndarray]) -> np.ndarray:
    """[N, D] per symmetry -> [N, 8 D] / sqrt(8), as agplace.evaluation.extract joins them."""
    return np.concatenate(parts, axis=1) / np.sqrt(len(parts))


def test_one_noisy_symmetry_each_and_their_mean():
    # three places 100 m apart, one-hot descriptors; symmetry k confuses place k % 3 with the next one, so
    # each symmetry alone finds 2 of 3 and the mean over the 8 ranks every query's own tile first
    eye = np.eye(3, dtype=np.float32)
    xy = np.array([[0.0, 0.0], [100.0, 0.0], [200.0, 0.0]])
    ground = []
    for k in range(8):
        g = eye.copy()
        wrong = k % 3
        g[wrong] = 0.6 * eye[wrong] + 0.8 * eye[(wrong + 1) % 3]  # unit, nearer the next place (0.8 > 0.6)
        ground.append(g)
    out = spread(_joined(ground), _joined([eye] * 8), xy, xy)
    assert [s[1] for s in out["single"]] == pytest.approx([100 * 2 / 3] * 8)
    assert out["single_r1_sd"] == pytest.approx(0.0)
    assert out["ensemble"][8][1] == 100.0 and out["ensemble"][1][1] == pytest.approx(100 * 2 / 3)
    assert out["found_by"][8] == 0 and sum(out["found_by"].values()) == 3
    assert sum(n * c for n, c in out["found_by"].items()) == 16  # 8 symmetries x 2 queries found each
