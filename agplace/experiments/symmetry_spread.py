"""How much of the test-time symmetries' gain is an ensemble: R@1 of a trained model under each of the 8
symmetries of the square alone, and of the mean score over the first n of them (n = 1, 2, 4, 8).

Each symmetry k turns the north-up cloud, its camera raster and every tile alike (``eval.py --tta dihedral``
averages the 8 scores). A model whose single-symmetry recalls are all near the single pass's, while the
mean over them is far above, is noisy in a way the ensemble averages out (not worse in one orientation);
and how many of the 8 find each query at R@1 says how different their errors are (a query found by some
but not all is what the mean can recover).

    python benchmarks/symmetry_spread.py --ckpt runs/.../best.ckpt [--split val] [--out results/x.json]

Satellite + road map fused, camera + LiDAR, the frames database of the split, R@K at 25 m.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
from torch.utils.data import DataLoader

from agplace.commands.evaluate import parse_args
from agplace.common.conditions import N_DIHEDRAL
from agplace.common.files import atomic_write_text
from agplace.data.datasets import GroundDataset, TileDataset, collate
from agplace.evaluation.extract import aerial_descriptors, fuse_aerial, ground_descriptors
from agplace.evaluation.loading import load_model, split_queries
from agplace.retrieval.metrics import recall_table_from_scores

KS = (1, 5, 10)
"""The K of the recalls reported."""


def _table(scores: np.ndarray, q_xy: np.ndarray, d_xy: np.ndarray, threshold: float = 25.0):
    """The recall at ``threshold`` of a score matrix [Nq, Nd] (higher = closer), ranked as every evaluation
    ranks precomputed scores (:func:`agplace.retrieval.metrics.recall_table_from_scores`)."""
    return recall_table_from_scores(scores, q_xy, d_xy, KS, (threshold,)).results[threshold]


def spread(ground: np.ndarray, aerial: np.ndarray, q_xy: np.ndarray, d_xy: np.ndarray) -> dict:
    """Per-symmetry and ensemble recalls of descriptors joined over the 8 symmetries (ground [Nq, 8 D] and
    aerial [Nd, 8 D], the layout of :func:`agplace.evaluation.extract.ground_descriptors`), and ``found_by``:
    {n: how many queries n of the 8 symmetries find at R@1}."""
    width = ground.shape[1] // N_DIHEDRAL
    g = ground.reshape(len(ground), N_DIHEDRAL, width)
    a = aerial.reshape(len(aerial), N_DIHEDRAL, width)
    per_k = np.einsum("qkc,dkc->kqd", g, a) * N_DIHEDRAL  # [8, Nq, Nd], each a plain inner product
    tables = [_table(per_k[k], q_xy, d_xy) for k in range(N_DIHEDRAL)]
    single = [t.recall for t in tables]
    hits = np.stack([t.first_match_rank == 1 for t in tables]).sum(axis=0)  # [Nq]: symmetries finding it, 0..8
    ensembles = {n: _table(per_k[:n].mean(axis=0), q_xy, d_xy).recall for n in (1, 2, 4, 8)}
    r1 = [s[1] for s in single]
    return {"single": single, "single_r1_mean": float(np.mean(r1)), "single_r1_sd": float(np.std(r1)),
            "ensemble": ensembles,
            "found_by": {n: int((hits == n).sum()) for n in range(N_DIHEDRAL + 1)}}


def _loader(ds, batch_size: int, workers: int) -> DataLoader:
    return DataLoader(ds, batch_size=batch_size, shuffle=False, collate_fn=collate, num_workers=workers)


def main(argv: list[str] | None = None) -> dict:
    p = argparse.ArgumentParser(prog="symmetry_spread.py", description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--ckpt", required=True, help="a training run's checkpoint (its config.yaml is read)")
    p.add_argument("--split", default="val", choices=["val", "test", "train"], help="query split (default val)")
    p.add_argument("--out", type=Path, help="write the numbers here as JSON")
    args = p.parse_args(argv)
    req = parse_args(["--ckpt", args.ckpt, "--split", args.split, "--tta", "dihedral", "--quiet"])
    t0 = time.time()
    module, dm, _ = load_model(req)
    queries = split_queries(req, dm)
    maptypes = list(module.aerial.maptypes)
    bs, workers = dm.hparams.eval_batch_size, dm.hparams.num_workers
    syms = tuple(range(N_DIHEDRAL))
    per_type = aerial_descriptors(module, _loader(TileDataset(queries, maptypes, dm.tile_tf), bs, workers), maptypes,
                                  False, symmetries=syms)
    aerial = fuse_aerial(module, per_type, maptypes)
    ground = ground_descriptors(module, _loader(GroundDataset(queries, dm.image_tf, dm.point_tf), bs, workers),
                                progress=False, symmetries=syms, bird_eye=dm.image_tf.bird_eye)
    xy = np.array([f.xy for f in queries], np.float64)
    out = {"ckpt": str(args.ckpt), "split": args.split, "queries": len(queries), "maptypes": maptypes,
           **spread(ground, aerial, xy, xy), "seconds": round(time.time() - t0, 1)}
    text = json.dumps(out, indent=2)
    if args.out:
        atomic_write_text(args.out, text + "\n")
    print(text)
    return out
