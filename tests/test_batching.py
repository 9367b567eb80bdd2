from __future__ import annotations

import pytest

from abhm_cli.batching import batched


def test_batched_keeps_order_and_ends_with_the_rest() -> None:
    assert list(batched(iter(range(7)), 3)) == [[0, 1, 2], [3, 4, 5], [6]]
    assert list(batched([], 3)) == []
    assert list(batched(range(4), 2)) == [[0, 1], [2, 3]]
    with pytest.raises(ValueError):
        list(batched(range(3), 0))
