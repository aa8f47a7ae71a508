"""Hard negatives from metric coordinates (CosPlace-style: thresholds are parameters).

Nothing here is stored with a dataset (positives for evaluation are radius queries on the positions,
:func:`agplace.retrieval.index.positives`; a training query's positive is its own tile), and hard
negatives come from a cache of descriptors of random aerial tiles, refreshed as training moves on, the
way the official AGPlace code mines them (1000 random tiles, refreshed every 4000 queries, the 10 nearest in
descriptor space among those farther than 25 m from the query).

The miner is a component chosen in the config (``model.miner``), like the ground model and the loss: the
config names a factory (:class:`MinerFactory`, shipped: :class:`HardNegativeMining`) that holds the
settings, and the training module calls its ``build`` once the training database is known (``on_fit_start``)
to get the :class:`Miner` it mines with.
"""

from __future__ import annotations

import inspect
import logging
from collections.abc import Callable

import numpy as np
import torch
from torch import Tensor

from .contract import Miner, MinerFactory
from .precision import at_least_float32, autocast_off

__all__ = ["HardNegativeMiner", "HardNegativeMining", "Miner", "MinerFactory", "build_miner", "rank_seed"]

logger = logging.getLogger(__name__)


def rank_seed(seed: int, rank: int) -> int:
    """The seed of process ``rank``'s random draws in a multi-process (DDP) run: ``seed`` itself on rank 0,
    so a single-process run draws exactly what it always did; for rank r > 0 a 32-bit value mixed from
    (seed, r) by numpy's ``SeedSequence``, so ranks draw independent streams (``seed + r`` would give
    rank 1 of seed 0 the stream of rank 0 of seed 1, and torch's CPU generator reads only the low 32 bits
    of a seed, so ``seed + r * 2**32`` would give every rank the same one)."""
    rank = int(rank)
    if rank < 0:
        raise ValueError(f"rank must be >= 0, got {rank}")
    if rank == 0:
        return int(seed)
    return int(np.random.SeedSequence([int(seed) % 2**64, rank]).generate_state(1, np.uint32)[0])


def build_miner(factory: MinerFactory, db_xy: np.ndarray, embed: Callable[[Tensor], Tensor], rank: int = 0,
                world_size: int = 1) -> Miner:
    """``factory.build(db_xy, embed)`` for process ``rank`` of ``world_size``: a ``build`` that takes a
    ``rank`` keyword is given it, so that DDP ranks draw their own candidates (:class:`HardNegativeMining`
    seeds rank r with :func:`rank_seed`; rank 0 keeps the configured seed); one without it builds the same
    miner on every rank, which a multi-process run warns about (on rank 0)."""
    build = factory.build
    if "rank" in inspect.signature(build).parameters:
        return build(db_xy, embed, rank=rank)
    if world_size > 1 and rank == 0:
        logger.warning("%s.build takes no rank: every one of the %d processes builds the same miner and draws "
                       "the same candidates; give build a `rank` parameter to seed each rank's draws "
                       "(docs/extending.md)", type(factory).__name__, world_size)
    return build(db_xy, embed)


def _check_settings(n_candidates, refresh_every, n_negatives, exclusion_radius, n_near, near_band) -> None:
    """The mining settings' ranges, refused with the values (shared by the factory and the miner)."""
    counts = {"n_candidates": n_candidates, "refresh_every": refresh_every, "n_negatives": n_negatives,
              "n_near": n_near}
    wrong = [f"{k}={v!r}" for k, v in counts.items() if isinstance(v, bool) or not isinstance(v, (int, np.integer))]
    if wrong:
        raise TypeError(f"mining counts must be integers, got {', '.join(wrong)}")
    if n_candidates < 1 or refresh_every < 1 or n_negatives < 1:
        raise ValueError(
            f"n_candidates, refresh_every and n_negatives must be >= 1, got {n_candidates}, "
            f"{refresh_every}, {n_negatives}"
        )
    if n_near < 0 or not near_band > 0:
        raise ValueError(f"n_near must be >= 0 and near_band positive, got {n_near} and {near_band}")
    if not exclusion_radius >= 0:
        raise ValueError(f"exclusion_radius must be >= 0, got {exclusion_radius}")


class HardNegativeMining:
    """The paper's mining as a config component (``model.miner``): holds the settings of
    :class:`HardNegativeMiner` (the same names and meaning; the defaults are the official ones) and checks
    them when the config is read, not at the first training step. ``build(db_xy, embed, rank=0)`` returns
    the miner; ``rank`` (the module passes the global rank) seeds it with ``rank_seed(seed, rank)``: each
    DDP rank draws its own candidates and fills, rank 0 those of a single-process run.

    Args:
        n_candidates: the cache of random database tiles the negatives are mined from (official: 1000).
        refresh_every: queries between refreshes of the cache (official: 4000).
        n_negatives: mined negatives per query, nearest in descriptor space first (official: 10).
        exclusion_radius: metres; no negative lies within it of the query (official: 25).
        seed: seed of the candidate draws and fills (each DDP rank's derived from it).
        n_near: extra negatives per query drawn among the tiles between ``exclusion_radius`` and
            ``exclusion_radius + near_band`` metres away, along the same streets (0: none, the official mining).
        near_band: width in metres of the ring the near negatives come from.
    """

    def __init__(self, n_candidates: int = 1000, refresh_every: int = 4000, n_negatives: int = 10,
                 exclusion_radius: float = 25.0, seed: int = 0, n_near: int = 0, near_band: float = 15.0) -> None:
        _check_settings(n_candidates, refresh_every, n_negatives, exclusion_radius, n_near, near_band)
        self.n_candidates, self.refresh_every, self.n_negatives = int(n_candidates), int(refresh_every), int(n_negatives)
        self.exclusion_radius, self.seed = float(exclusion_radius), int(seed)
        self.n_near, self.near_band = int(n_near), float(near_band)

    def build(self, db_xy, embed, rank: int = 0):
        """A :class:`HardNegativeMiner` on ``db_xy`` [Nd, 2] with ``embed`` (see :class:`MinerFactory`), for
        process ``rank`` (seeded with ``rank_seed(seed, rank)``)."""
        return HardNegativeMiner(db_xy, embed, n_candidates=self.n_candidates, refresh_every=self.refresh_every,
                                 n_negatives=self.n_negatives, exclusion_radius=self.exclusion_radius,
                                 seed=self.seed, n_near=self.n_near, near_band=self.near_band, rank=rank)

    def __repr__(self) -> str:
        return (f"HardNegativeMining(n_candidates={self.n_candidates}, refresh_every={self.refresh_every}, "
                f"n_negatives={self.n_negatives}, exclusion_radius={self.exclusion_radius}, seed={self.seed}, "
                f"n_near={self.n_near}, near_band={self.near_band})")


def _as_xy(name: str, xy: Tensor | np.ndarray) -> np.ndarray:
    arr = xy.detach().cpu().numpy() if isinstance(xy, Tensor) else np.asarray(xy)
    if arr.ndim != 2 or arr.shape[1] != 2:
        raise ValueError(f"{name} must have shape [N, 2] (metres), got {list(arr.shape)}")
    arr = arr.astype(np.float64, copy=False)
    if not np.isfinite(arr).all():
        raise ValueError(f"{name} contains NaN or infinite positions")
    return arr


class HardNegativeMiner:
    """Hard negatives from a periodically refreshed cache of random aerial tiles (official AGPlace mining).

    The cache holds ``n_candidates`` random database indices (without replacement; all of them when the
    database is smaller) and their descriptors from ``embed``. It is (re)built on the first :meth:`mine` call
    and again at the first call after ``refresh_every`` or more queries have been mined since the last
    refresh; :meth:`refresh` forces it. A query's negatives are the ``n_negatives`` cached tiles nearest in
    descriptor space among those farther than ``exclusion_radius`` metres from it, nearest first; when fewer
    cached tiles qualify, the rest are random (distinct where possible) database tiles beyond the radius.
    Randomness comes from one CPU ``torch.Generator`` seeded with ``rank_seed(seed, rank)`` (``seed`` on
    rank 0): the same seed, rank, embeddings and queries give the same negatives, on any device.

    Devices: the positions, the candidate indices and every random draw live on the CPU; the cached
    descriptors move to the queries' device at the first :meth:`mine` there and stay; the returned indices
    are on the queries' device. Descriptor distances are computed in float32 at least, with autocast off
    (a bfloat16 cache would rank candidates by rounding noise). Under DDP every rank keeps its own cache
    and counts its own queries: rank r refreshes after ``refresh_every`` of its queries.

    Args:
        db_xy: [Nd, 2] metric positions of the aerial database.
        embed: ``embed(indices: LongTensor[n]) -> Tensor[n, C]``, descriptors of those database tiles (the
            caller runs the aerial model under ``no_grad`` / eval as it sees fit); the result is detached.
        n_candidates: cache size (official: 1000).
        refresh_every: queries between refreshes (official: 4000).
        n_negatives: negatives per query (official: 10).
        exclusion_radius: metres; no negative lies within it (official: 25).
        seed: seed of the candidate draws and fills.
        n_near: extra negatives per query drawn at random among the database tiles between
            ``exclusion_radius`` and ``exclusion_radius + near_band`` metres away, appended after the mined
            ones (0: none, the official mining). A random cache seldom holds the tiles just beyond the
            radius, along the same street, which are the ones a coarse descriptor confuses with the query.
        near_band: width in metres of the ring the near negatives come from.
        rank: the process's global rank (DDP); see :func:`rank_seed`.
    """

    def __init__(
        self,
        db_xy: Tensor | np.ndarray,
        embed: Callable[[Tensor], Tensor],
        n_candidates: int = 1000,
        refresh_every: int = 4000,
        n_negatives: int = 10,
        exclusion_radius: float = 25.0,
        seed: int = 0,
        n_near: int = 0,
        near_band: float = 15.0,
        rank: int = 0,
    ) -> None:
        xy = _as_xy("db_xy", db_xy)
        if len(xy) == 0:
            raise ValueError("db_xy is empty: the aerial database has no tiles")
        _check_settings(n_candidates, refresh_every, n_negatives, exclusion_radius, n_near, near_band)
        if not callable(embed):
            raise TypeError("embed must be a callable indices -> descriptors")
        self.db_xy = torch.from_numpy(xy.copy())  # [Nd, 2] float64, CPU
        self.embed = embed
        self.n_candidates = min(int(n_candidates), len(xy))
        self.refresh_every = int(refresh_every)
        self.n_negatives = int(n_negatives)
        self.exclusion_radius = float(exclusion_radius)
        self.n_near, self.near_band = int(n_near), float(near_band)
        self.rank = int(rank)
        self.generator = torch.Generator().manual_seed(rank_seed(int(seed), self.rank))
        self.candidate_indices: Tensor | None = None  # [M] long, CPU
        self.candidate_desc: Tensor | None = None  # [M, C], on the queries' device after the first mine
        self.queries_since_refresh = 0
        self.n_refreshes = 0

    @property
    def needs_refresh(self) -> bool:
        """Whether the next :meth:`mine` call rebuilds the cache."""
        return self.candidate_desc is None or self.queries_since_refresh >= self.refresh_every

    def refresh(self) -> None:
        """Draw a new random candidate set and embed it."""
        idx = torch.randperm(len(self.db_xy), generator=self.generator)[: self.n_candidates]
        desc = self.embed(idx)
        if not isinstance(desc, Tensor) or desc.dim() != 2 or desc.shape[0] != len(idx):
            shape = list(desc.shape) if isinstance(desc, Tensor) else type(desc).__name__
            raise ValueError(f"embed(indices [{len(idx)}]) must return a Tensor [{len(idx)}, C], got {shape}")
        self.candidate_indices = idx
        self.candidate_desc = desc.detach()
        self.queries_since_refresh = 0
        self.n_refreshes += 1

    @torch.no_grad()
    def mine(self, query_desc: Tensor, query_xy: Tensor) -> Tensor:
        """Hard negatives for a batch of queries.

        Args:
            query_desc: [B, C] query descriptors (any device).
            query_xy: [B, 2] metric query positions.

        Returns:
            LongTensor [B, n_negatives + n_near] of database indices on ``query_desc``'s device: the mined
            negatives, then the near ones.
        """
        if query_desc.dim() != 2:
            raise ValueError(f"query_desc must have shape [B, C], got {list(query_desc.shape)}")
        b = query_desc.shape[0]
        if not isinstance(query_xy, Tensor) or query_xy.shape != (b, 2):
            shape = list(query_xy.shape) if hasattr(query_xy, "shape") else type(query_xy).__name__
            raise ValueError(f"query_xy must have shape [{b}, 2], got {shape}")
        if self.needs_refresh:
            self.refresh()
        assert self.candidate_desc is not None and self.candidate_indices is not None
        if query_desc.shape[1] != self.candidate_desc.shape[1]:
            raise ValueError(
                f"query_desc has width {query_desc.shape[1]} but the cached aerial descriptors have "
                f"{self.candidate_desc.shape[1]}"
            )
        device = query_desc.device
        q_xy = query_xy.detach().to(device="cpu", dtype=torch.float64)
        if self.candidate_desc.device != device:  # e.g. a cache restored from a checkpoint (on the CPU)
            self.candidate_desc = self.candidate_desc.to(device)
        query = at_least_float32(query_desc.detach())  # the identity in a float32 run
        with autocast_off(device.type):
            feat = torch.cdist(query, self.candidate_desc.to(query.dtype))  # [B, M]
        place = torch.cdist(q_xy, self.db_xy[self.candidate_indices])  # [B, M], CPU float64
        far = (place > self.exclusion_radius).to(device)
        feat = feat.masked_fill(~far, float("inf"))
        k = min(self.n_negatives, feat.shape[1])
        order = torch.sort(feat, dim=1, stable=True).indices[:, :k]  # nearest first, invalid last
        out = self.candidate_indices.to(device)[order]
        n_valid = far.sum(1).clamp(max=k).cpu()
        if k < self.n_negatives or bool((n_valid < k).any()):
            out = self._fill(out, n_valid, q_xy)
        if self.n_near:
            out = torch.cat([out, self._near(q_xy).to(device)], dim=1)
        self.queries_since_refresh += b
        return out

    def _near(self, q_xy: Tensor) -> Tensor:
        """[B, n_near] random database tiles in the ring (exclusion_radius, exclusion_radius + near_band]
        around each query; where the ring is empty, the nearest tiles beyond the radius instead."""
        dist = torch.cdist(q_xy, self.db_xy)  # [B, Nd]
        far = dist > self.exclusion_radius
        ring = far & (dist <= self.exclusion_radius + self.near_band)
        # a random key per tile; tiles outside the ring sort after it by distance, the excluded ones last
        key = torch.rand(dist.shape, generator=self.generator, dtype=torch.float64)
        key = torch.where(ring, key, torch.where(far, 1.0 + dist, torch.full_like(dist, float("inf"))))
        if bool((~far).all(dim=1).any()):
            raise ValueError(f"a query has no database tile farther than {self.exclusion_radius} m: no near negative")
        return torch.topk(key, min(self.n_near, key.shape[1]), dim=1, largest=False).indices

    def _fill(self, mined: Tensor, n_valid: Tensor, q_xy: Tensor) -> Tensor:
        """Complete rows with random far database tiles: ``mined`` [B, k<=n_negatives] -> [B, n_negatives]."""
        rows = []
        mined_cpu = mined.cpu()
        for i in range(mined_cpu.shape[0]):
            keep = mined_cpu[i, : int(n_valid[i])]
            missing = self.n_negatives - len(keep)
            if missing == 0:
                rows.append(keep)
                continue
            dist = torch.linalg.vector_norm(self.db_xy - q_xy[i], dim=1)
            pool = torch.nonzero(dist > self.exclusion_radius).flatten()
            if len(pool) == 0:
                raise ValueError(
                    f"query {i} at {q_xy[i].tolist()} has no database tile farther than "
                    f"{self.exclusion_radius} m: no negative can be mined for it"
                )
            fresh = pool[~torch.isin(pool, keep)]
            if len(fresh) >= missing:
                extra = fresh[torch.randperm(len(fresh), generator=self.generator)[:missing]]
            else:  # too few distinct far tiles: use them all, then repeat at random
                reps = pool[torch.randint(len(pool), (missing - len(fresh),), generator=self.generator)]
                extra = torch.cat([fresh[torch.randperm(len(fresh), generator=self.generator)], reps])
            rows.append(torch.cat([keep, extra]))
        return torch.stack(rows).to(mined.device)

    # ------------------------------------------------------------------ checkpointing
    def state_dict(self) -> dict:
        """What a resumed run needs to mine exactly what the uninterrupted run would: the generator, the
        cache (indices and descriptors, on the CPU) and the query counter. Tensors and ints only (weights-only
        loadable)."""
        desc = self.candidate_desc.cpu() if self.candidate_desc is not None else None
        return {"generator": self.generator.get_state(), "candidate_indices": self.candidate_indices,
                "candidate_desc": desc, "queries_since_refresh": self.queries_since_refresh,
                "n_refreshes": self.n_refreshes}

    def load_state_dict(self, state: dict) -> None:
        """Restore :meth:`state_dict`'s output (the database and embed function stay this miner's own)."""
        idx = state["candidate_indices"]
        if idx is not None and len(idx) and int(idx.max()) >= len(self.db_xy):
            raise ValueError(f"the saved mining cache indexes {int(idx.max()) + 1} tiles but the database has "
                             f"{len(self.db_xy)}: the checkpoint was trained on another dataset")
        self.generator.set_state(state["generator"])
        self.candidate_indices = idx
        self.candidate_desc = state["candidate_desc"]
        self.queries_since_refresh = int(state["queries_since_refresh"])
        self.n_refreshes = int(state["n_refreshes"])
