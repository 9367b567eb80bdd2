"""Occupancy grid map baseline: log-odds inverse sensor model with exact ray traversal.

Each beam updates every cell it crosses once: the cell holding its endpoint gets ``l_occ``, the
cells before it ``l_free``. A beam at or beyond the max range (the smaller of the settings' and
the scan's) is a no-return: free up to ``no_return_free_cap`` metres, no hit. Ranges that are NaN,
infinite, zero or negative are skipped. Updates are summed over a scan, then the log-odds are
clipped to [l_min, l_max] (one clip per scan rather than per beam).
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np

from abhm_cli.errors import UsageError
from abhm_cli.limits import require_memory
from abhm_cli.scan import Scan

__all__ = ["OccupancyGridSettings", "OccupancyGrid"]


@dataclass
class OccupancyGridSettings:
    resolution: float = 0.1
    l_occ: float = 0.85      # log-odds increment for a hit cell
    l_free: float = -0.4     # for a traversed cell
    l_min: float = -5.0
    l_max: float = 5.0
    max_range: float = 40.0  # beams at or beyond: free up to no_return_free_cap, no hit
    no_return_free_cap: float = 10.0

    def validate(self) -> None:
        if not 0 < self.resolution < math.inf:
            raise UsageError(None, "ogm resolution must be positive")
        if not (math.isfinite(self.l_min) and math.isfinite(self.l_max) and self.l_min < 0 < self.l_max):
            raise UsageError(None, "ogm log-odds limits need finite l_min < 0 < l_max")
        if not (math.isfinite(self.l_occ) and math.isfinite(self.l_free)):
            raise UsageError(None, "ogm l_occ and l_free must be finite")
        # Finite bounds on beam length keep the traversal's memory bounded.
        if not (0 < self.max_range < math.inf and 0 <= self.no_return_free_cap < math.inf):
            raise UsageError(None, "ogm max_range must be positive and finite, no_return_free_cap finite and >= 0")


class OccupancyGrid:
    """A log-odds grid over ``bounds`` = (xmin, ymin, xmax, ymax); cell (row, col) = (y, x) index."""

    # The log-odds (float64) plus the probabilities a raster or a query makes of them.
    BYTES_PER_CELL = 24

    @staticmethod
    def cells(resolution: float, bounds: tuple[float, float, float, float]) -> float:
        """How many cells a grid at ``resolution`` over ``bounds`` has (a float: it may be huge)."""
        xmin, ymin, xmax, ymax = (float(b) for b in bounds)
        return (max(1.0, math.ceil((xmax - xmin) / resolution - 1e-9))
                * max(1.0, math.ceil((ymax - ymin) / resolution - 1e-9)))

    def __init__(self, settings: OccupancyGridSettings, bounds: tuple[float, float, float, float]) -> None:
        settings.validate()
        xmin, ymin, xmax, ymax = (float(b) for b in bounds)
        if not (math.isfinite(xmin + ymin + xmax + ymax) and xmax > xmin and ymax > ymin):
            raise UsageError(None, f"ogm bounds must be finite (xmin, ymin, xmax, ymax), got {bounds}")
        cells = self.cells(settings.resolution, bounds)
        require_memory(cells * self.BYTES_PER_CELL,
                       f"an occupancy grid of {cells:.3g} cells at {settings.resolution:g} m",
                       "use a coarser resolution")
        self.settings = settings
        self._xmin, self._ymin = xmin, ymin
        self.width = max(1, math.ceil((xmax - xmin) / settings.resolution - 1e-9))
        self.height = max(1, math.ceil((ymax - ymin) / settings.resolution - 1e-9))
        self.logodds = np.zeros((self.height, self.width), dtype=np.float64)
        self.scans_used = 0
        self.beams_used = 0
        self.beams_skipped = 0

    @property
    def origin(self) -> tuple[float, float]:
        """World coordinates of the lower-left corner of cell (0, 0)."""
        return self._xmin, self._ymin

    @property
    def resolution(self) -> float:
        return self.settings.resolution

    def integrate(self, scans: Iterable[Scan]) -> None:
        """Add every scan's beams to the grid (vectorised over the beams of a scan)."""
        for scan in scans:
            self._integrate_scan(scan)

    def probability(self, xy: np.ndarray) -> np.ndarray:
        """(N,) occupancy probability at points (N, 2); outside the grid or never observed: 0.5."""
        pts = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
        col = np.floor((pts[:, 0] - self._xmin) / self.settings.resolution)
        row = np.floor((pts[:, 1] - self._ymin) / self.settings.resolution)
        inside = (col >= 0) & (col < self.width) & (row >= 0) & (row < self.height)
        out = np.full(len(pts), 0.5)
        out[inside] = _sigmoid(self.logodds[row[inside].astype(np.intp), col[inside].astype(np.intp)])
        return out

    def raster(self) -> np.ndarray:
        """(H, W) occupancy probabilities, row 0 at the lowest y."""
        return _sigmoid(self.logodds)

    def _integrate_scan(self, scan: Scan) -> None:
        s = self.settings
        r = scan.ranges
        usable = np.isfinite(r) & (r > 0) & np.isfinite(scan.angles)
        if not math.isfinite(scan.x + scan.y + scan.theta):
            usable[:] = False
        self.beams_skipped += int(r.size - np.count_nonzero(usable))
        if not usable.any():
            return
        self.beams_used += int(np.count_nonzero(usable))
        r = r[usable]
        hit = r < min(s.max_range, scan.max_range)
        length = np.where(hit, r, np.minimum(r, s.no_return_free_cap))
        heading = scan.theta + scan.angles[usable]
        if not hit.all():  # a no-return beam capped at 0 m says nothing
            keep = hit | (length > 0)
            r, hit, length, heading = r[keep], hit[keep], length[keep], heading[keep]
        res = s.resolution
        ou, ov = (scan.x - self._xmin) / res, (scan.y - self._ymin) / res
        du, dv = length * np.cos(heading) / res, length * np.sin(heading) / res
        beam, cells = _traverse(ou, ov, du, dv, self.width, self.height)
        end_col, end_row = np.floor(ou + du), np.floor(ov + dv)
        end_inside = (end_col >= 0) & (end_col < self.width) & (end_row >= 0) & (end_row < self.height)
        end_cell = np.where(end_inside, end_row * self.width + end_col, -1).astype(np.int64)
        # A hit beam's own endpoint cell is occupied, not free.
        free = ~(hit[beam] & (cells == end_cell[beam]))
        free_cells, free_counts = _unique_per_beam(cells[free], beam[free], len(r))
        hit_cells, hit_counts = _run_lengths(np.sort(end_cell[hit & end_inside]))
        touched = np.concatenate([free_cells, hit_cells])
        delta = np.concatenate([free_counts * s.l_free, hit_counts * s.l_occ])
        order = np.argsort(touched, kind="stable")
        cell, repeats = _run_lengths(touched[order])
        summed = np.add.reduceat(delta[order], np.cumsum(repeats) - repeats) if cell.size else delta
        flat = self.logodds.reshape(-1)
        flat[cell] = np.clip(flat[cell] + summed, s.l_min, s.l_max)
        self.scans_used += 1


def _sigmoid(logodds: np.ndarray) -> np.ndarray:
    return 1.0 - 1.0 / (1.0 + np.exp(logodds))


def _ragged(counts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """For counts (B,): the owner index and 1-based position of each of sum(counts) items."""
    owner = np.repeat(np.arange(counts.size), counts)
    first = np.cumsum(counts) - counts
    position = np.arange(owner.size) - first[owner] + 1
    return owner, position


def _traverse(ou: float, ov: float, du: np.ndarray, dv: np.ndarray,
              width: int, height: int) -> tuple[np.ndarray, np.ndarray]:
    """Every cell each segment (ou, ov) -> (ou + du, ov + dv) passes through, in grid units.

    The cells are the start cell plus the cell entered at each crossing of a vertical or a
    horizontal grid line; crossing k of a vertical line is at t = (line - ou) / du, and the row
    there is the one the ray moves on in. A coordinate on a grid line belongs to the cell the ray
    is heading into (so a ray through a grid corner goes diagonally and touches neither side
    cell). Order does not matter for the update, so no per-beam sort is needed. Returns (beam
    index, flat cell = row * width + col) of the cells inside the grid; at a corner both
    crossings name the diagonal cell, so a cell may repeat within a beam (the caller dedupes).
    """
    beams = np.arange(du.size)
    step_c, step_r = np.sign(du).astype(np.int64), np.sign(dv).astype(np.int64)
    c0, c1 = _cell_span(ou, du)
    r0, r1 = _cell_span(ov, dv)

    owner, k = _ragged(np.abs(c1 - c0))
    col = c0[owner] + step_c[owner] * k
    t = (np.where(step_c[owner] > 0, col, col + 1) - ou) / du[owner]
    row = _heading_cell(ov + t * dv[owner], dv[owner])

    owner_y, k_y = _ragged(np.abs(r1 - r0))
    row_y = r0[owner_y] + step_r[owner_y] * k_y
    t_y = (np.where(step_r[owner_y] > 0, row_y, row_y + 1) - ov) / dv[owner_y]
    col_y = _heading_cell(ou + t_y * du[owner_y], du[owner_y])

    beam = np.concatenate([beams, owner, owner_y])
    cols = np.concatenate([c0, col, col_y])
    rows = np.concatenate([r0, row, row_y])
    inside = (cols >= 0) & (cols < width) & (rows >= 0) & (rows < height)
    return beam[inside], (rows * width + cols)[inside]


def _heading_cell(coordinate: np.ndarray, direction: np.ndarray) -> np.ndarray:
    """Cell index of a coordinate, a grid line counting as the cell the ray is moving into."""
    cell = np.floor(coordinate)
    return (cell - ((direction < 0) & (cell == coordinate))).astype(np.int64)


def _cell_span(start: float, delta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Cell index along one axis just after the start and just before the end of each segment."""
    first = _heading_cell(np.full(delta.shape, start), delta)
    end = start + delta
    last = np.where(delta > 0, np.ceil(end) - 1, np.where(delta < 0, np.floor(end), first))
    return first, last.astype(np.int64)


def _unique_per_beam(cells: np.ndarray, beam: np.ndarray, beams: int) -> tuple[np.ndarray, np.ndarray]:
    """Distinct cells with the number of distinct beams that cross each (a beam counts once)."""
    if cells.size == 0:
        return cells, np.zeros(0, dtype=np.int64)
    keys = np.sort(cells * beams + beam)  # by cell, then beam
    keys = keys[np.concatenate(([True], keys[1:] != keys[:-1]))]
    return _run_lengths(keys // beams)


def _run_lengths(sorted_values: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Distinct values of a sorted array and how often each occurs.

    Sort-based on purpose: numpy 2's hash-based ``np.unique`` is several times slower here.
    """
    if sorted_values.size == 0:
        return sorted_values, np.zeros(0, dtype=np.int64)
    starts = np.flatnonzero(np.concatenate(([True], sorted_values[1:] != sorted_values[:-1])))
    return sorted_values[starts], np.diff(np.append(starts, sorted_values.size))
