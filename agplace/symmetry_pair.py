"""A second symmetry of each training step (``model.symmetry_consistency``): the batch turned by one more
symmetry of the square, trained like the first, and a term that asks both to score the step's tiles alike.

Why: ``eval.py --tta dihedral`` averages a query's scores over the 8 symmetries (the cloud, its camera raster
and every tile turned alike), and on synthtown that average is far ahead of any single symmetry (tuning town
1, validation: R@1 75-90 per symmetry, 88.6 for the mean of 8): the single pass is one noisy member of an
ensemble. A model whose scores do not change when query and tiles turn together is, in one pass, what the
ensemble is. The term is the symmetric Kullback-Leibler divergence between each query's softmax over the
step's tiles (its positive, the other queries' positives and the mined negatives) in the two symmetries,
at the contrastive temperature, so that it weighs the top of the ranking, which R@1 reads.
"""

from __future__ import annotations

import dataclasses

import torch
import torch.nn.functional as F

from agplace.contract import Batch, GroundOutput
from agplace.data.datasets import dihedral_image, dihedral_points, dihedral_tile


def turn_batch(batch: Batch, k: int, bird_eye: bool) -> tuple[torch.Tensor, list[torch.Tensor], dict]:
    """(images [B, 3, H, W], clouds, tiles {maptype: [B, 3, h, w]}) of a training batch under symmetry ``k``
    (1..7) of the square, all three turned alike (:mod:`agplace.data.datasets`); ``bird_eye``: the images
    are bird's-eye rasters in the tile's frame, turned as tiles are."""
    images = dihedral_image(batch["images"], k, bird_eye)
    points = [dihedral_points(p, k) for p in batch["points"]]
    tiles = {m: dihedral_tile(t, k) for m, t in batch["tiles"].items()}
    return images, points, tiles


def split_ground(out: GroundOutput, b: int) -> tuple[GroundOutput, GroundOutput]:
    """A ground model's output on two stacked batches [2B, D] -> the first B rows and the last B rows."""
    def rows(s: slice) -> GroundOutput:
        return GroundOutput(**{f.name: None if (t := getattr(out, f.name)) is None else t[s]
                               for f in dataclasses.fields(out)})
    return rows(slice(0, b)), rows(slice(b, None))


def consistency(ground_a: torch.Tensor, tiles_a: torch.Tensor, ground_b: torch.Tensor, tiles_b: torch.Tensor,
                temperature: float = 0.1) -> torch.Tensor:
    """Symmetric KL divergence, averaged over queries, between the softmax over tiles of the scores
    ``ground_a @ tiles_a.T / temperature`` and ``ground_b @ tiles_b.T / temperature``.

    ground_*: [B, C] query descriptors in two symmetries; tiles_*: [T, C] the same T tiles in the same two
    symmetries (row j of both is one tile). 0 exactly when each query ranks the tiles with the same
    probabilities in both."""
    if ground_a.shape != ground_b.shape or tiles_a.shape != tiles_b.shape:
        raise ValueError(f"the two symmetries' descriptors differ in shape: {tuple(ground_a.shape)} / "
                         f"{tuple(ground_b.shape)}, {tuple(tiles_a.shape)} / {tuple(tiles_b.shape)}")
    log_a = F.log_softmax(ground_a @ tiles_a.T / temperature, dim=1)
    log_b = F.log_softmax(ground_b @ tiles_b.T / temperature, dim=1)
    kl_ab = F.kl_div(log_b, log_a, log_target=True, reduction="batchmean")  # KL(a || b)
    kl_ba = F.kl_div(log_a, log_b, log_target=True, reduction="batchmean")
    return 0.5 * (kl_ab + kl_ba)
