"""The observation record: which parts of the plane some beam of the training scans observed.

A cell of side ``resolution`` (anchored at the origin of the fixed frame: cell (i, j) covers
[j r, (j + 1) r) x [i r, (i + 1) r)) is *observed* when a training beam swept through it up to its
endpoint, or holds an endpoint (a no-return beam sweeps up to ``samples.no_return_free_cap``, as far
as its free samples go; a labelled-point input observes the cells of its points). The cells a segment
passes through are found exactly, from the grid lines it crosses: at each crossing both cells beside
it are observed, plus the cells of its two ends.

The record is stored as runs along rows, ``(row, start, stop)`` with ``stop`` exclusive, sorted and
disjoint: memory follows the observed area (12 bytes a run, a few runs a row), never a bounding
box, so an outlier pose costs its own beams' cells and nothing more. While it is built, the cells
are kept as sorted unique 64-bit keys (8 bytes a cell), merged chunk by chunk.

Queries work at any resolution: ``contains`` for points (the cell holding the point), ``fractions``
for a raster (the share of each raster cell's area covered by observed cells, exact from the runs).
Numpy only, no I/O; the model file stores ``runs`` as ``observed_runs`` (formats/model-npz.md).
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Iterator
from dataclasses import dataclass

import numpy as np

from abhm_cli.limits import require_memory
from abhm_cli.raster import RasterGrid
from abhm_cli.scan import Samples

__all__ = ["ObservationRecord", "ObservationBuilder", "BoundsCoverage", "Coverage", "observe_samples", "RULE",
           "MAX_INDEX"]

RULE = ("a cell is observed when a training beam swept through it up to its endpoint (no-return beams: up to "
        "samples.no_return_free_cap) or holds an endpoint, or holds a labelled training point")
# Cells further than this (in cells) from the origin are dropped: their keys would not fit 32 bits.
MAX_INDEX = 2**30
_OFFSET = np.int64(2**30)   # rows and columns lie in (-2**30, 2**30): keys stay below 2**63
_LOW = np.int64(0xFFFFFFFF)
CHUNK_ENTRIES = 1 << 20   # cell entries per vectorised traversal step
MERGE_BYTES_PER_CELL = 24  # a merge holds the keys, their concatenation and unique's sorted copy
BITMAP_CELLS = 1 << 26     # a box of at most this many cells (64 MB) is marked in a bitmap, not sorted
# ``fractions``: (run, raster row) pieces spread at once (about 120 bytes each), and the float64 sums
# it holds per raster cell of the rows asked for
FRACTION_PIECES = 1 << 18
FRACTION_BYTES = 120 * FRACTION_PIECES
FRACTION_BYTES_PER_CELL = 40


def _keys(rows: np.ndarray, cols: np.ndarray) -> np.ndarray:
    """int64 keys ordered by row, then column."""
    return ((rows.astype(np.int64) + _OFFSET) << np.int64(32)) | (cols.astype(np.int64) + _OFFSET)


def _split_keys(keys: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    return (keys >> np.int64(32)) - _OFFSET, (keys & _LOW) - _OFFSET


class ObservationBuilder:
    """Collects observed cells from segments and points; ``record()`` gives the runs."""

    def __init__(self, resolution: float, box: tuple[float, float, float, float] | None = None) -> None:
        """``box`` (xmin, ymin, xmax, ymax), where the cells will mostly fall: when it holds at most
        BITMAP_CELLS cells they are marked in a bitmap over it (no sort); cells outside it, or
        without a box, are kept as sorted keys."""
        if not (math.isfinite(resolution) and resolution > 0):
            raise ValueError(f"observation resolution must be a positive number of metres, not {resolution!r}")
        self.resolution = float(resolution)
        self._merged = np.zeros(0, dtype=np.int64)
        self._pending: list[np.ndarray] = []
        self._pending_size = 0
        self.segments = 0
        self.dropped = 0   # segments or points beyond MAX_INDEX cells from the origin
        self._bitmap: np.ndarray | None = None
        if box is not None and all(math.isfinite(v) for v in box):
            c0, r0 = math.floor(box[0] / self.resolution) - 1, math.floor(box[1] / self.resolution) - 1
            w, h = math.floor(box[2] / self.resolution) + 2 - c0, math.floor(box[3] / self.resolution) + 2 - r0
            if 0 < w * h <= BITMAP_CELLS and max(abs(c0), abs(r0), abs(c0 + w), abs(r0 + h)) < MAX_INDEX:
                self._origin, self._width, self._height = (r0, c0), w, h
                self._bitmap = np.zeros(w * h, dtype=bool)

    def _add_cells(self, rows: np.ndarray, cols: np.ndarray) -> None:
        """Observe the cells (rows, cols), given as integral floats within MAX_INDEX of the origin."""
        if self._bitmap is not None and rows.size:
            r = rows.astype(np.int64) - self._origin[0]
            c = cols.astype(np.int64) - self._origin[1]
            inside = (r >= 0) & (r < self._height) & (c >= 0) & (c < self._width)
            if inside.all():
                self._bitmap[r * self._width + c] = True
                return
            self._bitmap[r[inside] * self._width + c[inside]] = True
            rows, cols = rows[~inside], cols[~inside]
        self._add_keys(_keys(rows, cols))

    def _add_keys(self, keys: np.ndarray) -> None:
        if keys.size == 0:
            return
        keys = np.unique(keys)
        self._pending.append(keys)
        self._pending_size += keys.size
        if self._pending_size > max(self._merged.size, CHUNK_ENTRIES):  # amortised: each key is merged O(log) times
            self._merge()

    def _merge(self) -> None:
        if self._pending:
            cells = self._merged.size + self._pending_size
            require_memory(cells * MERGE_BYTES_PER_CELL, f"the observation record ({cells:,} cells of "
                           f"{self.resolution:g} m so far)", "use a coarser observation.resolution",
                           path="observation.resolution")
            self._merged = np.unique(np.concatenate([self._merged, *self._pending]))
            self._pending, self._pending_size = [], 0

    def add_points(self, x: np.ndarray, y: np.ndarray) -> None:
        """Observe the cells holding these points."""
        u = np.floor(np.asarray(x, dtype=np.float64) / self.resolution)
        v = np.floor(np.asarray(y, dtype=np.float64) / self.resolution)
        with np.errstate(invalid="ignore"):
            inside = (np.abs(u) < MAX_INDEX) & (np.abs(v) < MAX_INDEX)
        self.dropped += int(u.size - np.count_nonzero(inside))
        self._add_cells(v[inside], u[inside])

    def add_segments(self, ox: np.ndarray, oy: np.ndarray, dx: np.ndarray, dy: np.ndarray,
                     length: np.ndarray) -> None:
        """Observe every cell the segments origin + d (dx, dy), d in [0, length], pass through."""
        r = self.resolution
        u0 = np.asarray(ox, dtype=np.float64) / r
        v0 = np.asarray(oy, dtype=np.float64) / r
        reach = np.maximum(np.asarray(length, dtype=np.float64), 0.0) / r
        du = np.asarray(dx, dtype=np.float64) * reach
        dv = np.asarray(dy, dtype=np.float64) * reach
        u1, v1 = u0 + du, v0 + dv
        with np.errstate(invalid="ignore"):
            ok = (np.isfinite(u0) & np.isfinite(v0) & np.isfinite(u1) & np.isfinite(v1)
                  & (np.maximum(np.abs(u0), np.abs(u1)) < MAX_INDEX) & (np.maximum(np.abs(v0), np.abs(v1)) < MAX_INDEX))
        self.dropped += int(ok.size - np.count_nonzero(ok))
        if not ok.all():
            u0, v0, u1, v1, du, dv = u0[ok], v0[ok], u1[ok], v1[ok], du[ok], dv[ok]
        self.segments += int(u0.size)
        if u0.size == 0:
            return
        # the two ends
        self._add_cells(np.floor(np.concatenate([v0, v1])), np.floor(np.concatenate([u0, u1])))
        # grid lines crossed: integers k with min < k < max, per axis
        lo_u, hi_u = np.minimum(u0, u1), np.maximum(u0, u1)
        lo_v, hi_v = np.minimum(v0, v1), np.maximum(v0, v1)
        nx = np.maximum(np.ceil(hi_u) - np.floor(lo_u) - 1, 0).astype(np.int64)
        ny = np.maximum(np.ceil(hi_v) - np.floor(lo_v) - 1, 0).astype(np.int64)
        per = nx + ny
        ends = np.cumsum(per)
        start = 0
        while start < per.size:
            before = int(ends[start - 1]) if start else 0
            stop = max(start + 1, int(np.searchsorted(ends, before + CHUNK_ENTRIES, side="right")))
            part = slice(start, stop)
            self._crossings(u0[part], v0[part], du[part], dv[part], lo_u[part], nx[part], axis=0)
            self._crossings(v0[part], u0[part], dv[part], du[part], lo_v[part], ny[part], axis=1)
            start = stop

    def _crossings(self, a0: np.ndarray, b0: np.ndarray, da: np.ndarray, db: np.ndarray, lo: np.ndarray,
                   count: np.ndarray, axis: int) -> None:
        """Cells on both sides of every line a = k crossed (axis 0: a is the column coordinate u)."""
        total = int(count.sum())
        if total == 0:
            return
        seg = np.repeat(np.arange(count.size), count)
        j = np.arange(total) - np.repeat(np.cumsum(count) - count, count)
        k = np.floor(lo)[seg] + 1 + j
        b = np.floor(b0[seg] + (k - a0[seg]) * (db[seg] / da[seg]))
        both = np.concatenate([k - 1, k])
        other = np.concatenate([b, b])
        if axis == 0:
            self._add_cells(other, both)
        else:
            self._add_cells(both, other)

    def record(self) -> "ObservationRecord":
        self._merge()
        keys = self._merged
        if self._bitmap is not None:
            flat = np.flatnonzero(self._bitmap)
            marked = _keys(flat // self._width + self._origin[0], flat % self._width + self._origin[1])
            keys = np.union1d(marked, keys) if keys.size else marked
        return ObservationRecord.from_keys(self.resolution, keys)


BEAMS_PER_STEP = 1 << 18


def observe_samples(samples: Samples, resolution: float) -> "ObservationRecord":
    """The record of training samples: every beam from its laser to its endpoint (a no-return beam
    to ``no_return_free_cap``), given free segments over their length, and the cells of the labelled
    points (the beams' endpoints among them). A first pass finds the box the segments and points
    span, so that the cells are marked in a bitmap over it when it is small enough."""
    beams = samples.beams

    def segments() -> Iterator[tuple[np.ndarray, ...]]:
        if beams is not None:
            for start in range(0, len(beams), BEAMS_PER_STEP):
                part = slice(start, start + BEAMS_PER_STEP)
                scan, r, hit = beams.scan[part], beams.r[part], beams.hit[part]
                length = np.where(hit, r, np.minimum(r, np.float32(beams.no_return_free_cap)))
                yield beams.scan_x[scan], beams.scan_y[scan], beams.dx[part], beams.dy[part], length
        else:
            free = samples.free
            for start in range(0, len(free), BEAMS_PER_STEP):
                part = slice(start, start + BEAMS_PER_STEP)
                scan = free.scan[part]
                yield free.scan_x[scan], free.scan_y[scan], free.dx[part], free.dy[part], free.length[part]

    points = samples.points
    lows, highs = [], []
    with np.errstate(invalid="ignore"):
        for ox, oy, dx, dy, length in segments():
            ex, ey = ox + dx * length, oy + dy * length
            lows.append((np.nanmin(np.minimum(ox, ex), initial=np.inf), np.nanmin(np.minimum(oy, ey), initial=np.inf)))
            highs.append((np.nanmax(np.maximum(ox, ex), initial=-np.inf),
                          np.nanmax(np.maximum(oy, ey), initial=-np.inf)))
        if len(points):
            lows.append((np.nanmin(points.x), np.nanmin(points.y)))
            highs.append((np.nanmax(points.x), np.nanmax(points.y)))
    box = None
    if lows:
        lo, hi = np.min(np.array(lows), axis=0), np.max(np.array(highs), axis=0)
        box = (float(lo[0]), float(lo[1]), float(hi[0]), float(hi[1]))
    builder = ObservationBuilder(resolution, box)
    for ox, oy, dx, dy, length in segments():
        builder.add_segments(ox, oy, dx, dy, length)
    builder.add_points(points.x, points.y)
    return builder.record()


@dataclass(frozen=True)
class ObservationRecord:
    """Observed cells of side ``resolution`` as row runs: ``runs`` (K, 3) int32 ``(row, start, stop)``,
    sorted by row then start, disjoint and not touching (a row's adjacent cells form one run)."""

    resolution: float
    runs: np.ndarray

    @staticmethod
    def from_keys(resolution: float, keys: np.ndarray) -> "ObservationRecord":
        keys = np.asarray(keys, dtype=np.int64)
        if keys.size == 0:
            return ObservationRecord(resolution, np.zeros((0, 3), dtype=np.int32))
        rows, cols = _split_keys(keys)
        new = np.ones(keys.size, dtype=bool)
        new[1:] = (rows[1:] != rows[:-1]) | (cols[1:] != cols[:-1] + 1)
        first = np.flatnonzero(new)
        last = np.append(first[1:], keys.size) - 1
        runs = np.stack([rows[first], cols[first], cols[last] + 1], axis=1).astype(np.int32)
        return ObservationRecord(float(resolution), runs)

    @staticmethod
    def union(resolution: float, parts: Iterable[np.ndarray]) -> "ObservationRecord":
        """The record of every cell observed in any of ``parts`` (each the ``runs`` of a record at
        ``resolution``, possibly overlapping, e.g. the tiles of a tiled build): memory follows the
        runs, never the cells."""
        runs = np.concatenate([np.asarray(p, dtype=np.int32).reshape(-1, 3) for p in parts] or
                              [np.zeros((0, 3), dtype=np.int32)])
        if runs.shape[0] == 0:
            return ObservationRecord(float(resolution), runs)
        starts, stops = _keys(runs[:, 0], runs[:, 1]), _keys(runs[:, 0], runs[:, 2])
        order = np.lexsort((starts,))
        starts, stops, rows = starts[order], stops[order], runs[order, 0]
        reach = np.maximum.accumulate(stops)       # keys grow with the row, so this never crosses rows
        new = np.ones(starts.size, dtype=bool)
        new[1:] = starts[1:] > reach[:-1]          # a run that touches or overlaps the last one joins it
        first = np.flatnonzero(new)
        last = np.append(first[1:], starts.size) - 1
        _, begin = _split_keys(starts[first])
        _, end = _split_keys(reach[last])
        return ObservationRecord(float(resolution), np.stack([rows[first], begin, end], axis=1).astype(np.int32))

    @staticmethod
    def from_cells(resolution: float, cells: Iterable[tuple[int, int]]) -> "ObservationRecord":
        """From (row, column) pairs, in any order (tests and small tools)."""
        pairs = np.array(list(cells), dtype=np.int64).reshape(-1, 2)
        return ObservationRecord.from_keys(resolution, np.unique(_keys(pairs[:, 0], pairs[:, 1])))

    def validate(self) -> None:
        """ValueError unless ``runs`` is what ``from_keys`` makes (a model file is checked with it)."""
        if not (math.isfinite(self.resolution) and self.resolution > 0):
            raise ValueError(f"observation resolution must be positive, not {self.resolution!r}")
        runs = self.runs
        if runs.ndim != 2 or runs.shape[1] != 3 or runs.dtype != np.int32:
            raise ValueError(f"observed_runs must be (K, 3) int32, not {runs.dtype} {runs.shape}")
        if runs.size == 0:
            return
        rows, start, stop = (runs[:, i].astype(np.int64) for i in range(3))
        if np.any(stop <= start):
            raise ValueError("observed_runs holds an empty or reversed run")
        if np.any(np.abs(runs.astype(np.int64)) > MAX_INDEX + 1):
            raise ValueError(f"observed_runs holds cells beyond {MAX_INDEX} cells from the origin")
        later = (rows[1:] > rows[:-1]) | ((rows[1:] == rows[:-1]) & (start[1:] > stop[:-1]))
        if not later.all():
            raise ValueError("observed_runs are not sorted, disjoint runs")

    @property
    def cells(self) -> int:
        return int((self.runs[:, 2].astype(np.int64) - self.runs[:, 1]).sum())

    @property
    def area(self) -> float:
        """Observed area in square metres."""
        return self.cells * self.resolution ** 2

    def nbytes(self) -> int:
        return int(self.runs.nbytes)

    def summary(self) -> dict[str, object]:
        return {"resolution": self.resolution, "runs": int(self.runs.shape[0]), "cells": self.cells,
                "area_m2": round(self.area, 3), "rule": RULE}

    # -- queries -------------------------------------------------------------------------------
    def contains(self, xy: np.ndarray) -> np.ndarray:
        """(N,) bool: whether the cell holding each point is observed."""
        pts = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
        if self.runs.size == 0 or pts.shape[0] == 0:
            return np.zeros(pts.shape[0], dtype=bool)
        with np.errstate(invalid="ignore"):
            u = np.floor(pts[:, 0] / self.resolution)
            v = np.floor(pts[:, 1] / self.resolution)
            finite = np.isfinite(u) & np.isfinite(v) & (np.abs(u) < MAX_INDEX) & (np.abs(v) < MAX_INDEX)
        u, v = np.where(finite, u, 0.0), np.where(finite, v, 0.0)
        runs = self.runs.astype(np.int64)
        query = _keys(v, u)
        starts = _keys(runs[:, 0], runs[:, 1])
        idx = np.searchsorted(starts, query, side="right") - 1
        safe = np.maximum(idx, 0)
        hit = (idx >= 0) & (runs[safe, 0] == v) & (u < runs[safe, 2])
        return hit & finite

    def fractions(self, grid: RasterGrid, rows: slice | None = None) -> np.ndarray:
        """(n_rows, W) float32: the share of each raster cell's area that is observed, for the raster
        rows ``rows`` (all by default; row 0 is the lowest y, as every raster here). Exact, from the
        runs: each run is a rectangle, cut by the raster rows it overlaps into (run, raster row) pieces
        whose area is spread over the raster columns (partial cells at its two ends, the whole ones
        between as a difference array). The work follows the runs and the raster's cells, never the
        ratio of the two resolutions, and a raster row's value does not depend on ``rows``."""
        h, w = grid.shape
        r0, r1, _ = (rows or slice(0, h)).indices(h)
        out = np.zeros((max(0, r1 - r0), w), dtype=np.float32)
        if self.runs.size == 0 or out.size == 0:
            return out
        res, cell = grid.resolution, self.resolution
        xmin, ymin = grid.origin
        # the runs in the record rows that the raster rows r0..r1 overlap (one more each side, which
        # rounding may place in them: the same runs reach a raster row whatever rows are asked for),
        # and within its columns
        first = math.floor((ymin + r0 * res) / cell) - 1
        last = math.floor((ymin + r1 * res) / cell) + 1
        band = slice(*(int(i) for i in np.searchsorted(self.runs[:, 0], [first, last + 1])))
        runs = self.runs[band].astype(np.int64)
        a = (runs[:, 1] * cell - xmin) / res            # the run's column span in raster cells
        b = (runs[:, 2] * cell - xmin) / res
        keep = (b > 0) & (a < w)
        runs, a, b = runs[keep], np.clip(a[keep], 0, w), np.clip(b[keep], 0, w)
        if runs.shape[0] == 0:
            return out
        # raster rows each run overlaps, within r0..r1
        lo = np.clip(np.floor((runs[:, 0] * cell - ymin) / res), r0, r1 - 1).astype(np.int64)
        hi = np.clip(np.floor(((runs[:, 0] + 1) * cell - ymin) / res), r0, r1 - 1).astype(np.int64)
        per_row = np.zeros(r1 - r0 + 1, dtype=np.int64)
        np.add.at(per_row, lo - r0, 1)
        np.add.at(per_row, hi - r0 + 1, -1)
        ends = np.cumsum(np.cumsum(per_row[:-1]))   # pieces in the raster rows r0..r0 + i, inclusive
        # blocks of whole raster rows of at most FRACTION_PIECES pieces (a row with more is alone, its
        # runs in fixed chunks): every row's sums run over the same pieces in the same order. lo and
        # hi grow with the run (the runs are sorted by row), so a block's runs are one slice.
        block_start = r0
        while block_start < r1:
            before = int(ends[block_start - r0 - 1]) if block_start > r0 else 0
            stop = max(block_start + 1, r0 + int(np.searchsorted(ends, before + FRACTION_PIECES, side="right")))
            mine = slice(int(np.searchsorted(hi, block_start)), int(np.searchsorted(lo, stop)))
            alone = stop - block_start == 1
            accumulated = np.zeros((stop - block_start, w), dtype=np.float64)
            for c0 in range(mine.start, mine.stop, FRACTION_PIECES) if alone else [mine.start]:
                part = slice(c0, min(mine.stop, c0 + FRACTION_PIECES)) if alone else mine
                accumulated += self._spread(runs[part], a[part], b[part], lo[part], hi[part], block_start, stop,
                                            w, grid)
            out[block_start - r0:stop - r0] = np.clip(accumulated, 0.0, 1.0)
            block_start = stop
        return out

    def _spread(self, runs: np.ndarray, a: np.ndarray, b: np.ndarray, lo: np.ndarray, hi: np.ndarray,
                r0: int, r1: int, w: int, grid: RasterGrid) -> np.ndarray:
        """(r1 - r0, W) float64: the observed share of each raster cell of rows r0..r1 from these runs
        (columns ``a`` to ``b`` in raster cells, raster rows ``lo`` to ``hi``)."""
        res, cell = grid.resolution, self.resolution
        ymin = grid.origin[1]
        lo, hi = np.maximum(lo, r0), np.minimum(hi, r1 - 1)
        count = np.maximum(hi - lo + 1, 0)
        piece = np.repeat(np.arange(runs.shape[0]), count)
        row = np.repeat(lo, count) + (np.arange(piece.size) - np.repeat(np.cumsum(count) - count, count))
        # the share of the raster row's height the record row covers
        y0 = (runs[piece, 0] * cell - ymin) / res
        height = np.clip(np.minimum(y0 + cell / res, row + 1) - np.maximum(y0, row), 0.0, 1.0)
        left, right = a[piece], b[piece]
        j0, j1 = np.floor(left).astype(np.int64), np.floor(right).astype(np.int64)   # j1 may be W
        same = j0 == j1
        flat = (row - r0) * (w + 1)
        size = (r1 - r0) * (w + 1)
        partial = np.bincount(flat + j0, np.where(same, right - left, j0 + 1 - left) * height, size)
        partial += np.bincount(flat + j1, np.where(same, 0.0, right - j1) * height, size)
        whole = np.bincount(flat + np.minimum(j0 + 1, w), np.where(same, 0.0, height), size)
        whole -= np.bincount(flat + j1, np.where(same, 0.0, height), size)
        shares = partial.reshape(-1, w + 1) + np.cumsum(whole.reshape(-1, w + 1), axis=1)
        return shares[:, :w]


@dataclass(frozen=True)
class BoundsCoverage:
    """What stands in for the record of a model that has none (schema 1): every cell inside the
    hinges' bounds counts as observed, none outside (beyond the hinges the model says nothing but
    its bias, with a variance too small for the variance test to notice)."""

    bounds: tuple[float, float, float, float]

    def contains(self, xy: np.ndarray) -> np.ndarray:
        pts = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
        xmin, ymin, xmax, ymax = self.bounds
        with np.errstate(invalid="ignore"):
            return (pts[:, 0] >= xmin) & (pts[:, 0] < xmax) & (pts[:, 1] >= ymin) & (pts[:, 1] < ymax)

    def fractions(self, grid: RasterGrid, rows: slice | None = None) -> np.ndarray:
        h, w = grid.shape
        r0, r1, _ = (rows or slice(0, h)).indices(h)
        xmin, ymin = grid.origin
        res = grid.resolution
        x0 = xmin + np.arange(w) * res
        y0 = ymin + np.arange(r0, r1) * res
        fx = np.clip(np.minimum(x0 + res, self.bounds[2]) - np.maximum(x0, self.bounds[0]), 0.0, res) / res
        fy = np.clip(np.minimum(y0 + res, self.bounds[3]) - np.maximum(y0, self.bounds[1]), 0.0, res) / res
        return (fy[:, None] * fx[None, :]).astype(np.float32)

    def summary(self) -> dict[str, object]:
        return {"bounds": list(self.bounds), "rule": "no observation record (model schema 1): the hinges' bounds "
                                                     "count as observed"}


Coverage = ObservationRecord | BoundsCoverage
