"""The cells of a raster: bounds, resolution, shape and cell centres (no model, no I/O).

Convention shared by ``predict``, the counting grid and the map metrics: cell (row i, column j) covers
[xmin + j*res, xmin + (j+1)*res) x [ymin + i*res, ymin + (i+1)*res); row 0 is the lowest y.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class RasterGrid:
    bounds: tuple[float, float, float, float]
    resolution: float

    @property
    def shape(self) -> tuple[int, int]:
        xmin, ymin, xmax, ymax = self.bounds
        return (max(1, math.ceil((ymax - ymin) / self.resolution - 1e-9)),
                max(1, math.ceil((xmax - xmin) / self.resolution - 1e-9)))

    @property
    def origin(self) -> tuple[float, float]:
        return self.bounds[0], self.bounds[1]

    @property
    def cells(self) -> int:
        h, w = self.shape
        return h * w

    def axis_centres(self) -> tuple[np.ndarray, np.ndarray]:
        """Cell-centre x of every column and y of every row."""
        h, w = self.shape
        xmin, ymin = self.origin
        return xmin + (np.arange(w) + 0.5) * self.resolution, ymin + (np.arange(h) + 0.5) * self.resolution

    def row_centres(self, rows: slice) -> np.ndarray:
        """(n_rows * W, 2) cell centres of the given rows, row-major."""
        xs, ys = self.axis_centres()
        gx, gy = np.meshgrid(xs, ys[rows])
        return np.stack([gx.ravel(), gy.ravel()], axis=1)

    def aligned_to(self, anchor: tuple[float, float]) -> "RasterGrid":
        """The smallest raster of the same resolution covering these bounds whose cell edges lie on
        anchor + k * resolution (e.g. on a ground-truth raster's cells)."""
        res = self.resolution
        ax, ay = anchor
        xmin, ymin, xmax, ymax = self.bounds
        snap_lo = lambda v, a: a + math.floor((v - a) / res + 1e-9) * res  # noqa: E731
        snap_hi = lambda v, a: a + math.ceil((v - a) / res - 1e-9) * res  # noqa: E731
        return RasterGrid((snap_lo(xmin, ax), snap_lo(ymin, ay), snap_hi(xmax, ax), snap_hi(ymax, ay)), res)
