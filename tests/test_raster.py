from __future__ import annotations

import pytest

from abhm_cli import predict
from abhm_cli.raster import RasterGrid


def test_aligned_to_an_anchor_covers_the_bounds_on_its_cell_edges() -> None:
    grid = RasterGrid((0.27, -0.31, 2.02, 1.0), 0.05).aligned_to((0.0, 0.0))
    assert grid.bounds == pytest.approx((0.25, -0.35, 2.05, 1.0))
    assert grid.shape == (27, 36) and grid.cells == 27 * 36
    shifted = RasterGrid((0.27, 0.27, 1.0, 1.0), 0.1).aligned_to((0.01, 0.02))
    assert shifted.bounds == pytest.approx((0.21, 0.22, 1.01, 1.02))


def test_predict_uses_the_same_cells() -> None:
    assert predict.RasterGrid is RasterGrid
