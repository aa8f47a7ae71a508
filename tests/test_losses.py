"""MVMM, triplet and combined losses against independent loop implementations."""

from __future__ import annotations

import math

import pytest
import torch

from agplace.contract import GroundOutput, LossBatch
from agplace.losses import AGPlaceLoss, InfoNCELoss, MVMMLoss, TripletLoss, pairwise_distances


def _bce_logit(d: float, y: int) -> float:
    s = 1.0 / (1.0 + math.exp(-d))
    return -(y * math.log(s) + (1 - y) * math.log(1.0 - s))


def _ref_term(xs, xps, ys, yps, self_offset, pos=10.0, neg=25.0, exclude_self=True) -> float:
    """Eq. 13 with explicit loops: mean over labelled, non-self pairs; 0 without any."""
    total, count = 0.0, 0
    for i, (x, px) in enumerate(zip(xs, xps)):
        for j, (y, py) in enumerate(zip(ys, yps)):
            if exclude_self and self_offset is not None and j == self_offset + i:
                continue
            place = math.dist(px, py)
            if place < pos:
                label = 0
            elif place > neg:
                label = 1
            else:
                continue
            total += _bce_logit(math.dist(x, y), label)
            count += 1
    return total / count if count else 0.0


def _ref_mvmm(a, g, g2, g3, axy, gxy, weight=0.01, exclude_self=True) -> dict[str, float]:
    a, g, g2, g3 = (t.tolist() for t in (a, g, g2, g3))
    axy, gxy = axy.tolist(), gxy.tolist()
    out = {"aa": _ref_term(a, axy, a, axy, 0, exclude_self=exclude_self)}
    for key, x in (("g", g), ("g2d", g2), ("g3d", g3)):
        out[key] = _ref_term(x, gxy, a + x, axy + gxy, len(a), exclude_self=exclude_self)
    return {k: weight * v for k, v in out.items()}


def _example(dtype=torch.float64):
    """2 aerial + 2 ground descriptors; place distances 3 (positive), ~20 (band), 27-36 (negative)."""
    gen = torch.Generator().manual_seed(0)
    a, g, g2, g3 = (torch.randn(2, 4, generator=gen, dtype=dtype) for _ in range(4))
    axy = torch.tensor([[0.0, 0.0], [30.0, 0.0]], dtype=dtype)  # a0-a1: 30 m (negative)
    gxy = torch.tensor([[3.0, 0.0], [0.0, 20.0]], dtype=dtype)  # g0-a0 3 m, g1-a0 20 m (band), g0-g1 ~20.2 m
    return a, g, g2, g3, axy, gxy


def test_mvmm_matches_loop_reference_with_band():
    a, g, g2, g3, axy, gxy = _example()
    loss = MVMMLoss()
    terms = loss.terms(a, g, g2, g3, axy, gxy)
    ref = _ref_mvmm(a, g, g2, g3, axy, gxy)
    assert set(terms) == {"aa", "g", "g2d", "g3d"}
    for k in ref:
        assert terms[k].item() == pytest.approx(ref[k], abs=1e-6)
    assert loss(a, g, g2, g3, axy, gxy).item() == pytest.approx(sum(ref.values()), abs=1e-6)
    # the band pairs really are left out: the "g" term has g0-a0 (pos), g0-a1 (27 m, neg), g1-a1 (36 m, neg)
    d = pairwise_distances(g, torch.cat([a, g]))
    by_hand = (_bce_logit(d[0, 0].item(), 0) + _bce_logit(d[0, 1].item(), 1)
               + _bce_logit(d[1, 1].item(), 1)) / 3
    assert terms["g"].item() == pytest.approx(0.01 * by_hand, abs=1e-9)


def test_mvmm_official_self_pairs_option():
    a, g, g2, g3, axy, gxy = _example()
    terms = MVMMLoss(exclude_self_pairs=False).terms(a, g, g2, g3, axy, gxy)
    ref = _ref_mvmm(a, g, g2, g3, axy, gxy, exclude_self=False)
    for k in ref:
        assert terms[k].item() == pytest.approx(ref[k], abs=1e-6)


def test_moving_a_pair_inside_the_band_changes_nothing():
    a, g, g2, g3, axy, gxy = _example()
    loss = MVMMLoss()
    base = loss(a, g, g2, g3, axy, gxy)
    moved = gxy.clone()
    moved[1] = torch.tensor([0.0, 14.0])  # g1-a0 20 m -> 14 m, g1-g0 ~20.2 -> ~14.3 m, g1-a1 stays > 25 m
    assert math.dist(moved[1].tolist(), axy[1].tolist()) > 25.0
    assert loss(a, g, g2, g3, axy, moved).item() == pytest.approx(base.item(), abs=1e-12)
    moved[1] = torch.tensor([0.0, 5.0])  # now g1-a0 is a positive: the loss must change
    assert abs(loss(a, g, g2, g3, axy, moved).item() - base.item()) > 1e-6


def test_weight_scales_linearly():
    args = _example()
    one = MVMMLoss(weight=1.0)(*args)
    assert MVMMLoss(weight=0.01)(*args).item() == pytest.approx(0.01 * one.item(), rel=1e-12)
    assert MVMMLoss(weight=3.5)(*args).item() == pytest.approx(3.5 * one.item(), rel=1e-12)


def test_term_without_pairs_is_zero_not_nan():
    a, g, g2, g3, _, _ = _example()
    # every pair in the 10-25 m band, self pairs excluded -> no labelled pair anywhere
    axy = torch.tensor([[0.0, 0.0], [15.0, 0.0]], dtype=torch.float64)
    gxy = torch.tensor([[0.0, 15.0], [15.0, 15.0]], dtype=torch.float64)
    a, g = a.clone().requires_grad_(), g.clone().requires_grad_()
    loss = MVMMLoss()
    terms = loss.terms(a, g, g2, g3, axy, gxy)
    assert all(v.item() == 0.0 for v in terms.values())
    total = loss(a, g, g2, g3, axy, gxy)
    total.backward()
    assert total.item() == 0.0
    assert torch.isfinite(a.grad).all() and torch.isfinite(g.grad).all()
    # a single aerial tile and no ground frame: empty terms too
    empty = torch.zeros(0, 4, dtype=torch.float64)
    t = loss.terms(a[:1].detach(), empty, empty, empty, axy[:1], torch.zeros(0, 2, dtype=torch.float64))
    assert all(v.item() == 0.0 and not torch.isnan(v) for v in t.values())


def test_duplicate_descriptors_give_finite_gradients():
    torch.manual_seed(0)
    a = torch.nn.functional.normalize(torch.randn(3, 8), dim=1)
    a = torch.cat([a, a[:1]])  # the same tile mined twice
    g = a[:2].clone()  # ground descriptors equal to aerial ones
    a.requires_grad_()
    g.requires_grad_()
    g2 = g.detach().clone().requires_grad_()
    g3 = torch.zeros(2, 8, requires_grad=True)
    axy = torch.tensor([[0.0, 0.0], [40.0, 0.0], [80.0, 0.0], [0.0, 0.0]])
    gxy = torch.tensor([[0.0, 0.0], [40.0, 0.0]])
    total = MVMMLoss(exclude_self_pairs=False)(a, g, g2, g3, axy, gxy) + MVMMLoss()(a, g, g2, g3, axy, gxy)
    total.backward()
    assert torch.isfinite(total)
    for t in (a, g, g2, g3):
        assert torch.isfinite(t.grad).all()


def test_mvmm_gradcheck_float64():
    gen = torch.Generator().manual_seed(1)
    a, g, g2, g3 = (
        torch.randn(2, 3, generator=gen, dtype=torch.float64, requires_grad=True) for _ in range(4)
    )
    axy = torch.tensor([[0.0, 0.0], [30.0, 0.0]], dtype=torch.float64)
    gxy = torch.tensor([[3.0, 0.0], [0.0, 40.0]], dtype=torch.float64)
    loss = MVMMLoss(weight=1.0)
    assert torch.autograd.gradcheck(lambda *t: loss(*t, axy, gxy), (a, g, g2, g3))


def test_mvmm_shape_errors_name_the_argument():
    a, g, g2, g3, axy, gxy = _example()
    loss = MVMMLoss()
    with pytest.raises(ValueError, match="ground_2d"):
        loss(a, g, g2[:, :3], g3, axy, gxy)
    with pytest.raises(ValueError, match="ground_3d"):
        loss(a, g, g2, g3[:1], axy, gxy)
    with pytest.raises(ValueError, match="aerial_xy"):
        loss(a, g, g2, g3, axy[:1], gxy)
    with pytest.raises(ValueError, match="ground_xy"):
        loss(a, g, g2, g3, axy, gxy[:, :1])
    with pytest.raises(ValueError, match="pos_threshold"):
        MVMMLoss(pos_threshold=30.0, neg_threshold=25.0)


def test_triplet_hand_computed():
    q = torch.tensor([[0.0, 0.0]])
    p = torch.tensor([[0.3, 0.4]])  # d = 0.5
    n = torch.tensor([[[0.0, 0.45], [1.0, 0.0], [0.0, 0.55]]])  # d = 0.45, 1.0, 0.55
    # relu(0.5 - 0.45 + 0.1) = 0.15, relu(0.5 - 1 + 0.1) = 0, relu(0.5 - 0.55 + 0.1) = 0.05 -> mean 0.2 / 3
    assert TripletLoss(margin=0.1)(q, p, n).item() == pytest.approx(0.2 / 3, abs=1e-6)


def test_triplet_mean_over_all_triplets_and_zero_when_easy():
    gen = torch.Generator().manual_seed(0)
    q, p = torch.randn(3, 5, generator=gen), torch.randn(3, 5, generator=gen)
    n = torch.randn(3, 4, 5, generator=gen)
    ref = sum(
        max(math.dist(q[i].tolist(), p[i].tolist()) - math.dist(q[i].tolist(), n[i, k].tolist()) + 0.1, 0.0)
        for i in range(3)
        for k in range(4)
    ) / 12
    assert TripletLoss()(q, p, n).item() == pytest.approx(ref, abs=1e-5)
    far = q.unsqueeze(1) + 10.0  # every negative farther than positive + margin
    assert TripletLoss()(q, q + 0.01, far.expand(3, 4, 5)).item() == 0.0


def test_triplet_finite_gradient_at_zero_distance_and_shape_errors():
    q = torch.randn(2, 4, requires_grad=True)
    loss = TripletLoss()(q, q, q.unsqueeze(1).expand(2, 3, 4))
    loss.backward()
    assert loss.item() == pytest.approx(0.1, abs=1e-5)
    assert torch.isfinite(q.grad).all()
    with pytest.raises(ValueError, match="negatives"):
        TripletLoss()(q, q, q)
    with pytest.raises(ValueError, match="positive"):
        TripletLoss()(q, q[:1], q.unsqueeze(1))


def test_agplace_loss_combines_injected_components():
    gen = torch.Generator().manual_seed(2)
    b, k, c = 3, 2, 6
    g, g2, g3, pos = (torch.randn(b, c, generator=gen) for _ in range(4))
    negs = torch.randn(b, k, c, generator=gen)
    gxy = torch.tensor([[0.0, 0.0], [100.0, 0.0], [200.0, 0.0]])
    pos_xy = gxy + 2.0
    negs_xy = torch.stack([gxy + 60.0, gxy - 60.0], 1)
    mvmm, triplet = MVMMLoss(), TripletLoss()
    out = AGPlaceLoss(mvmm, triplet, alpha=2.0)(
        LossBatch(GroundOutput(g, g2, g3), gxy, pos, negs, negs_xy, positive_xy=pos_xy))
    aerial = torch.cat([pos.unsqueeze(1), negs], 1).reshape(-1, c)
    exp_mvmm = mvmm(aerial, g, g2, g3, torch.cat([pos_xy.unsqueeze(1), negs_xy], 1).reshape(-1, 2), gxy)
    exp_trip = triplet(g, pos, negs)
    assert out["mvmm"].item() == pytest.approx(exp_mvmm.item(), abs=1e-6)
    assert out["triplet"].item() == pytest.approx(exp_trip.item(), abs=1e-6)
    assert out["loss"].item() == pytest.approx(2.0 * exp_mvmm.item() + exp_trip.item(), abs=1e-6)
    parts = sum(out[f"mvmm_{t}"].item() for t in MVMMLoss.TERMS)
    assert parts == pytest.approx(out["mvmm"].item(), abs=1e-7)
    with pytest.raises(ValueError, match="negatives_xy"):
        AGPlaceLoss(mvmm, triplet)(LossBatch(GroundOutput(g, g2, g3), gxy, pos, negs, negs_xy[:, :1]))


def test_official_formulation_parity_at_batch_size():
    """exclude_self_pairs=False equals the official recipe: cdist, label matrix, masked BCEWithLogitsLoss."""
    gen = torch.Generator().manual_seed(3)
    b, k, c = 16, 10, 256
    norm = torch.nn.functional.normalize
    g, g2, g3 = (norm(torch.randn(b, c, generator=gen), dim=1) for _ in range(3))
    a = norm(torch.randn(b * (k + 1), c, generator=gen), dim=1)
    gxy = torch.rand(b, 2, generator=gen, dtype=torch.float64) * 200
    jitter = torch.rand(b, 2, generator=gen, dtype=torch.float64) * 8
    axy = torch.cat([gxy + jitter, torch.rand(b * k, 2, generator=gen, dtype=torch.float64) * 200])

    def official(x, y, pxy, qxy):
        place = torch.cdist(pxy, qxy)
        label = torch.full_like(place, -1.0)
        label[place < 10] = 0
        label[place > 25] = 1
        m = label != -1
        return torch.nn.BCEWithLogitsLoss()(torch.cdist(x, y)[m], label[m].float())

    union_xy = torch.cat([axy, gxy])
    expect = 0.01 * (
        official(a, a, axy, axy)
        + sum(official(x, torch.cat([a, x]), gxy, union_xy) for x in (g, g2, g3))
    )
    got = MVMMLoss(exclude_self_pairs=False)(a, g, g2, g3, axy, gxy)
    assert got.item() == pytest.approx(expect.item(), abs=1e-6)


def _ref_infonce(g, gxy, a, axy, temperature=0.1, smoothing=0.1, radius=25.0) -> float:
    """Symmetric InfoNCE with explicit loops; masked entries (near, not the target) leave the softmax."""
    def ce(anchors, anchors_xy, cands, cands_xy):
        total = 0.0
        for i, (x, px) in enumerate(zip(anchors, anchors_xy)):
            keep = [j for j, py in enumerate(cands_xy) if j == i or math.dist(px, py) >= radius]
            logits = [sum(u * v for u, v in zip(x, cands[j])) / temperature for j in keep]
            m = max(logits)
            lse = m + math.log(sum(math.exp(v - m) for v in logits))
            logp = [v - lse for v in logits]
            nll = -logp[keep.index(i)]
            total += (1 - smoothing) * nll + smoothing * (-sum(logp) / len(logp))
        return total / len(anchors)

    g = torch.nn.functional.normalize(g, dim=1).tolist()
    a = torch.nn.functional.normalize(a, dim=1).tolist()
    b = len(g)
    return 0.5 * (ce(g, gxy.tolist(), a, axy.tolist()) + ce(a[:b], axy[:b].tolist(), g, gxy.tolist()))


def test_infonce_matches_loop_reference_and_masks_near_entries():
    from agplace.losses import InfoNCELoss

    gen = torch.Generator().manual_seed(3)
    g, a = torch.randn(3, 5, generator=gen, dtype=torch.float64), torch.randn(5, 5, generator=gen, dtype=torch.float64)
    gxy = torch.tensor([[0.0, 0.0], [40.0, 0.0], [80.0, 0.0]], dtype=torch.float64)
    # aerial rows 0-2: the positives; row 3 lies 5 m from query 0 (masked for it), row 4 far from all
    axy = torch.cat([gxy, torch.tensor([[5.0, 0.0], [200.0, 0.0]], dtype=torch.float64)])
    loss = InfoNCELoss(temperature=0.1, label_smoothing=0.1)
    assert loss(g, gxy, a, axy).item() == pytest.approx(_ref_infonce(g, gxy, a, axy), rel=1e-9)
    # moving the masked tile changes nothing for query 0 as long as it stays within 25 m
    axy2 = axy.clone()
    axy2[3, 0] = -10.0  # still within 25 m of query 0 only
    assert loss(g, gxy, a, axy2).item() == pytest.approx(loss(g, gxy, a, axy).item(), rel=1e-12)
    # a perfect match of every query to its positive gives a lower loss than a shuffled one
    perfect = torch.nn.functional.normalize(torch.eye(5, dtype=torch.float64), dim=1)
    assert loss(perfect[:3], gxy, perfect, axy) < loss(perfect[[1, 2, 0]], gxy, perfect, axy)


def test_agplace_loss_adds_contrastive_term_with_its_weight():
    from agplace.losses import InfoNCELoss

    gen = torch.Generator().manual_seed(4)
    b, k, c = 3, 2, 6
    g, g2, g3, pos = (torch.randn(b, c, generator=gen) for _ in range(4))
    neg = torch.randn(b, k, c, generator=gen)
    xy = torch.tensor([[0.0, 0.0], [50.0, 0.0], [100.0, 0.0]], dtype=torch.float64)
    neg_xy = xy[:, None, :] + torch.tensor([300.0, 300.0], dtype=torch.float64)
    neg_xy = neg_xy.expand(b, k, 2).clone()
    batch = LossBatch(GroundOutput(g, g2, g3), xy, pos, neg, neg_xy)
    plain = AGPlaceLoss(MVMMLoss(), TripletLoss())(batch)
    full = AGPlaceLoss(MVMMLoss(), TripletLoss(), contrastive=InfoNCELoss(), beta=0.5)(batch)
    assert "contrastive" not in plain and full["contrastive"] > 0
    expected = InfoNCELoss()(g, xy, torch.cat([pos, neg.reshape(-1, c)]), torch.cat([xy, neg_xy.reshape(-1, 2)]))
    assert full["contrastive"].item() == pytest.approx(expected.item(), rel=1e-6)
    assert full["loss"].item() == pytest.approx(plain["loss"].item() + 0.5 * expected.item(), rel=1e-6)


def test_every_contrastive_loss_places_the_positives_at_their_tiles():
    """One rule for the positives' positions: AGPlaceLoss's contrastive term and Sample4GeoLoss both read
    ``positive_xy`` (the positive tile's centre), which differs from the query's position when training cuts
    the tile off its centre. Moved 80 m, each positive lies 20 m from the next query, inside its band."""
    from agplace.losses import Sample4GeoLoss, batch_pool, contrastive_candidates

    gen = torch.Generator().manual_seed(4)
    b, k, c = 3, 2, 8
    norm = torch.nn.functional.normalize
    g, pos = (norm(torch.randn(b, c, generator=gen), dim=1) for _ in range(2))
    negs = norm(torch.randn(b, k, c, generator=gen), dim=2)
    gxy = torch.tensor([[0.0, 0.0], [100.0, 0.0], [200.0, 0.0]], dtype=torch.float64)
    negs_xy = torch.stack([gxy + 300.0, gxy - 300.0], 1)
    nce = InfoNCELoss()

    def batch(pos_xy):
        return LossBatch(GroundOutput(g), gxy, pos, negs, negs_xy, positive_xy=pos_xy)

    for pos_xy in (gxy, gxy + torch.tensor([[80.0, 0.0]], dtype=torch.float64)):
        cand, cand_xy = contrastive_candidates(pos, pos_xy, *batch_pool(batch(pos_xy)))
        expected = nce(g, gxy, cand, cand_xy)
        assert torch.equal(cand_xy[:b], pos_xy) and cand.shape == (b + b * k, c)
        torch.testing.assert_close(Sample4GeoLoss(nce)(batch(pos_xy))["contrastive"], expected)
        out = AGPlaceLoss(MVMMLoss(), TripletLoss(), contrastive=nce)(batch(pos_xy))
        torch.testing.assert_close(out["contrastive"], expected)
    moved = Sample4GeoLoss(nce)(batch(gxy + torch.tensor([[80.0, 0.0]], dtype=torch.float64)))["loss"]
    assert not torch.isclose(moved, Sample4GeoLoss(nce)(batch(gxy))["loss"])
