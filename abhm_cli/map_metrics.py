"""Map geometry metrics on rasters: wall sharpness against a reference grid, occupied-cell IoU against a
ground truth, and doors a navigation map leaves passable. Plain functions on (H, W) arrays of one raster
(row 0 at the lowest y; ``abhm_cli/raster.py``); nothing here reads files.

Definitions (written into every evaluation report, ``definitions``), on a map as ``predict``
publishes it (``abhm_cli/publish.py``: NaN where unknown, never free nor occupied):
- A map cell is occupied when p >= the occupied threshold (``map.occupied_thresh``, 0.65).
- Wall precision: the share of the map's occupied cells lying within ``PRECISION_CELLS`` (2) cells of a
  reference-occupied cell, distance counted in 4-neighbour steps (2 dilations by the 4-neighbourhood:
  0.1 m at 0.05 m cells). NaN when the map has no occupied cell.
- Wall recall: the share of reference-occupied cells within ``RECALL_CELLS`` (1) 4-neighbour step of a
  map-occupied cell (0.05 m). NaN when the reference has none.
- Area ratio: map-occupied cells / reference-occupied cells.
- IoU: |map occupied and truth occupied| / |map occupied or truth occupied| over the cells considered.
- Trinary map, as ``predict`` classifies it: free p <= ``map.free_thresh`` (0.25) where known, occupied
  p >= ``map.occupied_thresh``, else unknown.
- A door is passable when a robot ``ROBOT_WIDTH`` (0.4 m) wide gets through it on free cells: the free
  cells are eroded by a disc of radius ROBOT_WIDTH / 2 (a cell stays when every cell whose centre is within
  that radius of its centre is free; cells off the raster are not free), and within a box around the door
  (its opening widened by ``DOOR_ALONG_MARGIN`` each side, reaching ``DOOR_BEYOND`` past its frame on both
  sides) some 4-connected set of remaining cells reaches both bands lying beyond the frame by at least
  ``DOOR_SIDE`` (the two sides of the door).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from abhm_cli.formats.ground_truth import Door
from abhm_cli.formats.nav2 import FREE_THRESH, OCCUPIED_THRESH, trinary_classes
from abhm_cli.raster import RasterGrid

__all__ = ["OCCUPIED_THRESH", "FREE_THRESH", "ROBOT_WIDTH", "definitions", "WallScores", "dilate4",
           "wall_scores", "occupied_iou", "erode_disc", "door_passable", "doors_passable", "trinary_classes",
           "unexplored_unknown", "clear_free"]

PRECISION_CELLS = 2
RECALL_CELLS = 1
ROBOT_WIDTH = 0.4          # metres: the free path a door must leave
DOOR_SIDE = 0.1            # metres beyond the frame where a side of the door starts ...
DOOR_BEYOND = 0.45         # ... and how far beyond the frame the box reaches
DOOR_ALONG_MARGIN = 0.25   # metres either side of the opening, along the wall
UNEXPLORED_DISTANCE = 0.5  # metres from anything the sensor saw: such cells must read unknown ...
FREE_CLEARANCE = 0.15      # ... and observed free cells this far from a wall should read free


def definitions(occupied_thresh: float, free_thresh: float) -> dict[str, str]:
    """The definitions of the map metrics, with the thresholds that classified the maps."""
    return {
        "map": "every method's raster is published as predict publishes the model's: cells the model's observation "
               "record leaves unknown (and, for ABHM, those failing the variance test) are neither occupied nor free",
        "occupied_cell": f"map cell with p >= {occupied_thresh:g}",
        "wall_precision": f"share of the map's occupied cells within {PRECISION_CELLS} 4-neighbour steps of a "
                          "reference-occupied cell (0.1 m at 0.05 m cells)",
        "wall_recall": f"share of reference-occupied cells within {RECALL_CELLS} 4-neighbour step of a map-occupied "
                       "cell (0.05 m at 0.05 m cells)",
        "area_ratio": "map-occupied cells / reference-occupied cells",
        "iou": "|map occupied & truth occupied| / |map occupied | truth occupied| over the truth's observed cells",
        "trinary": f"free p <= {free_thresh:g} and known, occupied p >= {occupied_thresh:g}, otherwise unknown (as "
                   "predict writes a nav2 trinary map)",
        "unknown_far": f"share of the truth's cells more than {UNEXPLORED_DISTANCE:g} m (centre to centre) from every "
                       "cell the sensor observed that read unknown (never free, never occupied)",
        "free_clear": f"share of the truth's observed free cells more than {FREE_CLEARANCE:g} m from every occupied "
                      "cell that read free",
        "door_passable": f"free cells eroded by a {ROBOT_WIDTH / 2:g} m disc connect the two sides of the door "
                         f"({DOOR_SIDE:g}-{DOOR_BEYOND:g} m beyond its frame) within its opening widened by "
                         f"{DOOR_ALONG_MARGIN:g} m each side",
    }


def dilate4(mask: np.ndarray, steps: int = 1) -> np.ndarray:
    """``mask`` grown by ``steps`` 4-neighbour steps (cells within Manhattan distance ``steps``)."""
    out = np.asarray(mask, dtype=bool).copy()
    for _ in range(steps):
        grown = out.copy()
        grown[1:] |= out[:-1]
        grown[:-1] |= out[1:]
        grown[:, 1:] |= out[:, :-1]
        grown[:, :-1] |= out[:, 1:]
        out = grown
    return out


@dataclass(frozen=True)
class WallScores:
    precision: float
    recall: float
    map_cells: int
    reference_cells: int

    @property
    def area_ratio(self) -> float:
        return self.map_cells / self.reference_cells if self.reference_cells else math.nan

    def to_dict(self) -> dict[str, float | int]:
        return {"wall_precision": self.precision, "wall_recall": self.recall, "occupied_cells": self.map_cells,
                "reference_cells": self.reference_cells, "area_ratio": self.area_ratio}


def wall_scores(map_occupied: np.ndarray, reference: np.ndarray) -> WallScores:
    """Wall precision, recall and the occupied cells of a map against a reference wall map (same raster)."""
    m = np.asarray(map_occupied, dtype=bool)
    ref = np.asarray(reference, dtype=bool)
    if m.shape != ref.shape:
        raise ValueError(f"map {m.shape} and reference {ref.shape} rasters differ")
    n_map, n_ref = int(m.sum()), int(ref.sum())
    precision = float((m & dilate4(ref, PRECISION_CELLS)).sum() / n_map) if n_map else math.nan
    recall = float((ref & dilate4(m, RECALL_CELLS)).sum() / n_ref) if n_ref else math.nan
    return WallScores(precision, recall, n_map, n_ref)


def occupied_iou(map_occupied: np.ndarray, truth: np.ndarray, where: np.ndarray | None = None) -> float:
    """Intersection over union of two occupied masks over the cells ``where`` (all when None); NaN if
    neither has an occupied cell there."""
    m = np.asarray(map_occupied, dtype=bool)
    t = np.asarray(truth, dtype=bool)
    if m.shape != t.shape:
        raise ValueError(f"map {m.shape} and truth {t.shape} rasters differ")
    if where is not None:
        m, t = m & where, t & where
    union = int((m | t).sum())
    return float((m & t).sum() / union) if union else math.nan


def erode_disc(free: np.ndarray, radius_cells: float) -> np.ndarray:
    """Cells whose every neighbour with centre within ``radius_cells`` of theirs is free; off-raster is not free."""
    free = np.asarray(free, dtype=bool)
    k = int(math.floor(radius_cells + 1e-9))
    padded = np.pad(free, k, constant_values=False)
    h, w = free.shape
    out = np.ones_like(free)
    for dr in range(-k, k + 1):
        for dc in range(-k, k + 1):
            if dr * dr + dc * dc <= radius_cells * radius_cells + 1e-9:
                out &= padded[k + dr: k + dr + h, k + dc: k + dc + w]
    return out


def door_passable(safe: np.ndarray, raster: RasterGrid, door: Door) -> bool:
    """Whether the eroded free cells ``safe`` (``erode_disc``) connect the two sides of ``door``."""
    res = raster.resolution
    ux, uy = door.across
    half_across = door.depth / 2 + DOOR_BEYOND
    half_along = door.width / 2 + DOOR_ALONG_MARGIN
    reach = math.hypot(half_across, half_along)
    cx, cy = door.centre
    xmin, ymin = raster.origin
    h, w = safe.shape
    c0, c1 = max(0, math.floor((cx - reach - xmin) / res)), min(w, math.ceil((cx + reach - xmin) / res) + 1)
    r0, r1 = max(0, math.floor((cy - reach - ymin) / res)), min(h, math.ceil((cy + reach - ymin) / res) + 1)
    if c0 >= c1 or r0 >= r1:
        return False
    xs = xmin + (np.arange(c0, c1) + 0.5) * res - cx
    ys = ymin + (np.arange(r0, r1) + 0.5) * res - cy
    gx, gy = np.meshgrid(xs, ys)
    across = gx * ux + gy * uy
    along = -gx * uy + gy * ux
    box = (np.abs(across) <= half_across) & (np.abs(along) <= half_along)
    open_ = safe[r0:r1, c0:c1] & box
    side_a = open_ & (across <= -(door.depth / 2 + DOOR_SIDE))
    side_b = open_ & (across >= door.depth / 2 + DOOR_SIDE)
    if not side_a.any() or not side_b.any():
        return False
    reached = side_a
    while True:   # flood fill from side A through the open cells of the box
        grown = dilate4(reached) & open_
        if (grown & side_b).any():
            return True
        if (grown == reached).all():
            return False
        reached = grown


def unexplored_unknown(free: np.ndarray, occupied: np.ndarray, observed: np.ndarray, inside: np.ndarray,
                       resolution: float, distance: float = UNEXPLORED_DISTANCE) -> float:
    """The share of the cells more than ``distance`` from every cell the sensor observed (on the truth
    raster, ``inside``) that read unknown (neither ``free`` nor ``occupied``); NaN when there are none.
    Distance between cell centres; off the raster counts as observed (a conservative border)."""
    far = erode_disc(~observed & inside, distance / resolution) & inside
    n = int(far.sum())
    return float((far & ~free & ~occupied).sum() / n) if n else math.nan


def clear_free(free: np.ndarray, truth_occupied: np.ndarray, observed: np.ndarray, resolution: float,
               clearance: float = FREE_CLEARANCE) -> float:
    """The share of the observed free cells of the truth more than ``clearance`` from every occupied
    cell that read free; NaN when there are none."""
    clear = erode_disc(~truth_occupied, clearance / resolution) & observed
    n = int(clear.sum())
    return float((clear & free).sum() / n) if n else math.nan


def doors_passable(free: np.ndarray, raster: RasterGrid, doors: Sequence[Door],
                   robot_width: float = ROBOT_WIDTH) -> list[bool]:
    """For each door, whether the free cells leave it passable for a robot ``robot_width`` wide."""
    if not doors:
        return []
    safe = erode_disc(free, robot_width / 2 / raster.resolution)
    return [door_passable(safe, raster, door) for door in doors]
