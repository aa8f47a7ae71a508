"""Training losses: AGPlace's multi-view multi-modal (MVMM) loss plus triplet (:class:`AGPlaceLoss`), a plain
triplet loss (:class:`PlainTripletLoss`, MinkLoc++) and a symmetric InfoNCE (:class:`Sample4GeoLoss`). Each
takes one :class:`agplace.contract.LossBatch` and returns {"loss": total, <term>: value, ...}.

The paper (AGPlace, multi-modal aerial-ground place recognition, CVPR 2025), section 3.5: eq. 13 is a
binary cross-entropy over descriptor pairs whose logit is the Euclidean descriptor distance (label 0 for a
pair of places closer than 10 m, 1 for one farther than 25 m), eq. 14 sums it over four domain pairings,
eq. 15 is a hard-negative triplet loss, eq. 16 combines them as ``alpha * L_MVMM + L_triplet``. Numbers
follow the official implementation (docs/architecture.md section 3): pairs between 10 m and 25 m are left
out, each MVMM term is weighted 0.01, the triplet margin is 0.1.

Positions are metric (UTM easting/northing or any local metric frame). Pass them as float64 or as local
coordinates: float32 UTM northings (~5e6 m) only resolve to about 0.5 m.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from .contract import LossBatch

__all__ = ["AGPlaceLoss", "InfoNCELoss", "MVMMLoss", "PlainTripletLoss", "Sample4GeoLoss", "TripletLoss",
           "pairwise_distances", "row_distances"]

_DEFAULT_EPS = 1e-12


def _check_matrix(name: str, t: Tensor, cols: int | None = None) -> None:
    if not isinstance(t, Tensor):
        raise TypeError(f"{name} must be a torch.Tensor, got {type(t).__name__}")
    if t.dim() != 2 or (cols is not None and t.shape[1] != cols):
        want = f"[N, {cols}]" if cols is not None else "[N, C]"
        raise ValueError(f"{name} must have shape {want}, got {list(t.shape)}")


def pairwise_distances(x: Tensor, y: Tensor, eps: float = _DEFAULT_EPS) -> Tensor:
    """Euclidean distances between the rows of ``x`` [N, C] and ``y`` [M, C] -> [N, M].

    Computed as sqrt(max(|x|^2 + |y|^2 - 2 x.y, eps)) so that a pair of identical descriptors (distance 0,
    where sqrt has an infinite derivative) gets a finite gradient; distances below sqrt(eps) read as
    sqrt(eps).
    """
    d2 = (x * x).sum(1, keepdim=True) + (y * y).sum(1).unsqueeze(0) - 2.0 * (x @ y.transpose(0, 1))
    return d2.clamp(min=eps).sqrt()


def row_distances(x: Tensor, y: Tensor, eps: float = _DEFAULT_EPS) -> Tensor:
    """Euclidean distance between matching rows, ``x`` and ``y`` [..., C] -> [...], safe gradient at 0."""
    return (x - y).pow(2).sum(-1).clamp(min=eps).sqrt()


class MVMMLoss(nn.Module):
    """Multi-view multi-modal loss (paper eq. 13-14), weighted as the official code does.

    Eq. 14 sums four domain-distance terms L(X, Y) (eq. 13)::

        "aa":  L(D_A,   D_A)             X = aerial      Y = aerial
        "g":   L(D_G,   D_A u D_G)       X = ground      Y = cat(aerial, ground)
        "g2d": L(D_G2D, D_A u D_G2D)     X = ground_2d   Y = cat(aerial, ground_2d)
        "g3d": L(D_G3D, D_A u D_G3D)     X = ground_3d   Y = cat(aerial, ground_3d)

    where "u" is the concatenation of descriptors together with their positions. A term's pairs are all
    ordered pairs (x_i in X, y_j in Y) whose place distance |p_i - p_j| is below ``pos_threshold`` (target 0)
    or above ``neg_threshold`` (target 1); pairs in the band [pos_threshold, neg_threshold] are left out, as
    are (with ``exclude_self_pairs``) the pairs of a descriptor with itself: (a_i, a_i) in "aa" and
    (g_i, g_i) in the ground terms. A self pair always has distance 0 and target 0, so it adds the constant
    log 2 and no gradient; leaving it out makes a term the mean over informative pairs only.
    ``exclude_self_pairs=False`` reproduces the official code, which keeps them. Identical descriptors at
    different indices (the same tile mined twice) are ordinary pairs.

    Each term is the mean of ``binary_cross_entropy_with_logits(|x_i - y_j|, target)`` over its pairs (eq. 13
    normalises by |X||Y|; the official code, and this class, by the number of labelled pairs, so the left-out
    band does not shrink the loss), times ``weight``. A term without any pair is 0 (with zero, finite
    gradients), never NaN.

    Args:
        pos_threshold: metres; pairs closer than this are positives (official: 10).
        neg_threshold: metres; pairs farther than this are negatives (official: 25).
        weight: factor on each of the four terms (official: 0.01).
        exclude_self_pairs: drop each descriptor's pair with itself (see above).
        eps: floor of the squared distance before the square root.
    """

    TERMS: tuple[str, ...] = ("aa", "g", "g2d", "g3d")

    def __init__(
        self,
        pos_threshold: float = 10.0,
        neg_threshold: float = 25.0,
        weight: float = 0.01,
        exclude_self_pairs: bool = True,
        eps: float = _DEFAULT_EPS,
    ) -> None:
        super().__init__()
        if not 0.0 <= pos_threshold <= neg_threshold:
            raise ValueError(
                f"need 0 <= pos_threshold <= neg_threshold, got pos_threshold={pos_threshold}, "
                f"neg_threshold={neg_threshold}"
            )
        if eps <= 0.0:
            raise ValueError(f"eps must be positive, got {eps}")
        self.pos_threshold = float(pos_threshold)
        self.neg_threshold = float(neg_threshold)
        self.weight = float(weight)
        self.exclude_self_pairs = bool(exclude_self_pairs)
        self.eps = float(eps)

    def extra_repr(self) -> str:
        return (
            f"pos_threshold={self.pos_threshold}, neg_threshold={self.neg_threshold}, weight={self.weight}, "
            f"exclude_self_pairs={self.exclude_self_pairs}"
        )

    def domain_loss(
        self, x: Tensor, x_xy: Tensor, y: Tensor, y_xy: Tensor, self_offset: int | None
    ) -> Tensor:
        """Unweighted eq. 13 between ``x`` [N, C] at ``x_xy`` [N, 2] and ``y`` [M, C] at ``y_xy`` [M, 2].

        ``self_offset``: when row i of ``x`` is row ``self_offset + i`` of ``y`` (the same descriptor), that
        pair is a self pair; ``None`` when the sets share no descriptor. Returns a 0-d tensor.
        """
        logits = pairwise_distances(x, y, self.eps)  # [N, M]
        place = torch.cdist(x_xy.to(torch.float64), y_xy.to(device=x_xy.device, dtype=torch.float64))
        place = place.to(logits.device)
        positive = place < self.pos_threshold
        negative = place > self.neg_threshold
        valid = positive | negative
        if self.exclude_self_pairs and self_offset is not None:
            n = x.shape[0]
            rows = torch.arange(n, device=logits.device)
            valid[rows, rows + self_offset] = False
        target = negative.to(logits.dtype)
        bce = F.binary_cross_entropy_with_logits(logits, target, reduction="none")
        mask = valid.to(logits.dtype)
        # An empty term: 0/1 = 0, and the gradient is mask * finite = 0.
        return (bce * mask).sum() / mask.sum().clamp(min=1.0)

    def terms(
        self,
        aerial: Tensor,
        ground: Tensor,
        ground_2d: Tensor | None,
        ground_3d: Tensor | None,
        aerial_xy: Tensor,
        ground_xy: Tensor,
    ) -> dict[str, Tensor]:
        """The four weighted terms {"aa", "g", "g2d", "g3d"} (0-d tensors); their sum is :meth:`forward`.

        Args:
            aerial: [Na, C] aerial descriptors of the batch (positives and mined negatives).
            ground: [Ng, C] final ground descriptors e_G.
            ground_2d: [Ng, C] ground image-branch vectors, or None for a model without them (no "g2d").
            ground_3d: [Ng, C] ground voxel-branch vectors, or None (no "g3d").
            aerial_xy: [Na, 2] metric positions of the aerial tiles (tile centres).
            ground_xy: [Ng, 2] metric positions of the ground queries.
        """
        _check_matrix("aerial", aerial)
        c = aerial.shape[1]
        _check_matrix("ground", ground, c)
        n_g = ground.shape[0]
        for name, t in (("ground_2d", ground_2d), ("ground_3d", ground_3d)):
            if t is None:
                continue
            _check_matrix(name, t, c)
            if t.shape[0] != n_g:
                raise ValueError(f"{name} must have shape [{n_g}, {c}] like ground, got {list(t.shape)}")
        _check_matrix("aerial_xy", aerial_xy, 2)
        _check_matrix("ground_xy", ground_xy, 2)
        if aerial_xy.shape[0] != aerial.shape[0]:
            raise ValueError(f"aerial_xy must have shape [{aerial.shape[0]}, 2], got {list(aerial_xy.shape)}")
        if ground_xy.shape[0] != n_g:
            raise ValueError(f"ground_xy must have shape [{n_g}, 2], got {list(ground_xy.shape)}")

        n_a = aerial.shape[0]
        ground_xy = ground_xy.to(aerial_xy.device)
        union_xy = torch.cat([aerial_xy.to(torch.float64), ground_xy.to(torch.float64)], 0)
        out = {"aa": self.domain_loss(aerial, aerial_xy, aerial, aerial_xy, self_offset=0)}
        for key, g in (("g", ground), ("g2d", ground_2d), ("g3d", ground_3d)):
            if g is None:
                continue
            union = torch.cat([aerial, g], 0)
            out[key] = self.domain_loss(g, ground_xy, union, union_xy, self_offset=n_a)
        return {k: v * self.weight for k, v in out.items()}

    def forward(
        self,
        aerial: Tensor,
        ground: Tensor,
        ground_2d: Tensor | None,
        ground_3d: Tensor | None,
        aerial_xy: Tensor,
        ground_xy: Tensor,
    ) -> Tensor:
        """Eq. 14 with each term weighted: the sum of :meth:`terms` (same arguments), a 0-d tensor."""
        terms = self.terms(aerial, ground, ground_2d, ground_3d, aerial_xy, ground_xy)
        return torch.stack(list(terms.values())).sum()


class TripletLoss(nn.Module):
    """Triplet loss over hard negatives (paper eq. 15), averaged the official way.

    ``mean over all B*K triplets of relu(|q - p| - |q - n_k| + margin)`` with Euclidean distances: the
    official code sums ``TripletMarginLoss(reduction="sum")`` over the triplets and divides by
    batch size x negatives per query. Descriptors are usually L2-normalised by the models; the loss does
    not assume it.

    Args:
        margin: the margin m (official: 0.1).
        eps: floor of the squared distance before the square root (finite gradient at distance 0).
    """

    def __init__(self, margin: float = 0.1, eps: float = _DEFAULT_EPS) -> None:
        super().__init__()
        if margin < 0.0:
            raise ValueError(f"margin must be >= 0, got {margin}")
        self.margin = float(margin)
        self.eps = float(eps)

    def extra_repr(self) -> str:
        return f"margin={self.margin}"

    def forward(self, query: Tensor, positive: Tensor, negatives: Tensor) -> Tensor:
        """``query`` [B, C], ``positive`` [B, C], ``negatives`` [B, K, C] -> 0-d tensor (0 when K == 0)."""
        _check_matrix("query", query)
        b, c = query.shape
        if positive.shape != query.shape:
            raise ValueError(
                f"positive must have shape {list(query.shape)} like query, got {list(positive.shape)}"
            )
        if negatives.dim() != 3 or negatives.shape[0] != b or negatives.shape[2] != c:
            raise ValueError(f"negatives must have shape [{b}, K, {c}], got {list(negatives.shape)}")
        d_pos = row_distances(query, positive, self.eps)  # [B]
        d_neg = row_distances(query.unsqueeze(1), negatives, self.eps)  # [B, K]
        hinge = F.relu(d_pos.unsqueeze(1) - d_neg + self.margin)
        if hinge.numel() == 0:
            return hinge.sum()
        return hinge.mean()


class InfoNCELoss(nn.Module):
    """Symmetric InfoNCE between ground queries and aerial tiles (Sample4Geo style), with label smoothing.

    Ground -> aerial: query i's logits are its cosine similarities to every aerial descriptor of the batch
    (each query's positive and the mined negatives) over ``temperature``; the target is its own positive.
    Aerial -> ground: positive i's logits over the batch's ground descriptors, target query i. Entries
    closer than ``exclusion_radius`` metres to the anchor, other than the target, are neither positive nor
    negative (masked out): consecutive frames a few metres apart show nearly the same place. Unlike a
    hinge, every negative keeps a gradient in proportion to how close it is, so the batch's other places
    push each other apart from the first step; the triplet's mined negatives alone leave most of the
    batch without a gradient once they are beaten by the margin.

    Args:
        temperature: softmax temperature on cosine similarities (0.1).
        label_smoothing: as in ``F.cross_entropy`` (0.1, Sample4Geo's value).
        exclusion_radius: metres; the masked band around each anchor (25, the negatives' threshold).
    """

    def __init__(self, temperature: float = 0.1, label_smoothing: float = 0.1, exclusion_radius: float = 25.0) -> None:
        super().__init__()
        if not temperature > 0:
            raise ValueError(f"temperature must be positive, got {temperature}")
        if not 0.0 <= label_smoothing < 1.0:
            raise ValueError(f"label_smoothing must lie in [0, 1), got {label_smoothing}")
        self.temperature = float(temperature)
        self.label_smoothing = float(label_smoothing)
        self.exclusion_radius = float(exclusion_radius)

    def extra_repr(self) -> str:
        return (f"temperature={self.temperature}, label_smoothing={self.label_smoothing}, "
                f"exclusion_radius={self.exclusion_radius}")

    def _ce(self, logits: Tensor, near: Tensor) -> Tensor:
        """logits [N, M] with targets 0..N-1 on the diagonal; ``near`` [N, M] marks masked entries."""
        n = logits.shape[0]
        target = torch.arange(n, device=logits.device)
        near = near.clone()
        near[target, target] = False
        logits = logits.masked_fill(near, float("-inf"))
        if self.label_smoothing == 0.0:
            return F.cross_entropy(logits, target)
        # label smoothing spread over the unmasked entries only (F.cross_entropy would put mass on -inf)
        logp = F.log_softmax(logits, dim=1)
        valid = ~near
        n_valid = valid.sum(1).to(logp.dtype)
        smooth = -(logp.masked_fill(~valid, 0.0).sum(1)) / n_valid
        nll = -logp[target, target]
        return ((1.0 - self.label_smoothing) * nll + self.label_smoothing * smooth).mean()

    def forward(self, ground: Tensor, ground_xy: Tensor, aerial: Tensor, aerial_xy: Tensor) -> Tensor:
        """ground [B, C] at ground_xy [B, 2]; aerial [M >= B, C] at aerial_xy [M, 2], whose first B rows are
        the queries' positives -> 0-d tensor."""
        _check_matrix("ground", ground)
        _check_matrix("aerial", aerial, ground.shape[1])
        b = ground.shape[0]
        if aerial.shape[0] < b:
            raise ValueError(f"aerial must hold the {b} positives first, got {aerial.shape[0]} rows")
        g, a = F.normalize(ground, dim=-1), F.normalize(aerial, dim=-1)
        gxy = ground_xy.to(torch.float64)
        axy = aerial_xy.to(device=gxy.device, dtype=torch.float64)
        near_ga = (torch.cdist(gxy, axy) < self.exclusion_radius).to(g.device)  # [B, M]
        near_ag = (torch.cdist(axy[:b], gxy) < self.exclusion_radius).to(g.device)  # [B, B]
        g2a = self._ce(g @ a.T / self.temperature, near_ga)
        a2g = self._ce(a[:b] @ g.T / self.temperature, near_ag)
        return 0.5 * (g2a + a2g)


class AGPlaceLoss(nn.Module):
    """AGPlace's training loss, eq. 16: ``alpha * MVMM + triplet`` from injected components.

    The aerial set of the MVMM loss is the batch's aerial tiles: each query's positive followed by its mined
    negatives (as in the official code), with their positions.

    Args:
        mvmm: the MVMM loss (its ``weight`` is the per-term 0.01).
        triplet: the triplet loss.
        alpha: factor on the MVMM loss (eq. 16's alpha).
        contrastive: an optional :class:`InfoNCELoss` over the batch's ground and aerial descriptors, added
            with weight ``beta`` (not in the paper; the demo recipe uses it, see configs/synthtown.yaml).
        beta: factor on the contrastive term.
        modal_beta: factor on the same contrastive term applied to each modal embedding (e'_2D, e'_3D) in
            place of the descriptor, the InfoNCE counterpart of the MVMM's D_G2D and D_G3D terms (0: off).
    """

    def __init__(self, mvmm: MVMMLoss, triplet: TripletLoss, alpha: float = 1.0,
                 contrastive: InfoNCELoss | None = None, beta: float = 1.0, modal_beta: float = 0.0) -> None:
        super().__init__()
        self.mvmm = mvmm
        self.triplet = triplet
        self.alpha = float(alpha)
        self.contrastive = contrastive
        self.beta = float(beta)
        self.modal_beta = float(modal_beta)

    def extra_repr(self) -> str:
        return f"alpha={self.alpha}, beta={self.beta}, modal_beta={self.modal_beta}"

    @property
    def triplet_margin(self) -> float:
        """The triplet term's margin, for the diagnostics (agplace.contract.TripletMargin)."""
        return self.triplet.margin

    def forward(self, batch: LossBatch) -> dict[str, Tensor]:
        """Total loss and its parts for one :class:`~agplace.contract.LossBatch`.

        The ground model's ``emb_2d`` / ``emb_3d`` feed the MVMM's D_G2D / D_G3D terms (and, with
        ``modal_beta``, the modal contrastive terms); a model without them simply has no such terms. The
        contrastive term's candidates are the positives and ``batch.pool`` (default: the negatives,
        flattened).

        Returns:
            {"loss", "mvmm", "triplet", "mvmm_aa", "mvmm_g", "mvmm_g2d", "mvmm_g3d"} (+ "contrastive" when
            configured, and "contrastive_2d", "contrastive_3d" with ``modal_beta``): 0-d tensors, the MVMM
            terms already weighted (they sum to "mvmm"; "loss" = alpha * "mvmm" + "triplet" + beta *
            "contrastive").
        """
        g = batch.ground
        ground, ground_2d, ground_3d, ground_xy = g.descriptor, g.emb_2d, g.emb_3d, batch.ground_xy
        positive, positive_xy, negatives, negatives_xy = batch.positive, batch.positive_xy, batch.negatives, \
            batch.negatives_xy
        b, k, c = check_loss_batch(batch)
        aerial = torch.cat([positive.unsqueeze(1), negatives], 1).reshape(b * (k + 1), c)
        pos_xy = positive_xy.to(torch.float64).unsqueeze(1)
        aerial_xy = torch.cat([pos_xy, negatives_xy.to(pos_xy.device, torch.float64)], 1)
        aerial_xy = aerial_xy.reshape(b * (k + 1), 2)
        terms = self.mvmm.terms(aerial, ground, ground_2d, ground_3d, aerial_xy, ground_xy)
        mvmm = torch.stack(list(terms.values())).sum()
        triplet = self.triplet(ground, positive, negatives)
        out = {"loss": self.alpha * mvmm + triplet, "mvmm": mvmm, "triplet": triplet}
        out.update({f"mvmm_{key}": value for key, value in terms.items()})
        if self.contrastive is not None:
            cand, cand_xy = contrastive_candidates(positive, positive_xy, *batch_pool(batch))
            nce = self.contrastive(ground, ground_xy, cand, cand_xy)
            out["contrastive"] = nce
            out["loss"] = out["loss"] + self.beta * nce
            if self.modal_beta:
                for key, emb in (("contrastive_2d", ground_2d), ("contrastive_3d", ground_3d)):
                    if emb is None:
                        continue
                    out[key] = self.contrastive(emb, ground_xy, cand, cand_xy)
                    out["loss"] = out["loss"] + self.modal_beta * out[key]
        return out


def check_loss_batch(batch: LossBatch) -> tuple[int, int, int]:
    """(B, K, C) of a batch whose positives are [B, C] at [B, 2] positions and whose negatives are
    [B, K, C] at [B, K, 2]; ValueError naming the field otherwise."""
    _check_matrix("positive", batch.positive)
    b, c = batch.positive.shape
    if batch.negatives.dim() != 3 or batch.negatives.shape[0] != b or batch.negatives.shape[2] != c:
        raise ValueError(f"negatives must have shape [{b}, K, {c}], got {list(batch.negatives.shape)}")
    k = batch.negatives.shape[1]
    if batch.positive_xy.shape != (b, 2):
        raise ValueError(f"positive_xy must have shape [{b}, 2], got {list(batch.positive_xy.shape)}")
    if batch.negatives_xy.shape != (b, k, 2):
        raise ValueError(f"negatives_xy must have shape [{b}, {k}, 2], got {list(batch.negatives_xy.shape)}")
    return b, k, c


def batch_pool(batch: LossBatch) -> tuple[Tensor, Tensor]:
    """The in-batch contrastive candidates besides the positives: ``batch.pool`` [U, C] at ``pool_xy``
    [U, 2], by default the negatives flattened ([B * K, C] at [B * K, 2])."""
    if batch.pool is None:
        b, k, c = batch.negatives.shape
        return batch.negatives.reshape(b * k, c), batch.negatives_xy.reshape(b * k, 2)
    if batch.pool_xy is None or batch.pool_xy.shape != (batch.pool.shape[0], 2):
        raise ValueError("pool_xy must give the [U, 2] positions of pool's U descriptors")
    return batch.pool, batch.pool_xy


def contrastive_candidates(positive: Tensor, positive_xy: Tensor, pool: Tensor,
                           pool_xy: Tensor) -> tuple[Tensor, Tensor]:
    """The candidates of an in-batch contrastive term: the B positives first (row i is query i's, as
    :class:`InfoNCELoss` reads them), then the pool: ([B + U, C], [B + U, 2] float64 positions). Every loss
    places a positive at its tile's centre (``LossBatch.positive_xy``), not at its query's position: the two
    differ when training cuts the positive off the query's centre (``data.train_offset``)."""
    xy = positive_xy.to(torch.float64)
    return torch.cat([positive, pool]), torch.cat([xy, pool_xy.to(xy.device, torch.float64)])


class PlainTripletLoss(nn.Module):
    """MinkLoc++-style training: the triplet loss on the descriptor alone, {"loss", "triplet"}.

    Reads only ``descriptor``, so it trains any ground model (late fusion, a single modality)."""

    def __init__(self, triplet: TripletLoss | None = None) -> None:
        super().__init__()
        self.triplet = triplet if triplet is not None else TripletLoss()

    @property
    def triplet_margin(self) -> float:
        """The triplet's margin, for the diagnostics (agplace.contract.TripletMargin)."""
        return self.triplet.margin

    def forward(self, batch: LossBatch) -> dict[str, Tensor]:
        check_loss_batch(batch)
        triplet = self.triplet(batch.ground.descriptor, batch.positive, batch.negatives)
        return {"loss": triplet, "triplet": triplet}


class Sample4GeoLoss(nn.Module):
    """Sample4Geo-style training: the symmetric InfoNCE with label smoothing of :class:`InfoNCELoss` over the
    batch's positives and its mined negatives (``batch.pool``; default: the negatives, flattened),
    {"loss", "contrastive"}. Reads only ``descriptor``."""

    def __init__(self, contrastive: InfoNCELoss | None = None) -> None:
        super().__init__()
        self.contrastive = contrastive if contrastive is not None else InfoNCELoss()

    def forward(self, batch: LossBatch) -> dict[str, Tensor]:
        check_loss_batch(batch)
        cand, cand_xy = contrastive_candidates(batch.positive, batch.positive_xy, *batch_pool(batch))
        nce = self.contrastive(batch.ground.descriptor, batch.ground_xy, cand, cand_xy)
        return {"loss": nce, "contrastive": nce}
