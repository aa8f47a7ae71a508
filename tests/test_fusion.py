"""The model's and the geometric floor's scores fused (agplace.evaluation.fusion): per-query standardisation,
the weighted sum, and the request's checks."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from agplace.common.conditions import FUSED, method_suffix
from agplace.evaluation.fusion import fused_scores, standardise
from agplace.evaluation.request import EvalError, EvalRequest


def test_standardise_each_query_over_the_database():
    s = np.array([[1.0, 2.0, 3.0], [10.0, 10.0, 10.0], [-5.0, 0.0, 5.0]])
    z = standardise(s)
    assert np.allclose(z.mean(axis=1), 0.0) and np.allclose(z[[0, 2]].std(axis=1), 1.0)
    assert np.array_equal(z[1], np.zeros(3))  # a constant row: no preference
    assert np.allclose(z[0], z[2])  # scale and offset of a row do not matter
    assert z.dtype == np.float32


def test_fused_scores_weigh_the_model_against_the_floor():
    floor = np.array([[0.30, 0.31, 0.10]])  # the floor barely prefers entry 1
    model = np.array([[0.9, 0.1, 0.2]])      # the model clearly prefers entry 0
    assert np.argmax(fused_scores(model, floor, 0.0)) == 1  # weight 0: the floor's ranking
    assert np.argmax(fused_scores(model, floor, 1.0)) == 0
    # a monotone change of either score's scale per query changes nothing
    assert np.allclose(fused_scores(model * 3 + 1, floor * 0.5 - 2, 1.0), fused_scores(model, floor, 1.0), atol=1e-6)
    with pytest.raises(ValueError, match="differ in shape"):
        fused_scores(model, floor[:, :2], 1.0)


def test_a_fused_row_carries_its_suffix():
    assert method_suffix({"method": FUSED}) == "+geo" and method_suffix({}) == ""


def test_request_refuses_fusion_without_the_floor_or_a_model():
    with pytest.raises(EvalError, match="--baseline geometric"):
        EvalRequest(config=["c.yaml"], ckpt=Path("x.ckpt"), fuse_floor=1.0)
    with pytest.raises(EvalError, match="needs --ckpt"):
        EvalRequest(config=["c.yaml"], baseline="geometric", fuse_floor=1.0)
    with pytest.raises(EvalError, match="weight >= 0"):
        EvalRequest(config=["c.yaml"], ckpt=Path("x.ckpt"), baseline="geometric", fuse_floor=-1.0)
