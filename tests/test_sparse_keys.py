"""Packed keys and coordinate lookups: no collisions, negative and huge coordinates, big batches."""

from __future__ import annotations

import pytest
import torch

from agplace.sparse import CoordIndex, KeyPacker, kernel_offsets, submanifold_map

pytestmark = pytest.mark.usefixtures("one_thread")


def test_keys_are_unique_and_invert_for_300_items_at_100_km():
    gen = torch.Generator().manual_seed(0)
    batch = 300
    n = 20_000
    b = torch.randint(0, batch, (n,), generator=gen)
    # Each item sits somewhere within +-100 km at 0.5 m (+-200 000 voxels) and spans ~100 m.
    centre = torch.randint(-200_000, 200_000, (batch, 3), generator=gen)
    centre[:, 2] = torch.randint(-100, 100, (batch,), generator=gen)
    xyz = centre[b] + torch.randint(-100, 100, (n, 3), generator=gen)
    coords = torch.unique(torch.cat([b[:, None], xyz], 1), dim=0)
    packer = KeyPacker(coords, batch, margin=4)
    keys = packer.pack(coords)
    assert torch.unique(keys).numel() == coords.shape[0]
    assert torch.equal(packer.unpack(keys), coords)
    assert int(keys.min()) >= 0 and int(keys.max()) < packer.space < 2**63


def test_offsets_never_alias_across_rows_or_items():
    """Key shifts stay inside the padded box: the shifted key of a site is never another site's key
    unless that site really is at the offset (brute force over every pair)."""
    coords = torch.tensor(
        [[0, -3, 0, 5], [0, -2, 0, 5], [0, 7, -1, 0], [1, -3, 0, 6], [1, 4, 4, 4], [2, 0, 0, 0]]
    )
    for limit in (1 << 24, 0):
        index = CoordIndex(coords, 3, margin=2, table_limit=limit)
        for d in kernel_offsets(5).tolist():
            r, n = index.neighbours(tuple(d))
            expected = {
                (i, j)
                for i in range(len(coords))
                for j in range(len(coords))
                if coords[i, 0] == coords[j, 0] and (coords[j, 1:] - coords[i, 1:]).tolist() == d
            }
            assert set(zip(r.tolist(), n.tolist())) == expected, d


def test_offsets_beyond_the_margin_use_explicit_queries():
    coords = torch.tensor([[0, 0, 0, 0], [0, 6, 0, 0], [0, 0, 0, 6]])
    index = CoordIndex(coords, 1, margin=1)
    r, n = index.neighbours((6, 0, 0))
    assert r.tolist() == [0] and n.tolist() == [1]
    kmap = submanifold_map(index, 3, dilation=6)  # taps at +-6 > margin 1
    pairs = {(int(i), int(o)) for k in range(27) for i, o in zip(kmap.in_rows[k], kmap.out_rows[k])}
    assert pairs == {(i, o) for i in range(3) for o in range(3)}  # every difference is a dilated tap


def test_find_handles_queries_outside_every_box():
    coords = torch.tensor([[0, 1, 1, 1], [1, -5, 3, 2]])
    for limit in (1 << 24, 0):
        index = CoordIndex(coords, 2, table_limit=limit)
        query = torch.tensor(
            [[0, 1, 1, 1], [1, -5, 3, 2], [0, 10**6, 0, 0], [5, 1, 1, 1], [-1, 0, 0, 0], [1, 1, 1, 1]]
        )
        rows, found = index.find(query)
        assert found.tolist() == [True, True, False, False, False, False] and rows.tolist() == [0, 1]


def test_key_space_overflow_is_reported():
    coords = torch.tensor([[0, -(2**40), 0, 0], [0, 2**40, 2**30, 2**30]])
    with pytest.raises(ValueError, match="63-bit"):
        KeyPacker(coords, 1)


def test_bad_coordinate_input_is_reported():
    with pytest.raises(ValueError, match=r"\(5, 3\)"):
        KeyPacker(torch.zeros(5, 3, dtype=torch.long), 1)
    with pytest.raises(ValueError, match="batch indices"):
        KeyPacker(torch.tensor([[2, 0, 0, 0]]), 2)
