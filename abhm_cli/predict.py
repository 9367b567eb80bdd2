"""Query a trained model: rasters at any resolution (computed in tiles) and arbitrary points.

Raster convention (``abhm_cli/raster.py``): cell (row i, column j) covers [xmin + j*res, xmin + (j+1)*res)
x [ymin + i*res, ...); row 0 is the lowest y. Probabilities and variances go to float32 ``.npy`` files
written through memory maps, tile by tile, so memory stays bounded by the tile size plus the 8-bit images.
"""

from __future__ import annotations

import json
from collections.abc import Callable, Iterator
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from PIL import Image

from abhm_cli import render
from abhm_cli.atomic import atomic_open, atomic_path, check_writable
from abhm_cli.errors import UsageError
from abhm_cli.formats.nav2 import write_nav2_map
from abhm_cli.model.abhm import ABHM
from abhm_cli.model.neighbours import CellTable
from abhm_cli.raster import RasterGrid

TILE_CELLS = 1 << 18
MAX_CELLS = 2_000_000_000


def predict_points(model: ABHM, xy: np.ndarray, table: CellTable | None = None) -> tuple[np.ndarray, np.ndarray]:
    table = table or model.table()
    p, v = model.predict(torch.as_tensor(np.asarray(xy, dtype=np.float64), dtype=torch.float32), table)
    return p.numpy().astype(np.float64), v.numpy().astype(np.float64)


def raster_tiles(model: ABHM, grid: RasterGrid) -> Iterator[tuple[slice, np.ndarray, np.ndarray]]:
    """(rows, occupancy, variance) tiles of about TILE_CELLS cells, lowest rows first. The raster is
    a grid, so each tile is computed by ``ABHM.predict_grid`` (separable features, matrix products)."""
    h, w = grid.shape
    rows_per_tile = max(1, TILE_CELLS // w)
    xs, ys = (torch.as_tensor(a, dtype=torch.float32) for a in grid.axis_centres())
    for r0 in range(0, h, rows_per_tile):
        rows = slice(r0, min(h, r0 + rows_per_tile))
        p, v = model.predict_grid(xs, ys[rows])
        yield rows, p.numpy().astype(np.float32, copy=False), v.numpy().astype(np.float32, copy=False)


@dataclass
class PredictOutputs:
    files: list[Path]
    shape: tuple[int, int]
    cells: int


def output_paths(prefix: Path, nav2_mode: str) -> dict[str, Path]:
    stem = prefix.name
    parent = prefix.parent
    image_suffix = ".png" if nav2_mode == "scale" else ".pgm"
    return {
        "grey": parent / f"{stem}.png",
        "colour": parent / f"{stem}_colour.png",
        "variance_image": parent / f"{stem}_variance.png",
        "hinges": parent / f"{stem}_hinges.png",
        "nav2_yaml": parent / f"{stem}_nav2.yaml",
        "nav2_image": parent / f"{stem}_nav2{image_suffix}",
        "occupancy_npy": parent / f"{stem}_occupancy.npy",
        "variance_npy": parent / f"{stem}_variance.npy",
        "raster_json": parent / f"{stem}_raster.json",
    }


def predict_raster(model: ABHM, prefix: Path, grid: RasterGrid, *, nav2_mode: str = "trinary",
                   force: bool = False, on_tile: Callable[[int, int], None] | None = None) -> PredictOutputs:
    h, w = grid.shape
    if h * w > MAX_CELLS:
        raise UsageError(None, f"raster of {h} x {w} cells is too large; use a coarser --resolution or smaller --bounds")
    paths = output_paths(prefix, nav2_mode)
    for path in paths.values():
        check_writable(path, force)
    with atomic_path(paths["occupancy_npy"]) as occ_tmp, atomic_path(paths["variance_npy"]) as var_tmp:
        occ = np.lib.format.open_memmap(occ_tmp, mode="w+", dtype=np.float32, shape=(h, w))
        var = np.lib.format.open_memmap(var_tmp, mode="w+", dtype=np.float32, shape=(h, w))
        grey = Image.new("L", (w, h))
        colour = Image.new("RGB", (w, h))
        for rows, p, v in raster_tiles(model, grid):
            occ[rows] = p
            var[rows] = v
            top = h - rows.stop  # images have the highest y on top
            grey.paste(render.grey_image(p), (0, top))
            colour.paste(render.colour_image(p), (0, top))
            if on_tile:
                on_tile(rows.stop, h)
        occ.flush()
        var.flush()
        vmax = float(np.nanpercentile(np.asarray(var[:: max(1, h // 512), :: max(1, w // 512)]), 99)) or 1e-12
        variance = Image.new("RGB", (w, h))
        rows_per_tile = max(1, TILE_CELLS // w)
        for r0 in range(0, h, rows_per_tile):
            r1 = min(h, r0 + rows_per_tile)
            variance.paste(render.variance_image(np.asarray(var[r0:r1]), vmax=vmax), (0, h - r1))
        # Pillow's encoders release the GIL: the images are compressed side by side.
        with ThreadPoolExecutor(max_workers=4) as pool:
            jobs = [pool.submit(render.save_image, grey, paths["grey"]),
                    pool.submit(render.save_image, colour, paths["colour"]),
                    pool.submit(render.save_image, variance, paths["variance_image"]),
                    pool.submit(write_nav2_map, paths["nav2_yaml"], occ, grid.resolution, grid.origin, mode=nav2_mode)]
            for job in jobs:
                job.result()
        del occ, var
    with torch.no_grad():
        positions = model.position_mean.numpy().copy()
    lengthscales = model.lengthscales().mean(axis=1)
    background = np.load(paths["occupancy_npy"], mmap_mode="r")
    step = max(1, max(h, w) // 800)
    render.save_image(
        render.hinge_image(positions, lengthscales, grid.bounds, pixels_per_metre=min(40.0, 800 / max(
            grid.bounds[2] - grid.bounds[0], grid.bounds[3] - grid.bounds[1])), background=np.asarray(background[::step, ::step])),
        paths["hinges"],
    )
    with atomic_open(paths["raster_json"]) as handle:
        json.dump({"bounds": list(grid.bounds), "resolution": grid.resolution, "origin": list(grid.origin),
                   "shape": [h, w], "row0": "lowest y", "files": {k: p.name for k, p in paths.items()}}, handle, indent=2)
    return PredictOutputs(list(paths.values()), (h, w), h * w)
