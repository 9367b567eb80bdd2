"""Query a trained model: rasters at any resolution (computed in tiles) and arbitrary points.

What is written is the map as published (``abhm_cli/publish.py``): the model's probability where a
cell is known or reads occupied, NaN (unknown) elsewhere; the variance is the model's everywhere.

Raster convention (``abhm_cli/raster.py``): cell (row i, column j) covers [xmin + j*res, xmin + (j+1)*res)
x [ymin + i*res, ...); row 0 is the lowest y. Every output is streamed tile by tile, highest rows first (the
order of the images' rows): probabilities and variances to float32 ``.npy`` files by plain writes at each
row's offset, the PNGs and the nav2 image row by row (formats.png), so memory is bounded by one tile
whatever the raster's size. The files are staged and committed together (atomic.OutputSet).
"""

from __future__ import annotations

import contextlib
import json
import math
import shutil
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any, BinaryIO, TextIO, cast

import numpy as np
import torch

from abhm_cli import render
from abhm_cli.atomic import OutputSet, atomic_open, atomic_path, claimed, named_handle, no_follow
from abhm_cli.errors import UsageError
from abhm_cli.formats.csv_points import read_query_points, write_predictions
from abhm_cli.formats.nav2 import NAV2_UNKNOWN, Nav2ImageWriter, nav2_image_path, write_nav2_yaml, yaml_thresholds
from abhm_cli.formats.png import PngWriter
from abhm_cli.limits import format_bytes, require_memory
from abhm_cli.model.abhm import ABHM, GRID_KERNEL_ROWS, GridKernels
from abhm_cli.model.neighbours import HingeIndex
from abhm_cli.model_file import LoadedModel
from abhm_cli.observation import FRACTION_BYTES, FRACTION_BYTES_PER_CELL, Coverage
from abhm_cli.publish import MapRule
from abhm_cli.raster import RasterGrid
from abhm_cli.render import NAN_RGB, UNKNOWN_GREY

TILE_CELLS = 1 << 18
BLOCK_ROWS = 128      # the raster's blocks (raster_block): a tile is a whole number of block rows
BLOCK_COLUMNS = 256
MAX_CELLS = 2_000_000_000


def predict_points(model: ABHM, xy: np.ndarray, table: HingeIndex | None = None) -> tuple[np.ndarray, np.ndarray]:
    table = table or model.table()
    p, v = model.predict(torch.as_tensor(np.asarray(xy, dtype=np.float64), dtype=torch.float32), table)
    return p.numpy().astype(np.float64), v.numpy().astype(np.float64)


@dataclass
class PublishedPoints:
    occupancy: np.ndarray   # (N,) float64, NaN where unknown
    variance: np.ndarray    # (N,) float64, the model's
    known: np.ndarray       # (N,) bool: passed the unknown tests (MapRule.known)


def published_points(model: ABHM, xy: np.ndarray, rule: MapRule, observation: Coverage | None,
                     table: HingeIndex | None = None) -> PublishedPoints:
    """The published map at arbitrary points (what ``predict --points`` writes): a point is observed
    when the record's cell holding it is."""
    p, v = predict_points(model, xy, table)
    observed = observation.contains(xy).astype(np.float32) if observation is not None else None
    known = rule.known(observed, v)
    return PublishedPoints(rule.publish(p, v, observed), v, np.ones(len(p), dtype=bool) if known is None else known)


@dataclass
class AnsweredPoints:
    model: Path
    points: int
    known: int
    frame_id: str | None
    map: dict[str, Any]          # the publishing rule (MapRule.describe)

    def summary(self, file: str) -> dict[str, Any]:
        """What ``predict --points --json`` prints; ``file``: where the predictions went."""
        return {"model": str(self.model), "points": self.points, "known": self.known, "file": file,
                "frame_id": self.frame_id, "map": self.map}


def predict_query_points(loaded: LoadedModel, source: Path | TextIO, target: Path | TextIO,
                         rule: MapRule) -> AnsweredPoints:
    """``predict --points``: the published map at the points of a query CSV (formats/query-points.md),
    written as one prediction row per point, in order; ``source`` / ``target`` may be open streams."""
    xy = read_query_points(source)
    result = published_points(loaded.model, xy, rule, loaded.coverage)
    write_predictions(target, xy, result.occupancy, result.variance, result.known)
    return AnsweredPoints(loaded.path, len(xy), int(result.known.sum()), loaded.frame_id,
                          rule.describe(loaded.coverage))


def published_tiles(model: ABHM, grid: RasterGrid, rule: MapRule, observation: Coverage | None, *,
                    top_down: bool = False) -> Iterator[tuple[slice, np.ndarray, np.ndarray]]:
    """``raster_tiles`` with the occupancy published (NaN where unknown)."""
    for rows, p, v in raster_tiles(model, grid, top_down=top_down):
        observed = observation.fractions(grid, rows) if observation is not None else None
        yield rows, rule.publish(p, v, observed), v


def tile_rows(width: int) -> int:
    """Rows per tile: about TILE_CELLS cells, a whole number of block rows (at least one)."""
    return max(1, TILE_CELLS // max(1, width) // BLOCK_ROWS) * BLOCK_ROWS


def raster_tiles(model: ABHM, grid: RasterGrid, *,
                 top_down: bool = False) -> Iterator[tuple[slice, np.ndarray, np.ndarray]]:
    """(rows, occupancy, variance) tiles of about TILE_CELLS cells, lowest rows first (``top_down``:
    highest first; each tile's own rows stay lowest y first). Each tile is assembled from the raster's
    blocks (``raster_block``), so a cell's value does not depend on the tile size."""
    h, w = grid.shape
    rows_per_tile = tile_rows(w)
    xs, ys = (torch.as_tensor(a, dtype=torch.float32) for a in grid.axis_centres())
    kernels = model.grid_kernels()
    starts = list(range(0, h, rows_per_tile))
    for r0 in reversed(starts) if top_down else starts:
        rows = slice(r0, min(h, r0 + rows_per_tile))
        p = np.empty((rows.stop - rows.start, w), dtype=np.float32)
        v = np.empty_like(p)
        for b0 in range(rows.start, rows.stop, BLOCK_ROWS):
            b1 = min(h, b0 + BLOCK_ROWS)
            for c0 in range(0, w, BLOCK_COLUMNS):
                c1 = min(w, c0 + BLOCK_COLUMNS)
                pb, vb = raster_block(model, xs[c0:c1], ys[b0:b1], kernels)
                p[b0 - rows.start : b1 - rows.start, c0:c1] = pb
                v[b0 - rows.start : b1 - rows.start, c0:c1] = vb
        yield rows, p, v


def raster_block(model: ABHM, xs: torch.Tensor, ys: torch.Tensor,
                 kernels: GridKernels | None = None) -> tuple[np.ndarray, np.ndarray]:
    """One block of the raster by ``ABHM.predict_grid`` (separable features, matrix products over the
    hinges near the block). A matrix product's rounding depends on its shape and on which hinges it
    sums, so the raster is always cut into the same blocks, aligned to its first cell: every cell is
    computed by the same products whatever the tile size (bit for bit on one machine; another CPU's
    BLAS kernels may round differently)."""
    p, v = model.predict_grid(xs, ys, BLOCK_COLUMNS, kernels)
    return p.numpy().astype(np.float32, copy=False), v.numpy().astype(np.float32, copy=False)


@dataclass
class PredictOutputs:
    files: list[Path]
    shape: tuple[int, int]
    cells: int
    counts: dict[str, int]      # free, occupied and unknown cells of the published map
    summary: dict               # what _raster.json holds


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


class NpyWriter:
    """A float32 (H, W) ``.npy`` written by rows at their offsets (plain writes, no memory map:
    a full disk is an error naming the file, never a SIGBUS)."""

    def __init__(self, handle: BinaryIO, shape: tuple[int, int]) -> None:
        self.handle = handle
        self.shape = shape
        self.dtype = np.dtype("<f4")
        np.lib.format.write_array_header_1_0(handle, {"descr": np.lib.format.dtype_to_descr(self.dtype),
                                                      "fortran_order": False, "shape": shape})
        self.offset = handle.tell()
        self.row_bytes = shape[1] * self.dtype.itemsize
        self.rows = 0

    def write_rows(self, start: int, rows: np.ndarray) -> None:
        self.handle.seek(self.offset + start * self.row_bytes)
        self.handle.write(np.ascontiguousarray(rows, dtype=self.dtype).tobytes())
        self.rows += rows.shape[0]

    def read_rows(self, path: Path, start: int, count: int) -> np.ndarray:
        with open(path, "rb") as source:
            source.seek(self.offset + start * self.row_bytes)
            return np.fromfile(source, dtype=self.dtype, count=count * self.shape[1]).reshape(count, self.shape[1])


@contextlib.contextmanager
def _staged(path: Path) -> Iterator[tuple[Path, BinaryIO]]:
    """A staged output and its open (binary) temporary: its errors name the temporary."""
    with atomic_path(path) as tmp, named_handle(open(tmp, "wb", opener=no_follow), tmp) as handle:
        yield tmp, cast(BinaryIO, handle)


# Peak bytes per cell of a tile in flight: the model's grid evaluation (24 Gauss-Hermite nodes in
# float32 over a column block), float64 copies and the pixels of every output; measured peak of
# about 60 B per tile cell (benchmarks/results/predict_memory.md), with a margin; and the observed
# share of each cell (observation.FRACTION_BYTES_PER_CELL).
BYTES_PER_TILE_CELL = 128 + FRACTION_BYTES_PER_CELL
# Bytes of one group of hinges near a block (ABHM.grid_moments): a factor row per kernel over the
# block's columns and rows, their squares and products (float32), whatever the hinges' density,
# radius or kernel count; and the (run, row) pieces of the observed shares (observation.fractions).
BLOCK_BYTES = GRID_KERNEL_ROWS * (BLOCK_COLUMNS + BLOCK_ROWS) * 4 * 6 + FRACTION_BYTES
# Bytes a predict writes per cell (two float32 rasters; the images compress to far less).
DISK_BYTES_PER_CELL = 8


def predict_raster(model: ABHM, prefix: Path, grid: RasterGrid, *, nav2_mode: str = "trinary",
                   force: bool = False, on_tile: Callable[[int, int], None] | None = None,
                   rule: MapRule | None = None, observation: Coverage | None = None,
                   frame_id: str | None = None) -> PredictOutputs:
    """Every raster output of ``predict``, computed and written tile by tile (memory bounded by the
    tile, whatever the raster's size) and committed together: all the files appear, or none.
    The occupancy outputs are the map as ``rule`` publishes it with ``observation``."""
    rule = rule or MapRule()
    h, w = grid.shape
    if h * w > MAX_CELLS:
        raise UsageError("--resolution", f"a raster of {w} x {h} cells is more than {MAX_CELLS:,}; use a coarser "
                                         f"--resolution or smaller --bounds")
    rows_per_tile = min(h, tile_rows(w))
    require_memory(rows_per_tile * w * BYTES_PER_TILE_CELL + BLOCK_BYTES, f"predicting a raster {w} cells wide "
                   f"(tiles of {rows_per_tile} x {w} cells)", "use smaller --bounds or a coarser --resolution",
                   path="--resolution")
    paths = output_paths(prefix, nav2_mode)
    nav2_image_path(paths["nav2_yaml"], nav2_mode, grid.resolution, grid.origin, rule.occupied_thresh,
                    rule.free_thresh)  # the map's parameters first
    with claimed(paths.values(), force, "predict", label=prefix):
        _require_disk(paths["occupancy_npy"].parent, h * w * DISK_BYTES_PER_CELL,
                      f"two float32 rasters of {w} x {h} cells")
        return _write_raster(model, paths, grid, nav2_mode, rule, observation, frame_id, on_tile, rows_per_tile)


def _write_raster(model: ABHM, paths: dict[str, Path], grid: RasterGrid, nav2_mode: str, rule: MapRule,
                  observation: Coverage | None, frame_id: str | None, on_tile: Callable[[int, int], None] | None,
                  rows_per_tile: int) -> PredictOutputs:
    h, w = grid.shape
    sample = (max(1, h // 512), max(1, w // 512))     # for the variance colour scale
    step = max(1, max(h, w) // 800)                    # background of the hinge image
    variance_sample: list[np.ndarray] = []
    background: list[tuple[int, np.ndarray]] = []
    with OutputSet():
        with _staged(paths["occupancy_npy"]) as (_, occ_file), _staged(paths["variance_npy"]) as (var_tmp, var_file), \
                _staged(paths["grey"]) as (_, grey_file), _staged(paths["colour"]) as (_, colour_file), \
                _staged(paths["nav2_image"]) as (_, nav2_file):
            occ, var = NpyWriter(occ_file, (h, w)), NpyWriter(var_file, (h, w))
            grey, colour = PngWriter(grey_file, w, h, "L"), PngWriter(colour_file, w, h, "RGB")
            nav2 = Nav2ImageWriter(nav2_file, w, h, nav2_mode, rule.occupied_thresh, rule.free_thresh)
            done = 0
            counts = {"free": 0, "occupied": 0, "unknown": 0}
            tiles = published_tiles(model, grid, rule, observation, top_down=True)  # images: highest y on top
            for rows, p, v in tiles:
                occ.write_rows(rows.start, p)
                var.write_rows(rows.start, v)
                grey.write_rows(render.grey_pixels(p)[::-1])
                colour.write_rows(render.colour_pixels(p)[::-1])
                nav2.write_tile(p)
                index = np.arange(rows.start, rows.stop)
                variance_sample.append(v[index % sample[0] == 0][:, :: sample[1]])
                background.append((rows.start, p[index % step == 0][:, ::step]))
                for key, value in rule.counts(p).items():
                    counts[key] += value
                done += rows.stop - rows.start
                if on_tile:
                    on_tile(done, h)
            grey.close()
            colour.close()
            nav2.close()
            var_file.flush()
            vmax = float(np.nanpercentile(np.concatenate([a.ravel() for a in variance_sample]), 99)) or 1e-12
            if not math.isfinite(vmax):
                vmax = 1.0
            with _staged(paths["variance_image"]) as (_, image_file):
                image = PngWriter(image_file, w, h, "RGB")
                for r0 in reversed(range(0, h, rows_per_tile)):
                    r1 = min(h, r0 + rows_per_tile)
                    image.write_rows(render.variance_pixels(var.read_rows(var_tmp, r0, r1 - r0), vmax)[::-1])
                image.close()
        write_nav2_yaml(paths["nav2_yaml"], paths["nav2_image"].name, nav2_mode, grid.resolution, grid.origin,
                        rule.occupied_thresh, rule.free_thresh)
        with torch.no_grad():
            positions = model.position_mean.detach().numpy().copy()
        lengthscales = model.lengthscales().mean(axis=1)
        faint = np.concatenate([rows for _, rows in sorted(background, key=lambda item: item[0])])
        render.save_image(
            render.hinge_image(positions, lengthscales, grid.bounds, pixels_per_metre=min(40.0, 800 / max(
                grid.bounds[2] - grid.bounds[0], grid.bounds[3] - grid.bounds[1])), background=faint),
            paths["hinges"],
        )
        summary = {"bounds": list(grid.bounds), "resolution": grid.resolution, "origin": list(grid.origin),
                   "shape": [h, w], "row0": "lowest y", "frame_id": frame_id,
                   "nav2": {"mode": nav2_mode, "yaml_thresholds": list(yaml_thresholds(nav2_mode, rule.occupied_thresh,
                                                                                       rule.free_thresh))},
                   "map": rule.describe(observation), "cells": counts,
                   "observation": observation.summary() if observation is not None else None,
                   "unknown_in": {"occupancy_npy": "NaN", "grey_png": UNKNOWN_GREY, "colour_png": list(NAN_RGB),
                                  "nav2": NAV2_UNKNOWN[nav2_mode]},
                   "files": {k: p.name for k, p in paths.items()}}
        with atomic_open(paths["raster_json"]) as handle:
            json.dump(summary, handle, indent=2)
    return PredictOutputs(list(paths.values()), (h, w), h * w, counts, summary)


def _require_disk(directory: Path, need: int, what: str) -> None:
    """Refuse before writing when the disk holding ``directory`` lacks room for ``need`` bytes."""
    probe = directory
    while not probe.exists() and probe != probe.parent:
        probe = probe.parent
    try:
        free = shutil.disk_usage(probe).free
    except OSError:
        return
    if need > free:
        raise UsageError(directory, f"would write {format_bytes(need)} ({what}) but only {format_bytes(free)} are "
                                    f"free there; use a coarser --resolution, smaller --bounds or another -o")
