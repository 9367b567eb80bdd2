"""Queries of a tiled model: the tiles a query needs, blended by their partition of unity.

At a point x the map is the mixture of the tiles whose support holds x, tile t with weight w_t(x)
(``tiles.TileGrid.weight``, summing to one): occupancy p = sum w_t p_t and variance
sum w_t (v_t + p_t^2) - p^2, the moments of that mixture. Where a tile of the grid was never trained
(no sample within its region) its share is the prior's answer, ``meta["tiles"]["empty"]``:
E and Var of sigmoid(f) for f ~ N(bias, weight_var), the bias an untiled model answers where no
kernel reaches. Weights and tile answers are continuous, so the blended map has no seam.

Tiles are read from the file on first use and kept in a small LRU cache (``cache_tiles``), so memory
is bounded by a few tiles whatever the map's size. ``TiledModel`` answers what ``predict`` and
``evaluate`` ask of an ``ABHM`` (``predict``, ``predict_grid``, ``table``, ``position_mean``,
``lengthscales``, ``hinges``).
"""

from __future__ import annotations

from collections import OrderedDict
from pathlib import Path
from typing import Any

import numpy as np
import torch

from abhm_cli.errors import InputError
from abhm_cli.formats.tiled_model_npz import TiledModelFile
from abhm_cli.model.abhm import ABHM, GridKernels, model_from_arrays
from abhm_cli.model.neighbours import HingeIndex
from abhm_cli.model.priors import Priors
from abhm_cli.tiles import TileGrid, TileIndex, parse_tile_key

DEFAULT_CACHE_TILES = 8


def tile_model(arrays: dict[str, np.ndarray], meta: dict[str, Any]) -> ABHM:
    """One tile's arrays as a queryable model (the inverse of ``distributed.fit_tile``'s arrays):
    per-hinge radii and spacings from the arrays, the priors stated at ``meta["priors_spacing"]``."""
    info = meta["model"]
    return model_from_arrays(arrays, Priors(**meta["priors"]), float(meta["radius"]),
                             aggregated=bool(info["aggregated"]), learn_positions=bool(info["learn_positions"]),
                             learn_lengthscales=bool(info["learn_lengthscales"]),
                             priors_spacing=float(meta["priors_spacing"]))


class _Tile:
    def __init__(self, model: ABHM) -> None:
        self.model = model
        self._table: HingeIndex | None = None
        self._kernels: GridKernels | None = None

    @property
    def kernels(self) -> GridKernels:
        """The tile's kernels for rasters, made on the first raster block."""
        if self._kernels is None:
            self._kernels = self.model.grid_kernels()
        return self._kernels

    @property
    def table(self) -> HingeIndex:
        """Neighbour lists for point queries, built on the first one (rasters need none)."""
        if self._table is None:
            self._table = self.model.table()
        return self._table


class TiledModel:
    def __init__(self, path: Path, cache_tiles: int = DEFAULT_CACHE_TILES) -> None:
        self.path = Path(path)
        self.file = TiledModelFile(self.path)
        self.meta = self.file.meta
        section = self.meta["tiles"]
        self.grid = TileGrid(float(section["size"]), float(section["margin"]),
                             (float(section["origin"][0]), float(section["origin"][1])))
        self.tiles: dict[TileIndex, str] = {parse_tile_key(t["key"]): t["key"] for t in section["tiles"]}
        self.empty = (float(section["empty"]["occupancy"]), float(section["empty"]["variance"]))
        try:
            Priors(**self.meta["priors"])
        except TypeError as exc:
            self.file.close()
            raise InputError(self.path, f"corrupt tiled model: priors: {exc}") from None
        self.cache_tiles = max(1, cache_tiles)
        self._cache: OrderedDict[TileIndex, _Tile] = OrderedDict()
        self.loads = 0     # tiles read from the file so far (a test bounds it)
        self._hinges: tuple[torch.Tensor, np.ndarray] | None = None

    def close(self) -> None:
        self.file.close()

    def held_out_scans(self) -> np.ndarray:
        return self.file.held_out_scans()

    # -- tiles ---------------------------------------------------------------------------------------
    def tile(self, index: TileIndex) -> _Tile:
        cached = self._cache.get(index)
        if cached is not None:
            self._cache.move_to_end(index)
            return cached
        key = self.tiles[index]
        arrays = self.file.read_tile(key)
        try:
            tile = _Tile(tile_model(arrays, self.meta))
        except (KeyError, TypeError, ValueError, RuntimeError) as exc:
            raise InputError(self.path, f"corrupt tiled model: tile {key}: {exc}") from None
        self.loads += 1
        self._cache[index] = tile
        while len(self._cache) > self.cache_tiles:
            self._cache.popitem(last=False)
        return tile

    def _trained_meeting(self, bounds: tuple[float, float, float, float]) -> list[TileIndex]:
        return [t for t in self.grid.tiles_meeting(bounds, self.grid.blend) if t in self.tiles]

    def _finish(self, p: np.ndarray, second: np.ndarray, weight: np.ndarray) -> tuple[torch.Tensor, torch.Tensor]:
        rest = np.clip(1.0 - weight, 0.0, 1.0)           # the untrained tiles' share
        p0, v0 = self.empty
        p = p + rest * p0
        second = second + rest * (v0 + p0 * p0)
        var = np.clip(second - p * p, 0.0, None)
        return torch.as_tensor(p, dtype=torch.float32), torch.as_tensor(var, dtype=torch.float32)

    # -- what predict / evaluate ask of a model ----------------------------------------------------
    def table(self) -> None:
        """Tiles keep their own neighbour tables; ``predict`` takes this and ignores it."""
        return None

    @torch.no_grad()
    def predict(self, xy: torch.Tensor, table: object = None, chunk: int = 65536) -> tuple[torch.Tensor, torch.Tensor]:
        pts = xy.detach().to(torch.float64).numpy()
        n = pts.shape[0]
        p, second, weight = np.zeros(n), np.zeros(n), np.zeros(n)
        if n:
            box = (float(pts[:, 0].min()), float(pts[:, 1].min()), float(pts[:, 0].max()), float(pts[:, 1].max()))
            for index in self._trained_meeting(box):
                x0, y0, x1, y1 = self.grid.support(index)
                sel = np.flatnonzero((pts[:, 0] > x0) & (pts[:, 0] < x1) & (pts[:, 1] > y0) & (pts[:, 1] < y1))
                if not sel.size:
                    continue
                w = self.grid.weight(pts[sel], index)
                tile = self.tile(index)
                pt, vt = tile.model.predict(xy[torch.as_tensor(sel)], tile.table, chunk)
                pt64, vt64 = pt.numpy().astype(np.float64), vt.numpy().astype(np.float64)
                p[sel] += w * pt64
                second[sel] += w * (vt64 + pt64 * pt64)
                weight[sel] += w
        return self._finish(p, second, weight)

    def grid_kernels(self) -> None:
        """Tiles keep their own (``_Tile.kernels``); ``predict_grid`` takes this and ignores it."""
        return None

    @torch.no_grad()
    def predict_grid(self, xs: torch.Tensor, ys: torch.Tensor, block: int = 256,
                     kernels: None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """``predict`` at every (y, x) of the grid ``ys`` x ``xs``, (len(ys), len(xs)) arrays: each
        tile computes only the part of the grid inside its support."""
        gx, gy = xs.detach().to(torch.float64).numpy(), ys.detach().to(torch.float64).numpy()
        shape = (gy.shape[0], gx.shape[0])
        p, second, weight = np.zeros(shape), np.zeros(shape), np.zeros(shape)
        if gx.size and gy.size:
            box = (float(gx.min()), float(gy.min()), float(gx.max()), float(gy.max()))
            for index in self._trained_meeting(box):
                x0, y0, x1, y1 = self.grid.support(index)
                cols = np.flatnonzero((gx > x0) & (gx < x1))
                rows = np.flatnonzero((gy > y0) & (gy < y1))
                if not cols.size or not rows.size:
                    continue
                tile = self.tile(index)
                pt, vt = tile.model.predict_grid(xs[torch.as_tensor(cols)], ys[torch.as_tensor(rows)], block,
                                                 tile.kernels)
                pt64, vt64 = pt.numpy().astype(np.float64), vt.numpy().astype(np.float64)
                w = (self.grid.axis_weight(gy[rows], index[1], 1)[:, None]
                     * self.grid.axis_weight(gx[cols], index[0], 0)[None, :])
                where = np.ix_(rows, cols)
                p[where] += w * pt64
                second[where] += w * (vt64 + pt64 * pt64)
                weight[where] += w
        return self._finish(p, second, weight)

    def _hinge_summary(self) -> tuple[torch.Tensor, np.ndarray]:
        """Every tile's hinges that lie in its core (the overlaps would draw them twice), and their
        lengthscales: 16 bytes a hinge, read tile by tile."""
        if self._hinges is None:
            positions, scales = [], []
            for index in sorted(self.tiles):
                model = self.tile(index).model
                pos = model.position_mean.detach().numpy()
                x0, y0, x1, y1 = self.grid.core(index)
                inside = (pos[:, 0] >= x0) & (pos[:, 0] < x1) & (pos[:, 1] >= y0) & (pos[:, 1] < y1)
                positions.append(pos[inside].copy())
                scales.append(model.lengthscales()[inside])
            self._hinges = (torch.as_tensor(np.concatenate(positions) if positions else np.zeros((0, 2), np.float32)),
                            np.concatenate(scales) if scales else np.zeros((0, 1, 2), np.float32))
        return self._hinges

    @property
    def position_mean(self) -> torch.Tensor:
        return self._hinge_summary()[0]

    def lengthscales(self) -> np.ndarray:
        return self._hinge_summary()[1]

    @property
    def hinges(self) -> int:
        return int(self.meta["model"]["hinges"])
