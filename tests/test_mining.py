"""Hard-negative mining from a refreshed cache."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from agplace.mining import HardNegativeMiner


def _random_walk(n: int, seed: int, step: float = 4.0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    ang = np.cumsum(rng.normal(0.0, 0.4, n))
    steps = step * np.stack([np.cos(ang), np.sin(ang)], 1)
    return np.cumsum(steps, 0)


class _Embed:
    """A fixed random descriptor per database tile; counts its calls."""

    def __init__(self, n: int, c: int = 8, seed: int = 0) -> None:
        self.table = torch.randn(n, c, generator=torch.Generator().manual_seed(seed))
        self.calls = 0

    def __call__(self, idx: torch.Tensor) -> torch.Tensor:
        self.calls += 1
        return self.table[idx]


def test_mined_negatives_never_within_radius_and_are_the_hardest():
    db_xy = _random_walk(300, seed=5)
    embed = _Embed(300)
    miner = HardNegativeMiner(db_xy, embed, n_candidates=120, refresh_every=64, n_negatives=10, seed=0)
    rng = np.random.default_rng(6)
    db_t = torch.from_numpy(db_xy)
    for _ in range(12):
        qi = torch.from_numpy(rng.choice(300, size=16, replace=False))
        q_xy = db_t[qi] + torch.from_numpy(rng.normal(0, 2.0, (16, 2)))
        q_desc = embed.table[qi] + 0.1 * torch.randn(16, 8)
        neg = miner.mine(q_desc, q_xy)
        assert neg.shape == (16, 10) and neg.dtype == torch.long
        place = torch.linalg.vector_norm(db_t[neg] - q_xy.unsqueeze(1), dim=2)
        assert (place > 25.0).all()
        # brute force over the cache: valid candidates sorted by descriptor distance
        cand = miner.candidate_indices
        for i in range(16):
            ok = cand[torch.linalg.vector_norm(db_t[cand] - q_xy[i], dim=1) > 25.0]
            d = torch.linalg.vector_norm(embed.table[ok] - q_desc[i], dim=1)
            expect = ok[torch.argsort(d)][:10]
            assert neg[i].tolist() == expect.tolist()


def test_fill_when_few_cached_candidates_are_far():
    db_xy = _random_walk(300, seed=7)
    embed = _Embed(300)
    # a cache of 5 tiles: every query needs random far fills after its mined candidates
    miner = HardNegativeMiner(db_xy, embed, n_candidates=5, refresh_every=10**6, n_negatives=10, seed=1)
    q_xy = torch.from_numpy(db_xy[::5].copy())
    neg = miner.mine(embed.table[::5], q_xy)
    db_t = torch.from_numpy(db_xy)
    assert neg.shape == (60, 10)
    assert (torch.linalg.vector_norm(db_t[neg] - q_xy.unsqueeze(1), dim=2) > 25.0).all()
    cand = miner.candidate_indices
    for i, row in enumerate(neg.tolist()):
        assert len(set(row)) == len(row)  # distinct while enough far tiles exist
        ok = cand[torch.linalg.vector_norm(db_t[cand] - q_xy[i], dim=1) > 25.0]
        d = torch.linalg.vector_norm(embed.table[ok] - embed.table[5 * i], dim=1)
        assert row[: len(ok)] == ok[torch.argsort(d)].tolist()  # cached hard ones first, fills after
    # a database smaller than n_negatives: repeats allowed, still never within the radius
    small = np.array([[0.0, 0.0], [100.0, 0.0], [200.0, 0.0]])
    m = HardNegativeMiner(small, _Embed(3), n_negatives=5, seed=0)
    out = m.mine(torch.zeros(1, 8), torch.tensor([[0.0, 0.0]]))
    assert out.shape == (1, 5) and set(out[0].tolist()) <= {1, 2}


def test_error_when_no_tile_beyond_radius():
    db_xy = np.array([[0.0, 0.0], [5.0, 0.0], [10.0, 0.0]])
    miner = HardNegativeMiner(db_xy, _Embed(3), n_negatives=2)
    with pytest.raises(ValueError, match="no database tile farther than 25"):
        miner.mine(torch.zeros(1, 8), torch.tensor([[5.0, 0.0]]))


def test_refresh_after_refresh_every_queries_and_not_before():
    embed = _Embed(300)
    miner = HardNegativeMiner(_random_walk(300, seed=8), embed, n_candidates=50, refresh_every=40, seed=0)
    q_xy = torch.zeros(16, 2)
    calls = []
    for _ in range(7):
        miner.mine(torch.randn(16, 8), q_xy)
        calls.append(embed.calls)
    # queries mined before each call: 0, 16, 32, 48 -> refresh at calls 1 and 4 (48 >= 40), 6 (32+16 = 48)
    assert calls == [1, 1, 1, 2, 2, 2, 3]
    assert miner.n_refreshes == 3
    first = miner.candidate_indices.clone()
    miner.refresh()
    assert embed.calls == 4 and not torch.equal(first, miner.candidate_indices)


def test_deterministic_for_a_seed():
    db_xy = _random_walk(300, seed=9)
    q_desc = torch.randn(20, 8, generator=torch.Generator().manual_seed(1))
    q_xy = torch.from_numpy(db_xy[::15].copy())

    def run(seed: int) -> list[torch.Tensor]:
        miner = HardNegativeMiner(db_xy, _Embed(300), n_candidates=30, refresh_every=20, seed=seed)
        return [miner.mine(q_desc, q_xy) for _ in range(3)]

    a, b, c = run(0), run(0), run(1)
    assert all(torch.equal(x, y) for x, y in zip(a, b))
    assert not all(torch.equal(x, y) for x, y in zip(a, c))


def test_miner_shape_errors():
    miner = HardNegativeMiner(_random_walk(50, seed=0), _Embed(50))
    with pytest.raises(ValueError, match="query_xy"):
        miner.mine(torch.zeros(4, 8), torch.zeros(3, 2))
    with pytest.raises(ValueError, match="width"):
        miner.mine(torch.zeros(4, 5), torch.zeros(4, 2))
    with pytest.raises(ValueError, match="embed"):
        HardNegativeMiner(_random_walk(50, seed=0), lambda idx: torch.zeros(3, 8)).mine(
            torch.zeros(1, 8), torch.zeros(1, 2)
        )
    with pytest.raises(ValueError, match="db_xy"):
        HardNegativeMiner(np.zeros((5, 3)), _Embed(5))


def test_near_negatives_come_from_the_ring_beyond_the_radius():
    xy = torch.stack([torch.arange(200.0) * 2.0, torch.zeros(200)], 1).double()  # a straight street, 2 m apart
    miner = HardNegativeMiner(xy, lambda i: torch.randn(len(i), 8), n_candidates=30, n_negatives=2,
                              exclusion_radius=25.0, n_near=3, near_band=10.0, seed=0)
    queries = [0, 100, 199]
    out = miner.mine(torch.randn(3, 8), xy[queries])
    assert out.shape == (3, 5)
    dist = (xy[out] - xy[queries][:, None]).norm(dim=-1)
    assert (dist > 25.0).all()
    near = dist[:, 2:]
    assert (near <= 35.0).all() and len(set(out[1, 2:].tolist())) == 3
    # another draw picks other tiles of the ring (random, not always the nearest), seeded
    draws = {tuple(miner.mine(torch.randn(3, 8), xy[queries])[1, 2:].tolist()) for _ in range(5)}
    assert len(draws) > 1
    again = HardNegativeMiner(xy, lambda i: torch.zeros(len(i), 8), n_candidates=30, n_negatives=2,
                              n_near=3, near_band=10.0, seed=0)
    first = HardNegativeMiner(xy, lambda i: torch.zeros(len(i), 8), n_candidates=30, n_negatives=2,
                              n_near=3, near_band=10.0, seed=0)
    assert torch.equal(again.mine(torch.zeros(3, 8), xy[queries]), first.mine(torch.zeros(3, 8), xy[queries]))


def test_near_negatives_fall_back_to_the_nearest_far_tiles():
    xy = torch.tensor([[0.0, 0.0], [1.0, 0.0], [60.0, 0.0], [80.0, 0.0]]).double()  # empty ring around 0
    miner = HardNegativeMiner(xy, lambda i: torch.randn(len(i), 4), n_candidates=4, n_negatives=1,
                              n_near=1, near_band=10.0)
    assert miner.mine(torch.randn(1, 4), xy[:1])[0, 1].item() == 2
    with pytest.raises(ValueError, match="n_near"):
        HardNegativeMiner(xy, lambda i: i, n_near=-1)
