from __future__ import annotations

import pytest
import torch

from abhm_cli.model import neighbours
from abhm_cli.model.neighbours import HingeIndex, index_entries


def layout(seed: int, m: int = 300, spread: float = 6.0, reaches: tuple[float, ...] = (0.3, 0.45, 1.3)):
    """Hinges with a few reaches: levels holding several window shapes (0.3 and 0.45 share one)."""
    g = torch.Generator().manual_seed(seed)
    pos = torch.rand(m, 2, generator=g, dtype=torch.float64) * spread - spread / 2
    reach = torch.tensor(reaches, dtype=torch.float64)[torch.randint(0, len(reaches), (m,), generator=g)]
    xy = torch.rand(2 * m, 2, generator=g, dtype=torch.float64) * (spread + 3) - (spread + 3) / 2
    return pos, reach, xy


def pair_sets(point: torch.Tensor, hinge: torch.Tensor, n: int) -> list[list[int]]:
    out: list[list[int]] = [[] for _ in range(n)]
    for p, h in zip(point.tolist(), hinge.tolist()):
        out[p].append(h)
    return out


@pytest.mark.parametrize("seed", [0, 1])
def test_pairs_are_the_padded_candidates_without_padding(seed: int) -> None:
    pos, reach, xy = layout(seed)
    index = HingeIndex(pos, reach)
    assert len(index._lists) == 2
    point, hinge = index.pairs(xy)
    candidates = index.candidates(xy)
    assert candidates.shape == (xy.shape[0], index.width)
    m = pos.shape[0]
    for i, paired in enumerate(pair_sets(point, hinge, xy.shape[0])):
        listed = [h for h in candidates[i].tolist() if h < m]
        assert sorted(paired) == sorted(listed) and len(set(paired)) == len(paired)
        # the window test: every hinge within reach on both axes is among them
        inside = ((xy[i] - pos).abs() < reach[:, None]).all(1)
        assert set(torch.nonzero(inside).flatten().tolist()) <= set(paired)
    # level by level, grouped by point in point order
    for level in torch.tensor_split(point, torch.nonzero(point[1:] < point[:-1]).flatten() + 1):
        assert torch.all(level[1:] >= level[:-1])


def test_far_apart_hinges_stay_exact() -> None:
    # cells of 0.1 m over 2000 km: far more cells than packed keys can number (the two-sort path)
    pos = torch.tensor([[0.0, 0.0], [0.2, 0.1], [1e6, -1e6], [-1e6, 1e6]], dtype=torch.float64)
    index = HingeIndex(pos, 0.3)
    xy = torch.tensor([[1e6 + 0.1, -1e6 - 0.25], [0.1, 0.05], [-1e6, 1e6 + 0.29], [5e5, 0.0]], dtype=torch.float64)
    point, hinge = index.pairs(xy)
    assert pair_sets(point, hinge, 4) == [[2], [0, 1], [3], []]
    assert sum(lists.table.numel() for lists in index._lists) < 1000


def test_packed_and_wide_keys_build_the_same_lists(monkeypatch: pytest.MonkeyPatch) -> None:
    pos, reach, xy = layout(4, m=500)
    narrow = HingeIndex(pos, reach)
    monkeypatch.setattr(neighbours, "_PACKED_CELLS", 0)
    wide = HingeIndex(pos, reach)
    for a, b in zip(narrow._lists, wide._lists):
        assert torch.equal(a.members, b.members) and torch.equal(a.keys, b.keys) and torch.equal(a.offsets, b.offsets)


def test_rebuild_is_deterministic_and_within_the_memory_estimate() -> None:
    pos, reach, xy = layout(2, m=2000, spread=20.0)
    a, b = HingeIndex(pos, reach), HingeIndex(pos, reach)
    for la, lb in zip(a._lists, b._lists):
        assert torch.equal(la.members, lb.members) and torch.equal(la.keys, lb.keys)
        assert torch.equal(la.offsets, lb.offsets)
    for pa, pb in zip(a.pairs(xy), b.pairs(xy)):
        assert torch.equal(pa, pb)
    assert sum(lists.members.numel() for lists in a._lists) <= index_entries(pos, reach)


def test_empty_inputs() -> None:
    pos, reach, _ = layout(3, m=20)
    index = HingeIndex(pos, reach)
    point, hinge = index.pairs(torch.zeros(0, 2, dtype=torch.float64))
    assert point.numel() == 0 and hinge.numel() == 0
    none = HingeIndex(torch.zeros(0, 2), torch.zeros(0))
    point, hinge = none.pairs(torch.ones(3, 2))
    assert point.numel() == 0 and hinge.numel() == 0
    assert torch.equal(none.candidates(torch.ones(3, 2)), torch.zeros(3, 1, dtype=torch.int64))
