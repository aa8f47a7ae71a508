"""Validation and test recall of a training module: ``val/R@K`` and ``test/R@K`` over ranks.

Dataloader 0 of a split gives its ground queries, dataloader 1 the aerial tiles of the same split's frames;
each query's descriptor is searched among the tiles' (:func:`agplace.retrieval.recall_at_k`), a query being
found when a top-K tile lies within ``eval_threshold`` metres. The descriptors are gathered over DDP ranks,
one row per dataset index.
"""

from __future__ import annotations

import numpy as np
import torch

from .batch_device import check_batch_device
from .contract import Batch
from .retrieval import recall_at_k


class SplitRecall:
    """The validation and test hooks of :class:`agplace.module.AGPlaceModule` (a LightningModule mixin): the
    host provides ``ground_descriptors(batch)``, ``aerial``, ``hparams.ks`` / ``hparams.eval_threshold`` and
    Lightning's ``device``, ``trainer``, ``all_gather`` and ``log``; it keeps ``_val`` ({0: [], 1: []}) and sets
    ``last_eval`` (the split's descriptors, positions and recall, for the diagnostics)."""

    # dataloader 0: ground queries of the split; dataloader 1: the aerial tiles of the same split's frames
    def _eval_step(self, batch: Batch, dataloader_idx: int, where: str = "validation_step") -> None:
        check_batch_device(batch, self.device, where)
        if dataloader_idx == 0:
            desc = self.ground_descriptors(batch).descriptor
        else:
            desc = self.aerial(batch["tiles"])
        self._val[dataloader_idx].append((batch["index"], desc.detach(), batch["xy"].to(torch.float64)))

    def _gathered(self, which: int) -> tuple[np.ndarray, np.ndarray]:
        """(descriptors [N, C], positions [N, 2]) over all ranks, one row per dataset index."""
        parts = self._val[which]
        if not parts:
            return np.zeros((0, 1), np.float32), np.zeros((0, 2))
        idx = torch.cat([p[0] for p in parts]).to(self.device)
        desc = torch.cat([p[1] for p in parts])
        xy = torch.cat([p[2] for p in parts]).to(self.device)
        if self.trainer.world_size > 1:
            idx, desc, xy = (self.all_gather(t).flatten(0, 1) for t in (idx, desc, xy))
        idx, desc, xy = idx.cpu().numpy(), desc.float().cpu().numpy(), xy.cpu().numpy()
        _, first = np.unique(idx, return_index=True)  # DistributedSampler pads with repeats
        order = first[np.argsort(idx[first])]
        return desc[order], xy[order]

    def _eval_end(self, prefix: str) -> None:
        q, q_xy = self._gathered(0)
        d, d_xy = self._gathered(1)
        self._val = {0: [], 1: []}
        self.last_eval = None
        if len(q) == 0 or len(d) == 0:
            return
        rec = recall_at_k(q, d, q_xy, d_xy, ks=tuple(self.hparams.ks), threshold=self.hparams.eval_threshold)
        self.last_eval = {"queries": q, "database": d, "query_xy": q_xy, "db_xy": d_xy,
                          "threshold": float(self.hparams.eval_threshold), "ks": tuple(self.hparams.ks),
                          "recall": {int(k): float(v) for k, v in rec.items()}}
        for k, v in rec.items():
            self.log(f"{prefix}/R@{k}", float(v), prog_bar=k == 1, sync_dist=False, rank_zero_only=False)

    def on_validation_epoch_start(self) -> None:
        self._val = {0: [], 1: []}

    def validation_step(self, batch: Batch, batch_idx: int, dataloader_idx: int = 0) -> None:
        self._eval_step(batch, dataloader_idx)

    def on_validation_epoch_end(self) -> None:
        self._eval_end("val")

    def on_test_epoch_start(self) -> None:
        self._val = {0: [], 1: []}

    def test_step(self, batch: Batch, batch_idx: int, dataloader_idx: int = 0) -> None:
        self._eval_step(batch, dataloader_idx, "test_step")

    def on_test_epoch_end(self) -> None:
        self._eval_end("test")

