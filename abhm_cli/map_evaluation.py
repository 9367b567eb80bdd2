"""The map-geometry part of ``evaluate``: every method rasterised on one grid of cells, scored against a
counting grid of the training scans (wall precision / recall / area) and a ground truth (IoU, doors).

One raster serves every method: the model's data bounds (what ``predict`` rasters by default) at
``resolution`` (0.05 m), its cells aligned to the ground truth's when one is given. Methods are
rasterised and scored one at a time, so memory is the reference and truth masks plus one method's
raster (``BYTES_PER_CELL`` in all), checked against the memory budget before anything is allocated.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np

from abhm_cli import map_metrics
from abhm_cli.baselines.counting_grid import CountingGrid, CountingGridSettings
from abhm_cli.formats.ground_truth import GroundTruth
from abhm_cli.inputs import POINTS, InputFile, iter_scans
from abhm_cli.limits import format_bytes, memory_budget
from abhm_cli.map_metrics import definitions as map_definitions
from abhm_cli.model_file import LoadedModel
from abhm_cli.predict import published_tiles
from abhm_cli.publish import MapRule
from abhm_cli.raster import RasterGrid

__all__ = ["MapScorer", "map_geometry", "model_raster", "baseline_raster", "map_raster", "raster_from_points",
           "fits_in_memory", "BYTES_PER_CELL"]

# beside the counting grid: reference, truth and observed masks (3) + one float32 raster (4), its
# published copy and the observed fractions (4 + 4) + the
# metric functions' temporaries (about 12 one-byte masks at the peak of the door and dilation steps)
BYTES_PER_CELL = 28
POINT_CHUNK = 1 << 18


def map_raster(data_bounds: tuple[float, float, float, float], resolution: float,
               truth: GroundTruth | None = None) -> RasterGrid:
    grid = RasterGrid(tuple(float(b) for b in data_bounds), resolution)  # type: ignore[arg-type]
    return grid.aligned_to(truth.origin) if truth is not None else grid


def fits_in_memory(raster: RasterGrid) -> str | None:
    """None when the map metrics fit the memory budget, else why they are skipped."""
    need = BYTES_PER_CELL * raster.cells + CountingGrid.memory_needed(raster)
    budget = memory_budget()
    if need <= budget:
        return None
    h, w = raster.shape
    return (f"a {w} x {h} raster at {raster.resolution:g} m would need {format_bytes(need)}, more than the "
            f"{format_bytes(budget)} available")


def raster_from_points(predictor: Callable[[np.ndarray], np.ndarray], raster: RasterGrid) -> np.ndarray:
    """(H, W) float32: a point predictor evaluated at the cell centres, a block of rows at a time."""
    h, w = raster.shape
    out = np.empty((h, w), dtype=np.float32)
    rows_per_block = max(1, POINT_CHUNK // w)
    for r0 in range(0, h, rows_per_block):
        rows = slice(r0, min(h, r0 + rows_per_block))
        out[rows] = np.asarray(predictor(raster.row_centres(rows)), dtype=np.float32).reshape(-1, w)
    return out


def _truth_on(raster: RasterGrid, truth: GroundTruth) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(occupied, observed, inside) of the truth cell holding each raster cell's centre; off the truth:
    neither occupied nor observed, and not inside."""
    xs, ys = raster.axis_centres()
    th, tw = truth.shape
    cols = np.floor((xs - truth.origin[0]) / truth.resolution)
    rows = np.floor((ys - truth.origin[1]) / truth.resolution)
    col_in, row_in = (cols >= 0) & (cols < tw), (rows >= 0) & (rows < th)
    index = np.ix_(np.where(row_in, rows, 0).astype(np.intp), np.where(col_in, cols, 0).astype(np.intp))
    inside = row_in[:, None] & col_in[None, :]
    return truth.occupied[index] & inside, truth.observed[index] & inside, inside


class MapScorer:
    """The reference wall map and the truth on ``raster``; ``score`` gives one method's figures on a
    published raster (NaN unknown), classified by ``rule``."""

    def __init__(self, raster: RasterGrid, reference: CountingGrid | None, truth: GroundTruth | None,
                 rule: MapRule | None = None) -> None:
        self.raster = raster
        self.rule = rule or MapRule()
        self.reference = reference.occupied() if reference is not None else None
        self.truth = truth
        if truth is not None:
            self.truth_occupied, self.truth_observed, self.truth_inside = _truth_on(raster, truth)

    def score(self, p: np.ndarray) -> dict[str, Any]:
        free, occupied = self.rule.classes(p)
        out: dict[str, Any] = {"occupied_cells": int(occupied.sum()), "free_cells": int(free.sum()),
                               "unknown_cells": int(p.size - occupied.sum() - free.sum())}
        if self.reference is not None:
            walls = map_metrics.wall_scores(occupied, self.reference)
            out.update(wall_precision=walls.precision, wall_recall=walls.recall, area_ratio=walls.area_ratio)
        if self.truth is not None:
            out["iou"] = map_metrics.occupied_iou(occupied, self.truth_occupied, self.truth_observed)
            out["unknown_far"] = map_metrics.unexplored_unknown(free, occupied, self.truth_observed, self.truth_inside,
                                                                self.raster.resolution)
            out["free_clear"] = map_metrics.clear_free(free, self.truth_occupied, self.truth_observed,
                                                       self.raster.resolution)
            if self.truth.doors is not None:
                passable = map_metrics.doors_passable(free, self.raster, self.truth.doors)
                out.update(doors_passable=int(sum(passable)), doors=len(passable))
        return out

    def truth_summary(self) -> dict[str, Any]:
        assert self.truth is not None
        out: dict[str, Any] = {"observed_cells": int(self.truth_observed.sum()),
                               "occupied_observed_cells": int((self.truth_occupied & self.truth_observed).sum())}
        if self.truth.doors is None:
            out["doors"] = None
            out["doors_note"] = "the ground truth records no doors (schema 1)"
        else:
            passable = map_metrics.doors_passable(~self.truth_occupied, self.raster, self.truth.doors)
            # what a perfect map of the cells the sensor saw (unseen ones unknown) would leave open
            seen = map_metrics.doors_passable(~self.truth_occupied & self.truth_observed, self.raster, self.truth.doors)
            out.update(doors=len(passable), doors_passable=int(sum(passable)), doors_passable_observed=int(sum(seen)),
                       door_widths=[round(d.width, 3) for d in self.truth.doors])
        return out


def model_raster(loaded: LoadedModel, grid: RasterGrid, rule: MapRule) -> np.ndarray:
    """The model's map on ``grid`` as predict publishes it (NaN unknown)."""
    out = np.empty(grid.shape, dtype=np.float32)
    for rows, p, _ in published_tiles(loaded.model, grid, rule, loaded.coverage):
        out[rows] = p
    return out


def baseline_raster(loaded: LoadedModel, predictor: Callable[[np.ndarray], np.ndarray], rule: MapRule,
                    grid: RasterGrid) -> np.ndarray:
    """A baseline's map on ``grid``, published through the model's observation record (the baselines
    train on the same scans; they have no variance test)."""
    p = raster_from_points(predictor, grid)
    return rule.publish(p, None, loaded.coverage.fractions(grid))


def _reference_grid(loaded: LoadedModel, training: list[InputFile], held_out: np.ndarray,
                    raster: RasterGrid) -> tuple[CountingGrid | None, str]:
    """The counting grid of the model's training scans (its held-out scans removed), or why there is none."""
    missing = [i.path for i in training if not i.path.exists()]
    if missing:
        return None, f"training log {missing[0]} not found"
    if all(i.format == POINTS for i in training):
        return None, "the model's training inputs are labelled points, not scans"
    samples = loaded.settings.samples
    grid = CountingGrid(raster, CountingGridSettings(samples.max_range, samples.no_return_free_cap))
    held = set(held_out.tolist())
    grid.integrate(s for s in iter_scans(training, loaded.settings) if s.index not in held)
    if grid.scans_used == 0:
        return None, "no usable training scans"
    return grid, ""


def map_geometry(loaded: LoadedModel, training: list[InputFile], held: np.ndarray, truth: GroundTruth | None,
                 resolution: float, rasterisers: dict[str, Callable[[RasterGrid], np.ndarray]],
                 results: list[dict[str, Any]], rule: MapRule) -> dict[str, Any]:
    """The ``map`` section of the report: every method's map on one raster at ``resolution``, scored
    against the counting grid of the ``training`` scans (``held`` removed) and the ``truth``; each
    method's figures go to its ``results`` entry as ``map``."""
    raster = map_raster(loaded.meta.raster_bounds, resolution, truth)
    section: dict[str, Any] = {
        "resolution": raster.resolution, "bounds": list(raster.bounds), "shape": list(raster.shape),
        "raster": "the model's data bounds" + (", cells aligned to the ground truth's" if truth else ""),
        "definitions": map_definitions(rule.occupied_thresh, rule.free_thresh),
        "publish": rule.describe(loaded.coverage),
    }
    too_big = fits_in_memory(raster)
    if too_big:
        section["skipped"] = too_big
        return section
    grid, why = _reference_grid(loaded, training, held, raster)
    if grid is None:
        section["reference"] = {"skipped": why}
    else:
        section["reference"] = {**grid.summary(), "scans": "the model's training scans, its held-out scans removed"}
    if grid is None and truth is None:
        return section
    scorer = MapScorer(raster, grid, truth, rule)
    if truth is not None:
        section["truth"] = scorer.truth_summary()
        if grid is not None:
            section["reference"].update({k: v for k, v in scorer.score(grid.probability()).items()
                                         if k in ("iou", "doors_passable", "doors")})
    for row in results:
        row["map"] = scorer.score(rasterisers[row["method"]](raster))
    return section
