"""Learned whitening (agplace.retrieval.whitening): a numpy reference by another route (Cholesky whitening
and the PCA of all whitened descriptors, as in Radenovic et al.'s learned whitening), the whitened
within-place covariance is the identity and the between-place covariance diagonal and decreasing on the
fitted pairs, singular within-place covariances, blocks of test-time symmetries, the npz round trip, and
eval.py --whiten end to end on a checkpoint (the report says whitened; the default report does not)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import eval as agp_eval
from agplace.evaluation import EvalError, EvalRequest
from agplace.retrieval import recall_result
from agplace.retrieval.whitening import DEFAULT_SHRINKAGE, Whitening, fit_whitening

ROOT = Path(__file__).resolve().parents[1]
CFG = str(ROOT / "configs/synthtown.yaml")
SMALL = ["--data.image_short_side", "48", "--data.tile_resize", "64", "--data.num_workers", "0", "--quiet"]


def pairs(n: int = 400, dim: int = 12, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """n matching pairs [n, dim]: anisotropic places, correlated noise within a place, a constant offset
    between the two sides, all rows unit-normalised (as the model's descriptors are)."""
    rng = np.random.default_rng(seed)
    places = rng.normal(size=(n, dim)) * np.linspace(3.0, 0.5, dim)
    mix = rng.normal(size=(dim, dim)) / np.sqrt(dim)
    g = places + 0.3 * rng.normal(size=(n, dim)) @ mix + 0.2
    a = places + 0.3 * rng.normal(size=(n, dim)) @ mix.T - 0.1
    return (g / np.linalg.norm(g, axis=1, keepdims=True), a / np.linalg.norm(a, axis=1, keepdims=True))


def reference(g: np.ndarray, a: np.ndarray, shrinkage: float, dims: int | None, route: str) -> np.ndarray:
    """P [d, D] by another route: ``pooled`` (no shrinkage): Cholesky whitening of C_w and the PCA of all 2N
    whitened descriptors (C_b + I / 4 there); ``generalised``: the generalised eigenproblem
    C_b v = mu (C_w + s I) v, whose eigenvectors scipy normalises to v^T (C_w + s I) v = 1."""
    import scipy.linalg

    df, x = g - a, np.concatenate([g, a])
    c_w = df.T @ df / len(g)
    c_w += shrinkage * np.trace(c_w) / len(c_w) * np.eye(len(c_w))
    if route == "pooled":
        p_w = np.linalg.inv(np.linalg.cholesky(c_w))  # p_w c_w p_w^T = I
        z = (x - x.mean(axis=0)) @ p_w.T
        _, vec = np.linalg.eigh(z.T @ z / len(z))
        return (vec[:, ::-1].T @ p_w)[:dims]
    c = (g + a) / 2 - x.mean(axis=0)
    _, vec = scipy.linalg.eigh(c.T @ c / len(c), c_w)
    return vec[:, ::-1].T[:dims]


def covariances(g: np.ndarray, a: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(within-place covariance of the pair differences, between-place covariance of the place centres)."""
    df, c = g - a, (g + a) / 2
    c = c - c.mean(axis=0)
    return df.T @ df / len(g), c.T @ c / len(g)


@pytest.mark.parametrize("shrinkage, dims, route", [
    (0.0, None, "pooled"), (0.0, 5, "pooled"), (0.0, None, "generalised"), (DEFAULT_SHRINKAGE, None, "generalised"),
    (0.3, 7, "generalised")])
def test_matches_the_reference(shrinkage, dims, route):
    g, a = pairs()
    w = fit_whitening(g, a, dims=dims, shrinkage=shrinkage)
    ref = reference(g, a, shrinkage, dims, route)
    assert w.projection.shape == ref.shape == (dims or 12, 12) and w.within_rank == 12 and w.pairs == 400
    signs = np.sign(np.sum(w.projection * ref, axis=1))  # each direction is defined up to its sign
    np.testing.assert_allclose(w.projection, ref * signs[:, None], atol=1e-9)
    np.testing.assert_allclose(w.mean, np.concatenate([g, a]).mean(axis=0), atol=1e-12)
    x = np.random.default_rng(5).normal(size=(7, 12))
    y = (x - w.mean) @ (ref * signs[:, None]).T
    np.testing.assert_allclose(w.transform(x), y / np.linalg.norm(y, axis=1, keepdims=True), atol=1e-6)


def test_whitened_covariances_on_the_fitted_pairs():
    """P C_w P^T = I; P C_b P^T = diag(variances), decreasing; truncation keeps the leading block."""
    g, a = pairs()
    c_w, c_b = covariances(g, a)
    w = fit_whitening(g, a, shrinkage=0.0)
    np.testing.assert_allclose(w.projection @ c_w @ w.projection.T, np.eye(12), atol=1e-9)
    between = w.projection @ c_b @ w.projection.T
    np.testing.assert_allclose(between, np.diag(w.variances), atol=1e-9)
    assert np.all(np.diff(w.variances) < 0) and w.variances[-1] > 0
    # the raw descriptors are not white: the test is not satisfied by any projection
    assert np.abs(c_w - np.diag(np.diag(c_w))).max() > 1e-3
    # shrinkage: in C_w's eigenbasis each variance becomes lam / (lam + s mean(lam)) < 1
    s = fit_whitening(g, a, shrinkage=0.1)
    lam = np.linalg.eigvalsh(c_w)
    np.testing.assert_allclose(np.linalg.eigvalsh(s.projection @ c_w @ s.projection.T),
                               np.sort(lam / (lam + 0.1 * lam.mean())), atol=1e-9)
    t = fit_whitening(g, a, dims=4, shrinkage=0.0)
    np.testing.assert_allclose(t.projection @ c_w @ t.projection.T, np.eye(4), atol=1e-9)
    np.testing.assert_allclose(t.variances, w.variances[:4], atol=1e-9)


def test_whitening_ranks_a_pair_above_its_raw_rank():
    """On held-out pairs of the same distribution the whitened own-tile match is found more often."""
    g, a = pairs(n=1200, seed=1)
    w = fit_whitening(g[:800], a[:800])
    gt, at = g[800:], a[800:]

    def top1(q, d):
        return float(np.mean(np.argmax(q @ d.T, axis=1) == np.arange(len(q))))

    assert top1(w.transform(gt), w.transform(at)) > top1(gt, at)


def test_rank_deficient_input():
    """Fewer pairs than dimensions: the exact inverse square root is refused, the shrinkage one is fitted
    with the rank recorded and stays finite and unit-normalised; identical pairs are an error."""
    g, a = pairs(n=6, dim=12)
    with pytest.raises(ValueError, match="rank 6 < 12.*shrinkage > 0"):
        fit_whitening(g, a, shrinkage=0.0)
    w = fit_whitening(g, a)
    assert w.within_rank == 6 and w.shrinkage == DEFAULT_SHRINKAGE and w.dim_out == 12
    y = w.transform(np.random.default_rng(2).normal(size=(5, 12)))
    assert np.isfinite(y).all()
    np.testing.assert_allclose(np.linalg.norm(y, axis=1), 1.0, atol=1e-6)
    # in the directions with within-place variation, C_w is still whitened up to the shrinkage
    c_w, _ = covariances(g, a)
    lam = np.linalg.eigvalsh(w.projection @ c_w @ w.projection.T)
    assert np.sum(lam > 0.9) == 6 and np.all(lam < 1.0)
    with pytest.raises(ValueError, match="identical"):
        fit_whitening(g, g)
    with pytest.raises(ValueError, match="at least 2"):
        fit_whitening(g[:1], a[:1])
    with pytest.raises(ValueError, match=r"dims must lie in \[1, 12\]"):
        fit_whitening(g, a, dims=13)
    with pytest.raises(ValueError, match="one shape"):
        fit_whitening(g, a[:, :5])


def test_blocks_of_test_time_symmetries():
    """[N, n D] descriptors are whitened per D-wide block and joined / sqrt(n): unit rows whose inner
    products are the mean of the blocks' whitened inner products."""
    g, a = pairs()
    w = fit_whitening(g, a, dims=8)
    rng = np.random.default_rng(3)
    q, d = rng.normal(size=(5, 36)), rng.normal(size=(4, 36))
    wq, wd = w.transform(q, blocks=3), w.transform(d, blocks=3)
    assert wq.shape == (5, 24)
    np.testing.assert_allclose(np.linalg.norm(wq, axis=1), 1.0, atol=1e-6)
    per_block = np.mean([w.transform(q[:, 12 * k:12 * (k + 1)]) @ w.transform(d[:, 12 * k:12 * (k + 1)]).T
                         for k in range(3)], axis=0)
    np.testing.assert_allclose(wq @ wd.T, per_block, atol=1e-6)
    with pytest.raises(ValueError, match="not 2 block"):
        w.transform(q, blocks=2)


def test_save_load_round_trip(tmp_path):
    g, a = pairs(n=6, dim=12)
    w = fit_whitening(g, a, dims=5, shrinkage=0.05)
    w.save(tmp_path / "w.npz")
    assert [p.name for p in tmp_path.iterdir()] == ["w.npz"]  # written through a temporary, none left over
    back = Whitening.load(tmp_path / "w.npz")
    for k in ("mean", "projection", "variances"):
        np.testing.assert_array_equal(getattr(back, k), getattr(w, k))
    assert (back.within_rank, back.shrinkage, back.pairs) == (6, 0.05, 6)
    x = np.random.default_rng(4).normal(size=(3, 12))
    np.testing.assert_array_equal(back.transform(x), w.transform(x))
    (tmp_path / "bad.npz").write_bytes(b"not an npz")
    with pytest.raises(ValueError, match="bad.npz"):
        Whitening.load(tmp_path / "bad.npz")
    np.savez(tmp_path / "other.npz", mean=w.mean)
    with pytest.raises(ValueError, match="other.npz: not a saved whitening"):
        Whitening.load(tmp_path / "other.npz")


def test_requests_with_whitening_are_checked():
    with pytest.raises(EvalError, match="--whiten-dims / --whiten-shrinkage are parameters of --whiten"):
        EvalRequest(config=[CFG], ckpt="x.ckpt", whiten_dims=8)
    with pytest.raises(EvalError, match="--whiten-dims must be >= 1"):
        EvalRequest(config=[CFG], ckpt="x.ckpt", whiten=True, whiten_dims=0)
    with pytest.raises(EvalError, match="--whiten-shrinkage must be"):
        EvalRequest(config=[CFG], ckpt="x.ckpt", whiten=True, whiten_shrinkage=-1.0)
    with pytest.raises(EvalError, match="needs --ckpt"):
        EvalRequest(config=[CFG], baseline="geometric", whiten=True)
    with pytest.raises(EvalError, match="--protocol ground-ground"):
        EvalRequest(config=[CFG], ckpt="x.ckpt", whiten=True, protocol="ground-ground")


@pytest.fixture(scope="module")
def whitened_report(tiny_checkpoint, ag_tiny, tmp_path_factory):
    """eval.py --whiten run as a command: (report folder, stdout)."""
    out = tmp_path_factory.mktemp("whitened")
    cmd = [sys.executable, str(ROOT / "eval.py"), "--config", CFG, "--ckpt", str(tiny_checkpoint), "--data.root",
           str(ag_tiny), "--maptype", "satellite", "both", "--drop", "none", "lidar", "--whiten", "--whiten-dims",
           "64", "--embedding", "pca", "--out", str(out), *SMALL]
    run = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=900)
    assert run.returncode == 0, run.stderr[-3000:]
    return out, run.stdout


def test_eval_whiten_end_to_end(whitened_report, tiny_checkpoint, ag_tiny):
    """The table's header, metrics.json and the saved files say whitened; recalls are valid and are the
    recall of the saved whitening applied to the descriptors; the whitening is the one of the train split."""
    import torch
    from torch.utils.data import DataLoader

    from agplace.data import collate
    from agplace.evaluation.checkpoint import build_from_config, load_weights
    from agplace.evaluation.extract import aerial_descriptors, fuse_aerial, ground_descriptors

    out, stdout = whitened_report
    header = next(line for line in stdout.splitlines() if "(positives within 25 m)" in line)
    assert "whitened descriptors" in header and "64 of 256 dims" in header
    assert "whitened descriptors" in (out / "table.txt").read_text().splitlines()[0]
    saved = json.loads((out / "metrics.json").read_text())
    wh = saved["whitening"]
    assert wh["fitted_on"] == "train" and wh["dims"] == 64 and wh["test_time_symmetries"] == "none"
    assert set(wh["per_maptype"]) == {"satellite", "both"}
    assert {"whitening_satellite.npz", "whitening_both.npz"} <= set(saved["files"])
    assert [(r["maptype"], r["drop"]) for r in saved["results"]] == [
        ("satellite", "none"), ("satellite", "lidar"), ("both", "none"), ("both", "lidar")]
    for r in saved["results"]:
        assert r["whitened"] is True
        rec = r["thresholds"]["25"]["recall"]
        assert 0 <= rec["1"] <= rec["5"] <= rec["10"] <= 100
    sat = Whitening.load(out / "whitening_satellite.npz")
    assert (sat.dim_in, sat.dim_out) == (256, 64) and sat.pairs == wh["frames"]

    module, dm = build_from_config([CFG], ["--data.root", str(ag_tiny), "--data.image_short_side", "48",
                                           "--data.tile_resize", "64"])
    load_weights(module, tiny_checkpoint)
    dm.setup("test")
    torch.manual_seed(0)
    maps = ["satellite", "roadmap"]
    bs, described = dm.hparams.eval_batch_size, {}
    for split in ("train", "test"):
        g = ground_descriptors(module, DataLoader(dm.ground(split), bs, collate_fn=collate), progress=False)
        a = aerial_descriptors(module, DataLoader(dm.tiles(split), bs, collate_fn=collate), maps, progress=False)
        described[split] = g, a
    assert wh["frames"] == len(dm.frames["train"])
    g, a = described["train"]
    refit = fit_whitening(g, fuse_aerial(module, a, maps), dims=64)
    both = Whitening.load(out / "whitening_both.npz")
    # the descriptors of another process agree to float32 rounding, which the whitening scales up: the
    # fitted projections are compared by what they make of the test descriptors
    g, a = described["test"]
    np.testing.assert_allclose(both.transform(g), refit.transform(g), atol=2e-3)
    xy = np.array([f.xy for f in dm.frames["test"]])
    for label, w, db in (("satellite", sat, a["satellite"]), ("both", both, fuse_aerial(module, a, maps))):
        rec = recall_result(w.transform(g), w.transform(db), xy, xy).recall
        row = next(r for r in saved["results"] if r["maptype"] == label and r["drop"] == "none")
        assert {int(k): v for k, v in row["thresholds"]["25"]["recall"].items()} == pytest.approx(
            {k: rec[k] for k in (1, 5, 10)})


def test_default_report_is_not_whitened(whitened_report, tiny_checkpoint, ag_tiny, tmp_path):
    """Without --whiten nothing of the whitening appears, and the raw recalls differ from the whitened ones
    on the same cells; the default report folders of the two are different."""
    metrics = agp_eval.main(["--config", CFG, "--ckpt", str(tiny_checkpoint), "--data.root", str(ag_tiny),
                             "--maptype", "satellite", "--drop", "none", "lidar", "--embedding", "pca",
                             "--out", str(tmp_path), *SMALL])
    assert "whitening" not in metrics and all("whitened" not in r for r in metrics["results"])
    assert "whiten" not in (tmp_path / "table.txt").read_text()
    assert not list(tmp_path.glob("whitening_*.npz"))
    assert metrics["files"] == ["metrics.json", "per_query.csv", "recall_curve.png", "retrieval_examples.png",
                                "embedding.png", "table.txt"]
    white = json.loads((whitened_report[0] / "metrics.json").read_text())["results"]
    raw_rows = {r["drop"]: r["thresholds"]["25"] for r in metrics["results"]}
    white_rows = {r["drop"]: r["thresholds"]["25"] for r in white if r["maptype"] == "satellite"}
    assert raw_rows != white_rows
    from agplace.evaluation.run import default_out

    req = dict(config=[CFG], ckpt=tiny_checkpoint, reports_root=tmp_path)
    assert default_out(EvalRequest(**req, whiten=True), ag_tiny).name == "test-frames-whitened"
    assert default_out(EvalRequest(**req), ag_tiny).name == "test-frames"


def test_whiten_dims_wider_than_the_model(tiny_checkpoint, ag_tiny, tmp_path, capsys):
    with pytest.raises(SystemExit) as e:
        agp_eval.main(["--config", CFG, "--ckpt", str(tiny_checkpoint), "--data.root", str(ag_tiny), "--whiten",
                       "--whiten-dims", "300", "--out", str(tmp_path), *SMALL])
    err = capsys.readouterr().err
    assert e.value.code == 2 and "--whiten-dims 300" in err and "256 dimensions" in err
