from __future__ import annotations

import numpy as np
import pytest
import torch
from PIL import Image

from abhm_cli import predict
from abhm_cli.errors import OutputExistsError, UsageError
from abhm_cli.model.abhm import ABHM
from abhm_cli.model.hinges import place_hinges
from abhm_cli.model.priors import Priors


@pytest.fixture
def model() -> ABHM:
    priors = Priors(0.0, 100.0, 2.0, 1.0, 0.25, 0.5)
    m = ABHM(place_hinges("grid", (0, 0, 4, 3), 0.5, 0), priors, radius=1.5)
    with torch.no_grad():
        # occupied where x > 3 (a wall on the right), free elsewhere
        m.weight_mean.copy_(torch.where(m.position_mean[:, :1] > 3.0, 4.0, -4.0))
    return m


def test_grid_geometry() -> None:
    grid = predict.RasterGrid((0.0, 0.0, 1.0, 0.5), 0.1)
    assert grid.shape == (5, 10)
    centres = grid.row_centres(slice(0, 1))
    np.testing.assert_allclose(centres[:3], [[0.05, 0.05], [0.15, 0.05], [0.25, 0.05]])


def test_raster_tiles_equal_point_queries(model: ABHM, monkeypatch) -> None:
    monkeypatch.setattr(predict, "TILE_CELLS", 37)  # force many small tiles
    monkeypatch.setattr(predict, "BLOCK_ROWS", 2)
    grid = predict.RasterGrid((0.0, 0.0, 4.0, 3.0), 0.2)
    tiles = list(predict.raster_tiles(model, grid))
    assert len(tiles) > 3
    occupancy = np.concatenate([p for _, p, _ in tiles])
    variance = np.concatenate([v for _, _, v in tiles])
    p, v = predict.predict_points(model, grid.row_centres(slice(None)))
    # the raster path sums by matrix products, the point path over neighbour lists: float32 rounding
    np.testing.assert_allclose(occupancy.ravel(), p, rtol=1e-4, atol=1e-7)
    np.testing.assert_allclose(variance.ravel(), v, rtol=1e-4, atol=5e-7)  # E[s^2] - p^2 cancels


def test_raster_outputs_are_oriented_and_complete(model: ABHM, tmp_path, monkeypatch) -> None:
    monkeypatch.setattr(predict, "TILE_CELLS", 50)
    grid = predict.RasterGrid((0.0, 0.0, 4.0, 3.0), 0.1)
    out = predict.predict_raster(model, tmp_path / "m", grid)
    assert out.shape == (30, 40)
    occupancy = np.load(tmp_path / "m_occupancy.npy")
    assert occupancy[:, -2:].mean() > 0.9 and occupancy[:, :20].mean() < 0.1
    grey = np.asarray(Image.open(tmp_path / "m.png"))
    assert grey.shape == (30, 40)
    # image columns are x, rows are flipped y; the wall (occupied) is dark on the right
    assert grey[:, -2:].mean() < 30 and grey[:, :20].mean() > 225
    for path in out.files:
        assert path.exists(), path
    with pytest.raises(OutputExistsError):
        predict.predict_raster(model, tmp_path / "m", grid)
    predict.predict_raster(model, tmp_path / "m", grid, force=True)


def test_too_large_raster_is_refused(model: ABHM, tmp_path) -> None:
    with pytest.raises(UsageError, match="coarser --resolution"):
        predict.predict_raster(model, tmp_path / "m", predict.RasterGrid((0, 0, 1e5, 1e5), 0.001))
